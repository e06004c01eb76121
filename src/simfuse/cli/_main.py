"""The commands of the ``simfuse`` tool (private; :func:`main` is re-exported by :mod:`simfuse.cli`,
whose docstring lists the commands)."""

from __future__ import annotations

import argparse
import json
import pickle
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from ._parser import build_parser

__all__ = ["main", "build_parser"]


class _CliError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


# ------------------------------------------------------------------------------------ memory
def _cmd_memory_build(args: argparse.Namespace) -> int:
    from ..io.gt_database import iter_mmdet3d_gt_database, iter_openpcdet_gt_database, read_dbinfos
    from ..memory import MemoryConfig, ObjectMemory

    # the names of the class ids the reader assigns (position in --classes + 1; without --classes
    # every class of the database, sorted): recorded so that consumers can check them (D-23.10)
    names = list(args.classes) if args.classes is not None else sorted(read_dbinfos(args.dbinfos))
    reader = iter_openpcdet_gt_database if args.format == "openpcdet" else iter_mmdet3d_gt_database
    instances = reader(
        args.dbinfos,
        args.root,
        classes=args.classes,
        min_points=args.min_points,
        num_point_features=args.num_point_features,
    )
    # streams into --out (bounded memory, atomic: an interrupted build leaves --out untouched)
    memory = ObjectMemory.build(instances, config=MemoryConfig(storage=args.storage), progress=not args.quiet,
                                path=args.out, class_names=names)
    print(f"simfuse: wrote {len(memory)} entries of classes {names} (ids 1..{len(names)}) to {args.out} "
          f"(skipped {memory.n_skipped} unencodable)")
    return 0


def _cmd_memory_calibrate(args: argparse.Namespace) -> int:
    from ._calibrate import run

    return run(args)


def _cmd_memory_set_classes(args: argparse.Namespace) -> int:
    from ..memory._manifest import save_in_place

    memory = _load_memory(args.directory)
    before = memory.class_names
    named = memory.with_class_names(args.names)  # validates the names and against the stored class ids
    if before is not None and before != named.class_names and not args.force:
        raise _CliError(f"set-classes: {args.directory} already records classes {list(before)}; pass --force to "
                        f"replace them with {list(args.names)}")
    if not save_in_place(named, args.directory):
        raise _CliError(f"set-classes: {args.directory} changed while it was read; run the command again")
    ids = sorted(int(i) for i in np.unique(np.asarray(memory.labels)))
    print(f"simfuse: {args.directory} records classes {list(named.class_names)} (ids present: {ids}; "
          f"was {None if before is None else list(before)}); only manifest.json was rewritten")
    return 0


def _histogram_lines(counts: np.ndarray) -> List[str]:
    edges = [1, 16, 32, 64, 128, 256, 512, 1024, 4096, np.inf]
    lines = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        n = int(np.count_nonzero((counts >= lo) & (counts < hi)))
        label = f"{lo:>5}-{'inf' if hi == np.inf else int(hi) - 1:<5}"
        bar = "#" * int(round(40 * n / max(1, counts.size)))
        lines.append(f"  {label} {n:>8}  {bar}")
    return lines


def _load_memory(path: Path) -> Any:
    from ..memory import ObjectMemory

    if not Path(path).exists():
        raise _CliError(f"memory: no such directory: {path}")
    return ObjectMemory.load(path)


