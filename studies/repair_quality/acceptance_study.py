"""What limits the verified gate's acceptance (docs/decisions.md D-11.13), on the harder world.

Per pair: a memory from source scenes; the gate's signals with thresholds off for (a) source-only
calibration queries (``ObjectMemory.calibrate``'s positives, mis-localised and background
negatives) and (b) the teacher's pseudo objects on held-out target frames (seeds 300,000+). Then,
on the held-out objects, accept rates well / poor / FP of

- the per-bin thresholds (the D-11.2 rule) and the per-bin logistic model (``rule="logistic"``),
  both fitted on the source queries exactly as ``calibrate`` fits them;
- an in-sample **upper bound**: one logistic model on every signal (coverage, free space, cosine,
  top-1 cosine, log support, size ratio, registration offset, support bin) fitted on the held-out
  target labels themselves, at 70 / 80 / 85 % well-localised acceptance;
- the share of well-localised objects that have a verified candidate at all (the ceiling);
- which clutter kinds the accepted false positives sit on.

    python studies/repair_quality/acceptance_study.py --pairs vehicle:drone --source-frames 60 --frames 60
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
import warnings

import numpy as np

from simfuse.boxes import iou_3d
from simfuse.descriptor import encode_crops
from simfuse.io import instances_from_scenes, iter_openpcdet_gt_database, write_openpcdet_gt_database
from simfuse.gate import VerifyConfig
from simfuse.memory import MemoryConfig, ObjectMemory
from simfuse.gate import _calibrate as C
from simfuse.gate._verified import verified_query
from simfuse.gate._logistic import features, fit_bin_logistic, fit_logistic, logistic_scores
from simfuse.synthetic import CLUTTER_KINDS, emulate_teacher, generate_scenes

import _gate_study as G  # studies/repair_quality/_gate_study.py (scripts run from this folder)


def _memory(source: str, n: int):
    scenes = generate_scenes(source, list(range(n)), progress=False, world="hard")
    if source == "nuscenes_hdl32":
        with tempfile.TemporaryDirectory() as tmp:
            pkl = write_openpcdet_gt_database(scenes, tmp, dataset="nuscenes")
            inst = list(iter_openpcdet_gt_database(pkl, tmp, num_point_features=5))
    else:
        inst = list(instances_from_scenes(scenes))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return ObjectMemory.build(inst, config=MemoryConfig(), progress=False), scenes


def _signals(res, boxes, mboxes) -> dict:
    ok = res.index >= 0
    sdims = mboxes[np.maximum(res.index, 0), 3:6]
    return {"cov": np.asarray(res.coverage, np.float64), "fs": np.asarray(res.free_space, np.float64),
            "cos": np.where(ok, res.similarity, -1.0), "top1": np.asarray(res.top1_similarity, np.float64),
            "sup": np.asarray(res.support), "valid": ok & (res.coverage > 0) & (res.label > 0),
            "size": np.where(ok, np.abs(np.log(sdims / boxes[:, 3:6])).max(axis=1), 0.25),
            "shift": np.hypot(*np.asarray(res.shift).T)}


def _cat(parts):
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def collect(source: str, target: str, n_src: int, n_cal: int, n_held: int):
    memory, scenes = _memory(source, n_src)
    mboxes = np.asarray(memory.boxes)
    cfg = VerifyConfig()
    open_cfg = dataclasses.replace(cfg, thresholds=((-1.0, 1.0, -1.0),) * cfg.n_bins)  # registration on
    rng = np.random.default_rng(0)
    dims = np.median(mboxes[:, 3:6], axis=0)
    uniq, groups = np.unique(np.asarray(memory.frame_ids), return_inverse=True)
    group = {str(u): g for g, u in enumerate(uniq)}
    cal = []
    for s in scenes[:n_cal]:
        pos, mis, bg = C._queries(s.points, s.boxes, dims, rng, cfg.ground_margin, 8)
        q = np.concatenate([pos, mis, bg])
        if q.shape[0] == 0:
            continue
        enc = encode_crops(s.points, q, origin=s.origin, config=memory.config.descriptor)
        sr = C._excluded_search(memory, np.asarray(enc.descriptors), np.asarray(enc.valid, bool),
                                group.get(str(s.frame_id), -1), groups.astype(np.int64), cfg.pool)
        d = _signals(verified_query(memory, s.points, q, s.origin, open_cfg, search=sr), q, mboxes)
        d["pos"] = np.r_[np.ones(len(pos), bool), np.zeros(len(mis) + len(bg), bool)]
        cal.append(d)
    held = []
    for i, s in enumerate(generate_scenes(target, list(range(300_000, 300_000 + n_held)), progress=False,
                                          world="hard")):
        pl = emulate_teacher(s, seed=i)
        if pl.boxes.shape[0] == 0:
            continue
        d = _signals(verified_query(memory, s.points, pl.boxes, s.origin, open_cfg), pl.boxes, mboxes)
        d["cat"] = G.categories(s, pl)[0]
        kind = np.full(pl.boxes.shape[0], "-", object)
        for j in np.nonzero(pl.gt_index < 0)[0]:
            if s.clutter_boxes.shape[0]:
                dist = np.hypot(*(s.clutter_boxes[:, :2] - pl.boxes[j, :2]).T)
                if dist.min() < 3.0 and s.clutter_kinds[dist.argmin()] >= 0:
                    kind[j] = CLUTTER_KINDS[s.clutter_kinds[dist.argmin()]]
        d["kind"] = kind
        held.append(d)
    return _cat(cal), _cat(held), cfg


def rates(acc, cat):
    return tuple(round(float(acc[cat == c].mean()), 3) for c in ("well", "poor", "fp"))


def study(cal, held, cfg, w=0.5) -> dict:
    bc, bh = cfg.bin_of(cal["sup"]), cfg.bin_of(held["sup"])
    xc = features(cal["cov"], cal["fs"], cal["cos"], cal["top1"], cal["sup"])
    xh = features(held["cov"], held["fs"], held["cos"], held["top1"], held["sup"])
    thr = np.zeros(len(bh), bool)
    lg = np.zeros(len(bh), bool)
    fitted = [b for b in range(cfg.n_bins) if (cal["pos"] & cal["valid"] & (bc == b)).sum() >= 20]
    for b in range(cfg.n_bins):
        src = b if b in fitted else min(fitted, key=lambda c: (abs(c - b), -c))
        m = bc == src
        t = C._fit_bin(cal["cov"][m], cal["fs"][m], cal["cos"][m], cal["pos"][m], w)
        row = fit_bin_logistic(xc[m], cal["pos"][m], cal["valid"][m], w)
        mh = bh == b
        thr[mh] = held["valid"][mh] & C._accept(held["cov"][mh], held["fs"][mh], held["cos"][mh], t)
        lg[mh] = held["valid"][mh] & (logistic_scores(np.asarray(row), xh[mh]) >= row[-1])
    out = {"n": {c: int((held["cat"] == c).sum()) for c in ("well", "poor", "fp")},
           "thresholds": rates(thr, held["cat"]), "logistic": rates(lg, held["cat"]),
           "well_with_verified_candidate": round(float(held["valid"][held["cat"] == "well"].mean()), 3)}
    # the in-sample upper bound on the held-out labels
    xa = np.c_[xh, held["size"] * 4, held["shift"], np.eye(cfg.n_bins)[bh]]
    well = held["cat"] == "well"
    v = held["valid"]
    beta = fit_logistic(xa[v], well[v], lam=0.1)
    s = np.where(v, beta[0] + xa @ beta[1:], -np.inf)
    out["upper_bound"] = {}
    for target in (0.7, 0.8, 0.85):
        if target < out["well_with_verified_candidate"]:
            t = np.quantile(s[well], 1 - target)
            out["upper_bound"][target] = rates(s >= t, held["cat"])
    fp = held["cat"] == "fp"
    out["fp_kinds_accepted_by_thresholds"] = {
        k: (int((thr & fp & (held["kind"] == k)).sum()), int((fp & (held["kind"] == k)).sum()))
        for k in sorted(set(held["kind"][fp]))}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pairs", nargs="+", default=["vehicle:drone", "vehicle:quadruped", "nuscenes_hdl32:kitti_hdl64"])
    ap.add_argument("--source-frames", type=int, default=60)
    ap.add_argument("--cal-frames", type=int, default=None, help="source frames queried (default: all)")
    ap.add_argument("--frames", type=int, default=60, help="held-out target frames")
    a = ap.parse_args(argv)
    for pair in a.pairs:
        src, tgt = pair.split(":")
        t0 = time.perf_counter()
        cal, held, cfg = collect(src, tgt, a.source_frames, a.cal_frames or a.source_frames, a.frames)
        r = study(cal, held, cfg)
        print(f"\n== {pair}: held-out {r['n']}, {time.perf_counter() - t0:.0f} s")
        print(f"  accept well/poor/fp  thresholds {r['thresholds']}  logistic {r['logistic']}")
        print(f"  well-localised with a verified candidate (the ceiling): {r['well_with_verified_candidate']}")
        for k, v in r["upper_bound"].items():
            print(f"  upper bound (in-sample on target labels, all signals) at well={k}: {v}")
        print("  false positives accepted by the thresholds, by clutter kind (accepted, all): "
              + ", ".join(f"{k} {a_}/{n}" for k, (a_, n) in r["fp_kinds_accepted_by_thresholds"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
