"""Check ``average_precision(protocol="kitti")`` against OpenPCDet's own KITTI evaluation code.

Needs a copy of OpenPCDet's ``pcdet/datasets/kitti/kitti_object_eval_python/eval.py`` (not shipped
with simfuse) and numba. Its ``rotate_iou`` is a CUDA kernel, so the script loads ``eval.py`` with
that import removed and feeds the box overlaps from :mod:`simfuse.boxes` instead (the same numbers
go to both sides; what is compared is the matching, sampling and interpolation). Seeded random
cases: cars, pedestrians, vans, persons sitting and another class, missed, found, duplicated and
mislabelled detections, false positives, tied scores, empty frames, random 2D heights, occlusion
and truncation. Prints the number of compared values and the largest absolute difference for
``eval_class`` (R40 and R11, easy / moderate / hard) and for ``get_official_eval_result``'s printed
table.

    git -C OpenPCDet show HEAD:pcdet/datasets/kitti/kitti_object_eval_python/eval.py > /tmp/eval.py
    .venv/bin/python studies/kitti_eval_check/check_kitti_eval.py /tmp/eval.py [--seeds 20]
"""

from __future__ import annotations

import argparse
import math
import re
import types
import warnings

import numpy as np

from simfuse.boxes import iou_3d, iou_bev
from simfuse.metrics import average_precision

NAMES = {1: "Car", 2: "Pedestrian", 3: "Cyclist", 4: "Van", 5: "Person_sitting", 6: "Truck", 7: "DontCare"}
DIFFS = ("easy", "moderate", "hard")
CAR = np.array([4.0, 2.0, 1.5])


def load_upstream(path: str) -> types.ModuleType:
    src = open(path).read()
    src = re.sub(r"^from \.rotate_iou import rotate_iou_gpu_eval$", "rotate_iou_gpu_eval = None", src, flags=re.M)
    mod = types.ModuleType("kitti_eval_upstream")
    exec(compile(src, path, "exec"), mod.__dict__)

    def overlaps_from_annos(first, second, metric, num_parts=50):
        # eval_class calls this as (dt_annos, gt_annos): per frame a (P, G) block
        split = mod.get_split_parts(len(first), num_parts)
        per_frame, parted, idx = [], [], 0
        for part in split:
            a, b = first[idx:idx + part], second[idx:idx + part]
            block = np.zeros((sum(len(x["name"]) for x in a), sum(len(x["name"]) for x in b)))
            r = c = 0
            for x in a:
                m = x["_iou"][metric]
                block[r:r + m.shape[0], c:c + m.shape[1]] = m
                per_frame.append(m)
                r, c = r + m.shape[0], c + m.shape[1]
            parted.append(block)
            idx += part
        return (per_frame, parted, np.array([len(x["name"]) for x in first]),
                np.array([len(x["name"]) for x in second]))

    mod.calculate_iou_partly = overlaps_from_annos
    return mod


def random_case(seed: int, n_frames: int, image_fields: bool):
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(n_frames):
        g = int(rng.integers(0, 8))
        xy = np.stack([rng.permutation(9)[:g] * 6.0, rng.uniform(-1, 1, g)], 1) if g else np.zeros((0, 2))
        gb = np.c_[xy, rng.uniform(-0.2, 0.2, g), CAR * rng.uniform(0.85, 1.15, (g, 3)),
                   rng.uniform(-np.pi, np.pi, g)].reshape(-1, 7)
        gl = rng.choice([1, 1, 1, 2, 2, 4, 5, 7], g)
        boxes, labels = [], []
        for j in range(g):
            for _ in range(int(rng.choice([0, 1, 1, 1, 2]))):
                b = gb[j].copy()
                b[:3] += rng.normal(0, 0.35, 3)
                b[3:6] *= rng.uniform(0.85, 1.15, 3)
                b[6] += rng.normal(0, 0.15)
                boxes.append(b)
                lab = gl[j] if gl[j] in (1, 2) else int(rng.choice([1, 2]))
                labels.append(lab if rng.random() < 0.9 else 3 - lab)
        for _ in range(int(rng.integers(0, 3))):
            boxes.append(np.r_[rng.uniform(-5, 55), rng.uniform(-8, 8), 0.0, CAR, rng.uniform(-3, 3)])
            labels.append(int(rng.integers(1, 3)))
        n = len(boxes)
        sc = rng.random(n)
        tie = rng.random(n) < 0.3
        sc[tie] = np.round(sc[tie], 1)
        hi = (lambda k: rng.uniform(15, 60, k)) if image_fields else (lambda k: np.full(k, 100.0))
        frames.append(dict(gb=gb, gl=gl, gh=hi(g), gocc=rng.integers(0, 4, g) if image_fields else np.zeros(g, int),
                           gtr=rng.uniform(0, 0.6, g) if image_fields else np.zeros(g),
                           pb=np.array(boxes).reshape(-1, 7), pl=np.array(labels, np.int64), sc=sc, ph=hi(n)))
    return frames


