"""Issue 23 (D-23.20): every wrong MMDetection3D set-up that used to train silently stops (or warns
once) with the cause and the fix, driven by the real ``mmengine.runner.Runner``; the right set-up
gets no warning. mmdet3d is not installed here (the real transforms and heads are checked in
``tests_frameworks/test_mmdet3d_checks.py``): samples are the plain dicts of
``tests/test_mmdet3d_integration.py``."""

from __future__ import annotations

import logging
import warnings

import numpy as np
import pytest
import torch

pytest.importorskip("mmengine", reason="the mmdet3d adapter needs mmengine (test extra)")

from mmengine.dataset import pseudo_collate  # noqa: E402
from mmengine.runner import Runner  # noqa: E402

import simfuse.integrations.mmdet3d as sm  # noqa: E402
from simfuse.integrations import mmdet3d_checks as checks  # noqa: E402

from .helpers_mmdet3d import PAPER, SAMPLES, TargetDataset, TinyDetector, _load_points_from  # noqa: E402


@pytest.fixture(scope="module")
def world(mmdet3d_world):
    return mmdet3d_world


class FakeAugment:
    """Stands in for mmdet3d's GlobalRotScaleTrans: marks the sample as augmented."""

    def __call__(self, results):
        results["pcd_rotation"] = np.eye(3)
        return results


class LoadPointsFromFile:
    """Stands in for mmdet3d's LoadPointsFromFile (only its attributes are read); passes through."""

    def __init__(self, load_dim=4, use_dim=4, norm_intensity=False):
        self.load_dim, self.use_dim = load_dim, list(range(use_dim)) if isinstance(use_dim, int) else use_dim
        self.shift_height = self.use_color = self.norm_elongation = False
        self.norm_intensity = norm_intensity

    def __call__(self, results):
        return results


class SimFuseFakeHead(torch.nn.Module):
    _simfuse_cmlr = True


class Pack3DDetInputs:
    def __call__(self, results):
        return results


class Pack3DDetInputsWithWeights(Pack3DDetInputs):
    pass


@pytest.fixture(scope="module")
def named(world, tmp_path_factory):
    """The world's memory with its class names recorded: ('Car',) and, for the mismatch, ('Pedestrian',)."""
    from simfuse.memory import ObjectMemory

    root = tmp_path_factory.mktemp("named")
    mem = ObjectMemory.load(world["memory_dir"])
    for name in ("Car", "Pedestrian"):
        mem.with_class_names([name]).save(root / name)
    return root


def _runner(world, tmp_path, *, pipeline=None, hook=None, train_cfg=None, model=None, teacher=None, name="r",
            memory_dir=None):
    out = tmp_path / "simfuse"
    teacher = teacher or world["teacher"]
    pipeline = [sm.ApplySimFuseEdits(str(out))] if pipeline is None else pipeline
    train = TargetDataset(world["scans"], teacher, pipeline)
    target = TargetDataset(world["scans"], teacher)
    loader = torch.utils.data.DataLoader(train, batch_size=2, shuffle=False, collate_fn=pseudo_collate)
    target_loader = torch.utils.data.DataLoader(target, batch_size=4, shuffle=False, collate_fn=pseudo_collate)
    kw = dict(type="SimFuseRefreshHook", memory_dir=str(memory_dir or world["memory_dir"]),
              load_points=_load_points_from(world["scans"]),
              out_dir=str(out), dataloader=target_loader, refresh_epochs=[0], score_thr=0.1, repair_config=PAPER)
    kw.update(hook or {})
    return Runner(model=model or TinyDetector(), work_dir=str(tmp_path / "work"), train_dataloader=loader,
                  train_cfg=train_cfg or dict(by_epoch=True, max_epochs=2),
                  optim_wrapper=dict(optimizer=dict(type="SGD", lr=0.01)), default_hooks=dict(checkpoint=None),
                  custom_hooks=[kw], log_level="INFO", experiment_name=f"{name}-{tmp_path.name}")


class _Lines(logging.Handler):
    def __init__(self):
        super().__init__()
        self.records = []

    def emit(self, record):
        self.records.append(record)


def _capture(runner):
    h = _Lines()
    runner.logger.addHandler(h)
    return h


def _simfuse_warnings(rec):
    return [str(w.message) for w in rec if "simfuse" in str(w.message).lower() or "SimFuse" in str(w.message)]


