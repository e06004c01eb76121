"""Deprecated location (removed in 0.3): this module moved to :mod:`simfuse.simulation.view_filters` (issue 10's one-subpackage-per-concept
layout). Importing it still works and gives the same objects; it warns once so callers can move."""

import warnings as _warnings

from .simulation.view_filters import *  # noqa: F401,F403
from .simulation.view_filters import __all__  # noqa: F401

_warnings.warn("simfuse.view_filters moved to simfuse.simulation.view_filters; import it from there (this path is removed in 0.3)", DeprecationWarning, stacklevel=2)