def _cmd_memory_inspect(args: argparse.Namespace) -> int:
    from ..memory import similarity_study

    memory = _load_memory(args.directory)
    labels = np.asarray(memory.labels)
    counts = np.asarray(memory.points_per_entry)
    per_class = {int(c): int(n) for c, n in zip(*np.unique(labels, return_counts=True))}
    names = memory.class_names
    summary = {
        "directory": str(args.directory),
        "entries": len(memory),
        "class_names": None if names is None else list(names),
        "per_class": per_class,
        "points_per_entry": {
            "min": int(counts.min()) if counts.size else 0,
            "median": float(np.median(counts)) if counts.size else 0.0,
            "max": int(counts.max()) if counts.size else 0,
        },
    }
    if len(memory) > 1:
        study = similarity_study(memory, n_queries=min(args.study_queries, len(memory)), seed=0)
        summary["similarity_study"] = study.as_dict() if hasattr(study, "as_dict") else study
    if args.json:
        print(json.dumps(summary, indent=2, default=float))
        return 0
    print(f"Object Memory {args.directory}: {len(memory)} entries")
    if names is None:
        print("  class names: not recorded (`simfuse memory set-classes` records them)")
    for c, n in per_class.items():
        print(f"  class {c}" + ("" if names is None else f" {names[c - 1]}") + f": {n}")
    print("points per entry:")
    for line in _histogram_lines(counts):
        print(line)
    if "similarity_study" in summary:
        print("leave-one-out similarity quantiles:")
        print(json.dumps(summary["similarity_study"], indent=2, default=float))
    return 0


# ------------------------------------------------------------------------------------ repair
def _read_ps(path: Path) -> Dict[str, dict]:
    from ..integrations.openpcdet import read_pseudo_labels

    if not Path(path).is_file():
        raise _CliError(f"--pseudo-labels: file not found: {path}")
    try:
        return read_pseudo_labels(path)
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError) as exc:
        raise _CliError(f"--pseudo-labels: cannot unpickle {path}: {type(exc).__name__}: {exc}") from None


def _preset(spec: Optional[str]) -> Any:
    from ..simulation import SimulationConfig, simulation_preset
    from ..synthetic import PRESETS

    if spec is None:
        return SimulationConfig()
    parts = spec.split(":")
    if len(parts) != 2 or not all(parts):
        raise _CliError(f"--preset: expected SOURCE:TARGET (e.g. vehicle:drone), got {spec!r}")
    bad = [p for p in parts if p not in PRESETS]
    if bad:
        raise _CliError(f"--preset: unknown platform {bad[0]!r}; expected one of {sorted(PRESETS)}")
    return simulation_preset(parts[0], parts[1])


def _cmd_repair(args: argparse.Namespace) -> int:
    from ._checks import check_epoch
    from ._io import points_loader
    from ..integrations.openpcdet import repair_pseudo_labels, store_path, write_pseudo_labels
    from ..repair import RepairConfig

    if args.processes < 0:
        raise _CliError(f"--processes: expected an int >= 0, got {args.processes}")
    epoch = check_epoch(args.epoch, args.pseudo_labels)
    if epoch is None:
        raise _CliError(f"--epoch: required, the file name {args.pseudo_labels.name!r} is not ps_label_e{{E}}.pkl")
    # Not "ps_label_e*.pkl": ST3D's resume globs that pattern and parses the epoch from the name.
    out_pkl = args.out / f"repaired_ps_label_e{epoch}.pkl"
    if out_pkl.resolve() == args.pseudo_labels.resolve():
        raise _CliError(f"--out: would overwrite the input {args.pseudo_labels}")
    ps = _read_ps(args.pseudo_labels)
    from ._repair_checks import RepairInputError, check_boxes_meet_points, check_existing_store, shifted_loader

    shift = tuple(args.shift_coor) if args.shift_coor is not None else None
    load = shifted_loader(points_loader(args.points, args.num_point_features), shift)
    origin = tuple(args.origin) if args.origin is not None else (shift or (0.0, 0.0, 0.0))
    if not args.no_frame_check:
        try:
            check_boxes_meet_points(ps, load, shift=shift)
        except RepairInputError as exc:
            raise _CliError(str(exc)) from None
    if args.gate == "paper":
        config = RepairConfig.paper(simulation=_preset(args.preset))
    elif args.preset is not None:  # the presets were measured for the paper gate's fixed cone (D11)
        raise _CliError("--preset: only with --gate paper; the verified gate (the default, docs/decisions.md "
                        "D-11.18) uses RepairConfig()'s own simulation")
    else:
        config = RepairConfig()
    memory = _load_memory(args.memory)
    classes = _check_classes(memory, args.classes, ps)
    res = repair_pseudo_labels(ps, load, memory, epoch=epoch, config=config, origin=origin,
                               chunk_frames=args.chunk_frames, progress=not args.quiet, processes=args.processes)
    try:
        replaced = check_existing_store(store_path(args.out, epoch), res.store, overwrite=args.overwrite)
    except RepairInputError as exc:
        raise _CliError(str(exc)) from None
    if replaced:
        print(f"simfuse: replacing {store_path(args.out, epoch)}, which {replaced}", file=sys.stderr)
    args.out.mkdir(parents=True, exist_ok=True)
    store = res.store.save(store_path(args.out, epoch))
    write_pseudo_labels(res.pseudo_labels, out_pkl)
    meta = res.store.meta
    n_sim = sum(e.n_objects for e in res.store.values())
    print(f"simfuse: repaired {n_sim} of {meta.get('eligible_boxes', 0)} eligible boxes in {len(ps)} frames "
          f"(memory {res.store.memory_id}, classes {list(classes) if classes else 'not recorded'}, "
          f"gate {config.gate.name})")
    print(f"  repaired pseudo labels  {out_pkl}")
    print(f"  edit store              {store}")
    return 0


