"""The daemon's TOML configuration (``robotd run --config FILE``).

One explicit file; nothing is merged in from the home directory. Unknown
keys are errors. See ``configs/robot.example.toml`` for every key::

    robot = "r1"
    [zenoh]      mode, listen, connect, multicast_scouting
    [backend]    name, and [backend.options] passed to the backend
    [policy]     path (absent: the shipped policy)
    [control]    goal_timeout, velocity_scale, torque_scale, heading_hold, heading_turn_cap
    [daemon]     status_period, settle, query_timeout
    [telemetry]  save, connect, serve, queue_size
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from modules_hw.descriptor import UID_PATTERN
from robotd.control import ControlSettings
from robotd.daemon import DaemonSettings
from robotd.errors import ConfigError
from robotd.telemetry import TelemetrySettings
from robotd.zenoh_config import ZenohSettings

__all__ = ["BackendSettings", "RobotConfig", "load_config", "parse_config"]


@dataclass(frozen=True)
class BackendSettings:
    """Which backend drives the joints."""

    name: str = "can"
    """Backend name in the registry (``can``, ``sim``, ``fake`` or an installed plug-in)."""
    options: dict[str, Any] = field(default_factory=dict)
    """Keyword options for the backend's constructor (e.g. CAN interface and channel)."""


@dataclass(frozen=True)
class RobotConfig:
    """The whole configuration of one robot's daemon."""

    daemon: DaemonSettings
    """Robot name, Zenoh, control-loop and discovery settings."""
    backend: BackendSettings
    """The backend and its options."""
    policy: Path | None
    """Checkpoint directory; None: the policy shipped with the package."""
    telemetry: TelemetrySettings
    """Rerun sinks."""


def load_config(path: Path) -> RobotConfig:
    """Read and validate ``path``; ConfigError says what is wrong and where."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read config {path}: {exc.strerror}; give an existing file") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config {path} is not valid TOML: {exc}") from exc
    return parse_config(data, base=Path(path).parent)


def parse_config(data: dict[str, Any], base: Path = Path(".")) -> RobotConfig:
    """Build a RobotConfig from decoded TOML; relative paths are resolved against ``base``."""
    _only(data, {"robot", "zenoh", "backend", "policy", "control", "daemon", "telemetry"}, "")
    robot = data.get("robot", "r1")
    if not isinstance(robot, str) or not UID_PATTERN.match(robot):
        raise ConfigError(f"config: robot must be a name of letters, digits, '_', '.', '-', got {robot!r}")
    zenoh = _section(ZenohSettings, data.get("zenoh", {}), "zenoh", tuples=("listen", "connect"))
    control = _section(ControlSettings, data.get("control", {}), "control")
    daemon = _section(DaemonSettings, data.get("daemon", {}), "daemon",
                      fixed={"robot": robot, "zenoh": zenoh, "control": control})
    backend = _section(BackendSettings, data.get("backend", {}), "backend")
    if not isinstance(backend.options, dict):
        raise ConfigError("config [backend] options must be a table")
    policy_data = data.get("policy", {})
    _only(policy_data, {"path"}, "policy")
    policy = _path(policy_data.get("path"), base, "policy.path")
    tele = dict(data.get("telemetry", {}))
    if "save" in tele:
        tele["save"] = _path(tele["save"], base, "telemetry.save")
    telemetry = _section(TelemetrySettings, tele, "telemetry")
    return RobotConfig(daemon, backend, policy, telemetry)


def _only(data: Any, allowed: set[str], where: str) -> None:
    if not isinstance(data, dict):
        raise ConfigError(f"config [{where}] must be a table")
    unknown = sorted(set(data) - allowed)
    if unknown:
        name = f"{where}.{unknown[0]}" if where else unknown[0]
        raise ConfigError(f"config: unknown key {name!r}; allowed: {', '.join(sorted(allowed))}")


def _section(cls: Any, data: Any, where: str, *, tuples: tuple[str, ...] = (),
             fixed: dict[str, Any] | None = None) -> Any:
    fixed = fixed or {}
    allowed = {f.name for f in dataclasses.fields(cls)} - set(fixed)
    _only(data, allowed, where)
    values = dict(data)
    for key in tuples:
        if key in values:
            if not isinstance(values[key], list) or not all(isinstance(v, str) for v in values[key]):
                raise ConfigError(f"config: {where}.{key} must be a list of strings")
            values[key] = tuple(values[key])
    defaults = {f.name: f for f in dataclasses.fields(cls)}
    for key, value in values.items():
        _check_type(where, key, value, defaults[key])
    try:
        return cls(**values, **fixed)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"config [{where}]: {exc}") from exc


def _check_type(where: str, key: str, value: Any, f: dataclasses.Field[Any]) -> None:
    default = f.default if f.default is not dataclasses.MISSING else None
    if default is None or isinstance(default, tuple):
        return
    kind = type(default)
    ok = isinstance(value, kind) or (kind is float and isinstance(value, int) and not isinstance(value, bool))
    if not ok or (kind is int and isinstance(value, bool)):
        raise ConfigError(f"config: {where}.{key} must be a {kind.__name__}, got {value!r}")


def _path(value: Any, base: Path, name: str) -> Path | None:
    if value is None:
        return None
    if not isinstance(value, str) or not value:
        raise ConfigError(f"config: {name} must be a path string, got {value!r}")
    path = Path(value).expanduser()
    return path if path.is_absolute() else base / path
