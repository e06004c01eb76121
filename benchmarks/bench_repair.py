"""End-to-end repair speed against a 100k-entry memory (issue 4, "Performance").

1. One synthetic 64-beam vehicle-sensor frame with 30 pseudo boxes: median ms per frame and the
   split between crop + encode, retrieve, simulate and replace. The stages are disjoint pieces of
   the pipeline (nothing is run twice), so they add up to the whole; one plain ``repair_scan`` call
   is timed beside them.
2. A refresh: ``repair_frames`` over F frames with 5 pseudo boxes each, frames/s, and the time
   projected for 7,000 frames (the paper's Pi3DET Vehicle->Drone refresh; goal < 2 min here).
   Baseline in the same run: the same frames through ``repair_scan`` one at a time (one memory
   query per frame instead of one per chunk). The verified configuration (issue 11,
   ``RepairConfig.verified()``) on the same frames, interleaved with the paper gate's runs, as a
   ratio to it; ``--naive`` adds its numpy/scipy reference path (the code before the numba kernels,
   docs/decisions.md D-11.10), checked to give the same edits. Both gates run with
   ``repair_frames``' worker threads (``--threads``, default 1) and, interleaved, serial
   (``threads=0``; docs/decisions.md D-11.14), and serial with each frame's crops encoded on their
   own (the code before D-11.14), and with ``--processes`` worker processes (default 2;
   D-11.20), all checked to give the same edits.

The 100k entries are real descriptors and points of synthetic vehicle cars (``--real`` entries,
default 5,000), each replicated with a small seeded perturbation of its descriptor (renormalised)
so that the index holds 100k distinct, realistically structured vectors; the replicas share
their source points.

    python benchmarks/bench_repair.py [--entries 100000] [--real 5000] [--frames 300] [--threads T [T ...]]
        [--processes [P ...]] [--naive]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import numpy as np

from simfuse.boxes import points_in_boxes_mask
from simfuse.descriptor import encode_crops
from simfuse.io import instances_from_scenes
from simfuse.gate import BUILTIN_THRESHOLDS, VerifiedGate
from simfuse.memory import MemoryConfig, ObjectMemory
from simfuse.repair import (Frame, RepairConfig, ScanEdit, adapt_features, apply_edit, empty_edit, repair_frames,
                            repair_scan)
from simfuse.simulation import simulate_target, simulation_preset
from simfuse.synthetic import emulate_teacher, generate_scenes


def build_memory(n_entries: int, n_real: int, seed: int) -> ObjectMemory:
    inst, s = [], 0
    while len(inst) < n_real:
        batch = generate_scenes("vehicle", list(range(s, s + 40)), progress=False)
        inst += list(instances_from_scenes(batch))
        s += 40
    inst = inst[:n_real]
    cfg = MemoryConfig()
    t = time.perf_counter()
    real = ObjectMemory.build(inst, config=MemoryConfig(index="exact"), progress=False)
    t_enc = time.perf_counter() - t
    z = np.asarray(real.descriptors)
    rng = np.random.default_rng(seed)
    reps = int(np.ceil(n_entries / z.shape[0]))
    zz = np.concatenate([z] + [z + rng.normal(0, 0.003, z.shape).astype(np.float32) for _ in range(reps - 1)])[:n_entries]
    zz /= np.linalg.norm(zz, axis=1, keepdims=True)
    insts = [real.instance(j % len(real)) for j in range(n_entries)]
    t = time.perf_counter()
    mem = ObjectMemory.from_descriptors(zz.astype(np.float32), insts, config=cfg, progress=False)
    print(f"memory: {len(mem)} entries ({n_real} real, encoded in {t_enc:.1f} s = {n_real / t_enc:.0f} obj/s; "
          f"index built in {time.perf_counter() - t:.1f} s)")
    return mem


def _paper_repair_config(sim_cfg) -> RepairConfig:
    """The paper's repair (method.md §2.4 gate, ``RepairConfig.paper``; the default before
    docs/decisions.md D-11.18) with the preset: the split below rebuilds that pipeline stage by
    stage. Older simfuse (no ``paper()``) had it as the default, or only the gate field to set."""
    if hasattr(RepairConfig, "paper"):
        return RepairConfig.paper(simulation=sim_cfg)
    extra = {"gate": "paper"} if "gate" in {f.name for f in dataclasses.fields(RepairConfig)} else {}
    return RepairConfig(simulation=sim_cfg, **extra)


def one_frame_split(mem: ObjectMemory, repeats: int) -> None:
    """Per-stage split of one repair_scan call. The stages are the pipeline's own pieces, each run
    once per repeat and never overlapping, so they add up to the whole: (1) crop + encode
    (``encode_crops``, the first half of ``ObjectMemory.query``), (2) retrieve + gate
    (``query_descriptors``), (3) simulate (the crops of the accepted boxes, ``simulate_target`` and
    the feature-column policy), (4) replace (Eq. 6: the ScanEdit and its one replay). The whole is a
    plain ``repair_scan`` call, timed on its own; the sum of the stages is printed beside it."""
    scene = generate_scenes("vehicle", [900_000], progress=False)[0]
    boxes = scene.boxes[:30] + np.random.default_rng(0).normal(0, 0.1, (min(30, scene.boxes.shape[0]), 7)) * [1, 1, 0.2, 0, 0, 0, 0.5]
    scores = np.full(boxes.shape[0], 0.6)
    labels = np.ones(boxes.shape[0], np.int64)
    sim_cfg = simulation_preset("vehicle", "drone")
    cfg = _paper_repair_config(sim_cfg)
    pts, origin = scene.points, scene.origin
    stages = ("crop + encode", "retrieve", "simulate", "replace")
    t = {k: [] for k in stages + ("whole", "crop alone")}
    for _ in range(repeats):
        t0 = time.perf_counter()
        enc = encode_crops(pts, boxes, origin=origin, config=mem.config.descriptor)
        t1 = time.perf_counter()
        q = mem.query_descriptors(enc.descriptors, valid=enc.valid)
        t2 = time.perf_counter()
        rows = np.nonzero(np.asarray(q.accepted))[0]
        crops = points_in_boxes_mask(pts, boxes[rows]) if rows.size else None
        kept, new_boxes, inserted = [], [], []
        for r, row in enumerate(rows):
            inst = mem.instance(int(q.index[row]))
            obj = simulate_target(boxes[row], inst, (inst.origin, origin), target_points=pts[crops[r]], config=sim_cfg)
            if obj.points.shape[0]:
                kept.append(row)
                new_boxes.append(obj.box)
                inserted.append(adapt_features(obj.points, pts.shape[1]))
        t3 = time.perf_counter()
        k = np.asarray(kept, np.int64)
        if k.size:
            counts = np.array([p.shape[0] for p in inserted], np.int64)
            edit = ScanEdit(k, boxes[k].copy(), np.asarray(new_boxes), np.asarray(q.label)[k], np.asarray(q.index)[k],
                            np.concatenate(inserted), np.r_[0, np.cumsum(counts)].astype(np.int64))
        else:
            edit = empty_edit(pts.shape[1])
        repaired = apply_edit(pts, edit)
        t4 = time.perf_counter()
        out = repair_scan(pts, boxes, labels, scores, mem, origin=origin, config=cfg)
        t5 = time.perf_counter()
        points_in_boxes_mask(pts, boxes)
        t6 = time.perf_counter()
        for name, v in zip(stages + ("whole", "crop alone"), (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5)):
            t[name].append(v * 1000)
    # the rebuilt pipeline is the real one: same edit, same points
    assert np.array_equal(repaired, out.points) and np.array_equal(edit.rows, out.edit.rows), "split != repair_scan"
    print(f"\none frame: {pts.shape[0]} points, {boxes.shape[0]} pseudo boxes, "
          f"{int(np.sum(q.accepted))} accepted, {edit.n_objects} replaced (median of {repeats})")
    med = {k: float(np.median(v)) for k, v in t.items()}
    total = sum(med[k] for k in stages)
    for k in stages:
        print(f"  {k:<14} {med[k]:8.2f} ms  ({100 * med[k] / total:4.1f} % of the stage sum)")
    print(f"  {'stage sum':<14} {total:8.2f} ms")
    print(f"  {'repair_scan':<14} {med['whole']:8.2f} ms  (one call, timed alone; stage sum / whole = "
          f"{total / med['whole']:.2f})")
    print(f"  (inside crop + encode: the in-box crop of the {boxes.shape[0]} boxes alone takes {med['crop alone']:.2f} ms)")


def _naive_verified_path():
    """Context: the verified gate and the resampling on their numpy/scipy references (the code
    before the numba kernels of docs/decisions.md D-11.10), to time the speed-up in the same run."""
    import contextlib

    import simfuse.gate._verified as gate
    import simfuse.repair._scan as scan
    from simfuse import _rays
    from simfuse.simulation import _resample

    @contextlib.contextmanager
    def ctx():
        saved = (gate.verified_query, scan.resample_to_scan, scan.scan_rays_indexed, scan._with_occluder)
        gate.verified_query = gate.verified_query_naive
        scan.resample_to_scan = lambda p, b, rays, c: _resample._resample(p, b, rays, c, naive=True)
        scan.scan_rays_indexed = lambda p, o: (_rays.scan_rays_naive(p, o), None)
        scan._with_occluder = lambda sc, p, o, occ: _rays.scan_rays_naive(p, o, occ)
        try:
            yield
        finally:
            gate.verified_query, scan.resample_to_scan, scan.scan_rays_indexed, scan._with_occluder = saved

    return ctx()


def _per_frame_encoding():
    """Context: ``repair_frames`` encoding each frame's crops on its own (``encode_crops`` per frame,
    two parallel kernel launches per frame), as before the chunk was encoded in one call
    (docs/decisions.md D-11.14); same descriptors, to time the change in the same run."""
    import contextlib

    import simfuse.repair.frames as fr
    from simfuse.descriptor import EncodedCrops, encode_crops

    def per_frame(scans, config):
        parts = [encode_crops(p, b, origin=o, config=config) for p, b, o in scans]
        return EncodedCrops(*(np.concatenate([getattr(x, n) for x in parts]) for n in EncodedCrops._fields))

    @contextlib.contextmanager
    def ctx():
        saved = fr._encode_scans
        fr._encode_scans = per_frame
        try:
            yield
        finally:
            fr._encode_scans = saved

    return ctx()


def refresh(mem: ObjectMemory, n_frames: int, repeats: int, naive: bool, threads, processes=()) -> None:
    scenes = generate_scenes("drone", list(range(700_000, 700_000 + n_frames)), progress=False)
    frames = []
    for i, s in enumerate(scenes):
        pl = emulate_teacher(s, seed=i)
        k = min(5, pl.boxes.shape[0])
        frames.append(Frame(s.frame_id, s.points, pl.boxes[:k], pl.labels[:k], pl.scores[:k], s.origin))
    cfg = _paper_repair_config(simulation_preset("vehicle", "drone"))
    # issue 11: the verified gate with target-faithful replacement, same frames, same memory
    # (explicit built-in thresholds: calibration is a one-off cost, measured in repair_quality.py;
    # the footprint follows box_dims as in RepairConfig(), so that this is the default repair)
    ver = RepairConfig.verified(gate=VerifiedGate(thresholds=BUILTIN_THRESHOLDS))
    assert ver == RepairConfig(gate=VerifiedGate(thresholds=BUILTIN_THRESHOLDS))
    assert dataclasses.replace(ver, gate=RepairConfig().gate) == RepairConfig()
    n_threads, more = threads[0], threads[1:]
    repair_frames(frames[:2], mem, config=ver, progress=False, threads=n_threads)  # numba kernels loaded
    # each row: (label, config, threads); interleaved, so that a change of load hits all alike.
    # threads=0 is repair_frames without workers (docs/decisions.md D-11.14): everything in the
    # calling thread, one chunk after the other
    rows = [("paper", cfg, n_threads), ("verified", ver, n_threads), ("paper serial", cfg, 0),
            ("verified serial", ver, 0)] + [(f"verified threads={t}", ver, t) for t in more] + \
        [("paper before", cfg, 0), ("verified before", ver, 0)] + \
        [(f"{g} processes={p}", c_, 0) for p in processes for g, c_ in (("paper", cfg), ("verified", ver))]
    wall = {r[0]: [] for r in rows}
    cpu = {r[0]: [] for r in rows}
    t_naive, res = [], {}
    for _ in range(repeats):
        for name, c, th in rows:
            import contextlib

            with (_per_frame_encoding() if name.endswith("before") else contextlib.nullcontext()):
                # worker processes (D-11.20): their CPU is not this process's; wall is what counts
                kw = {"processes": int(name.rsplit("=", 1)[1])} if " processes=" in name else {}
                t0, c0 = time.perf_counter(), time.process_time()
                res[name] = repair_frames(frames, mem, config=c, progress=False, chunk_frames=64, threads=th, **kw)
                wall[name].append(time.perf_counter() - t0)
                cpu[name].append(time.process_time() - c0)
        if naive:
            with _naive_verified_path():
                t0 = time.perf_counter()
                res_n = repair_frames(frames, mem, config=ver, progress=False, chunk_frames=64, threads=0)
                t_naive.append(time.perf_counter() - t0)
            same = all(np.array_equal(a, b) for f in frames for a, b in zip(res["verified"].store[f.frame_id],
                                                                            res_n.store[f.frame_id]))
            assert same, "the verified refresh differs from its naive reference"
        for a, b in [("verified", "verified serial"), ("paper", "paper serial"), ("paper before", "paper serial"),
                     ("verified before", "verified serial")] + [(f"verified threads={t}", "verified") for t in more] + \
                    [(f"{g} processes={p}", f"{g} serial") for p in processes for g in ("paper", "verified")]:
            assert all(np.array_equal(x, y) for f in frames for x, y in zip(res[a].store[f.frame_id],
                                                                            res[b].store[f.frame_id])), a
    t0 = time.perf_counter()
    for f in frames:
        repair_scan(f.points, f.boxes, f.labels, f.scores, mem, origin=f.origin, config=cfg)
    t_loop = time.perf_counter() - t0
    w = {k: float(np.median(v)) for k, v in wall.items()}
    c = {k: float(np.median(v)) for k, v in cpu.items()}
    n_boxes = sum(f.boxes.shape[0] for f in frames)
    print(f"\nrefresh: {n_frames} drone frames, {n_boxes} pseudo boxes, {res['paper'].store.meta['simulated']} simulated "
          f"(medians of {repeats} interleaved runs; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; "
          f"repair_frames(threads={n_threads}) unless marked serial = threads=0)")

    def row(label, t, extra=""):
        print(f"  {label:<44} {t:7.2f} s  {n_frames / t:7.1f} frames/s  -> 7,000 frames in "
              f"{7000 / (n_frames / t) / 60:.2f} min{extra}")

    row("repair_frames, paper gate", w["paper"])
    row("repair_frames, paper gate, serial", w["paper serial"], f"  (the workers: {w['paper serial'] / w['paper']:.2f}x)")
    print(f"  {'repair_scan loop (baseline)':<44} {t_loop:7.2f} s  {n_frames / t_loop:7.1f} frames/s  "
          f"ratio {t_loop / w['paper']:.2f}x")
    row("repair_frames, verified gate + resample", w["verified"],
        f"  ({res['verified'].store.meta['simulated']} simulated; {w['verified'] / w['paper']:.2f}x the paper gate)")
    row("the same, serial", w["verified serial"],
        f"  ({w['verified serial'] / w['paper serial']:.2f}x the serial paper gate; the workers: "
        f"{w['verified serial'] / w['verified']:.2f}x, identical edits)")
    for t in more:
        k = f"verified threads={t}"
        row(f"the same, threads={t}", w[k], f"  ({w[k] / w['paper']:.2f}x the paper gate; CPU {c[k]:.2f} s; identical edits)")
    print(f"  CPU time of the process (all threads; less sensitive to other load): paper {c['paper']:.2f} s, verified "
          f"{c['verified']:.2f} s = {c['verified'] / c['paper']:.2f}x; verified extra "
          f"{1000 * (c['verified'] - c['paper']) / n_frames:.1f} ms of CPU per frame; serial: paper "
          f"{c['paper serial']:.2f} s, verified {c['verified serial']:.2f} s")
    print(f"  cores busy (CPU / wall): paper {c['paper'] / w['paper']:.2f}, verified {c['verified'] / w['verified']:.2f}; "
          f"serial: paper {c['paper serial'] / w['paper serial']:.2f}, verified "
          f"{c['verified serial'] / w['verified serial']:.2f}")
    print(f"  before D-11.14 (each frame's crops encoded on their own, serial): paper {w['paper before']:.2f} s "
          f"(CPU {c['paper before']:.2f} s), verified {w['verified before']:.2f} s (CPU {c['verified before']:.2f} s) = "
          f"{w['verified before'] / w['paper before']:.2f}x -> 7,000 frames in {7000 / (n_frames / w['verified before']) / 60:.2f} "
          f"min; one encoder call per chunk: {w['verified before'] / w['verified serial']:.2f}x faster verified, "
          f"{w['paper before'] / w['paper serial']:.2f}x paper (serial both), identical edits")
    for p in processes:
        for g in ("paper", "verified"):
            k = f"{g} processes={p}"
            row(f"{g}, processes={p}", w[k], f"  ({w[f'{g} serial'] / w[k]:.2f}x faster than serial; "
                f"{w[k] / w['paper serial']:.2f}x the serial paper gate; identical edits)")
    if naive:
        t_n = float(np.median(t_naive))
        row("the same, numpy/scipy reference path, serial", t_n,
            f"  ({t_n / w['paper']:.2f}x the paper gate; the kernels are {t_n / w['verified serial']:.2f}x faster "
            f"serial, identical edits)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--entries", type=int, default=100_000)
    ap.add_argument("--real", type=int, default=5_000)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--refresh-repeats", type=int, default=3, help="interleaved timings of each refresh (median)")
    ap.add_argument("--threads", type=int, nargs="+", default=[1],
                    help="repair_frames(threads=...) of the paper and verified rows (default 1: one worker; "
                         "repair_frames' default is 0, the serial rows); further values add verified rows")
    ap.add_argument("--processes", type=int, nargs="*", default=[2],
                    help="repair_frames(processes=...) rows of both gates (worker processes, docs/decisions.md "
                         "D-11.20; default 2, the machine's cores; none: --processes with no value)")
    ap.add_argument("--naive", action="store_true",
                    help="also time the verified refresh on the numpy/scipy reference path (docs/decisions.md D-11.10)")
    a = ap.parse_args(argv)
    mem = build_memory(a.entries, a.real, a.seed)
    one_frame_split(mem, a.repeats)
    refresh(mem, a.frames, a.refresh_repeats, a.naive, a.threads, a.processes)
    return 0


if __name__ == "__main__":
    sys.exit(main())
