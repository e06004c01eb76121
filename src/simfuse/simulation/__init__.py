"""Target Simulation: pose a retrieved source object as the target sensor would have seen it.

docs/method.md §3 steps 1-8 (paper §III-C). Given a target pseudo box, its crop and a source entry of
the Object Memory, :func:`simulate_target` returns the aligned, view-filtered, cropped source
points and the replacement box. The scan-level replacement (step 9, Eq. 6) lives in
:mod:`simfuse.repair`.

Conventions: angles in radians (docs/method.md §1); azimuth ``atan2(v_y, v_x)``, elevation
``atan2(v_z, hypot(v_x, v_y))``; angle differences wrapped to ``(-pi, pi]``.

The implementation lives by concern in private modules: :mod:`._config` (settings, presets, the
result), :mod:`._viewpoint` (angles, steps 1-3 and 6), :mod:`._pose` (steps 4-8),
:mod:`._resample` (faithful resampling onto the target's rays) and :mod:`.view_filters`.
"""

from __future__ import annotations

from .._angles import wrap_angle
from ._config import SIMULATION_PRESETS, SimulatedObject, SimulationConfig, simulation_preset
from ._resample import Resample, ScanRays, resample_to_scan, scan_rays
from ._pose import _simulate, simulate_target
from ._viewpoint import (azimuth, box_angular_extent, elevation, pseudo_heading_turn, replacement_dims,
                         viewpoint_angles)

__all__ = [
    "SimulationConfig",
    "SIMULATION_PRESETS",
    "simulation_preset",
    "SimulatedObject",
    "simulate_target",
    "viewpoint_angles",
    "pseudo_heading_turn",
    "replacement_dims",
    "wrap_angle",
    "azimuth",
    "elevation",
    "Resample",
    "ScanRays",
    "scan_rays",
    "resample_to_scan",
    "box_angular_extent",
]
