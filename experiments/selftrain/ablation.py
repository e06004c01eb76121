"""The SimFuse3D component ablation on the synthetic world, one command (issues 7 and 14):

    python -m experiments.selftrain.ablation --source vehicle --target drone [--small] [--out DIR]
        [--mode ablation|gap|sweep-cmlr] [--arms ...] [--drone-height LO HI] [--ap-protocol kitti|exact]
        [--world hard|default] [--control] [--oracle] [--repair paper|verified]

1. Generate the scenes once (source train / source test / target train / target test, disjoint
   seeds) and build the Object Memory once from the source-train GT (``MemoryConfig()`` defaults,
   read at run time and written to the JSON).
2. Per training seed: train source-only on source GT (checkpoint saved); evaluate it on the target
   test scans. From that same checkpoint, with the same data-order seed, run the self-training
   arms (:data:`experiments.selftrain.refresh.ARMS`):
   - ``plain``: issue 7's loop — at each of ``refresh_epochs`` the *current* model predicts on the
     raw target-train scans; score >= ``pseudo_threshold`` are labels, the rest background;
   - ``st3d``: ST3D's loop (experiments/selftrain/st3d.py) — ignore band, consistency memory
     ensemble with memory voting, ST3D's refresh schedule;
   - ``st3d_ts``: ST3D plus ``simfuse.repair_scan`` of the positive pseudo boxes at each refresh;
     the ScanEdit is kept per frame and applied when the scan is loaded (``simfuse.apply_edit``);
   - ``st3d_cmlr``: ST3D with ``simfuse.cmlr_weights`` of the pseudo-label scores weighting the
     RPN and R-CNN regression losses (``unit_weights`` + ``weighted_loss``);
   - ``st3d_ts_cmlr``: both (simulated objects weight 1);
   - ``target_sup``: the ceiling, fine-tuned on target-train GT for the same epochs.

   ``--repair`` picks the TS arms' repair (:mod:`experiments.selftrain.repair_modes`,
   docs/decisions.md D-14.7): ``verified`` (default since D-11.18, following ``RepairConfig()``:
   ``RepairConfig.verified()`` on the memory calibrated from a seeded subset of the source-train
   scenes only) or ``paper`` (the paper's gate with the pair's simulation preset, the default before).
3. Report AP_BEV / AP_3D at IoU 0.7 / 0.5 through ``simfuse.metrics.average_precision`` and
   recall by GT point support, mean and std over seeds, wall time per row, pseudo-label precision
   / recall per refresh, and the pseudo-label reliability table of the last refresh.

Scenes come from the ``--world`` preset (default ``hard``) reduced to their car GT
(:func:`car_only`; docs/decisions.md D-14.5). ``--control`` adds the equal-epochs control row,
``--oracle`` a from-scratch target-GT row, each with its own gap check (D-14.6).

Modes: ``ablation`` (all rows), ``gap`` (source-only and target-supervised only, plus the gap
check of issue 14 item 3), ``sweep-cmlr`` (one arm, default ``st3d_cmlr``, once per CMLR
setting: a one-at-a-time design around ``CMLRConfig()``'s defaults, or ``--full-grid``).

Writes ``<out>/<stem>.json`` and ``.md`` (tables) atomically (``<stem>`` ends in ``_verified`` with
``--repair verified`` when a TS arm runs); the source-only checkpoints go to ``<out>/ckpt/`` (they do
not depend on the repair mode, so both modes share them).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import inspect
import itertools
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

import simfuse
from simfuse.metrics import average_precision
from simfuse.synthetic import WORLD_PRESETS, generate_scenes, sensor_preset

from .config import SIZES, RunConfig
from .data import Sample
from .model import BEVDetector
from .refresh import ALL_ARMS, ARMS, SUPPORT_BINS, Arm, Refresher, support_bin
from .objscale import normalize_object_size, size_shifted_worlds
from .source import SourceSpec, cached_source
from .scoregate import calibrate_score_gate
from .st3d import calibrate_band
from .repair_modes import CALIBRATION_FRAMES, REPAIR_MODES, prepare_repair
from .report import AP_KEYS, format_tables, gap_check, summarize
from .train import evaluate, predict, train_epochs

__all__ = ["ARMS", "ALL_ARMS", "ROWS", "in_grid", "gt_per_bin", "SUPPORT_BINS", "MODES", "WORLDS", "CAR_LABEL", "car_only", "testbed_scenes", "sn_memory", "run_ablation", "cmlr_sweep_configs", "score_calibration", "source_band", "format_tables", "main"]

ROWS = ("source_only",) + tuple(ARMS) + ("target_sup",)
ROW_NAMES = {"source_only": "Source only", **{k: a.label for k, a in ARMS.items()}, "target_sup": "Target-supervised",
             "source_cont": "Source only + ST epochs on source GT (control)",
             "target_oracle": "Target oracle (from scratch on target GT)",
             "sn": "SN (source-only, statistical normalisation)", "ros": "ROS (source-only, random object scaling)",
             **{k: a.label for k, a in ALL_ARMS.items()}}
MODES = ("ablation", "gap", "sweep-cmlr")
WORLDS = ("default",) + tuple(k for k in WORLD_PRESETS if k != "default")
"""World presets of ``--world``: ``default`` (issue 7's tables) and ``hard`` (issue 11's world, issue 14's
transfers; docs/decisions.md D-14.5)."""
CAR_LABEL = 1
"""The synthetic world's car class id (vans included); the benchmark detector is single-class car."""


