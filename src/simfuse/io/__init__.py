"""Readers and writers for the real on-disk formats simfuse meets (KITTI, OpenPCDet and
MMDetection3D gt databases, ST3D pseudo-label pickles, Pi3DET infos)."""

from .kitti import (KittiFrame, KittiLabels, KittiObjects, kitti_calibration, read_kitti_calibration, read_kitti_frame,
                    read_kitti_labels, read_kitti_objects, write_kitti_dataset)
from .mmdet3d import write_mmdet3d_gt_database
from .openpcdet import write_openpcdet_gt_database
from .kitti_eval import (KITTI_EVAL_CLASSES, KITTI_NEIGHBOURS, KittiAPInputs, kitti_ap_inputs, kitti_image_boxes,
                         read_openpcdet_kitti_infos, read_openpcdet_kitti_results)
from .gt_database import instances_from_scenes, iter_mmdet3d_gt_database, iter_openpcdet_gt_database, read_dbinfos
from .pi3det import (PI3DET_INFO_KEYS, iter_pi3det_instances, pi3det_calibration, read_pi3det_infos,
                     read_pi3det_points, write_pi3det_dataset)

__all__: list = [
    "write_kitti_dataset",
    "read_kitti_labels",
    "read_kitti_objects",
    "read_kitti_frame",
    "KittiFrame",
    "KittiObjects",
    "read_kitti_calibration",
    "KittiLabels",
    "kitti_calibration",
    "write_openpcdet_gt_database",
    "write_mmdet3d_gt_database",
    "read_dbinfos",
    "iter_openpcdet_gt_database",
    "iter_mmdet3d_gt_database",
    "instances_from_scenes",
    "KITTI_EVAL_CLASSES",
    "KITTI_NEIGHBOURS",
    "KittiAPInputs",
    "kitti_ap_inputs",
    "kitti_image_boxes",
    "read_openpcdet_kitti_infos",
    "read_openpcdet_kitti_results",
    "PI3DET_INFO_KEYS",
    "pi3det_calibration",
    "write_pi3det_dataset",
    "read_pi3det_infos",
    "read_pi3det_points",
    "iter_pi3det_instances",
]
