"""simfuse: repair target-domain pseudo labels for cross-platform LiDAR 3D object detection.

An implementation of SimFuse3D (Object Memory, Target Simulation, CMLR); every convention is
fixed in the project's method spec (method.md), cited by section in the docstrings.
"""

from ._version import __version__

__all__ = ["__version__"]
