"""Sweep of HNSW ef_search and candidate count on the 351k memory of benchmarks/memory_340k.py (issue 15):
exact reference (brute force + re-rank + gate) for the first N queries, then the index with each setting.
Usage: python studies/memory_340k/memory_340k_ef_sweep.py WORK N."""
import os, sys, time, json, numpy as np
from simfuse.memory import ObjectMemory
from simfuse.memory import _retrieval as R
work = sys.argv[1]; nq = int(sys.argv[2])
m = ObjectMemory.load(os.path.join(work, "exact"), mmap=True, verify=False)
q = np.load(os.path.join(work, "queries.npy"))[2000 - nq:2000] if False else np.load(os.path.join(work, "queries.npy"))[:nq]
cfg = m.config; lab = np.asarray(m.labels)
t = time.perf_counter(); ci = m._brute_force(q, 32); ri, rs = m._rerank(q, ci); te = (time.perf_counter() - t) / nq * 1e3
ref = R.gate(ri, rs, lab, cfg.k, cfg.delta_1, cfg.delta_n)
print(f"exact {te:.1f} ms/query; load {os.getloadavg()[0]:.1f}", flush=True)
for ef, kc in ((192, 32), (384, 32), (192, 64), (384, 64), (768, 64), (512, 128)):
    m._candidates(q[:20], kc, False)
    t = time.perf_counter()
    c = m._index.knn(R.project(q, m._projection), kc, ef=max(ef, kc), num_threads=2)
    i, s = m._rerank(q, c); g = R.gate(i, s, lab, cfg.k, cfg.delta_1, cfg.delta_n)
    ms = (time.perf_counter() - t) / nq * 1e3
    same = (g.accepted == ref.accepted) & (g.index == ref.index) & (g.label == ref.label)
    rec = np.mean([len(set(i[r, :5]) & set(ri[r, :5])) / 5 for r in range(nq)])
    print(f"ef={ef} candidates={kc}: {ms:.2f} ms/query ({te/ms:.1f}x), gate identical {same.mean():.4f}, recall@5 {rec:.4f}; load {os.getloadavg()[0]:.1f}", flush=True)
