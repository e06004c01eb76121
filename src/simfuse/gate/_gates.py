"""The two gates as objects (private; re-exported by :mod:`simfuse.gate`): :class:`PaperGate`
(docs/method.md §2.4) and :class:`VerifiedGate` (beyond the paper, issue 11, docs/decisions.md D-11.2,
D-11.18). A :class:`~simfuse.repair.RepairConfig` holds one (``gate=``) and the repair asks it
what to do (:meth:`chunk_query`, :meth:`resolve`, :meth:`poses`, :meth:`match`), so that no
caller compares strings or checks result types to pick a gate (D-26.2).
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import MISSING, dataclass, field, fields, replace
from typing import Any, ClassVar, Iterable, Optional, Tuple, Union

import numpy as np

from .._validation import check_boxes, check_fraction, check_int, check_points, check_positive, check_vector
from ..memory import QueryResult, SearchResult
from ..memory._calibration import check_thresholds
from ..simulation import SimulationConfig
from ._verify import VerifiedMatch

__all__ = ["PaperGate", "VerifiedGate", "VerifyTuning", "VerifyConfig", "calibrate", "FOOTPRINTS", "default_footprint"]

#: Registration footprints: the sizes a replacement box can take (``SimulationConfig.box_dims``).
FOOTPRINTS = ("source", "mean", "pseudo")


def default_footprint() -> str:
    """The footprint of a :class:`VerifiedGate` queried outside a repair: ``SimulationConfig()``'s
    ``box_dims`` (docs/method.md §3 step 6), the one place the default is defined (D-26.3).

    >>> default_footprint()
    'source'
    """
    return SimulationConfig.__dataclass_fields__["box_dims"].default


@dataclass(frozen=True)
class PaperGate:
    """The paper's gate (docs/method.md §2.4): top-1 cosine ``>= delta_1`` and the ``delta_n`` vote over
    the top ``K``, with the thresholds of the memory's :class:`~simfuse.memory.MemoryConfig`. No
    settings of its own; needs no calibration.

    >>> PaperGate().name, PaperGate() == PaperGate()
    ('paper', True)
    """

    name: ClassVar[str] = "paper"

    def query(self, memory: Any, points: Any, boxes: Any, *, origin: Any = None) -> QueryResult:
        """:meth:`ObjectMemory.query` (points: (N, 3+C) float32 scan; boxes: (Q, 7) float;
        origin: (3,) float sensor position, default zeros)."""
        return memory.query(points, boxes, origin=np.zeros(3) if origin is None else origin)

    # ------------------------------------------------------------- what simfuse.repair asks a gate
    def bind(self, box_dims: str) -> "PaperGate":
        """This gate inside a repair whose replacement boxes take ``box_dims`` (nothing to bind)."""
        return self

    def chunk_query(self, memory: Any, z: np.ndarray, valid: np.ndarray) -> QueryResult:
        """The gate's answer for a batch of descriptors z: (Q, D) float32 (valid: (Q,) bool)."""
        return memory.query_descriptors(z, valid=valid, descriptor_config=memory.config.descriptor)

    def resolve(self, memory: Any, depth: int = 0) -> None:
        """Nothing to resolve once per refresh (the verified gate resolves its rule)."""
        return None

    def poses(self, query: Any) -> bool:
        """Whether :meth:`match` poses candidates on the scan for ``query``: never."""
        return False

    def match(self, memory: Any, points: np.ndarray, boxes: np.ndarray, origin: np.ndarray, query: Any = None,
              resolved: Any = None, rays: Any = None) -> QueryResult:
        """The gate's :class:`~simfuse.memory.QueryResult` for validated boxes of one scan:
        ``query`` (a precomputed one) or :meth:`ObjectMemory.query`."""
        if query is None:
            return memory.query(points, boxes, origin=origin)
        if isinstance(query, (SearchResult, VerifiedMatch)):
            raise TypeError(f"query: the paper gate expects a QueryResult, got {type(query).__name__}")
        return query

    def legacy_verify(self, box_dims: str) -> "VerifiedGate":
        """The ``verify`` settings a 0.1 ``RepairConfig`` carried beside this gate (unused by it):
        the defaults, footprint = ``box_dims``; :meth:`RepairConfig.fingerprint` hashes them."""
        return VerifiedGate(footprint=box_dims)


