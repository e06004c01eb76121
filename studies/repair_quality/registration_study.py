"""Which BEV registration moves accepted boxes the right way (docs/decisions.md D-11.16, D-11.17).

The verified gate's last step (``register_bev``) shifts an accepted box within ``+-search``. On the
real KITTI frames with the synthetic nuscenes_hdl32 memory it moved real cars the wrong way
(D-11.12). This study records, per accepted pseudo object, the registration's inputs (the observed
non-ground points around the box, the posed source, the source and pseudo boxes) and the repaired
box without a shift, then scores registration rules offline: the IoU_3D / IoU_BEV to GT of the
no-shift box moved by each rule's shift (``RepairConfig.verified()`` otherwise: mean size, pseudo
heading — the shift moves only the centre, so this equals a full repair with that shift).

Rules (no rule is tuned on the real frames; the synthetic *selection* frames, seeds 200,000+,
choose, the *held-out* frames, seeds 300,000+, and the real frames report):

- ``source``: the fit in the source's footprint (the configuration before D-11.16);
- ``mean`` / ``pseudo``: the fit in the replacement box's footprint (``VerifyConfig.footprint``),
  ``mean_scaled``: the posed points also stretched to it, as Target Simulation inserts them;
- ``margin<m>``: ``source``, but the shift is kept only when it improves the score by ``m``;
- ``axis<m>``: each moved axis costs ``m`` (the lowest of: no shift, the best along x only, along
  y only, the full best, each plus ``m`` per moved axis);
- ``lambda<l>``: ``mean`` with the in-footprint weight ``l`` instead of 0.3.

    cd studies/repair_quality && SIMFUSE_SHARED=/work/shared python registration_study.py            # ~10 min loaded
    cd studies/repair_quality && python registration_study.py --pairs vehicle:drone --frames 5        # a quick look
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
import warnings
from typing import Callable, Dict, List

import numpy as np
from scipy import ndimage

from simfuse.boxes import iou_3d, iou_bev
from simfuse.memory import MemoryConfig, ObjectMemory
from simfuse.gate import _verified as GV
from simfuse.gate import calibrate
from simfuse.gate import _register as R
from simfuse.repair import RepairConfig, repair_scan

import _gate_study as G  # studies/repair_quality/_gate_study.py (scripts run from this folder)
import repair_quality as RQ


def record(frames, memory, cfg: RepairConfig) -> List[dict]:
    """Per accepted pseudo object with GT: the registration's inputs and the no-shift box."""
    calls: List[tuple] = []
    real = GV.register_bev

    def spy(region, posed, dims, search):
        calls.append((np.array(region), np.array(posed), float(search)))
        return real(region, posed, dims, search)

    noreg = dataclasses.replace(cfg, gate=dataclasses.replace(cfg.gate, register=False))
    rows = []
    GV.register_bev = spy
    try:
        for scene, pl in frames:
            if pl.boxes.shape[0] == 0:
                continue
            calls.clear()
            boxes = np.asarray(pl.boxes, np.float64)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the leave-one-frame-out memories use the built-in thresholds
                q = GV.verified_query(memory, scene.points, boxes, np.asarray(scene.origin, np.float64), cfg.active_gate)
                q0 = q._replace(shift=np.zeros_like(q.shift))
                r0 = repair_scan(scene.points, pl.boxes, pl.labels, pl.scores, memory, origin=scene.origin,
                                 config=noreg, query=q0)
            cat, g, iou_b = G.categories(scene, pl)
            for a, (region, posed, search) in zip(np.nonzero(q.accepted)[0], calls):
                if g[a] < 0 or not r0.simulated[a]:
                    continue
                rows.append(dict(region=region, posed=posed, search=search, pseudo=boxes[a].copy(),
                                 src=np.asarray(memory.boxes)[q.index[a], 3:6].astype(np.float64),
                                 gt=scene.boxes[g[a]].copy(), box0=r0.boxes[a].copy(), iou_before=float(iou_b[a])))
    finally:
        GV.register_bev = real
    return rows


def _dist(posed, dims, search):
    half, n, ix, iy = R._grid(posed, dims, search)
    free = np.ones((int(n[0]), int(n[1])), bool)
    free[ix, iy] = False
    return half, n, ndimage.distance_transform_edt(free) * R._STEP


def _search(region, posed, dims, search, mask=(1.0, 1.0), lam=None):
    """(best shift, its score) of the coarse-then-fine search of ``register_bev``, restricted to
    the axes in ``mask``, with the in-footprint weight ``lam`` (None: the shipped 0.3)."""
    old = R._LAMBDA
    R._LAMBDA = old if lam is None else lam
    try:
        half, n, dist = _dist(posed, dims, search)
        coarse, fine = R._shifts(search)
        coarse, fine = coarse * mask, fine * mask
        sc = R._scores(region, dist, half, n, dims, coarse)
        if not np.isfinite(sc).any():
            return np.zeros(2), np.inf
        cand = coarse[int(np.argmin(sc))] + fine
        sc2 = R._scores(region, dist, half, n, dims, cand)
        k = int(np.argmin(sc2))
        return cand[k], float(sc2[k])
    finally:
        R._LAMBDA = old


