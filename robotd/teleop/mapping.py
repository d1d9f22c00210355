"""Gamepad mappings: which axes and buttons drive which goal, as TOML data.

A mapping file names evdev codes (``ABS_Y``, ``BTN_TL``, ...) for the three
goal axes and the control buttons, the deadzone and the speed scale of the
normal (not turbo) mode. The built-in mappings live in
``robotd/teleop/mappings/*.toml``; ``--mapping`` takes one of their names or
the path of a file of the same form.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from evdev import ecodes

from robotd.errors import ConfigError

__all__ = [
    "AxisRange",
    "AxisSpec",
    "ButtonSpec",
    "Mapping",
    "builtin_mapping_names",
    "load_mapping",
    "mapping_for_device",
    "code_name",
]


@dataclass(frozen=True)
class AxisRange:
    """Raw range of an absolute axis (from the device's absinfo or a mapping)."""

    min: int
    """Smallest raw value."""
    max: int
    """Largest raw value."""
    flat: int = 0
    """Raw half-width around the centre the driver reports as noise (absinfo ``flat``)."""

    def __post_init__(self) -> None:
        if self.max <= self.min:
            raise ConfigError(f"axis range needs max > min, got min={self.min} max={self.max}")

    def normalise(self, raw: int) -> float:
        """Raw value -> [-1, 1], centre of the range at 0, clipped at the ends.

        The two middle values of an even-sized range (0 and -1 of -32768..32767)
        both read as exactly 0, so a stick at rest gives no sideways residue.
        """
        centre = 0.5 * (self.min + self.max)
        half = 0.5 * (self.max - self.min)
        offset = raw - centre
        if abs(offset) <= 0.5:
            return 0.0
        return max(-1.0, min(1.0, offset / half))

    @property
    def flat_fraction(self) -> float:
        """``flat`` as a fraction of the half range."""
        return self.flat / (0.5 * (self.max - self.min))


@dataclass(frozen=True)
class AxisSpec:
    """One goal axis: the evdev code it reads and its sign."""

    code: int
    """evdev ABS_* code."""
    invert: bool = False
    """Negate the normalised value (evdev's stick up / left is negative)."""


@dataclass(frozen=True)
class ButtonSpec:
    """The control buttons, as evdev BTN_* codes."""

    enable: int
    """Deadman: goals move the robot only while this is held."""
    estop: int
    """Pressing it publishes E-stop (engage)."""
    reset: tuple[int, ...]
    """Holding all of these together publishes an E-stop reset."""
    turbo: int | None = None
    """Held with enable: goals scale to the full limits instead of ``normal_scale``."""


@dataclass(frozen=True)
class Mapping:
    """A complete gamepad mapping."""

    name: str
    """Short name (``--mapping NAME``)."""
    description: str
    """What pads and drivers it is for."""
    vx: AxisSpec
    """Forward velocity axis."""
    vy: AxisSpec
    """Leftward velocity axis."""
    wz: AxisSpec
    """Yaw rate axis (counter-clockwise positive)."""
    buttons: ButtonSpec
    """Deadman, turbo, E-stop and reset buttons."""
    deadzone: float = 0.1
    """Radial deadzone of the sticks as a fraction of full deflection, rescaled so there is no jump."""
    normal_scale: float = 0.5
    """Fraction of the goal limits reached at full deflection without turbo."""
    match: tuple[str, ...] = ()
    """Substrings of device names this mapping is picked for automatically (case-insensitive)."""
    exclude: tuple[str, ...] = ()
    """Substrings of device names that rule this mapping out even when ``match`` fits."""
    absinfo: tuple[tuple[int, AxisRange], ...] = ()
    """Axis ranges for replaying files without absinfo: (code, range) pairs."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.deadzone < 1.0:
            raise ConfigError(f"mapping {self.name!r}: deadzone must be in [0, 1), got {self.deadzone}")
        if not 0.0 < self.normal_scale <= 1.0:
            raise ConfigError(f"mapping {self.name!r}: normal_scale must be in (0, 1], got {self.normal_scale}")

    @property
    def axis_codes(self) -> tuple[int, ...]:
        """The ABS codes this mapping reads."""
        return (self.vx.code, self.vy.code, self.wz.code)

    def default_ranges(self) -> dict[int, AxisRange]:
        """The mapping's fallback axis ranges by code."""
        return dict(self.absinfo)


def code_name(code: int, kind: str = "ABS") -> str:
    """The evdev name of a code (first alias), e.g. 1 -> ``ABS_Y``."""
    table: dict[int, Any] = ecodes.ABS if kind == "ABS" else ecodes.BTN
    name = table.get(code) or ecodes.KEY.get(code)
    if name is None:
        return str(code)
    if isinstance(name, str):
        return name
    compass = [n for n in name if n.split("_")[-1] in ("SOUTH", "EAST", "NORTH", "WEST")]
    return compass[0] if compass else str(name[-1])


def _code(name: Any, prefix: tuple[str, ...], where: str) -> int:
    if not isinstance(name, str) or not name.startswith(prefix) or name not in ecodes.ecodes:
        raise ConfigError(f"{where}: {name!r} is not an evdev code starting with {'/'.join(prefix)}")
    return int(ecodes.ecodes[name])


def _table(data: dict[str, Any], key: str, where: str) -> dict[str, Any]:
    value = data.get(key)
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: missing table [{key}]")
    return value


def _axis(axes: dict[str, Any], key: str, where: str) -> AxisSpec:
    spec = axes.get(key)
    if not isinstance(spec, dict):
        raise ConfigError(f"{where}: [axes] needs {key} = {{ code = \"ABS_...\", invert = true|false }}")
    return AxisSpec(_code(spec.get("code"), ("ABS_",), f"{where} axes.{key}"), bool(spec.get("invert", False)))


def _buttons(data: dict[str, Any], where: str) -> ButtonSpec:
    b = _table(data, "buttons", where)
    btn = ("BTN_", "KEY_")
    reset = b.get("reset")
    if not isinstance(reset, list) or not reset:
        raise ConfigError(f"{where}: buttons.reset must be a non-empty list of button names")
    turbo = b.get("turbo")
    return ButtonSpec(
        enable=_code(b.get("enable"), btn, f"{where} buttons.enable"),
        estop=_code(b.get("estop"), btn, f"{where} buttons.estop"),
        reset=tuple(_code(r, btn, f"{where} buttons.reset") for r in reset),
        turbo=None if turbo is None else _code(turbo, btn, f"{where} buttons.turbo"),
    )


def _absinfo(data: dict[str, Any], where: str) -> tuple[tuple[int, AxisRange], ...]:
    out = []
    for name, spec in dict(data.get("absinfo") or {}).items():
        if not isinstance(spec, dict):
            raise ConfigError(f"{where}: absinfo.{name} must be a table {{ min, max, flat }}")
        rng = AxisRange(int(spec["min"]), int(spec["max"]), int(spec.get("flat", 0)))
        out.append((_code(name, ("ABS_",), f"{where} absinfo"), rng))
    return tuple(out)


def mapping_from_dict(data: dict[str, Any], where: str) -> Mapping:
    """Build a :class:`Mapping` from parsed TOML; ``where`` names the source in errors."""
    axes = _table(data, "axes", where)
    try:
        return Mapping(
            name=str(data.get("name", Path(where).stem)),
            description=str(data.get("description", "")),
            vx=_axis(axes, "vx", where),
            vy=_axis(axes, "vy", where),
            wz=_axis(axes, "wz", where),
            buttons=_buttons(data, where),
            deadzone=float(data.get("deadzone", 0.1)),
            normal_scale=float(data.get("normal_scale", 0.5)),
            match=tuple(str(m) for m in data.get("match", ())),
            exclude=tuple(str(m) for m in data.get("exclude", ())),
            absinfo=_absinfo(data, where),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: invalid mapping ({exc})") from exc


def _builtin_dir() -> Any:
    return resources.files("robotd.teleop") / "mappings"


def builtin_mapping_names() -> list[str]:
    """Names of the mappings shipped with the package."""
    return sorted(p.name.removesuffix(".toml") for p in _builtin_dir().iterdir() if p.name.endswith(".toml"))


def load_mapping(name_or_path: str) -> Mapping:
    """A built-in mapping by name, or a TOML file by path."""
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ConfigError(f"mapping file {path} does not exist")
        text, where = path.read_text(), str(path)
    elif name_or_path in builtin_mapping_names():
        text, where = (_builtin_dir() / f"{name_or_path}.toml").read_text(), f"mapping {name_or_path}"
    else:
        names = ", ".join(builtin_mapping_names())
        raise ConfigError(f"unknown mapping {name_or_path!r}: use one of {names} or the path of a .toml file")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML ({exc})") from exc
    return mapping_from_dict(data, where)


def mapping_for_device(device_name: str, default: str = "xbox") -> Mapping:
    """The built-in mapping whose ``match`` substrings fit a device name, else ``default``."""
    lowered = device_name.lower()
    for name in builtin_mapping_names():
        mapping = load_mapping(name)
        fits = any(m.lower() in lowered for m in mapping.match)
        if fits and not any(x.lower() in lowered for x in mapping.exclude):
            return mapping
    return load_mapping(default)