def car_only(scene):
    """The scene with only its car-class GT boxes (``labels == CAR_LABEL``); the scan is unchanged.

    The hard world's trucks / buses (label 2) are *not cars* for the single-class detector
    (docs/decisions.md D-14.5): their points stay in the scan, they are background in source and
    target-supervised training, no memory entry, not counted in pseudo-label precision / recall,
    and a car detection on one is a false positive (as KITTI's Car evaluation treats a Truck:
    only Van is Car's neighbouring class). A scene without other classes is returned as is."""
    keep = np.asarray(scene.labels) == CAR_LABEL
    if keep.all():
        return scene
    return dataclasses.replace(scene, boxes=scene.boxes[keep], labels=scene.labels[keep],
                               num_points=scene.num_points[keep])


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def _gt_samples(scenes) -> List[Sample]:
    return [Sample(s.points, s.boxes, np.ones(s.boxes.shape[0]), None, s.frame_id) for s in scenes]


def cmlr_sweep_configs(gammas: Sequence[float], omega_mins: Sequence[float], betas: Sequence[float], *,
                       full_grid: bool = False) -> List[simfuse.CMLRConfig]:
    """CMLR settings of the sweep: the full grid, or (default) a one-at-a-time design — the library
    defaults plus each listed value of one parameter with the other two at their defaults.
    Duplicates are dropped; the order is stable."""
    d = simfuse.CMLRConfig()
    if full_grid:
        triples = list(itertools.product(gammas, omega_mins, betas))
    else:
        triples = [(d.gamma, d.omega_min, d.beta)] + [(g, d.omega_min, d.beta) for g in gammas] + \
                  [(d.gamma, o, d.beta) for o in omega_mins] + [(d.gamma, d.omega_min, b) for b in betas]
    out: List[simfuse.CMLRConfig] = []
    for g, o, b in triples:
        c = simfuse.CMLRConfig(gamma=g, omega_min=o, beta=b)
        if c not in out:
            out.append(c)
    return out


def _cmlr_key(arm: str, c: simfuse.CMLRConfig) -> str:
    return f"{arm}[g={c.gamma:g},o={c.omega_min:g},b={c.beta:g}]"


def in_grid(scene, grid_range: float):
    """The scene with only the GT boxes whose centre lies inside the detector's BEV square
    (``|x|, |y| < grid_range``); the scan is unchanged. A car the detector cannot see is no GT of
    any row (OpenPCDet drops boxes outside ``POINT_CLOUD_RANGE`` the same way; D-22.13). With the
    old worlds (cars within 27 m) and the 28.8 m grid every scene is returned as is."""
    b = np.asarray(scene.boxes)
    keep = (np.abs(b[:, 0]) < grid_range) & (np.abs(b[:, 1]) < grid_range)
    if keep.all():
        return scene
    return dataclasses.replace(scene, boxes=scene.boxes[keep], labels=scene.labels[keep],
                               num_points=scene.num_points[keep])


def gt_per_bin(scenes) -> List[int]:
    """GT cars per :data:`SUPPORT_BINS` bin over ``scenes`` (``Scene.num_points``)."""
    n = np.concatenate([np.asarray(s.num_points) for s in scenes]) if scenes else np.zeros(0)
    bins = support_bin(n)
    return [int((bins == k).sum()) for k in range(len(SUPPORT_BINS))]


def sn_scenes(scenes, size_res: Sequence[float]):
    """The scenes with SN applied to their GT boxes and scans (``objscale.normalize_object_size``)
    and ``num_points`` recounted: the held-out *source* scans of the SN model, whose boxes are
    target-sized — on the raw source scans its AP_3D@0.7 is ~0 at every epoch (KITTI-sized boxes
    on nuScenes-sized cars overlap at IoU <= 0.61), so the best-epoch choice would be noise."""
    out = []
    for s in scenes:
        p, b = normalize_object_size(s.points, s.boxes, size_res)
        n = simfuse.points_in_boxes_mask(p, b).sum(1).astype(np.asarray(s.num_points).dtype) if b.shape[0] \
            else np.asarray(s.num_points)
        out.append(dataclasses.replace(s, points=p, boxes=b, num_points=n))
    return out


def testbed_scenes(sensor: Any, first: int, n: int, world: Any, grid_range: float) -> List[Any]:
    """``n`` scenes of ``sensor`` from seed ``first`` on ``world``, reduced to their cars inside the
    detector's grid (:func:`car_only`, :func:`in_grid`). The run's sets start at ``run.scene_seed +
    k * 10**5``: k = 0 source train, 1 source test, 2 target train, 3 target test."""
    return [in_grid(car_only(s), grid_range)
            for s in generate_scenes(sensor, range(first, first + n), world=world, progress=False)]


def sn_memory(train_scenes: Sequence[Any], size_res: Sequence[float], repair: str, source: str, target: str, *,
              n_frames: int, seed: int, log: Optional[Callable[[str], None]] = None) -> Any:
    """The Object Memory of ``train_scenes`` SN'd by ``size_res`` (l, w, h metres;
    ``simfuse.memory.normalize_sizes``), prepared for ``repair`` as the arms' plain memory is
    (:func:`~experiments.selftrain.repair_modes.prepare_repair` on the SN'd scenes; D-22.22, D-22.24)."""
    sn_train = [dataclasses.replace(s, points=p, boxes=b.astype(s.boxes.dtype))
                for s in train_scenes for p, b in [simfuse.memory.normalize_sizes(s.points, s.boxes, size_res)]]
    mem = simfuse.ObjectMemory.build(list(simfuse.io.instances_from_scenes(sn_train)), simfuse.MemoryConfig(),
                                     progress=False)
    return prepare_repair(repair, source, target, mem, sn_train, n_frames=n_frames, seed=seed, log=log).memory


