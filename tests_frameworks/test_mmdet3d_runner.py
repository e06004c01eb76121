"""The example config, trained by the real ``mmengine.Runner`` (mmdet3d 1.4.0 PointPillars, CPU)
for two short epochs on mmdet3d-converted target data: the refresh hook predicts with the model,
repairs and publishes at epochs 0 and 1, the persistent train workers pick each refresh up, and
every training sample carries its CMLR weights into the head."""

from __future__ import annotations

import json
import math

import numpy as np
import torch
from mmengine.hooks import Hook
from mmengine.registry import HOOKS
from mmengine.runner import Runner

import simfuse.integrations.mmdet3d as sm
from simfuse.cmlr import CMLRConfig

from .conftest import example_config


class RecordTrainBatches(Hook):
    """Keeps, per train iteration, the epoch, the samples' refresh ids, weights and the losses."""

    records: list = []

    def after_train_iter(self, runner, batch_idx, data_batch=None, outputs=None):
        for s in data_batch["data_samples"]:
            gi = s.gt_instances_3d
            RecordTrainBatches.records.append(dict(
                epoch=runner.epoch, sample_idx=s.metainfo["sample_idx"], refresh=s.metainfo["simfuse_refresh_id"],
                weights=gi.weights_3d.clone(), n_boxes=len(gi.bboxes_3d),
                losses={k: float(v) for k, v in outputs.items() if k.startswith("loss")}))


HOOKS.register_module(module=RecordTrainBatches, force=True)


def test_example_config_self_trains_with_the_real_runner(kitti_source, kitti_target, source_memory, tmp_path):
    simfuse_dir = tmp_path / "simfuse"
    cfg = example_config(tmp_path, source_root=kitti_source[0], target_root=kitti_target[0],
                         memory_dir=source_memory, simfuse_dir=simfuse_dir)
    # what a CPU smoke run changes; the pipeline, model, hook and dataset are the example's
    cfg.work_dir = str(tmp_path / "work")
    cfg.load_from = None                    # no source checkpoint here: a randomly initialised PointPillars
    cfg.model.test_cfg.score_thr = 0.0      # ... whose scores are ~0.01: keep its boxes so the repair has work
    cfg.train_dataloader.update(batch_size=2, num_workers=1, persistent_workers=True)
    cfg.train_cfg = dict(by_epoch=True, max_epochs=2, val_interval=100)
    cfg.param_scheduler = []
    cfg.val_cfg = cfg.val_dataloader = cfg.val_evaluator = None
    cfg.test_cfg = cfg.test_dataloader = cfg.test_evaluator = None
    cfg.default_hooks.logger.interval = 1
    cfg.default_hooks.checkpoint = None
    hook_cfg = cfg.custom_hooks[0]
    assert hook_cfg.type == "SimFuseRefreshHook"
    # refreshes at epochs 0 and 1; two forked repair workers inside the real runner (its torch threads,
    # persistent loader workers) must give a normal refresh, not a hang or a crash
    hook_cfg.update(refresh_interval=1, score_thr=0.0, processes=2)
    hook_cfg.dataloader.update(num_workers=0)
    cfg.custom_hooks.append(dict(type="RecordTrainBatches"))
    RecordTrainBatches.records = []

    runner = Runner.from_cfg(cfg)
    runner.train()

    hook = next(h for h in runner.hooks if isinstance(h, sm.SimFuseRefreshHook))
    assert hook.processes == 2 and hook.refreshed == [(0, "e0"), (1, "e1")]
    assert json.loads((simfuse_dir / sm.POINTER_NAME).read_text())["refresh_id"] == "e1"
    states = {e: sm.load_refresh(simfuse_dir, e) for e in (0, 1)}
    n_target = len(runner.train_dataloader.dataset)
    for st in states.values():
        assert len(st.labels) == n_target
        assert sum(len(lab.boxes_3d) for lab in st.labels.values()) > 0

    recs = RecordTrainBatches.records
    assert len(recs) == 2 * n_target
    cmlr = CMLRConfig()
    for r in recs:
        assert r["refresh"] == f"e{r['epoch']}"   # persistent workers restarted after each refresh
        assert len(r["weights"]) == r["n_boxes"] and r["weights"].dtype == torch.float32
        lab = states[r["epoch"]].labels[str(r["sample_idx"])]
        allowed = set(cmlr.weights(lab.scores_3d.astype(np.float64), simulated=lab.simulated).astype(np.float32).tolist())
        assert set(r["weights"].tolist()) <= allowed | {1.0}
        assert all(math.isfinite(v) for v in r["losses"].values()) and r["losses"]["loss_bbox"] >= 0
    assert any(float(r["weights"].min()) < 1.0 for r in recs if r["n_boxes"])  # CMLR weights reached the head
