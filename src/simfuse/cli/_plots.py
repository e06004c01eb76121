"""Pictures of ``simfuse demo`` (private; :mod:`simfuse.cli.demo` calls these).

Every figure is drawn on a bare :class:`matplotlib.figure.Figure` with an Agg canvas (pyplot and
the global backend are never touched) and written atomically (docs/conventions.md "Files").
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any, Dict, Sequence

import numpy as np

from .._atomic import atomic_write_bytes

__all__ = ["plot_object_repairs", "plot_cmlr_weights", "box_bev_outline", "box_side_extent"]

#: Colours of the three boxes in the before/after pictures.
BOX_COLOURS = {"pseudo": "tab:red", "replacement": "tab:blue", "gt": "tab:green"}


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Any, path: Path, dpi: int = 100) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return atomic_write_bytes(path, buf.getvalue())


def box_bev_outline(box: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """(5, 2) closed BEV outline of ``box`` (7,) relative to the point ``ref`` (2,) (world axes).

    >>> box_bev_outline(np.array([1.0, 0, 0, 2, 2, 1, 0]), np.zeros(2))[:2].tolist()
    [[2.0, 1.0], [2.0, -1.0]]
    """
    c, s = np.cos(box[6]), np.sin(box[6])
    lx = np.array([1, 1, -1, -1, 1]) * box[3] / 2.0
    ly = np.array([1, -1, -1, 1, 1]) * box[4] / 2.0
    return np.column_stack([box[0] - ref[0] + c * lx - s * ly, box[1] - ref[1] + s * lx + c * ly])


def box_side_extent(box: np.ndarray, ref: np.ndarray, axis_yaw: float) -> tuple:
    """``(u_min, u_max, z_min, z_max)`` of ``box`` (7,) projected on the horizontal axis of
    heading ``axis_yaw`` through ``ref`` (3,) — the box's silhouette in a side view.

    >>> box_side_extent(np.array([0.0, 0, 0, 4, 2, 1, 0]), np.zeros(3), 0.0)
    (-2.0, 2.0, -0.5, 0.5)
    """
    d = box[6] - axis_yaw
    half = 0.5 * (abs(box[3] * np.cos(d)) + abs(box[4] * np.sin(d)))
    u0 = (box[0] - ref[0]) * np.cos(axis_yaw) + (box[1] - ref[1]) * np.sin(axis_yaw)
    z0 = box[2] - ref[2]
    return (float(u0 - half), float(u0 + half), float(z0 - box[5] / 2.0), float(z0 + box[5] / 2.0))


def _xyz(points: Any) -> np.ndarray:
    """(n, 3) float64 xyz of an (n, 3+C) array (an empty input gives (0, 3))."""
    a = np.asarray(points, np.float64)
    return a.reshape(-1, a.shape[-1])[:, :3] if a.size else np.zeros((0, 3))


def _draw_boxes(ax: Any, boxes: Dict[str, np.ndarray], ref: np.ndarray, view: str, axis_yaw: float) -> None:
    from matplotlib.patches import Rectangle

    for name, b in boxes.items():
        if b is None:
            continue
        col = BOX_COLOURS[name]
        ls = "--" if name == "gt" else "-"
        if view == "bev":
            o = box_bev_outline(b, ref)
            ax.plot(o[:, 0], o[:, 1], color=col, ls=ls, lw=1.3, label=name)
            # heading tick: from the centre to the front face
            cx, cy = b[0] - ref[0], b[1] - ref[1]
            ax.plot([cx, cx + 0.5 * b[3] * np.cos(b[6])], [cy, cy + 0.5 * b[3] * np.sin(b[6])], color=col, lw=1.0)
        else:
            u0, u1, z0, z1 = box_side_extent(b, ref, axis_yaw)
            ax.add_patch(Rectangle((u0, z0), u1 - u0, z1 - z0, fill=False, color=col, ls=ls, lw=1.3, label=name))


def plot_object_repairs(objects: Sequence[Dict[str, Any]], path: Any, *, title: str = "") -> Path:
    """Before/after pictures of repaired objects, one row per object, columns BEV before, BEV
    after, side before, side after. Writes a PNG atomically; returns the path.

    Each object is a dict with ``raw`` (n, 3+) float — scan points near it before repair,
    ``kept`` (k, 3+) and ``inserted`` (p, 3+) — raw points left near it and the simulated points
    after repair, boxes ``pseudo``, ``replacement``, ``gt`` (7,) (``gt`` may be None), the
    sensor ``origin`` (3,) and a ``caption`` str. Views are centred on the pseudo box; the side
    view looks across the GT heading (the pseudo heading when there is no GT).

    >>> import tempfile, pathlib
    >>> b = np.array([10.0, 0, 0, 4, 2, 1.5, 0])
    >>> pts = np.random.default_rng(0).uniform(-1, 1, (50, 4)).astype(np.float32) + [10, 0, 0, 0]
    >>> obj = {"raw": pts, "kept": pts[:0], "inserted": pts, "pseudo": b, "replacement": b + [0.3, 0, 0, 0, 0, 0, 0.1],
    ...        "gt": b, "origin": np.zeros(3), "caption": "an example"}
    >>> p = plot_object_repairs([obj], pathlib.Path(tempfile.mkdtemp()) / "objects.png")
    >>> p.read_bytes()[1:4]
    b'PNG'
    """
    path = Path(path)
    n = max(1, len(objects))
    fig = _figure(15.0, 3.3 * n + 0.6)
    axes = fig.subplots(n, 4, squeeze=False)
    for r, obj in enumerate(objects):
        pseudo = np.asarray(obj["pseudo"], np.float64)
        gt = None if obj.get("gt") is None else np.asarray(obj["gt"], np.float64)
        ref = pseudo[:3]
        axis_yaw = float((gt if gt is not None else pseudo)[6])
        boxes_before = {"pseudo": pseudo, "gt": gt}
        boxes_after = {"pseudo": pseudo, "replacement": np.asarray(obj["replacement"], np.float64), "gt": gt}
        span = 0.6 * max(pseudo[3], pseudo[4], 4.0) + 1.0
        ca, sa = np.cos(axis_yaw), np.sin(axis_yaw)
        raw, kept, ins = (_xyz(obj[k]) for k in ("raw", "kept", "inserted"))
        for c, (view, when) in enumerate((("bev", "before"), ("bev", "after"), ("side", "before"), ("side", "after"))):
            ax = axes[r, c]
            layers = [(raw, "0.25", "raw scan")] if when == "before" else [(kept, "0.65", "raw kept"), (ins, "tab:orange", "simulated")]
            for pts, col, lab in layers:
                if pts.shape[0] == 0:
                    continue
                q = pts - ref
                if view == "bev":
                    ax.scatter(q[:, 0], q[:, 1], s=3, c=col, lw=0, label=lab)
                else:
                    ax.scatter(q[:, 0] * ca + q[:, 1] * sa, q[:, 2], s=3, c=col, lw=0, label=lab)
            _draw_boxes(ax, boxes_before if when == "before" else boxes_after, ref, view, axis_yaw)
            if view == "bev":
                o = np.asarray(obj.get("origin", np.zeros(3)), np.float64) - ref
                ray = o[:2] / max(np.linalg.norm(o[:2]), 1e-9)
                ax.annotate("", xy=(0.85 * span * ray[0], 0.85 * span * ray[1]), xytext=(0, 0),
                            arrowprops=dict(arrowstyle="<-", color="0.5", lw=0.8))
                ax.set_xlim(-span, span)
                ax.set_ylim(-span, span)
                ax.set_xlabel("x - x_pseudo (m)")
                ax.set_ylabel("y - y_pseudo (m)")
            else:
                ax.set_xlim(-span, span)
                ax.set_ylim(-0.5 * pseudo[5] - 0.6, 0.5 * pseudo[5] + 1.0)
                ax.set_xlabel("along GT heading (m)")
                ax.set_ylabel("z - z_pseudo (m)")
            ax.set_aspect("equal")
            ax.set_title(f"{'BEV' if view == 'bev' else 'side'} {when}", fontsize=9)
            if r == 0 and c in (0, 1):
                ax.legend(fontsize=7, loc="upper right", markerscale=3)
        axes[r, 0].text(-0.32, 0.5, obj.get("caption", ""), transform=axes[r, 0].transAxes, rotation=90,
                        va="center", ha="center", fontsize=8)
    if not objects:
        for ax in axes[0]:
            ax.set_axis_off()
        fig.text(0.5, 0.5, "no repaired object with a GT box to show", ha="center", va="center", fontsize=12)
    if title:
        fig.suptitle(title + "   (arrow: towards the sensor)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_cmlr_weights(scores_before: np.ndarray, weights_before: np.ndarray, weights_after: np.ndarray,
                      curve_s: np.ndarray, curve_w: np.ndarray, path: Any, *, title: str = "CMLR weights") -> Path:
    """Left: the weight curve ``w(s)`` with the teacher scores as a rug; right: histograms of the
    weights before repair (teacher scores) and after (simulated rows weigh 1). PNG, atomic.

    scores_before: (M,) teacher scores; weights_before, weights_after: (M,) CMLR weights;
    curve_s, curve_w: (S,) the weight curve's abscissae and values.

    >>> import tempfile, pathlib
    >>> s = np.linspace(0, 1, 11)
    >>> p = plot_cmlr_weights(s, 0.5 + s / 2, np.ones(11), s, 0.5 + s / 2, pathlib.Path(tempfile.mkdtemp()) / "w.png")
    >>> p.suffix
    '.png'
    """
    path = Path(path)
    fig = _figure(10.0, 3.6)
    a0, a1 = fig.subplots(1, 2)
    a0.plot(curve_s, curve_w, color="tab:blue", lw=2, label="w(s)")
    a0.plot(scores_before, np.full(np.shape(scores_before), float(np.min(curve_w)) - 0.03), "|", color="0.4",
            ms=6, alpha=0.3, label="teacher scores")
    a0.set_xlabel("pseudo-label score s")
    a0.set_ylabel("localisation weight w")
    a0.set_xlim(0, 1)
    a0.set_ylim(float(np.min(curve_w)) - 0.08, 1.05)
    a0.legend(fontsize=8, loc="lower right")
    a0.set_title("weight curve", fontsize=9)
    edges = np.linspace(0.0, 1.0, 41)
    a1.hist(weights_before, bins=edges, alpha=0.6, color="tab:red", label=f"before repair (n={len(weights_before)})")
    a1.hist(weights_after, bins=edges, alpha=0.6, color="tab:blue", label=f"after repair (n={len(weights_after)})")
    lo = float(min(np.min(weights_before, initial=1.0), np.min(weights_after, initial=1.0)))
    a1.set_xlim(max(0.0, lo - 0.05), 1.02)
    a1.set_xlabel("weight")
    a1.set_ylabel("pseudo objects")
    a1.legend(fontsize=8, loc="upper left")
    a1.set_title("weight distribution", fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)
