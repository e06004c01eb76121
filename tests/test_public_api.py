"""Pins the public API surface: names exported at top level and by each public module."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

import simfuse

TOP_LEVEL = {
    "__version__", "boxes", "gate", "io", "metrics", "sampling", "synthetic",
    "points_in_boxes", "points_in_boxes_mask", "iou_bev", "iou_3d", "farthest_point_sampling", "fixed_size_indices",
    "DescriptorConfig", "EncodedCrops", "encode", "encode_crops", "SourceInstance", "MemoryConfig", "IndexConfig",
    "ObjectMemory",
    "QueryResult", "MemoryFormatError", "PaperGate", "VerifiedGate",
    "SimulationConfig", "SimulatedObject", "simulate_target", "simulation_preset", "RepairConfig", "RepairedScan", "ScanEdit",
    "repair_scan", "apply_edit", "Frame", "RepairedLabels", "FramesRepair", "repair_frames",
    "repair_frames_distributed", "EditStore",
    "EditStoreError", "memory_fingerprint", "CMLRConfig", "cmlr_weights", "weighted_loss", "unit_weights",
}

MODULES = {
    "simfuse.boxes": {"box_corners", "points_in_boxes", "points_in_boxes_mask", "points_in_boxes_naive",
                      "points_in_boxes_mask_naive", "enlarge_boxes", "points_to_box_frame", "points_from_box_frame",
                      "iou_bev", "iou_3d", "iou_bev_naive", "iou_3d_naive", "boxes_to_bottom_center",
                      "boxes_from_bottom_center", "wrap_angle"},
    "simfuse.sampling": {"farthest_point_sampling", "farthest_point_sampling_packed", "fixed_size_indices",
                         "farthest_point_sampling_naive", "fixed_size_indices_naive"},
    "simfuse.descriptor": {"DescriptorConfig", "EncodedCrops", "encode", "encode_naive", "encode_crops",
                           "encode_crops_packed"},
    "simfuse.simulation": {"SimulationConfig", "SIMULATION_PRESETS", "simulation_preset", "SimulatedObject", "simulate_target", "viewpoint_angles",
                           "wrap_angle", "azimuth", "elevation", "Resample", "ScanRays", "scan_rays",
                           "resample_to_scan", "box_angular_extent", "pseudo_heading_turn", "replacement_dims"},
    "simfuse.repair": {"RepairConfig", "ScanEdit", "RepairedScan", "repair_scan", "apply_edit", "empty_edit",
                       "adapt_features", "ClearReplacement", "clear_regions", "clear_mask", "clear_mask_naive",
                       "Frame", "RepairedLabels", "FramesRepair", "repair_frames",
                       "repair_frames_distributed", "dist_info", "DistributedRepairError", "EditStore",
                       "EditStoreError", "memory_fingerprint", "ProvenanceWarning", "STAMP_ROWS", "ScanStamp",
                       "scan_stamp", "check_scan", "ScanMismatchError", "ScanCountWarning"},
    "simfuse.repair.frames": {"Frame", "RepairedLabels", "FramesRepair", "repair_frames"},
    "simfuse.metrics": {"MatchResult", "match_to_gt", "yaw_error", "box_point_consistency",
                        "box_point_consistency_naive", "Summary", "GroupStats", "RepairReport", "RepairAccumulator",
                        "repair_report", "ReliabilityTable", "reliability_table", "plot_reliability", "APResult",
                        "APGroundTruth", "APPredictions",
                        "average_precision", "average_precision_naive", "RecallBySupport", "recall_by_support"},
    "simfuse.simulation.view_filters": {"BeamPattern", "Visibility", "beam_pattern_mask", "beam_pattern_mask_naive",
                             "visibility_mask", "visibility_mask_naive"},
    "simfuse.cmlr": {"CMLRConfig", "cmlr_weights", "weighted_loss", "unit_weights", "DEFAULT_GAMMA",
                     "DEFAULT_OMEGA_MIN", "DEFAULT_BETA"},
    "simfuse.integrations.openpcdet": {
        "PS_KEYS", "GT_WEIGHTS_KEY", "StaleEditWarning", "StaleEditError", "PseudoLabelRepair",
        "check_pseudo_labels", "read_pseudo_labels", "write_pseudo_labels", "pseudo_labels_fingerprint",
        "store_path", "repair_pseudo_labels", "load_edit_store", "apply_edits", "mask_gt_weights",
        "append_gt_weights", "collate_gt_weights", "check_gt_weights_aligned", "remap_gt_index", "anchor_gt_index",
        "anchor_reg_weights", "roi_reg_weights", "centerhead_slot_weights", "centerhead_weight_mask",
        "centerhead_reg_loss", "centerhead_slot_weights_per_head", "ST3DSettings", "settings_from_cfg",
        "st3d_setup", "refresh_edit_store", "resume_edit_store", "ST3DResume", "st3d_resume", "start_log_line"},
    "simfuse.integrations.pi3det": {
        "pi3det_records", "check_memory_classes", "refresh_pi3det", "resume_pi3det", "share_rank0_records",
        "apply_pi3det_edits", "NoStoreWarning"},
    "simfuse.io.kitti": {"KittiLabels", "KittiObjects", "KittiFrame", "read_kitti_objects", "KITTI_IMAGE_SIZE",
                         "kitti_calibration", "write_kitti_dataset", "read_kitti_labels", "read_kitti_calibration",
                         "read_kitti_frame"},
    "simfuse.io.pi3det": {"PI3DET_INFO_KEYS", "pi3det_calibration", "write_pi3det_dataset", "read_pi3det_infos",
                          "read_pi3det_points", "iter_pi3det_instances"},
    "simfuse.repair.distributed": {"repair_frames_distributed", "dist_info", "DistributedRepairError",
                                   "collective_call", "CollectiveResult"},
    "simfuse.integrations.mmdet3d": {
        "iter_gt_database", "as_array", "frame_from_predictions", "labels_to_mmdet3d", "PseudoLabels",
        "Mmdet3dRefresh", "RefreshState", "repair_predictions", "store_path", "labels_path", "POINTER_NAME",
        "save_pseudo_labels", "load_pseudo_labels", "publish_refresh", "clear_refresh", "load_refresh",
        "find_refreshes", "SimFuseRefreshHook", "predict_with_model", "reset_dataloader_workers",
        "resolve_callable", "ApplySimFuseEdits", "GT_WEIGHTS_KEY", "REFRESH_ID_KEY", "positive_gt_weights",
        "anchor_bbox_weights", "anchor_avg_factor", "rcnn_bbox_weights", "LidarFileLoader",
        "dataset_lidar_path", "check_same_samples", "check_keeps_empty_samples"},
    "simfuse.memory": {"MemoryConfig", "IndexConfig", "SourceInstance", "QueryResult", "SearchResult", "SimilarityStudy",
                       "ObjectMemory", "MemoryFormatError", "GateCalibration", "similarity_study", "apply_gate",
                       "size_residual", "normalize_sizes", "normalize_instances"},
    "simfuse.memory.sizes": {"size_residual", "normalize_sizes", "normalize_sizes_naive", "normalize_instances"},
    "simfuse.memory.thresholds": {"SimilarityStudy", "similarity_study", "apply_gate"},
    "simfuse.gate": {"PaperGate", "VerifiedGate", "VerifiedMatch", "calibrate", "GateCalibration", "BUILTIN_THRESHOLDS",
                     "BUILTIN_LOGISTIC", "FOOTPRINTS", "default_footprint", "VerifyConfig", "VerifyTuning", "overflow_share",
                     "OVERFLOW_BAND"},
    "simfuse.memory.examples": {"TinyMemory", "tiny_memory"},
    "simfuse.repair.edit_store": {"EditStore", "EditStoreError", "ProvenanceWarning", "memory_fingerprint",
                                  "FORMAT_VERSION"},
    "simfuse.synthetic": {"Scene", "SensorConfig", "PRESETS", "sensor_preset", "WorldConfig", "WORLD_PRESETS",
                          "world_preset", "CLUTTER_KINDS", "CAR_SIZE_STATS", "car_sizes", "generate_scene",
                          "generate_scenes", "generate_scene_from_boxes", "beam_directions", "elevation_stats",
                          "ElevationStats", "VISIBLE_MIN_POINTS", "TeacherConfig", "PseudoLabels", "emulate_teacher"},
}


def test_top_level_all_is_pinned():
    assert set(simfuse.__all__) == TOP_LEVEL
    for name in simfuse.__all__:
        assert hasattr(simfuse, name), name


@pytest.mark.parametrize("module", sorted(MODULES))
def test_module_all_is_pinned(module):
    mod = importlib.import_module(module)
    assert set(mod.__all__) == MODULES[module]
    for name in mod.__all__:
        assert hasattr(mod, name), f"{module}.{name}"


def test_importing_the_core_imports_no_framework_and_no_torch():
    code = ("import sys, simfuse, simfuse.io, simfuse.synthetic; "
            "bad = [m for m in ('torch', 'pcdet', 'mmdet3d', 'mmengine', 'matplotlib') if m in sys.modules]; "
            "print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_version_single_source():
    from simfuse._version import __version__

    assert simfuse.__version__ == __version__
    from importlib.metadata import version

    assert version("simfuse") == __version__


#: Module paths of the flat layout before issue 10 -> where they live now. Each old path still
#: imports (a thin re-export that warns), and gives the very same objects.
MOVED = {
    "simfuse.refresh": "simfuse.repair.frames",
    "simfuse.edit_store": "simfuse.repair.edit_store",
    "simfuse.distributed": "simfuse.repair.distributed",
    "simfuse.view_filters": "simfuse.simulation.view_filters",
    "simfuse.demo": "simfuse.cli.demo",
}


@pytest.mark.parametrize("old", sorted(MOVED))
def test_old_module_paths_still_import_the_same_objects(old):
    new = MOVED[old]
    code = ("import importlib, sys, warnings\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always')\n"
            f"    old = importlib.import_module({old!r})\n"
            f"new = importlib.import_module({new!r})\n"
            "assert set(old.__all__) == set(new.__all__), (old.__all__, new.__all__)\n"
            "assert all(getattr(old, n) is getattr(new, n) for n in new.__all__)\n"
            "msgs = [str(x.message) for x in w if issubclass(x.category, DeprecationWarning)]\n"
            f"assert any({new!r} in m and 'removed in 0.3' in m for m in msgs), msgs\n")
    # a fresh interpreter: the warning fires on first import only
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)


def test_cli_entry_point_and_main_module_resolve():
    from simfuse.cli import main

    assert callable(main)
    out = subprocess.run([sys.executable, "-m", "simfuse", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and simfuse.__version__ in out.stdout + out.stderr
