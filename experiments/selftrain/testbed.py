"""The testbed acceptance of issue 22, one command: does the synthetic testbed reproduce the field's
baseline behaviour *before* any Target Simulation number is read?

    python -m experiments.selftrain.testbed [--tiny] [--seeds 0 1 2] [--transfers nusc_kitti vehicle_drone]
        [--out experiments/selftrain/results] [--cache out/selftrain/cache] [--threads 1]
    python -m experiments.selftrain.testbed --from RUN.json [RUN2.json ...]   # the table of finished runs

Transfers (:data:`TRANSFERS`), all on the ``"field"`` world (cars out to >= 70 m; the detector sees
+-51.2 m, :func:`testbed_config`):

- ``nusc_kitti``: nuScenes-like (HDL-32, nuScenes car sizes) -> KITTI-like (HDL-64, KITTI car sizes),
  ``simfuse.synthetic.car_sizes``; rows source-only, SN, ROS, ST3D, ST3D (ROS pre-training: ST3D as
  its paper runs it, D-22.22), ST3D (w/ SN), target-supervised and the equal-epochs control;
- ``waymo_kitti``: Waymo-like (``waymo_top64``, Waymo car sizes) -> KITTI-like, the same rows (the
  second size-shifted pair issue 22 asks for; the largest residual, -0.91 / -0.49 / -0.26 m);
- ``vehicle_drone``: Pi3DET vehicle -> the Pi3DET-faithful drone preset (``drone_pi3det``), same car
  sizes; rows source-only, ST3D, target-supervised and the control.
- ``vehicle_drone_sf``, ``vehicle_quadruped_sf``: the same platforms (and ``quadruped_pi3det``), every
  scan in its sensor's own tilted frame (``SensorConfig.frame="sensor"``), as Pi3DET's frames come
  (docs/decisions.md D-22.31); the same rows.

Every source model (plain, SN, ROS) is trained to the best held-out *source* AP_3D@0.7 over a
cosine schedule (the convergence curve is in the JSON) and cached by its full key
(:mod:`experiments.selftrain.source`). The acceptance (:func:`acceptance`, targets from the issue),
paired by seed, mean ± standard error of the per-seed differences:

1. every size-shifted transfer: SN − source-only at AP_3D@0.7 > 0;
2. every size-shifted transfer (the issue names nuScenes -> KITTI; Waymo -> KITTI is held to the
   same rule): ST3D − source-only >= +5 AP_3D@0.7, and ST3D closes >= 40 % of the
   source-only -> target-supervised gap at AP_3D@0.7 -- ST3D with its ROS pre-training when that row
   ran (``st3d_ros``, ST3D's own recipe; D-22.22), plain ST3D otherwise;
3. every transfer: |control − source-only| at AP_3D@0.7 within one standard error of
   source-only's seed mean (the source model is converged);
4. Vehicle -> Drone (both frames): ST3D − source-only >= +3 AP_3D@0.7.

``--st3d-cal`` adds the row ``st3d_cal`` to every transfer: ST3D with its band calibrated on the
source-only model's held-out *labelled source* detections (docs/decisions.md D-22.20), reported as
ST3D (cal) − source-only and ST3D (cal) − ST3D, paired by seed, without a target; the calibrated
band per seed is in the JSON (``st3d_band_calibration``) and the .md. ``--skip target_sup
source_cont`` leaves the target-supervised row and the control out (a shorter run; their checks go).

No Target Simulation row runs here (issue 22: never tune the testbed toward TS). Writes
``<out>/testbed_<UTC time>_<size>[_<transfers>].json`` and ``.md`` (never an existing name).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch

import simfuse
from simfuse.synthetic import sensor_preset

from .ablation import format_tables, run_ablation
from .config import DetectorConfig, RunConfig, tiny_config
from .objscale import size_shifted_worlds
from .refresh import ALL_ARMS
from .source import code_fingerprint
from .targets import paired

__all__ = ["TRANSFERS", "WORLD", "testbed_config", "testbed_tiny_config", "acceptance", "format_acceptance",
           "run_testbed", "OPTIONAL_ROWS", "merge_seeds", "format_report", "SN_MIN_GAIN", "ST3D_MIN_GAIN", "ST3D_GAP_SHARE", "DRONE_ST3D_MIN_GAIN", "main"]

WORLD = "field"
"""The world of both transfers (``simfuse.synthetic.WORLD_PRESETS["field"]``: cars out to >= 70 m)."""
SN_MIN_GAIN = 0.0
ST3D_MIN_GAIN = 5.0
ST3D_GAP_SHARE = 0.40
DRONE_ST3D_MIN_GAIN = 3.0
KEY = "3d@0.7"

TRANSFERS: Dict[str, Dict[str, Any]] = {
    "nusc_kitti": {"source": "nuscenes_hdl32", "target": "kitti_hdl64", "size_shift": True,
                   "baselines": ("sn", "ros"), "arms": ("st3d", "st3d_ros", "st3d_sn"), "label": "nuScenes-like → KITTI-like"},
    "waymo_kitti": {"source": "waymo_top64", "target": "kitti_hdl64", "size_shift": True,
                    "baselines": ("sn", "ros"), "arms": ("st3d", "st3d_ros", "st3d_sn"), "label": "Waymo-like → KITTI-like"},
    "vehicle_drone": {"source": "vehicle", "target": "drone_pi3det", "size_shift": False, "baselines": (),
                      "arms": ("st3d",), "label": "Vehicle → Drone (Pi3DET)"},
    # D-22.31: both platforms record in their own tilted frame, as Pi3DET's frames are (the same
    # scenes as vehicle_drone / the quadruped, turned by each sweep's attitude)
    "vehicle_drone_sf": {"source": "vehicle", "target": "drone_pi3det", "size_shift": False, "baselines": (),
                         "arms": ("st3d",), "frame": "sensor", "label": "Vehicle → Drone (Pi3DET, sensor frames)"},
    "vehicle_quadruped_sf": {"source": "vehicle", "target": "quadruped_pi3det", "size_shift": False, "baselines": (),
                             "arms": ("st3d",), "frame": "sensor",
                             "label": "Vehicle → Quadruped (Pi3DET, sensor frames)"},
}
"""The acceptance's transfers: sensor presets, size shift, the baseline rows and the arms."""


