#!/usr/bin/env python
"""Run examples/openpcdet/st3d.patch on a real ST3D checkout and check what it promises.

    python examples/openpcdet/verify_st3d.py PATH_TO_ST3D_CHECKOUT [--openpcdet PATH_TO_OPENPCDET_CHECKOUT]

What it does (nothing in the given checkouts is modified):

1. copies the ST3D checkout (CVMI-Lab/ST3D 8100ff44) twice into a temporary folder, applies
   ``st3d.patch`` to one with ``git apply`` (the other stays upstream) and writes the
   ``pcdet/version.py`` that ST3D's ``setup.py`` would write;
2. replaces **only** the compiled extension modules (``iou3d_nms_cuda``, ``roiaware_pool3d_cuda``,
   ``pointnet2_*_cuda``, ``roipoint_pool3d_cuda``, and ``spconv`` — of which only its voxel
   generator is used) by the CPU stand-ins of ``st3d_cuda_stubs.py``; on a machine without a GPU
   the checkout's ``.cuda()`` / ``torch.cuda.FloatTensor`` calls make CPU tensors. Everything
   else is the checkout's own code;
3. builds an Object Memory from the source gt database (``--data``: default the six real KITTI
   frames with OpenPCDet's own infos and gt database in ``shared/data/openpcdet_kitti_mini``) and
   writes an ST3D self-training config with ``SELF_TRAIN.SIMFUSE``;
4. refreshes twice with ST3D's own ``save_pseudo_label_epoch`` (epoch 0, then epoch 4 with the
   memory ensemble) — the teacher is a stand-in that returns jittered ground-truth boxes with
   seeded scores, so the pseudo labels sit on real objects — and checks the saved store;
5. resumes (``check_already_exsit_pseudo_label`` + the patch's ``simfuse_resume``), iterates
   ``KittiDataset.__getitem__`` through a 2-worker ``DataLoader`` (``build_dataloader``,
   ``collate_batch``) with gt sampling, world sampling and the other augmentors on, and checks the
   weights against the documented formula on an un-augmented pass;
6. computes the real PointPillar anchor-head loss and the real ``RoIHeadTemplate`` losses
   (``proposal_layer``, ``ProposalTargetLayer``, ``get_loss``; the RoI features are seeded random
   tensors because RoI pooling is a compiled kernel) in a subprocess per checkout, for a sequence
   target batch with unit weights → target batch with CMLR weights → source batch; and checks
   that unit weights give upstream's losses bit for bit, that the CMLR losses equal
   ``sum w L / max(1, sum w)`` computed here from the per-anchor / per-RoI losses, and that the
   source batch after the weighted target batch gives upstream's (unweighted) losses;
7. with ``--openpcdet``, the same three checks for ``CenterHead`` of OpenPCDet 8cacccec with
   ``openpcdet_centerhead.patch``.

Exit status 0 when every check passed. Needs: torch, numpy, numba, easydict, pyyaml, scikit-image
(ST3D's own imports) and simfuse.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
PATCHES = {"st3d": HERE / "st3d.patch", "openpcdet": HERE / "openpcdet_centerhead.patch"}
DEFAULT_DATA = Path(os.environ.get("SIMFUSE_SHARED", HERE.parents[1].parent / "shared")) / "data" / "openpcdet_kitti_mini"
CMLR = {"GAMMA": 1.0, "OMEGA_MIN": 0.1, "BETA": 0.5}

RESULTS = []


def check(name: str, ok: bool, detail: str = "") -> None:
    RESULTS.append((name, bool(ok), detail))
    print(f"[{'PASS' if ok else 'FAIL'}] {name}" + (f": {detail}" if detail else ""), flush=True)


# ------------------------------------------------------------------------------ checkout set-up
def prepare_checkout(src: Path, dst: Path, patch: Path = None) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(".git", "output", "__pycache__", "*.so"))
    if patch is not None:
        env = dict(os.environ, GIT_CEILING_DIRECTORIES=str(dst.parent))
        for args in (["--check"], []):
            r = subprocess.run(["git", "apply", *args, str(patch)], cwd=dst, env=env, capture_output=True, text=True)
            if r.returncode:
                raise SystemExit(f"git apply {' '.join(args)} {patch.name} failed in a copy of {src}:\n{r.stderr}")
    (dst / "pcdet" / "version.py").write_text('__version__ = "0.0.0+verify_st3d"\n')
    return dst


def import_checkout(checkout: Path):
    """Stubs first, then the checkout's pcdet (cwd = tools/, as ST3D's scripts run)."""
    sys.path.insert(0, str(HERE))
    import st3d_cuda_stubs

    st3d_cuda_stubs.install()
    st3d_cuda_stubs.cpu_device_shim()
    sys.path.insert(0, str(checkout))
    os.chdir(checkout / "tools")
    import pcdet

    if Path(pcdet.__file__).resolve().parent != (checkout / "pcdet").resolve():
        raise SystemExit(f"imported pcdet from {pcdet.__file__}, not from {checkout}")
    return pcdet


# ------------------------------------------------------------------------------ config
def write_config(work: Path, data: Path, memory: Path) -> Path:
    processor = textwrap.dedent("""\
        - NAME: mask_points_and_boxes_outside_range
          REMOVE_OUTSIDE_BOXES: True
        - NAME: mask_boxes_outside_length
          LENGTH_RANGE: [0.5, 8.0]
        - NAME: shuffle_points
          SHUFFLE_ENABLED: {'train': True, 'test': False}
        - NAME: transform_points_to_voxels
          VOXEL_SIZE: [0.32, 0.32, 4]
          MAX_POINTS_PER_VOXEL: 32
          MAX_NUMBER_OF_VOXELS: {'train': 16000, 'test': 40000}""")
    ind = lambda s, n: textwrap.indent(s, " " * n)  # noqa: E731
    yaml = f"""\
