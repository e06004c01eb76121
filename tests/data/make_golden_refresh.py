"""Write ``tests/data/golden_refresh.json``: digests of seeded refreshes, first made with the code as
it stood before issue 26's restructuring (main 5bc014c; rewritten for D-25.2's in-box fix, D-25.3), so ``tests/test_golden_refresh.py`` can show
the restructured code gives the same edit stores bit for bit (issue 26, "behaviour unchanged").

Run from the repository root: ``PYTHONPATH=src python tests/data/make_golden_refresh.py``. Rewrite
the file only for a change that is *meant* to change the repair's output, and say so in
docs/decisions.md.
"""

from __future__ import annotations

import hashlib
import json
import sys
import warnings
from pathlib import Path

import numpy as np


def scenario():
    """(memory, calibrated memory, target frames): vehicle source, drone target, seeded."""
    from simfuse.io import instances_from_scenes
    from simfuse.gate import calibrate
    from simfuse.memory import MemoryConfig, ObjectMemory
    from simfuse.repair.frames import Frame
    from simfuse.synthetic import emulate_teacher, generate_scenes

    src = generate_scenes("vehicle", [50_000 + j for j in range(8)], progress=False)
    tgt = generate_scenes("drone", [7, 8, 9], progress=False)
    memory = ObjectMemory.build(list(instances_from_scenes(src)), config=MemoryConfig(), progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        calibrated = calibrate(memory, src[:6], seed=0, min_positives=3, progress=False, strict=False)
    frames = []
    for i, sc in enumerate(tgt):
        pl = emulate_teacher(sc, np.random.default_rng([0, i]))
        frames.append(Frame(sc.frame_id, sc.points, pl.boxes, pl.labels, pl.scores, sc.origin))
    return memory, calibrated, frames


def configs():
    """name -> RepairConfig, spelled with the pre-issue-26 API (string gate)."""
    from simfuse.repair import RepairConfig
    from simfuse.repair._clear import ClearReplacement
    from simfuse.simulation import simulation_preset
    from simfuse.simulation.view_filters import Visibility

    return {
        "default": RepairConfig(),
        "paper": RepairConfig.paper(),
        "paper_preset": RepairConfig.paper(simulation=simulation_preset("vehicle", "drone")),
        "default_clear_visibility": RepairConfig(clear_replacement=ClearReplacement(), visibility=Visibility()),
    }


def digest(res) -> dict:
    """sha256 of every ScanEdit field and every repaired label array, frame by frame."""
    h = hashlib.sha256()
    n = 0
    for fid in res.store:
        edit = res.store[fid]
        for name, a in zip(type(edit)._fields, edit):
            if a is None:  # an optional field (clear_regions off): its absence is part of the result
                h.update(f"{fid}/{name}/None".encode())
                continue
            a = np.ascontiguousarray(a)
            assert a.dtype != object, name
            h.update(f"{fid}/{name}/{a.dtype.str}/{a.shape}".encode())
            h.update(a.tobytes())
        lab = res.labels[fid]
        for name in ("boxes", "labels", "scores", "simulated"):
            a = np.ascontiguousarray(getattr(lab, name))
            h.update(f"{fid}/label.{name}/{a.dtype.str}/{a.shape}".encode())
            h.update(a.tobytes())
        n += int(np.asarray(lab.simulated).sum())
    return {"sha256": h.hexdigest(), "simulated": n}


def run_all() -> dict:
    from simfuse.repair.frames import repair_frames

    memory, calibrated, frames = scenario()
    out = {}
    for name, cfg in configs().items():
        mem = calibrated if name.startswith("default") else memory
        res = repair_frames(frames, mem, config=cfg, refresh_id="golden", progress=False)
        out[name] = digest(res)
    cal = calibrated.calibration
    # the fitted numbers only (repr of floats round-trips exactly), not the config signatures
    fitted = {k: getattr(cal, k) for k in ("thresholds", "counts", "rates", "inherited", "logistic",
                                            "logistic_rates", "n_frames")}
    out["calibration"] = hashlib.sha256(repr(sorted(fitted.items())).encode()).hexdigest()
    return out


if __name__ == "__main__":
    got = run_all()
    path = Path(__file__).with_name("golden_refresh.json")
    path.write_text(json.dumps(got, indent=2, sort_keys=True) + "\n")
    json.dump(got, sys.stdout, indent=2)
