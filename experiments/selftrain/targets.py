"""Issue 14's targets, read off finished runs of :mod:`experiments.selftrain.ablation`.

    python -m experiments.selftrain.targets RESULT.json [RESULT_verified.json ...] [--md OUT.md]
    python -m experiments.selftrain.targets SWEEP.json     # a --mode sweep-cmlr run: the CMLR choice

Every file is one transfer's run (``--mode ablation``); a ``*_verified`` run's TS rows are added to
its transfer as ``st3d_ts@verified`` / ``st3d_ts_cmlr@verified`` (its other rows are the same
seeded checkpoints and are only checked to agree). The targets (issue 14, "The target we aim at"):

1. ``+ TS`` >= ``ST3D`` by >= 2 AP_3D at both 0.5 and 0.7, per transfer;
2. recall of sparse objects (16-30 target points, R@0.5 and R@0.7) of ``+ TS`` not below ``ST3D``;
3. ``+ TS + CMLR`` >= ``+ TS`` on at least 6 of the 8 AP numbers of two transfers;
4. ``+ TS + CMLR`` closes at least a third of the AP_3D@0.7 gap between ``ST3D`` and
   target-supervised.

Differences are **paired by seed**: every arm of a seed starts from the same source-only checkpoint
with the same data order (experiments/selftrain/README.md), so the per-seed difference is the
measured effect and its standard error is ``std(d, ddof=1) / sqrt(n)``. "Met" compares the mean
with the target; a mean within two standard errors of zero is also flagged "within noise".

For a ``--mode sweep-cmlr`` run (:func:`sweep_choice`) every CMLR setting is compared with the
setting it was centred on (:data:`SWEEP_CENTRE`) by the same paired differences, on the mean of the four AP numbers
per seed; the rule, fixed before the sweep ran (docs/decisions.md D-14.8): the best setting replaces
the default only when its paired gain is positive and at least two standard errors.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .report import AP_KEYS

__all__ = ["TS_MIN_GAIN", "GAP_FRACTION", "SPARSE_BIN", "SWEEP_CENTRE", "merge_runs", "paired", "targets", "format_targets",
           "sweep_choice", "format_sweep", "format_summary", "format_vs", "main"]

TS_MIN_GAIN = 2.0
"""Target 1: AP_3D points by which ``+ TS`` should beat ``ST3D`` (issue 14)."""
GAP_FRACTION = 1.0 / 3.0
"""Target 4: the share of the ST3D → target-supervised AP_3D@0.7 gap ``+ TS + CMLR`` should close."""
SPARSE_BIN = "16-30"
"""Target 2's point-support bin (issue 14: "sparse-object recall (16–30 points)")."""
VERIFIED = "@verified"


def merge_runs(results: Sequence[Dict[str, Any]]) -> Dict[str, Dict[str, Any]]:
    """Group runs by transfer; a verified run contributes its TS rows as ``<row>@verified``.

    Returns ``{transfer label: {"per_seed": {row: [per-seed result]}, "labels": {row: label},
    "seeds": [...], "files": [...]}}``. Raises ``ValueError`` when two runs of one transfer disagree
    on the seeds, or on a row both ran (they share the seeded source-only checkpoints, so the same
    row must give the same numbers)."""
    out: Dict[str, Dict[str, Any]] = {}
    for r in results:
        if r.get("mode", "ablation") != "ablation":
            raise ValueError(f"merge_runs: expected --mode ablation runs, got mode {r.get('mode')!r}")
        key = f"{r['source_label']} → {r['target_label']}"
        seeds = list(r["config"]["seeds"]) if "seeds" in r.get("config", {}) else None
        t = out.setdefault(key, {"per_seed": {}, "labels": {}, "seeds": seeds, "files": []})
        if t["seeds"] != seeds:
            raise ValueError(f"merge_runs: {key}: runs with different seeds {t['seeds']} and {seeds}")
        suffix = VERIFIED if r.get("repair") == "verified" else ""
        t["files"].append(r.get("_file", "?"))
        for row, runs in r["per_seed"].items():
            arm = r.get("arms", {}).get(row, {})
            ts = bool(arm.get("ts")) if isinstance(arm, dict) else False
            name = row + suffix if (suffix and ts) else row
            label = r["row_labels"].get(row, row) + (" (verified repair)" if name != row else "")
            if name in t["per_seed"]:
                a = [s["ap"] for s in t["per_seed"][name]]
                b = [s["ap"] for s in runs]
                if a != b:
                    raise ValueError(f"merge_runs: {key}: row {row!r} differs between runs ({a} vs {b})")
                continue
            t["per_seed"][name], t["labels"][name] = runs, label
    return out


