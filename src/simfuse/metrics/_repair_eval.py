"""Measuring a pseudo-label repair against ground truth, and its text form (private; used by
:mod:`simfuse.cli.demo` and ``simfuse report``, public names re-exported by :mod:`simfuse.cli.demo`).

:class:`RepairEvaluation` collects frames and returns the ``repair`` (:class:`simfuse.metrics.RepairReport`),
``reliability`` (paper Fig. 5, :func:`simfuse.metrics.reliability_table`, before and after),
``cmlr`` (weight distribution, :func:`simfuse.cmlr_weights`) and ``recall`` sections of a report;
:func:`format_summary` / :func:`format_reliability` print them.
"""

from __future__ import annotations

import math
from typing import Any, Dict, List, Optional

import numpy as np

__all__ = ["RepairEvaluation", "format_summary", "format_reliability", "json_ready"]


def json_ready(x: Any) -> Any:
    """Nested dicts/lists with numpy scalars/arrays converted and NaN/inf as ``None``.

    >>> json_ready({"a": np.float32(0.5), "b": [np.nan, np.int64(2)], "c": np.zeros(2, bool)})
    {'a': 0.5, 'b': [None, 2], 'c': [False, False]}
    """
    if isinstance(x, dict):
        return {str(k): json_ready(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_ready(v) for v in x]
    if isinstance(x, np.ndarray):
        return json_ready(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer, int)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    return x


def _summary(v: np.ndarray) -> Dict[str, Any]:
    v = np.asarray(v, np.float64)
    if v.size == 0:
        return {"n": 0, "mean": None, "median": None, "p10": None, "p90": None}
    return {"n": int(v.size), "mean": float(v.mean()), "median": float(np.median(v)),
            "p10": float(np.quantile(v, 0.1)), "p90": float(np.quantile(v, 0.9))}


def _spearman(a: np.ndarray, b: np.ndarray) -> Optional[float]:
    if a.size < 3 or np.all(a == a[0]) or np.all(b == b[0]):
        return None
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


class RepairEvaluation:
    """Frame-by-frame collector of everything the demo and ``simfuse report`` measure.

    For each frame :meth:`add` takes the GT, the pseudo labels before and after repair and the
    scans before and after; :meth:`result` returns the JSON-able ``repair`` / ``reliability`` /
    ``cmlr`` sections of the demo report.

    >>> import numpy as np
    >>> gt = np.array([[10.0, 0, 0, 4, 2, 1.5, 0]])
    >>> ev = RepairEvaluation()
    >>> ev.add(gt, gt + [0.8, 0, 0, 0, 0, 0, 0], np.array([0.6]), gt, np.array([1.0]), np.array([True]),
    ...        np.zeros((0, 4), np.float32), np.zeros((0, 4), np.float32))
    >>> r = ev.result()
    >>> r["repair"]["match_rate"], r["reliability"]["before"]["q_all"], r["reliability"]["after"]["q_all"]
    (1.0, 1.0, 1.0)
    >>> r["cmlr"]["weights_after"]["mean"]
    1.0
    """

    def __init__(self, *, iou_threshold: float = 0.5, cmlr_config: Any = None) -> None:
        from ..cmlr import CMLRConfig
        from . import RepairAccumulator

        self._acc = RepairAccumulator()
        self._iou_threshold = float(iou_threshold)
        self._cmlr = cmlr_config if cmlr_config is not None else CMLRConfig()
        self._rows: Dict[str, List[np.ndarray]] = {k: [] for k in (
            "iou_before", "iou_after", "score_before", "score_after", "points_before", "points_after",
            "simulated")}
        self._n_gt = 0
        self._gt_hit_before = 0
        self._gt_hit_after = 0

    def add(self, gt_boxes: Any, pseudo_boxes: Any, pseudo_scores: Any, repaired_boxes: Any, repaired_scores: Any,
            simulated: Any, points_before: Any, points_after: Any, *, origin: Any = (0.0, 0.0, 0.0)) -> None:
        """Add one frame.

        gt_boxes: (G, 7) float; pseudo_boxes, repaired_boxes: (M, 7) float (docs/method.md §1)
        pseudo_scores, repaired_scores: (M,) float in [0, 1]; simulated: (M,) bool
        points_before, points_after: (N, 3+C), (N', 3+C) float32 — the raw and repaired scans
        origin: (3,) float — the sensor position
        """
        from ..boxes import iou_3d, points_in_boxes_mask
        from . import match_to_gt

        g = np.asarray(gt_boxes, np.float64).reshape(-1, 7)
        pb = np.asarray(pseudo_boxes, np.float64).reshape(-1, 7)
        rb = np.asarray(repaired_boxes, np.float64).reshape(-1, 7)
        sim = np.asarray(simulated, bool).reshape(-1)
        self._acc.add(g, pb, rb, sim, points_before, points_after, origin=origin)
        for when, boxes, scores, pts in (("before", pb, pseudo_scores, points_before),
                                         ("after", rb, repaired_scores, points_after)):
            m = match_to_gt(boxes, g, iou="3d")
            self._rows[f"iou_{when}"].append(np.clip(m.iou, 0.0, 1.0))
            self._rows[f"score_{when}"].append(np.asarray(scores, np.float64).reshape(-1))
            n = (np.asarray(points_in_boxes_mask(np.asarray(pts, np.float32), boxes)).sum(axis=1)
                 if boxes.shape[0] else np.zeros(0))
            self._rows[f"points_{when}"].append(np.asarray(n, np.int64))
            if g.shape[0]:
                hit = (np.asarray(iou_3d(g, boxes)).max(axis=1) >= self._iou_threshold) if boxes.shape[0] \
                    else np.zeros(g.shape[0], bool)
                if when == "before":
                    self._gt_hit_before += int(hit.sum())
                else:
                    self._gt_hit_after += int(hit.sum())
        self._rows["simulated"].append(sim)
        self._n_gt += g.shape[0]

    def _cat(self, key: str) -> np.ndarray:
        v = self._rows[key]
        return np.concatenate(v) if v else np.zeros(0)

    def tables(self) -> Dict[str, Any]:
        """``{"before": ReliabilityTable, "after": ReliabilityTable}`` (paper Fig. 5)."""
        from . import reliability_table

        return {w: reliability_table(self._cat(f"iou_{w}"), self._cat(f"score_{w}"),
                                     self._cat(f"points_{w}").astype(np.int64), iou_threshold=self._iou_threshold)
                for w in ("before", "after")}

    def weights(self) -> Dict[str, np.ndarray]:
        """CMLR weights ``{"before": (M,), "after": (M,)}``: teacher scores, and repaired scores
        with simulated rows at 1 (docs/method.md §4)."""
        sim = self._cat("simulated").astype(bool)
        return {"before": np.asarray(self._cmlr.weights(self._cat("score_before"))),
                "after": np.asarray(self._cmlr.weights(self._cat("score_after"), simulated=sim))}

    def result(self) -> Dict[str, Any]:
        """JSON-able ``{"repair", "reliability", "cmlr", "recall"}`` sections."""
        rep = self._acc.report().as_dict()
        tables = self.tables()
        w = self.weights()
        edges = np.linspace(0.0, 1.0, 21)
        cmlr = {"config": {"gamma": self._cmlr.gamma, "omega_min": self._cmlr.omega_min, "beta": self._cmlr.beta},
                "histogram_edges": edges.tolist()}
        for when in ("before", "after"):
            cmlr[f"weights_{when}"] = dict(_summary(w[when]),
                                           histogram=np.histogram(w[when], bins=edges)[0].tolist(),
                                           fraction_at_1=float(np.mean(w[when] >= 1.0)) if w[when].size else None,
                                           spearman_with_iou=_spearman(w[when], self._cat(f"iou_{when}")))
        n = max(self._n_gt, 1)
        recall = {"iou_threshold": self._iou_threshold, "n_gt": self._n_gt,
                  "before": self._gt_hit_before / n if self._n_gt else None,
                  "after": self._gt_hit_after / n if self._n_gt else None}
        return json_ready({"repair": rep, "reliability": {k: t.as_dict() for k, t in tables.items()},
                            "cmlr": cmlr, "recall": recall})


# ------------------------------------------------------------------------------------ text output
def format_reliability(table: Any, *, title: str = "") -> str:
    """The Fig. 5 table as text: rows = confidence bins, columns = point bins, cells ``Q% (n)``.

    table: a :class:`simfuse.metrics.ReliabilityTable` or its ``as_dict()``.

    >>> from simfuse.metrics import reliability_table
    >>> print(format_reliability(reliability_table([0.8, 0.2], [0.95, 0.95], [40, 40])).splitlines()[-2])
    0.9-1       -          -          50% (2)    -          -          50% (2)
    """
    d = table if isinstance(table, dict) else table.as_dict()
    cols = list(d["point_labels"]) + ["all"]
    lines = []
    if title:
        lines.append(title)
    corner = "score \\ pts"
    lines.append(f"{corner:<11} " + " ".join(f"{c:<10}" for c in cols).rstrip())

    def cell(q: Any, n: int) -> str:
        return "-" if not n else f"{100 * q:.0f}% ({n})"

    for i, lab in enumerate(d["score_labels"]):
        cells = [cell(d["q"][i][j], d["counts"][i][j]) for j in range(len(d["point_labels"]))]
        cells.append(cell(d["q_by_score"][i], d["counts_by_score"][i]))
        lines.append(f"{lab:<11} " + " ".join(f"{c:<10}" for c in cells).rstrip())
    cells = [cell(d["q_by_points"][j], d["counts_by_points"][j]) for j in range(len(d["point_labels"]))]
    cells.append(cell(d["q_all"], int(sum(d["counts_by_points"]))))
    lines.append(f"{'all':<11} " + " ".join(f"{c:<10}" for c in cells).rstrip())
    return "\n".join(lines)


def _fmt(v: Any, spec: str = ".3f", scale: float = 1.0) -> str:
    return "-" if v is None else format(v * scale, spec)


def format_summary(report: Dict[str, Any], *, before_only: bool = False) -> str:
    """A readable before/after table of a demo (or ``simfuse report``) report, with the paths of
    the files it wrote; ``before_only`` prints the pseudo labels' column alone (no repair given).

    >>> import numpy as np
    >>> ev = RepairEvaluation()
    >>> gt = np.array([[10.0, 0, 0, 4, 2, 1.5, 0]])
    >>> ev.add(gt, gt, [0.9], gt, [0.9], [False], np.zeros((0, 4), np.float32), np.zeros((0, 4), np.float32))
    >>> print(format_summary(ev.result(), before_only=True).splitlines()[0])
    pseudo boxes 1, GT boxes 1
    """
    rep = report["repair"]
    lines = []
    cfg = report.get("config")
    if cfg:
        lines.append(f"simfuse demo: {cfg['source']} -> {cfg['target']}, {cfg['frames']} target frames, memory of "
                     f"{report['memory']['entries']} {cfg['source']} objects ({cfg['source_frames']} frames), "
                     f"seed {cfg['seed']}")
    lines.append(f"pseudo boxes {rep['n_pseudo']}, GT boxes {rep['n_gt']}" + (
        "" if before_only else f", simulated {rep['n_simulated']} (match rate {_fmt(rep['match_rate'], '.1%')})"))
    a, s = rep["all"], rep["simulated"]
    rows = [
        ("BEV IoU, mean (all with GT)", a["iou_bev_before"]["mean"], a["iou_bev_after"]["mean"], ".3f", 1.0),
        ("3D IoU, mean (all with GT)", a["iou_3d_before"]["mean"], a["iou_3d_after"]["mean"], ".3f", 1.0),
        ("heading error, median (deg)", a["yaw_error_before"]["median"], a["yaw_error_after"]["median"], ".2f",
         180.0 / math.pi),
        ("axis error, median (deg)", a["yaw_axis_error_before"]["median"], a["yaw_axis_error_after"]["median"],
         ".2f", 180.0 / math.pi),
        ("points per object, median", a["points_before"]["median"], a["points_after"]["median"], ".0f", 1.0),
        ("points per object, mean", a["points_before"]["mean"], a["points_after"]["mean"], ".1f", 1.0),
        ("box-point consistency, mean", a["consistency_before"]["mean"], a["consistency_after"]["mean"], ".3f", 1.0),
    ]
    rel = report.get("reliability")
    if rel:
        thr = rel["before"]["iou_threshold"]
        rows.append((f"Q = frac IoU3D>={thr:g} (Fig. 5)", rel["before"]["q_all"], rel.get("after", {}).get("q_all"),
                     ".3f", 1.0))
    rc = report.get("recall")
    if rc and rc.get("before") is not None:
        rows.append((f"GT recall @ IoU3D>={rc['iou_threshold']:g}", rc["before"], rc["after"], ".3f", 1.0))
    cm = report.get("cmlr")
    if cm:
        rows.append(("CMLR weight, mean", cm["weights_before"]["mean"], cm.get("weights_after", {}).get("mean"),
                     ".3f", 1.0))
    if not before_only:
        rows.insert(2, ("3D IoU, mean (simulated rows)", s["iou_3d_before"]["mean"], s["iou_3d_after"]["mean"],
                        ".3f", 1.0))
    width = max(len(r[0]) for r in rows) + 2
    if before_only:
        lines.append(f"{'':<{width}}{'value':>9}")
        lines += [f"{name:<{width}}{_fmt(b, spec, scale):>9}" for name, b, _, spec, scale in rows]
    else:
        lines.append(f"{'':<{width}}{'before':>9} {'after':>9}")
        lines += [f"{name:<{width}}{_fmt(b, spec, scale):>9} {_fmt(af, spec, scale):>9}"
                  for name, b, af, spec, scale in rows]
    if rel:
        lines.append("")
        when = "" if before_only else " before repair"
        lines.append(format_reliability(rel["before"], title=f"pseudo-label reliability{when} (paper Fig. 5), "
                                                             "Q% (n) by teacher confidence x points in box:"))
    t = report.get("timing_s")
    if t:
        lines.append("")
        lines.append("wall time " + ", ".join(f"{k} {v:.1f} s" for k, v in t.items()))
    files = report.get("files")
    if files:
        lines.append("wrote:")
        for k, p in files.items():
            lines.append(f"  {k:<20} {p}")
    return "\n".join(lines)
