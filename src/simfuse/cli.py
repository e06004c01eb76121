"""The ``simfuse`` command-line tool.

Errors are printed as one readable line (``simfuse: error: ...``) with exit code 2; ``--quiet``
turns progress bars off.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np

__all__ = ["main", "build_parser"]


class _CliError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


_MEMORY_BUILD_EXAMPLE = """example:
  simfuse memory build --dbinfos data/kitti/kitti_dbinfos_train.pkl --root data/kitti \\
      --classes Car --out memories/kitti_car
"""
_MEMORY_INSPECT_EXAMPLE = """example:
  simfuse memory inspect memories/kitti_car
"""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``simfuse`` (exposed for documentation and tests)."""
    parser = argparse.ArgumentParser(
        prog="simfuse",
        description="Repair target-domain pseudo labels for cross-platform LiDAR 3D detection.",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    mem = sub.add_parser("memory", help="build or inspect an Object Memory")
    mem_sub = mem.add_subparsers(dest="memory_command", metavar="ACTION")
    mem_sub.required = True

    b = mem_sub.add_parser(
        "build",
        help="build an Object Memory from a gt database",
        epilog=_MEMORY_BUILD_EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    b.add_argument("--dbinfos", required=True, type=Path, help="*_dbinfos_*.pkl of the gt database")
    b.add_argument("--root", type=Path, default=None, help="directory the records' paths are relative to (default: the pkl's)")
    b.add_argument("--classes", nargs="+", default=None, help="class names to keep, in label order (default: all)")
    b.add_argument("--format", choices=("openpcdet", "mmdet3d"), default="openpcdet", help="database layout")
    b.add_argument("--num-point-features", type=int, default=4, help="columns per stored point (KITTI 4, nuScenes 5)")
    b.add_argument("--min-points", type=int, default=1, help="skip records with fewer points")
    b.add_argument("--out", required=True, type=Path, help="output directory of the memory")
    b.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS, help="no progress bars")

    i = mem_sub.add_parser(
        "inspect",
        help="summarise a saved Object Memory",
        epilog=_MEMORY_INSPECT_EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    i.add_argument("directory", type=Path, help="a directory written by `simfuse memory build`")
    i.add_argument("--json", action="store_true", help="print the summary as JSON")
    i.add_argument("--study-queries", type=int, default=500, help="entries used for the leave-one-out similarity quantiles")
    i.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS, help="no progress bars")
    return parser


def _cmd_memory_build(args: argparse.Namespace) -> int:
    from .io.gt_database import iter_mmdet3d_gt_database, iter_openpcdet_gt_database
    from .memory import MemoryConfig, ObjectMemory

    reader = iter_openpcdet_gt_database if args.format == "openpcdet" else iter_mmdet3d_gt_database
    instances = reader(
        args.dbinfos,
        args.root,
        classes=args.classes,
        min_points=args.min_points,
        num_point_features=args.num_point_features,
    )
    memory = ObjectMemory.build(instances, config=MemoryConfig(), progress=not args.quiet)
    memory.save(args.out)
    print(f"simfuse: wrote {len(memory)} entries to {args.out} (skipped {memory.n_skipped} unencodable)")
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


def _cmd_memory_inspect(args: argparse.Namespace) -> int:
    from .memory import ObjectMemory

    memory = ObjectMemory.load(args.directory)
    labels = np.asarray(memory.labels)
    counts = np.asarray(memory.points_per_entry)
    per_class = {int(c): int(n) for c, n in zip(*np.unique(labels, return_counts=True))}
    summary = {
        "directory": str(args.directory),
        "entries": len(memory),
        "per_class": per_class,
        "points_per_entry": {
            "min": int(counts.min()) if counts.size else 0,
            "median": float(np.median(counts)) if counts.size else 0.0,
            "max": int(counts.max()) if counts.size else 0,
        },
    }
    if len(memory) > 1:
        study = memory.similarity_study(n_queries=min(args.study_queries, len(memory)), seed=0)
        summary["similarity_study"] = study.as_dict() if hasattr(study, "as_dict") else study
    if args.json:
        print(json.dumps(summary, indent=2, default=float))
        return 0
    print(f"Object Memory {args.directory}: {len(memory)} entries")
    for c, n in per_class.items():
        print(f"  class {c}: {n}")
    print("points per entry:")
    for line in _histogram_lines(counts):
        print(line)
    if "similarity_study" in summary:
        print("leave-one-out similarity quantiles:")
        print(json.dumps(summary["similarity_study"], indent=2, default=float))
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of the ``simfuse`` console script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "memory" and args.memory_command == "build":
            return _cmd_memory_build(args)
        if args.command == "memory" and args.memory_command == "inspect":
            return _cmd_memory_inspect(args)
        raise _CliError(f"unknown command {args.command!r}")
    except (_CliError, ValueError, TypeError, FileNotFoundError, OSError) as exc:
        msg = " ".join(str(exc).split())
        print(f"simfuse: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