def paired(a: Sequence[float], b: Sequence[float]) -> Dict[str, float]:
    """Mean and standard error of the per-seed difference ``b - a``.

    a, b: (S,) — one value per seed, the same seeds in the same order"""
    if len(a) != len(b) or not len(a):
        raise ValueError(f"paired: expected two equal, non-empty per-seed lists, got {len(a)} and {len(b)}")
    d = np.asarray(b, float) - np.asarray(a, float)
    se = float(d.std(ddof=1) / math.sqrt(d.size)) if d.size > 1 else float("nan")
    return {"mean": float(d.mean()), "se": se, "n": int(d.size), "values": d.tolist()}


def _ap(runs: List[Dict[str, Any]], k: str) -> List[float]:
    return [float(s["ap"][k]) for s in runs]


def _recall(runs: List[Dict[str, Any]], iou: str, b: str) -> List[float]:
    return [float(s[f"recall@{iou}"][b]["recall"]) for s in runs]


def targets(t: Dict[str, Any], ts: str = "st3d_ts", ts_cmlr: str = "st3d_ts_cmlr") -> Dict[str, Any]:
    """The four targets for one merged transfer (``merge_runs``'s value) and one TS variant.

    ts, ts_cmlr: the rows of ``+ TS`` and ``+ TS + CMLR`` (``"st3d_ts@verified"`` etc. for the
    verified repair). Missing rows give ``None`` for the targets that need them."""
    ps = t["per_seed"]
    out: Dict[str, Any] = {"ts": ts, "ts_cmlr": ts_cmlr}
    if "st3d" in ps and ts in ps:
        out["ts_vs_st3d"] = {k: paired(_ap(ps["st3d"], k), _ap(ps[ts], k)) for k in AP_KEYS}
        out["t1_met"] = all(out["ts_vs_st3d"][k]["mean"] >= TS_MIN_GAIN for k in ("3d@0.5", "3d@0.7"))
        out["sparse"] = {iou: paired(_recall(ps["st3d"], iou, SPARSE_BIN), _recall(ps[ts], iou, SPARSE_BIN))
                         for iou in ("0.5", "0.7")}
        out["sparse_n_gt"] = ps["st3d"][0]["recall@0.5"][SPARSE_BIN]["n_gt"]
        out["t2_met"] = all(v["mean"] >= 0 for v in out["sparse"].values())
    if ts in ps and ts_cmlr in ps:
        out["cmlr_vs_ts"] = {k: paired(_ap(ps[ts], k), _ap(ps[ts_cmlr], k)) for k in AP_KEYS}
        out["t3_wins"] = sum(v["mean"] >= 0 for v in out["cmlr_vs_ts"].values())
    if "st3d" in ps and ts_cmlr in ps and "target_sup" in ps:
        closure = {}
        for k in ("3d@0.7", "bev@0.7"):
            gap = float(np.mean(_ap(ps["target_sup"], k)) - np.mean(_ap(ps["st3d"], k)))
            gain = float(np.mean(_ap(ps[ts_cmlr], k)) - np.mean(_ap(ps["st3d"], k)))
            closure[k] = {"gap": gap, "gain": gain, "fraction": gain / gap if gap > 0 else None}
        out["closure"] = closure
        f = closure["3d@0.7"]["fraction"]
        out["t4_met"] = None if f is None else bool(f >= GAP_FRACTION)
    return out


