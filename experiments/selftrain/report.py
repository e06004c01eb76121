"""Summaries and Markdown tables of a self-training run (:mod:`experiments.selftrain.ablation`).

- :func:`summarize` — mean / std (ddof 1) over seeds of every AP and recall cell, per row.
- :func:`gap_check` — issue 14 item 3: is source-only clearly below target-supervised?
- :func:`format_tables` — the AP table (with wall time per row), recall by point support,
  pseudo-label precision / recall per refresh (with the share of the positives that Target
  Simulation accepted), and the gap check when both rows ran; every title names the TS arms'
  repair mode when a TS arm ran (docs/decisions.md D-14.7).
"""

from __future__ import annotations

import math
from typing import Any, Dict, List, Sequence

import numpy as np

__all__ = ["AP_KEYS", "GAP_MIN_AP", "summarize", "gap_check", "format_tables"]

AP_KEYS = ("bev@0.7", "3d@0.7", "bev@0.5", "3d@0.5")
GAP_MIN_AP = 2.0
"""A transfer is a *real gap* when target-supervised beats source-only by at least this many AP
points *and* by two standard errors of the difference of the seed means, for AP_3D at both 0.5
and 0.7 (ours: the same 2-AP margin the issue's targets use as a meaningful difference)."""


def _ms(vals: Sequence[float]) -> Dict[str, Any]:
    a = np.array([np.nan if v is None else v for v in vals], float)
    ok = a[~np.isnan(a)]
    return {"mean": float(ok.mean()) if ok.size else None, "std": float(ok.std(ddof=1)) if ok.size > 1 else 0.0,
            "n": int(ok.size), "values": [None if math.isnan(v) else float(v) for v in a]}


def summarize(per_seed: Dict[str, List[Dict[str, Any]]]) -> Dict[str, Any]:
    """Mean / std (ddof 1) over seeds of every AP and every recall-by-support cell."""
    out: Dict[str, Any] = {}
    for row, runs in per_seed.items():
        if not runs:
            continue
        d: Dict[str, Any] = {"ap": {k: _ms([r["ap"][k] for r in runs]) for k in AP_KEYS}}
        for t in ("recall@0.5", "recall@0.7"):
            bins = runs[0][t].keys()
            d[t] = {b: {"recall": _ms([r[t][b]["recall"] for r in runs]), "n_gt": runs[0][t][b]["n_gt"],
                        "median_distance": runs[0][t][b]["median_distance"]} for b in bins}
        out[row] = d
    return out


def gap_check(summary: Dict[str, Any], base: str = "source_only", top: str = "target_sup") -> Dict[str, Any]:
    """Target-supervised minus ``base`` (default source-only) for every AP key: the gap, its
    standard error (``sqrt(s_a^2 / n_a + s_b^2 / n_b)``) and whether it is clear (>=
    :data:`GAP_MIN_AP` and >= 2 standard errors); ``real_gap`` when AP_3D is clear at both 0.5 and
    0.7. ``base="source_cont"``: the equal-epochs control; ``top="target_oracle"``: the
    from-scratch oracle instead of target-supervised fine-tuning (docs/decisions.md D-14.6)."""
    if base not in summary or top not in summary:
        raise ValueError(f"gap_check: needs the {base} and {top} rows, got {sorted(summary)}")
    out: Dict[str, Any] = {}
    for k in AP_KEYS:
        a, b = summary[base]["ap"][k], summary[top]["ap"][k]
        gap = b["mean"] - a["mean"]
        se = math.sqrt(a["std"] ** 2 / max(a["n"], 1) + b["std"] ** 2 / max(b["n"], 1))
        out[k] = {"gap": gap, "se": se, "clear": bool(gap >= GAP_MIN_AP and gap >= 2 * se)}
    out["real_gap"] = bool(out["3d@0.5"]["clear"] and out["3d@0.7"]["clear"])
    return out


def _pm(s: Dict[str, Any], nd: int = 2) -> str:
    if s["mean"] is None:
        return "n/a"
    return f"{s['mean']:.{nd}f}±{s['std']:.{nd}f}"


def _refresh_rows(result: Dict[str, Any]) -> List[str]:
    lines: List[str] = []
    for row, per_seed in result.get("refresh", {}).items():
        if not per_seed:
            continue
        n_ref = min(len(h) for h in per_seed)
        for j in range(n_ref):
            recs = [h[j] for h in per_seed]

            def m(key: str, nd: int = 1, scale: float = 1.0) -> str:
                return _pm(_ms([None if r.get(key) is None else scale * r[key] for r in recs]), nd)

            ts = bool(result.get("arms", {}).get(row, {}).get("ts"))
            sim = (f"{m('match_rate', 1, 100.0)} | {m('mean_iou_before', 3)} → {m('mean_iou_after', 3)}" if ts
                   else "– | –")
            lines.append(f"| {result['row_labels'][row]} | {recs[0]['epoch']} | {m('n_pseudo', 0)} | {m('n_ignored', 0)} | "
                         f"{m('precision@0.5')} / {m('precision@0.7')} | {m('recall@0.5')} / {m('recall@0.7')} | "
                         f"{m('recall_with_ignored@0.5')} | {m('ignored_true@0.5')} | {sim} |")
    return lines