def _world_name(w: Any) -> str:
    return w if isinstance(w, str) else getattr(w, "name", None) or "custom"


def run_ablation(source: Any, target: Any, run: RunConfig, *, out_dir: Path,
                 runs: Optional[Sequence[Tuple[str, Arm, simfuse.CMLRConfig]]] = None, target_sup: bool = True,
                 ap_options: Optional[Dict[str, Any]] = None, world: str = "hard", source_continue: bool = False,
                 oracle: bool = False, repair: str = "verified", calibration_frames: int = CALIBRATION_FRAMES,
                 ckpt_tag: str = "", source_world: Any = None, target_world: Any = None,
                 baselines: Sequence[str] = (), size_res: Optional[Sequence[float]] = None,
                 cache_dir: Optional[Path] = None, log=print) -> Dict[str, Any]:
    """Everything of the module docstring; returns the JSON-able result.

    source, target: sensor preset names or ``SensorConfig`` s (the simulation preset is looked up
    by their ``name``)
    runs: the self-training rows as (row key, arm, CMLR parameters); default: every arm of
    :data:`ARMS` with ``CMLRConfig()``; an arm whose ``init`` is ``"sn"`` / ``"ros"`` starts from
    that source model (issue 22)
    ap_options: extra keyword arguments of ``simfuse.metrics.average_precision`` (e.g.
    ``{"protocol": "exact"}``; default: its own default, the official KITTI protocol)
    world: a name of ``simfuse.synthetic.WORLD_PRESETS`` (``"hard"``: issue 14's transfers,
    ``"default"``: issue 7's world); every scene list is reduced to its car GT by :func:`car_only`
    and to the cars inside the detector's grid by :func:`in_grid`
    source_world, target_world: ``WorldConfig`` s (or preset names) of the source and the target
    scenes, overriding ``world`` (issue 22: size-shifted cars per dataset); ``world`` stays the label
    source_continue: also the row ``source_cont`` — the source-only checkpoint trained on for the
    same ``st_epochs`` at ``st_lr`` on *source* GT, with the arms' data-order seed: the equal-epochs
    control of the gap check (``result["gap_vs_source_cont"]``, docs/decisions.md D-14.6)
    oracle: also the row ``target_oracle`` — a model trained from scratch on target-train GT with
    the source-only recipe (same seed, epochs, learning rate), and ``result["gap_oracle"]``
    (oracle − source-only): the ceiling papers call "Oracle", not capped by six fine-tuning epochs
    repair: the TS arms' repair, ``"paper"`` or ``"verified"`` (:mod:`experiments.selftrain.repair_modes`);
    with ``"verified"`` the memory is calibrated on ``calibration_frames`` source-train scenes drawn
    with ``run.scene_seed`` (``result["repair"]``, ``timings_s["calibration"]``; D-14.7)
    baselines: rows of other source models evaluated on the target, a subset of ``("sn", "ros")``
    (:mod:`experiments.selftrain.source`); ``"sn"`` (and the ``st3d_sn`` arm) needs ``size_res``,
    the (l, w, h) metres that SN adds to every source box (``objscale.size_residual``)
    cache_dir: where source models are cached by their full key (``source.cached_source``; None:
    no cache, train every time)
    ckpt_tag: appended to the transfer in the checkpoint names (``main`` passes ``"-h3-5"`` for
    ``--drone-height 3 5``), so that a drone of another mount height never overwrites them
    """
    for w in (world, source_world, target_world):
        if isinstance(w, str) and w not in WORLD_PRESETS:
            raise ValueError(f"world: expected one of {sorted(WORLD_PRESETS)}, got {w!r}")
    if not isinstance(world, str):
        raise TypeError(f"world: expected a preset name (the label of the run), got {type(world).__name__}")
    if repair not in REPAIR_MODES:
        raise ValueError(f"repair: expected one of {REPAIR_MODES}, got {repair!r}")
    bad = [b for b in baselines if b not in ("sn", "ros")]
    if bad:
        raise ValueError(f"baselines: expected a subset of ('sn', 'ros'), got {list(baselines)!r}")
    if runs is None:
        runs = [(k, a, simfuse.CMLRConfig()) for k, a in ARMS.items()]
    calibrated = [k for k, a, _ in runs if a.calibrated or a.score_gate]
    if calibrated and run.n_source_test < 1:
        raise ValueError(f"n_source_test: the calibrated-band / score-gate arm(s) {calibrated} calibrate on held-out "
                         f"source scans (D-22.20, D-22.28), expected >= 1, got {run.n_source_test}")
    kinds = ["source"] + [k for k in ("sn", "ros") if k in baselines or any(a.init == k for _, a, _ in runs)]
    if "sn" in kinds and size_res is None:
        raise ValueError("size_res: the SN baseline / st3d_sn arm needs the (l, w, h) size residual "
                         "(objscale.size_residual(source dataset, target dataset)), got None")
    specs = {"source": SourceSpec("source"), "sn": SourceSpec("sn", size_res=size_res) if "sn" in kinds else None,
             "ros": SourceSpec("ros")}
    src_world = world if source_world is None else source_world
    tgt_world = world if target_world is None else target_world
    src_name = source if isinstance(source, str) else source.name
    tgt_name = target if isinstance(target, str) else target.name
    t_start = time.perf_counter()
    base = run.scene_seed
    log(f"scenes ({world} world): {src_name} {run.n_source_train}+{run.n_source_test}, "
        f"{tgt_name} {run.n_target_train}+{run.n_target_test}")
    g = run.detector.grid_range

    def scenes(sensor, lo, n, w):
        return testbed_scenes(sensor, lo, n, w, g)
    src_train = scenes(source, base, run.n_source_train, src_world)
    src_test = scenes(source, base + 10 ** 5, run.n_source_test, src_world)
    tgt_train = scenes(target, base + 2 * 10 ** 5, run.n_target_train, tgt_world)
    tgt_test = scenes(target, base + 3 * 10 ** 5, run.n_target_test, tgt_world)
    while run.min_test_gt_per_bin and min(gt_per_bin(tgt_test)) < run.min_test_gt_per_bin \
            and len(tgt_test) < run.max_target_test:
        n = min(10, run.max_target_test - len(tgt_test))
        tgt_test += scenes(target, base + 3 * 10 ** 5 + len(tgt_test), n, tgt_world)
    test_bins = gt_per_bin(tgt_test)
    log(f"target test: {len(tgt_test)} scenes, GT per support bin {test_bins}")
    t_scenes = time.perf_counter() - t_start
    t0 = time.perf_counter()
    mem_cfg = simfuse.MemoryConfig()
    memory = None
    if any(a.ts for _, a, _ in runs):
        memory = simfuse.ObjectMemory.build(list(simfuse.io.instances_from_scenes(src_train)), mem_cfg, progress=False)
    t_memory = time.perf_counter() - t0
    if memory is not None:
        log(f"memory: {len(memory)} entries (delta_1 {mem_cfg.delta_1}, delta_n {mem_cfg.delta_n}) in {t_memory:.1f}s")
    # the calibration draws its own seeded rng: the paper mode's runs are unchanged bit for bit
    setup = prepare_repair(repair, src_name, tgt_name, memory, src_train, n_frames=calibration_frames,
                           seed=run.scene_seed, log=log)
    memory, repair_cfg = setup.memory, setup.config
    if memory is not None:
        log(f"repair {repair}: gate {repair_cfg.gate.name}, simulation {repair_cfg.simulation}")
    # a TS arm from the SN model repairs with a memory of the SN'd source cars, the sizes its detector
    # was trained on (simfuse.memory.normalize_sizes, the same residual as the SN model; D-22.22)
    def sn_memory_of(res, why):
        mem = sn_memory(src_train, res, repair, src_name, tgt_name, n_frames=calibration_frames,
                        seed=run.scene_seed, log=log)
        log(f"memory of the SN'd source cars ({why}): {len(mem)} entries (size residual "
            f"{[round(float(v), 3) for v in res]} m)")
        return mem

    memory_of = {"plain": memory}
    if any(a.ts and a.memory == "sn" for _, a, _ in runs):
        if size_res is None:
            raise ValueError("size_res: a TS arm with memory='sn' needs the transfer's size residual, got None")
        memory_of["sn"] = sn_memory_of(size_res, "the SN model's residual")
    src_boxes = np.concatenate([s.boxes for s in src_train]).reshape(-1, 7)
    src_samples, tgt_gt_samples = _gt_samples(src_train), _gt_samples(tgt_train)
    tgt_test_pts = [s.points for s in tgt_test]
    base_rows = [k for k in ("sn", "ros") if k in baselines]
    rows = (["source_only"] + base_rows + [k for k, _, _ in runs] + (["target_sup"] if target_sup else [])
            + (["source_cont"] if source_continue else []) + (["target_oracle"] if oracle else []))
    per_seed: Dict[str, List[Dict[str, Any]]] = {r: [] for r in rows}
    refresh_log: Dict[str, List[Any]] = {k: [] for k, _, _ in runs}
    reliability: Dict[str, Any] = {}
    timings: Dict[str, List[float]] = {r: [] for r in rows}
    timings.update({f"train_{k}": [] for k in kinds})
    source_on_source: List[Dict[str, float]] = []
    calibration: List[Dict[str, Any]] = []
    band_calibration: List[Dict[str, Any]] = []
    score_gates: List[Dict[str, Any]] = []
    curves: Dict[str, List[Any]] = {k: [] for k in kinds}
    best_epochs: Dict[str, List[int]] = {k: [] for k in kinds}
    cache_log: Dict[str, List[Any]] = {k: [] for k in kinds}
    ckpt_dir = out_dir / "ckpt"
    ckpt_dir.mkdir(parents=True, exist_ok=True)

    def ev(model, scenes_pts, scenes):
        return evaluate(predict(model, scenes_pts, score_threshold=run.eval_score_threshold), scenes,
                        recall_score_threshold=run.recall_score_threshold, ap_options=ap_options)

    def from_scratch(samples, seed):
        """The source-only recipe on ``samples``; the model and its training seconds."""
        torch.manual_seed(seed)
        m = BEVDetector(run.detector)
        t0 = time.perf_counter()
        train_epochs(m, lambda e: samples, range(run.source_epochs), lr=run.lr, run=run,
                     rng=np.random.default_rng(seed), log=log)
        return m, time.perf_counter() - t0

    row_of_kind = {"source": "source_only", "sn": "sn", "ros": "ros"}
    val_of: Dict[str, Any] = {}
    for seed in run.seeds:
        states = {}
        for kind in kinds:
            log(f"seed {seed}: {kind} source model ({run.source_epochs} epochs x {len(src_samples)} scans)")
            t0 = time.perf_counter()
            if kind not in val_of:
                val_of[kind] = sn_scenes(src_test, size_res) if kind == "sn" else src_test
            sm = cached_source(specs[kind], src_samples, src_train, val_of[kind], seed, run, cache_dir, log=log)
            states[kind] = sm.state
            curves[kind].append(sm.curve)
            best_epochs[kind].append(sm.best_epoch)
            cache_log[kind].append({"cached": sm.cached, "file": None if sm.path is None else sm.path.name, "key": sm.key})
            timings[f"train_{kind}"].append(sm.seconds if not sm.cached else 0.0)
            row = row_of_kind[kind]
            if row in per_seed:
                timings[row].append(time.perf_counter() - t0)
                m = BEVDetector(run.detector)
                m.load_state_dict(sm.state)
                r = ev(m, tgt_test_pts, tgt_test)
                per_seed[row].append(r)
                log(f"  {row} on target test: {_fmt_ap(r['ap'])}")
        model = BEVDetector(run.detector)
        model.load_state_dict(states["source"])
        ck = ckpt_dir / f"{src_name}_{tgt_name}{ckpt_tag}_{world}_seed{seed}_source_only.pt"
        # the same source-only checkpoint for every --repair; a per-process temporary name so that two
        # runs sharing --out (e.g. paper and verified side by side) never write into each other's file
        tmp = ck.with_name(f"{ck.name}.{os.getpid()}.tmp")
        torch.save({"state_dict": model.state_dict(), "detector": run.detector.__dict__, "seed": seed}, tmp)
        os.replace(tmp, ck)
        if src_test:
            src_dets = predict(model, [s.points for s in src_test], score_threshold=run.eval_score_threshold)
            source_on_source.append(evaluate(src_dets, src_test, recall_score_threshold=run.recall_score_threshold,
                                             ap_options=ap_options)["ap"])
            calibration.append(score_calibration(src_dets, src_test))
            log(f"  source-only on source test: {_fmt_ap(source_on_source[-1])}")
            if calibrated:
                band = source_band(src_dets, src_test, run.st3d, log=log)
                band_calibration.append({"seed": int(seed), **band.as_dict()})
                cal_run = run.replace(st3d=band.config(run.st3d))
                log(f"  ST3D band calibrated on source (D-22.20): neg {band.neg_thresh:.3f} pos {band.pos_thresh:.3f} "
                    f"(fixed {run.st3d.neg_thresh:g} / {run.st3d.pos_thresh:g}; {band.n} detections, "
                    f"reached {band.reached})")
        if oracle:
            log(f"  row target_oracle ({run.source_epochs} epochs x {len(tgt_gt_samples)} target scans, from scratch)")
            om, sec = from_scratch(tgt_gt_samples, seed)
            timings["target_oracle"].append(sec)
            per_seed["target_oracle"].append(ev(om, tgt_test_pts, tgt_test))
            log(f"  target_oracle: {_fmt_ap(per_seed['target_oracle'][-1]['ap'])}")
            del om
        todo: List[Tuple[str, Optional[Arm], Optional[simfuse.CMLRConfig]]] = list(runs)
        if target_sup:
            todo.append(("target_sup", None, None))
        if source_continue:
            todo.append(("source_cont", None, None))
        for key, arm, cmlr in todo:
            m = BEVDetector(run.detector)
            m.load_state_dict(states["source" if arm is None else arm.init])
            rng = np.random.default_rng(10_000 + seed)  # same data order / augmentation in every arm
            t0 = time.perf_counter()
            refresher = None
            if arm is None:
                gt = src_samples if key == "source_cont" else tgt_gt_samples
                fetch = lambda e, gt=gt: gt  # noqa: E731
            else:
                mem = (memory_of[arm.memory] if arm.memory != "teacher" else
                       (lambda pseudo: sn_memory_of(simfuse.memory.size_residual(src_boxes, pseudo),
                                                 "residual from the first refresh's positives")))
                sg = None
                if arm.score_gate:  # issue 22 item 4: calibrated on the arm's own starting model, source scans only
                    # its training scans (as the issue asks) and the held-out ones: 20 held-out scans alone
                    # held <= 8 false positives per support bin at every seed (D-22.28)
                    cal_scans = (sn_scenes(src_train, size_res) if arm.init == "sn" else src_train) + list(val_of[arm.init])
                    sg = calibrate_score_gate(predict(m, [v.points for v in cal_scans], score_threshold=run.st3d.pos_thresh),
                                              cal_scans, run.st3d.pos_thresh)
                    score_gates.append({"seed": int(seed), "arm": key, **sg.as_dict()})
                    log(f"  score gate of {key} (D-22.28): thresholds {[round(t, 3) for t in sg.thresholds]} "
                        f"fitted {list(sg.fitted)} (cars {list(sg.n_true)}, false {list(sg.n_false)})")
                refresher = Refresher(arm, tgt_train, mem, cal_run if arm.calibrated else run, repair_cfg, cmlr, log,
                                      score_gate=sg)
                current: List[List[Sample]] = []

                def fetch(e, m=m, refresher=refresher, current=current):
                    if e in refresher.epochs:
                        current[:] = [refresher(m, e)]
                    return current[0]
            log(f"  row {key}")
            train_epochs(m, fetch, range(run.st_epochs), lr=run.st_lr, run=run, rng=rng, log=log)
            timings[key].append(time.perf_counter() - t0)
            r = ev(m, tgt_test_pts, tgt_test)
            per_seed[key].append(r)
            if refresher is not None:
                refresh_log[key].append(refresher.history)
                reliability[key] = refresher.reliability
            log(f"  {key}: {_fmt_ap(r['ap'])}")
    labels = dict(ROW_NAMES)
    for key, arm, cmlr in runs:
        if key not in labels:
            labels[key] = f"{arm.label} (γ {cmlr.gamma:g}, ω_min {cmlr.omega_min:g}, β {cmlr.beta:g})"
    summary = summarize(per_seed)
    result = {
        "source": src_name, "target": tgt_name, "world": world,
        "worlds": {"source": _world_dict(src_world), "target": _world_dict(tgt_world)},
        "source_label": src_name.capitalize(), "target_label": tgt_name.capitalize(),
        "sensors": {"source": _sensor_dict(source), "target": _sensor_dict(target)},
        "config": _config_dict(run), "rows": rows, "row_labels": labels,
        "arms": {k: {**a.__dict__, "cmlr": dict(c.__dict__)} for k, a, c in runs},
        "ap_options": dict(ap_options or {}), "ap_protocol": per_seed["source_only"][0].get("ap_protocol"),
        "memory": {"entries": len(memory) if memory is not None else None, "delta_1": mem_cfg.delta_1,
                   "delta_n": mem_cfg.delta_n, "k": mem_cfg.k},
        "simulation": dict(repair_cfg.simulation.__dict__),
        # which repair the TS arms ran (None: no TS arm, the repair mode had no effect)
        "repair": repair if memory is not None else None,
        "repair_setup": setup.info if memory is not None else None,
        "per_seed": per_seed, "summary": summary, "refresh": refresh_log,
        "reliability_last_refresh": reliability, "source_only_on_source": source_on_source,
        "source_score_calibration": calibration,
        # per seed: the calibrated ST3D band of the calibrated arms (D-22.20); [] when none ran
        "st3d_band_calibration": band_calibration,
        # per seed and score-gate arm: its calibrated minimum teacher scores (issue 22 item 4, D-22.28)
        "score_gates": score_gates,
        "source_models": {k: {"spec": specs[k].params(), "curve": curves[k], "best_epoch": best_epochs[k],
                              "cache": cache_log[k]} for k in kinds},
        "target_test": {"n_scenes": len(tgt_test), "gt_per_bin": dict(zip(("0-15", "16-30", ">=31"), test_bins))},
        "timings_s": {"scenes": t_scenes, "memory": t_memory,
                      "calibration": (setup.info.get("calibration_seconds", 0.0) if memory is not None else 0.0),
                      **timings, "total": time.perf_counter() - t_start},
    }
    if "target_sup" in summary:
        result["gap"] = gap_check(summary)
        if "source_cont" in summary:
            result["gap_vs_source_cont"] = gap_check(summary, base="source_cont")
    if "target_oracle" in summary:
        result["gap_oracle"] = gap_check(summary, top="target_oracle")
    return result


