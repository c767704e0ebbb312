"""The project's exceptions: one clear message naming the file, field or value at fault.

The CLI turns any :class:`TrajBackdoorError` into one line on stderr and exit status 2.
"""

from __future__ import annotations


class TrajBackdoorError(Exception):
    """Base class of every error the project raises on purpose."""


class DataError(TrajBackdoorError):
    """A dataset, map or source file is missing, corrupt or inconsistent."""


class ConfigError(TrajBackdoorError):
    """A configuration value or command-line option is invalid."""


class AttackError(TrajBackdoorError):
    """A trigger, response or poisoning request cannot be carried out."""


class ModelError(TrajBackdoorError):
    """A checkpoint or model input does not fit the model."""