def _support_rows(result: Dict[str, Any]) -> List[str]:
    """The first refresh's pseudo labels by the point support of the GT car they hit (the
    Refresher's ``by_support``; issue 22 item 3), mean over seeds."""
    lines: List[str] = []
    for row, per_seed in result.get("refresh", {}).items():
        recs = [h[0]["by_support"] for h in per_seed if h and "by_support" in h[0]]
        if not recs:
            continue
        ts = bool(result.get("arms", {}).get(row, {}).get("ts"))
        for b in recs[0]:
            def m(key: str, nd: int = 1) -> str:
                return _pm(_ms([r[b][key] for r in recs]), nd)
            rep = (f"{m('replaced')} | {m('replaced_iou_before', 3)} → {m('replaced_iou_after', 3)} | "
                   f"{m('inserted_over_recorded', 2)}") if ts else "– | – | –"
            lines.append(f"| {result['row_labels'][row]} | {b} | {recs[0][b]['n_gt']} | {m('gt_with_positive')} | "
                         f"{m('gt_ignored_only')} | {m('n_positive', 0)} | {rep} |")
    return lines


def format_tables(result: Dict[str, Any]) -> str:
    """Markdown: AP_BEV / AP_3D at 0.7 and 0.5 (mean±std over seeds) with each row's wall time,
    recall by GT point support, pseudo-label precision / recall per refresh, and the gap check."""
    s = result["summary"]
    rows = [r for r in result["rows"] if r in s]
    names = result["row_labels"]
    n_seeds = len(result["config"]["seeds"])
    tr = f"{result['source_label']}→{result['target_label']}"
    if result.get("repair"):
        tr += f" (repair: {result['repair']})"
    proto = result.get("ap_protocol") or "simfuse default"
    lines = [f"### {tr}: AP_BEV / AP_3D (%), AP protocol {proto}, mean±std over {n_seeds} seeds", "",
             "| Row | AP@0.7 (BEV / 3D) | AP@0.5 (BEV / 3D) | Wall (s per seed) |", "|---|---|---|--:|"]
    for row in rows:
        ap = s[row]["ap"]
        wall = _pm(_ms(result["timings_s"].get(row, [])), 0) if result["timings_s"].get(row) else "n/a"
        lines.append(f"| {names[row]} | {_pm(ap['bev@0.7'])} / {_pm(ap['3d@0.7'])} | "
                     f"{_pm(ap['bev@0.5'])} / {_pm(ap['3d@0.5'])} | {wall} |")
    lines += ["", f"### {tr}: recall (%) by target GT point support (3D IoU, score >= "
              f"{result['config']['recall_score_threshold']}), mean±std over {n_seeds} seeds", "",
              "| GT pts. | #GT | Dist. (m) | " + " | ".join(f"{names[r]} R@0.5 / R@0.7" for r in rows) + " |",
              "|---|--:|--:|" + "---|" * len(rows)]
    for b in s[rows[0]]["recall@0.5"]:
        ref = s[rows[0]]["recall@0.5"][b]
        dist = "n/a" if ref["median_distance"] is None else f"{ref['median_distance']:.2f}"
        cells = [f"{_pm(s[r]['recall@0.5'][b]['recall'], 1)} / {_pm(s[r]['recall@0.7'][b]['recall'], 1)}" for r in rows]
        lines.append(f"| {b} | {ref['n_gt']} | {dist} | " + " | ".join(cells) + " |")
    ref_lines = _refresh_rows(result)
    if ref_lines:
        lines += ["", f"### {tr}: pseudo labels per refresh (target train, vs its GT; % unless a count), "
                  f"mean±std over {n_seeds} seeds", "",
                  "| Row | Epoch | #pseudo | #ignored | Precision @0.5 / @0.7 | Recall @0.5 / @0.7 | "
                  "Recall@0.5 incl. ignored | Ignored that are cars (@0.5) | Simulated (% of pseudo) | "
                  "Mean IoU before → after repair |", "|---|--:|--:|--:|---|---|---|---|---|---|"] + ref_lines
        if any(a.get("ts") for a in result.get("arms", {}).values()):
            lines += ["", "Simulated: the share of positives whose repair was accepted by the gate and replaced "
                      "(weight 1 in the TS + CMLR row); the rest keep their pseudo box and, with CMLR, their "
                      "score's weight."]
    sup_lines = _support_rows(result)
    if sup_lines:
        lines += ["", f"### {tr}: the first refresh by the point support of the GT car (target train; % unless a "
                  f"count), mean±std over {n_seeds} seeds", "",
                  "| Row | GT pts. | #GT | GT with a positive (IoU ≥ 0.5) | GT only in the ignore band | "
                  "#positives on them | Replaced | Their IoU before → after | Inserted / recorded points |",
                  "|---|---|--:|--:|--:|--:|--:|---|--:|"] + sup_lines
    for key, top, base in (("gap", "target-supervised", "source-only"),
                           ("gap_vs_source_cont", "target-supervised", "source-only + the same epochs on source GT"),
                           ("gap_oracle", "target oracle", "source-only")):
        if key not in result:
            continue
        g = result[key]
        lines += ["", f"### {tr}: gap check ({top} − {base}, AP points; clear = ≥ {GAP_MIN_AP:g} "
                  "and ≥ 2 standard errors)", "", "| AP | Gap | s.e. | Clear |", "|---|--:|--:|:-:|"]
        lines += [f"| {k} | {g[k]['gap']:.2f} | {g[k]['se']:.2f} | {'yes' if g[k]['clear'] else 'no'} |" for k in AP_KEYS]
        lines += ["", f"Real gap (AP_3D clear at 0.5 and 0.7): **{'yes' if g['real_gap'] else 'no'}**"]
    return "\n".join(lines) + "\n"
