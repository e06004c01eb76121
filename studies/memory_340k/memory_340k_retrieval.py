"""Benchmark: retrieval on the 351k-entry memory of benchmarks/memory_340k.py (issue 15).

Usage: ``python studies/memory_340k/memory_340k_retrieval.py WORK N_QUERIES BATCH`` after
``memory_340k.py --work WORK`` has built ``WORK/exact`` and written ``WORK/queries.npy`` (drone GT
crops, another platform). Baseline: ``exact=True`` (blocked float32 brute force + exact re-rank +
gate) = "full-precision exact search". Shipped: the default query (HNSW on the PCA-256 projection +
exact re-rank), interleaved batch by batch, medians of ms/query. Compact: the codes a compact build
fits (``fit_codebook`` on the same ``pca_sample`` rows) re-ranking the same index's candidates,
i.e. what ``storage="compact"`` answers when its index returns the same candidates (its HNSW is
built the same way); written because building the compact memory's own index again did not fit
the session. The load average is printed as it goes.
"""
import json, os, sys, time, numpy as np
from simfuse.memory import ObjectMemory
from simfuse.memory import _retrieval as R, _codes as C
work = sys.argv[1]; nq = int(sys.argv[2]); batch = int(sys.argv[3])
def load(): return "load avg %.1f / %.1f / %.1f" % os.getloadavg()
print("start", load(), flush=True)
t0 = time.perf_counter(); exact = ObjectMemory.load(os.path.join(work, "exact"), mmap=True, verify=False)
print(f"load(verify=False) {time.perf_counter()-t0:.2f} s; {len(exact)} entries", flush=True)
q = np.load(os.path.join(work, "queries.npy"))[:nq]
cfg = exact.config; lab = np.asarray(exact.labels); ok = np.ones(batch, bool)
def run(b, ex):
    idx, sim = exact._ranked(b, ok[:b.shape[0]], cfg.k, ex)
    return idx, sim, R.gate(idx, sim, lab, cfg.k, cfg.delta_1, cfg.delta_n)
run(q[:50], False); run(q[:4], True)
T = {"exact": [], "shipped": []}; O = {"exact": [], "shipped": []}
for s in range(0, nq, batch):
    b = q[s:s + batch]
    for key, ex in (("exact", True), ("shipped", False)):
        t = time.perf_counter(); O[key].append(run(b, ex)); T[key].append((time.perf_counter() - t) / b.shape[0] * 1e3)
    print(s, {k: round(v[-1], 3) for k, v in T.items()}, load(), flush=True)
cat = lambda key, f: np.concatenate([o[2][f] for o in O[key]])
ref_idx = np.concatenate([o[0] for o in O["exact"]])
def agree(acc, top, lab_, idx):
    same = (acc == cat("exact", 0)) & (top == cat("exact", 1)) & (lab_ == cat("exact", 3))
    rec = np.mean([len(set(idx[i, :5]) & set(ref_idx[i, :5])) / 5 for i in range(idx.shape[0])])
    return dict(gate_identical=float(same.mean()), accepted_identical=float(np.mean(acc == cat("exact", 0))),
                top1_identical=float(np.mean(top == cat("exact", 1))), recall5=float(rec), accepted=float(acc.mean()))
res = {"n": len(exact), "queries": nq, "exact_ms": float(np.median(T["exact"])), "shipped_ms": float(np.median(T["shipped"]))}
res["shipped"] = agree(cat("shipped", 0), cat("shipped", 1), cat("shipped", 3), np.concatenate([o[0] for o in O["shipped"]]))
print(json.dumps(res), flush=True)
# compact emulation: codes as a compact build fits them, re-rank of the same index's candidates
t = time.perf_counter(); book = C.fit_codebook(exact.descriptors, 1024, sample=cfg.tuning.pca_sample, seed=cfg.tuning.seed)
print(f"code book fitted in {time.perf_counter()-t:.0f} s", flush=True)
cand = exact._candidates(q, R.candidate_count(cfg.k), False)
rows = np.unique(cand[cand >= 0]); pos = np.full(len(exact), -1, np.int64); pos[rows] = np.arange(rows.size)
hi, lo = C.encode_codes(np.asarray(exact.descriptors[rows]), book)
loc = np.where(cand >= 0, pos[np.maximum(cand, 0)], -1)
C.code_rerank(hi, lo, C.code_queries(q[:2], book), loc[:2]); t = time.perf_counter(); sims = C.code_rerank(hi, lo, C.code_queries(q, book), loc); rr = (time.perf_counter() - t) / nq * 1e3
idx, sim = R._sort_ranked(cand, sims)
g = R.gate(idx, sim, lab, cfg.k, cfg.delta_1, cfg.delta_n)
res["compact_emulated"] = agree(g.accepted, g.index, g.label, idx); res["compact_rerank_ms"] = rr
# and the compact memory's own brute force would be over codes; full-precision reference stays the exact one
print(json.dumps(res), flush=True)
json.dump(res, open(os.path.join(work, "ret340k.json"), "w"), indent=1)
print("end", load(), flush=True)