def testbed_config() -> RunConfig:
    """The testbed size (issue 22). The detector sees +-51.2 m with 0.64 m pillars (160 x 160; one
    epoch of 16 nuScenes-like scans cost 0.12 s/scan vs 0.08 at the old +-28.8 m / 0.4 m and 0.39 at
    +-51.2 m / 0.4 m, measured on the shared cores: D-22.13) and proposes 160 boxes per scan (the
    recalibrated field world puts 42-109 cars per scan inside the grid, 10 KITTI-like scenes; the
    measured run had 96 on the first field world, ~52 cars per scan, D-22.16); 60 labelled source scans, 20 held-out
    source scans, 60 unlabelled target scans; source models train 80 epochs (1200 steps of 4; 40 left the
    Vehicle → Drone control +0.7 AP above source-only, 80 brings it within source-only's s.e., D-22.17) with a
    held-out source evaluation every 2 (D-22.10); the target test grows from 40 scenes until every
    point-support bin holds >= 100 GT cars. Sized so that three seeds of both transfers fit about
    an hour of the shared two cores (D-22.16)."""
    det = DetectorConfig(grid_range=51.2, cell=0.64, rois_test=160)
    return RunConfig(detector=det, n_source_train=60, n_source_test=20, n_target_train=60, n_target_test=40,
                     source_epochs=80, source_val_every=2, min_test_gt_per_bin=100, max_target_test=300)


def testbed_tiny_config() -> RunConfig:
    """``--tiny``: the whole command in about a minute (numbers mean nothing); the testbed detector,
    a curve point every epoch."""
    return tiny_config().replace(detector=testbed_config().detector, source_epochs=2, source_val_every=1, seeds=(0, 1))


def _ap(runs: List[Dict[str, Any]], k: str = KEY) -> List[float]:
    return [float(r["ap"][k]) for r in runs]


def _se(v: Sequence[float]) -> float:
    a = np.asarray(v, float)
    return float(a.std(ddof=1) / math.sqrt(a.size)) if a.size > 1 else float("nan")


