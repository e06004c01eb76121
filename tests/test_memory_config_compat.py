"""Memories and edit stores written by simfuse 0.1 keep working after issue 26 regrouped
:class:`~simfuse.memory.MemoryConfig` (docs/decisions.md D-26.10): the same configuration, spelled
the old flat way or the new grouped way, gives the same :func:`~simfuse.repair.memory_fingerprint`
(the id an edit store records, so a refresh written by 0.1 resumes) and the same manifest
``config`` on disk. The digests below were computed on main 98c8bfe, before the regrouping."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from simfuse.memory import IndexConfig, MemoryConfig, ObjectMemory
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


def _grouped(kw):
    """The same configuration in the 0.2 spelling: the tuning fields inside an IndexConfig."""
    tuning = {k: v for k, v in kw.items() if k in IndexConfig.__dataclass_fields__}
    return MemoryConfig(**{k: v for k, v in kw.items() if k not in tuning}, tuning=IndexConfig(**tuning))


@pytest.mark.parametrize("name", sorted(FLAT))
def test_grouped_spelling_keeps_fingerprint_and_manifest(old, name, tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)  # the new spelling never warns
        cfg = dataclasses.replace(_grouped(FLAT[name]), descriptor=old.config.descriptor)
        assert _digests(old, cfg, tmp_path) == WANT[name]


@pytest.mark.parametrize("name", sorted(n for n in FLAT if set(FLAT[n]) & set(IndexConfig.__dataclass_fields__)))
def test_flat_keywords_warn_and_mean_the_grouped_config(name):
    tuning = sorted(k for k in FLAT[name] if k in IndexConfig.__dataclass_fields__)
    with pytest.warns(DeprecationWarning, match=r"removed in 0\.3.*tuning=IndexConfig\(") as rec:
        flat = MemoryConfig(**FLAT[name])
    assert len(rec) == 1 and tuning[0] in str(rec[0].message)
    assert flat == _grouped(FLAT[name]) and flat.to_dict() == _grouped(FLAT[name]).to_dict()


def test_flat_attribute_reads_and_replace_still_work_with_a_warning():
    cfg = MemoryConfig(tuning=IndexConfig(ef_search=64, shard_size=7))
    with pytest.warns(DeprecationWarning, match=r"MemoryConfig\.ef_search .*removed in 0\.3.*tuning\.ef_search"):
        assert cfg.ef_search == 64
    with pytest.warns(DeprecationWarning, match="removed in 0.3"):
        moved = dataclasses.replace(cfg, hnsw_m=8)  # the flat field lands in the given tuning
    assert moved.tuning == IndexConfig(ef_search=64, shard_size=7, hnsw_m=8)
    with pytest.raises(AttributeError, match="no attribute 'ef_serch'"):
        cfg.ef_serch  # a typo is no tuning field: a plain AttributeError, no warning
    with pytest.raises(TypeError, match="unexpected keyword argument 'ef_serch'"):
        MemoryConfig(ef_serch=3)
    with pytest.raises(TypeError, match="config.tuning: expected an IndexConfig"):
        MemoryConfig(tuning={"ef_search": 3})


def test_a_0_1_manifest_config_reads_as_the_grouped_config_without_a_warning():
    stored = json.loads((DATA / "memory_v0_1" / "manifest.json").read_text())["config"]
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        cfg = MemoryConfig.from_dict(stored)
    assert cfg.tuning.pca_dim == stored["pca_dim"] == 8 and cfg.tuning.hnsw_m == 12
    assert cfg.tuning.ef_search == stored["ef_search"] == 192
    assert {k: v for k, v in cfg.to_dict().items() if k in stored} == stored


def test_with_config_takes_the_flat_query_time_names_without_a_warning(old):
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        swept = old.with_config(ef_search=512, index_candidates=80, k=3, num_threads=1)
    assert swept.config.tuning.ef_search == 512 and swept.config.tuning.index_candidates == 80
    assert swept.config.k == 3 and swept.config.num_threads == 1
    assert swept.config.tuning.pca_dim == old.config.tuning.pca_dim
    # the fingerprint leaves out k, delta_1, delta_n, ef_search, num_threads (as in 0.1; it always
    # hashed index_candidates, and must keep doing so for 0.1 stores to resume)
    assert memory_fingerprint(old.with_config(ef_search=512, k=3, num_threads=1)) == WANT["memory_v0_1"]
    with pytest.raises(ValueError, match="only query-time fields"):
        old.with_config(pca_dim=4)


def test_moved_memory_members_warn_and_give_the_same_results(old):
    from simfuse.memory import apply_gate, similarity_study

    z = np.asarray(old.descriptors[:6])
    found = old.search(z, k=old.config.k)
    with pytest.warns(DeprecationWarning, match=r"ObjectMemory\.apply_gate.*removed in 0\.3.*simfuse\.memory\.apply_gate"):
        via_method = old.apply_gate(found, delta_1=0.5)
    for a, b in zip(via_method, apply_gate(old, found, delta_1=0.5)):
        np.testing.assert_array_equal(a, b)
    with pytest.warns(DeprecationWarning, match=r"similarity_study.*removed in 0\.3"):
        study = old.similarity_study(5, seed=1)
    for a, b in zip(study, similarity_study(old, 5, seed=1)):
        np.testing.assert_array_equal(a, b)
    with pytest.warns(DeprecationWarning, match=r"ObjectMemory\.storage.*config\.storage"):
        assert old.storage == old.config.storage == "exact"
    with pytest.raises(TypeError, match="memory: expected an ObjectMemory"):
        similarity_study(old.config)