@dataclass(frozen=True)
class VerifyTuning:
    """The verified gate's tuning (``VerifiedGate.tuning``; D-26.40): candidate search, scoring
    geometry, support bins and the registration's search range. Frozen; validated on construction.
    Defaults: D-11.2. A memory's calibration is fitted for these values (:meth:`VerifiedGate.signature`
    holds all but ``search``).

    >>> t = VerifyTuning()
    >>> t.candidates, t.pool, t.size_tol, t.radius, t.ground_margin, t.bins, t.search
    (5, 32, 0.25, 0.2, 0.2, (10, 30, 100), 0.6)
    """

    candidates: int = 5
    """Size-consistent candidates posed and scored per query (the paper's K)."""
    pool: int = 32
    """Re-ranked entries searched for size-consistent ones: §2.4's ``K' = max(4K, 32)``."""
    size_tol: float = 0.25
    """Largest ``|log(dim_source / dim_pseudo)|`` on any axis (0.25 = 28 %)."""
    radius: float = 0.2
    """Metres: an observed point is explained when a posed source point lies this close."""
    ground_margin: float = 0.2
    """Metres: observed points less than this above the pseudo box's bottom face are ground."""
    bins: Tuple[int, ...] = (10, 30, 100)
    """Support bin edges (points inside the pseudo box): ``[0,10), [10,30), [30,100), [100,inf)``,
    the point bins of the paper's Fig. 5, merged where they held few objects."""
    search: float = 0.6
    """Metres: registration tries translations within ``+-search`` on both box axes."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "candidates", check_int(self.candidates, "config.tuning.candidates", minimum=1))
        object.__setattr__(self, "pool", check_int(self.pool, "config.tuning.pool", minimum=1))
        if self.pool < self.candidates:
            raise ValueError(f"config.tuning.pool: expected >= config.tuning.candidates ({self.candidates}), "
                             f"got {self.pool}")
        for name in ("size_tol", "radius", "search"):
            object.__setattr__(self, name, check_positive(getattr(self, name), f"config.tuning.{name}"))
        object.__setattr__(self, "ground_margin",
                           check_positive(self.ground_margin, "config.tuning.ground_margin", allow_zero=True))
        try:
            bins = tuple(int(b) for b in self.bins)
        except (TypeError, ValueError):
            raise TypeError(f"config.tuning.bins: expected increasing point counts, got {self.bins!r}") from None
        if any(b <= 0 for b in bins) or any(b2 <= b1 for b1, b2 in zip(bins, bins[1:])):
            raise ValueError(f"config.tuning.bins: expected strictly increasing positive point counts, "
                             f"got {self.bins!r}")
        object.__setattr__(self, "bins", bins)


#: The 0.1 flat fields of ``VerifyConfig`` in their 0.1 order (the layout
#: :meth:`RepairConfig.fingerprint` hashes and ``VerifyConfig`` still accepts, D-26.41).
_TUNING = tuple(f.name for f in fields(VerifyTuning))
_FLAT_0_1 = ("candidates", "pool", "size_tol", "radius", "ground_margin", "bins", "register", "search",
             "footprint", "thresholds", "rule")


@dataclass(frozen=True)
class VerifiedGate:
    """The verified gate (:mod:`simfuse.gate._verify`; D-11.2): size-consistent candidates posed at
    the pseudo box, scored by coverage and free space, accepted per point-support bin, registered
    in BEV. Frozen; validated on construction. The user-facing knobs are flat; the tuning is
    grouped in ``tuning`` (:class:`VerifyTuning`, D-26.40), whose fields read through
    (``gate.pool is gate.tuning.pool``). Defaults: D-11.2 unless a field says otherwise.

    >>> g = VerifiedGate()
    >>> g.name, g.candidates, g.pool, round(g.radius, 2), g.bins, g.footprint
    ('verified', 5, 32, 0.2, (10, 30, 100), None)
    >>> VerifiedGate(tuning=VerifyTuning(radius=0.3)).radius
    0.3
    >>> g.bin_of([0, 9, 10, 99, 100, 5000]).tolist()
    [0, 0, 1, 2, 3, 3]
    """

    name: ClassVar[str] = "verified"

    register: bool = True
    """Refine the BEV centre of accepted objects (:func:`simfuse.gate.register_bev`)."""
    footprint: Optional[str] = None
    """The box size the registration fits in, one of :data:`FOOTPRINTS`. None (default, D-26.3):
    the replacement box's size, i.e. ``simulation.box_dims`` of the :class:`RepairConfig` holding
    the gate (D-11.16: use the size the label will have), ``SimulationConfig().box_dims`` when
    queried alone. An explicit value that differs from the repair's ``box_dims`` is an error."""
    thresholds: Union[str, Tuple[Tuple[float, float, float], ...]] = "auto"
    """``"auto"``: the memory's calibration when it has one, else :data:`BUILTIN_THRESHOLDS` with a
    warning; ``"calibration"``: the memory's calibration or a ``ValueError``; or explicit
    ``((coverage, free_space, cosine), ...)``, one triple per bin."""
    rule: str = "thresholds"
    """``"thresholds"``: per-bin thresholds on coverage, free space and cosine. ``"logistic"``: a
    per-bin logistic model fitted by :func:`calibrate` (:mod:`simfuse.gate._logistic`, D-11.13);
    ``thresholds`` must then stay ``"auto"`` or ``"calibration"``."""
    max_overflow: Optional[float] = None
    """Opt-in (None, the default: off; D-25.10): reject a query whose column above the pseudo box
    holds more than this share of the column's points — :func:`simfuse.gate.overflow_share`, the
    points within the box's footprint from ``overflow_gap`` to :data:`OVERFLOW_BAND` m above its
    top over those plus the box's non-ground points. A car-sized box on a van or truck has the vehicle's body above its
    roof; a box on a car has sky. Applied after the acceptance rule, outside the calibration (which
    neither uses nor stores it), so a calibrated memory serves any value; a value in ``[0, 1]``."""

    overflow_gap: float = 0.0
    """Metres above the pseudo box's top where ``max_overflow``'s column starts (``[0, 1)``; only
    read with ``max_overflow`` set). 0 (D-25.10, chosen on KITTI -> aiMotive); 0.3 keeps a
    car's own roof out when the teacher's top face errs low (synthetic teachers, D-25.11)."""
    tuning: VerifyTuning = field(default_factory=VerifyTuning)
    """Candidate search, scoring geometry, support bins, registration range (:class:`VerifyTuning`)."""

    def __post_init__(self) -> None:
        if not isinstance(self.tuning, VerifyTuning):
            raise TypeError(f"config.tuning: expected a VerifyTuning, got {type(self.tuning).__name__}")
        if not isinstance(self.register, bool):
            raise TypeError(f"config.register: expected a bool, got {type(self.register).__name__}")
        if self.footprint is not None and self.footprint not in FOOTPRINTS:
            raise ValueError(f"config.footprint: expected None, 'source', 'mean' or 'pseudo', got {self.footprint!r}")
        if self.rule not in ("thresholds", "logistic"):
            raise ValueError(f"config.rule: expected 'thresholds' or 'logistic', got {self.rule!r}")
        if self.max_overflow is not None:
            object.__setattr__(self, "max_overflow", check_fraction(self.max_overflow, "config.max_overflow"))
        gap = check_positive(self.overflow_gap, "config.overflow_gap", allow_zero=True)
        if gap >= 1.0:  # the column ends OVERFLOW_BAND = 1 m above the top
            raise ValueError(f"config.overflow_gap: expected metres in [0, 1) (below the 1 m band), got {self.overflow_gap!r}")
        object.__setattr__(self, "overflow_gap", gap)
        t = self.thresholds
        if self.rule == "logistic" and not isinstance(t, str):
            raise ValueError("config.thresholds: explicit thresholds apply to rule='thresholds'; rule='logistic' "
                             "takes its model from the memory's calibration (thresholds='auto' or 'calibration')")
        if isinstance(t, str):
            if t not in ("auto", "calibration"):
                raise ValueError(f"config.thresholds: expected 'auto', 'calibration' or (coverage, free_space, "
                                 f"cosine) triples, got {t!r}")
        else:
            object.__setattr__(self, "thresholds", check_thresholds(t, self.n_bins, "config.thresholds"))

    # the tuning fields read through (read-only): the kernels, the naive reference and 0.1 code
    # reading ``VerifyConfig(...).pool`` keep one spelling (D-26.40)
    candidates = property(lambda self: self.tuning.candidates, doc="``tuning.candidates``.")
    pool = property(lambda self: self.tuning.pool, doc="``tuning.pool``.")
    size_tol = property(lambda self: self.tuning.size_tol, doc="``tuning.size_tol``.")
    radius = property(lambda self: self.tuning.radius, doc="``tuning.radius``.")
    ground_margin = property(lambda self: self.tuning.ground_margin, doc="``tuning.ground_margin``.")
    bins = property(lambda self: self.tuning.bins, doc="``tuning.bins``.")
    search = property(lambda self: self.tuning.search, doc="``tuning.search``.")

    def flat(self) -> dict:
        """The settings in the 0.1 ``VerifyConfig`` layout, ``{name: value}`` in 0.1 field order, then
        the flat fields newer than 0.1 (what :meth:`RepairConfig.fingerprint` hashes, D-26.41)."""
        out = {name: getattr(self, name) for name in _FLAT_0_1}
        out.update((f.name, getattr(self, f.name)) for f in fields(self) if f.name not in out and f.name != "tuning")
        return out

    @property
    def n_bins(self) -> int:
        """Number of support bins (``len(bins) + 1``)."""
        return len(self.bins) + 1

    def bin_of(self, n_points: Any) -> np.ndarray:
        """Support bin of each point count. n_points: (Q,) int. Returns (Q,) int64."""
        return np.searchsorted(np.asarray(self.bins), np.asarray(n_points, np.int64), side="right").astype(np.int64)

    def signature(self) -> dict:
        """The fields a calibration depends on (stored with it, checked at query time)."""
        return {"candidates": self.candidates, "pool": self.pool, "size_tol": self.size_tol, "radius": self.radius,
                "ground_margin": self.ground_margin, "bins": list(self.bins)}

    # ------------------------------------------------------------------------- user entry points
    def query(self, memory: Any, points: Any, boxes: Any, *, origin: Any = None, _depth: int = 0) -> VerifiedMatch:
        """The verified gate for Q boxes of one scan.

        points: (N, 3+C) float32 — the target scan, metres; boxes: (Q, 7) float (docs/method.md §1);
        origin: (3,) float — the sensor position (default zeros). Returns a :class:`VerifiedMatch`.
        """
        from ._verified import resolve_rule, verified_query

        pts = check_points(points, "points")
        bx = check_boxes(boxes, "boxes")
        org = np.zeros(3) if origin is None else check_vector(origin, "origin", 3)
        # resolved here, so that a fallback warning names this method's caller (its stacklevel)
        return verified_query(memory, pts, bx, org, self, resolved=resolve_rule(memory, self, depth=_depth))

    def calibrate(self, memory: Any, frames: Iterable[Any], **kwargs: Any) -> Any:
        """:func:`calibrate` with this gate's settings: the memory with the fitted calibration attached."""
        return _calibrated(memory, frames, self, 0, **kwargs)

    # ------------------------------------------------------------- what simfuse.repair asks a gate
    def bind(self, box_dims: str) -> "VerifiedGate":
        """This gate inside a repair whose replacement boxes take ``box_dims``: the footprint set
        to it (``footprint=None``), or ``ValueError`` when an explicit footprint differs (D-26.3)."""
        if self.footprint is None:
            return replace(self, footprint=box_dims)
        if self.footprint != box_dims:
            raise ValueError(f"config.gate.footprint: expected the replacement box's size "
                             f"simulation.box_dims={box_dims!r} (or None, which follows it), got {self.footprint!r}; "
                             f"the registration must fit the box the label gets (D-11.16, D-26.3)")
        return self

    def chunk_query(self, memory: Any, z: np.ndarray, valid: np.ndarray) -> SearchResult:
        """The ``pool`` re-ranked neighbours of a batch of descriptors z: (Q, D) float32 (valid: (Q,)
        bool); the gate poses them per scan in :meth:`match`."""
        return memory.search(z, k=self.pool, valid=valid, descriptor_config=memory.config.descriptor)

    def resolve(self, memory: Any, depth: int = 0) -> Any:
        """The acceptance rule on ``memory`` (thresholds or logistic model), resolved once per refresh
        so that a fallback warning or a missing calibration is reported once, naming the caller of the
        function ``depth`` frames above this method's caller."""
        from ._verified import resolve_rule

        return resolve_rule(memory, self, depth=depth + 1)

    def poses(self, query: Any) -> bool:
        """Whether :meth:`match` poses candidates on the scan for ``query`` (and can share its rays)."""
        return query is None or isinstance(query, SearchResult)

    def match(self, memory: Any, points: np.ndarray, boxes: np.ndarray, origin: np.ndarray, query: Any = None,
              resolved: Any = None, rays: Any = None) -> VerifiedMatch:
        """The gate's :class:`VerifiedMatch` for validated boxes of one scan: ``query`` when it is one
        already, else posed from ``query`` (a :class:`~simfuse.memory.SearchResult`) or a fresh search.
        rays: optional :class:`simfuse._rays.ScanRays` of ``points``; resolved: :meth:`resolve`'s."""
        if self.poses(query):
            from ._verified import verified_query

            return verified_query(memory, points, boxes, origin, self, search=query, rays=rays, resolved=resolved)
        if not isinstance(query, VerifiedMatch):
            raise TypeError(f"query: the verified gate expects a SearchResult or VerifiedMatch, got "
                            f"{type(query).__name__} (a paper-gate QueryResult cannot be verified)")
        return query

    def legacy_verify(self, box_dims: str) -> "VerifiedGate":
        """These settings as a 0.1 ``RepairConfig.verify`` held them (footprint resolved)."""
        return self.bind(box_dims) if self.footprint is None else self