def _d(p: Dict[str, float]) -> str:
    noise = "" if not math.isfinite(p["se"]) or abs(p["mean"]) > 2 * p["se"] else " ~"
    return f"{p['mean']:+.2f} ± {p['se']:.2f}{noise}"


def _cells(c: Dict[str, Dict[str, float]]) -> str:
    """The four AP columns of a table row, in :data:`AP_KEYS` order."""
    return " | ".join(_d(c[k]) for k in AP_KEYS)


def _yn(v: Optional[bool]) -> str:
    return "n/a" if v is None else ("**yes**" if v else "no")


ROW_ORDER = ("source_only", "source_cont", "plain", "st3d", "st3d_cmlr", "st3d_ts", "st3d_ts_cmlr",
             "st3d_ts@verified", "st3d_ts_cmlr@verified", "target_sup", "target_oracle")


def format_summary(merged: Dict[str, Dict[str, Any]]) -> str:
    """Markdown: every row of every transfer, AP mean ± std (ddof 1) over seeds and wall time."""
    lines = ["| Transfer | Row | AP_BEV@0.7 | AP_3D@0.7 | AP_BEV@0.5 | AP_3D@0.5 |", "|---|---|--:|--:|--:|--:|"]
    for key, t in merged.items():
        ps = t["per_seed"]
        for row in [r for r in ROW_ORDER if r in ps] + sorted(r for r in ps if r not in ROW_ORDER):
            cells = []
            for k in AP_KEYS:
                v = np.asarray(_ap(ps[row], k))
                cells.append(f"{v.mean():.1f} ± {v.std(ddof=1) if v.size > 1 else 0.0:.1f}")
            lines.append(f"| {key} | {t['labels'][row]} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def format_vs(merged: Dict[str, Dict[str, Any]], base: str) -> str:
    """Markdown: every self-training row minus ``base`` (``"source_cont"``: the equal-epochs
    control, D-14.6; ``"st3d"``), paired by seed; transfers without ``base`` are left out."""
    lines = ["| Transfer | Row | AP_BEV@0.7 | AP_3D@0.7 | AP_BEV@0.5 | AP_3D@0.5 |", "|---|---|--:|--:|--:|--:|"]
    skip = {base, "source_only", "target_sup", "target_oracle", "source_cont"}
    for key, t in merged.items():
        ps = t["per_seed"]
        if base not in ps:
            continue
        for row in [r for r in ROW_ORDER if r in ps and r not in skip]:
            d = {k: paired(_ap(ps[base], k), _ap(ps[row], k)) for k in AP_KEYS}
            lines.append(f"| {key} | {t['labels'][row]} | {_cells(d)} |")
    return "\n".join(lines) + "\n"


def format_targets(merged: Dict[str, Dict[str, Any]]) -> str:
    """Markdown: one table per target over every transfer and TS variant (paper / verified repair)."""
    rows: List[Tuple[str, str, Dict[str, Any]]] = []
    for key, t in merged.items():
        for variant, suf in (("paper", ""), ("verified", VERIFIED)):
            if "st3d_ts" + suf in t["per_seed"] or "st3d_ts_cmlr" + suf in t["per_seed"]:
                rows.append((key, variant, targets(t, "st3d_ts" + suf, "st3d_ts_cmlr" + suf)))
    lines = ["Paired per-seed differences, mean ± standard error (`~`: within two standard errors of 0).", "",
             "**Target 1** — + TS minus ST3D (AP points; target ≥ +2 AP_3D at 0.5 and 0.7):", "",
             "| Transfer | Repair | AP_BEV@0.7 | AP_3D@0.7 | AP_BEV@0.5 | AP_3D@0.5 | Met |", "|---|---|--:|--:|--:|--:|:-:|"]
    for key, v, r in rows:
        if "ts_vs_st3d" in r:
            c = r["ts_vs_st3d"]
            lines.append(f"| {key} | {v} | {_cells(c)} | {_yn(r['t1_met'])} |")
    lines += ["", f"**Target 2** — recall of {SPARSE_BIN}-point target cars, + TS minus ST3D (points; target ≥ 0):", "",
              "| Transfer | Repair | #GT | R@0.5 | R@0.7 | Met |", "|---|---|--:|--:|--:|:-:|"]
    for key, v, r in rows:
        if "sparse" in r:
            lines.append(f"| {key} | {v} | {r['sparse_n_gt']} | {_d(r['sparse']['0.5'])} | {_d(r['sparse']['0.7'])} | "
                         f"{_yn(r['t2_met'])} |")
    lines += ["", "**Target 3** — + TS + CMLR minus + TS (AP points; target: ≥ 0 on 6 of the 8 numbers of two transfers):", "",
              "| Transfer | Repair | AP_BEV@0.7 | AP_3D@0.7 | AP_BEV@0.5 | AP_3D@0.5 | ≥ 0 |", "|---|---|--:|--:|--:|--:|--:|"]
    for key, v, r in rows:
        if "cmlr_vs_ts" in r:
            c = r["cmlr_vs_ts"]
            lines.append(f"| {key} | {v} | {_cells(c)} | {r['t3_wins']} / 4 |")
    lines += ["", "**Target 4** — share of the ST3D → target-supervised gap at 0.7 that + TS + CMLR closes (target ≥ 1/3):", "",
              "| Transfer | Repair | AP_3D@0.7 gap | gain | share | AP_BEV@0.7 gap | gain | share | Met (3D) |",
              "|---|---|--:|--:|--:|--:|--:|--:|:-:|"]

    def f(x: Optional[float]) -> str:
        return "n/a" if x is None else f"{x:.2f}"
    for key, v, r in rows:
        if "closure" in r:
            a, b = r["closure"]["3d@0.7"], r["closure"]["bev@0.7"]
            lines.append(f"| {key} | {v} | {a['gap']:+.2f} | {a['gain']:+.2f} | {f(a['fraction'])} | {b['gap']:+.2f} | "
                         f"{b['gain']:+.2f} | {f(b['fraction'])} | {_yn(r['t4_met'])} |")
    return "\n".join(lines) + "\n"


SWEEP_CENTRE = (1.0, 0.1, 0.5)
"""(gamma, omega_min, beta) the issue-14 sweep varied one at a time around: ``CMLRConfig()``'s
provisional defaults when it ran (docs/decisions.md D7, D-14.8)."""


def sweep_choice(result: Dict[str, Any], centre: Sequence[float] = SWEEP_CENTRE) -> Dict[str, Any]:
    """Every CMLR setting of a sweep against the ``centre`` setting (the defaults it ran with):
    paired differences per AP key and of the per-seed mean of the four, and the setting the rule
    picks (module docstring).

    Returns ``{"default": row, "rows": {row: {"cmlr": {...}, "ap": {k: paired}, "mean4": paired}},
    "best": row, "adopt": bool}``; ``ValueError`` when the run is not a sweep or lacks the centre."""
    if result.get("mode") != "sweep-cmlr":
        raise ValueError(f"sweep_choice: expected a --mode sweep-cmlr run, got mode {result.get('mode')!r}")
    arms = {k: v for k, v in result["arms"].items() if isinstance(v, dict) and "cmlr" in v}
    want = dict(zip(("gamma", "omega_min", "beta"), (float(v) for v in centre)))
    default = [k for k, v in arms.items() if all(math.isclose(v["cmlr"][f], want[f]) for f in want)]
    if not default:
        raise ValueError(f"sweep_choice: no row with the centre setting {want} among {sorted(arms)}")
    base = result["per_seed"][default[0]]
    mean4 = lambda runs: [float(np.mean([s["ap"][k] for k in AP_KEYS])) for s in runs]  # noqa: E731
    rows = {}
    for k, v in arms.items():
        runs = result["per_seed"][k]
        rows[k] = {"cmlr": v["cmlr"], "ap": {a: paired(_ap(base, a), _ap(runs, a)) for a in AP_KEYS},
                   "mean4": paired(mean4(base), mean4(runs)), "mean4_abs": float(np.mean(mean4(runs)))}
    best = max(rows, key=lambda k: (rows[k]["mean4"]["mean"], k == default[0]))
    g = rows[best]["mean4"]
    adopt = bool(best != default[0] and g["mean"] > 0 and math.isfinite(g["se"]) and g["mean"] >= 2 * g["se"])
    return {"default": default[0], "rows": rows, "best": best, "adopt": adopt}


def format_sweep(choice: Dict[str, Any]) -> str:
    """Markdown table of :func:`sweep_choice` and the rule's answer."""
    lines = ["CMLR setting minus the sweep's centre (the defaults it ran with), paired per seed (AP points, mean ± s.e.; `~`: within two s.e. of 0).",
             "", "| γ | ω_min | β | AP_BEV@0.7 | AP_3D@0.7 | AP_BEV@0.5 | AP_3D@0.5 | mean of 4 | mean of 4 (abs.) |",
             "|--:|--:|--:|--:|--:|--:|--:|--:|--:|"]
    for k, r in choice["rows"].items():
        c, a = r["cmlr"], r["ap"]
        mark = " (default)" if k == choice["default"] else (" (best)" if k == choice["best"] else "")
        lines.append(f"| {c['gamma']:g} | {c['omega_min']:g} | {c['beta']:g}{mark} | {_cells(a)} | {_d(r['mean4'])} | "
                     f"{r['mean4_abs']:.2f} |")
    b = choice["rows"][choice["best"]]["cmlr"]
    lines += ["", f"Rule (D-14.8): best setting γ {b['gamma']:g}, ω_min {b['omega_min']:g}, β {b['beta']:g}; "
              + ("**adopt it as the default**." if choice["adopt"] else "**keep the default** (no setting beats it by ≥ 2 s.e.).")]
    return "\n".join(lines) + "\n"


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.selftrain.targets", description=__doc__.split("\n\n")[0])
    p.add_argument("results", nargs="+", type=Path, help="ablation result JSON files (--mode ablation)")
    p.add_argument("--md", type=Path, help="also write the tables to this file")
    p.add_argument("--centre", type=float, nargs=3, default=SWEEP_CENTRE, metavar=("GAMMA", "OMEGA_MIN", "BETA"),
                   help="the CMLR setting a sweep was centred on (default: %(default)s)")
    a = p.parse_args(argv)
    runs = []
    for f in a.results:
        try:
            r = json.loads(f.read_text())
        except (OSError, json.JSONDecodeError) as e:
            p.error(f"results: cannot read {f}: {e}")
        r["_file"] = str(f)
        runs.append(r)
    try:
        sweeps = [r for r in runs if r.get("mode") == "sweep-cmlr"]
        rest = [r for r in runs if r.get("mode") != "sweep-cmlr"]
        text = "".join(f"### CMLR sweep: {r['source_label']} → {r['target_label']} ({r['_file']})\n\n"
                       + format_sweep(sweep_choice(r, a.centre)) + "\n" for r in sweeps)
        if rest:
            merged = merge_runs(rest)
            text += (format_summary(merged) + "\nSelf-training rows minus the equal-epochs control (paired by seed, "
                     "AP points, mean ± s.e.):\n\n" + format_vs(merged, "source_cont") + "\n" + format_targets(merged))
    except (ValueError, KeyError) as e:
        p.error(f"results: {e}")
    print(text)
    if a.md:
        a.md.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