def _world_dict(w: Any) -> Dict[str, Any]:
    from simfuse.synthetic import world_preset

    cfg = world_preset(w) if isinstance(w, str) else w
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cfg).items()}


def score_calibration(dets, scenes, edges: Sequence[float] = tuple(np.round(np.arange(0.05, 1.0001, 0.05), 2))
                      ) -> Dict[str, Any]:
    """Mean 3D IoU to the best GT box of detections per score bin, on *labelled source* scans:
    what a score means in IoU, the input for choosing ST3D-equivalent thresholds (ST3D's 0.6 /
    0.25 are IoU-predicted scores) without touching target labels (docs/decisions.md D-14.1)."""
    from simfuse.metrics import match_to_gt

    sc = np.concatenate([d.scores for d in dets]) if dets else np.zeros(0)
    iou = np.concatenate([match_to_gt(d.boxes, s.boxes).iou if d.boxes.shape[0] else np.zeros(0)
                          for d, s in zip(dets, scenes)]) if dets else np.zeros(0)
    e = np.asarray(edges, float)
    rows = []
    for lo, hi in zip(e[:-1], e[1:]):
        m = (sc >= lo) & ((sc < hi) if hi < e[-1] else (sc <= hi))
        rows.append({"lo": float(lo), "hi": float(hi), "n": int(m.sum()),
                     "mean_iou": float(iou[m].mean()) if m.any() else None})
    return {"bins": rows}