def _warn(text: Optional[str]) -> None:
    if text:
        print(f"simfuse: warning: {text}", file=sys.stderr)


def _check_classes(memory: Any, classes: Optional[Sequence[str]], ps: Dict[str, dict]) -> Optional[Sequence[str]]:
    """``--classes`` (the detector's class names, label 1 first) checked against the memory's
    names and the pkl's labels; the names repair uses (``None``: neither records them)."""
    if classes:
        memory.check_classes(list(classes), where="--classes")
        top = max((int(np.max(np.abs(np.asarray(r["gt_boxes"]).reshape(-1, 9)[:, 7]), initial=0))
                   for r in ps.values()), default=0)
        if top > len(classes):
            raise _CliError(f"--classes: {len(classes)} names {list(classes)}, the pseudo labels use class {top}")
        return list(classes)
    return getattr(memory, "class_names", None)


# ------------------------------------------------------------------------------------ report
def _cmd_report(args: argparse.Namespace) -> int:
    from tqdm.auto import tqdm

    from ._checks import frame_mismatch, single_class_mismatch
    from ._io import kitti_points_dir, points_loader, read_ground_truth_classes
    from ..metrics._repair_eval import RepairEvaluation, format_summary
    from ..repair.edit_store import EditStore
    from ..metrics import plot_reliability
    from ..repair import apply_edit

    if not 0.0 <= args.iou_threshold <= 1.0:
        raise _CliError(f"--iou-threshold: expected a value in [0, 1], got {args.iou_threshold}")
    if args.plot is not None:
        if args.plot.suffix.lower() not in (".png", ".svg", ".pdf"):
            raise _CliError(f"--plot: expected a .png, .svg or .pdf file name, got {str(args.plot)!r}")
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise _CliError("--plot needs matplotlib: pip install 'simfuse[viz]'") from None
    ps = _read_ps(args.pseudo_labels)
    gt, gt_names = read_ground_truth_classes(args.gt, args.gt_classes)
    if not ps:
        raise _CliError(f"--pseudo-labels: {args.pseudo_labels} holds no frames")
    points_dir = args.points if args.points is not None else kitti_points_dir(args.gt)
    if points_dir is None:
        raise _CliError("--points: required (the in-box point counts of Fig. 5 need the scans) unless --gt is a "
                        "KITTI-style dataset with velodyne/")
    from ._repair_checks import shifted_loader

    load = shifted_loader(points_loader(points_dir, args.num_point_features),
                          tuple(args.shift_coor) if args.shift_coor is not None else None)
    missing = [f for f in ps if f not in gt]
    if missing:
        raise _CliError(f"--gt: no ground truth for {len(missing)} of {len(ps)} frames, e.g. {missing[0]!r} "
                        f"(GT has e.g. {next(iter(gt), None)!r})")
    if not args.gt_classes:
        _warn(single_class_mismatch(ps, gt_names))
    _warn(frame_mismatch(ps, load))
    store = EditStore.load(args.edits) if args.edits is not None else None
    ev = RepairEvaluation(iou_threshold=args.iou_threshold)
    for fid, rec in tqdm(ps.items(), desc="simfuse report", unit="frame", disable=args.quiet):
        gb = np.asarray(rec["gt_boxes"], np.float64).reshape(-1, 9)
        pos = gb[:, 7] > 0
        boxes, scores = gb[:, :7], np.clip(gb[:, 8], 0.0, 1.0)
        pts = load(fid)
        rep_boxes, rep_scores, sim, after = boxes.copy(), scores.copy(), np.zeros(gb.shape[0], bool), pts
        edit = store.get(fid) if store is not None else None
        if edit is not None and edit.n_objects:
            if edit.points.shape[1] != pts.shape[1]:
                raise _CliError(f"--edits: {args.edits} has {edit.points.shape[1]}-column points, the scans of "
                                f"frame {fid!r} have {pts.shape[1]}")
            if edit.rows.max() >= gb.shape[0]:
                raise _CliError(f"--edits: {args.edits} edits row {int(edit.rows.max())} of frame {fid!r}, which "
                                f"has {gb.shape[0]} rows (not made from this pkl?)")
            store.check_scan(fid, pts, where=f"simfuse report --edits {args.edits}")  # the store's scans (D-23.1)
            rep_boxes[edit.rows] = edit.boxes
            rep_scores[edit.rows] = 1.0
            sim[edit.rows] = True
            after = apply_edit(pts, edit)
        ev.add(gt[fid], boxes[pos], scores[pos], rep_boxes[pos], rep_scores[pos], sim[pos], pts, after,
               origin=tuple(args.origin))
    report = {"pseudo_labels": str(args.pseudo_labels), "gt": str(args.gt), "edits": None if store is None
              else str(args.edits), **ev.result()}
    if store is None:
        report["reliability"].pop("after")
        report["cmlr"].pop("weights_after")
    if args.plot is not None:
        tables = ev.tables()
        plot_reliability(tables["before"], args.plot, title=f"{args.pseudo_labels.name}")
        report["files"] = {"reliability_plot": str(args.plot)}
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    text = format_summary(report, before_only=store is None)
    print(f"simfuse report: {args.pseudo_labels} vs {args.gt}" + (f", edits {args.edits}" if store is not None else ""))
    print(text)
    return 0