def rules() -> Dict[str, Callable[[dict], np.ndarray]]:
    def fp(which, scaled=False, lam=None):
        def f(d):
            dims = R.footprint_dims(d["src"], d["pseudo"][3:6], which)
            posed = d["posed"] * (dims / d["src"]) if scaled else d["posed"]
            return _search(d["region"], posed, dims, d["search"], lam=lam)[0]
        return f

    def margin(m):
        def f(d):
            half, n, dist = _dist(d["posed"], d["src"], d["search"])
            t, s = _search(d["region"], d["posed"], d["src"], d["search"])
            s0 = float(R._scores(d["region"], dist, half, n, d["src"], np.zeros((1, 2)))[0])
            return t if s0 - s >= m else np.zeros(2)
        return f

    def axis(m):
        def f(d):
            half, n, dist = _dist(d["posed"], d["src"], d["search"])
            s0 = float(R._scores(d["region"], dist, half, n, d["src"], np.zeros((1, 2)))[0])
            c = [(np.zeros(2), s0, 0)] + [(*_search(d["region"], d["posed"], d["src"], d["search"], mask=mk), k)
                                          for mk, k in (((1.0, 0.0), 1), ((0.0, 1.0), 1), ((1.0, 1.0), 2))]
            return min(c, key=lambda x: x[1] + m * x[2])[0]
        return f

    out = {"none": lambda d: np.zeros(2), "source": fp("source"), "mean": fp("mean"), "pseudo": fp("pseudo"),
           "mean_scaled": fp("mean", scaled=True)}
    out.update({f"margin{m}": margin(m) for m in (0.01, 0.02, 0.05)})
    out.update({f"axis{m}": axis(m) for m in (0.005, 0.01, 0.02)})
    out.update({f"lambda{lam}": fp("mean", lam=lam) for lam in (0.5, 0.8)})
    return out


def score(rows: List[dict], rule: Callable[[dict], np.ndarray]):
    """Mean IoU_3D and IoU_BEV to GT of the no-shift boxes moved by ``rule``."""
    i3, ib = [], []
    for d in rows:
        t = np.asarray(rule(d), np.float64)
        b = d["box0"].copy()
        c, s = np.cos(d["pseudo"][6]), np.sin(d["pseudo"][6])
        b[0] += c * t[0] - s * t[1]
        b[1] += s * t[0] + c * t[1]
        i3.append(float(np.asarray(iou_3d(b[None], d["gt"][None]))[0, 0]))
        ib.append(float(np.asarray(iou_bev(b[None], d["gt"][None]))[0, 0]))
    return float(np.mean(i3)), float(np.mean(ib))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pairs", nargs="+", default=["vehicle:drone", "vehicle:quadruped", "nuscenes_hdl32:kitti_hdl64",
                                                   "nuscenes_hdl32:kitti_real"])
    ap.add_argument("--source-frames", type=int, default=60)
    ap.add_argument("--frames", type=int, default=15)
    ap.add_argument("--real-world", choices=("default", "hard"), default="default",
                    help="world of the synthetic memory for the real frames (default: D-11.7's)")
    a = ap.parse_args(argv)
    sets: Dict[str, List[dict]] = {}
    mcfg = MemoryConfig()
    t0 = time.perf_counter()
    for pair in a.pairs:
        src, tgt = pair.split(":")
        if tgt == "kitti_real":
            if RQ.SHARED is None or not (RQ.SHARED / "data").is_dir():
                print(f"skipping {pair}: ../shared/data not found (set SIMFUSE_SHARED)")
                continue
            RQ.WORLD["world"] = a.real_world
            scenes = G.real_scenes(RQ.SHARED)
            frames = G.real_frames(scenes, 0)
            syn, base, syn_scenes = RQ.source_memory(src, a.source_frames, 0, False, mcfg, with_scenes=True)
            syn = calibrate(syn, syn_scenes[:12], progress=False)
            sets[f"real, synthetic {src} memory ({a.real_world} world)"] = record(frames, syn, G.faithful(base))
            lofo = []
            for scene, pl in frames:
                mem = ObjectMemory.build(G.real_instances(scenes, skip=scene.frame_id),
                                         config=dataclasses.replace(mcfg, index="exact"), progress=False)
                lofo += record([(scene, pl)], mem, G.faithful(RepairConfig()))
            sets["real, other real cars (leave-one-frame-out)"] = lofo
            continue
        RQ.WORLD["world"] = "hard"
        memory, base, src_scenes = RQ.source_memory(src, a.source_frames, 0, False, mcfg, with_scenes=True)
        cal = calibrate(memory, src_scenes[:12], progress=False)
        for name, offset in (("selection", 200_000), ("held-out", 300_000)):
            frames = RQ.target_frames(tgt, a.frames, 0, False, offset=offset)
            sets[f"{pair} {name}"] = record(frames, cal, G.faithful(base))
        print(f"recorded {pair} ({time.perf_counter() - t0:.0f} s)", flush=True)
    rs = rules()
    print("\nmean IoU_3D to GT of accepted objects (the line below: IoU_BEV); before = the pseudo box's IoU_3D")
    print(f"{'set':<52} {'n':>4} {'before':>6} " + " ".join(f"{k:>11}" for k in rs))
    for name, rows in sets.items():
        if not rows:
            continue
        vals = {k: score(rows, f) for k, f in rs.items()}
        before = float(np.mean([d["iou_before"] for d in rows]))
        print(f"{name:<52} {len(rows):>4} {before:6.3f} " + " ".join(f"{v[0]:11.3f}" for v in vals.values()))
        print(f"{'  IoU_BEV':<52} {'':>4} {'':>6} " + " ".join(f"{v[1]:11.3f}" for v in vals.values()))
    print(f"\n{time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