CLASS_NAMES: ['Car']

DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/kitti_dataset.yaml
    DATA_PATH: '{data}'
    POINT_CLOUD_RANGE: [0, -40.96, -1.4, 71.68, 40.96, 2.6]
    SHIFT_COOR: [0.0, 0.0, 1.6]
    POINT_FEATURE_ENCODING: {{encoding_type: absolute_coordinates_encoding, used_feature_list: ['x', 'y', 'z'],
        src_feature_list: ['x', 'y', 'z', 'intensity']}}
    DATA_PROCESSOR:
{ind(processor, 8)}
    DATA_AUGMENTOR:
        DISABLE_AUG_LIST: ['placeholder']
        AUG_CONFIG_LIST:
            - NAME: random_world_flip
              ALONG_AXIS_LIST: ['x']

DATA_CONFIG_TAR:
    _BASE_CONFIG_: cfgs/dataset_configs/da_kitti_dataset.yaml
    DATA_PATH: '{data}'
    TARGET: True
    FOV_POINTS_ONLY: True
    USE_PSEUDO_LABEL: True
    CLASS_NAMES: ['Car']
    SHIFT_COOR: [0.0, 0.0, 1.6]
    POINT_CLOUD_RANGE: [0, -40.96, -1.4, 71.68, 40.96, 2.6]
    DATA_PROCESSOR:
{ind(processor, 8)}
    DATA_AUGMENTOR:
        DISABLE_AUG_LIST: ['placeholder']
        AUG_CONFIG_LIST:
            - NAME: gt_sampling
              USE_ROAD_PLANE: False
              DB_INFO_PATH: [kitti_dbinfos_train.pkl]
              PREPARE: {{filter_by_min_points: ['Car:5']}}
              SAMPLE_GROUPS: ['Car:6']
              NUM_POINT_FEATURES: 4
              DATABASE_WITH_FAKELIDAR: False
              REMOVE_EXTRA_WIDTH: [0.0, 0.0, 0.0]
              LIMIT_WHOLE_SCENE: False
            - NAME: random_object_scaling
              SCALE_UNIFORM_NOISE: [0.95, 1.05]
            - NAME: random_world_sampling
              WORLD_SAMPLE_RATIO: [0.02, 0.1]
              PROB: 0.5
            - NAME: random_world_flip
              ALONG_AXIS_LIST: ['x', 'y']
            - NAME: random_world_rotation
              WORLD_ROT_ANGLE: [-0.78539816, 0.78539816]
            - NAME: random_world_scaling
              WORLD_SCALE_RANGE: [0.95, 1.05]

MODEL:
    NAME: PointPillar
    VFE: {{NAME: PillarVFE, WITH_DISTANCE: False, USE_ABSLOTE_XYZ: True, USE_NORM: True, NUM_FILTERS: [16]}}
    MAP_TO_BEV: {{NAME: PointPillarScatter, NUM_BEV_FEATURES: 16}}
    BACKBONE_2D:
        NAME: BaseBEVBackbone
        LAYER_NUMS: [1, 1]
        LAYER_STRIDES: [2, 2]
        NUM_FILTERS: [16, 32]
        UPSAMPLE_STRIDES: [1, 2]
        NUM_UPSAMPLE_FILTERS: [16, 16]
    DENSE_HEAD:
        NAME: AnchorHeadSingle
        CLASS_AGNOSTIC: False
        USE_DIRECTION_CLASSIFIER: True
        DIR_OFFSET: 0.78539
        DIR_LIMIT_OFFSET: 0.0
        NUM_DIR_BINS: 2
        ANCHOR_GENERATOR_CONFIG: [{{'class_name': 'Car', 'anchor_sizes': [[3.9, 1.6, 1.56]],
            'anchor_rotations': [0, 1.57], 'anchor_bottom_heights': [-0.18], 'align_center': False,
            'feature_map_stride': 2, 'matched_threshold': 0.6, 'unmatched_threshold': 0.45}}]
        TARGET_ASSIGNER_CONFIG: {{NAME: AxisAlignedTargetAssigner, POS_FRACTION: -1.0, SAMPLE_SIZE: 512,
            NORM_BY_NUM_EXAMPLES: False, MATCH_HEIGHT: False, BOX_CODER: ResidualCoder}}
        LOSS_CONFIG:
            LOSS_WEIGHTS: {{'cls_weight': 1.0, 'loc_weight': 2.0, 'dir_weight': 0.2,
                'code_weights': [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]}}
    POST_PROCESSING:
        RECALL_THRESH_LIST: [0.3, 0.5, 0.7]
        SCORE_THRESH: 0.1
        OUTPUT_RAW_SCORE: False
        EVAL_METRIC: kitti
        NMS_CONFIG: {{MULTI_CLASSES_NMS: False, NMS_TYPE: nms_gpu, NMS_THRESH: 0.01, NMS_PRE_MAXSIZE: 4096,
            NMS_POST_MAXSIZE: 500}}

ROI_HEAD_FOR_VERIFY:
    _BASE_CONFIG_: cfgs/kitti_models/pv_rcnn.yaml

OPTIMIZATION: {{BATCH_SIZE_PER_GPU: 2, NUM_EPOCHS: 8, OPTIMIZER: adam_onecycle, LR: 0.003, WEIGHT_DECAY: 0.01,
    MOMENTUM: 0.9, MOMS: [0.95, 0.85], PCT_START: 0.4, DIV_FACTOR: 10, DECAY_STEP_LIST: [35, 45], LR_DECAY: 0.1,
    LR_CLIP: 0.0000001, LR_WARMUP: False, WARMUP_EPOCH: 1, GRAD_NORM_CLIP: 10}}

