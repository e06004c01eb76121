"""Object layout of a synthetic scene: cars (2-3 boxes each) and clutter, without overlaps.

Private to :mod:`simfuse.synthetic.world`. Heights are metres *above the ground*; xy are in the
sensor's horizontal frame (the sensor stands above ``(0, 0)``). ``world.py`` moves everything into
the sensor frame once the frame's sensor height is known.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .raycast import BOX, ELLIPSOID

__all__ = ["Layout", "sample_layout", "layout_from_boxes"]

# reflectivities (intensity = reflectivity * |cos incidence|), our modelling choice
_GROUND_REFL = 0.25  # asphalt
_GLASS_REFL = 0.03  # car windows (cabin sides); the cabin's roof has the car's paint
_WALL_REFL = 0.5
_POLE_REFL = 0.6
_BUSH_REFL = 0.35


class Layout(NamedTuple):
    """car_boxes: (M, 7) GT boxes (z above ground); prims: (P, 8) primitives (raycast format, z above
    ground); refl: (P,) reflectivity; owner: (P,) car index or -1 (clutter); clutter_boxes: (K, 7)
    tight clutter boxes (z above ground); clutter_kind: (K,) 0 pole, 1 wall, 2 bush."""

    car_boxes: np.ndarray
    prims: np.ndarray
    refl: np.ndarray
    owner: np.ndarray
    roof_refl: np.ndarray
    clutter_boxes: np.ndarray
    clutter_kind: np.ndarray
    ground_refl: float


def _rect_corners(x, y, length, width, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    hx = 0.5 * np.asarray(length)[..., None] * np.array([1, 1, -1, -1])
    hy = 0.5 * np.asarray(width)[..., None] * np.array([1, -1, -1, 1])
    cx = np.asarray(x)[..., None] + c[..., None] * hx - s[..., None] * hy
    cy = np.asarray(y)[..., None] + s[..., None] * hx + c[..., None] * hy
    return np.stack([cx, cy], axis=-1)  # (..., 4, 2)


def _overlaps(rect, placed) -> bool:
    """Separating-axis test of one rectangle ``(x, y, l, w, yaw)`` against ``placed: (K, 5)``."""
    if placed.shape[0] == 0:
        return False
    x, y, length, width, yaw = rect
    # cheap circle reject first
    r0 = 0.5 * np.hypot(length, width)
    rk = 0.5 * np.hypot(placed[:, 2], placed[:, 3])
    near = np.hypot(placed[:, 0] - x, placed[:, 1] - y) < r0 + rk
    if not near.any():
        return False
    p = placed[near]
    a = _rect_corners(np.array([x]), np.array([y]), np.array([length]), np.array([width]), np.array([yaw]))[0]
    b = _rect_corners(p[:, 0], p[:, 1], p[:, 2], p[:, 3], p[:, 4])  # (K, 4, 2)
    axes = [np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])]
    separated = np.zeros(p.shape[0], dtype=bool)
    for ax in axes:
        pa = a @ ax
        pb = b @ ax
        separated |= (pb.max(axis=1) < pa.min()) | (pb.min(axis=1) > pa.max())
    for ang in (p[:, 4], p[:, 4] + np.pi / 2):
        ax = np.stack([np.cos(ang), np.sin(ang)], axis=1)  # (K, 2)
        pa = np.einsum("cd,kd->kc", a, ax)
        pb = np.einsum("kcd,kd->kc", b, ax)
        separated |= (pb.max(axis=1) < pa.min(axis=1)) | (pb.min(axis=1) > pa.max(axis=1))
    return bool((~separated).any())


def _sample_car(rng, world):
    """Parts (list of (x, y, z_above_ground, dx, dy, dz) in the car frame) and (L, W, H)."""
    m, s, lo, hi = world.car_length
    length = float(np.clip(rng.normal(m, s), lo, hi))
    m, s, lo, hi = world.car_width
    width = float(np.clip(rng.normal(m, s), lo, hi))
    m, s, lo, hi = world.car_height
    suv = bool(rng.random() < world.suv_fraction)
    height = float(np.clip(rng.normal(m, s) + (0.2 if suv else 0.0), lo, hi))
    return _car_parts(rng, world, length, width, height, suv), (length, width, height)


def _car_parts(rng, world, length, width, height, suv):
    """2-3 boxes whose union's tight box is exactly ``length x width x height`` (bottom at 0)."""
    if suv:  # SUV / van: long, tall cabin flush with the rear
        hb = height * rng.uniform(0.52, 0.6)
        lc = length * rng.uniform(0.65, 0.78)
        xc = -0.5 * length + 0.5 * lc + length * rng.uniform(0.0, 0.04)
    else:  # sedan / hatchback: short cabin slightly behind the middle
        hb = height * rng.uniform(0.58, 0.66)
        lc = length * rng.uniform(0.42, 0.55)
        xc = -length * rng.uniform(0.0, 0.08)
    wc = width * rng.uniform(0.82, 0.92)
    parts = []
    if rng.random() < world.three_part_fraction:  # bumper line + shorter upper body
        hl = hb * rng.uniform(0.45, 0.6)
        lu = length * rng.uniform(0.86, 0.94)
        xu = float(np.clip(rng.uniform(-0.03, 0.03) * length, -0.5 * (length - lu), 0.5 * (length - lu)))
        parts.append((0.0, 0.0, 0.5 * hl, length, width, hl))
        parts.append((xu, 0.0, hl + 0.5 * (hb - hl), lu, width, hb - hl))
    else:
        parts.append((0.0, 0.0, 0.5 * hb, length, width, hb))
    parts.append((xc, 0.0, hb + 0.5 * (height - hb), lc, wc, height - hb))
    return parts


