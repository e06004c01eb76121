"""The mmengine hook that refreshes and repairs pseudo labels during training (integration notes §4).

Part of :mod:`simfuse.integrations.mmdet3d` (import from there). Needs ``mmengine`` (every
MMDetection3D install has it); never imports mmdet3d.
"""

from __future__ import annotations

import os
import warnings
from typing import Any, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

try:
    from mmengine.hooks import Hook
except ImportError as exc:  # pragma: no cover - exercised only without mmengine
    raise ImportError("simfuse.integrations.mmdet3d needs mmengine (pip install 'mmengine>=0.10'); the rest of "
                      "simfuse does not") from exc

from .._validation import check_int, check_vector
from ..repair import RepairConfig
from . import mmdet3d_checks as checks
from .mmdet3d_checks import check_keeps_empty_samples, check_same_samples
from .mmdet3d_labels import (_thresholds, clear_refresh, find_refreshes, publish_refresh,
                             repair_predictions)
from .mmdet3d_runner import (LidarFileLoader, _gather_predictions, dataset_lidar_path, predict_with_model,
                             reset_dataloader_workers, resolve_callable)

__all__ = ["SimFuseRefreshHook", "LidarFileLoader", "dataset_lidar_path", "check_same_samples", "resolve_callable",
           "reset_dataloader_workers", "predict_with_model", "check_keeps_empty_samples"]