# ------------------------------------------------------------------------------ the right set-up
def test_right_setup_trains_without_a_warning_and_says_what_it_does(world, named, tmp_path):
    runner = _runner(world, tmp_path, memory_dir=named / "Car")
    caplog = _capture(runner)
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        runner.train()
    assert _simfuse_warnings(rec) == []
    hook = next(h for h in runner.hooks if isinstance(h, sm.SimFuseRefreshHook))
    assert hook.refreshed == [(0, "e0")]
    model = runner.model
    assert all(r["refresh"] == "e0" for r in model.records)
    log = "\n".join(r.getMessage() for r in caplog.records)
    assert f"simfuse: memory {named / 'Car'} (24 entries, classes ['Car'], not calibrated), gate paper" in log
    assert "refreshes at epochs [0]" in log
    assert "no refresh to resume" in log and "CMLR heads none" in log
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING and "simfuse" in r.getMessage()]


# ------------------------------------------------------------------------------ classes
def test_memory_of_another_class_is_refused(world, named, tmp_path):
    """Before: a Pedestrian memory repaired the Car dataset's pseudo boxes with pedestrian shapes."""
    runner = _runner(world, tmp_path, memory_dir=named / "Pedestrian")
    with pytest.raises(ValueError, match=r"SimFuseRefreshHook: the train dataset's metainfo\['classes'\]: the Object "
                                         r"Memory's classes \['Pedestrian'\] do not match the dataset's class names "
                                         r"\['Car'\]"):
        runner.train()
    assert runner.model.records == []


def test_memory_without_names_warns_once(world, tmp_path):
    runner = _runner(world, tmp_path, train_cfg=dict(by_epoch=True, max_epochs=1))
    with pytest.warns(UserWarning, match=r"SimFuseRefreshHook: the train dataset's metainfo\['classes'\]: the Object "
                                         r"Memory records no class names"):
        runner.train()


# ------------------------------------------------------------------------------ pipeline
def test_hook_without_the_transform_refuses_to_train(world, tmp_path):
    """Before: the pipeline without ApplySimFuseEdits trained 2 epochs on the target's own labels
    (refresh id None in every sample) while the hook refreshed into a directory nobody read."""
    runner = _runner(world, tmp_path, pipeline=[FakeAugment()])
    with pytest.raises(ValueError, match=r"no ApplySimFuseEdits, so SimFuseRefreshHook's refreshes are computed and "
                                         r"never applied .* right after LoadAnnotations3D"):
        runner.train()
    assert runner.model.records == []


def test_transform_reading_another_directory_refuses_to_train(world, tmp_path):
    """Before: with before_refresh='empty' every epoch trained on no target boxes."""
    runner = _runner(world, tmp_path, pipeline=[sm.ApplySimFuseEdits(str(tmp_path / "elsewhere"),
                                                                     before_refresh="empty")])
    with pytest.raises(ValueError, match=r"reads refresh_dir=.*elsewhere.*writes out_dir=.*simfuse.*same directory"):
        runner.train()


def test_transform_after_an_augmentation_is_refused(world, tmp_path):
    """Before: the refresh's boxes replaced the augmented ones and the edits landed on moved points."""
    out = tmp_path / "simfuse"
    runner = _runner(world, tmp_path, pipeline=[FakeAugment(), sm.ApplySimFuseEdits(str(out))])
    with pytest.raises(ValueError, match=r"\['FakeAugment'\] run before ApplySimFuseEdits"):
        runner.train()
    # the transform itself also refuses an augmented sample (a pipeline the hook cannot see)
    with pytest.raises(ValueError, match=r"already augmented \(\['pcd_rotation'\].*right after LoadAnnotations3D"):
        sm.ApplySimFuseEdits(out)(FakeAugment()({"sample_idx": 0, "points": np.zeros((3, 4), np.float32)}))


def test_load_points_dict_must_match_the_pipelines_loader():
    t = sm.ApplySimFuseEdits("r")
    ok = checks.check_train_pipeline([LoadPointsFromFile(4, 4), t], out_dir="r", load_points_args=dict(load_dim=4,
                                                                                                       use_dim=4))
    assert ok.apply_index == 1 and not ok.packs_weights
    with pytest.raises(ValueError, match=r"load_points=\{'load_dim': 4, 'use_dim': \[0, 1, 2\]\} reads the scans "
                                         r"differently from the train pipeline's LoadPointsFromFile \{'load_dim': 4, "
                                         r"'use_dim': \[0, 1, 2, 3\]\}"):
        checks.check_train_pipeline([LoadPointsFromFile(4, 4), t], out_dir="r",
                                    load_points_args=dict(load_dim=4, use_dim=3))
    with pytest.raises(ValueError, match=r"sets \['norm_intensity'\], which load_points=dict\(\.\.\.\) does not"):
        checks.check_train_pipeline([LoadPointsFromFile(4, 4, norm_intensity=True), t], out_dir="r",
                                    load_points_args=dict(load_dim=4, use_dim=4))
    # a callable load_points is the user's to get right: no comparison
    checks.check_train_pipeline([LoadPointsFromFile(5, 5), t], out_dir="r", load_points_args=None)
    with pytest.raises(ValueError, match="appears 2 times"):
        checks.check_train_pipeline([t, t], out_dir="r", load_points_args=None)


