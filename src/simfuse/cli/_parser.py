"""The ``simfuse`` argument parser: every command's options and its ``--help`` example (private;
:func:`simfuse.cli.build_parser` is the public name)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, NoReturn, Optional

__all__ = ["build_parser"]


class _Parser(argparse.ArgumentParser):
    """argparse with usage errors on one line (``simfuse: error: ...``), exit code 2."""

    def error(self, message: str) -> NoReturn:
        msg = " ".join(str(message).split())
        sys.stderr.write(f"simfuse: error: {msg} (see `{self.prog} --help`)\n")
        sys.exit(2)


_MAIN_EXAMPLE = """examples:
  simfuse demo --out out/demo
  simfuse memory build --dbinfos data/kitti/kitti_dbinfos_train.pkl --classes Car --out memories/kitti_car
  simfuse repair --pseudo-labels ps_label/ps_label_e0.pkl --points data/drone/training/velodyne \\
      --memory memories/kitti_car --out ps_label
  simfuse report --pseudo-labels ps_label/ps_label_e0.pkl --gt data/drone --edits ps_label/simfuse_e0.npz
"""
_MEMORY_EXAMPLE = """example:
  simfuse memory build --dbinfos data/kitti/kitti_dbinfos_train.pkl --classes Car --out memories/kitti_car
  simfuse memory calibrate memories/kitti_car --infos data/kitti/kitti_infos_train.pkl \\
      --points data/kitti/training/velodyne --classes Car
  simfuse memory inspect memories/kitti_car
"""
_MEMORY_BUILD_EXAMPLE = """example:
  simfuse memory build --dbinfos data/kitti/kitti_dbinfos_train.pkl --root data/kitti \\
      --classes Car --out memories/kitti_car
"""
_MEMORY_SET_CLASSES_EXAMPLE = """example:
  simfuse memory set-classes memories/kitti_car Car
  (names class id 1 'Car' in memories/kitti_car/manifest.json; nothing else is rewritten)
"""
_MEMORY_INSPECT_EXAMPLE = """example:
  simfuse memory inspect memories/kitti_car
"""
_MEMORY_CALIBRATE_EXAMPLE = """examples:
  simfuse memory calibrate memories/kitti_car --infos data/kitti/kitti_infos_train.pkl \\
      --points data/kitti/training/velodyne --max-frames 2000
  simfuse memory calibrate memories/waymo_vehicle --infos data/waymo/waymo_infos_train.pkl \\
      --points data/waymo/waymo_processed_data --num-point-features 5
  simfuse memory calibrate memories/nus_car --infos data/nuscenes/v1.0-trainval/nuscenes_infos_10sweeps_train.pkl \\
      --points data/nuscenes/v1.0-trainval --num-point-features 5
  (stores the thresholds in the memory's manifest.json, rewriting nothing else; `simfuse repair`
  and ST3D's REPAIR_CONFIG GATE: verified then use them instead of the built-in ones; a
  calibration that would check (almost) nothing is refused with what data would fix it)
"""
_REPAIR_EXAMPLE = """example:
  simfuse repair --pseudo-labels output/ps_label/ps_label_e0.pkl \\
      --points data/drone/training/velodyne --memory memories/vehicle_car \\
      --gate paper --preset vehicle:drone --out output/ps_label
  (writes output/ps_label/repaired_ps_label_e0.pkl and output/ps_label/simfuse_e0.npz.)
  ST3D's pkl boxes are in its shifted frame: add --shift-coor with DATA_CONFIG_TAR.SHIFT_COOR
  (e.g. --shift-coor 0 0 1.6 for Waymo -> KITTI). The store records the scans it was made on; ST3D
  (which repairs at every refresh on its own FOV-cropped, shifted points) refuses on resume a store
  made on other points, naming the frame (docs/decisions.md D-23.1, examples/openpcdet/README.md)
"""
_REPORT_EXAMPLE = """example:
  simfuse report --pseudo-labels output/ps_label/ps_label_e0.pkl --gt data/drone \\
      --edits output/ps_label/simfuse_e0.npz --plot out/reliability.png
  (--gt: a KITTI-style dataset directory, its training/velodyne is the default --points; or an
  OpenPCDet infos pkl / a pkl dict frame_id -> (G, 7) boxes, with --points)
"""
_DEMO_EXAMPLE = """example:
  simfuse demo --source vehicle --target drone --frames 30 --source-frames 100 --seed 0 --out out/demo
