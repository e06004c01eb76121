"""The SimFuse3D component ablation on the synthetic world, one command (issue 7):

    python -m benchmarks.selftrain.ablation --source vehicle --target drone [--small] [--out DIR]

1. Generate the scenes once (source train / source test / target train / target test, disjoint
   seeds) and build the Object Memory once from the source-train GT (``MemoryConfig()`` defaults,
   read at run time and written to the JSON).
2. Per training seed: train source-only on source GT (checkpoint saved); evaluate it on the target
   test scans. From that same checkpoint, with the same data-order seed, run
   - ``plain``: ST3D-style self-training — at each refresh epoch the *current* model predicts on
     the raw target-train scans, predictions with score >= ``pseudo_threshold`` become the labels;
   - ``ts``: the same, plus ``simfuse.repair_scan`` on each scan at each refresh; the ScanEdit is
     kept per frame and applied when the scan is loaded (``simfuse.apply_edit``), the repaired
     boxes replace the pseudo boxes (score 1.0 for simulated ones);
   - ``cmlr``: plain, with ``simfuse.cmlr_weights`` of the pseudo-label scores weighting the
     RPN and R-CNN regression losses (``unit_weights`` + ``weighted_loss``);
   - ``ts_cmlr``: both (simulated objects weight 1);
   - ``target_sup``: the ceiling, fine-tuned on target-train GT for the same epochs.
3. Report AP_BEV / AP_3D at IoU 0.7 / 0.5 (R40) and recall by GT point support, mean and std over
   seeds, plus per-refresh pseudo-label statistics (count, precision at IoU 0.5 / 0.7, memory
   match rate, IoU before/after repair) and the pseudo-label reliability table of the last refresh.

Writes ``<out>/<source>_<target>_<size>.json`` and ``.md`` (tables) atomically; the source-only
checkpoints go to ``<out>/ckpt/``.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Sequence

import numpy as np
import torch

import simfuse
from simfuse.metrics import match_to_gt, reliability_table
from simfuse.simulation import simulation_preset
from simfuse.synthetic import generate_scenes

from .config import SIZES, RunConfig
from .data import Sample
from .model import BEVDetector
from .train import evaluate, predict, train_epochs

__all__ = ["ARMS", "run_ablation", "format_tables", "main"]

ARMS = ("plain", "ts", "cmlr", "ts_cmlr")
"""The four self-training arms; they differ only in what the refresh does."""
ROWS = ("source_only",) + ARMS + ("target_sup",)
ROW_NAMES = {"source_only": "Source only", "plain": "ST (plain)", "ts": "ST + TS", "cmlr": "ST + CMLR",
             "ts_cmlr": "ST + TS + CMLR", "target_sup": "Target-supervised"}
AP_KEYS = ("bev@0.7", "3d@0.7", "bev@0.5", "3d@0.5")


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def _gt_samples(scenes) -> List[Sample]:
    return [Sample(s.points, s.boxes, np.ones(s.boxes.shape[0]), None, s.frame_id) for s in scenes]


class _Refresher:
    """The pseudo-label refresh of one arm (teacher = the current model)."""

    def __init__(self, arm: str, scenes, memory, run: RunConfig, repair_cfg: simfuse.RepairConfig, log) -> None:
        self.arm, self.scenes, self.memory, self.run, self.repair_cfg, self.log = arm, scenes, memory, run, repair_cfg, log
        self.history: List[Dict[str, Any]] = []
        self.reliability: Dict[str, Any] = {}

    def __call__(self, model: BEVDetector, epoch: int) -> List[Sample]:
        t0 = time.perf_counter()
        dets = predict(model, [s.points for s in self.scenes], score_threshold=self.run.pseudo_threshold)
        t_pred = time.perf_counter() - t0
        use_ts = self.arm in ("ts", "ts_cmlr")
        use_cmlr = self.arm in ("cmlr", "ts_cmlr")
        samples: List[Sample] = []
        n_pl = n_sim = 0
        iou_before, iou_after, iou_sim_before, scores_all, npts_all = [], [], [], [], []
        t1 = time.perf_counter()
        for s, d in zip(self.scenes, dets):
            boxes, scores, edit, simulated = d.boxes, d.scores, None, np.zeros(d.boxes.shape[0], bool)
            before = match_to_gt(boxes, s.boxes).iou
            iou_before.append(before)
            scores_all.append(scores)
            npts_all.append(simfuse.points_in_boxes_mask(s.points, boxes).sum(1) if boxes.shape[0] else np.zeros(0, int))
            if use_ts and boxes.shape[0]:
                rep = simfuse.repair_scan(s.points, boxes, d.labels, scores, self.memory, origin=s.origin,
                                          config=self.repair_cfg)
                boxes, scores, edit, simulated = rep.boxes, rep.scores, rep.edit, rep.simulated
                iou_sim_before.append(before[simulated])
            iou_after.append(match_to_gt(boxes, s.boxes).iou if boxes.shape[0] else np.zeros(0))
            weights = (simfuse.cmlr_weights(scores, simulated=simulated) if use_cmlr else np.ones(boxes.shape[0]))
            samples.append(Sample(s.points, boxes, weights, edit, s.frame_id))
            n_pl += boxes.shape[0]
            n_sim += int(simulated.sum())
        t_rep = time.perf_counter() - t1
        ib, ia = np.concatenate(iou_before), np.concatenate(iou_after)
        n_gt = int(sum(s.boxes.shape[0] for s in self.scenes))
        rec = {"epoch": epoch, "n_pseudo": n_pl, "n_gt": n_gt,
               "precision@0.5": float((ib >= 0.5).mean()) if ib.size else None,
               "precision@0.7": float((ib >= 0.7).mean()) if ib.size else None,
               "mean_iou_before": float(ib.mean()) if ib.size else None,
               "mean_iou_after": float(ia.mean()) if ia.size else None,
               "n_simulated": n_sim, "match_rate": (n_sim / n_pl) if (use_ts and n_pl) else None,
               "seconds_predict": t_pred, "seconds_repair": t_rep}
        if use_ts and n_sim:
            isb = np.concatenate(iou_sim_before)
            sim_after = np.concatenate([match_to_gt(smp.edit.boxes, s.boxes).iou for smp, s in zip(samples, self.scenes)
                                        if smp.edit is not None and smp.edit.n_objects])
            rec.update(sim_iou_before=float(isb.mean()), sim_iou_after=float(sim_after.mean()))
        self.history.append(rec)
        if ib.size:
            t = reliability_table(np.clip(ib, 0, 1), np.clip(np.concatenate(scores_all), 0, 1),
                                  np.concatenate(npts_all).astype(np.int64))
            self.reliability = t.as_dict()
        self.log(f"    refresh@{epoch} [{self.arm}]: {n_pl} pseudo boxes ({n_gt} GT), "
                 f"prec@0.5 {rec['precision@0.5'] if ib.size else float('nan'):.3f}, "
                 f"mean IoU {rec['mean_iou_before'] or 0:.3f} -> {rec['mean_iou_after'] or 0:.3f}"
                 + (f", matched {n_sim} ({100 * rec['match_rate']:.1f} %)" if rec["match_rate"] is not None else "")
                 + f" [{t_pred:.1f}s + {t_rep:.1f}s]")
        return samples


def run_ablation(source: str, target: str, run: RunConfig, *, out_dir: Path, log=print) -> Dict[str, Any]:
    """Everything of the module docstring; returns the JSON-able result."""
    t_start = time.perf_counter()
    base = run.scene_seed
    log(f"scenes: {source} {run.n_source_train}+{run.n_source_test}, {target} {run.n_target_train}+{run.n_target_test}")
    src_train = generate_scenes(source, range(base, base + run.n_source_train), progress=False)
    src_test = generate_scenes(source, range(base + 10 ** 5, base + 10 ** 5 + run.n_source_test), progress=False)
    tgt_train = generate_scenes(target, range(base + 2 * 10 ** 5, base + 2 * 10 ** 5 + run.n_target_train), progress=False)
    tgt_test = generate_scenes(target, range(base + 3 * 10 ** 5, base + 3 * 10 ** 5 + run.n_target_test), progress=False)
    t_scenes = time.perf_counter() - t_start
    t0 = time.perf_counter()
    mem_cfg = simfuse.MemoryConfig()
    memory = simfuse.ObjectMemory.build(list(simfuse.io.instances_from_scenes(src_train)), mem_cfg, progress=False)
    t_memory = time.perf_counter() - t0
    repair_cfg = simfuse.RepairConfig(simulation=simulation_preset(source, target))
    log(f"memory: {len(memory)} entries (delta_1 {mem_cfg.delta_1}, delta_n {mem_cfg.delta_n}) in {t_memory:.1f}s; "
        f"simulation {repair_cfg.simulation}")
    src_samples, tgt_gt_samples = _gt_samples(src_train), _gt_samples(tgt_train)
    tgt_test_pts = [s.points for s in tgt_test]
    per_seed: Dict[str, List[Dict[str, Any]]] = {r: [] for r in ROWS}
    refresh_log: Dict[str, List[Any]] = {a: [] for a in ARMS}
    reliability: Dict[str, Any] = {}
    timings: Dict[str, List[float]] = {r: [] for r in ROWS}
    source_on_source: List[Dict[str, float]] = []
    ckpt_dir = out_dir / "ckpt"
    ckpt_dir.mkdir(parents=True, exist_ok=True)

    def ev(model, scenes_pts, scenes):
        return evaluate(predict(model, scenes_pts, score_threshold=run.eval_score_threshold), scenes,
                        recall_score_threshold=run.recall_score_threshold)

    for seed in run.seeds:
        log(f"seed {seed}: source-only training ({run.source_epochs} epochs x {len(src_samples)} scans)")
        torch.manual_seed(seed)
        model = BEVDetector(run.detector)
        t0 = time.perf_counter()
        train_epochs(model, lambda e: src_samples, range(run.source_epochs), lr=run.lr, run=run,
                     rng=np.random.default_rng(seed), log=log)
        timings["source_only"].append(time.perf_counter() - t0)
        ck = ckpt_dir / f"{source}_{target}_seed{seed}_source_only.pt"
        tmp = ck.with_suffix(".pt.tmp")
        torch.save({"state_dict": model.state_dict(), "detector": run.detector.__dict__, "seed": seed}, tmp)
        os.replace(tmp, ck)
        state = copy.deepcopy(model.state_dict())
        r = ev(model, tgt_test_pts, tgt_test)
        per_seed["source_only"].append(r)
        if src_test:
            source_on_source.append(ev(model, [s.points for s in src_test], src_test)["ap"])
            log(f"  source-only on source test: {_fmt_ap(source_on_source[-1])}")
        log(f"  source-only on target test: {_fmt_ap(r['ap'])}")
        for arm in ARMS + ("target_sup",):
            m = BEVDetector(run.detector)
            m.load_state_dict(state)
            rng = np.random.default_rng(10_000 + seed)  # same data order / augmentation in every arm
            t0 = time.perf_counter()
            if arm == "target_sup":
                fetch = lambda e: tgt_gt_samples  # noqa: E731
                refresher = None
            else:
                refresher = _Refresher(arm, tgt_train, memory, run, repair_cfg, log)
                current: List[List[Sample]] = []

                def fetch(e, m=m, refresher=refresher, current=current):
                    if e in run.refresh_epochs:
                        current[:] = [refresher(m, e)]
                    return current[0]
            log(f"  arm {arm}")
            train_epochs(m, fetch, range(run.st_epochs), lr=run.st_lr, run=run, rng=rng, log=log)
            timings[arm].append(time.perf_counter() - t0)
            r = ev(m, tgt_test_pts, tgt_test)
            per_seed[arm].append(r)
            if refresher is not None:
                refresh_log[arm].append(refresher.history)
                reliability[arm] = refresher.reliability
            log(f"  {arm}: {_fmt_ap(r['ap'])}")
    result = {
        "source": source, "target": target, "config": _config_dict(run),
        "memory": {"entries": len(memory), "delta_1": mem_cfg.delta_1, "delta_n": mem_cfg.delta_n,
                   "k": mem_cfg.k},
        "simulation": dict(repair_cfg.simulation.__dict__),
        "cmlr": {"gamma": simfuse.CMLRConfig().gamma, "omega_min": simfuse.CMLRConfig().omega_min,
                 "beta": simfuse.CMLRConfig().beta},
        "per_seed": per_seed, "summary": summarize(per_seed), "refresh": refresh_log,
        "reliability_last_refresh": reliability, "source_only_on_source": source_on_source,
        "timings_s": {"scenes": t_scenes, "memory": t_memory, **{k: v for k, v in timings.items()},
                      "total": time.perf_counter() - t_start},
    }
    return result


def _fmt_ap(ap: Dict[str, float]) -> str:
    return "  ".join(f"{k} {ap[k]:.2f}" for k in AP_KEYS)


def _config_dict(run: RunConfig) -> Dict[str, Any]:
    d = dict(run.__dict__)
    d["detector"] = dict(run.detector.__dict__)
    return d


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


def _pm(s: Dict[str, Any]) -> str:
    if s["mean"] is None:
        return "n/a"
    return f"{s['mean']:.2f}±{s['std']:.2f}"


def format_tables(result: Dict[str, Any]) -> str:
    """Markdown: the ablation table in the paper's format (TS, CMLR, AP@0.7 and AP@0.5 as
    AP_BEV / AP_3D, mean±std over seeds) and the recall-by-GT-point-support table."""
    s = result["summary"]
    n_seeds = len(result["config"]["seeds"])
    tr = f"{result['source'].capitalize()}→{result['target'].capitalize()}"
    lines = [f"### {tr}: AP_BEV / AP_3D (%), R40, mean±std over {n_seeds} seeds", "",
             "| Row | TS | CMLR | AP@0.7 (BEV / 3D) | AP@0.5 (BEV / 3D) |", "|---|:-:|:-:|---|---|"]
    flags = {"plain": ("", ""), "ts": ("✓", ""), "cmlr": ("", "✓"), "ts_cmlr": ("✓", "✓")}
    for row in ROWS:
        if row not in s:
            continue
        ap = s[row]["ap"]
        ts, cm = flags.get(row, ("", ""))
        lines.append(f"| {ROW_NAMES[row]} | {ts} | {cm} | {_pm(ap['bev@0.7'])} / {_pm(ap['3d@0.7'])} | "
                     f"{_pm(ap['bev@0.5'])} / {_pm(ap['3d@0.5'])} |")
    lines += ["", f"### {tr}: recall (%) by target GT point support (3D IoU, score >= "
              f"{result['config']['recall_score_threshold']}), mean±std over {n_seeds} seeds", "",
              "| GT pts. | #GT | Dist. (m) | " + " | ".join(f"{ROW_NAMES[r]} R@0.5 / R@0.7" for r in ROWS if r in s) + " |",
              "|---|--:|--:|" + "---|" * sum(1 for r in ROWS if r in s)]
    bins = list(s["source_only"]["recall@0.5"].keys())
    for b in bins:
        ref = s["source_only"]["recall@0.5"][b]
        dist = ref["median_distance"]
        cells = [f"{_pm(s[r]['recall@0.5'][b]['recall'])} / {_pm(s[r]['recall@0.7'][b]['recall'])}" for r in ROWS if r in s]
        lines.append(f"| {b} | {ref['n_gt']} | {dist:.2f} | " + " | ".join(cells) + " |" if dist is not None else
                     f"| {b} | {ref['n_gt']} | n/a | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.selftrain.ablation", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--source", default="vehicle")
    p.add_argument("--target", default="drone")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--small", action="store_true", help="the < 3 min setting")
    size.add_argument("--tiny", action="store_true", help="the test's setting (< 60 s)")
    p.add_argument("--seeds", type=int, nargs="+", help="override the training seeds")
    p.add_argument("--out", default="out/selftrain")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.set_flush_denormal(True)  # denormal weights/gradients made CPU training ~10x slower (measured)
    size_name = "small" if a.small else "tiny" if a.tiny else "default"
    run = SIZES[size_name]()
    if a.seeds:
        run = run.replace(seeds=tuple(a.seeds))
    out = Path(a.out)

    def log(msg: str) -> None:
        print(msg, flush=True)

    result = run_ablation(a.source, a.target, run, out_dir=out, log=log)
    result["size"] = size_name
    stem = f"{a.source}_{a.target}_{size_name}"
    tables = format_tables(result)
    _atomic_write(out / f"{stem}.json", json.dumps(result, indent=1, default=float))
    _atomic_write(out / f"{stem}.md", tables)
    print(tables)
    print(f"total {result['timings_s']['total']:.1f}s; wrote {out / (stem + '.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