def test_target_loader_with_the_transform_is_refused(world, tmp_path):
    runner = _runner(world, tmp_path)
    hook = next(h for h in runner.hooks if isinstance(h, sm.SimFuseRefreshHook))
    hook.dataloader.dataset.pipeline = TargetDataset(world["scans"], world["teacher"],
                                                     [sm.ApplySimFuseEdits(str(tmp_path))]).pipeline
    with pytest.raises(ValueError, match="its dataloader's pipeline contains ApplySimFuseEdits"):
        runner.train()


# ------------------------------------------------------------------------------ schedule
def test_schedule_that_never_fires_is_refused(world, tmp_path):
    """Before: refresh_epochs=[5] with max_epochs=2 trained both epochs on no target boxes."""
    runner = _runner(world, tmp_path, pipeline=[sm.ApplySimFuseEdits(str(tmp_path / "simfuse"), before_refresh="empty")],
                     hook=dict(refresh_epochs=[5]))
    with pytest.warns(RuntimeWarning, match=r"refresh_epochs \[5\] are at or past max_epochs=2"), \
            pytest.raises(ValueError, match=r"no refresh epoch in \[0, 2\) .* add 0 to refresh_epochs"):
        runner.train()
    assert runner.model.records == []


def test_first_refresh_after_the_start_with_raise_policy_is_refused_early(world, tmp_path):
    runner = _runner(world, tmp_path, hook=dict(refresh_epochs=[1]))
    with pytest.raises(ValueError, match=r"first refresh is at epoch 1, training starts at 0 .* before_refresh='empty'"):
        runner.train()


def test_iteration_based_loop_with_a_refresh_interval_is_refused(world, tmp_path):
    """Before: IterBasedTrainLoop calls before_train_epoch once: one refresh, the interval never fired."""
    runner = _runner(world, tmp_path, hook=dict(refresh_interval=2), train_cfg=dict(by_epoch=False, max_iters=6))
    with pytest.raises(ValueError, match=r"iteration-based .* refresh_interval=2 would never fire"):
        runner.train()


# ------------------------------------------------------------------------------ thresholds, classes, arguments
def test_score_threshold_that_keeps_nothing_warns(world, tmp_path):
    """Before: score_thr=0.95 (teacher scores 0.05-0.9) published a refresh with no boxes, silently."""
    runner = _runner(world, tmp_path, hook=dict(score_thr=0.95), train_cfg=dict(by_epoch=True, max_epochs=1))
    caplog = _capture(runner)
    with pytest.warns(RuntimeWarning, match=r"score_thr=0.95 dropped all 12 predicted boxes \(highest score 0\.\d+\)"):
        runner.train()
    assert any("dropped all 12 predicted boxes" in r.getMessage() and r.levelno == logging.WARNING
               for r in caplog.records)


def test_per_class_thresholds_must_match_the_classes(world, tmp_path):
    """Before: three thresholds for a one-class dataset: two silently unused."""
    runner = _runner(world, tmp_path, hook=dict(score_thr=[0.1, 0.3, 0.3]))
    with pytest.raises(ValueError, match=r"score_thr: 3 per-class thresholds, the train dataset has 1 classes \['Car'\]"):
        runner.train()


def test_model_predicting_a_class_the_dataset_lacks_is_refused(world, tmp_path):
    """Before: label 1 of a one-class dataset was repaired against memory class 2 and trained."""
    teacher = dict(world["teacher"])
    b, s, lab = teacher[1]
    teacher[1] = (b, s, np.array([0, 1, 0]))
    runner = _runner(world, tmp_path, teacher=teacher)
    with pytest.raises(ValueError, match=r"predicts class 1 for sample 1, the train dataset has 1 classes \['Car'\]"):
        runner.train()


def test_arguments_are_checked_when_the_hook_is_built(world, tmp_path):
    lp = _load_points_from(world["scans"])
    mem = str(world["memory_dir"])
    with pytest.raises(ValueError, match=r"memory_config: unknown keys \['delta1'\]; expected some of"):
        sm.SimFuseRefreshHook(mem, lp, str(tmp_path), predict=lambda r: {}, memory_config=dict(delta1=0.5))
    with pytest.raises(ValueError, match=r"origin: expected shape \(3,\)"):
        sm.SimFuseRefreshHook(mem, lp, str(tmp_path), predict=lambda r: {}, origin=(0.0, 1.6))
    with pytest.raises(ValueError, match=r"score_thr: expected a value in \[0, 1\], got 60"):
        sm.SimFuseRefreshHook(mem, lp, str(tmp_path), predict=lambda r: {}, score_thr=60)
    with pytest.raises(TypeError, match="unexpected keyword argument 'refresh_intervals'"):
        sm.SimFuseRefreshHook(mem, lp, str(tmp_path), predict=lambda r: {}, refresh_intervals=2)
    with pytest.raises(TypeError, match="unexpected keyword argument 'gama'"):
        sm.ApplySimFuseEdits(str(tmp_path), gama=0.5)