class SimFuseRefreshHook(Hook):
    """Refresh the target pseudo labels with the current model and repair them (docs/method.md §2-§4)
    at ``before_train_epoch`` on a schedule; publish them to :class:`ApplySimFuseEdits`.

    memory_dir: the Object Memory directory (``ObjectMemory.save``); each rank opens it
        memory-mapped, read-only, at every refresh
    load_points: ``sample_idx -> (N, 3+C) float32`` (callable or import path) — the scan as the
        training pipeline has it right after ``LoadAnnotations3D`` (same files, ``load_dim``,
        ``use_dim``, sweeps); or ``dict(load_dim=..., use_dim=...)``: :class:`LidarFileLoader`
        over the scan files of the ``dataloader``'s dataset. ``sample_idx`` is the position in
        the dataset (mmengine's ``get_data_info`` sets it), not a KITTI frame id.
    out_dir: the refresh directory (give the transform the same ``refresh_dir``); on a filesystem
        every rank sees
    predict: ``predict(runner) -> {sample_idx: (bboxes_3d bottom centre (M, 7|9), scores_3d (M,),
        labels_3d (M,) 0-based)}`` (callable or import path); its result is all-gathered and
        merged over ranks, so each rank may return only its shard
    dataloader: instead of ``predict``: the target loader (a DataLoader or an mmengine dataloader
        config: test pipeline, ``shuffle=False`` sampler, ``sample_idx`` in the meta keys); the
        hook runs ``runner.model.test_step`` over it in eval mode (:func:`predict_with_model`).
        Exactly one of ``predict`` / ``dataloader``.
    refresh_epochs: 0-based epochs that refresh (default ``(0,)``)
    refresh_interval: also refresh when ``epoch % interval == 0 and epoch != 0`` — ST3D's rule
        (``UPDATE_PSEUDO_LABEL: [0]``, ``UPDATE_PSEUDO_LABEL_INTERVAL: 4`` -> 0, 4, 8, ...)
    score_thr: drop predictions below it (float or one per 0-based class) before repair
    origin: (3,) sensor position, or a callable / import path ``sample_idx -> (3,)``
    repair_config: :class:`~simfuse.repair.RepairConfig` (default ``RepairConfig()``, the verified
        gate: calibrate the memory, ``simfuse.gate.calibrate``; ``RepairConfig.paper()`` is the
        paper's repair; docs/decisions.md D-11.18)
    memory_config: dict of query-time memory settings (``delta_1``, ``delta_n``, ``k``, ...) or
        a :class:`~simfuse.memory.MemoryConfig`
    reset_train_loader: after a refresh, make a persistent-worker train loader restart its workers
        (:func:`reset_dataloader_workers`)
    processes: forked worker processes per rank for the per-frame repair work at each refresh
        (:func:`simfuse.repair_frames`; pays for the verified gate on multi-core Linux machines;
        default 0, the repair in the training process; the result is the same for any value)

    ``before_train`` checks that the train dataset keeps samples without labels
    (:func:`check_keeps_empty_samples`) and lists the same scans as the target loader's
    (:func:`check_same_samples`), then the rest of the set-up (:mod:`~simfuse.integrations.mmdet3d_checks`,
    docs/decisions.md D-23.20: the pipeline applies ``out_dir`` right after loading, the memory's
    classes, the schedule, the CMLR wiring; ``ValueError`` naming the fix, or a one-time warning),
    logs what simfuse will do, and (rank 0) re-points ``out_dir`` for the start epoch S: at the newest refresh
    E < S on disk when resuming, none for a fresh run (a stale pointer of an earlier run is never
    applied). After each refresh ``self.refreshed`` lists ``(epoch, refresh_id)`` and
    ``self.last_refresh`` holds the :class:`Mmdet3dRefresh`.

    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as memory_dir:  # an ObjectMemory.save directory in practice
    ...     hook = SimFuseRefreshHook(memory_dir, "numpy:zeros", "work_dirs/refresh", predict=lambda runner: {},
    ...                               refresh_epochs=(0,), refresh_interval=4)
    >>> [e for e in range(10) if hook.is_refresh_epoch(e)]  # ST3D's schedule
    [0, 4, 8]
    """

    priority = "ABOVE_NORMAL"  # before other before_train_epoch hooks that may rebuild the loader

    def __init__(self, memory_dir: Any, load_points: Any, out_dir: Any, *, predict: Any = None, dataloader: Any = None,
                 refresh_epochs: Sequence[int] = (0,), refresh_interval: Optional[int] = None,
                 score_thr: Union[float, Sequence[float]] = 0.0, origin: Any = (0.0, 0.0, 0.0),
                 repair_config: Optional[RepairConfig] = None, memory_config: Any = None, chunk_frames: int = 64,
                 progress: bool = False, reset_train_loader: bool = True, processes: int = 0) -> None:
        if not isinstance(memory_dir, (str, os.PathLike)) or not os.path.isdir(memory_dir):
            raise ValueError(f"memory_dir: expected an existing memory directory (ObjectMemory.save), got "
                             f"{memory_dir!r}")
        from ..memory import QUERY_FIELDS

        if isinstance(memory_config, Mapping) and set(memory_config) - set(QUERY_FIELDS):
            raise ValueError(f"memory_config: unknown keys {sorted(set(memory_config) - set(QUERY_FIELDS))}; "
                             f"expected some of {list(QUERY_FIELDS)} (query-time settings, ObjectMemory.with_config)")
        _thresholds(score_thr)  # validates now, not at the first refresh
        if not isinstance(out_dir, (str, os.PathLike)) or str(out_dir) == "":
            raise TypeError(f"out_dir: expected a str or os.PathLike directory, got {out_dir!r}")
        if (predict is None) == (dataloader is None):
            raise ValueError("SimFuseRefreshHook: give exactly one of predict (a callable) or dataloader (the target "
                             "loader the model predicts on)")
        self.memory_dir = os.fspath(memory_dir)
        self.out_dir = os.fspath(out_dir)
        if isinstance(load_points, Mapping):  # read the files of the target dataset (bound in before_train)
            if dataloader is None:
                raise ValueError("load_points: a dict (LidarFileLoader arguments) needs dataloader= (its dataset "
                                 "names the scan files)")
            self._load_points_args = dict(load_points)
            LidarFileLoader(lambda i: "", **self._load_points_args)  # validates the arguments now
            self.load_points = None
        else:
            self._load_points_args = None
            self.load_points = resolve_callable(load_points, "load_points")
        self.predict = resolve_callable(predict, "predict") if predict is not None else None
        self.dataloader = dataloader
        if isinstance(refresh_epochs, (int, np.integer)):
            refresh_epochs = (int(refresh_epochs),)
        self.refresh_epochs = frozenset(check_int(e, "refresh_epochs[]", minimum=0) for e in refresh_epochs)
        self.refresh_interval = None if refresh_interval is None else check_int(refresh_interval, "refresh_interval",
                                                                                 minimum=1)
        self.score_thr = score_thr
        self.origin = (check_vector(origin, "origin") if isinstance(origin, (tuple, list, np.ndarray))
                       else resolve_callable(origin, "origin"))
        if repair_config is not None and not isinstance(repair_config, RepairConfig):
            raise TypeError(f"repair_config: expected a RepairConfig or None, got {type(repair_config).__name__}")
        self.repair_config = repair_config or RepairConfig()
        self.memory_config = memory_config
        self.chunk_frames = check_int(chunk_frames, "chunk_frames", minimum=1)
        self.progress = bool(progress)
        self.reset_train_loader = bool(reset_train_loader)
        self.processes = check_int(processes, "processes", minimum=0)
        self.refreshed: List[Tuple[int, str]] = []
        self.last_refresh = None
        self._loader = None
        self._classes: Optional[Tuple[str, ...]] = None

    def is_refresh_epoch(self, epoch: int) -> bool:
        """True when ``epoch`` (0-based) refreshes (class docstring)."""
        if epoch in self.refresh_epochs:
            return True
        return self.refresh_interval is not None and epoch != 0 and epoch % self.refresh_interval == 0

    # ------------------------------------------------------------------------------ hooks
    def before_train(self, runner: Any) -> None:
        from ..repair.distributed import collective_call

        loop = getattr(runner, "train_loop", None)
        loader = getattr(loop, "dataloader", None)
        train_ds = getattr(loader, "dataset", None)
        if train_ds is not None:
            check_keeps_empty_samples(train_ds)
            checks.check_box_type(train_ds, "train dataset")
        if self.dataloader is not None:
            target_ds = self._target_loader(runner).dataset
            checks.check_box_type(target_ds, "the hook's target dataset")
            checks.check_target_pipeline(checks.pipeline_transforms(target_ds))
            if self._load_points_args is not None:
                self.load_points = LidarFileLoader(dataset_lidar_path(target_ds), **self._load_points_args)
            if train_ds is not None and hasattr(target_ds, "get_data_info") and hasattr(train_ds, "get_data_info"):
                check_same_samples(train_ds, target_ds)
        self._check_setup(runner, loop, train_ds)

        def point_at_latest() -> None:
            start = int(runner.epoch)
            older = [e for e in find_refreshes(self.out_dir) if e < start]
            if older:
                e = older[-1]
                from .mmdet3d_labels import load_refresh

                state = load_refresh(self.out_dir, e)  # validates the files before pointing at them
                publish_refresh(self.out_dir, e, refresh_id=state.refresh_id, memory_id=state.store.memory_id)
            else:
                clear_refresh(self.out_dir)

        # rank 0 resolves the resume pointer; a failure there raises on every rank (no barrier hang)
        collective_call(point_at_latest, ranks=0, what="SimFuseRefreshHook.before_train: resuming the refresh")

    def _check_setup(self, runner: Any, loop: Any, train_ds: Any) -> None:
        """The set-up checks of :mod:`~simfuse.integrations.mmdet3d_checks` and the start-of-training
        log line (what simfuse will do)."""
        from ..memory import ObjectMemory

        transforms = checks.pipeline_transforms(train_ds) if train_ds is not None else None
        info = (checks.check_train_pipeline(transforms, out_dir=self.out_dir, load_points_args=self._load_points_args,
                                            target_root=checks.dataset_root(train_ds))
                if transforms is not None else None)
        memory = ObjectMemory.load(self.memory_dir, mmap=True, verify=False)  # the manifest is what is read here
        self._classes = checks.dataset_classes(train_ds)
        if self._classes is not None:
            memory.check_classes(self._classes, where="SimFuseRefreshHook: the train dataset's metainfo['classes']")
            n_thr = None if np.ndim(self.score_thr) == 0 else len(list(self.score_thr))
            if n_thr is not None and n_thr != len(self._classes):
                raise ValueError(f"score_thr: {n_thr} per-class thresholds, the train dataset has "
                                 f"{len(self._classes)} classes {list(self._classes)}")
        start = int(getattr(runner, "epoch", 0))
        older = [e for e in find_refreshes(self.out_dir) if e < start]
        if older:
            self._check_resumed(memory, older[-1])
        before = getattr(transforms[info.apply_index], "before_refresh", None) if info is not None else None
        fires = checks.check_schedule(self, start=start, max_epochs=getattr(loop, "max_epochs", None),
                                      iter_based=type(loop).__name__ == "IterBasedTrainLoop", resumable=bool(older),
                                      before_refresh=before)
        heads = checks.simfuse_heads(getattr(runner, "model", None))
        note = checks.check_cmlr_wiring(heads, info) if info is not None else None
        logger = getattr(runner, "logger", None)
        if note is not None:
            warnings.warn(note, RuntimeWarning, stacklevel=2)
            if logger is not None:
                logger.warning(note)
        if logger is not None:
            names = getattr(memory, "class_names", None)
            logger.info(f"simfuse: memory {self.memory_dir} ({len(memory)} entries, classes "
                        f"{list(names) if names else 'not recorded'}, "
                        f"{'calibrated' if memory.calibration is not None else 'not calibrated'}), gate "
                        f"{self.repair_config.gate.name}, refreshes at epochs {fires[:10]}{' ...' if len(fires) > 10 else ''}"
                        f" -> {self.out_dir}, {f'resuming refresh e{older[-1]}' if older else 'no refresh to resume'}"
                        f", CMLR heads {sorted(set(heads)) or 'none'}")

    def _check_resumed(self, memory: Any, epoch: int) -> None:
        """The refresh a resumed run applies first must come from this run's memory: else it
        would train on another memory's repairs until the next refresh."""
        from ..repair.edit_store import memory_fingerprint
        from .mmdet3d_labels import load_refresh

        old, now = load_refresh(self.out_dir, epoch).store.memory_id, memory_fingerprint(memory)
        if old != now:
            raise ValueError(f"SimFuseRefreshHook: the refresh to resume, {self.out_dir}/simfuse_e{epoch}.npz, was made "
                             f"with memory {old}; this run's memory_dir is {now}: training would use another "
                             f"memory's repairs until the next refresh; resume with the same memory, or point out_dir "
                             f"at a new directory")

    def before_train_epoch(self, runner: Any) -> None:
        epoch = int(runner.epoch)
        if not self.is_refresh_epoch(epoch):
            return
        preds = _gather_predictions(self._predictions(runner))
        checks.check_predicted_classes(preds, self._classes, epoch)
        res = repair_predictions(preds, self.load_points, self.memory_dir, epoch=epoch, out_dir=self.out_dir,
                                 config=self.repair_config, memory_config=self.memory_config,
                                 score_thr=self.score_thr, origin=self.origin, chunk_frames=self.chunk_frames,
                                 progress=self.progress, processes=self.processes)
        self.last_refresh = res
        self.refreshed.append((epoch, res.store.refresh_id))
        m = res.store.meta
        runner.logger.info(f"simfuse: refresh {res.store.refresh_id}: {m.get('samples')} samples, "
                           f"{m.get('boxes_kept')} boxes, {m.get('simulated')} simulated -> {self.out_dir}")
        n_pred = sum(int(np.shape(p[1])[0]) for p in preds.values())
        if n_pred and not m.get("boxes_kept"):
            top = max(float(np.max(p[1])) for p in preds.values() if np.shape(p[1])[0])
            msg = (f"simfuse: refresh {res.store.refresh_id}: score_thr={self.score_thr!r} dropped all {n_pred} "
                   f"predicted boxes (highest score {top:.3g}): this epoch trains on no target boxes; lower score_thr")
            warnings.warn(msg, RuntimeWarning, stacklevel=2)
            runner.logger.warning(msg)
        if self.reset_train_loader:
            reset_dataloader_workers(runner.train_loop.dataloader)

    def _predictions(self, runner: Any) -> Mapping[Any, Any]:
        if self.predict is not None:
            preds = self.predict(runner)
            if not isinstance(preds, Mapping):
                raise TypeError(f"predict: expected a dict sample_idx -> (bboxes_3d, scores_3d, labels_3d), got "
                                f"{type(preds).__name__}")
            return preds
        return predict_with_model(runner.model, self._target_loader(runner))

    def _target_loader(self, runner: Any) -> Any:
        if self._loader is None:
            self._loader = (runner.build_dataloader(self.dataloader, seed=runner.seed)
                            if isinstance(self.dataloader, dict) else self.dataloader)
        return self._loader
