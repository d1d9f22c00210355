"""``robotd teleop``: drive a robot from a gamepad (goals and E-stop over Zenoh)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from robotd.teleop import GoalLimits

HELP = "gamepad to goals and E-stop over Zenoh (evdev; record and replay event files)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", metavar="PATH", help="evdev device (default: the first gamepad found)")
    p.add_argument("--robot", default="r1", help="robot name: publishes on robotd/<robot>/goal and /estop")
    p.add_argument(
        "--connect", metavar="ENDPOINT", action="append",
        help="Zenoh endpoint of the daemon, repeatable (default tcp/127.0.0.1:7447)",
    )
    p.add_argument("--mapping", metavar="FILE|NAME", help="xbox, playstation, f710 or a TOML file (default: by device name)")
    p.add_argument("--rate", type=float, default=20.0, help="goals per second while enabled (default 20)")
    limits = p.add_mutually_exclusive_group()
    limits.add_argument("--policy", metavar="CKPT_DIR", type=Path, help="read goal_limits from CKPT_DIR/manifest.json")
    limits.add_argument("--max-speed", type=float, metavar="M", help="full-stick speed with turbo [m/s] (default 0.314)")
    p.add_argument("--max-yaw-rate", type=float, metavar="W", help="full-stick yaw rate with turbo [rad/s] (default 1.1)")
    p.add_argument("--record", metavar="FILE", type=Path, help="write the raw events as JSON lines")
    p.add_argument("--events", metavar="FILE", type=Path, help="replay an event file instead of a device")
    p.add_argument("--fast", action="store_true", help="with --events: replay as fast as possible")
    p.add_argument("--dry-run", action="store_true", help="print the goals instead of publishing them")
    p.add_argument("--json", action="store_true", help="with --dry-run: one JSON object per line")
    p.add_argument("--list-mappings", action="store_true", help="print the built-in mappings and exit")
    p.add_argument("--list-devices", action="store_true", help="print the input devices and which look like gamepads")


def _limits(args: argparse.Namespace) -> GoalLimits:
    from robotd.errors import ConfigError
    from robotd.teleop import DEFAULT_GOAL_LIMITS, GoalLimits, limits_from_checkpoint

    if args.policy is not None:
        if args.max_yaw_rate is not None:
            raise ConfigError("--policy reads both limits from the checkpoint: drop --max-yaw-rate")
        return limits_from_checkpoint(args.policy)
    speed = args.max_speed if args.max_speed is not None else DEFAULT_GOAL_LIMITS.max_speed
    yaw = args.max_yaw_rate if args.max_yaw_rate is not None else DEFAULT_GOAL_LIMITS.max_yaw_rate
    if not (speed > 0 and yaw > 0):
        raise ConfigError(f"--max-speed and --max-yaw-rate must be positive, got {speed} and {yaw}")
    return GoalLimits(speed, yaw)


def _list_mappings() -> int:
    from robotd.teleop import builtin_mapping_names, load_mapping
    from robotd.teleop.mapping import code_name

    for name in builtin_mapping_names():
        m = load_mapping(name)
        b = m.buttons
        keys = f"enable {code_name(b.enable, 'BTN')}, turbo {code_name(b.turbo, 'BTN') if b.turbo else '-'}, " \
            f"estop {code_name(b.estop, 'BTN')}, reset {'+'.join(code_name(r, 'BTN') for r in b.reset)}"
        print(f"{name:12} {m.description}\n{'':12} {keys}")
    return 0


def _list_devices() -> int:
    from robotd.teleop.device import describe_devices, list_event_devices, unreadable_hint

    devices = describe_devices(list_event_devices())
    for path, name, pad in devices:
        print(f"{path:22} {'gamepad' if pad else '-      '} {name}")
    if not devices:
        print("no readable input devices" + unreadable_hint())
    return 0


def run(args: argparse.Namespace) -> int:
    from robotd.teleop import TeleopConfig, run_teleop
    from robotd.teleop.publisher import JsonLinesSink, TextSink

    if args.list_mappings:
        return _list_mappings()
    if args.list_devices:
        return _list_devices()
    if args.fast and args.events is None:
        from robotd.errors import ConfigError

        raise ConfigError("--fast only applies to --events FILE")
    config = TeleopConfig(
        robot=args.robot,
        connect=tuple(args.connect or ("tcp/127.0.0.1:7447",)),
        device=args.device,
        mapping=args.mapping,
        rate=args.rate,
        limits=_limits(args),
        record=args.record,
        events=args.events,
        fast=args.fast,
    )
    log = logging.getLogger("robotd.teleop")
    if log.getEffectiveLevel() > logging.INFO:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("teleop: %(message)s"))
        log.addHandler(handler)
        log.setLevel(logging.INFO)
        log.propagate = False
    sink = (JsonLinesSink() if args.json else TextSink()) if args.dry_run else None
    stop = threading.Event()
    # Ctrl-C / systemctl stop end the loop cleanly, so a driven robot gets its zero goal
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    stats = run_teleop(config, stop, sink)
    log.info(
        "published %d goals (%d zero), %d E-stops, %d resets; device lost %d times",
        stats.goals, stats.zero_goals, stats.estops, stats.resets, stats.devices_lost,
    )
    return 0
