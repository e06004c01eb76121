"""Source models of the self-training benchmark (issue 22): trained to convergence, cached.

- :data:`SOURCE_KINDS` — ``"source"`` (plain source-only), ``"sn"`` (statistical normalisation of
  the source boxes and points to the target's mean car size, once per scan) and ``"ros"`` (random
  object scaling at every load): :mod:`experiments.selftrain.objscale`.
- :func:`train_source` — the source recipe (AdamW, cosine over ``RunConfig.source_epochs``) with a
  held-out *source* evaluation every ``RunConfig.source_val_every`` epochs (the convergence curve);
  the returned weights are those of the epoch with the best held-out source AP_3D@0.7 (early
  stopping on source scans; never a target label) or of the last epoch when the curve is off.
- :func:`cache_key` / :func:`cached_source` — one checkpoint per (kind and its parameters, seed,
  detector, every training field of the run, a fingerprint of the training and held-out scans'
  arrays, a fingerprint of the code that trains): any change trains again, an equal setup loads
  the file (docs/decisions.md D-22.11).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, NamedTuple, Optional, Sequence

import numpy as np
import torch

from .config import RunConfig
from .data import Sample
from .model import BEVDetector
from .objscale import ROS_RANGE, normalize_object_size, random_object_scaling
from .train import evaluate, predict, train_epochs

__all__ = ["SOURCE_KINDS", "SourceModel", "SourceSpec", "cache_key", "cached_source", "train_source", "sn_samples",
           "code_fingerprint", "scenes_fingerprint", "TRAIN_FIELDS"]

SOURCE_KINDS = ("source", "sn", "ros")

TRAIN_FIELDS = ("n_source_train", "n_source_test", "source_epochs", "lr", "weight_decay", "rotation", "batch_size",
                "scene_seed", "source_val_every", "eval_score_threshold")
"""The :class:`RunConfig` fields a source model depends on (with ``detector``); a test checks that
every other field is a target-side or self-training field."""

_CODE_FILES = ("model.py", "train.py", "data.py", "objscale.py", "source.py", "config.py")


@dataclasses.dataclass(frozen=True)
class SourceSpec:
    """What kind of source model: ``kind`` in :data:`SOURCE_KINDS`; ``size_res`` (3,) metres for
    ``"sn"`` (``objscale.size_residual``); ``ros_range`` for ``"ros"``."""

    kind: str = "source"
    size_res: Optional[tuple] = None
    ros_range: tuple = ROS_RANGE

    def __post_init__(self) -> None:
        if self.kind not in SOURCE_KINDS:
            raise ValueError(f"kind: expected one of {SOURCE_KINDS}, got {self.kind!r}")
        if self.kind == "sn":
            if self.size_res is None or len(self.size_res) != 3:
                raise ValueError(f"size_res: expected (l, w, h) metres for kind 'sn', got {self.size_res!r}")
            object.__setattr__(self, "size_res", tuple(float(v) for v in self.size_res))
        object.__setattr__(self, "ros_range", tuple(float(v) for v in self.ros_range))

    def params(self) -> Dict[str, Any]:
        """The parameters the model depends on (``size_res`` only for SN, ``ros_range`` only for ROS)."""
        d: Dict[str, Any] = {"kind": self.kind}
        if self.kind == "sn":
            d["size_res"] = list(self.size_res)
        if self.kind == "ros":
            d["ros_range"] = list(self.ros_range)
        return d


class SourceModel(NamedTuple):
    """A trained (or loaded) source model.

    state: the selected weights; curve: [{"epoch", "ap"}] held-out source AP per evaluated epoch;
    best_epoch: the selected epoch (0-based); seconds: training seconds (0 when loaded);
    cached: loaded from the cache; path: the checkpoint file; key: the cache key."""

    state: Dict[str, torch.Tensor]
    curve: List[Dict[str, Any]]
    best_epoch: int
    seconds: float
    cached: bool
    path: Optional[Path]
    key: str


def _sha(chunks) -> str:
    h = hashlib.sha256()
    for c in chunks:
        h.update(c)
    return h.hexdigest()


def scenes_fingerprint(scenes: Sequence[Any]) -> str:
    """SHA-256 over every scene's frame id, points and boxes (the bytes the detector trains on)."""
    def chunks():
        for s in scenes:
            yield str(s.frame_id).encode()
            yield np.ascontiguousarray(s.points).tobytes()
            yield np.ascontiguousarray(s.boxes, np.float64).tobytes()
    return _sha(chunks())


_CODE_FP: List[str] = []


def code_fingerprint() -> str:
    """SHA-256 of the benchmark files that train a source model and the torch version, read once per
    process (the code that is running, even if the files are edited while it runs)."""
    if not _CODE_FP:
        here = Path(__file__).resolve().parent
        _CODE_FP.append(_sha([torch.__version__.encode()] + [(here / f).read_bytes() for f in _CODE_FILES]))
    return _CODE_FP[0]