def acceptance(results: Dict[str, Dict[str, Any]]) -> Dict[str, Any]:
    """The acceptance checks of the module docstring for the transfers present in ``results``
    (``{transfer key: run_ablation result}``); a check whose rows are missing is left out."""
    out: Dict[str, Any] = {"key": KEY, "checks": []}

    def add(transfer, name, target, value, met, **extra):
        out["checks"].append({"transfer": transfer, "check": name, "target": target, "value": value, "met": met, **extra})

    for t, res in results.items():
        ps = res["per_seed"]
        so = ps.get("source_only")
        if not so:
            continue
        se_so = _se(_ap(so))
        if "source_cont" in ps:
            d = paired(_ap(so), _ap(ps["source_cont"]))
            add(t, "control − source-only", f"within ± s.e. of source-only ({se_so:.2f})", d,
                bool(math.isfinite(se_so) and abs(d["mean"]) <= se_so), se_source_only=se_so,
                at_0_5=paired(_ap(so, "3d@0.5"), _ap(ps["source_cont"], "3d@0.5")))
        shifted = TRANSFERS.get(t, {}).get("size_shift", False)
        if shifted and "sn" in ps:
            d = paired(_ap(so), _ap(ps["sn"]))
            add(t, "SN − source-only", f"> {SN_MIN_GAIN:g}", d, bool(d["mean"] > SN_MIN_GAIN))
        if "ros" in ps:
            add(t, "ROS − source-only", "(reported)", paired(_ap(so), _ap(ps["ros"])), None)
        # On nuScenes -> KITTI the checked ST3D is ST3D as its paper runs it: ROS pre-training, then
        # self-training (D-22.22); plain ST3D from the source-only model is then reported beside it.
        st3d_row = "st3d_ros" if shifted and "st3d_ros" in ps else "st3d"
        if st3d_row in ps:
            d = paired(_ap(so), _ap(ps[st3d_row]))
            # the issue sets +3 for the drone; the quadruped's ST3D row is reported only
            drone = "drone" in str(TRANSFERS.get(t, {}).get("target", ""))
            need = ST3D_MIN_GAIN if shifted else DRONE_ST3D_MIN_GAIN if drone else None
            name = "ST3D (ROS pre-training) − source-only" if st3d_row == "st3d_ros" else "ST3D − source-only"
            add(t, name, "(reported)" if need is None else f"≥ +{need:g}", d,
                None if need is None else bool(d["mean"] >= need))
            if "target_sup" in ps:
                gap = float(np.mean(_ap(ps["target_sup"])) - np.mean(_ap(so)))
                share = d["mean"] / gap if gap > 0 else None
                add(t, ("ST3D (ROS pre-training)" if st3d_row == "st3d_ros" else "ST3D")
                    + " share of the source-only → target-supervised gap",
                    f"≥ {ST3D_GAP_SHARE:.0%}" if shifted else "(reported)",
                    {"mean": share, "gap": gap, "gain": d["mean"]},
                    (None if share is None else bool(share >= ST3D_GAP_SHARE)) if shifted else None)
        if st3d_row == "st3d_ros" and "st3d" in ps:
            add(t, "ST3D (no ROS pre-training) − source-only", "(reported)", paired(_ap(so), _ap(ps["st3d"])), None)
        if "st3d_cal" in ps:
            add(t, "ST3D (band calibrated on source) − source-only", "(reported)", paired(_ap(so), _ap(ps["st3d_cal"])), None)
            if "st3d" in ps:
                add(t, "ST3D (band calibrated on source) − ST3D", "(reported)", paired(_ap(ps["st3d"]), _ap(ps["st3d_cal"])), None)
        if "st3d_sn" in ps:
            add(t, "ST3D (w/ SN) − source-only", "(reported)", paired(_ap(so), _ap(ps["st3d_sn"])), None)
        bins = res.get("target_test", {}).get("gt_per_bin")
        if bins:
            add(t, "GT per point-support bin of the target test", "≥ 100 each", {"mean": min(bins.values()), **bins},
                bool(min(bins.values()) >= 100))
    return out


def _fmt(v: Dict[str, Any]) -> str:
    if v.get("mean") is None:
        return "n/a"
    if "se" in v:
        se = v["se"]
        return f"{v['mean']:+.2f} ± {se:.2f}" if math.isfinite(se) else f"{v['mean']:+.2f} (1 seed)"
    if "gap" in v:
        return f"{100 * v['mean']:.0f} % ({v['gain']:+.2f} of {v['gap']:+.2f})"
    return ", ".join(f"{k} {v[k]}" for k in v if k != "mean")


