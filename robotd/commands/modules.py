"""``robotd modules``: emulated module agents of a design, with scripted and interactive unplug / plug."""

from __future__ import annotations

import argparse
import re
import sys
import threading
import time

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
    modules = EmulatedModules(descriptors_for(design, args.robot), lambda: client_config(endpoints, lease_ms=lease),
                              wait=args.wait)
    with modules:
        print(f"robotd modules: {len(modules.descriptors)} modules of {design.label()} for robot {args.robot!r} "
              f"announced to {', '.join(endpoints)}; commands: unplug PORT, plug PORT, list, quit", flush=True)
        stop = threading.Event()
        threading.Thread(target=_stdin, args=(modules, stop), daemon=True).start()
        _run_plan(modules, plan, stop, args.duration)
    return 0


def _apply(modules: object, action: str, port: int) -> None:
    from modules_hw.agent import EmulatedModules

    assert isinstance(modules, EmulatedModules)
    try:
        uid = modules.uid_on_port(port)
    except KeyError as exc:
        print(f"robotd modules: {exc.args[0]}", flush=True)
        return
    (modules.unplug if action == "unplug" else modules.plug)(uid)
    print(f"robotd modules: {action} {uid} (port {port}); plugged: {', '.join(modules.plugged)}", flush=True)


def _run_plan(modules: object, plan: list[tuple[float, str, int]], stop: threading.Event,
              duration: float | None) -> None:
    start = time.monotonic()
    while not stop.is_set():
        now = time.monotonic() - start
        while plan and plan[0][0] <= now:
            _, action, port = plan.pop(0)
            _apply(modules, action, port)
        if duration is not None and now >= duration:
            return
        stop.wait(0.02)


def _stdin(modules: object, stop: threading.Event) -> None:
    for line in sys.stdin:
        words = line.split()
        if not words:
            continue
        if words[0] in ("quit", "exit"):
            break
        if words[0] == "list":
            print(f"robotd modules: plugged: {', '.join(modules.plugged)}", flush=True)  # type: ignore[attr-defined]
        elif words[0] in ("unplug", "plug") and len(words) == 2 and words[1].isdigit():
            _apply(modules, words[0], int(words[1]))
        else:
            print(f"robotd modules: unknown command {line.strip()!r}; use unplug PORT, plug PORT, list, quit",
                  flush=True)
    stop.set()