def _reject_flat_tuning(init: Any) -> Any:
    """``VerifiedGate.__init__`` answering a flat tuning keyword (new in 0.2, never released flat:
    no deprecation path) with a ``TypeError`` that says where it lives (D-26.40)."""
    @functools.wraps(init)
    def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
        flat = [k for k in kwargs if k in _TUNING]
        if flat and type(self) is VerifiedGate:
            spelled = ", ".join(f"{k}=..." for k in flat)
            raise TypeError(f"VerifiedGate({spelled}): tuning fields are grouped; write "
                            f"VerifiedGate(tuning=VerifyTuning({spelled}))")
        init(self, *args, **kwargs)
    return __init__


VerifiedGate.__init__ = _reject_flat_tuning(VerifiedGate.__init__)  # type: ignore[method-assign]


@dataclass(frozen=True, init=False)
class VerifyConfig(VerifiedGate):
    """Deprecated (removed in 0.3): :class:`VerifiedGate`, whose ``footprint`` follows the repair's
    ``simulation.box_dims``; this old name keeps its old default ``footprint="source"`` and its 0.1
    flat keywords, positional order included, which land in ``tuning`` (D-26.41). Fields newer
    than 0.1 (``max_overflow``, ...) are keyword-only."""

    footprint: Optional[str] = "source"

    def __init__(self, candidates: Any = None, pool: Any = None, size_tol: Any = None, radius: Any = None,
                 ground_margin: Any = None, bins: Any = None, register: Any = True, search: Any = None,
                 footprint: Optional[str] = "source", thresholds: Any = "auto", rule: str = "thresholds", *,
                 tuning: Optional[VerifyTuning] = None, **newer: Any) -> None:
        given = VerifyTuning() if tuning is None else tuning
        if not isinstance(given, VerifyTuning):
            raise TypeError(f"config.tuning: expected a VerifyTuning, got {type(given).__name__}")
        flat = dict(candidates=candidates, pool=pool, size_tol=size_tol, radius=radius, ground_margin=ground_margin,
                    bins=bins, search=search)
        values = dict(register=register, footprint=footprint, thresholds=thresholds, rule=rule,
                      tuning=replace(given, **{k: v for k, v in flat.items() if v is not None}))
        for f in fields(self):
            if f.name not in values:
                default = f.default_factory() if f.default is MISSING else f.default  # type: ignore[misc]
                values[f.name] = newer.pop(f.name, default)
        if newer:
            raise TypeError(f"VerifyConfig: unexpected keyword argument(s) {sorted(newer)}")
        for name, value in values.items():
            object.__setattr__(self, name, value)
        self.__post_init__()

    def __post_init__(self) -> None:
        warnings.warn("simfuse VerifyConfig is deprecated and removed in 0.3: use simfuse.gate.VerifiedGate(...) "
                      "(RepairConfig(gate=VerifiedGate(...)); its footprint follows simulation.box_dims)",
                      DeprecationWarning, stacklevel=3)
        super().__post_init__()


