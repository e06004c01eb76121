"""experiments.selftrain.targets: issue 14's targets from hand-made run results."""

import json
import math

import numpy as np
import pytest

from experiments.selftrain import targets as T

KEYS = ("bev@0.7", "3d@0.7", "bev@0.5", "3d@0.5")


def _seed(ap, r05=50.0, r07=20.0):
    rec = lambda r: {"16-30": {"n_gt": 10, "n_recalled": 0, "recall": r, "median_distance": 20.0}}
    return {"ap": dict(zip(KEYS, ap)), "recall@0.5": rec(r05), "recall@0.7": rec(r07)}


def _run(rows, repair="paper", seeds=(0, 1, 2), ts_rows=("st3d_ts", "st3d_ts_cmlr")):
    return {"mode": "ablation", "source_label": "A", "target_label": "B", "config": {"seeds": list(seeds)},
            "repair": repair, "row_labels": {k: k for k in rows},
            "arms": {k: {"ts": k in ts_rows} for k in rows if k not in ("source_only", "target_sup")},
            "per_seed": rows}


def test_paired_differences_by_seed():
    p = T.paired([1.0, 2.0, 3.0], [3.0, 3.0, 6.0])
    assert p["values"] == [2.0, 1.0, 3.0]
    assert p["mean"] == pytest.approx(2.0)
    assert p["se"] == pytest.approx(np.std([2, 1, 3], ddof=1) / math.sqrt(3))
    with pytest.raises(ValueError, match="equal, non-empty"):
        T.paired([1.0], [1.0, 2.0])


def test_targets_hand_made():
    st3d = [_seed((10, 10, 50, 50), r05=40), _seed((12, 12, 52, 52), r05=42), _seed((11, 11, 51, 51), r05=41)]
    ts = [_seed((13, 13, 53, 53), r05=39), _seed((15, 15, 55, 55), r05=41), _seed((14, 14, 54, 54), r05=40)]
    tsc = [_seed((14, 12, 54, 54)), _seed((16, 14, 56, 56)), _seed((15, 13, 55, 55))]
    sup = [_seed((20, 20, 60, 60))] * 3
    m = T.merge_runs([_run({"source_only": st3d, "st3d": st3d, "st3d_ts": ts, "st3d_ts_cmlr": tsc, "target_sup": sup})])
    r = T.targets(m["A → B"])
    assert r["ts_vs_st3d"]["3d@0.7"]["mean"] == pytest.approx(3.0) and r["t1_met"]
    assert r["sparse"]["0.5"]["mean"] == pytest.approx(-1.0) and not r["t2_met"]  # recall fell by 1 point
    assert r["t3_wins"] == 3  # 3d@0.7 fell by 1
    # 3d@0.7: ST3D mean 11, target-sup 20, TS+CMLR mean 13 -> 2 / 9 of the gap
    assert r["closure"]["3d@0.7"]["fraction"] == pytest.approx(2 / 9) and r["t4_met"] is False
    text = T.format_targets(m)
    assert "+3.00 ± 0.00" in text and "3 / 4" in text


def test_merge_adds_verified_rows_and_checks_agreement():
    base = [_seed((1, 2, 3, 4))] * 3
    other = [_seed((9, 9, 9, 9))] * 3
    paper = _run({"source_only": base, "st3d": base, "st3d_ts": base, "target_sup": base})
    ver = _run({"source_only": base, "st3d_ts": other, "target_sup": base}, repair="verified")
    m = T.merge_runs([paper, ver])["A → B"]
    assert m["per_seed"]["st3d_ts@verified"] is other and m["per_seed"]["st3d_ts"] is base
    r = T.targets(m, "st3d_ts@verified", "st3d_ts_cmlr@verified")
    assert r["ts_vs_st3d"]["bev@0.5"]["mean"] == pytest.approx(6.0) and "cmlr_vs_ts" not in r
    bad = _run({"source_only": other, "st3d_ts": other}, repair="verified")
    with pytest.raises(ValueError, match="row 'source_only' differs"):
        T.merge_runs([paper, bad])
    with pytest.raises(ValueError, match="different seeds"):
        T.merge_runs([paper, _run({"st3d": base}, seeds=(0, 1))])
    with pytest.raises(ValueError, match="--mode ablation"):
        T.merge_runs([{**paper, "mode": "gap"}])