# ------------------------------------------------------------------------------------ demo
def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import format_summary, run_demo

    report = run_demo(args.source, args.target, frames=args.frames, source_frames=args.source_frames,
                      seed=args.seed, out=args.out, gate=args.gate, progress=not args.quiet)
    print(format_summary(report))
    return 0


_COMMANDS = {
    ("memory", "build"): _cmd_memory_build,
    ("memory", "inspect"): _cmd_memory_inspect,
    ("memory", "calibrate"): _cmd_memory_calibrate,
    ("memory", "set-classes"): _cmd_memory_set_classes,
    ("repair", None): _cmd_repair,
    ("report", None): _cmd_report,
    ("demo", None): _cmd_demo,
}


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of the ``simfuse`` console script; returns the exit code (0, or 2 on an error,
    which is printed as one line ``simfuse: error: ...`` on stderr).

    argv: the arguments after ``simfuse`` (default ``sys.argv[1:]``)

    >>> main(["report", "--pseudo-labels", "missing.pkl", "--gt", "missing_dir"])
    2
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cmd = _COMMANDS.get((args.command, getattr(args, "memory_command", None)))
        if cmd is None:
            raise _CliError(f"unknown command {args.command!r}")
        return cmd(args)
    except (_CliError, ValueError, TypeError, KeyError, ImportError, OSError) as exc:
        msg = " ".join(str(exc.args[0] if isinstance(exc, KeyError) and exc.args else exc).split())
        print(f"simfuse: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("simfuse: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