def source_band(dets, scenes, base, *, log=print):
    """ST3D's band of ``base`` (an ``ST3DConfig``) calibrated on the source-only model's detections
    ``dets`` on held-out *labelled source* ``scenes`` (``st3d.calibrate_band``, docs/decisions.md
    D-22.20): each detection's 3D IoU to its best GT box, as :func:`score_calibration`. A target the
    fit never reaches is logged and warned about (RuntimeWarning) and keeps the fixed value."""
    import warnings

    from simfuse.metrics import match_to_gt

    sc = np.concatenate([np.asarray(d.scores, np.float64) for d in dets]) if dets else np.zeros(0)
    iou = np.concatenate([match_to_gt(d.boxes, s.boxes).iou if d.boxes.shape[0] else np.zeros(0)
                          for d, s in zip(dets, scenes)]) if dets else np.zeros(0)

    def warn(msg: str) -> None:
        log(f"  WARNING: {msg}")
        warnings.warn(msg, RuntimeWarning, stacklevel=2)
    return calibrate_band(sc, np.clip(iou, 0.0, 1.0), base, warn=warn)


def _sensor_dict(s: Any) -> Dict[str, Any]:
    cfg = sensor_preset(s) if isinstance(s, str) else s
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.__dict__.items()}


def _fmt_ap(ap: Dict[str, float]) -> str:
    return "  ".join(f"{k} {ap[k]:.2f}" for k in AP_KEYS)