def test_cli_writes_tables(tmp_path, capsys):
    base = [_seed((1, 2, 3, 4))] * 2
    f = tmp_path / "r.json"
    f.write_text(json.dumps(_run({"st3d": base, "st3d_ts": base, "st3d_ts_cmlr": base, "target_sup": base},
                                 seeds=(0, 1))))
    assert T.main([str(f), "--md", str(tmp_path / "t.md")]) == 0
    text = (tmp_path / "t.md").read_text()
    assert "Target 1" in text and "| A → B | st3d_ts | 1.0 ± 0.0 | 2.0 ± 0.0 |" in text
    with pytest.raises(SystemExit):
        T.main([str(tmp_path / "missing.json")])
    assert "cannot read" in capsys.readouterr().err


def _sweep(values):
    """values: {(gamma, omega_min, beta): [per-seed mean AP]} -> a sweep-cmlr result."""
    per_seed, arms = {}, {}
    for (g, o, b), aps in values.items():
        k = f"st3d_cmlr[g={g:g},o={o:g},b={b:g}]"
        per_seed[k] = [_seed((a, a, a, a)) for a in aps]
        arms[k] = {"ts": False, "cmlr": {"gamma": g, "omega_min": o, "beta": b}}
    return {"mode": "sweep-cmlr", "source_label": "A", "target_label": "B", "per_seed": per_seed, "arms": arms}


def test_sweep_choice_rule():
    c = T.SWEEP_CENTRE
    # a consistent +2 on every seed: adopted
    r = T.sweep_choice(_sweep({c: [10, 20, 30], (2.0, 0.1, 0.5): [12, 22, 32], (1.0, 0.1, 1.0): [9, 21, 29]}))
    assert r["best"] == "st3d_cmlr[g=2,o=0.1,b=0.5]" and r["adopt"]
    assert r["rows"]["st3d_cmlr[g=1,o=0.1,b=1]"]["mean4"]["values"] == [-1, 1, -1]
    # a larger but noisy mean gain: kept (gain 1.33 < 2 s.e.)
    r = T.sweep_choice(_sweep({c: [10, 20, 30], (4.0, 0.1, 0.5): [16, 18, 30]}))
    assert r["best"] == "st3d_cmlr[g=4,o=0.1,b=0.5]" and not r["adopt"]
    # nothing beats the centre: the centre is best and kept
    r = T.sweep_choice(_sweep({c: [10, 20, 30], (0.5, 0.1, 0.5): [9, 19, 29]}))
    assert r["best"] == r["default"] and not r["adopt"]
    assert "keep the default" in T.format_sweep(r)
    with pytest.raises(ValueError, match="no row with the centre"):
        T.sweep_choice(_sweep({(2.0, 0.1, 0.5): [1, 2, 3]}))
    with pytest.raises(ValueError, match="sweep-cmlr"):
        T.sweep_choice({"mode": "ablation"})


def test_format_vs_control_is_paired():
    cont = [_seed((10, 10, 50, 50)), _seed((20, 20, 60, 60))]
    st = [_seed((11, 12, 50, 49)), _seed((21, 22, 60, 59))]
    m = T.merge_runs([_run({"source_cont": cont, "st3d": st, "target_sup": cont}, seeds=(0, 1))])
    text = T.format_vs(m, "source_cont")
    assert "| A → B | st3d | +1.00 ± 0.00 | +2.00 ± 0.00 | +0.00 ± 0.00 ~ | -1.00 ± 0.00 |" in text
    assert "target_sup" not in text and T.format_vs(m, "plain").count("\n") == 2  # no such base row
