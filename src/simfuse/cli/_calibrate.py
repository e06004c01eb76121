"""``simfuse memory calibrate`` (private; :mod:`simfuse.cli` calls :func:`run`): fit the verified
gate's thresholds (:meth:`simfuse.ObjectMemory.calibrate`) from labelled **source** frames read
from an OpenPCDet KITTI infos pkl and its velodyne ``{frame_id}.bin`` scans, and save the memory
with its calibration (docs/decisions.md D-11.21).

Frames stream: the infos hold only boxes and names; each scan is read when the calibration asks
for it and dropped after, so memory stays at one scan plus the calibration's query statistics.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Callable, Dict, Iterable, Iterator, Optional, Sequence

import numpy as np

__all__ = ["run", "source_frames"]


class _Frames:
    """An iterable with a length (tqdm's total) over frames made one at a time."""

    def __init__(self, make: Callable[[], Iterator[object]], n: int) -> None:
        self._make, self._n = make, n

    def __len__(self) -> int:
        return self._n

    def __iter__(self) -> Iterator[object]:
        return self._make()


def source_frames(objects: Dict[str, object], points: Path, classes: Sequence[str], num_point_features: int,
                  max_frames: Optional[int] = None) -> Iterable[object]:
    """:class:`simfuse.repair.Frame` objects (GT boxes of ``classes``, label = position in
    ``classes`` + 1, origin zeros) in the infos' order, each scan read only when its frame is
    reached (an iterable with ``len``, re-iterable).

    objects: ``frame_id -> KittiObjects`` (:func:`simfuse.io.read_openpcdet_kitti_infos`)
    points: directory of ``{frame_id}.bin`` float32 scans (the loader of ``simfuse repair``)

    >>> import tempfile
    >>> from simfuse.io.kitti_eval import KittiObjects
    >>> d = Path(tempfile.mkdtemp())
    >>> np.zeros((5, 4), np.float32).tofile(d / "000000.bin")
    >>> objs = {"000000": KittiObjects(np.array([[10.0, 0, 0, 4, 2, 1.5, 0], [5, 5, 0, 1, 1, 2, 0]]),
    ...                                ["Car", "Pedestrian"], np.zeros((2, 4)), np.zeros(2), np.zeros(2, int), None)}
    >>> [(f.frame_id, f.points.shape, f.boxes.shape, f.labels.tolist()) for f in source_frames(objs, d, ["Car"], 4)]
    [('000000', (5, 4), (1, 7), [1])]
    """
    from ._io import points_loader
    from ..repair import Frame

    load = points_loader(points, num_point_features)
    wanted = {name: label for label, name in enumerate(classes, start=1)}
    n = len(objects) if max_frames is None else min(len(objects), max_frames)

    def frames() -> Iterator[object]:
        for fid, obj in list(objects.items())[:n]:
            names = np.asarray(obj.names, dtype=str)
            keep = np.isin(names, list(wanted))
            labels = np.array([wanted[s] for s in names[keep]], np.int64)
            yield Frame(fid, load(fid), np.asarray(obj.boxes, np.float64)[keep], labels, np.ones(labels.size),
                        (0.0, 0.0, 0.0))

    return _Frames(frames, n)


def _check_inputs(objects: Dict[str, object], args: argparse.Namespace) -> None:
    """Fail before any work on what can be checked up front: no frames, no box of --classes, a
    missing scan among the frames the calibration will read."""
    if not objects:
        raise ValueError(f"--infos: {args.infos} holds no frames")
    fids = list(objects)[: args.max_frames] if args.max_frames is not None else list(objects)
    names = sorted({str(s) for o in objects.values() for s in o.names})
    if not any(str(s) in args.classes for o in objects.values() for s in o.names):
        raise ValueError(f"--classes: no GT box of {list(args.classes)} in {args.infos} (it has {names})")
    points = Path(args.points)
    if not points.is_dir():
        raise ValueError(f"--points: not a directory: {points}")
    for fid in fids:
        path = points / f"{fid}.bin"
        if not path.is_file():
            raise ValueError(f"--points: no scan {path} for frame {fid!r} of {args.infos}")


def _summary(cal: object, out: Path, memory_dir: Path, in_place: bool) -> str:
    from ..memory import VerifyConfig

    edges = list(cal.verify.get("bins", VerifyConfig().bins))
    lo = [0] + edges
    hi = [f"{e - 1}" for e in edges] + ["inf"]
    bins = []
    for b, ((p, n), inh) in enumerate(zip(cal.counts, cal.inherited)):
        bins.append(f"{lo[b]}-{hi[b]} pts: {p} positives / {n} negatives" + (" (thresholds inherited)" if inh else ""))
    where = f"{out} (in place)" if in_place else f"{out} (from {memory_dir})"
    return (f"simfuse: calibrated the verified gate on {cal.n_frames} source frames (seed {cal.seed}); per support "
            f"bin {'; '.join(bins)}; saved to {where}")


def run(args: argparse.Namespace) -> int:
    """The ``simfuse memory calibrate`` command (module docstring)."""
    from ..io.kitti_eval import read_openpcdet_kitti_infos
    from ..memory import ObjectMemory

    for name in ("max_frames", "per_frame", "min_positives"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise ValueError(f"--{name.replace('_', '-')}: expected an int >= 1, got {v}")
    if not Path(args.directory).exists():
        raise ValueError(f"memory: no such directory: {args.directory}")
    if not Path(args.infos).is_file():
        raise ValueError(f"--infos: file not found: {args.infos}")
    # fail on a bad input before the (possibly long) pass over the frames
    memory = ObjectMemory.load(args.directory)
    objects = read_openpcdet_kitti_infos(args.infos)
    _check_inputs(objects, args)
    frames = source_frames(objects, Path(args.points), list(args.classes), args.num_point_features,
                           args.max_frames)
    try:
        calibrated = memory.calibrate(frames, seed=args.seed, min_positives=args.min_positives,
                                      max_frames=args.max_frames, per_frame=args.per_frame,
                                      progress=not args.quiet)
    except ValueError as exc:
        msg = str(exc)
        if "positive queries" in msg:  # the calibration's too-few-positives message
            msg += (f"; try a smaller --min-positives (now {args.min_positives}), more frames in --infos"
                    + (f" or a larger --max-frames (now {args.max_frames})" if args.max_frames is not None else ""))
        raise ValueError(f"calibrate: {msg}") from None
    out = Path(args.out) if args.out is not None else Path(args.directory)
    # save writes a complete new directory beside --out and swaps it in (simfuse.memory._store), so
    # in place the memory-mapped files being read stay intact until the swap; the old inodes are
    # only unlinked after it, which a POSIX mmap survives
    calibrated.save(out)
    in_place = out.absolute().resolve() == Path(args.directory).absolute().resolve()
    print(_summary(calibrated.calibration, out, Path(args.directory), in_place))
    return 0