def calibrate(memory: Any, frames: Iterable[Any], *, gate: Optional[VerifiedGate] = None, seed: Any = 0,
              negative_weight: float = 0.5, min_positives: int = 20, max_frames: Optional[int] = None,
              per_frame: int = 8, progress: bool = True, strict: bool = True, _depth: int = 0) -> Any:
    """Fit the verified gate's thresholds and logistic model from labelled **source** frames (no
    target labels; :mod:`simfuse.gate._calibrate`) and return ``memory`` with the
    :class:`~simfuse.memory.GateCalibration` attached (:meth:`ObjectMemory.save` stores it).

    frames: iterable of source frames with ``points (N, 3+C)``, GT ``boxes (M, 7)``, ``origin
      (3,)`` and ``frame_id`` (synthetic ``Scene`` or :class:`simfuse.repair.Frame`); a frame's
      own entries never answer its queries.
    gate: the :class:`VerifiedGate` whose signature the calibration is fitted for (default
      ``VerifiedGate()``).
    negative_weight: w in ``TPR - w * FPR`` (D-11.3); min_positives: positives a bin needs to fit
      its own thresholds, > ``1 / negative_weight`` (D-23.12); a calibration that checks (almost)
      nothing is refused with a ``ValueError`` saying per bin what data would fix it;
      ``strict=False`` returns it with a ``UserWarning`` instead (tests on a handful of frames).
    per_frame: at most this many GT objects of a frame are queried (a seeded subset).
    """
    return _calibrated(memory, frames, VerifiedGate() if gate is None else gate, _depth, seed=seed,
                       negative_weight=negative_weight, min_positives=min_positives, max_frames=max_frames,
                       per_frame=per_frame, progress=progress, strict=strict)


def _calibrated(memory: Any, frames: Iterable[Any], gate: Any, depth: int, **kwargs: Any) -> Any:
    from ._calibrate import fit_calibration

    if not isinstance(gate, VerifiedGate):
        raise TypeError(f"gate: expected a VerifiedGate, got {type(gate).__name__}")
    return memory.with_calibration(fit_calibration(memory, frames, config=gate, depth=depth + 2, **kwargs))
