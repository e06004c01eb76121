"""The mmengine side of the mmdet3d adapter tests (test_mmdet3d_integration, test_mmdet3d_setup_checks):
target samples shaped as an mmdet3d pipeline delivers them and a tiny ``BaseModel``. mmdet3d is
not installed; mmengine is the real package (the test extra)."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

pytest.importorskip("mmengine", reason="the mmdet3d adapter needs mmengine (test extra)")

from mmengine.dataset import Compose  # noqa: E402
from mmengine.model import BaseModel  # noqa: E402
from mmengine.structures import BaseDataElement, InstanceData  # noqa: E402

import simfuse.integrations.mmdet3d as sm  # noqa: E402
from simfuse.repair import RepairConfig  # noqa: E402

from .helpers import MMDET3D_SAMPLES as SAMPLES  # noqa: E402

# the paper gate: the world's memory sets its delta thresholds and is not calibrated (D-11.18)
PAPER = RepairConfig.paper()


def _load_points_from(scans):
    """A ``load_points(sample_idx)`` reading ``<scans>/<sample_idx>.npy`` (what LoadPointsFromFile gives)."""
    def load_points(sample_idx):                                      # LoadPointsFromFile
        return np.load(os.path.join(scans, f"{sample_idx}.npy"))
    return load_points


class TargetDataset(torch.utils.data.Dataset):
    """Target samples as an mmdet3d Det3DDataset + Pack3DDetInputs would deliver them."""

    metainfo = {"classes": ("Car",)}

    def __init__(self, scans, teacher, pipeline=None):
        self.scans, self.teacher = str(scans), teacher
        self.pipeline = Compose(pipeline) if pipeline else None

    def __len__(self):
        return len(SAMPLES)

    def __getitem__(self, i):
        sid = SAMPLES[i]
        b, s, lab = self.teacher[sid]
        results = {"sample_idx": sid, "points": np.load(os.path.join(self.scans, f"{sid}.npy")),
                   "gt_bboxes_3d": b.copy(), "gt_labels_3d": lab.copy()}       # epoch-0 (offline) labels
        if self.pipeline is not None:
            results = self.pipeline(results)
        ds = BaseDataElement(metainfo={"sample_idx": sid, "pid": os.getpid(),
                                       "refresh": results.get(sm.REFRESH_ID_KEY)})
        ds.gt_instances_3d = InstanceData(bboxes_3d=torch.as_tensor(results["gt_bboxes_3d"]),
                                          labels_3d=torch.as_tensor(results["gt_labels_3d"]),
                                          weights_3d=torch.as_tensor(results.get(sm.GT_WEIGHTS_KEY,
                                                                                 np.ones(b.shape[0], np.float32))))
        ds.teacher = InstanceData(bboxes_3d=torch.as_tensor(b), scores_3d=torch.as_tensor(s),
                                  labels_3d=torch.as_tensor(lab))
        return {"inputs": torch.as_tensor(results["points"]), "data_samples": ds}


class TinyDetector(BaseModel):
    """A few parameters; 'loss' records what the pipeline delivered, 'predict' emits the teacher."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(4))
        self.records = []

    def forward(self, inputs, data_samples=None, mode="tensor"):
        if mode == "loss":
            loss = 0
            for pts, ds in zip(inputs, data_samples):
                self.records.append({**ds.metainfo, "points": pts.numpy().copy(),
                                     "boxes": ds.gt_instances_3d.bboxes_3d.numpy().copy(),
                                     "labels": ds.gt_instances_3d.labels_3d.numpy().copy(),
                                     "weights": ds.gt_instances_3d.weights_3d.numpy().copy()})
                loss = loss + ((pts.mean(0) * self.w).sum() * ds.gt_instances_3d.weights_3d.sum()) ** 2
            return {"loss": loss}
        if mode == "predict":
            return [BaseDataElement(metainfo={"sample_idx": ds.metainfo["sample_idx"]},
                                    pred_instances_3d=InstanceData(bboxes_3d=ds.teacher.bboxes_3d,
                                                                   scores_3d=ds.teacher.scores_3d,
                                                                   labels_3d=ds.teacher.labels_3d))
                    for ds in data_samples]
        return self.w
