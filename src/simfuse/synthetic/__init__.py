"""A ray-casting synthetic LiDAR world with several sensing platforms (vehicle, quadruped, drone,
KITTI-like, nuScenes-like), and a teacher emulator that turns its ground truth into pseudo labels.

Every later test and benchmark of simfuse runs on this world; see docs/synthetic_world.md.
"""

from .scene import Scene

__all__ = ["Scene"]