def format_acceptance(acc: Dict[str, Any], labels: Dict[str, str]) -> str:
    """Markdown table of :func:`acceptance`."""
    lines = [f"AP_3D@0.7 (official KITTI protocol, R40), paired by seed: mean ± standard error of the per-seed differences.",
             "", "| Transfer | Check | Value | Target | Met |", "|---|---|--:|---|:-:|"]
    for c in acc["checks"]:
        met = "n/a" if c["met"] is None else ("**yes**" if c["met"] else "no")
        lines.append(f"| {labels.get(c['transfer'], c['transfer'])} | {c['check']} | {_fmt(c['value'])} | {c['target']} | {met} |")
    return "\n".join(lines) + "\n"


def _summary_rows(results: Dict[str, Dict[str, Any]], labels: Dict[str, str]) -> str:
    lines = ["| Transfer | Row | AP_3D@0.7 | AP_3D@0.5 | AP_BEV@0.7 | AP_BEV@0.5 | seeds |", "|---|---|--:|--:|--:|--:|--:|"]
    for t, res in results.items():
        for row in res["rows"]:
            runs = res["per_seed"].get(row) or []
            if not runs:
                continue
            cells = []
            for k in ("3d@0.7", "3d@0.5", "bev@0.7", "bev@0.5"):
                v = np.asarray(_ap(runs, k))
                cells.append(f"{v.mean():.1f} ± {v.std(ddof=1) if v.size > 1 else 0.0:.1f}")
            lines.append(f"| {labels.get(t, t)} | {res['row_labels'].get(row, row)} | " + " | ".join(cells) + f" | {len(runs)} |")
    return "\n".join(lines) + "\n"


def _curves(results: Dict[str, Dict[str, Any]], labels: Dict[str, str]) -> str:
    lines = ["| Transfer | Source model | seed | best epoch | held-out source AP_3D@0.7 by epoch |", "|---|---|--:|--:|---|"]
    for t, res in results.items():
        for kind, sm in res.get("source_models", {}).items():
            for i, (curve, best) in enumerate(zip(sm["curve"], sm["best_epoch"])):
                pts = " ".join(f"{c['epoch']}:{c['ap']['3d@0.7']:.1f}" for c in curve)
                lines.append(f"| {labels.get(t, t)} | {kind} | {res['config']['seeds'][i]} | {best} | {pts} |")
    return "\n".join(lines) + "\n"


class _Load:
    """The machine's 1-minute load average sampled at every log line (what the wall times ran under)."""

    def __init__(self) -> None:
        self.samples: List[float] = []

    def __call__(self) -> None:
        self.samples.append(os.getloadavg()[0])

    def summary(self) -> Dict[str, Any]:
        a = np.asarray(self.samples or [os.getloadavg()[0]])
        return {"min": float(a.min()), "mean": float(a.mean()), "max": float(a.max()), "n": int(a.size)}


OPTIONAL_ROWS = ("target_sup", "source_cont")
"""Rows every transfer runs unless ``skip`` names them (the target-supervised row, the control)."""