SELF_TRAIN:
    SCORE_THRESH: [0.5]
    NEG_THRESH: [0.2]
    UPDATE_PSEUDO_LABEL: [0]
    UPDATE_PSEUDO_LABEL_INTERVAL: 4
    SRC: {{USE_DATA: True, USE_GRAD: True, LOSS_WEIGHT: 1.0}}
    TAR: {{USE_DATA: True, LOSS_WEIGHT: 1.0}}
    MEMORY_ENSEMBLE:
        ENABLED: True
        NAME: consistency_ensemble
        IOU_THRESH: 0.1
        NMS_THRESH: 0.55
        MEMORY_VOTING: {{ENABLED: True, IGNORE_THRESH: 2, RM_THRESH: 3}}
    SIMFUSE:
        ENABLED: True
        MEMORY: '{memory}'
        MEMORY_QUERY: {{DELTA_1: -1.0, DELTA_N: -1.0}}
        CMLR: {{GAMMA: {CMLR['GAMMA']}, OMEGA_MIN: {CMLR['OMEGA_MIN']}, BETA: {CMLR['BETA']}}}
        ON_MISMATCH: raise
        PROGRESS: False
"""
    path = work / "st3d_simfuse_verify.yaml"
    path.write_text(yaml)
    return path


def build_memory(data: Path, out: Path) -> int:
    import simfuse
    from simfuse.io import iter_openpcdet_gt_database

    instances = list(iter_openpcdet_gt_database(data / "kitti_dbinfos_train.pkl", data, classes=["Car"]))
    mem = simfuse.ObjectMemory.build(instances, simfuse.MemoryConfig(index="exact"), progress=False)
    mem.save(out)
    return len(instances)


# ------------------------------------------------------------------------------ the teacher stand-in
def make_teacher():
    import torch

    class TeacherStandIn(torch.nn.Module):
        """Returns the frame's ground-truth boxes jittered (seeded by frame and refresh), with one
        low-score extra box per frame: predictions on real objects for ST3D's own refresh code."""

        def __init__(self):
            super().__init__()
            self.refresh = 0
            self.dummy = torch.nn.Parameter(torch.zeros(1))

        def forward(self, batch):
            out = []
            for b in range(int(batch["batch_size"])):
                gt = batch["gt_boxes"][b]
                gt = gt[gt[:, 3:6].abs().sum(1) > 0]
                fid = str(batch["frame_id"][b])
                rng = np.random.default_rng([int(fid), self.refresh])
                n = gt.shape[0]
                boxes = gt[:, :7].clone()
                boxes[:, :2] += torch.from_numpy(rng.normal(0, 0.15, (n, 2))).float()
                boxes[:, 3:6] *= torch.from_numpy(rng.uniform(1.0, 1.15, (n, 3))).float()
                extra = torch.tensor([[30.0, 5.0, 0.8, 3.9, 1.6, 1.5, 0.3]])
                if self.refresh == 0:   # a box only the first refresh sees: the ensemble keeps and counts it
                    extra = torch.cat([extra, torch.tensor([[40.0, -8.0, 0.8, 3.9, 1.6, 1.5, 1.2]])], 0)
                boxes = torch.cat([boxes, extra], 0)
                n_extra = len(extra)
                scores = torch.from_numpy(np.r_[rng.uniform(0.35, 0.95, n), [0.25, 0.7][:n_extra]]).float()
                out.append({"pred_boxes": boxes, "pred_scores": scores,
                            "pred_labels": torch.ones(len(boxes), dtype=torch.long)})
            return out, {}

    return TeacherStandIn()


