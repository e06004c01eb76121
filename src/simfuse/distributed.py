"""Deprecated location (removed in 0.3): this module moved to :mod:`simfuse.repair.distributed` (issue 10's one-subpackage-per-concept
layout). Importing it still works and gives the same objects; it warns once so callers can move."""

import warnings as _warnings

from .repair.distributed import *  # noqa: F401,F403
from .repair.distributed import __all__  # noqa: F401

_warnings.warn("simfuse.distributed moved to simfuse.repair.distributed; import it from there (this path is removed in 0.3)", DeprecationWarning, stacklevel=2)
