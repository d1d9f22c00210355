"""``robotd run --config FILE``: the on-robot daemon."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from pathlib import Path
from typing import Any

HELP = "run the daemon on the robot with a TOML config (see configs/robot.example.toml)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, required=True, help="TOML config file")
    p.add_argument("--rerun-save", type=Path, metavar="FILE.rrd", help="also write telemetry to this file")
    p.add_argument("--rerun-connect", metavar="URL", help="also stream telemetry to this viewer")
    p.add_argument("--rerun-serve", action="store_true", help="also serve telemetry over gRPC")
    p.add_argument("--can-log", type=Path, metavar="FILE.log",
                   help="write every CAN frame sent and received to this candump log (can backend only)")
    p.add_argument("--max-seconds", type=float, default=None, help="stop after this long (tests)")


def backend_options(name: str, options: dict[str, Any], can_log: Path | None) -> dict[str, Any]:
    """The backend's options with ``--can-log`` added; ConfigError for a backend other than can."""
    from robotd.errors import ConfigError

    if can_log is None:
        return dict(options)
    if name != "can":
        raise ConfigError(f"--can-log needs the can backend; this config's backend is {name!r}")
    return {**options, "can_log": str(can_log)}


def _check_world(backend: Any, policy: Any) -> None:
    """Warn when a simulated backend's contacts are not those the policy was trained with."""
    from robotd.policy_source import training_world

    world = getattr(backend, "config", None)
    if backend.name != "sim" or world is None:
        return
    trained = training_world(policy)
    if world.describe() != trained.describe():
        logging.getLogger("robotd").warning(
            "the sim backend simulates %s but the policy was trained with %s; set [backend.options] "
            "contact_stiffness / contact_damping to match", world.describe(), trained.describe())


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import logging

    from robotd.backends import create_backend
    from robotd.config import load_config
    from robotd.daemon import Daemon
    from robotd.policy_source import load_policy_source
    from robotd.telemetry import Telemetry

    config = load_config(args.config)
    tele = config.telemetry
    overrides = {"save": args.rerun_save, "connect": args.rerun_connect, "serve": args.rerun_serve or None}
    tele = dataclasses.replace(tele, **{k: v for k, v in overrides.items() if v is not None})
    options = backend_options(config.backend.name, config.backend.options, args.can_log)
    policy = load_policy_source(config.policy)
    backend = create_backend(config.backend.name, options)
    _check_world(backend, policy)
    telemetry = Telemetry(tele) if tele.enabled else None
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if args.max_seconds is not None:
        timer = threading.Timer(args.max_seconds, stop.set)
        timer.daemon = True
        timer.start()
    hold = config.daemon.control.heading_hold_gain(policy)
    held = f"{hold:g} /s" + config.daemon.control.heading_turn_cap_described(policy) if hold else "off"
    logging.getLogger("robotd").warning(
        "robotd run: robot %r, backend %s, %s, heading hold %s, listening on %s",
        config.daemon.robot, config.backend.name, policy.description, held,
        ", ".join(config.daemon.zenoh.listen),
    )
    try:
        with Daemon(config.daemon, backend, policy, telemetry) as daemon:
            daemon.run(stop)
    finally:
        if telemetry is not None:
            telemetry.close()
    return 0