# ------------------------------------------------------------------------------ part 1: data side
def run_data_side(checkout: Path, work: Path, cfg_path: Path, data: Path) -> dict:
    import torch

    import_checkout(checkout)
    import simfuse
    import simfuse.integrations.openpcdet as sf_pcdet
    from pcdet.config import cfg, cfg_from_yaml_file
    from pcdet.datasets import build_dataloader
    from pcdet.utils import self_training_utils as stu

    cfg_from_yaml_file(str(cfg_path), cfg)
    cfg.LOCAL_RANK = 0
    ps_dir = work / "output" / "ps_label"
    ps_dir.mkdir(parents=True)
    np.random.seed(0)
    torch.manual_seed(0)

    target_set, target_loader, _ = build_dataloader(cfg.DATA_CONFIG_TAR, cfg.DATA_CONFIG_TAR.CLASS_NAMES, 2, False,
                                                    workers=2, logger=None, training=True)
    stu.simfuse_setup(cfg.SELF_TRAIN.SIMFUSE)
    settings = stu.SIMFUSE["settings"]
    check("SELF_TRAIN.SIMFUSE read", settings is not None and settings.weights == simfuse.CMLRConfig(
        gamma=CMLR["GAMMA"], omega_min=CMLR["OMEGA_MIN"], beta=CMLR["BETA"]), str(settings))

    # -- two refreshes with ST3D's own code
    teacher = make_teacher()
    for epoch in (0, 4):
        teacher.refresh = epoch
        target_loader.dataset.eval()
        stu.save_pseudo_label_epoch(teacher, target_loader, 0, leave_pbar=False, ps_label_dir=ps_dir, cur_epoch=epoch)
        target_loader.dataset.train()
        store = stu.SIMFUSE["store"]
        n_boxes = sum(len(r["gt_boxes"]) for r in stu.PSEUDO_LABELS.values())
        n_ign = sum(int((r["gt_boxes"][:, 7] < 0).sum()) for r in stu.PSEUDO_LABELS.values())
        files = sorted(p.name for p in ps_dir.iterdir())
        ok = (store is not None and store.refresh_id == f"e{epoch}" and f"simfuse_e{epoch}.npz" in files
              and f"ps_label_e{epoch}.pkl" in files and set(store) == set(stu.PSEUDO_LABELS))
        check(f"refresh e{epoch} (save_pseudo_label_epoch{' + consistency_ensemble' if epoch else ''})", ok,
              f"{len(stu.PSEUDO_LABELS)} frames, {n_boxes} pseudo boxes ({n_ign} ignored), "
              f"{sum(e.n_objects for e in store.values())} repaired; files {files}")
    ensembled = any(r["memory_counter"].max() > 0 for r in stu.PSEUDO_LABELS.values() if len(r["memory_counter"]))
    check("memory ensemble ran at e4 (an unmatched old box counted)", ensembled)
    store_e4 = stu.SIMFUSE["store"]
    check("e4 store made from the ensembled records",
          store_e4.meta["pseudo_labels_fingerprint"] == sf_pcdet.pseudo_labels_fingerprint(stu.PSEUDO_LABELS))
    labels_e4 = copy.deepcopy(dict(stu.PSEUDO_LABELS))

    # -- resume: what train_model_st does at start-up
    stu.PSEUDO_LABELS.clear()
    stu.SIMFUSE["store"] = None
    ps_pkl = stu.check_already_exsit_pseudo_label(ps_dir, 5)
    stu.simfuse_resume(ps_pkl, ps_dir, target_loader.dataset)
    resumed = stu.SIMFUSE["store"]
    check("resume loads ps_label_e4.pkl and simfuse_e4.npz", str(ps_pkl).endswith("ps_label_e4.pkl")
          and resumed is not None and resumed.refresh_id == "e4" and resumed.meta == store_e4.meta
          and all(np.array_equal(a, b) for f in store_e4 for a, b in zip(store_e4[f], resumed[f])))

    # -- the formula on an un-augmented pass (every masking site but the augmentors')
    plain_cfg = copy.deepcopy(cfg.DATA_CONFIG_TAR)
    plain_cfg.DATA_AUGMENTOR.AUG_CONFIG_LIST = []
    plain_set, _, _ = build_dataloader(plain_cfg, plain_cfg.CLASS_NAMES, 1, False, workers=0, logger=None, training=True)
    worst, n_rows, n_sim, seen = 0.0, 0, 0, set()
    for i in range(len(plain_set)):
        d = plain_set[i]
        fid = d["frame_id"]
        if fid in seen:       # prepare_data resamples a random frame when no gt box is left
            continue
        seen.add(fid)
        rec = stu.PSEUDO_LABELS[fid]["gt_boxes"]
        edit = resumed[fid]
        for box, w in zip(d["gt_boxes"], d["gt_weights"]):
            sim = [k for k in range(edit.n_objects) if np.allclose(edit.boxes[k], box[:7], atol=1e-5)]
            if sim:
                want, n_sim = 1.0, n_sim + 1
            else:
                j = int(np.argmin(np.abs(rec[:, :7] - box[:7]).sum(1)))
                assert np.allclose(rec[j, :7], box[:7], atol=1e-5), (fid, box)
                s = float(rec[j, 8])
                want = 1 - CMLR["BETA"] + CMLR["BETA"] * max(s ** CMLR["GAMMA"], CMLR["OMEGA_MIN"])
            worst = max(worst, abs(float(w) - want))
            n_rows += 1
    check("gt_weights equal 1 - beta + beta * max(s**gamma, omega_min) (1 for repaired rows)",
          worst < 1e-6 and n_rows > 0, f"{n_rows} rows of {len(seen)} frames ({n_sim} repaired), "
                                       f"max |error| {worst:.2e}")

    # -- the training loader: 2 workers, every augmentor on
    batches, n = [], 0
    for epoch in range(2):
        for batch in target_loader:
            n += 1
            assert batch["gt_weights"].shape == batch["gt_boxes"].shape[:2]
            pad = np.abs(batch["gt_boxes"]).sum(-1) == 0
            assert np.all(batch["gt_weights"][pad] == 0)
            batches.append(batch)
    check("KittiDataset.__getitem__ -> 2-worker DataLoader -> collate_batch", n == 2 * len(target_loader),
          f"{n} batches, gt_weights (B, G) aligned with gt_boxes (B, G, 8) in every batch")
    source_set, source_loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, 2, False, workers=0,
                                                    logger=None, training=True)
    source_batch = next(iter(source_loader))
    check("source batches carry no gt_weights", "gt_weights" not in source_batch)
    target_batch = max(batches, key=lambda b: int((np.abs(b["gt_boxes"]).sum(-1) > 0).sum()))
    with open(work / "batches.pkl", "wb") as f:
        pickle.dump({"target": target_batch, "source": source_batch, "labels_e4": labels_e4}, f)
    return {"target_rows": int((np.abs(target_batch["gt_boxes"]).sum(-1) > 0).sum())}