# ------------------------------------------------------------------------------ CMLR wiring
def test_simfuse_head_with_the_stock_packer_is_refused_and_no_head_warns(world, tmp_path):
    out = str(tmp_path / "simfuse")
    model = TinyDetector()
    model.head = SimFuseFakeHead()
    runner = _runner(world, tmp_path, pipeline=[sm.ApplySimFuseEdits(out), Pack3DDetInputs()], model=model)
    with pytest.raises(ValueError, match=r"\['SimFuseFakeHead'\] weight the box loss .* packs with "
                                         r"\['Pack3DDetInputs'\], which drops gt_weights_3d"):
        runner.train()
    info = checks.check_train_pipeline([sm.ApplySimFuseEdits(out), Pack3DDetInputsWithWeights()], out_dir=out,
                                       load_points_args=None)
    assert checks.check_cmlr_wiring(["SimFuseFakeHead"], info) is None
    assert "no model head reads them" in checks.check_cmlr_wiring([], info)
    assert checks.simfuse_heads(model) == ["SimFuseFakeHead"]
    assert checks.simfuse_heads(TinyDetector()) == []


def test_non_lidar_boxes_are_refused():
    class CameraInstance3DBoxes:
        tensor = torch.zeros(0, 7)

    with pytest.raises(ValueError, match="results\\['gt_bboxes_3d'\\] are CameraInstance3DBoxes"):
        sm.ApplySimFuseEdits("r")({"sample_idx": 0, "points": np.zeros((1, 4), np.float32),
                                   "gt_bboxes_3d": CameraInstance3DBoxes()})
    from types import SimpleNamespace as NS
    with pytest.raises(ValueError, match="train dataset: box_type_3d is CameraInstance3DBoxes"):
        checks.check_box_type(NS(box_type_3d=CameraInstance3DBoxes), "train dataset")
    assert len(SAMPLES) == 4


def test_object_sample_from_the_targets_own_database_is_refused():
    """Before: an ObjectSample db_sampler left pointing at the target's gt database pasted target
    ground truth into every sample, silently."""
    from types import SimpleNamespace as NS

    class ObjectSampleWithWeights:
        def __init__(self, root):
            self.db_sampler = NS(data_root=root, info_path=f"{root}/kitti_dbinfos_train.pkl")

    t = sm.ApplySimFuseEdits("r")
    with pytest.raises(ValueError, match=r"ObjectSampleWithWeights's db_sampler reads the gt database of "
                                         r"'data/target/', the target dataset's data_root"):
        checks.check_train_pipeline([t, ObjectSampleWithWeights("data/target/")], out_dir="r", load_points_args=None,
                                    target_root="data/target")
    checks.check_train_pipeline([t, ObjectSampleWithWeights("data/kitti/")], out_dir="r", load_points_args=None,
                                target_root="data/target")


def test_resuming_a_refresh_of_another_memory_is_refused(world, named, tmp_path):
    """Before: a resumed run (start epoch 2) re-pointed the refresh of epoch 0, made with another
    memory, and trained on its repairs until the next refresh."""
    from types import SimpleNamespace as NS

    out = tmp_path / "simfuse"
    lp = _load_points_from(world["scans"])
    sm.repair_predictions(world["teacher"], lp, str(named / "Car"), epoch=0, out_dir=out, config=PAPER)
    train = TargetDataset(world["scans"], world["teacher"], [sm.ApplySimFuseEdits(str(out))])
    logs = []
    runner = NS(epoch=2, train_loop=NS(dataloader=NS(dataset=train), max_epochs=4), model=TinyDetector(),
                logger=NS(info=logs.append, warning=logs.append))

    def hook(memory):
        return sm.SimFuseRefreshHook(str(memory), lp, str(out), predict=lambda r: {}, refresh_epochs=[0],
                                     refresh_interval=2)

    hook(named / "Car").before_train(runner)                          # same memory: resumes e0
    assert "resuming refresh e0" in logs[-1]
    with pytest.warns(UserWarning, match="records no class names"), \
            pytest.raises(ValueError, match=r"the refresh to resume, .*simfuse_e0.npz, was made with memory "
                                            r"[0-9a-f]{16}; this run's memory_dir is [0-9a-f]{16}"):
        hook(world["memory_dir"]).before_train(runner)                # the same entries without names: another id
