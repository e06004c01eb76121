"""Fixtures shared by several test modules (pytest finds them by name; no test imports another).

Session-scoped fixtures are built once per run and handed to every test that asks: a test must
not modify what they return (copy first, as ``dict(world["teacher"])`` does). Plain builders that
take a seed or an rng (the repair tests' memory and scans, the verified gate's car surfaces) live in
``tests/helpers.py``: those draw from the caller's rng, so they stay functions.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from . import helpers


@pytest.fixture(scope="session")
def tiny_memory():
    """:func:`simfuse.memory.examples.tiny_memory` — ``(memory, box, points)``: one 50-point car in a
    48-dim exact-index memory (the docstring examples' memory)."""
    from simfuse.memory.examples import tiny_memory

    return tiny_memory()


@pytest.fixture(scope="session")
def open_memory():
    """:func:`helpers.open_memory` with its defaults: 12 seeded cars, a gate that accepts every crop."""
    return helpers.open_memory()


@pytest.fixture(scope="session")
def car_scan():
    """:func:`helpers.car_scan` ``(0)``: ``(scan, boxes, labels, scores)``, four cars over ground."""
    return helpers.car_scan(0)


# ------------------------------------------------------------------ the CLI's files (test_cli, test_cli_checks)
#: rows below this score get a negative (ignore) label, as ST3D's NEG_THRESH does
NEG = 0.2


@pytest.fixture(scope="session")
def cli_files(tmp_path_factory):
    """A vehicle OpenPCDet gt database, a drone KITTI dataset, ST3D ps_label_e0.pkl, a GT pkl."""
    from simfuse.integrations.openpcdet import write_pseudo_labels
    from simfuse.io import write_kitti_dataset, write_openpcdet_gt_database
    from simfuse.synthetic import emulate_teacher, generate_scene

    root = tmp_path_factory.mktemp("cli")
    source = [generate_scene("vehicle", s) for s in range(100, 105)]
    dbinfos = write_openpcdet_gt_database(source, root / "src")
    target = [generate_scene("drone", s) for s in range(3)]
    write_kitti_dataset(target, root / "tgt")
    ps = {}
    for i, sc in enumerate(target):
        gb = emulate_teacher(sc, seed=i).as_st3d_gt_boxes()
        gb[gb[:, 8] < NEG, 7] *= -1
        ps[f"{i:06d}"] = {"gt_boxes": gb, "cls_scores": None, "iou_scores": gb[:, 8].copy(),
                          "memory_counter": np.zeros(gb.shape[0])}
    (root / "ps").mkdir()
    write_pseudo_labels(ps, root / "ps" / "ps_label_e0.pkl")
    with open(root / "gt.pkl", "wb") as f:
        pickle.dump({f"{i:06d}": sc.boxes for i, sc in enumerate(target)}, f)
    return {"root": root, "dbinfos": dbinfos, "ps": root / "ps" / "ps_label_e0.pkl", "ps_dict": ps,
            "kitti": root / "tgt", "velodyne": root / "tgt" / "training" / "velodyne", "gt_pkl": root / "gt.pkl",
            "n_source_boxes": sum(int((s.num_points > 0).sum()) for s in source)}


@pytest.fixture(scope="session")
def cli_memory_dir(cli_files):
    """``simfuse memory build`` of :func:`cli_files`' gt database (class Car)."""
    from simfuse.cli import main

    out = cli_files["root"] / "mem"
    assert main(["--quiet", "memory", "build", "--dbinfos", str(cli_files["dbinfos"]), "--classes", "Car",
                 "--out", str(out)]) == 0
    return out


# ------------------------------------------- the mmdet3d adapter's world (test_mmdet3d_integration, _setup_checks)
@pytest.fixture(scope="session")
def mmdet3d_world(tmp_path_factory):
    """A saved memory that accepts every encodable box, target scans as ``.npy`` and the teacher's
    predictions per sample (:data:`helpers.MMDET3D_SAMPLES`) as mmdet3d gives them."""
    return helpers.mmdet3d_world(tmp_path_factory.mktemp("mm3d"))