def _config_dict(run: RunConfig) -> Dict[str, Any]:
    d = dict(run.__dict__)
    d["detector"] = dict(run.detector.__dict__)
    d["st3d"] = dict(run.st3d.__dict__)
    return d


def _ap_options(protocol: Optional[str]) -> Dict[str, Any]:
    """``{"protocol": protocol}`` when given; a clear error when ``average_precision`` has no
    ``protocol`` argument (issue 13 adds the official KITTI protocol)."""
    if protocol is None:
        return {}
    if "protocol" not in inspect.signature(average_precision).parameters:
        raise ValueError(f"--ap-protocol {protocol!r}: simfuse.metrics.average_precision has no protocol= argument "
                         "in this version (issue 13 adds it)")
    return {"protocol": protocol}


def main(argv: Sequence[str] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.selftrain.ablation", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--source", default="vehicle", help="sensor preset (simfuse.synthetic.PRESETS)")
    p.add_argument("--target", default="drone", help="sensor preset (simfuse.synthetic.PRESETS)")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--small", action="store_true", help="the < 3 min setting")
    size.add_argument("--tiny", action="store_true", help="the smallest loop (< 60 s)")
    size.add_argument("--testbed", action="store_true",
                      help="issue 22's testbed size (testbed.testbed_config(); with --world field it shares the "
                           "testbed's cached source models)")
    p.add_argument("--mode", choices=MODES, default="ablation")
    p.add_argument("--arms", nargs="+", choices=tuple(ALL_ARMS),
                   help="self-training arms (default: all of ARMS; ablation mode); st3d_sn / st3d_ros start from the "
                        "SN / ROS source model (issue 22)")
    p.add_argument("--baselines", nargs="+", choices=("sn", "ros"), default=[],
                   help="also the rows of the SN / ROS source models on the target (issue 22)")
    p.add_argument("--size-shift", action="store_true",
                   help="each side's cars get its dataset's sizes (simfuse.synthetic.car_sizes; nuscenes_hdl32 / "
                        "kitti_hdl64) and SN its size residual (issue 22)")
    p.add_argument("--cache", default=None,
                   help="cache directory of the source models, keyed by everything they depend on "
                        "(default: <out>/cache; 'none': no cache)")
    # st3d_cmlr: with the paper gate 97-99 % of the TS arms' positives are simulated (weight 1), so a
    # sweep there measures the gate, not CMLR (docs/decisions.md D-14.8)
    p.add_argument("--sweep-arm", choices=tuple(k for k, a in ARMS.items() if a.cmlr), default="st3d_cmlr")
    p.add_argument("--gamma", type=float, nargs="+", default=[0.5, 2.0, 4.0], help="sweep values of gamma")
    # ST3D's positives score >= 0.6: a floor binds only above 0.6**gamma; beta 0 is the st3d row (D-14.8)
    p.add_argument("--omega-min", type=float, nargs="+", default=[0.8], help="sweep values of omega_min")
    p.add_argument("--beta", type=float, nargs="+", default=[0.25, 1.0], help="sweep values of beta")
    p.add_argument("--full-grid", action="store_true", help="sweep the full grid, not one parameter at a time")
    p.add_argument("--drone-height", type=float, nargs=2, metavar=("LO", "HI"),
                   help="override the drone preset's height_range (m), e.g. 3 5 (issue 14 item 3)")
    p.add_argument("--sensor-frame", action="store_true",
                   help="both platforms record in their own tilted frame (SensorConfig(frame='sensor'), Pi3DET's "
                        "frames; docs/decisions.md D-22.31); the testbed's *_sf transfers")
    p.add_argument("--world", choices=WORLDS, default="hard",
                   help="synthetic world preset (default hard: issue 14's transfers; default = issue 7's world); "
                        "trucks / buses are not cars for the single-class detector (docs/decisions.md D-14.5)")
    p.add_argument("--control", action="store_true",
                   help="also the row source_cont: source-only trained on for the ST epochs on source GT, the "
                        "equal-epochs control of the gap check (docs/decisions.md D-14.6)")
    p.add_argument("--oracle", action="store_true",
                   help="also the row target_oracle: trained from scratch on target GT with the source-only recipe, "
                        "and its gap to source-only (docs/decisions.md D-14.6)")
    p.add_argument("--repair", choices=REPAIR_MODES, default=None,
                   help="the TS arms' repair: verified (default since docs/decisions.md D-11.18, = RepairConfig()) "
                        "= RepairConfig.verified() on the memory calibrated from source-train scenes only (issue 11, "
                        "D-14.7); paper = RepairConfig.paper() with the pair's simulation preset (the default before)")
    p.add_argument("--ap-protocol", choices=("kitti", "exact"), default="kitti",
                   help="passed as average_precision(protocol=...): kitti = the official tool's numbers "
                        "(issue 14's tables), exact = the protocol of issue 7's tables")
    p.add_argument("--st3d-band", type=float, nargs=2, metavar=("NEG", "POS"),
                   help="override ST3D's NEG_THRESH / SCORE_THRESH (default 0.25 0.6), e.g. measured equivalents")
    p.add_argument("--st3d-interval", type=int, help="override ST3D's refresh interval (default: the size's)")
    p.add_argument("--seeds", type=int, nargs="+", help="override the training seeds")
    p.add_argument("--out", default="out/selftrain")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    try:
        ap_options = _ap_options(a.ap_protocol)
    except ValueError as e:
        p.error(str(e))
    source, target, tag = a.source, a.target, ""
    if a.drone_height:
        lo, hi = a.drone_height
        hit = [n for n in (a.source, a.target) if n == "drone"]
        if not hit:
            p.error(f"--drone-height: needs --source or --target drone, got {a.source!r} -> {a.target!r}")
        if not 0 < lo <= hi:
            p.error(f"--drone-height: expected 0 < LO <= HI, got {lo} {hi}")
        drone = sensor_preset("drone", height_range=(lo, hi))
        source = drone if a.source == "drone" else a.source
        target = drone if a.target == "drone" else a.target
        tag = f"-h{lo:g}-{hi:g}"
    if a.sensor_frame:
        source, target = [sensor_preset(x, frame="sensor") if isinstance(x, str) else x.replace(frame="sensor")
                          for x in (source, target)]
    ckpt_tag = tag + ("-sf" if a.sensor_frame else "")
    size_name = "small" if a.small else "tiny" if a.tiny else "testbed" if a.testbed else "default"
    if a.testbed:
        from .testbed import testbed_config  # testbed imports this module: late

        run = testbed_config()
    else:
        run = SIZES[size_name]()
    if a.seeds:
        run = run.replace(seeds=tuple(a.seeds))
    try:
        if a.st3d_band:
            run = run.replace(st3d=run.st3d.replace(neg_thresh=a.st3d_band[0], pos_thresh=a.st3d_band[1]))
        if a.st3d_interval is not None:
            run = run.replace(st3d=run.st3d.replace(interval=a.st3d_interval))
    except ValueError as e:
        p.error(f"--st3d-band / --st3d-interval: {e}")
    out = Path(a.out)
    if a.mode == "gap":
        runs: List[Tuple[str, Arm, simfuse.CMLRConfig]] = []
    elif a.mode == "sweep-cmlr":
        arm = ARMS[a.sweep_arm]
        try:
            configs = cmlr_sweep_configs(a.gamma, a.omega_min, a.beta, full_grid=a.full_grid)
        except ValueError as e:
            p.error(f"--gamma / --omega-min / --beta: {e}")
        runs = [(_cmlr_key(a.sweep_arm, c), arm, c) for c in configs]
    else:
        runs = [(k, ALL_ARMS[k], simfuse.CMLRConfig()) for k in (a.arms or tuple(ARMS))]
    src_world = tgt_world = size_res = None
    if a.size_shift:
        try:
            src_world, tgt_world, size_res = size_shifted_worlds(a.world, a.source, a.target)
        except (ValueError, ImportError) as e:
            p.error(f"--size-shift: {e}")
    if ("sn" in a.baselines or any(arm.init == "sn" for _, arm, _ in runs)) and size_res is None:
        p.error("--baselines sn / --arms st3d_sn: SN needs a size-shifted transfer (--size-shift)")
    cache = None if a.cache == "none" else Path(a.cache) if a.cache else Path(a.out) / "cache"
    # process-wide torch state only after every argument is checked (main() is also called in-process)
    torch.set_num_threads(a.threads)
    torch.set_flush_denormal(True)  # denormal weights/gradients made CPU training ~10x slower (measured)

    def log(msg: str) -> None:
        print(msg, flush=True)

    result = run_ablation(source, target, run, out_dir=out, runs=runs, target_sup=True, ap_options=ap_options,
                          world=a.world, source_continue=a.control,
                          oracle=a.oracle, repair=a.repair or "verified", ckpt_tag=ckpt_tag, source_world=src_world,
                          target_world=tgt_world, baselines=a.baselines, size_res=size_res, cache_dir=cache, log=log)
    result["size"], result["mode"] = size_name, a.mode
    if tag:
        result["target_label" if a.target == "drone" else "source_label"] += f" ({lo:g}–{hi:g} m)"
    if a.sensor_frame:
        result["source_label"] += " (sensor frame)"
        result["target_label"] += " (sensor frame)"
    stem = (f"{a.source}{tag if a.source == 'drone' else ''}_{a.target}{tag if a.target == 'drone' else ''}"
            f"_{a.world}{'_sizeshift' if a.size_shift else ''}{'_sf' if a.sensor_frame else ''}_{size_name}")
    if a.mode != "ablation":
        stem += f"_{a.mode}"
    if result["repair"] == "verified":
        stem += "_verified"
    elif result["repair"] is None and a.repair is not None:  # asked for explicitly
        log(f"--repair {a.repair}: no Target Simulation arm ran, the repair mode had no effect")
    tables = format_tables(result)
    _atomic_write(out / f"{stem}.json", json.dumps(result, indent=1, default=float))
    _atomic_write(out / f"{stem}.md", tables)
    print(tables)
    print(f"total {result['timings_s']['total']:.1f}s; wrote {out / (stem + '.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