def _add_car(prims, refl, owner, roof, car_boxes, parts, size, pose, paint):
    (length, width, height), (x, y, yaw) = size, pose
    c, s = np.cos(yaw), np.sin(yaw)
    j = len(car_boxes)
    car_boxes.append((x, y, 0.5 * height, length, width, height, yaw))
    for k, (px, py, pz, dx, dy, dz) in enumerate(parts):
        prims.append((x + c * px - s * py, y + s * px + c * py, pz, dx, dy, dz, yaw, BOX))
        cabin = k == len(parts) - 1
        refl.append(_GLASS_REFL if cabin else paint)
        roof.append(paint if cabin else np.nan)
        owner.append(j)


def _pack(car_boxes, prims, refl, owner, roof, clutter, kinds) -> Layout:
    return Layout(
        car_boxes=np.array(car_boxes, dtype=np.float64).reshape(-1, 7),
        prims=np.array(prims, dtype=np.float64).reshape(-1, 8),
        refl=np.array(refl, dtype=np.float64),
        owner=np.array(owner, dtype=np.int64),
        roof_refl=np.array(roof, dtype=np.float64),
        clutter_boxes=np.array(clutter, dtype=np.float64).reshape(-1, 7),
        clutter_kind=np.array(kinds, dtype=np.int64),
        ground_refl=_GROUND_REFL,
    )


def layout_from_boxes(rng: np.random.Generator, boxes: np.ndarray, world) -> Layout:
    """Cars with the given BEV poses and sizes (``boxes: (M, 7)``; z ignored, bottoms on the
    ground), parts drawn like :func:`sample_layout`'s; SUV shape when taller than 1.75 m. No clutter."""
    prims, refl, owner, roof, car_boxes = [], [], [], [], []
    for b in boxes:
        size = (float(b[3]), float(b[4]), float(b[5]))
        parts = _car_parts(rng, world, *size, suv=size[2] > 1.75)
        _add_car(prims, refl, owner, roof, car_boxes, parts, size, (float(b[0]), float(b[1]), float(b[6])),
                 rng.uniform(0.3, 0.9))
    return _pack(car_boxes, prims, refl, owner, roof, [], [])


def _polar(rng, lo, hi):
    r = np.sqrt(rng.uniform(lo * lo, hi * hi))  # area-uniform
    a = rng.uniform(-np.pi, np.pi)
    return r * np.cos(a), r * np.sin(a)


def sample_layout(rng: np.random.Generator, world) -> Layout:
    """Cars then clutter, each placed by rejection sampling (SAT on footprints grown by ``world.gap``)."""
    placed = np.zeros((0, 5))
    gap = world.gap
    tries = world.max_tries

    def try_place(length, width, rlo, rhi):
        nonlocal placed
        for _ in range(tries):
            x, y = _polar(rng, rlo, rhi)
            yaw = rng.uniform(-np.pi, np.pi)
            if np.hypot(x, y) - 0.5 * np.hypot(length, width) < world.clear_radius:
                continue
            rect = (x, y, length + gap, width + gap, yaw)
            if not _overlaps(rect, placed):
                placed = np.vstack([placed, rect])
                return x, y, yaw
        return None

    prims, refl, owner, roof, car_boxes = [], [], [], [], []
    n_cars = int(rng.integers(world.num_cars[0], world.num_cars[1] + 1))
    for _ in range(n_cars):
        parts, (length, width, height) = _sample_car(rng, world)
        paint = rng.uniform(0.3, 0.9)
        pose = try_place(length, width, *world.car_range)
        if pose is not None:
            _add_car(prims, refl, owner, roof, car_boxes, parts, (length, width, height), pose, paint)

    clutter, kinds = [], []
    counts = {1: world.num_walls, 0: world.num_poles, 2: world.num_bushes}
    for kind in (1, 0, 2):  # walls first (largest), then poles, bushes
        lo, hi = counts[kind]
        for _ in range(int(rng.integers(lo, hi + 1))):
            if kind == 1:
                dims = (rng.uniform(4.0, 15.0), rng.uniform(0.2, 0.4), rng.uniform(1.5, 3.0))
            elif kind == 0:
                w = rng.uniform(0.15, 0.35)
                dims = (w, w, rng.uniform(3.0, 8.0))
            else:  # ellipsoid semi-axes; 30 % of it sunk into the ground
                dims = (rng.uniform(0.4, 1.2), rng.uniform(0.4, 1.2), rng.uniform(0.4, 1.0))
            fl, fw = (dims[0], dims[1]) if kind != 2 else (2 * dims[0], 2 * dims[1])
            pose = try_place(fl, fw, *world.clutter_range)
            if pose is None:
                continue
            x, y, yaw = pose
            if kind == 2:
                a, b, cz = dims
                prims.append((x, y, 0.7 * cz, a, b, cz, yaw, ELLIPSOID))
                clutter.append((x, y, 0.85 * cz, 2 * a, 2 * b, 1.7 * cz, yaw))
                refl.append(_BUSH_REFL)
            else:
                prims.append((x, y, 0.5 * dims[2], *dims, yaw, BOX))
                clutter.append((x, y, 0.5 * dims[2], *dims, yaw))
                refl.append(_WALL_REFL if kind == 1 else _POLE_REFL)
            kinds.append(kind)
            owner.append(-1)
            roof.append(np.nan)

    return _pack(car_boxes, prims, refl, owner, roof, clutter, kinds)
