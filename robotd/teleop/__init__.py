"""Gamepad teleoperation: evdev gamepad -> goals and E-stop over Zenoh.

``run_teleop(TeleopConfig(...), stop_event)`` runs the loop (``robotd
teleop`` and ``robotd demo --gamepad`` use it). The decisions live in the
pure state machine :class:`TeleopCore`; mappings for common pads are TOML
files in ``robotd/teleop/mappings``.
"""

from robotd.teleop.core import DEFAULT_GOAL_LIMITS, GoalLimits, TeleopCore, deadzone_1d, deadzone_2d
from robotd.teleop.mapping import AxisRange, Mapping, builtin_mapping_names, load_mapping
from robotd.teleop.runner import TeleopConfig, TeleopStats, TeleopThread, limits_from_checkpoint, run_teleop

__all__ = [
    "DEFAULT_GOAL_LIMITS",
    "GoalLimits",
    "TeleopCore",
    "deadzone_1d",
    "deadzone_2d",
    "AxisRange",
    "Mapping",
    "builtin_mapping_names",
    "load_mapping",
    "TeleopConfig",
    "TeleopStats",
    "TeleopThread",
    "limits_from_checkpoint",
    "run_teleop",
]
