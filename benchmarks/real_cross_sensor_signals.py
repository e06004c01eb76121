"""The verified gate's signals on the real cross-sensor pseudo objects (issue 25, docs/decisions.md D-25.10).

For one direction of ``benchmarks/real_cross_sensor.py`` (same memory, calibration, teacher and
seed), every pseudo object's category (well-localised / poorly localised / false positive), the
default gate's decision and its signals (``VerifiedGate.query``: coverage, free space, cosine,
support), the size ratio ``max |log(dims_entry / dims_pseudo)|`` to the chosen entry, the pseudo
box's dims and ``simfuse.gate.overflow_share`` at each ``--gaps``. Prints the medians per category
and decision, then the accepted rows a ``max_overflow`` limit keeps (``--limits``).

    cd /work/wt/<branch> && SIMFUSE_SHARED=/work/shared PYTHONPATH=src:. nice -n 10 python benchmarks/real_cross_sensor_signals.py
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from simfuse.boxes import iou_3d  # noqa: E402
from simfuse.gate import VerifiedGate, calibrate, overflow_share  # noqa: E402
from simfuse.io import instances_from_scenes  # noqa: E402
from simfuse.memory import ObjectMemory  # noqa: E402
from simfuse.synthetic import emulate_teacher  # noqa: E402

from benchmarks import real_cross_sensor as rcs  # noqa: E402


def rows_of(src: str, tgt: str, seed: int, gaps, progress: bool):
    sets = {"kitti": rcs.kitti_scenes, "aimotive": rcs.aimotive_scenes}
    source, target = sets[src](rcs.SHARED), sets[tgt](rcs.SHARED)
    memory = ObjectMemory.build(instances_from_scenes(source), progress=progress)
    memory = calibrate(memory, source, seed=seed, progress=progress)  # as the benchmark: source labels only
    mb = np.asarray(memory.boxes)
    gate, rows = VerifiedGate(), []
    for i, s in enumerate(target):
        pl = emulate_teacher(s, seed=seed + i, config=rcs.TEACHER)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = gate.query(memory, s.points, pl.boxes, origin=s.origin)
        shares = {g: overflow_share(s.points, pl.boxes, gate.ground_margin, gap=g) for g in gaps}
        for q in range(pl.boxes.shape[0]):
            b, gi, e = pl.boxes[q], int(pl.gt_index[q]), int(m.index[q])
            iou = float(np.asarray(iou_3d(b[None], s.boxes[gi][None]))[0, 0]) if gi >= 0 else 0.0
            rows.append(dict(cat=("well" if iou >= 0.5 else "poor") if gi >= 0 else "fp", acc=bool(m.accepted[q]),
                             cov=float(m.coverage[q]), fs=float(m.free_space[q]), cos=float(m.similarity[q]),
                             sup=int(m.support[q]), ratio=float(np.abs(np.log(mb[e, 3:6] / b[3:6])).max()) if e >= 0
                             else np.nan, dims=b[3:6], share={g: float(shares[g][q]) for g in gaps}))
    spread = np.log(mb[:, 3:6]).std(0)
    return rows, spread, np.median(mb[:, 3:6], 0), memory.calibration.thresholds


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--direction", default=rcs.SELECTION, choices=rcs.DIRECTIONS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gaps", type=float, nargs="+", default=[0.0, 0.3])
    ap.add_argument("--limits", type=float, nargs="+", default=[0.01, 0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0])
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    if not (rcs.SHARED / "data" / "kitti_tiny30").is_dir() or not (rcs.SHARED / "data" / "aimotive_pandar64").is_dir():
        print(f"real_cross_sensor_signals: the real sets are not under {rcs.SHARED / 'data'} (set SIMFUSE_SHARED)",
              file=sys.stderr)
        return 2
    for g in a.gaps:
        try:
            VerifiedGate(max_overflow=1.0, overflow_gap=g)
        except ValueError as e:
            ap.error(f"--gaps: {e}")
    src, tgt = a.direction.split(":")
    rows, spread, med, thr = rows_of(src, tgt, a.seed, a.gaps, not a.no_progress)
    print(f"{a.direction}: calibrated thresholds {thr}; source dims log sd {spread.round(3)}, median {med.round(2)} m")
    for cat in ("well", "poor", "fp"):
        for acc in (True, False):
            r = [x for x in rows if x["cat"] == cat and x["acc"] == acc]
            if not r:
                continue
            def med_of(k):  # nan where no row has the value (no entry chosen: no size ratio)
                v = np.asarray([x[k] for x in r], float)
                return round(float(np.median(v[np.isfinite(v)])), 3) if np.isfinite(v).any() else float("nan")
            sh = "  ".join(f"share@gap{g} {np.median([x['share'][g] for x in r]):.3f} "
                           f"(min {min(x['share'][g] for x in r):.3f}, max {max(x['share'][g] for x in r):.3f})"
                           for g in a.gaps)
            print(f"  {cat:<5} accepted={acc!s:<5} n={len(r):3d}  coverage {med_of('cov')}  free space {med_of('fs')}  "
                  f"cosine {med_of('cos')}  support {med_of('sup')}  size ratio {med_of('ratio')}  "
                  f"dims {np.median([x['dims'] for x in r], 0).round(2)}  {sh}")
    acc = [x for x in rows if x["acc"]]
    for g in a.gaps:
        for t in a.limits:
            keep = [x for x in acc if x["share"][g] <= t]
            n = {c: sum(x["cat"] == c for x in keep) for c in ("well", "poor", "fp")}
            print(f"  gap {g} max_overflow {t}: kept well/poor/fp {n['well']}/{n['poor']}/{n['fp']}  "
                  f"fp share {n['fp'] / max(len(keep), 1):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
