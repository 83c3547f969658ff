"""Exceptions raised by the networks package.

Every error is a ``ValueError`` subclass whose message states what was expected and what
was got. Bad point clouds passed to networks or pipelines raise
:class:`defgoal_sys.ops.errors.PointCloudError` (also a ``ValueError``), re-exported here
for convenience.
"""

from __future__ import annotations

from defgoal_sys.ops.errors import PointCloudError

__all__ = ["CheckpointError", "ConfigError", "NetInputError", "PointCloudError"]


class ConfigError(ValueError):
    """A network or training configuration value is invalid (type, range or consistency)."""


class CheckpointError(ValueError):
    """A checkpoint file is unreadable, corrupt, of the wrong kind or of the wrong schema."""


class NetInputError(ValueError):
    """A non-cloud network or pipeline input (labels, actions, batch dicts) is invalid."""
