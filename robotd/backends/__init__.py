"""Backends by name: a registry from name to ``module:Class``, imported only when used.

Third parties add backends through the ``robotd.backends`` entry-point
group; adding one never edits the control loop.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from importlib.metadata import entry_points
from typing import Any

from modules_hw.backend import Backend
from robotd.errors import ConfigError

BACKENDS: dict[str, str] = {
    "fake": "robotd.backends.fake:FakeBackend",
    "sim": "sim_backend.backend:SimBackend",
    "can": "robotd.backends.can:CanBackend",
}
"""Built-in backends: name -> ``module:Class``."""


def available() -> dict[str, str]:
    """Built-in backends plus those registered by installed packages."""
    found = dict(BACKENDS)
    for ep in entry_points(group="robotd.backends"):
        found.setdefault(ep.name, ep.value)
    return found


def backend_class(name: str) -> type[Backend]:
    known = available()
    if name not in known:
        raise ConfigError(f"unknown backend {name!r}; available: {', '.join(sorted(known))}")
    module_name, _, class_name = known[name].partition(":")
    cls = getattr(importlib.import_module(module_name), class_name)
    if not (isinstance(cls, type) and issubclass(cls, Backend)):
        raise ConfigError(f"backend {name!r} ({known[name]}) is not a Backend subclass")
    return cls


def create_backend(name: str, options: Mapping[str, Any] | None = None) -> Backend:
    """Instantiate backend ``name`` with keyword ``options`` from the config."""
    cls = backend_class(name)
    try:
        return cls(**dict(options or {}))
    except TypeError as exc:
        raise ConfigError(f"backend {name!r}: bad options {dict(options or {})}: {exc}") from exc