def run_testbed(transfers: Sequence[str], run: RunConfig, *, out_dir: Path, cache_dir: Optional[Path],
                skip: Sequence[str] = (), log=print, st3d_cal: bool = False) -> Dict[str, Any]:
    """Run the named :data:`TRANSFERS` with ``run`` (without the baseline rows / arms / rows of
    :data:`OPTIONAL_ROWS` in ``skip``; ``st3d_cal``: also the ``st3d_cal`` arm, D-22.20);
    returns ``{"transfers": {key: result}, "acceptance": ..., "wall_s": ..., "load_1min": ...}``."""
    bad = [t for t in transfers if t not in TRANSFERS]
    if bad:
        raise ValueError(f"transfers: expected names of {list(TRANSFERS)}, got {bad}")
    load = _Load()

    def logl(msg: str) -> None:
        load()
        log(msg)
    results: Dict[str, Dict[str, Any]] = {}
    walls: Dict[str, float] = {}
    for t in transfers:
        spec = TRANSFERS[t]
        src_w = tgt_w = size_res = None
        if spec["size_shift"]:
            src_w, tgt_w, size_res = size_shifted_worlds(WORLD, spec["source"], spec["target"])
        arms = tuple(spec["arms"]) + (("st3d_cal",) if st3d_cal else ())
        runs = [(k, ALL_ARMS[k], simfuse.CMLRConfig()) for k in arms if k not in skip]
        t0 = time.perf_counter()
        logl(f"== {t}: {spec['source']} -> {spec['target']} ({WORLD} world{', size-shifted' if spec['size_shift'] else ''})")
        frame = spec.get("frame", "level")
        src, tgt = ((spec["source"], spec["target"]) if frame == "level" else
                    (sensor_preset(spec["source"], frame=frame), sensor_preset(spec["target"], frame=frame)))
        res = run_ablation(src, tgt, run, out_dir=out_dir / "ckpt_testbed", runs=runs,
                           ckpt_tag="" if frame == "level" else "-sf",
                           target_sup="target_sup" not in skip, world=WORLD, source_continue="source_cont" not in skip, source_world=src_w, target_world=tgt_w,
                           baselines=[b for b in spec["baselines"] if b not in skip], size_res=None if size_res is None else list(size_res),
                           cache_dir=cache_dir, log=logl)
        res["source_label"], res["target_label"] = spec["label"].split(" → ")
        walls[t] = time.perf_counter() - t0
        results[t] = res
    labels = {t: TRANSFERS[t]["label"] for t in results}
    return {"transfers": results, "acceptance": acceptance(results), "labels": labels, "wall_s": walls,
            "load_1min": load.summary()}


