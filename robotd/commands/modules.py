"""``robotd modules``: emulated module agents of a design, with scripted and interactive unplug / plug.

``--backend can`` also puts the design's joints on a CAN bus as emulated
ODrive axes driven by PyBullet (:class:`robotd.can_hil.EmulatedRobot`), and
the agents announce those node ids, so ``robotd run`` with the can backend
on the same bus drives them. Unplugging a module takes it out of the
physics and off the bus as well.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
import threading
import time
from pathlib import Path
from typing import Any

HELP = "run emulated module agents for a design (announce over Zenoh; unplug and plug on schedule or command)"

_EVENT = re.compile(r"^(\d+)@(\d+(?:\.\d+)?)s?$")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--design", default="llllll", help="6-letter design name or JSON tree (default llllll)")
    p.add_argument("--robot", default="r1", help="robot name (default r1)")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="daemon endpoint to connect to (default tcp/127.0.0.1:7447); repeatable")
    p.add_argument("--lease-ms", type=int, default=None, help="link lease the agents declare [ms] (default 500)")
    p.add_argument("--unplug", action="append", default=[], metavar="PORT@Ts", help="unplug the module on PORT at T s")
    p.add_argument("--plug", action="append", default=[], metavar="PORT@Ts", help="plug the module on PORT back at T s")
    p.add_argument("--duration", type=float, default=None, help="exit after this many seconds (default: run until EOF)")
    p.add_argument("--wait", type=float, default=float("inf"),
                   help="seconds to wait for the daemon to come up (default: forever)")
    p.add_argument("--backend", choices=("none", "can"), default="none",
                   help="can: also run emulated ODrive axes + PyBullet physics on a CAN bus (default none)")
    p.add_argument("--can-interface", default="socketcan",
                   help="python-can interface of the emulated axes (default socketcan; virtual: in-process only)")
    p.add_argument("--can-channel", default="vcan0", help="CAN channel of the emulated axes (default vcan0)")
    p.add_argument("--can-watchdog", type=float, default=0.3, metavar="SECONDS",
                   help="watchdog of the emulated drives: idle without a command for this long (default 0.3; 0: off)")
    p.add_argument("--calib-dir", type=Path, default=None, metavar="DIR",
                   help="emulate drives with random encoder zeros and directions and write their factory "
                        "calibration here (give the daemon the same calibration_dir); default: identity drives")


def _schedule(items: list[str], action: str) -> list[tuple[float, str, int]]:
    from robotd.errors import ConfigError

    out = []
    for item in items:
        m = _EVENT.match(item.strip())
        if not m:
            raise ConfigError(f"--{action} {item!r}: write PORT@SECONDS, e.g. 2@5s")
        out.append((float(m.group(2)), action, int(m.group(1))))
    return out


def run(args: argparse.Namespace) -> int:
    from modules_hw.agent import EmulatedModules, descriptors_for
    from modules_hw.design import Design
    from robotd.zenoh_config import DEFAULT_MODULE_LEASE_MS, client_config

    design = Design.parse(args.design)
    endpoints = args.connect or ["tcp/127.0.0.1:7447"]
    lease = args.lease_ms or DEFAULT_MODULE_LEASE_MS
    plan = sorted(_schedule(args.unplug, "unplug") + _schedule(args.plug, "plug"))
    descriptors = descriptors_for(design, args.robot)
    hardware = _can_hardware(args, design) if args.backend == "can" else None
    if hardware is not None:
        descriptors = [dataclasses.replace(d, transport=hardware.full_transports.get(d.uid, {}))
                       for d in descriptors]
    modules = EmulatedModules(descriptors, lambda: client_config(endpoints, lease_ms=lease), wait=args.wait)
    try:
        with modules:
            print(f"robotd modules: {len(modules.descriptors)} modules of {design.label()} for robot {args.robot!r} "
                  f"announced to {', '.join(endpoints)}; commands: unplug PORT, plug PORT, list, quit", flush=True)
            stop = threading.Event()
            threading.Thread(target=_stdin, args=(modules, stop, hardware), daemon=True).start()
            _run_plan(modules, plan, stop, args.duration, hardware)
    finally:
        if hardware is not None:
            hardware.close()
    return 0


def _can_hardware(args: argparse.Namespace, design: Any) -> Any:
    """Emulated ODrive axes + IMU + PyBullet for ``design`` on ``--can-channel``, running."""
    import can

    from modules_hw.odrive_emulator import EmulatorConfig
    from robotd.can_hil import EmulatedRobot, HilConfig, announced_design
    from robotd.errors import ConfigError

    if args.can_watchdog < 0:
        raise ConfigError(f"--can-watchdog must be 0 (off) or positive seconds, not {args.can_watchdog}")
    config = HilConfig(interface=args.can_interface, hardware_seed=0 if args.calib_dir is not None else None,
                       emulator=EmulatorConfig(watchdog_timeout_s=args.can_watchdog))
    try:
        robot = EmulatedRobot(announced_design(design, args.robot), args.can_channel, config=config,
                              calibration_dir=args.calib_dir)
    except (can.CanError, OSError, ValueError) as exc:
        raise ConfigError(
            f"cannot put the emulated axes on {args.can_interface}:{args.can_channel}: {exc}; for a virtual "
            f"SocketCAN bus: sudo ip link add dev {args.can_channel} type vcan && sudo ip link set up {args.can_channel}"
        ) from exc
    robot.start()
    calib = (f"factory calibration in {args.calib_dir}" if args.calib_dir is not None
             else "identity drives (the daemon needs allow_uncalibrated = true, or use --calib-dir)")
    print(f"robotd modules: emulated ODrive axes on {args.can_interface}:{args.can_channel}, {calib}", flush=True)
    return robot


def _follow(modules: Any, hardware: Any) -> None:
    """Rebuild the emulated physics for the modules still plugged (and reachable from the body)."""
    if hardware is None:
        return
    from modules_hw.design import Design

    plugged = set(modules.plugged)
    present = [d for d in modules.descriptors.values() if _attached(d.uid, modules.descriptors, plugged)]
    if not present:
        print("robotd modules: no body plugged; the emulated physics keeps the last design", flush=True)
        return
    with _PHYSICS_LOCK:
        hardware.set_design(Design.from_modules([d.node() for d in present], hardware.full_design.catalog))


_PHYSICS_LOCK = threading.Lock()
"""Plan and stdin threads both rebuild the physics."""


def _attached(uid: str | None, descriptors: dict[str, Any], plugged: set[str]) -> bool:
    """Plugged, and so is every module between it and the body."""
    while uid is not None:
        if uid not in plugged:
            return False
        uid = descriptors[uid].parent
    return True


def _apply(modules: object, action: str, port: int, hardware: Any = None) -> None:
    from modules_hw.agent import EmulatedModules

    assert isinstance(modules, EmulatedModules)
    try:
        uid = modules.uid_on_port(port)
    except KeyError as exc:
        print(f"robotd modules: {exc.args[0]}", flush=True)
        return
    (modules.unplug if action == "unplug" else modules.plug)(uid)
    _follow(modules, hardware)
    print(f"robotd modules: {action} {uid} (port {port}); plugged: {', '.join(modules.plugged)}", flush=True)


def _run_plan(modules: object, plan: list[tuple[float, str, int]], stop: threading.Event,
              duration: float | None, hardware: Any = None) -> None:
    start = time.monotonic()
    while not stop.is_set():
        now = time.monotonic() - start
        while plan and plan[0][0] <= now:
            _, action, port = plan.pop(0)
            _apply(modules, action, port, hardware)
        if duration is not None and now >= duration:
            return
        stop.wait(0.02)


def _stdin(modules: object, stop: threading.Event, hardware: Any = None) -> None:
    for line in sys.stdin:
        words = line.split()
        if not words:
            continue
        if words[0] in ("quit", "exit"):
            break
        if words[0] == "list":
            print(f"robotd modules: plugged: {', '.join(modules.plugged)}", flush=True)  # type: ignore[attr-defined]
        elif words[0] in ("unplug", "plug") and len(words) == 2 and words[1].isdigit():
            _apply(modules, words[0], int(words[1]), hardware)
        else:
            print(f"robotd modules: unknown command {line.strip()!r}; use unplug PORT, plug PORT, list, quit",
                  flush=True)
    stop.set()
