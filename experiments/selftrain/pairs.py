"""Paired-by-seed differences of finished ablation runs (one JSON per seed), the tables of
docs/selftrain_results.md D-22.24 ... D-22.27:

    python -m experiments.selftrain.pairs RUN_seed0.json RUN_seed1.json RUN_seed2.json --base st3d_ros \\
        --arms st3d_ros_ts_cmlr_tm [--base-from OTHER_merged.json] [--write STEM]

The seeds' results are merged (``testbed.merge_seeds``); every arm is compared with ``--base`` seed by
seed (mean ± standard error of the differences) on AP_3D / AP_BEV at 0.7 and 0.5 and on R@0.5 / R@0.7
of the target cars with <= 30 points. ``--base-from`` takes the base row from another merged result
(the ST3D rows are reproduced digit for digit across runs with the same cached models, D-22.24).
``--write STEM`` writes ``STEM_merged.json`` / ``.md`` (``format_tables``)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from .ablation import format_tables
from .targets import paired
from .testbed import merge_seeds

__all__ = ["sparse_recall", "pair_rows", "main"]

KEYS = ("3d@0.7", "3d@0.5", "bev@0.7", "bev@0.5")
SPARSE_BINS = ("0-15", "16-30")


def sparse_recall(run: Dict[str, Any], key: str) -> float:
    """Recall (%) of the target cars with <= 30 points of one seed's row result (``key``:
    ``"recall@0.5"`` or ``"recall@0.7"``), pooled over the 0-15 and 16-30 bins."""
    r = run[key]
    n = sum(r[b]["n_gt"] for b in SPARSE_BINS)
    return 100.0 * sum(r[b]["n_recalled"] for b in SPARSE_BINS) / n if n else float("nan")


def pair_rows(per_seed: Dict[str, List[Dict[str, Any]]], base: str, arms: Sequence[str]) -> Dict[str, Dict[str, Any]]:
    """``{arm: {metric: paired(...)}}`` for every arm against ``base`` (rows of ``per_seed``)."""
    missing = [r for r in (base, *arms) if r not in per_seed]
    if missing:
        raise ValueError(f"rows: {missing} not in the runs (have {sorted(per_seed)})")
    out: Dict[str, Dict[str, Any]] = {}
    for a in arms:
        d = {k: paired([float(x["ap"][k]) for x in per_seed[base]], [float(x["ap"][k]) for x in per_seed[a]])
             for k in KEYS}
        for t in ("recall@0.5", "recall@0.7"):
            d[f"sparse {t}"] = paired([sparse_recall(x, t) for x in per_seed[base]], [sparse_recall(x, t) for x in per_seed[a]])
        out[a] = d
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.selftrain.pairs", description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="one ablation result JSON per seed")
    p.add_argument("--base", required=True, help="the row every arm is paired with")
    p.add_argument("--arms", nargs="+", required=True)
    p.add_argument("--base-from", type=Path, default=None, help="a merged result holding the --base row")
    p.add_argument("--write", type=Path, default=None, metavar="STEM")
    a = p.parse_args(argv)
    try:
        parts = [json.loads(f.read_text()) for f in a.runs]
        merged = merge_seeds(parts)
        per_seed = dict(merged["per_seed"])
        if a.base_from is not None:
            other = json.loads(a.base_from.read_text())["per_seed"]
            if a.base not in other:
                p.error(f"--base-from {a.base_from}: no row {a.base!r} (have {sorted(other)})")
            if len(other[a.base]) != len(merged["config"]["seeds"]):
                p.error(f"--base-from: {len(other[a.base])} seeds of {a.base!r}, the runs have {len(merged['config']['seeds'])}")
            per_seed[a.base] = other[a.base]
        res = pair_rows(per_seed, a.base, a.arms)
    except (OSError, ValueError, KeyError) as e:
        p.error(str(e))
    for arm, d in res.items():
        print(f"{arm} − {a.base} (seeds {merged['config']['seeds']}): " + "; ".join(
            f"{k} {v['mean']:+.2f} ± {v['se']:.2f}" for k, v in d.items()))
    if a.write is not None:
        a.write.with_name(a.write.name + "_merged.json").write_text(json.dumps(merged, indent=1, default=float))
        a.write.with_name(a.write.name + "_merged.md").write_text(format_tables(merged))
        print(f"wrote {a.write}_merged.json / .md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