def annos(frames):
    gt_annos, dt_annos = [], []
    for f in frames:
        g, p = f["gb"].shape[0], f["pb"].shape[0]
        ious = {m: (np.asarray(fn(f["pb"], f["gb"]), np.float64) if p and g else np.zeros((p, g)))
                for m, fn in ((1, iou_bev), (2, iou_3d))}
        ious[0] = np.zeros((p, g))  # 2D boxes are placeholders: 2D AP is not compared
        box2d = lambda h: np.c_[np.zeros(len(h)), np.zeros(len(h)), np.full(len(h), 10.0), h].reshape(-1, 4)  # noqa
        common = lambda k: dict(location=np.zeros((k, 3)), dimensions=np.ones((k, 3)), rotation_y=np.zeros(k))  # noqa
        gt_annos.append(dict(name=np.array([NAMES[v] for v in f["gl"]]), bbox=box2d(f["gh"]), alpha=np.zeros(g),
                             occluded=f["gocc"], truncated=f["gtr"], **common(g)))
        dt_annos.append(dict(name=np.array([NAMES[v] for v in f["pl"]]), bbox=box2d(f["ph"]), alpha=np.full(p, -10.0),
                             score=f["sc"], _iou=ious, **common(p)))
    return gt_annos, dt_annos


def simfuse_inputs(frames):
    return ([(f["pb"], f["sc"], f["pl"], f["ph"]) for f in frames],
            [(f["gb"], f["gl"], None, f["gh"], f["gocc"], f["gtr"]) for f in frames])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("eval_py", help="path of OpenPCDet's kitti_object_eval_python/eval.py")
    ap.add_argument("--seeds", type=int, default=20)
    args = ap.parse_args()
    up = load_upstream(args.eval_py)
    warnings.simplefilter("ignore")
    nb = {1: (4,), 2: (5,)}
    n = nontrivial = 0
    worst = 0.0
    for seed in range(args.seeds):
        frames = random_case(seed, 5 if seed % 3 else 40, image_fields=seed % 2 == 0)
        gt_annos, dt_annos = annos(frames)
        preds, gts = simfuse_inputs(frames)
        for di, d in enumerate(DIFFS):
            for cls in (1, 2):
                for metric, kind in ((1, "bev"), (2, "3d")):
                    for thr in (0.7, 0.5):
                        prec = up.eval_class(gt_annos, dt_annos, [cls - 1], [di], metric, np.full((1, 3, 1), thr))["precision"]
                        for r_pos, value in ((40, up.get_mAP_R40(prec)), (11, up.get_mAP(prec))):
                            o = float(value[0, 0, 0])
                            m = average_precision(preds, gts, classes=[cls], kinds=kind, iou_thresholds=[thr],
                                                  difficulty=d, neighbours=nb, recall_positions=r_pos).get(cls, kind, thr)
                            if math.isnan(m) and o == 0.0:
                                continue  # no counted GT: the tool prints 0, simfuse nan
                            n += 1
                            nontrivial += 0 < o < 100
                            worst = max(worst, abs(o - m))
    print(f"eval_class: {n} values ({nontrivial} strictly between 0 and 100), max |official - simfuse| = {worst:.3g}")
    n, worst = 0, 0.0
    for seed in range(100, 100 + max(1, args.seeds // 5)):
        frames = random_case(seed, 40, image_fields=True)
        text, _ = up.get_official_eval_result(*annos(frames), ["Car", "Pedestrian"])
        preds, gts = simfuse_inputs(frames)
        for cls, name, thrs in ((1, "Car", (0.7, 0.5)), (2, "Pedestrian", (0.5, 0.25))):
            for r_pos, tag in ((40, "_R40@"), (11, "@")):
                blocks = [b for b in text.split(name + " AP") if b.startswith(tag)]
                for i, thr in enumerate(thrs):
                    for kind in ("bev", "3d"):
                        line = next(ln for ln in blocks[i].splitlines() if ln.startswith(kind))
                        printed = [float(v) for v in re.findall(r"[-\d.]+", line.split(":")[1])]
                        for di, d in enumerate(DIFFS):
                            m = average_precision(preds, gts, classes=[cls], kinds=kind, iou_thresholds=[thr],
                                                  difficulty=d, neighbours=nb, recall_positions=r_pos).get(cls, kind, thr)
                            n += 1
                            worst = max(worst, abs(printed[di] - round(m, 4)))
    print(f"get_official_eval_result: {n} printed values, max |printed - simfuse rounded to 4 decimals| = {worst:.3g}")


if __name__ == "__main__":
    main()
