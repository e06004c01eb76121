"""simfuse's KITTI writer against MMDetection3D 1.4.0's own KITTI converter (issue 12, item 5):
the converter accepts the output, reads back the same boxes, and the differences the docs state
(velodyne_reduced, and a gt database cut from it) are the real ones."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from mmdet3d.registry import DATASETS
from mmdet3d.utils import register_all_modules

from simfuse.boxes import boxes_to_bottom_center
from simfuse.io import write_mmdet3d_gt_database
from simfuse.io.kitti import KITTI_IMAGE_SIZE, kitti_calibration

register_all_modules(init_default_scope=True)


def _dataset(root, split):
    return DATASETS.build(dict(type="KittiDataset", data_root=str(root) + "/", ann_file=f"kitti_infos_{split}.pkl",
                               data_prefix=dict(pts="training/velodyne_reduced"), pipeline=[],
                               metainfo=dict(classes=["Car"]), modality=dict(use_lidar=True, use_camera=False),
                               box_type_3d="LiDAR", test_mode=False, filter_empty_gt=False))


def _in_camera_view(points):
    """Points in front of the camera and inside the placeholder image (the converter's crop)."""
    calib = kitti_calibration()
    hom = np.c_[points[:, :3].astype(np.float64), np.ones(len(points))]
    cam = (calib["R0_rect"] @ (calib["Tr_velo_to_cam"] @ hom.T)).T
    uvw = np.c_[cam, np.ones(len(cam))] @ calib["P2"].T
    u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    w, h = KITTI_IMAGE_SIZE
    return (cam[:, 2] > 0.01) & (u >= 0) & (u < w) & (v >= 0) & (v < h)


def test_converter_reads_back_the_written_boxes_and_splits(kitti_source):
    root, scenes = kitti_source
    train, val = _dataset(root, "train"), _dataset(root, "val")
    assert len(train) == len(scenes) - 1 and len(val) == 1
    assert len(pickle.load(open(root / "kitti_infos_test.pkl", "rb"))["data_list"]) == 1
    for ds, offset in ((train, 0), (val, len(scenes) - 1)):
        for i in range(len(ds)):
            info = ds.get_data_info(i)
            frame = int(Path(info["lidar_points"]["lidar_path"]).stem)   # sample_idx is the position i
            assert info["sample_idx"] == i and frame == i + offset
            scene = scenes[frame]
            got = info["ann_info"]["gt_bboxes_3d"].tensor.numpy().astype(np.float64)
            want = boxes_to_bottom_center(scene.boxes)
            assert got.shape == want.shape and len(want) > 0
            d = got - want
            d[:, 6] = (d[:, 6] + np.pi) % (2 * np.pi) - np.pi   # yaw up to a full turn
            assert np.abs(d).max() < 1e-4


def test_velodyne_reduced_is_the_camera_view_of_the_scan(kitti_source):
    root, scenes = kitti_source
    for i, scene in enumerate(scenes):
        reduced = np.fromfile(root / "training" / "velodyne_reduced" / f"{i:06d}.bin", np.float32).reshape(-1, 4)
        full = np.fromfile(root / "training" / "velodyne" / f"{i:06d}.bin", np.float32).reshape(-1, 4)
        want = full[_in_camera_view(full)]
        assert 0 < len(reduced) < len(full)
        # the same points up to the frustum's boundary (the converter tests corners with its own epsilon)
        assert abs(len(reduced) - len(want)) <= max(3, len(want) // 1000)
        assert np.isin(reduced.view("V16"), full.view("V16")).all()


def test_gt_database_is_cut_from_velodyne_reduced(kitti_source, tmp_path):
    """mmdet3d's gt database holds every box; its points are those of velodyne_reduced. simfuse's
    writer cuts the full scan: equal for boxes wholly in the camera view, more points otherwise."""
    root, scenes = kitti_source
    mm = pickle.load(open(root / "kitti_dbinfos_train.pkl", "rb"))["Car"]
    ours = pickle.load(open(write_mmdet3d_gt_database(scenes[:-1], tmp_path), "rb"))["Car"]
    key = {(r["image_idx"], r["gt_idx"]): r for r in ours}
    assert {(r["image_idx"], r["gt_idx"]) for r in mm} == set(key)   # the training split's boxes, all of them
    same = fewer = 0
    for r in mm:
        o = key[(r["image_idx"], r["gt_idx"])]
        np.testing.assert_allclose(r["box3d_lidar"], o["box3d_lidar"], atol=1e-4)
        assert r["num_points_in_gt"] <= o["num_points_in_gt"] + 2
        corners_in_view = _in_camera_view(_corners(o["box3d_lidar"]))
        if corners_in_view.all():
            assert abs(r["num_points_in_gt"] - o["num_points_in_gt"]) <= 2   # boundary ties of the two in-box tests
            same += 1
        elif r["num_points_in_gt"] < o["num_points_in_gt"]:
            fewer += 1
    assert same > 0 and fewer > 0


def _corners(bottom_box):
    x, y, z, dx, dy, dz, yaw = np.asarray(bottom_box[:7], np.float64)
    sx, sy, sz = np.meshgrid([-0.5, 0.5], [-0.5, 0.5], [0.0, 1.0], indexing="ij")
    local = np.c_[sx.ravel() * dx, sy.ravel() * dy, sz.ravel() * dz]
    c, s = np.cos(yaw), np.sin(yaw)
    return np.c_[c * local[:, 0] - s * local[:, 1] + x, s * local[:, 0] + c * local[:, 1] + y, local[:, 2] + z]
