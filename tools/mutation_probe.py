"""Mutation probe of the default repair path (issue 27): does the suite catch small, plausible bugs?

Each mutant below names a source file, an exact piece of its text, the replacement and the test
files (optionally ``file::test`` node ids or ``-k`` expressions) that should catch it. The probe
copies the repository once to a temporary directory (never touching the working tree), then for
each mutant writes the mutated file into the copy, runs the named tests there with the copy's
``src`` first on ``PYTHONPATH``, restores the file, and reports ``caught`` (a test failed),
``SURVIVED`` (all passed), ``timeout`` or ``stale`` (the old text is not in the file exactly once:
the table needs re-pointing). The unmutated selection of every mutant must pass first
(``--baseline``, on by default), or a "caught" would prove nothing.

    python tools/mutation_probe.py                 # every mutant
    python tools/mutation_probe.py --only M1 F7    # some of them
    python tools/mutation_probe.py --list          # the table
    python tools/mutation_probe.py --check         # only that every old text occurs exactly once

Run it under ``nice -n 10`` on the shared machine. Paths live in ``FILES`` (one place to re-point
when modules move: a key that no longer exists is looked up by file name under ``src/``).

Non-equivalence: every mutant here changes an answer the documentation fixes (the docstring or
decision record each ``why`` names); a mutant the probe reports ``caught`` is shown non-equivalent
by the failing test, which asserts the documented behaviour from its own construction.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import List, NamedTuple, Tuple

ROOT = Path(__file__).resolve().parents[1]

#: Module files, relative to the repository root (re-point here when modules move).
FILES = {
    "gate": "src/simfuse/gate/_verified.py",
    "verify": "src/simfuse/gate/_verify.py",
    "calibrate": "src/simfuse/gate/_calibrate.py",
    "logistic": "src/simfuse/gate/_logistic.py",
    "register": "src/simfuse/gate/_register.py",
    "codes": "src/simfuse/memory/_codes.py",
    "retrieval": "src/simfuse/memory/_retrieval.py",
    "resample": "src/simfuse/simulation/_resample.py",
    "clear": "src/simfuse/repair/_clear.py",
    "scan": "src/simfuse/repair/_scan.py",
    "frames": "src/simfuse/repair/frames.py",
    "edit": "src/simfuse/repair/_edit.py",
    "edit_store": "src/simfuse/repair/edit_store.py",
    "ap_inputs": "src/simfuse/metrics/_ap_inputs.py",
    "kernels": "src/simfuse/gate/_verify_kernels.py",
    "stamp": "src/simfuse/repair/_stamp.py",
    "gates": "src/simfuse/gate/_gates.py",
    "viewpoint": "src/simfuse/simulation/_viewpoint.py",
}

#: Test files, relative to the repository root.
T_BOUND = "tests/test_default_path_boundaries.py"
T_CAL = "tests/test_default_path_calibration.py"
T_GATE = "tests/test_verified_gate.py"
T_LOG = "tests/test_verified_logistic.py"
T_CLEAR = "tests/test_clear_replacement.py"
T_REFRESH = "tests/test_refresh.py"
T_RESAMPLE = "tests/test_resample.py"
T_COMPACT = "tests/test_memory_compact.py"
T_KITTI = "tests/test_average_precision_kitti.py"


class Mutant(NamedTuple):
    id: str
    file: str  # a key of FILES
    old: str  # exact text, must occur once
    new: str
    tests: Tuple[str, ...]  # pytest arguments (files, node ids, "-k", "expr")
    why: str  # the documented behaviour it breaks


MUTANTS: List[Mutant] = [
    # ---- the eight survivors of the issue-27 audit
    Mutant("M1", "gate", "/ b[3:6])).max(axis=1)", "/ b[3:6])).min(axis=1)", (T_BOUND, "-k", "size_consistency"),
           "size consistency on ANY axis (_verify docstring step 2)"),
    Mutant("M2", "calibrate", "near = min(fitted, key=lambda c: (abs(c - b), -c))",
           "near = min(fitted, key=lambda c: (abs(c - b), c))", (T_CAL,),
           "inherited bin: ties to the denser side (_calibrate docstring)"),
    Mutant("M3", "logistic", "n_p, n_n = max(int(pos.sum()), 1), max(int((~pos).sum()), 1)",
           "n_p, n_n = max(int((pos & val).sum()), 1), max(int((~pos & val).sum()), 1)", (T_BOUND, "-k", "best_threshold_normalises"),
           "TPR/FPR over all queries (best_threshold docstring)"),
    Mutant("M4", "resample", "out[:, :3] = (t[keep, None] * d[keep] + rays.origin)",
           "out[:, :3] = (t[keep, None] * d[keep])", (T_BOUND, "-k", "resampled_points"),
           "inserted point on the ray from the sensor origin (_resample docstring step 3)"),
    Mutant("M5", "clear", "column[:, 3:5] += 2.0 * config.grow", "column[:, 3:5] += config.grow", (T_BOUND, "-k", "grown_footprint"),
           "footprint grown by grow on every side (ClearReplacement.grow)"),
    Mutant("M6", "scan", "b_sim[0] += c * shift[row, 0] - s_ * shift[row, 1]\n"
                         "                b_sim[1] += s_ * shift[row, 0] + c * shift[row, 1]",
           "b_sim[0] += c * shift[row, 0] + s_ * shift[row, 1]\n"
           "                b_sim[1] += -s_ * shift[row, 0] + c * shift[row, 1]", (T_BOUND, "-k", "turned_by_the_box_heading"),
           "shift in the pseudo box frame, x along the heading (VerifiedMatch.shift)"),
    Mutant("M7", "ap_inputs", "small = p.height < min_h", "small = p.height <= min_h", (T_BOUND, "-k", "minimum_height"),
           "KITTI ignores detections UNDER the minimum height"),
    Mutant("M8", "codes", "np.sqrt(sq / m) / 127.0", "np.sqrt(sq / m) / 255.0", (T_BOUND, "-k", "int8"),
           "int8 step 4 sigma / 127 (_codes docstring)"),
    # ---- fresh mutants of the default repair path
    Mutant("F1", "gate", "valid & (cov >= thr[bins, 0])", "valid & (cov > thr[bins, 0])", (T_BOUND, "-k", "each_threshold"),
           "coverage >= t_cov (_verify docstring step 5)"),
    Mutant("F2", "gate", "(fs <= thr[bins, 1])", "(fs < thr[bins, 1])", (T_BOUND, "-k", "each_threshold"),
           "free_space <= t_fs (step 5)"),
    Mutant("F3", "gate", "(chosen_sim >= thr[bins, 2])", "(chosen_sim > thr[bins, 2])", (T_BOUND, "-k", "each_threshold"),
           "cosine >= t_cos (step 5)"),
    Mutant("F4", "gate", "valid = (index >= 0) & (cov > 0) & (voted > 0)", "valid = (index >= 0) & (cov > 0)",
           (T_BOUND, "-k", "without_a_voted"), "accepted only when the vote found a class (step 6, _accept docstring)"),
    Mutant("F5", "gate", "return valid & (score >= model[bins, -1])", "return valid & (score > model[bins, -1])",
           (T_BOUND, "-k", "logistic_rule_accepts"), "logistic: accept iff w.f + b >= t (_logistic docstring)"),
    Mutant("F6", "gate", "x = logistic_features(cov, fs, chosen_sim, top1, support)",
           "x = logistic_features(cov, fs, top1, chosen_sim, support)", (T_BOUND, "-k", "logistic_rule_accepts"),
           "feature order (coverage, free space, cosine, top-1 cosine, support)"),
    Mutant("F7", "gate", "shift[i] = register_bev(region, posed, dims, config.search)\n    index = np.where(accepted, index, -1)",
           "shift[i] = register_bev(region, posed, dims, config.search)", (T_BOUND, "-k", "each_threshold"),
           "index is -1 where not accepted (VerifiedMatch.index)"),
    Mutant("F8", "gate", "above = (loc[:, 2] > -b[5] / 2 + config.ground_margin)", "above = (loc[:, 2] > -b[5] / 2)",
           (T_BOUND, "-k", "coverage_counts"), "ground points are no evidence (VerifyConfig.ground_margin)"),
    Mutant("F9", "gate", "at = math.atan2(float(tmed[1] - origin[1]), float(tmed[0] - origin[0]))",
           "at = math.atan2(float(tmed[1]), float(tmed[0]))", (T_BOUND, "-k", "coverage_counts"),
           "the flip closer to the ray alignment seen from the target origin (step 3)"),
    Mutant("F10", "gates", "return np.searchsorted(np.asarray(self.bins), np.asarray(n_points, np.int64), side=\"right\")",
           "return np.searchsorted(np.asarray(self.bins), np.asarray(n_points, np.int64), side=\"left\")",
           (T_GATE + "::test_verify_config_validation",), "bins [0,10), [10,30), ... (VerifyConfig.bins)"),
    Mutant("F11", "viewpoint", "return np.sqrt(np.asarray(source, np.float64) * np.asarray(pseudo, np.float64))",
           "return (np.asarray(source, np.float64) + np.asarray(pseudo, np.float64)) / 2.0",
           (T_GATE + "::test_footprint_dims_hand_values_and_errors",), "footprint 'mean' is sqrt(source * pseudo)"),
    Mutant("F12", "calibrate", "for tf in FREE_SPACE_GRID[::-1]:", "for tf in FREE_SPACE_GRID:", (T_CAL,),
           "ties to the loosest free space (the fixed _calibrate docstring)"),
    Mutant("F13", "calibrate", "a_c = (cov > 0) & (cov >= tc)", "a_c = (cov >= tc)", (T_CAL,),
           "a candidate needs coverage > 0 (COVERAGE_GRID -1 = nothing beyond > 0)"),
    Mutant("F14", "calibrate", "for b in range(nb) if counts[b][0] >= min_positives}",
           "for b in range(nb) if counts[b][0] > min_positives}", (T_CAL,),
           "a bin with min_positives positives fits its own thresholds"),
    Mutant("F15", "logistic", "if j > best_j + 1e-12:\n            best_j, best_t = j, float(t)",
           "if j >= best_j - 1e-12:\n            best_j, best_t = j, float(t)", (T_LOG + "::test_best_threshold_hand_cases",),
           "best_threshold: ties to the lowest t"),
    Mutant("F16", "logistic", "row = fitted[b] if b in fitted else fitted[min(fitted, key=lambda c: (abs(c - b), -c))]",
           "row = fitted[b] if b in fitted else fitted[min(fitted, key=lambda c: (abs(c - b), c))]",
           (T_LOG + "::test_fit_bins_inherits_pools_and_gives_up_clearly",), "logistic inheritance: denser side"),
    Mutant("F17", "resample", "keep = np.isfinite(t) & ~(occ & (rr < t - config.depth_margin))",
           "keep = np.isfinite(t) & ~(occ & (rr < t + config.depth_margin))", (T_BOUND, "-k", "depth_margin"),
           "a real return more than depth_margin IN FRONT occludes (Resample.depth_margin)"),
    Mutant("F18", "resample", "keep = np.isfinite(t) & ~(occ & (rr < t - config.depth_margin))",
           "keep = np.isfinite(t) & ~(rr < t - config.depth_margin)",
           (T_CLEAR + "::test_cleared_points_no_longer_occlude_when_resampling",),
           "only raw points that stay in the scan occlude (_resample docstring step 4)"),
    Mutant("F19", "clear", "column[:, 2] -= config.grow / 2", "column[:, 2] -= config.grow", (T_BOUND, "-k", "grown_footprint"),
           "the column spans grow below the bottom face up to the top face"),
    Mutant("F20", "clear", "ground = float(np.quantile(z, config.ground_quantile)) if z.size >= config.min_points",
           "ground = float(np.quantile(z, config.ground_quantile)) if z.size > config.min_points", (T_BOUND, "-k", "min_points"),
           "min_points points suffice for a ground estimate (ClearReplacement.min_points)"),
    Mutant("F21", "scan", "out_labels[kept] = voted[kept]", "out_labels[kept] = lab[kept]", (T_BOUND, "-k", "turned_by_the_box_heading"),
           "simulated rows take the voted class (method.md 2.4)"),
    Mutant("F22", "scan", "occluder &= ~clear_mask(pts, regions)", "pass",
           (T_CLEAR + "::test_cleared_points_no_longer_occlude_when_resampling",),
           "a cleared raw point no longer occludes (D-11.8)"),
    Mutant("F23", "frames", "        pending.clear()", "        pass", (T_REFRESH, "-k", "thread_count"),
           "each chunk's frames collected once (meta counts)"),
    Mutant("F24", "frames", "                start += m\n", "\n", (T_REFRESH, "-k", "thread_count"),
           "each frame gets its own rows of the chunk's query"),
    Mutant("F25", "frames", "n_sim += int(lab.simulated.sum())", "n_sim += m", (T_REFRESH, "-k", "thread_count"),
           "meta['simulated'] counts simulated rows"),
    Mutant("F26", "codes", "out[i, c] = a0[i] + s + t", "out[i, c] = s + t", (T_COMPACT, "-k", "code_rerank_matches_reference or near_lossless"),
           "code similarity includes q . mean (_codes docstring)"),
    Mutant("F27", "codes", "step_hi = np.maximum(2.0 * amax / 32767.0, 1e-12)",
           "step_hi = np.maximum(amax / 32767.0, 1e-12)", (T_BOUND, "-k", "int16"),
           "int16 step 2 max|c| / 32767: entries to twice the sample's range do not clip"),
    Mutant("F28", "verify", "loc[:, 2] += (float(source_box[5]) - float(box[5])) / 2.0",
           "loc[:, 2] += (float(box[5]) - float(source_box[5])) / 2.0",
           (T_GATE + "::test_pose_in_box_frame_matches_simulate_target",), "bottom faces aligned (step 3)"),
    Mutant("F29", "edit", "        keep &= ~clear_mask(pts, edit.clear_regions)\n", "\n",
           (T_CLEAR, "-k", "replay_equals"), "the replay removes the clear regions too (apply_edit, D-11.9)"),
    Mutant("F30", "edit", "keep = _points_in_boxes_checked(pts, edit.clear_boxes) < 0",
           "keep = _points_in_boxes_checked(pts, edit.clear_boxes) <= 0", (T_CLEAR, "-k", "replay_equals"),
           "Eq. 6 removes the points inside EVERY cleared box"),
    Mutant("F31", "edit_store", 'for q in ("k", "delta_1", "delta_n", "ef_search", "num_threads"):',
           'for q in ("k", "delta_1", "ef_search", "num_threads"):', (T_BOUND, "-k", "fingerprint"),
           "query-time settings do not change the memory id (memory_fingerprint)"),
    Mutant("F32", "kernels", "out[si] = mean - lam * cnt / max(r_n, 1)", "out[si] = mean",
           (T_GATE, "-k", "register_bev_matches_naive or recovers_a_shift"),
           "registration score: mean distance minus 0.3 x the held fraction (register_bev)"),
    Mutant("F33", "kernels", "if abs(qx) <= hx and abs(qy) <= hy:", "if abs(qx) <= hx:",
           (T_GATE, "-k", "register_bev_matches_naive or recovers_a_shift"),
           "registration counts the points inside the footprint on both axes"),
    Mutant("F34", "verify", "through = int(np.count_nonzero(met & (rr > t + _FS_MARGIN)))",
           "through = int(np.count_nonzero(met & (rr > t)))", (T_GATE, "-k", "free_space_hand_cases"),
           "free space: a return MORE than 0.3 m beyond the posed surface passed through it (free_space)"),
    # ---- bugs the fixed weak tests now catch themselves (F23 and F29 above are the other two)
    Mutant("W1", "calibrate", "a = _accept(cov_a, fs_a, cos_a, thr[b])", "a = _accept(cov_a, fs_a, cos_a, thr[0])",
           (T_GATE + "::test_calibrate_fits_stores_and_checks",), "each bin's rates at its own thresholds"),
    Mutant("W2", "gate", "return valid & (score >= model[bins, -1])", "return valid & (score > model[bins, -1])",
           (T_LOG, "-k", "the_gate_applies"), "the logistic gate test decides at a threshold one query sits on"),
    Mutant("F35", "scan", "edit = with_scan(edit, scan_stamp(pts, o_t))", "edit = with_scan(edit, scan_stamp(pts, np.zeros(3)))",
           (T_BOUND, "-k", "turned_by_the_box_heading"), "the stamp records the sensor origin the repair used (D-23.1)"),
    Mutant("F36", "scan", "edit = ScanEdit(kept, bx[kept].copy(), out_boxes[kept].copy()",
           "edit = ScanEdit(kept, out_boxes[kept].copy(), out_boxes[kept].copy()",
           (T_BOUND, "-k", "turned_by_the_box_heading"), "Eq. 6 clears the ORIGINAL pseudo box (method.md 3 step 9)"),
    Mutant("F37", "scan", "out_scores[kept] = 1.0", "out_scores[kept] = sc[kept]",
           (T_BOUND, "-k", "turned_by_the_box_heading"), "simulated rows score 1.0 (paper III-B)"),
    Mutant("F38", "stamp", "head = np.ascontiguousarray(pts[:STAMP_ROWS], dtype=np.float32)",
           "head = np.ascontiguousarray(pts[:STAMP_ROWS, :3], dtype=np.float32)",
           ("tests/test_edit_store_provenance.py", "-k", "first_rows"), "the digest covers every column (D-23.1)"),
    Mutant("F39", "clear", "out[e, 7] = ground + config.ground_margin", "out[e, 7] = ground",
           (T_BOUND, "-k", "min_points"), "the floor is the ground + ground_margin (ClearReplacement.ground_margin)"),
    Mutant("F40", "gate", "grown[:, 3:5] += 2.0 * (config.search + 0.5)", "grown[:, 3:5] += config.search + 0.5",
           (T_BOUND, "-k", "turned_by_the_box_heading or registration_reaches"),
           "the registration sees the points within search + 0.5 m of the box (verified_query)"),
]


def resolve(key: str, root: Path) -> Path:
    rel = FILES[key]
    p = root / rel
    if p.exists():
        return p
    hits = sorted((root / "src").rglob(Path(rel).name))
    if len(hits) == 1:
        return hits[0]
    raise FileNotFoundError(f"FILES[{key!r}] = {rel!r} not found under {root} (candidates by name: {hits}); "
                            f"re-point it in tools/mutation_probe.py")


def check_table(root: Path = ROOT) -> List[str]:
    """Problems with the table on the tree at ``root``: missing files, old texts not found exactly once."""
    bad = []
    ids = [m.id for m in MUTANTS]
    if len(set(ids)) != len(ids):
        bad.append(f"duplicate mutant ids: {sorted({i for i in ids if ids.count(i) > 1})}")
    for m in MUTANTS:
        try:
            text = resolve(m.file, root).read_text()
        except FileNotFoundError as e:
            bad.append(f"{m.id}: {e}")
            continue
        n = text.count(m.old)
        if n != 1:
            bad.append(f"{m.id}: old text found {n} times in {FILES[m.file]}: {m.old!r}")
        if m.old == m.new:
            bad.append(f"{m.id}: old and new text are the same")
        for t in m.tests:
            f = t.split("::")[0]
            if f.startswith("tests/") and not (root / f).exists():
                bad.append(f"{m.id}: test file {f} not found")
    return bad


def _copy_repo(dst: Path) -> None:
    ignore = shutil.ignore_patterns(".git", ".venv*", ".hypothesis", ".pytest_cache", "out", "*.egg-info")
    for name in ("src", "tests", "docs", "examples", "benchmarks"):
        if (ROOT / name).exists():
            shutil.copytree(ROOT / name, dst / name, ignore=ignore, copy_function=shutil.copy2)
    for f in ROOT.iterdir():
        if f.is_file():
            shutil.copy2(f, dst / f.name)


def _run(copy: Path, tests: Tuple[str, ...], timeout: float) -> Tuple[str, float, str]:
    env = dict(os.environ, PYTHONPATH=str(copy / "src"), PYTHONDONTWRITEBYTECODE="1")
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "-W", "ignore", *tests]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, cwd=copy, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "timeout", time.perf_counter() - t0, ""
    tail = (p.stdout + p.stderr).strip().splitlines()
    return ("passed" if p.returncode == 0 else f"failed(rc={p.returncode})"), time.perf_counter() - t0, \
        "\n".join(tail[-15:])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="*", help="mutant ids to run")
    ap.add_argument("--list", action="store_true", help="print the table and exit")
    ap.add_argument("--check", action="store_true", help="only check that every old text occurs once")
    ap.add_argument("--no-baseline", action="store_true", help="skip the unmutated runs")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per pytest run")
    ap.add_argument("--verbose", action="store_true", help="print the test output tail of every run")
    a = ap.parse_args(argv)
    chosen = [m for m in MUTANTS if not a.only or m.id in a.only]
    if a.list:
        for m in chosen:
            print(f"{m.id:4s} {FILES[m.file]:42s} {m.why}\n       tests: {' '.join(m.tests)}")
        return 0
    bad = check_table()
    if bad:
        print("stale table:\n  " + "\n  ".join(bad), file=sys.stderr)
        return 2
    if a.check:
        print(f"{len(MUTANTS)} mutants, table OK")
        return 0
    with tempfile.TemporaryDirectory(prefix="simfuse-mutants-") as tmp:
        copy = Path(tmp)
        _copy_repo(copy)
        if not a.no_baseline:
            for sel in sorted({m.tests for m in chosen}):
                status, secs, tail = _run(copy, sel, a.timeout)
                print(f"baseline {' '.join(sel)}: {status} ({secs:.0f} s)", flush=True)
                if status != "passed":
                    print(tail, file=sys.stderr)
                    return 3
        rows = []
        for m in chosen:
            path = resolve(m.file, copy)
            original = path.read_text()
            path.write_text(original.replace(m.old, m.new, 1))
            try:
                status, secs, tail = _run(copy, m.tests, a.timeout)
            finally:
                path.write_text(original)
            verdict = "SURVIVED" if status == "passed" else ("timeout" if status == "timeout" else "caught")
            rows.append((m, verdict, secs))
            print(f"{m.id:4s} {verdict:8s} {secs:5.0f} s  {FILES[m.file]}  ({m.why})", flush=True)
            if a.verbose or verdict == "SURVIVED":
                print("      " + tail.replace("\n", "\n      "))
    caught = sum(v == "caught" for _, v, _ in rows)
    print(f"\nkilled {caught} / {len(rows)} mutants ({100.0 * caught / max(len(rows), 1):.0f} %); survivors: "
          f"{[m.id for m, v, _ in rows if v == 'SURVIVED'] or 'none'}")
    return 0 if caught == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
