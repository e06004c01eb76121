"""A ray-casting synthetic LiDAR world with several sensing platforms (vehicle, quadruped, drone,
KITTI-like, nuScenes-like), and a teacher emulator that turns its ground truth into pseudo labels.

Every later test and benchmark of simfuse runs on this world; see docs/synthetic_world.md.
"""

from .scene import Scene
from .sensors import PRESETS, SensorConfig, sensor_preset
from .world import (
    VISIBLE_MIN_POINTS,
    ElevationStats,
    WorldConfig,
    beam_directions,
    elevation_stats,
    generate_scene,
    generate_scene_from_boxes,
    generate_scenes,
)
from .teacher import PseudoLabels, TeacherConfig, emulate_teacher

__all__ = ["Scene", "SensorConfig", "PRESETS", "sensor_preset", "WorldConfig", "generate_scene",
           "generate_scenes", "generate_scene_from_boxes", "beam_directions", "elevation_stats",
           "ElevationStats", "VISIBLE_MIN_POINTS",
           "TeacherConfig", "PseudoLabels", "emulate_teacher"]
