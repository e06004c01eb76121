"""A nuScenes-sized synthetic source database (benchmarks/memory_340k.py).

nuScenes train has about 340k cars. Ray casting 15k ``nuscenes_hdl32`` sweeps takes too long on a
shared 2-core machine, so each generated sweep is also written ``rotations - 1`` more times, turned
about the sensor's vertical axis by ``2 pi k / rotations`` (plus a seeded jitter): the same cars seen
from other headings, which is what the spinning sensor would record in a rotated world up to the
phase of its azimuth grid. The gt-database points are offsets from the box centre *not rotated* into
the box frame (OpenPCDet's layout), so every copy gives each car other descriptor inputs; it is
OpenPCDet's global-rotation augmentation, applied before the database is written.
"""

from __future__ import annotations

import dataclasses
from typing import Iterator

import numpy as np


def rotated(scene, angle: float):
    """``scene`` turned by ``angle`` radians about the z axis through its origin (points, boxes, yaw)."""
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    pts = np.array(scene.points, dtype=np.float32, copy=True)
    pts[:, :3] = (scene.points[:, :3].astype(np.float64) @ rot.T).astype(np.float32)
    boxes = np.array(scene.boxes, dtype=np.float64, copy=True)
    boxes[:, :3] = boxes[:, :3] @ rot.T
    boxes[:, 6] = (boxes[:, 6] + angle + np.pi) % (2 * np.pi) - np.pi
    clutter = np.array(scene.clutter_boxes, dtype=np.float64, copy=True)
    if clutter.size:
        clutter[:, :3] = clutter[:, :3] @ rot.T
        clutter[:, 6] += angle
    return dataclasses.replace(scene, points=pts, boxes=boxes, clutter_boxes=clutter,
                               frame_id=f"{scene.frame_id}_r{angle:.4f}")


def nuscenes_scale_scenes(n_scenes: int, rotations: int, *, sensor: str = "nuscenes_hdl32", seed0: int = 0,
                          progress=None) -> Iterator:
    """``n_scenes`` generated sweeps (seeds ``seed0 ...``), each yielded ``rotations`` times (the
    first unrotated)."""
    from simfuse.synthetic import generate_scene

    rng = np.random.default_rng(seed0)
    for s in range(n_scenes):
        scene = generate_scene(sensor, seed=seed0 + s)
        jitter = rng.uniform(-0.2, 0.2, rotations)
        for k in range(rotations):
            yield scene if k == 0 else rotated(scene, 2 * np.pi * k / rotations + jitter[k])
        if progress is not None:
            progress.update(1)


def write_database(root, n_scenes: int, rotations: int, progress: bool = True):
    """Write the OpenPCDet nuScenes-layout gt database (``simfuse.io.write_openpcdet_gt_database``)."""
    from tqdm.auto import tqdm

    from simfuse.io import write_openpcdet_gt_database

    with tqdm(total=n_scenes, desc="nuScenes-scale gt database", unit="sweep", disable=not progress) as bar:
        return write_openpcdet_gt_database(nuscenes_scale_scenes(n_scenes, rotations, progress=bar), root,
                                           dataset="nuscenes")
