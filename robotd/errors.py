"""Typed errors of the daemon. Each message tells the user what to do."""

from __future__ import annotations

from modules_hw.errors import RobotdError

__all__ = ["RobotdError", "ConfigError", "BackendError"]


class ConfigError(RobotdError):
    """A configuration file or option that is missing or invalid."""


class BackendError(RobotdError):
    """A backend failed to configure, activate, read or write."""