# ------------------------------------------------------------------------------ part 2: losses
def loss_worker(checkout: Path, cfg_path: Path, work: Path, tag: str) -> None:
    """Runs in a subprocess per checkout: the losses of the sequence target(unit) -> target(CMLR)
    -> source, with the same seeds and the same initial weights."""
    import torch

    import_checkout(checkout)
    from pcdet.config import cfg, cfg_from_yaml_file
    from pcdet.datasets import build_dataloader
    from pcdet.models import build_network, load_data_to_gpu
    from pcdet.models.roi_heads.pvrcnn_head import PVRCNNHead

    cfg_from_yaml_file(str(cfg_path), cfg)
    cfg.LOCAL_RANK = 0
    with open(work / "batches.pkl", "rb") as f:
        saved = pickle.load(f)
    torch.manual_seed(0)
    source_set, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, 1, False, workers=0, logger=None,
                                        training=True)
    model = build_network(cfg.MODEL, num_class=1, dataset=source_set)
    model.dense_head.predict_boxes_when_training = True       # the RoI head needs the RPN boxes
    roi_cfg = cfg.ROI_HEAD_FOR_VERIFY.MODEL.ROI_HEAD   # PV-RCNN's, with fewer proposals (CPU NMS)
    roi_cfg.NMS_CONFIG.TRAIN.NMS_PRE_MAXSIZE, roi_cfg.NMS_CONFIG.TRAIN.NMS_POST_MAXSIZE = 1024, 256
    roi_head = PVRCNNHead(input_channels=32, model_cfg=roi_cfg, num_class=1)
    state = work / "init_state.pt"
    if not state.exists():
        torch.save({"model": model.state_dict(), "roi": roi_head.state_dict()}, state)
    init = torch.load(state)
    model.load_state_dict(init["model"])
    roi_head.load_state_dict(init["roi"])
    model.train()
    roi_head.train()

    target = saved["target"]
    valid = (np.abs(target["gt_boxes"]).sum(-1) > 0).astype(np.float32)
    unit = dict(target, gt_weights=valid)
    # the loader's weights are 1 on every repaired row; seeded weights in [0.2, 1] exercise the formula
    cmlr = dict(target, gt_weights=(valid * np.random.default_rng(5).uniform(0.2, 1.0, valid.shape)).astype(np.float32))
    sequence = [("target_unit", unit), ("target_cmlr", cmlr), ("source_after_target", saved["source"])]
    out = {}
    for name, batch in sequence:
        batch = copy.deepcopy(batch)
        if tag == "upstream":
            batch.pop("gt_weights", None)
        load_data_to_gpu(batch)
        ret, tb, _ = model(batch)
        res = {"loss": float(ret["loss"]), "tb": tb}
        head = model.dense_head
        # per-anchor, unnormalised losses from the head's own functions (for the formula check)
        fr = head.forward_ret_dict
        bsz = int(batch["batch_size"])
        pos = (fr["box_cls_labels"] > 0).float()
        anchors = head.anchors[0].view(1, -1, 7).repeat(bsz, 1, 1)
        box_preds = fr["box_preds"].view(bsz, -1, 7)
        p_sin, t_sin = head.add_sin_difference(box_preds, fr["box_reg_targets"])
        loc_a = head.reg_loss_func(p_sin, t_sin, weights=pos).sum(-1)
        dir_t = head.get_direction_target(anchors, fr["box_reg_targets"], dir_offset=head.model_cfg.DIR_OFFSET,
                                          num_bins=head.model_cfg.NUM_DIR_BINS)
        dir_a = head.dir_loss_func(fr["dir_cls_preds"].view(bsz, -1, 2), dir_t, weights=pos)
        gt_of_anchor = head.box_coder.decode_torch(fr["box_reg_targets"], anchors)
        res["anchor"] = {"pos": pos.numpy(), "loc": loc_a.detach().numpy(), "dir": dir_a.detach().numpy(),
                         "gt_box": gt_of_anchor.detach().numpy()}
        # RoI head: proposal_layer + ProposalTargetLayer + get_loss (the real code); RoI features seeded
        np.random.seed(1)
        torch.manual_seed(1)
        batch["batch_box_preds"] = batch["batch_box_preds"].detach()
        batch["batch_cls_preds"] = batch["batch_cls_preds"].detach()
        roi_head.proposal_layer(batch, nms_config=roi_cfg.NMS_CONFIG["TRAIN"])
        # an untrained RPN proposes no foreground: jittered gt boxes take the first RoI slots
        for b in range(bsz):
            gtb = batch["gt_boxes"][b][batch["gt_boxes"][b].abs().sum(-1) > 0]
            jit = gtb[:, :7] + 0.1 * torch.randn(gtb.shape[0], 7, generator=torch.Generator().manual_seed(b))
            batch["rois"][b, :len(gtb)] = jit
            batch["roi_labels"][b, :len(gtb)] = 1
            batch["roi_scores"][b, :len(gtb)] = 1.0
        targets = roi_head.assign_targets(batch)
        r = targets["rois"].shape[0] * targets["rois"].shape[1]
        g = torch.Generator().manual_seed(2)
        targets["rcnn_cls"] = torch.randn(r, 1, generator=g).requires_grad_()
        targets["rcnn_reg"] = (0.1 * torch.randn(r, 7, generator=g)).requires_grad_()
        roi_head.forward_ret_dict = targets
        loss_rcnn, tb_rcnn = roi_head.get_loss()
        res["rcnn_loss"], res["rcnn_tb"] = float(loss_rcnn), tb_rcnn
        # per-RoI losses: the upstream (unweighted) path with one foreground RoI at a time
        fg = targets["reg_valid_mask"].view(-1).nonzero().view(-1)
        per = []
        for k in fg.tolist():
            one = dict(targets)
            one.pop("gt_weights", None)
            m = torch.zeros_like(targets["reg_valid_mask"]).view(-1)
            m[k] = 1
            one["reg_valid_mask"] = m.view_as(targets["reg_valid_mask"])
            per.append(float(roi_head.get_box_reg_layer_loss(one)[0]))
        res["roi"] = {"fg": fg.numpy(), "per_roi_reg": np.array(per), "roi_per_image": targets["rois"].shape[1],
                      "gt_of_roi": targets["gt_of_rois_src"].view(-1, 8)[fg, :7].numpy()}
        res["gt_boxes"] = batch["gt_boxes"].numpy()
        res["gt_weights"] = batch["gt_weights"].numpy() if "gt_weights" in batch else None
        out[name] = res
    with open(work / f"losses_{tag}.pkl", "wb") as f:
        pickle.dump(out, f)


