"""The verified gate: size-consistent candidates, posed at the pseudo box and scored by how much
of the observed object they explain (private; public names re-exported by :mod:`simfuse.gate`).

Beyond the paper (issue 11; docs/decisions.md D-11.2). The paper's gate (docs/method.md §2.4) accepts on
descriptor cosine alone, which on our transfers barely separates good, poorly localised and false
pseudo objects (D-11.2). This gate, in the spirit of spatial verification in image retrieval:

1. **Candidates**: the ``pool`` best entries by exact cosine (the §2.4 re-rank, ``K' = 32``).
2. **Size consistency**: an entry whose box differs from the pseudo box by more than ``size_tol``
   in ``|log(dim_source / dim_pseudo)|`` on any of (dx, dy, dz) is dropped (its size would be
   imposed on the replacement box, docs/method.md §3 step 6).
3. **Geometric verification**: the first ``candidates`` size-consistent entries are posed at the
   pseudo box exactly as Target Simulation with ``heading="pseudo"`` poses them (bottom faces
   aligned, turned onto the pseudo heading by the flip closer to the ray alignment), and scored by
   their **coverage**: the fraction of the observed non-ground points inside the pseudo box that
   lie within ``radius`` of a posed source point. The best-covering candidate wins (ties: cosine).
4. **Free space**: of the target rays that cross the replacement box and meet the winner's posed
   surface, the fraction whose real return lies beyond it (:func:`free_space`): the target sensor
   saw through the posed object.
5. **Thresholds per point-support bin** (support = points inside the pseudo box, the crop of
   docs/method.md §2.1): accept iff ``coverage >= t_cov``, ``free_space <= t_fs`` and
   ``cosine >= t_cos`` of its bin, with the
   thresholds from :func:`simfuse.gate.calibrate` (source data only), given explicitly, or the
   documented built-in fallback :data:`BUILTIN_THRESHOLDS`.
6. **Class**: the §2.4 vote over the size-consistent candidates among the top ``K`` (``delta_n``).
6b. **Overflow** (opt-in, ``max_overflow``; D-25.10): a query whose column above the pseudo box
   holds more than ``max_overflow`` of the column's points is rejected (:func:`overflow_share`).
7. **Registration** (accepted rows): the BEV translation, within ``+-search`` metres, that best
   fits the posed source to the observed non-ground points around the box, counted inside the
   ``footprint`` box (:func:`register_bev`, :func:`footprint_dims`); Target Simulation then poses
   the source at the shifted box.

The signals measured and those that did not work: docs/decisions.md D-11.2. Settings:
:class:`simfuse.gate.VerifiedGate`; the loop over boxes: :mod:`simfuse.gate._verified` (its
independent reference :mod:`simfuse.gate._verified_naive`).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Tuple

import numpy as np

from ..boxes import _xyz_from_box_frame, _xyz_to_box_frame
from ..simulation import pseudo_heading_turn, viewpoint_angles

__all__ = ["VerifiedMatch", "BUILTIN_THRESHOLDS", "OVERFLOW_BAND", "overflow_share", "coverage", "coverage_naive",
           "free_space", "free_space_naive", "register_bev", "register_bev_naive", "footprint_dims",
           "pose_in_box_frame", "to_box_frame", "from_box_frame"]

#: Built-in ``(coverage, free_space, cosine)`` thresholds per support bin of ``VerifiedGate().bins``,
#: the fallback for a memory without calibration (``thresholds="auto"`` warns when it uses them):
#: the source-only calibration of a synthetic ``vehicle`` memory (docs/decisions.md D-11.3).
BUILTIN_THRESHOLDS: Tuple[Tuple[float, float, float], ...] = ((0.0, 1.0, -1.0), (0.15, 1.0, -1.0), (0.15, 1.0, -1.0),
                                                              (0.3, 1.0, -1.0))


class VerifiedMatch(NamedTuple):
    """Outcome of the verified gate for Q queries (the fields :func:`~simfuse.repair.repair_scan`
    reads from a :class:`~simfuse.memory.QueryResult`, plus the verification's own).

    >>> import numpy as np
    >>> m = VerifiedMatch(np.array([True]), np.array([3]), np.float32([0.99]), np.array([1]), np.array([[3, -1]]),
    ...                   np.float32([0.6]), np.float32([0.1]), np.array([120]), np.zeros((1, 2)), np.float32([0.991]))
    >>> m.accepted.tolist(), m.coverage.tolist(), m.shift.shape
    ([True], [0.6000000238418579], (1, 2))
    """

    accepted: np.ndarray
    """(Q,) bool — verified and above the thresholds of its support bin."""
    index: np.ndarray
    """(Q,) int64 — the chosen (best-covering size-consistent) entry when accepted, else -1."""
    similarity: np.ndarray
    """(Q,) float32 — cosine of the chosen entry (of the top-1 when none was size-consistent);
    -1.0 for a query without candidates."""
    label: np.ndarray
    """(Q,) int64 — the voted class when accepted, else 0."""
    neighbours: np.ndarray
    """(Q, K) int64 — the size-consistent voters, padded with -1."""
    coverage: np.ndarray
    """(Q,) float32 — coverage of the chosen entry (0 when nothing was posed)."""
    free_space: np.ndarray
    """(Q,) float32 — free-space violation fraction of the chosen entry (1 when nothing was posed
    or no ray met it)."""
    support: np.ndarray
    """(Q,) int64 — points inside the pseudo box."""
    shift: np.ndarray
    """(Q, 2) float64 — registration translation in the pseudo box frame (x along the heading),
    metres; zeros where not accepted or ``register=False``."""
    top1_similarity: np.ndarray
    """(Q,) float32 — the plain top-1 cosine (what the paper's gate thresholds)."""


# ------------------------------------------------------------------------------------ geometry
# the box frame is boxes.py's (one implementation); these names are the gate's for it
to_box_frame = _xyz_to_box_frame
from_box_frame = _xyz_from_box_frame


def view_flip(source_points: np.ndarray, source_box: np.ndarray, source_origin: np.ndarray,
              target_median: np.ndarray, box: np.ndarray, origin: np.ndarray) -> bool:
    """True when ``heading="pseudo"`` Target Simulation turns the source by ``yaw_t - yaw_s + pi``
    rather than ``yaw_t - yaw_s`` (the flip closer to the ray alignment ``d_yaw``, docs/method.md §3
    steps 1-2): :func:`simfuse.simulation.viewpoint_angles` and
    :func:`simfuse.simulation.pseudo_heading_turn`, the simulation's own rule.

    source_points: (P, 3+C) float; source_box, box: (7,) float; source_origin, origin: (3,) float;
    target_median: (3,) float — the median of the target crop (the box centre when empty)."""
    d_yaw, _ = viewpoint_angles(np.asarray(source_points, np.float64), np.asarray(source_origin, np.float64),
                                np.asarray(target_median, np.float64)[None], np.asarray(box, np.float64),
                                np.asarray(origin, np.float64), 0.0)
    return pseudo_heading_turn(float(box[6]), float(source_box[6]), d_yaw)[1]


def pose_in_box_frame(source_points: np.ndarray, source_box: np.ndarray, flip: bool, box: np.ndarray) -> np.ndarray:
    """(P, 3) float64 — source points posed at ``box`` as ``heading="pseudo"`` Target Simulation
    poses them (pitch 0), expressed in ``box``'s frame: the source box frame, turned by pi when
    ``flip``, lifted so that the bottom faces meet (docs/method.md §3 step 4).

    >>> pts = np.array([[5.0, 1.0, -1.0]])
    >>> pose_in_box_frame(pts, np.array([5.0, 0, -1, 4, 2, 1.6, 0]), True, np.array([0, 0, 0, 4, 2, 1.4, 0])).tolist()
    [[-0.0, -1.0, 0.10000000000000009]]
    """
    loc = to_box_frame(source_points, source_box)
    if flip:
        loc[:, :2] *= -1.0
    loc[:, 2] += (float(source_box[5]) - float(box[5])) / 2.0
    return loc


def coverage(observed: np.ndarray, posed: np.ndarray, radius: float) -> float:
    """Fraction of ``observed`` points within ``radius`` (Euclidean) of a ``posed`` point; 0 when
    either set is empty. observed: (O, 3) float; posed: (P, 3) float. A numba kernel (a grid over
    the observed points); :func:`coverage_naive` is the reference.

    >>> coverage(np.array([[0.0, 0, 0], [1.0, 0, 0]]), np.array([[0.1, 0, 0]]), 0.2)
    0.5
    """
    if observed.shape[0] == 0 or posed.shape[0] == 0:
        return 0.0
    from ._verify_kernels import _coverage_kernel

    n = _coverage_kernel(np.ascontiguousarray(np.asarray(observed, np.float64)[:, :3]),
                         np.ascontiguousarray(np.asarray(posed, np.float64)[:, :3]), float(radius))
    return n / observed.shape[0]


def _coverage_kdtree(observed: np.ndarray, posed: np.ndarray, radius: float) -> float:
    """:func:`coverage` with scipy's cKDTree (the code before the kernel; the naive gate's, so that
    its timing is the old one's)."""
    if observed.shape[0] == 0 or posed.shape[0] == 0:
        return 0.0
    from scipy.spatial import cKDTree

    d, _ = cKDTree(posed).query(observed, distance_upper_bound=radius * (1 + 1e-12) + 1e-12)
    # cKDTree's bound is exclusive; compare the returned distances to the inclusive radius.
    return float(np.mean(d <= radius))


def coverage_naive(observed: np.ndarray, posed: np.ndarray, radius: float) -> float:
    """Reference for :func:`coverage`: all pairwise distances."""
    if observed.shape[0] == 0 or posed.shape[0] == 0:
        return 0.0
    d = np.sqrt(((np.asarray(observed, np.float64)[:, None, :] - np.asarray(posed, np.float64)[None]) ** 2).sum(-1))
    return float(np.mean(d.min(axis=1) <= radius))


_FS_MARGIN = 0.3  # metres: a return this far beyond the posed surface passed through it


def free_space(posed_world: np.ndarray, box: np.ndarray, rays: Any, neighbours: int = 4) -> Tuple[float, int]:
    """``(violation fraction, rays)``: of the target rays that cross ``box`` and meet the posed
    surface (within the source's sampling spacing, :func:`simfuse._rays.surface_depth`), the
    fraction whose real return lies more than 0.3 m *beyond* it (the target sensor saw through
    the posed object), among those that either passed through or returned within 0.3 m of it (a
    return in front is an occluder, no evidence). ``(1.0, 0)`` when no ray meets the surface.
    :func:`free_space_naive` is the reference.

    posed_world: (P, 3) float — posed source points in the scan frame; box: (7,) float — the
    replacement box; rays: :class:`simfuse._rays.ScanRays` of the whole target scan.
    """
    return _free_space(posed_world, box, rays, neighbours, naive=False)


def _free_space(posed_world: np.ndarray, box: np.ndarray, rays: Any, neighbours: int, naive: bool) -> Tuple[float, int]:
    """:func:`free_space` on the numba kernels, or (``naive``) on their numpy/scipy references
    (the code before issue 11's speed-up, docs/decisions.md D-11.10; same answers)."""
    from .. import _rays as r

    if posed_world.shape[0] == 0:
        return 1.0, 0
    w = (r.rays_in_box_naive if naive else r.rays_in_box)(rays, np.asarray(box, np.float64))
    if w.size == 0:
        return 1.0, 0
    tol = (r.surface_tolerance_naive if naive else r.surface_tolerance)(np.asarray(posed_world, np.float64),
                                                                        neighbours, 0.05, 0.3)
    t, _ = (r.surface_depth_naive if naive else r.surface_depth)(posed_world, rays.dirs[w], rays.origin, tol)
    rr = rays.ranges[w]
    met = np.isfinite(t)
    through = int(np.count_nonzero(met & (rr > t + _FS_MARGIN)))
    near = int(np.count_nonzero(met & (np.abs(rr - t) <= _FS_MARGIN)))
    n = through + near
    return (through / n if n else 1.0), n


def free_space_naive(posed_world: np.ndarray, box: np.ndarray, rays: Any, neighbours: int = 4) -> Tuple[float, int]:
    """Reference for :func:`free_space`: every ray of the scan against every posed point."""
    from .._rays import slab, surface_tolerance

    p = np.asarray(posed_world, np.float64)
    if p.shape[0] == 0:
        return 1.0, 0
    tol = surface_tolerance(p, neighbours, 0.05, 0.3)
    pv = p - rays.origin
    through = near = 0
    for r in range(rays.dirs.shape[0]):
        d = rays.dirs[r]
        if not slab(d[None], rays.origin, np.asarray(box, np.float64))[0][0]:
            continue
        ts = [float(v @ d) for v in pv if float(v @ d) > 0 and float(v @ v) - float(v @ d) ** 2 <= tol * tol]
        if not ts:
            continue
        t = min(ts)
        if rays.ranges[r] > t + _FS_MARGIN:
            through += 1
        elif abs(rays.ranges[r] - t) <= _FS_MARGIN:
            near += 1
    n = through + near
    return (through / n if n else 1.0), n


#: Metres above a pseudo box's top where :func:`overflow_share`'s band ends: a van or truck stands
#: 0.3-2.5 m above a car-sized box set on its floor; within 1 m, not yet trees or signs (D-25.10).
OVERFLOW_BAND = 1.0

def overflow_share(points: np.ndarray, boxes: np.ndarray, ground_margin: float = 0.2,
                   band: float = OVERFLOW_BAND, gap: float = 0.0) -> np.ndarray:
    """(Q,) float64 — per box, the share of its column's points that lie well above the box: points
    within the box's footprint and ``(top + gap, top + band]`` over those plus the box's non-ground
    points (inside the closed box, more than ``ground_margin`` above its bottom face); 0 when both
    are empty.

    points: (N, 3+C) float — xyz in metres; boxes: (Q, 7) float (method.md §1); ground_margin,
    band, gap: metres (:attr:`VerifiedGate.ground_margin`, :data:`OVERFLOW_BAND`,
    :attr:`VerifiedGate.overflow_gap`; ``0 <= gap < band``). A car-sized pseudo box on a van or a truck has the
    vehicle's body above it (D-25.10).

    >>> pts = np.array([[0, 0, 0.5], [0, 0, 0.9], [0, 0, 1.1], [0, 0, 1.5], [0, 0, 2.5]], np.float32)
    >>> box = np.array([[0, 0, 0.5, 4, 2, 1.0, 0]])  # top at 1.0: 2 points in, 2 above, 1 beyond the band
    >>> overflow_share(pts, box).tolist(), overflow_share(pts, box, gap=0.3).tolist()
    ([0.5], [0.3333333333333333])
    """
    if not 0.0 <= gap < band:
        raise ValueError(f"gap: expected 0 <= gap < band ({band}), got {gap}")
    xyz = np.asarray(points, np.float64)[:, :3]
    bx = np.asarray(boxes, np.float64).reshape(-1, 7)
    out = np.zeros(bx.shape[0])
    for q in range(bx.shape[0]):
        b = bx[q]
        loc = to_box_frame(xyz, b)
        foot = (np.abs(loc[:, 0]) <= b[3] / 2) & (np.abs(loc[:, 1]) <= b[4] / 2)
        top = b[5] / 2
        above = int(np.count_nonzero(foot & (loc[:, 2] > top + gap) & (loc[:, 2] <= top + band)))
        inside = int(np.count_nonzero(foot & (loc[:, 2] > -top + ground_margin) & (loc[:, 2] <= top)))
        out[q] = above / (above + inside) if above + inside else 0.0
    return out


from ._register import footprint_dims, register_bev, register_bev_naive  # noqa: E402  (the gate's last step, split out)