"""


def _quiet(p: argparse.ArgumentParser) -> None:
    # SUPPRESS: a subcommand's --quiet only sets the attribute when given, so it never resets the
    # global one (simfuse --quiet demo == simfuse demo --quiet).
    p.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS, help="no progress bars")


def _sub(sub: Any, name: str, help_: str, example: str, description: Optional[str] = None) -> argparse.ArgumentParser:
    p = sub.add_parser(name, help=help_, description=description or help_, epilog=example,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    _quiet(p)
    return p


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``simfuse`` (exposed for documentation and tests).

    >>> build_parser().parse_args(["--quiet", "memory", "inspect", "m"]).quiet
    True
    """
    from ..synthetic import PRESETS

    parser = _Parser(
        prog="simfuse",
        description="Repair target-domain pseudo labels for cross-platform LiDAR 3D detection (SimFuse3D).",
        epilog=_MAIN_EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    from .. import __version__

    parser.add_argument("--version", action="version", version=f"simfuse {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    mem = sub.add_parser("memory", help="build, calibrate, name or inspect an Object Memory", epilog=_MEMORY_EXAMPLE,
                         description="Build, calibrate or inspect an Object Memory (docs/method.md §2).",
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    _quiet(mem)
    mem_sub = mem.add_subparsers(dest="memory_command", metavar="ACTION")
    mem_sub.required = True

    b = _sub(mem_sub, "build", "build an Object Memory from a gt database", _MEMORY_BUILD_EXAMPLE)
    b.add_argument("--dbinfos", required=True, type=Path, help="*_dbinfos_*.pkl of the gt database")
    b.add_argument("--root", type=Path, default=None, help="directory the records' paths are relative to (default: the pkl's)")
    b.add_argument("--classes", nargs="+", default=None,
                   help="class names to keep, in label order (OpenPCDet CLASS_NAMES order; default: all, sorted); "
                        "recorded in the memory's manifest as its class names")
    b.add_argument("--format", choices=("openpcdet", "mmdet3d"), default="openpcdet", help="database layout")
    b.add_argument("--num-point-features", type=int, default=4, help="columns per stored point (KITTI 4, nuScenes 5)")
    b.add_argument("--min-points", type=int, default=1, help="skip records with fewer points")
    b.add_argument("--out", required=True, type=Path, help="output directory of the memory")
    b.add_argument("--storage", choices=("exact", "compact"), default="exact",
                   help="exact: float32 descriptors (9.2 kB/entry) and points, the paper's exact gate; compact: "
                        "PCA codes and int16 points, approximate re-ranking (docs/decisions.md D-15.1). On disk, "
                        "whole store: 13.2 kB/entry exact, 3.8 kB/entry compact at 351k nuScenes-like entries "
                        "(more on small memories: fixed-size parts; docs/decisions.md D-23.22)")

    i = _sub(mem_sub, "inspect", "summarise a saved Object Memory", _MEMORY_INSPECT_EXAMPLE)
    i.add_argument("directory", type=Path, help="a directory written by `simfuse memory build`")
    i.add_argument("--json", action="store_true", help="print the summary as JSON")
    i.add_argument("--study-queries", type=int, default=500, help="entries used for the leave-one-out similarity quantiles")

    s = _sub(mem_sub, "set-classes", "record the class names of a saved Object Memory (rewrites only its manifest)",
             _MEMORY_SET_CLASSES_EXAMPLE,
             "Name the class ids of a saved Object Memory, e.g. one built before simfuse recorded names: NAME i "
             "names class id i (OpenPCDet CLASS_NAMES order, as given to `memory build --classes`). Rewrites "
             "only manifest.json, atomically; adapters then check the names against the dataset's.")
    s.add_argument("directory", type=Path, help="a directory written by `simfuse memory build`")
    s.add_argument("names", nargs="+", metavar="NAME", help="class names in id order (id 1 first)")
    s.add_argument("--force", action="store_true", help="replace class names the memory already records")

    c = _sub(mem_sub, "calibrate", "fit the verified gate's thresholds from labelled source frames",
             _MEMORY_CALIBRATE_EXAMPLE,
             "Calibrate a saved Object Memory for the verified gate (simfuse.gate.calibrate, docs/decisions.md "
             "D-11.18): queries made from the GT boxes of labelled SOURCE frames (whole scans, not gt-database "
             "crops) fit its thresholds per support bin; no target labels. Saves the memory with the "
             "calibration atomically (default: in place, rewriting only manifest.json); prints per bin the positives, "
             "negatives and thresholds. Refuses a calibration that would check (almost) nothing, saying per bin "
             "what data would fix it (docs/decisions.md D-23.12).")
    c.add_argument("directory", type=Path, help="a directory written by `simfuse memory build`")
    c.add_argument("--infos", required=True, type=Path, metavar="PKL",
                   help="infos of the labelled source frames: OpenPCDet KITTI / nuScenes / Waymo "
                        "(kitti_infos_train.pkl, nuscenes_infos_10sweeps_train.pkl, waymo_infos_train.pkl) or "
                        "MMDetection3D v2 (data_list) infos of KITTI, nuScenes or Waymo")
    c.add_argument("--points", required=True, type=Path, metavar="DIR",
                   help="where the scans are: KITTI velodyne/ ({frame_id}.bin), the nuScenes data root (infos' "
                        "lidar_path under it), Waymo's waymo_processed_data/, MMDetection3D's points directory "
                        "(lidar_points.lidar_path under it)")
    c.add_argument("--format", choices=("auto", "openpcdet-kitti", "openpcdet-nuscenes", "openpcdet-waymo", "mmdet3d"),
                   default="auto", help="infos layout (default: recognised from the file)")
    c.add_argument("--classes", nargs="+", default=None, metavar="NAME",
                   help="GT class names whose boxes are positives (default: the memory's recorded class names; "
                        "when given they must be the same; required for a memory without names)")
    c.add_argument("--num-point-features", type=int, default=4,
                   help="point columns to use (default 4; nuScenes and Waymo 5, as OpenPCDet reads them)")
    c.add_argument("--origin", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("X", "Y", "Z"),
                   help="sensor position in the scans' frame, default 0 0 0 (as `simfuse repair --origin`)")
    c.add_argument("--max-frames", type=int, default=None, metavar="N", help="use the first N frames (default: all)")
    c.add_argument("--per-frame", type=int, default=8, help="GT objects queried per frame (default 8)")
    c.add_argument("--min-positives", type=int, default=20,
                   help="positive queries a support bin needs to fit its own thresholds (default 20; more than 2, "
                        "fewer cannot fit anything, docs/decisions.md D-23.12)")
    c.add_argument("--seed", type=int, default=0, help="seed of the query jitter (default 0)")
    c.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="write the calibrated memory here (default: replace DIRECTORY, atomically)")

    r = _sub(sub, "repair", "repair ST3D / OpenPCDet pseudo labels with an Object Memory", _REPAIR_EXAMPLE,
             "Repair an ST3D pseudo-label pkl (rows with label > 0) against an Object Memory: gated retrieval "
             "and Target Simulation (docs/method.md §2.4, §3; the verified gate by default, docs/decisions.md "
             "D-11.18). Writes the repaired records and the edit store.")
    r.add_argument("--pseudo-labels", required=True, type=Path, metavar="PKL", help="ST3D ps_label_e{E}.pkl")
    r.add_argument("--points", required=True, type=Path, metavar="DIR",
                   help="directory of {frame_id}.bin float32 scans, the frame the pseudo boxes were predicted in")
    r.add_argument("--num-point-features", type=int, default=4, help="columns per point in the .bin files (default 4)")
    r.add_argument("--memory", required=True, type=Path, metavar="DIR", help="a directory written by `simfuse memory build`")
    r.add_argument("--classes", nargs="+", default=None, metavar="NAME",
                   help="the detector's class names, label 1 first (ST3D's CLASS_NAMES); checked against the "
                        "memory's names (default: the memory's own)")
    r.add_argument("--epoch", type=int, default=None,
                   help="refresh epoch E (default: read from ps_label_e{E}.pkl; must agree with it)")
    r.add_argument("--out", required=True, type=Path, metavar="DIR",
                   help="output directory: repaired_ps_label_e{E}.pkl and simfuse_e{E}.npz")
    r.add_argument("--gate", choices=("verified", "paper"), default="verified",
                   help="verified (default): RepairConfig(), wants a calibrated memory (`simfuse memory calibrate`), "
                        "else a warning and built-in thresholds; paper: RepairConfig.paper(), docs/method.md §2.4")
    r.add_argument("--preset", default=None, metavar="SOURCE:TARGET",
                   help="with --gate paper: Target Simulation preset of a platform pair, e.g. vehicle:drone "
                        "(default: SimulationConfig())")
    r.add_argument("--shift-coor", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="add this to every scan point's xyz before repairing: ST3D's DATA_CONFIG_TAR.SHIFT_COOR "
                        "(its ps_label pkl boxes are in that shifted frame, the scans on disk are not; "
                        "docs/decisions.md D-23.2). Default: none")
    r.add_argument("--origin", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="sensor position in the (shifted) scans' frame; default: the --shift-coor, else 0 0 0")
    r.add_argument("--no-frame-check", action="store_true",
                   help="skip the check that the pseudo boxes hold points of their scans (refused when most hold "
                        "none: boxes and scans in different frames, e.g. a missing --shift-coor)")
    r.add_argument("--overwrite", action="store_true",
                   help="replace an edit store at the output path made on other scans / origin / memory / settings "
                        "(default: refuse)")
    r.add_argument("--chunk-frames", type=int, default=64, help="frames encoded and queried together (default 64)")
    r.add_argument("--processes", type=int, default=0, metavar="N",
                   help="forked worker processes for the per-frame repair work (default 0: none); pays for the "
                        "verified gate on multi-core machines, Linux only; the same output for any N")

    p = _sub(sub, "report", "reliability table (paper Fig. 5) and repair metrics of pseudo labels vs GT",
             _REPORT_EXAMPLE,
             "Measure an ST3D pseudo-label pkl (rows with label > 0) against ground truth: the paper's Fig. 5 "
             "table (fraction with IoU >= 0.5 by confidence x in-box points), IoU, yaw error, points per object, "
             "box-point consistency; before/after repair when --edits is given.")
    p.add_argument("--pseudo-labels", required=True, type=Path, metavar="PKL", help="ST3D ps_label_e{E}.pkl (the raw one)")
    p.add_argument("--gt", required=True, type=Path, metavar="DIR_OR_PKL",
                   help="KITTI-style dataset directory (label_2 + calib), OpenPCDet infos pkl, or pkl dict frame_id -> boxes")
    p.add_argument("--points", type=Path, default=None, metavar="DIR",
                   help="directory of {frame_id}.bin scans (default: the --gt dataset's velodyne/)")
    p.add_argument("--num-point-features", type=int, default=4, help="columns per point in the .bin files (default 4)")
    p.add_argument("--edits", type=Path, default=None, metavar="NPZ", help="simfuse_e{E}.npz from `simfuse repair`")
    p.add_argument("--gt-classes", nargs="+", default=None, metavar="NAME", help="GT class names to keep (default: all)")
    p.add_argument("--iou-threshold", type=float, default=0.5, help="3D IoU of a reliable box (default 0.5)")
    p.add_argument("--origin", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("X", "Y", "Z"),
                   help="sensor position in the scans' frame, default 0 0 0")
    p.add_argument("--shift-coor", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="add this to every scan point's xyz (ST3D's SHIFT_COOR, as for `simfuse repair`); default none")
    p.add_argument("--plot", type=Path, default=None, metavar="PNG", help="also write the Fig. 5 heat map (.png/.svg/.pdf)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")

    d = _sub(sub, "demo", "the whole method on the synthetic world, measured against GT", _DEMO_EXAMPLE,
             "Build a memory from SOURCE scenes, emulate teacher pseudo labels on TARGET scenes, repair them with "
             "the library's defaults (verified gate on a memory calibrated from source scenes; --gate paper: "
             "the paper's repair with the pair's preset) and report against GT (report.json + PNG pictures in --out).")
    d.add_argument("--source", default="vehicle", choices=sorted(PRESETS), help="source platform (default vehicle)")
    d.add_argument("--target", default="drone", choices=sorted(PRESETS), help="target platform (default drone)")
    from .demo import DEFAULT_FRAMES, DEFAULT_SOURCE_FRAMES

    d.add_argument("--frames", type=int, default=DEFAULT_FRAMES, help=f"target scenes (default {DEFAULT_FRAMES})")
    d.add_argument("--source-frames", type=int, default=DEFAULT_SOURCE_FRAMES,
                   help=f"source scenes in the memory (default {DEFAULT_SOURCE_FRAMES})")
    d.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    d.add_argument("--out", type=Path, default=Path("out/demo"), help="output directory (default out/demo)")
    d.add_argument("--gate", choices=("verified", "paper"), default="verified",
                   help="verified (default): RepairConfig(); paper: RepairConfig.paper() with the pair's preset")
    return parser
