"""LiDAR sensor models and the platform presets of the synthetic world.

A :class:`SensorConfig` fixes the beam pattern of a spinning LiDAR (beam elevations, azimuth
steps), its noise (range noise, dropout, range limits) and how it is mounted on its platform
(height above the ground, mount pitch, per-frame roll/pitch jitter). Angles are radians in the API
(docs/method.md §1); this docstring and docs/synthetic_world.md quote degrees.

The cross-platform presets are modelled on Pi3DET (Liang et al., "Perspective-Invariant 3D
Object Detection", ICCV 2025): vehicle, quadruped and drone all carry one Ouster OS1-64 (64 beams
uniform over ±22.5°, 1024 azimuth steps); its published statistics are a mean box elevation angle
of −3.7° / −6.0° / +0.05° and roll/pitch variances of 1.6 / 3.5 / 5.1 deg² for vehicle / drone /
quadruped. The heights below reproduce the elevation means and the jitter reproduces the
variances (measured by ``tests/test_synthetic_world.py::test_preset_elevation_statistics``; table
in docs/synthetic_world.md). ``drone_pi3det`` / ``quadruped_pi3det`` (issue 22, D-22.3) take the
heights Pi3DET's own configs imply and its mean attitude; the older presets are unchanged.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Mapping, Tuple

import numpy as np

from .._validation import check_fraction, check_int, check_positive

__all__ = ["SensorConfig", "PRESETS", "sensor_preset"]

_FRAMES = ("level", "sensor")

_BEAM_LAYOUTS = ("uniform", "hdl64e")
_HDL64E_UPPER_BOTTOM = np.radians(-8.33)  # last beam of the HDL-64E upper block (1/3 deg spacing)
_HDL64E_LOWER_TOP = np.radians(-8.83)  # first beam of the lower block (about 1/2 deg spacing)


def _range(value: Any, name: str, *, lo: float = -np.inf, hi: float = np.inf) -> Tuple[float, float]:
    try:
        a, b = (float(v) for v in value)
    except Exception:
        raise TypeError(f"{name}: expected a (low, high) pair of numbers, got {value!r}") from None
    if not (np.isfinite(a) and np.isfinite(b)) or a > b or a < lo or b > hi:
        raise ValueError(f"{name}: expected finite low <= high within [{lo}, {hi}], got {value!r}")
    return a, b


@dataclass(frozen=True)
class SensorConfig:
    """A spinning LiDAR on a platform. Every field can be overridden (:func:`sensor_preset`).

    Beam directions are built in the sensor's own frame (elevation ``e``, azimuth ``a``:
    ``(cos e cos a, cos e sin a, sin e)``) and then tilted by the frame's attitude,
    ``R = Ry(pitch) Rx(roll)``; ``pitch > 0`` tilts the forward beams down. Points are returned in the
    gravity-aligned frame of :class:`~simfuse.synthetic.Scene`.

    >>> import numpy as np
    >>> s = SensorConfig(num_beams=4, fov_up=float(np.radians(3)), fov_down=float(np.radians(-3)))
    >>> s.name, np.degrees(s.beam_elevations).round(6).tolist()
    ('vehicle', [3.0, 1.0, -1.0, -3.0])
    >>> s.replace(dropout=0.0).dropout
    0.0
    """

    name: str = "vehicle"
    """Platform / preset name, copied to ``Scene.platform``."""
    height_range: Tuple[float, float] = (1.8, 1.8)
    """Sensor height above the ground (m), uniform per frame. Default: Pi3DET vehicle, roof mount
    ≈1.8 m; it also reproduces Pi3DET's −3.7° mean box elevation (docs/synthetic_world.md)."""
    mount_pitch_range: Tuple[float, float] = (0.0, 0.0)
    """Mount pitch (rad, > 0 = tilted down), uniform per frame, before jitter. Default level."""
    attitude_std: float = float(np.radians(np.sqrt(1.6)))
    """Std (rad) of the per-frame Gaussian roll and pitch jitter. Default: Pi3DET vehicle roll/pitch
    variance 1.6 deg² -> sqrt(1.6) = 1.26°."""
    num_beams: int = 64
    """Number of laser beams. Default: Ouster OS1-64 (Pi3DET, all platforms)."""
    fov_up: float = float(np.radians(22.5))
    """Elevation of the top beam (rad). Default: OS1-64 vertical FOV ±22.5° (spec sheet)."""
    fov_down: float = float(np.radians(-22.5))
    """Elevation of the bottom beam (rad). Default: OS1-64, −22.5°."""
    beam_layout: str = "uniform"
    """``"uniform"`` (beams evenly spaced from ``fov_up`` to ``fov_down``; OS1-64, HDL-32E) or
    ``"hdl64e"`` (two blocks of ``num_beams / 2``: ``fov_up`` … −8.33° and −8.83° … ``fov_down``,
    Velodyne HDL-64E S2 data sheet; KITTI's ground rings confirm the ~0.5° lower-block spacing)."""
    azimuth_steps: int = 1024
    """Firings per revolution. Default: OS1-64 1024 × 10 Hz mode (Pi3DET)."""
    range_noise_std: float = 0.02
    """Gaussian range noise std (m). Default: OS1-64 range precision ≈ ±1.5–5 cm (spec sheet),
    HDL-64E / HDL-32E accuracy < 2 cm; 2 cm for all presets."""
    dropout: float = 0.02
    """Probability that a return is lost at random. Default 2 %: our modelling choice (real
    sensors lose a few % to dark / specular surfaces); no published figure."""
    max_range: float = 120.0
    """Farthest return (m). Default: OS1-64 gen-1 spec 120 m (HDL-64E 120 m, HDL-32E 100 m)."""
    min_range: float = 0.8
    """Nearest return (m). Default: OS1-64 spec minimum range 0.8 m."""
    range_10pct: float = 40.0
    """Link budget: a return needs ``reflectivity * sqrt(|cos incidence|) >= 0.1 * (r / range_10pct)**2``,
    i.e. this is the range on a 10 % target at normal incidence (``inf`` disables it). Default:
    OS1-64 gen-1 spec "120 m @ 80 %, 40 m @ 10 %" (both fit the 1/r² law); HDL-64E "50 m pavement
    (10 %), 120 m cars (80 %)". The sqrt (rougher than Lambertian) fits KITTI 000008's ground extent."""
    frame: str = "level"
    """The frame of the scan and its boxes. ``"level"`` (default, docs/decisions.md D1): gravity-aligned,
    centred on the sensor; the attitude only turns the beams. ``"sensor"``: the sensor's own frame of
    that sweep (the level frame turned by its roll and pitch, mount pitch included), the frame
    Pi3DET's drone and quadruped frames come in (its ``convert_boxes_from_vir_to_n`` moves the labels
    from a level "virtual" frame into it): the ground tilts with the attitude, the boxes stay upright
    7-DoF with their centres and headings turned (D-22.31)."""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise TypeError(f"name: expected a non-empty str, got {self.name!r}")
        object.__setattr__(self, "height_range", _range(self.height_range, "height_range", lo=1e-3))
        object.__setattr__(self, "mount_pitch_range",
                           _range(self.mount_pitch_range, "mount_pitch_range", lo=-np.pi / 2, hi=np.pi / 2))
        object.__setattr__(self, "attitude_std", check_positive(self.attitude_std, "attitude_std", allow_zero=True))
        if self.attitude_std > np.radians(20):
            raise ValueError(f"attitude_std: expected <= 20 deg (in radians), got {self.attitude_std!r}")
        object.__setattr__(self, "num_beams", check_int(self.num_beams, "num_beams", minimum=1))
        object.__setattr__(self, "azimuth_steps", check_int(self.azimuth_steps, "azimuth_steps", minimum=1))
        for f in ("fov_up", "fov_down"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
                raise TypeError(f"{f}: expected a finite number (radians), got {v!r}")
            if abs(float(v)) > np.pi / 2:
                raise ValueError(f"{f}: expected an elevation in [-pi/2, pi/2] radians, got {v!r}")
            object.__setattr__(self, f, float(v))
        if self.fov_down > self.fov_up:
            raise ValueError(f"fov_down: expected <= fov_up ({self.fov_up!r}), got {self.fov_down!r}")
        if self.beam_layout not in _BEAM_LAYOUTS:
            raise ValueError(f"beam_layout: expected one of {_BEAM_LAYOUTS}, got {self.beam_layout!r}")
        if self.beam_layout == "hdl64e":
            if self.num_beams % 2 or self.num_beams < 4:
                raise ValueError(f"num_beams: the 'hdl64e' layout needs an even count >= 4, got {self.num_beams}")
            if not (self.fov_up > _HDL64E_UPPER_BOTTOM and self.fov_down < _HDL64E_LOWER_TOP):
                raise ValueError("fov_up/fov_down: the 'hdl64e' layout needs fov_up > -8.33 deg and "
                                 f"fov_down < -8.83 deg, got {np.degrees(self.fov_up):.2f}, "
                                 f"{np.degrees(self.fov_down):.2f} deg")
        object.__setattr__(self, "range_noise_std",
                           check_positive(self.range_noise_std, "range_noise_std", allow_zero=True))
        object.__setattr__(self, "dropout", check_fraction(self.dropout, "dropout"))
        if self.dropout >= 1.0:
            raise ValueError(f"dropout: expected a value in [0, 1), got {self.dropout!r}")
        object.__setattr__(self, "max_range", check_positive(self.max_range, "max_range"))
        object.__setattr__(self, "min_range", check_positive(self.min_range, "min_range", allow_zero=True))
        r10 = self.range_10pct
        if isinstance(r10, bool) or not isinstance(r10, (int, float, np.integer, np.floating)) or not r10 > 0:
            raise ValueError(f"range_10pct: expected a number > 0 (inf disables), got {r10!r}")
        object.__setattr__(self, "range_10pct", float(r10))
        if self.min_range >= self.max_range:
            raise ValueError(f"min_range: expected < max_range ({self.max_range}), got {self.min_range}")
        if self.frame not in _FRAMES:
            raise ValueError(f"frame: expected one of {_FRAMES}, got {self.frame!r}")

    @property
    def beam_elevations(self) -> np.ndarray:
        """(num_beams,) float64 — beam elevations in radians, top beam first."""
        n = self.num_beams
        if self.beam_layout == "hdl64e":
            h = n // 2
            return np.concatenate([np.linspace(self.fov_up, _HDL64E_UPPER_BOTTOM, h),
                                   np.linspace(_HDL64E_LOWER_TOP, self.fov_down, h)])
        if n == 1:
            return np.array([0.5 * (self.fov_up + self.fov_down)])
        return np.linspace(self.fov_up, self.fov_down, n)

    def replace(self, **overrides: Any) -> "SensorConfig":
        """A copy with some fields changed (validated); unknown fields raise ``TypeError``."""
        _check_fields(overrides)
        return dataclasses.replace(self, **overrides)


_FIELDS = tuple(f.name for f in dataclasses.fields(SensorConfig))


def _check_fields(overrides: Mapping[str, Any]) -> None:
    bad = sorted(set(overrides) - set(_FIELDS))
    if bad:
        raise TypeError(f"unknown SensorConfig field(s) {bad}; valid fields: {list(_FIELDS)}")


_DEG = np.pi / 180.0
_OS1 = dict(num_beams=64, fov_up=22.5 * _DEG, fov_down=-22.5 * _DEG, azimuth_steps=1024, max_range=120.0,
            min_range=0.8)

PRESETS: Mapping[str, SensorConfig] = MappingProxyType({
    # Pi3DET vehicle: OS1-64 on a car roof, ~1.8 m, near-level; roll/pitch variance 1.6 deg².
    "vehicle": SensorConfig(name="vehicle", height_range=(1.8, 1.8), attitude_std=np.sqrt(1.6) * _DEG, **_OS1),
    # Pi3DET quadruped: OS1-64 on a legged robot, ~0.7 m (0.77 m reproduces the +0.05 deg mean box
    # elevation on our world); roll/pitch variance 5.1 deg².
    "quadruped": SensorConfig(name="quadruped", height_range=(0.77, 0.77), attitude_std=np.sqrt(5.1) * _DEG,
                              **_OS1),
    # Pi3DET drone: OS1-64 on a low-flying drone; height uniform per frame; variance 3.5 deg².
    # 2.0-2.9 m (mean 2.45 m) reproduces Pi3DET's -6.0 deg mean box elevation on our world; the
    # 3-5 m first guessed would give about -8 ... -11 deg (docs/synthetic_world.md).
    "drone": SensorConfig(name="drone", height_range=(2.0, 2.9), attitude_std=np.sqrt(3.5) * _DEG, **_OS1),
    # Issue 22 (D-22.3): the platforms as Pi3DET's own numbers place them. Heights from Pi3DET's
    # ST3D configs (github:worldbench/Pi3DET tools/cfgs/DA/*: SHIFT_COOR lifts target drone
    # points 2.2 m vs the vehicle source's 1.5 m, quadruped 0.0 m vs 1.0 m), i.e. the drone
    # ~0.7 m above the vehicle's 1.8 m and the quadruped ~1.0 m below it; per-frame spread ours
    # (the altitude varies in Pi3DET's drone frames). Mount pitch = Pi3DET's mean
    # ego-motion angle (+1.10 / -1.72 deg, images/distributions.png; sign taken in our convention),
    # jitter = its variance (3.45 / 5.09 deg²).
    "drone_pi3det": SensorConfig(name="drone_pi3det", height_range=(1.8, 3.2),
                                 mount_pitch_range=(1.10 * _DEG, 1.10 * _DEG), attitude_std=np.sqrt(3.45) * _DEG,
                                 **_OS1),
    "quadruped_pi3det": SensorConfig(name="quadruped_pi3det", height_range=(0.7, 0.9),
                                     mount_pitch_range=(-1.72 * _DEG, -1.72 * _DEG),
                                     attitude_std=np.sqrt(5.09) * _DEG, **_OS1),
    # Stress case far beyond Pi3DET: 10-20 m high, OS1-64 pitched down 30-50 deg.
    "drone_high": SensorConfig(name="drone_high", height_range=(10.0, 20.0),
                               mount_pitch_range=(30 * _DEG, 50 * _DEG), attitude_std=np.sqrt(3.5) * _DEG,
                               **_OS1),
    # KITTI: Velodyne HDL-64E S2 at 1.73 m, +2 ... -24.8 deg in two blocks; ~0.18 deg azimuth
    # spacing measured in KITTI frame 000008 -> 2000 steps. Jitter borrowed from Pi3DET vehicle.
    "kitti_hdl64": SensorConfig(name="kitti_hdl64", height_range=(1.73, 1.73), attitude_std=np.sqrt(1.6) * _DEG,
                                num_beams=64, fov_up=2.0 * _DEG, fov_down=-24.8 * _DEG, beam_layout="hdl64e",
                                azimuth_steps=2000, max_range=120.0, min_range=0.9, range_10pct=50.0),
    # nuScenes: Velodyne HDL-32E at 1.84 m, +10.67 ... -30.67 deg uniform (1.33 deg), 20 Hz ->
    # ~1080 firings per revolution, 100 m data-sheet range (10 % range: no figure, OS1-64's 40 m).
    # Jitter borrowed from Pi3DET vehicle.
    "nuscenes_hdl32": SensorConfig(name="nuscenes_hdl32", height_range=(1.84, 1.84),
                                   attitude_std=np.sqrt(1.6) * _DEG, num_beams=32, fov_up=10.67 * _DEG,
                                   fov_down=-30.67 * _DEG, azimuth_steps=1080, max_range=100.0, min_range=1.0),
    # Waymo Open Dataset top LiDAR (Sun et al., CVPR 2020, Table 2): 64 beams, +2.4 ... -17.6 deg,
    # range truncated at 75 m; its range images are 64 x 2650 (azimuth 0.136 deg). Beams uniform
    # here (the real inclinations are per-vehicle calibration). 2.18 m above the ground: Waymo's
    # vehicle frame has the road near z = 0 (ST3D lifts KITTI points 1.6 m to match it,
    # SHIFT_COOR of da-waymo-kitti) and the top LiDAR sits on the roof of a minivan. 10 % range:
    # no figure, KITTI's. Jitter borrowed from Pi3DET vehicle.
    "waymo_top64": SensorConfig(name="waymo_top64", height_range=(2.18, 2.18), attitude_std=np.sqrt(1.6) * _DEG,
                                num_beams=64, fov_up=2.4 * _DEG, fov_down=-17.6 * _DEG, azimuth_steps=2650,
                                max_range=75.0, min_range=1.0, range_10pct=50.0),
})
"""Read-only mapping preset name -> :class:`SensorConfig` (docs/synthetic_world.md has the table)."""


def sensor_preset(name: str, **overrides: Any) -> SensorConfig:
    """The preset ``name`` with some fields overridden (validated), e.g.
    ``sensor_preset("drone", height_range=(4.0, 4.0), dropout=0.0)``.

    Unknown names raise ``ValueError`` and unknown fields ``TypeError``, both listing the valid ones.

    >>> s = sensor_preset("drone", height_range=(4.0, 4.0), dropout=0.0)
    >>> s.name, s.height_range, s.num_beams, s.dropout
    ('drone', (4.0, 4.0), 64, 0.0)
    """
    if not isinstance(name, str) or name not in PRESETS:
        raise ValueError(f"unknown sensor preset {name!r}; valid presets: {list(PRESETS)}")
    cfg = PRESETS[name]
    return cfg.replace(**overrides) if overrides else cfg