def row_of(boxes: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """The gt row each box equals (independent of the patch's index bookkeeping)."""
    d = np.abs(boxes[:, None, :7] - gt[None, :, :7]).max(-1)
    j = d.argmin(1)
    assert np.all(d[np.arange(len(j)), j] < 1e-3), "a regression target matches no gt row"
    return j


def compare_losses(work: Path) -> None:
    with open(work / "losses_patched.pkl", "rb") as f:
        pat = pickle.load(f)
    with open(work / "losses_upstream.pkl", "rb") as f:
        ups = pickle.load(f)
    for name in ("target_unit", "source_after_target"):
        a, b = pat[name], ups[name]
        same = a["tb"] == b["tb"] and a["loss"] == b["loss"]
        check(f"anchor head, {name.replace('_', ' ')}: equals upstream exactly", same,
              f"loss {a['loss']:.6f} vs {b['loss']:.6f}; rpn_loss_loc {a['tb']['rpn_loss_loc']:.6f} vs "
              f"{b['tb']['rpn_loss_loc']:.6f}")
        same = a["rcnn_tb"] == b["rcnn_tb"]
        check(f"RoI head, {name.replace('_', ' ')}: equals upstream exactly", same,
              f"rcnn_loss_reg {a['rcnn_tb']['rcnn_loss_reg']:.6f} vs {b['rcnn_tb']['rcnn_loss_reg']:.6f}"
              + (f", rcnn_loss_corner {a['rcnn_tb'].get('rcnn_loss_corner', 0):.6f} vs "
                 f"{b['rcnn_tb'].get('rcnn_loss_corner', 0):.6f}"))
    # CMLR: sum w L / max(1, sum w) from the per-anchor / per-RoI losses
    c, u = pat["target_cmlr"], ups["target_cmlr"]
    w_gt, gt = c["gt_weights"], c["gt_boxes"]
    an = c["anchor"]
    loc = dirl = 0.0
    bsz = gt.shape[0]
    for b in range(bsz):
        pos = an["pos"][b] > 0
        rows = row_of(an["gt_box"][b][pos], gt[b])
        w = w_gt[b][rows]
        norm = max(1.0, float(w.sum()))
        loc += float((w * an["loc"][b][pos]).sum()) / norm
        dirl += float((w * an["dir"][b][pos]).sum()) / norm
    loc, dirl = loc / bsz * 2.0, dirl / bsz * 0.2                 # loc_weight, dir_weight of the config
    got_loc, got_dir = c["tb"]["rpn_loss_loc"], c["tb"]["rpn_loss_dir"]
    check("anchor head, CMLR weights: rpn_loss_loc / rpn_loss_dir equal the formula",
          abs(got_loc - loc) <= 1e-5 * max(1, abs(loc)) and abs(got_dir - dirl) <= 1e-5 * max(1, abs(dirl)),
          f"loc {got_loc:.6f} vs formula {loc:.6f} (upstream {u['tb']['rpn_loss_loc']:.6f}); "
          f"dir {got_dir:.6f} vs {dirl:.6f}")
    ro = c["roi"]
    per_image = ro["roi_per_image"]   # the sampled RoIs are (B, ROI_PER_IMAGE), flattened in order
    rows = np.array([row_of(ro["gt_of_roi"][i:i + 1], gt[k // per_image])[0] for i, k in enumerate(ro["fg"])])
    w = np.array([w_gt[k // per_image][r] for k, r in zip(ro["fg"], rows)])
    want = float((w * ro["per_roi_reg"]).sum()) / max(1.0, float(w.sum()))
    got = c["rcnn_tb"]["rcnn_loss_reg"] + c["rcnn_tb"].get("rcnn_loss_corner", 0.0)   # get_loss adds both
    check("RoI head, CMLR weights: rcnn_loss_reg (+ corner) equals the formula",
          abs(got - want) <= 1e-5 * max(1, abs(want)) and len(w) > 0,
          f"{got:.6f} vs formula {want:.6f} over {len(w)} foreground RoIs (upstream {u['rcnn_tb']['rcnn_loss_reg']:.6f})")
    check("target batch: CMLR changes the box loss (the weights are used)",
          c["tb"]["rpn_loss_loc"] != pat["target_unit"]["tb"]["rpn_loss_loc"],
          f"{pat['target_unit']['tb']['rpn_loss_loc']:.6f} (unit) -> {c['tb']['rpn_loss_loc']:.6f} (CMLR)")
    check("classification losses untouched by CMLR",
          c["tb"]["rpn_loss_cls"] == u["tb"]["rpn_loss_cls"] and c["rcnn_tb"]["rcnn_loss_cls"] == u["rcnn_tb"]["rcnn_loss_cls"])


# ------------------------------------------------------------------------------ part 3: CenterHead
def centerhead_worker(checkout: Path, work: Path, data: Path, tag: str) -> None:
    import torch

    import_checkout(checkout)
    # OpenPCDet's pcdet/models/__init__.py (and dense_heads/__init__.py) import every detector and
    # head — MPPNet pulls in pcdet.datasets with Argoverse 2 (av2), focal sparse conv torchvision.
    # Those two aggregating __init__ files are skipped; center_head.py and all it imports are real.
    import types

    for pkg in ("pcdet.models", "pcdet.models.dense_heads"):
        m = types.ModuleType(pkg)
        m.__path__ = [str(checkout / pkg.replace(".", "/"))]
        sys.modules[pkg] = m
    from easydict import EasyDict
    from pcdet.models.dense_heads.center_head import CenterHead

    class_names = ["Car", "Pedestrian", "Cyclist"]
    model_cfg = EasyDict({
        "CLASS_NAMES_EACH_HEAD": [["Car"], ["Pedestrian", "Cyclist"]], "SHARED_CONV_CHANNEL": 16,
        "USE_BIAS_BEFORE_NORM": True, "NUM_HM_CONV": 2,
        "SEPARATE_HEAD_CFG": {"HEAD_ORDER": ["center", "center_z", "dim", "rot"],
                              "HEAD_DICT": {"center": {"out_channels": 2, "num_conv": 2},
                                            "center_z": {"out_channels": 1, "num_conv": 2},
                                            "dim": {"out_channels": 3, "num_conv": 2},
                                            "rot": {"out_channels": 2, "num_conv": 2}}},
        "TARGET_ASSIGNER_CONFIG": {"FEATURE_MAP_STRIDE": 4, "NUM_MAX_OBJS": 500, "GAUSSIAN_OVERLAP": 0.1,
                                   "MIN_RADIUS": 2},
        "LOSS_CONFIG": {"LOSS_WEIGHTS": {"cls_weight": 1.0, "loc_weight": 2.0,
                                         "code_weights": [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]}},
        "POST_PROCESSING": {"SCORE_THRESH": 0.1, "POST_CENTER_LIMIT_RANGE": [0, -40, -3, 70.4, 40, 1],
                            "MAX_OBJ_PER_SAMPLE": 500, "NMS_CONFIG": {"NMS_TYPE": "nms_gpu", "NMS_THRESH": 0.01,
                                                                      "NMS_PRE_MAXSIZE": 4096, "NMS_POST_MAXSIZE": 500}},
    })
    pc_range = np.array([0, -40, -3, 70.4, 40, 1], np.float32)
    voxel = [0.1, 0.1, 0.15]
    grid = np.round((pc_range[3:] - pc_range[:3]) / voxel).astype(np.int64)
    torch.manual_seed(0)
    head = CenterHead(model_cfg, input_channels=16, num_class=3, class_names=class_names, grid_size=grid,
                      point_cloud_range=pc_range, voxel_size=voxel, predict_boxes_when_training=False)
    state = work / "centerhead_state.pt"
    if not state.exists():
        torch.save(head.state_dict(), state)
    head.load_state_dict(torch.load(state))
    head.train()
    with open(data / "kitti_infos_train.pkl", "rb") as f:
        infos = pickle.load(f)
    rows = []
    for info in infos:
        a = info["annos"]
        names = a["name"][:len(a["gt_boxes_lidar"])]           # DontCare rows come last, without boxes
        keep = np.array([n in class_names for n in names], bool)
        cls = np.array([class_names.index(n) + 1 for n in names[keep]], np.float32)
        rows.append(np.concatenate([a["gt_boxes_lidar"][keep], cls[:, None]], 1).astype(np.float32))
    bsz, g = len(rows), max(len(r) for r in rows)
    gt = np.zeros((bsz, g, 8), np.float32)
    w = np.zeros((bsz, g), np.float32)
    rng = np.random.default_rng(3)
    for b, r in enumerate(rows):
        gt[b, :len(r)] = r
        w[b, :len(r)] = rng.uniform(0.3, 1.0, len(r))
    fmap = torch.randn(bsz, 16, grid[1] // 4, grid[0] // 4, generator=torch.Generator().manual_seed(4))
    sequence = [("target_unit", (w > 0).astype(np.float32)), ("target_cmlr", w), ("source_after_target", None)]
    out = {}
    for name, weights in sequence:
        batch = {"spatial_features_2d": fmap.clone(), "gt_boxes": torch.from_numpy(gt.copy()), "batch_size": bsz}
        if weights is not None and tag == "patched":
            batch["gt_weights"] = torch.from_numpy(weights)
        head.forward(batch)
        loss, tb = head.get_loss()
        res = {"loss": float(loss.detach()), "tb": tb, "heads": []}
        from pcdet.utils import loss_utils
        td = head.forward_ret_dict["target_dicts"]
        for h, pred in enumerate(head.forward_ret_dict["pred_dicts"]):
            pred_boxes = torch.cat([pred[k] for k in model_cfg.SEPARATE_HEAD_CFG.HEAD_ORDER], dim=1)
            p = loss_utils._transpose_and_gather_feat(pred_boxes, td["inds"][h])
            res["heads"].append({"l1": (p - td["target_boxes"][h]).abs().detach().numpy(),
                                 "mask": td["masks"][h].numpy()})
        out[name] = res
    out["gt"], out["w"], out["class_names_each_head"] = gt, w, model_cfg.CLASS_NAMES_EACH_HEAD
    with open(work / f"centerhead_{tag}.pkl", "wb") as f:
        pickle.dump(out, f)


def compare_centerhead(work: Path) -> None:
    with open(work / "centerhead_patched.pkl", "rb") as f:
        pat = pickle.load(f)
    with open(work / "centerhead_upstream.pkl", "rb") as f:
        ups = pickle.load(f)
    for name in ("target_unit", "source_after_target"):
        check(f"CenterHead, {name.replace('_', ' ')}: equals upstream exactly", pat[name]["tb"] == ups[name]["tb"],
              f"loc_loss_head_0 {pat[name]['tb']['loc_loss_head_0']:.6f} vs {ups[name]['tb']['loc_loss_head_0']:.6f}, "
              f"loc_loss_head_1 {pat[name]['tb']['loc_loss_head_1']:.6f} vs {ups[name]['tb']['loc_loss_head_1']:.6f}")
    names = ["Car", "Pedestrian", "Cyclist"]
    gt, w = pat["gt"], pat["w"]
    c = pat["target_cmlr"]
    worst = 0.0
    for h, head_names in enumerate(pat["class_names_each_head"]):
        ids = [names.index(n) + 1 for n in head_names]
        l1, mask = c["heads"][h]["l1"], c["heads"][h]["mask"]
        sw = np.zeros(mask.shape, np.float64)
        for b in range(gt.shape[0]):
            mine = [j for j in range(gt.shape[1]) if int(gt[b, j, 7]) in ids]   # the head's gts, in order
            sw[b, :len(mine)] = w[b, mine]
        sw *= mask
        want = float(((sw[..., None] * l1).sum((0, 1)) / max(1.0, sw.sum())).sum()) * 2.0
        got = c["tb"][f"loc_loss_head_{h}"]
        worst = max(worst, abs(got - want) / max(1.0, abs(want)))
    check("CenterHead, CMLR weights: loc_loss per head equals the formula", worst < 1e-5, f"max rel. error {worst:.1e}")
    check("CenterHead, hm (classification) losses untouched by CMLR",
          all(c["tb"][f"hm_loss_head_{h}"] == ups["target_cmlr"]["tb"][f"hm_loss_head_{h}"] for h in range(2)))


# ------------------------------------------------------------------------------ main
def _sub(*args: str) -> None:
    r = subprocess.run([sys.executable, str(Path(__file__).resolve()), *args], capture_output=True, text=True)
    if r.returncode:
        sys.stderr.write(r.stdout[-4000:] + r.stderr[-8000:])
        raise SystemExit(f"worker {args[0]} {args[-1]} failed (exit {r.returncode})")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["--_worker"]:          # a subprocess of this script (one checkout per process)
        kind, *rest = argv[1:]
        if kind == "data":
            res = run_data_side(Path(rest[0]), Path(rest[1]), Path(rest[2]), Path(rest[3]))
            with open(Path(rest[1]) / "data_results.json", "w") as f:
                json.dump({"res": res, "checks": RESULTS}, f)
        elif kind == "losses":
            loss_worker(Path(rest[0]), Path(rest[1]), Path(rest[2]), rest[3])
        elif kind == "centerhead":
            centerhead_worker(Path(rest[0]), Path(rest[1]), Path(rest[2]), rest[3])
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("st3d", type=Path, help="an ST3D checkout (CVMI-Lab/ST3D 8100ff44)")
    ap.add_argument("--openpcdet", type=Path, default=None, help="an OpenPCDet checkout (8cacccec) for CenterHead")
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="KITTI-layout data with OpenPCDet infos + gt database")
    ap.add_argument("--workdir", type=Path, default=None, help="keep the copies and outputs here (default: a temp dir)")
    args = ap.parse_args(argv)

    for p in (args.st3d / "pcdet" / "utils" / "self_training_utils.py",):
        if not p.is_file():
            raise SystemExit(f"st3d: {args.st3d} is not an ST3D checkout (no {p.relative_to(args.st3d)})")
    if not (args.data / "kitti_dbinfos_train.pkl").is_file():
        raise SystemExit(f"--data: {args.data} holds no kitti_dbinfos_train.pkl (OpenPCDet KITTI layout expected)")
    work = Path(tempfile.mkdtemp(prefix="verify_st3d_")) if args.workdir is None else args.workdir
    work.mkdir(parents=True, exist_ok=True)
    try:
        patched = prepare_checkout(args.st3d.resolve(), work / "st3d_patched", PATCHES["st3d"])
        upstream = prepare_checkout(args.st3d.resolve(), work / "st3d_upstream")
        check("st3d.patch applies (git apply --check, git apply)", True, str(args.st3d))
        data = work / "kitti"
        shutil.copytree(args.data, data)
        n = build_memory(data, work / "memory")
        check("Object Memory from the source gt database", n > 0, f"{n} Car instances")
        cfg_path = write_config(work, data, work / "memory")
        _sub("--_worker", "data", str(patched), str(work), str(cfg_path), str(data))
        with open(work / "data_results.json") as f:
            for name, ok, detail in json.load(f)["checks"]:
                check(name, ok, detail)
        for tag, ck in (("upstream", upstream), ("patched", patched)):
            _sub("--_worker", "losses", str(ck), str(cfg_path), str(work), tag)
        compare_losses(work)
        if args.openpcdet is not None:
            op = prepare_checkout(args.openpcdet.resolve(), work / "openpcdet_patched", PATCHES["openpcdet"])
            opu = prepare_checkout(args.openpcdet.resolve(), work / "openpcdet_upstream")
            check("openpcdet_centerhead.patch applies", True, str(args.openpcdet))
            for tag, ck in (("upstream", opu), ("patched", op)):
                _sub("--_worker", "centerhead", str(ck), str(work), str(data), tag)
            compare_centerhead(work)
        else:
            print("[SKIP] CenterHead: no --openpcdet checkout given")
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)
    failed = [r for r in RESULTS if not r[1]]
    print(f"\nverify_st3d: {len(RESULTS) - len(failed)} passed, {len(failed)} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