def cache_key(spec: SourceSpec, seed: int, run: RunConfig, train_fp: str, val_fp: str,
              code_fp: Optional[str] = None) -> Dict[str, Any]:
    """Everything a source model depends on, as a JSON-able dict (its hash names the file)."""
    return {"spec": spec.params(), "seed": int(seed), "detector": dataclasses.asdict(run.detector),
            "run": {f: getattr(run, f) for f in TRAIN_FIELDS}, "train_scenes": train_fp, "val_scenes": val_fp,
            "code": code_fp or code_fingerprint()}


def _key_hash(key: Dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True, default=list).encode()).hexdigest()[:16]


def sn_samples(samples: Sequence[Sample], size_res: Sequence[float]) -> List[Sample]:
    """The samples with SN applied to their (GT) boxes and points (once; deterministic)."""
    out = []
    for s in samples:
        p, b = normalize_object_size(s.points, s.boxes, size_res)
        out.append(s._replace(points=p, boxes=b))
    return out


def train_source(spec: SourceSpec, samples: Sequence[Sample], val_scenes: Sequence[Any], seed: int, run: RunConfig, *,
                 log: Optional[Callable[[str], None]] = None) -> SourceModel:
    """Train one source model from scratch (the module docstring); ``samples``: the source-train GT
    samples (SN is applied here for ``"sn"``); ``val_scenes``: held-out *source* scenes."""
    torch.manual_seed(seed)
    model = BEVDetector(run.detector)
    train = sn_samples(samples, spec.size_res) if spec.kind == "sn" else list(samples)
    aug = None
    if spec.kind == "ros":
        lo, hi = spec.ros_range

        def aug(p, b, rng):
            return random_object_scaling(p, b, rng, (lo, hi))
    curve: List[Dict[str, Any]] = []
    best = {"ap": -1.0, "epoch": run.source_epochs - 1, "state": None}
    every = run.source_val_every

    def on_end(e: int, m: BEVDetector) -> None:
        if not every or not val_scenes or not ((e + 1) % every == 0 or e == run.source_epochs - 1):
            return
        r = evaluate(predict(m, [s.points for s in val_scenes], score_threshold=run.eval_score_threshold), val_scenes,
                     recall_score_threshold=run.recall_score_threshold)
        curve.append({"epoch": e, "ap": r["ap"]})
        if log:
            log(f"    held-out source @ epoch {e}: AP_3D@0.7 {r['ap']['3d@0.7']:.2f}  AP_3D@0.5 {r['ap']['3d@0.5']:.2f}")
        if r["ap"]["3d@0.7"] > best["ap"]:
            best.update(ap=r["ap"]["3d@0.7"], epoch=e, state={k: v.detach().clone() for k, v in m.state_dict().items()})

    t0 = time.perf_counter()
    train_epochs(model, lambda e: train, range(run.source_epochs), lr=run.lr, run=run, rng=np.random.default_rng(seed),
                 log=log, on_epoch_end=on_end, augment_sample=aug)
    sec = time.perf_counter() - t0
    state = best["state"] if best["state"] is not None else {k: v.detach().clone() for k, v in model.state_dict().items()}
    return SourceModel(state, curve, int(best["epoch"]), sec, False, None, "")


def cached_source(spec: SourceSpec, samples: Sequence[Sample], train_scenes: Sequence[Any], val_scenes: Sequence[Any],
                  seed: int, run: RunConfig, cache_dir: Optional[Path], *,
                  log: Optional[Callable[[str], None]] = None) -> SourceModel:
    """:func:`train_source`, or the checkpoint of an identical earlier setup from ``cache_dir``
    (None: no cache). The file ``<kind>_seed<k>_<hash>.pt`` holds the weights, the curve, the
    selected epoch, the training seconds and the whole key; a file whose stored key differs from
    the current one (a hash collision, a hand-copied file) is not used."""
    key = cache_key(spec, seed, run, scenes_fingerprint(train_scenes), scenes_fingerprint(val_scenes))
    h = _key_hash(key)
    path = None if cache_dir is None else Path(cache_dir) / f"{spec.kind}_seed{seed}_{h}.pt"
    if path is not None and path.exists():
        ck = torch.load(path, map_location="cpu", weights_only=False)
        if ck.get("key") == json.loads(json.dumps(key, default=list)):
            if log:
                log(f"  {spec.kind} seed {seed}: cached {path.name} (best epoch {ck['best_epoch']})")
            return SourceModel(ck["state_dict"], ck["curve"], ck["best_epoch"], 0.0, True, path, h)
        if log:
            log(f"  {spec.kind} seed {seed}: {path.name} has another key; training again")
    m = train_source(spec, samples, val_scenes, seed, run, log=log)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        torch.save({"state_dict": m.state, "curve": m.curve, "best_epoch": m.best_epoch, "seconds": m.seconds,
                    "key": json.loads(json.dumps(key, default=list))}, tmp)
        os.replace(tmp, path)
    return m._replace(path=path, key=h)
