"""``simfuse memory calibrate`` (private; :mod:`simfuse.cli` calls :func:`run`): fit the verified
gate's thresholds (:func:`simfuse.gate.calibrate`) from labelled **source** frames — the
infos of OpenPCDet's KITTI, nuScenes or Waymo datasets or MMDetection3D's v2 infos and their point
files (:mod:`simfuse.cli._sources`) — and save the memory with its calibration (docs/decisions.md
D-11.21, D-23.12 .. D-23.16).

Frames stream: the infos hold only boxes and names; each scan is read when the calibration asks
for it and dropped after, so memory stays at one scan plus the calibration's query statistics.
In place, only the memory's manifest.json is rewritten (:meth:`ObjectMemory.save`).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Callable, Dict, Iterable, Iterator, List, Optional, Sequence

import numpy as np

__all__ = ["run", "source_frames", "summary_lines", "memory_frame_ids"]


class _Frames:
    """An iterable with a length (tqdm's total) over frames made one at a time."""

    def __init__(self, make: Callable[[], Iterator[object]], n: int) -> None:
        self._make, self._n = make, n

    def __len__(self) -> int:
        return self._n

    def __iter__(self) -> Iterator[object]:
        return self._make()


def _box_keys(boxes: np.ndarray) -> list:
    """Centimetre-rounded ``x y z dx dy dz`` of (M, 7) boxes, as hashable keys."""
    q = np.round(np.asarray(boxes, np.float64).reshape(-1, 7)[:, :6] * 100.0).astype(np.int64)
    return [row.tobytes() for row in q]


def memory_frame_ids(memory: object, infos: Sequence[object]) -> List[Optional[str]]:
    """Per info, the memory's frame id of that frame, found by content: the memory entry whose box
    equals (to the centimetre) one of the frame's GT boxes; None when none does (a frame the memory
    was not built from).

    The calibration excludes a frame's own entries from its queries by frame id (D-11.3), but the
    gt databases name frames their own way: OpenPCDet's nuScenes database by the info's position
    (``image_idx = idx``), its Waymo database by ``sample_idx`` within the sequence, KITTI and
    MMDetection3D by the sample index; matching boxes does not depend on which (D-23.13).
    """
    keys = _box_keys(np.asarray(memory.boxes))
    fids = np.asarray(memory.frame_ids)
    owner: Dict[bytes, str] = {}
    for k, f in zip(keys, fids):
        owner.setdefault(k, str(f))
    out: List[Optional[str]] = []
    for info in infos:
        hits = [owner[k] for k in _box_keys(info.boxes) if k in owner]
        if info.frame_id in hits or not hits:  # the infos' own id where the database uses it
            out.append(info.frame_id if hits else None)
        else:  # the frame matching most of its boxes (a static object may repeat in other frames)
            out.append(max(sorted(set(hits)), key=hits.count))
    return out


def source_frames(infos: Sequence[object], fmt: str, classes: Dict[str, int], num_point_features: int,
                  max_frames: Optional[int] = None, origin: Sequence[float] = (0.0, 0.0, 0.0),
                  frame_ids: Optional[Sequence[Optional[str]]] = None) -> Iterable[object]:
    """:class:`simfuse.repair.Frame` objects (GT boxes of ``classes``, a name -> class id mapping) in
    the infos' order, each scan read only when its frame is reached (an iterable with ``len``,
    re-iterable).

    infos: :class:`simfuse.cli._sources.SourceInfo` records (:func:`~simfuse.cli._sources.read_source_infos`)
    fmt: their format (how a scan is read, :func:`~simfuse.cli._sources.load_scan`)
    origin: (3,) — the sensor position in the scans' frame (every frame)
    frame_ids: per info, the id to give its frame (:func:`memory_frame_ids`; None entries and the
      default keep the info's own id)

    >>> import tempfile
    >>> from simfuse.cli._sources import SourceInfo
    >>> d = Path(tempfile.mkdtemp())
    >>> np.zeros((5, 4), np.float32).tofile(d / "000000.bin")
    >>> info = SourceInfo("000000", np.array([[10.0, 0, 0, 4, 2, 1.5, 0], [5, 5, 0, 1, 1, 2, 0]]), ["Car", "Pedestrian"],
    ...                   d / "000000.bin")
    >>> [(f.frame_id, f.points.shape, f.boxes.shape, f.labels.tolist())
    ...  for f in source_frames([info], "openpcdet-kitti", {"Car": 1}, 4)]
    [('000000', (5, 4), (1, 7), [1])]
    """
    from ._sources import load_scan
    from ..repair import Frame

    n = len(infos) if max_frames is None else min(len(infos), max_frames)
    org = tuple(float(v) for v in origin)

    def frames() -> Iterator[object]:
        for j, info in enumerate(list(infos)[:n]):
            keep = np.array([name in classes for name in info.names], bool).reshape(-1)
            labels = np.array([classes[name] for name, k in zip(info.names, keep) if k], np.int64)
            fid = info.frame_id if frame_ids is None or frame_ids[j] is None else frame_ids[j]
            yield Frame(fid, load_scan(info, fmt, num_point_features),
                        np.asarray(info.boxes, np.float64).reshape(-1, 7)[keep], labels, np.ones(labels.size), org)

    return _Frames(frames, n)


def _classes(memory: object, given: Optional[Sequence[str]], directory: Path) -> Dict[str, int]:
    """name -> class id of the GT boxes that are positives: the memory's recorded names of the ids
    it holds (D-23.10); ``--classes`` when given must name the same classes."""
    names = memory.class_names
    ids = sorted(int(i) for i in np.unique(np.asarray(memory.labels)))
    if names is None:
        if not given:
            raise ValueError(f"--classes: required, {directory} records no class names (built before simfuse "
                             f"recorded them); or record them once: `simfuse memory set-classes {directory} NAME ...`")
        if len(set(given)) != len(given):
            raise ValueError(f"--classes: expected unique names, got {list(given)}")
        return {name: k for k, name in enumerate(given, start=1)}
    held = {names[i - 1]: i for i in ids}
    if given and set(given) != set(held):
        raise ValueError(f"--classes: {list(given)} do not match the classes of {directory}, {sorted(held)} (its "
                         f"manifest's class names {list(names)}, ids held {ids}); a calibration must query the objects "
                         f"the memory holds, no other (leave --classes out to use the manifest's)")
    return held


def _check_inputs(infos: Sequence[object], classes: Dict[str, int], args: argparse.Namespace) -> None:
    """Fail before any work on what can be checked up front: no frames, no box of the classes, a
    missing scan among the frames the calibration will read."""
    if not infos:
        raise ValueError(f"--infos: {args.infos} holds no frames")
    use = list(infos)[: args.max_frames] if args.max_frames is not None else list(infos)
    have = sorted({str(s) for i in infos for s in i.names})
    if not any(s in classes for i in infos for s in i.names):
        raise ValueError(f"--classes: no GT box of {sorted(classes)} in {args.infos} (it has {have})")
    points = Path(args.points)
    if not points.is_dir():
        raise ValueError(f"--points: not a directory: {points}")
    for info in use:
        if not info.scan.is_file():
            raise ValueError(f"--points: no scan {info.scan} for frame {info.frame_id!r} of {args.infos}")


def summary_lines(cal: object) -> list:
    """One line per support bin: its point range, positives, negatives and thresholds.

    >>> from simfuse.gate import GateCalibration, VerifiedGate
    >>> cal = GateCalibration(((0.1, 1.0, -1.0),) * 4, VerifiedGate().signature(), {}, counts=((3, 4),) * 4,
    ...                       inherited=(True, False, False, False))
    >>> summary_lines(cal)[0]
    '  0-9 pts: 3 positives / 4 negatives, thresholds coverage >= 0.1, free space <= 1, cosine >= -1 (inherited)'
    """
    from ..gate import VerifiedGate

    edges = list(cal.verify.get("bins", VerifiedGate().bins))
    lo = [0] + edges
    hi = [f"{e - 1}" for e in edges] + ["inf"]
    out = []
    for b, ((p, n), t, inh) in enumerate(zip(cal.counts, cal.thresholds, cal.inherited)):
        out.append(f"  {lo[b]}-{hi[b]} pts: {p} positives / {n} negatives, thresholds coverage >= {t[0]:g}, free "
                   f"space <= {t[1]:g}, cosine >= {t[2]:g}" + (" (inherited)" if inh else ""))
    return out


def run(args: argparse.Namespace) -> int:
    """The ``simfuse memory calibrate`` command (module docstring)."""
    from ._sources import check_point_features, read_source_infos
    from ..gate import calibrate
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
    classes = _classes(memory, args.classes, Path(args.directory))
    fmt, infos = read_source_infos(Path(args.infos), Path(args.points), args.format)
    check_point_features(fmt, args.num_point_features)
    _check_inputs(infos, classes, args)
    use = infos if args.max_frames is None else infos[: args.max_frames]
    own = memory_frame_ids(memory, use)
    frames = source_frames(infos, fmt, classes, args.num_point_features, args.max_frames, tuple(args.origin), own)
    try:
        calibrated = calibrate(memory, frames, seed=args.seed, min_positives=args.min_positives,
                               max_frames=args.max_frames, per_frame=args.per_frame, progress=not args.quiet)
    except ValueError as exc:
        msg = str(exc)
        if msg.startswith("frames: ") and args.max_frames is not None:  # the calibration's data-shortage messages
            msg += f"; --max-frames {args.max_frames} limits the frames read from --infos"
        if msg.startswith("min_positives: "):
            msg = "--" + msg.replace("_", "-", 1)
        raise ValueError(f"calibrate: {msg}") from None
    out = Path(args.out) if args.out is not None else Path(args.directory)
    in_place = out.absolute().resolve() == Path(args.directory).absolute().resolve()
    # in place only manifest.json is rewritten (atomically; D-23.16); elsewhere a complete copy
    calibrated.save(out)
    cal = calibrated.calibration
    where = f"{out} (in place: only manifest.json rewritten)" if in_place else f"{out} (from {args.directory})"
    print(f"simfuse: calibrated the verified gate of {len(memory)} entries of classes {sorted(classes)} on "
          f"{cal.n_frames} source frames ({fmt} infos, seed {cal.seed}; {sum(f is not None for f in own)} of them "
          f"found in the memory, their own entries excluded from their queries); saved to {where}; per support bin:")
    for line in summary_lines(cal):
        print(line)
    return 0
