"""Memories and edit stores written by simfuse 0.1 keep working after issue 26 regrouped
:class:`~simfuse.memory.MemoryConfig` (docs/decisions.md D-26.10): the same configuration, spelled
the old flat way or the new grouped way, gives the same :func:`~simfuse.repair.memory_fingerprint`
(the id an edit store records, so a refresh written by 0.1 resumes) and the same manifest
``config`` on disk. The digests below were computed on main 98c8bfe, before the regrouping."""

from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from simfuse.memory import MemoryConfig, ObjectMemory
from simfuse.repair import memory_fingerprint

DATA = Path(__file__).parent / "data"

#: configurations in the 0.1 flat spelling (every index / storage field set somewhere)
FLAT = {
    "exact": dict(index="exact"),
    "hnsw_pca_tuned": dict(pca_dim=8, pca_sample=100, hnsw_m=8, ef_construction=50, ef_search=64, shard_size=40,
                           index_candidates=40, num_threads=1, seed=3, chunk_size=7),
    "hnsw_ip": dict(index="hnsw", hnsw_space="ip"),
    "compact": dict(index="exact", storage="compact", code_dim=16),
}
#: computed on main 98c8bfe (simfuse 0.1.0) by this file's _digests with the flat spelling
WANT = {
    "memory_v0_1": "459cf8b4f5593b6c",
    "exact": {"fingerprint": "da1b959a54831ff0", "manifest_config": "98cf452b8367a288"},
    "hnsw_pca_tuned": {"fingerprint": "52badc41c2d82269", "manifest_config": "7884bbd4d817c6d6"},
    "hnsw_ip": {"fingerprint": "f76b3c7d1f13e8fe", "manifest_config": "0c2d3d57d3b294d8"},
    "compact": {"fingerprint": "d0a7d4ec53bfed12", "manifest_config": "69f2b7ce4d08f42c"},
}


@pytest.fixture(scope="module")
def old():
    return ObjectMemory.load(DATA / "memory_v0_1")


def _digests(old, cfg, tmp_path):
    inst = [old.instance(j) for j in range(len(old))]
    m = ObjectMemory.from_descriptors(np.asarray(old.descriptors), inst, cfg, progress=False)
    m.save(tmp_path)
    man = json.loads((tmp_path / "manifest.json").read_text())
    return {"fingerprint": memory_fingerprint(m),
            "manifest_config": hashlib.sha256(json.dumps(man["config"], sort_keys=True).encode()).hexdigest()[:16]}


def test_a_memory_saved_by_0_1_keeps_its_fingerprint(old):
    assert memory_fingerprint(old) == WANT["memory_v0_1"]


@pytest.mark.parametrize("name", sorted(FLAT))
def test_flat_spelling_keeps_fingerprint_and_manifest(old, name, tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        cfg = MemoryConfig(descriptor=old.config.descriptor, **FLAT[name])
    assert _digests(old, cfg, tmp_path) == WANT[name]
