"""Typed errors of the daemon. Each message tells the user what to do."""

from __future__ import annotations


class RobotdError(Exception):
    """Base of every error the CLI reports as a one-line message (exit 2)."""


class ConfigError(RobotdError):
    """A configuration file or option that is missing or invalid."""


class BackendError(RobotdError):
    """A backend failed to configure, activate, read or write."""


class CheckpointError(RobotdError):
    """A checkpoint that is corrupt, incomplete or does not fit the design."""