def merge_seeds(parts: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
    """One transfer's results of runs with disjoint seeds (e.g. one process per seed) as one result:
    per-seed rows, refresh logs, source-model curves and timings concatenated in the order given,
    summary and gap checks recomputed. ValueError when the runs differ in rows, in the target-test
    scenes or in anything of the config but the seeds, or share a seed."""
    from .report import gap_check, summarize

    first = parts[0]
    seeds: List[int] = []
    for r in parts:
        cfg = {k: v for k, v in r["config"].items() if k != "seeds"}
        if cfg != {k: v for k, v in first["config"].items() if k != "seeds"}:
            raise ValueError("merge_seeds: runs with different configs (other than the seeds)")
        if r["rows"] != first["rows"] or r.get("target_test") != first.get("target_test"):
            raise ValueError("merge_seeds: runs with different rows or target-test scenes")
        if set(seeds) & set(r["config"]["seeds"]):
            raise ValueError(f"merge_seeds: seed(s) {sorted(set(seeds) & set(r['config']['seeds']))} in two runs")
        seeds += list(r["config"]["seeds"])
    out = dict(first)
    out["config"] = {**first["config"], "seeds": seeds}
    out["per_seed"] = {row: [x for r in parts for x in r["per_seed"][row]] for row in first["per_seed"]}
    out["refresh"] = {row: [x for r in parts for x in r["refresh"].get(row, [])] for row in first.get("refresh", {})}
    out["source_models"] = {k: {**v, **{f: [x for r in parts for x in r["source_models"][k][f]]
                                        for f in ("curve", "best_epoch", "cache")}}
                            for k, v in first.get("source_models", {}).items()}
    out["source_only_on_source"] = [x for r in parts for x in r.get("source_only_on_source", [])]
    out["st3d_band_calibration"] = [x for r in parts for x in r.get("st3d_band_calibration", [])]
    out["timings_s"] = {k: ([x for r in parts for x in r["timings_s"][k]] if isinstance(v, list)
                            else sum(float(r["timings_s"][k]) for r in parts))
                        for k, v in first["timings_s"].items()}
    out["summary"] = summarize(out["per_seed"])
    for key in ("gap", "gap_vs_source_cont", "gap_oracle"):
        out.pop(key, None)
    if "target_sup" in out["summary"]:
        out["gap"] = gap_check(out["summary"])
        if "source_cont" in out["summary"]:
            out["gap_vs_source_cont"] = gap_check(out["summary"], base="source_cont")
    return out


def _unique_stem(out: Path, stem: str) -> str:
    s, i = stem, 1
    while (out / f"{s}.json").exists() or (out / f"{s}.md").exists():
        i += 1
        s = f"{stem}_{i}"
    return s


def _write_new(path: Path, text: str) -> None:
    """Write ``text`` to a file that must not exist yet (exclusive create, then rename into place)."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    try:
        os.link(tmp, path)  # fails when the name exists: an old result is never overwritten
    finally:
        tmp.unlink()


def _bands(results: Dict[str, Dict[str, Any]], labels: Dict[str, str]) -> str:
    lines = ["| Transfer | seed | neg_thresh | pos_thresh | source detections | reached (pos, neg) |", "|---|--:|--:|--:|--:|---|"]
    for t, res in results.items():
        for b in res.get("st3d_band_calibration", []):
            lines.append(f"| {labels.get(t, t)} | {b['seed']} | {b['neg_thresh']:.3f} | {b['pos_thresh']:.3f} | {b['n']} | "
                         f"{b['reached']['pos']}, {b['reached']['neg']} |")
    return "\n".join(lines) + "\n" if len(lines) > 2 else ""


def format_report(rep: Dict[str, Any]) -> str:
    labels = rep["labels"]
    parts = ["## Testbed acceptance", "", format_acceptance(rep["acceptance"], labels), "", "## Rows (mean ± std over seeds)", "",
             _summary_rows(rep["transfers"], labels), "", "## Convergence of the source models (held-out source scans)", "",
             _curves(rep["transfers"], labels)]
    bands = _bands(rep["transfers"], labels)
    if bands:
        parts += ["", "## ST3D band calibrated on labelled source scans (D-22.20; fixed: 0.25 / 0.6)", "", bands]
    def wall(w) -> str:
        if isinstance(w, list):  # merged: one entry per process, run side by side
            return f"{max(w) / 60:.1f} min (longest of {len(w)} processes side by side; {sum(w) / 60:.1f} min summed)"
        return f"{w / 60:.1f} min"
    if rep.get("load_1min_runs"):
        ls = [x for x in rep["load_1min_runs"] if x]
        rep = {**rep, "load_1min": {"min": min(x["min"] for x in ls), "max": max(x["max"] for x in ls),
                                    "mean": float(np.mean([x["mean"] for x in ls]))}}
    if "wall_s" in rep:
        parts += ["", "Wall time per transfer: " + ", ".join(f"{labels[t]} {wall(w)}" for t, w in rep["wall_s"].items())
                  + (f"; 1-min load average {rep['load_1min']['min']:.1f}–{rep['load_1min']['max']:.1f} "
                     f"(mean {rep['load_1min']['mean']:.1f})" if "load_1min" in rep else "")]
    for t, res in rep["transfers"].items():
        parts += ["", f"## {labels[t]}: full tables", "", format_tables(res)]
    return "\n".join(parts) + "\n"


def _positive_int(flag: str):
    """An argparse ``type`` that accepts an int >= 1 and names ``flag`` otherwise (a typo'd epoch count
    must stop the run at once, not after the scenes are built)."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag}: expected an int >= 1, got {text!r}") from None
        if v < 1:
            raise argparse.ArgumentTypeError(f"{flag}: expected an int >= 1, got {v}")
        return v
    return parse


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.selftrain.testbed", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tiny", action="store_true", help="the smallest run (the test; numbers mean nothing)")
    p.add_argument("--seeds", type=int, nargs="+", help="training seeds (default: the size's)")
    p.add_argument("--transfers", nargs="+", choices=tuple(TRANSFERS), default=list(TRANSFERS))
    p.add_argument("--source-epochs", type=_positive_int("--source-epochs"), metavar="N",
                   help="override the source models' epochs (default: testbed_config()'s, D-22.10; keyed in the cache)")
    p.add_argument("--n-source-train", type=int, help="override the labelled source scans")
    p.add_argument("--n-target-train", type=int, help="override the unlabelled target scans")
    p.add_argument("--out", default="experiments/selftrain/results")
    p.add_argument("--cache", default="out/selftrain/cache", help="source-model cache ('none': off)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--from", dest="from_json", nargs="+", metavar="JSON",
                   help="only print the acceptance of finished testbed runs (their transfers merged, seeds of one "
                        "transfer from several runs concatenated)")
    p.add_argument("--write", action="store_true", help="with --from: also write the merged JSON / .md to --out")
    p.add_argument("--skip", nargs="+", default=[], metavar="ROW",
                   help="leave these baseline rows / arms out (e.g. ros: one source training less per seed; "
                        "target_sup, source_cont: the target-supervised row, the control)")
    p.add_argument("--st3d-cal", action="store_true",
                   help="also the st3d_cal arm: ST3D's band calibrated on labelled source scans (D-22.20)")
    a = p.parse_args(argv)
    if a.from_json:
        parts: Dict[str, List[Dict[str, Any]]] = {}
        merged: Dict[str, Any] = {"transfers": {}, "labels": {}, "wall_s": {}, "files": list(a.from_json)}
        for f in a.from_json:
            try:
                rep = json.loads(Path(f).read_text())
            except (OSError, ValueError) as e:
                p.error(f"--from {f}: {e}")
            if "transfers" not in rep:
                p.error(f"--from {f}: expected a testbed result (with 'transfers'), got keys {sorted(rep)[:6]}")
            for t, res in rep["transfers"].items():
                parts.setdefault(t, []).append(res)
                merged["wall_s"].setdefault(t, []).append(float(rep.get("wall_s", {}).get(t, 0.0)))
                merged.setdefault("load_1min_runs", []).append(rep.get("load_1min"))
            merged["labels"].update(rep["labels"])
        try:
            merged["transfers"] = {t: merge_seeds(v) for t, v in parts.items()}
        except ValueError as e:
            p.error(f"--from: {e}")
        merged["acceptance"] = acceptance(merged["transfers"])
        md = format_report(merged)
        if a.write:
            out = Path(a.out)
            stem = _unique_stem(out, f"testbed_merged_{datetime.now(timezone.utc):%Y%m%dT%H%MZ}")
            _write_new(out / f"{stem}.json", json.dumps(merged, indent=1, default=float))
            _write_new(out / f"{stem}.md", md)
            print(f"wrote {out / (stem + '.md')}")
        print(md)
        return 0
    run = testbed_tiny_config() if a.tiny else testbed_config()
    try:
        changes = {k: v for k, v in (("seeds", tuple(a.seeds) if a.seeds else None), ("source_epochs", a.source_epochs),
                                     ("n_source_train", a.n_source_train), ("n_target_train", a.n_target_train))
                   if v is not None}
        run = run.replace(**changes)
    except ValueError as e:
        p.error(str(e))
    torch.set_num_threads(a.threads)
    torch.set_flush_denormal(True)  # denormal weights/gradients made CPU training ~10x slower (measured)
    code_fingerprint()  # of the code as it starts (the cache key), even if a file is edited while it runs
    out = Path(a.out)
    cache = None if a.cache == "none" else Path(a.cache)
    t0 = time.perf_counter()
    started = datetime.now(timezone.utc)

    def log(msg: str) -> None:
        print(f"[{datetime.now(timezone.utc):%H:%M:%S}] {msg}", flush=True)
    known = {x for t in TRANSFERS.values() for x in (*t["baselines"], *t["arms"])} | set(OPTIONAL_ROWS) | {"st3d_cal"}
    if set(a.skip) - known:
        p.error(f"--skip: expected rows of {sorted(known)}, got {sorted(set(a.skip) - known)}")
    rep = run_testbed(a.transfers, run, out_dir=Path(a.out) if a.tiny else Path("out/selftrain"), cache_dir=cache,
                      skip=a.skip, log=log, st3d_cal=a.st3d_cal)
    rep.update(command=["python", "-m", "experiments.selftrain.testbed"] + list(argv if argv is not None else sys.argv[1:]),
               started_utc=started.isoformat(timespec="seconds"), total_s=time.perf_counter() - t0,
               size="tiny" if a.tiny else "testbed")
    tag = "" if list(a.transfers) == list(TRANSFERS) else "_" + "+".join(a.transfers)
    stem = _unique_stem(out, f"testbed_{started:%Y%m%dT%H%MZ}_{rep['size']}{tag}")
    out.mkdir(parents=True, exist_ok=True)
    md = format_report(rep)
    _write_new(out / f"{stem}.json", json.dumps(rep, indent=1, default=float))
    _write_new(out / f"{stem}.md", md)
    print(md)
    print(f"total {rep['total_s']:.1f}s; wrote {out / (stem + '.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
