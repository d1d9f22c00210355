"""``robotd demo``: emulated modules, discovery, the policy and a scripted goal sequence in one process."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HELP = "run the whole system on this machine: emulated modules, discovery, policy, scripted goals, telemetry"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--design", default="llllll", help="6-letter design name or JSON tree (default llllll)")
    p.add_argument("--backend", default="sim", help="backend: sim (PyBullet, default), can (emulated ODrives on a virtual CAN bus) or fake")
    p.add_argument("--hotplug", action="store_true", help="unplug a module mid-run and carry on")
    p.add_argument("--hotplug-port", type=int, default=2, help="body port of the module to unplug (default 2)")
    p.add_argument("--segment-seconds", type=float, default=4.0, help="seconds per goal segment (default 4)")
    p.add_argument("--settle-seconds", type=float, default=0.5, help="seconds standing before the first goal")
    p.add_argument("--realtime", action="store_true", help="pace to the wall clock (default: lock-step)")
    p.add_argument("--policy", type=Path, default=None, help="checkpoint directory (default: the shipped policy)")
    p.add_argument("--rerun-save", type=Path, default=Path("demo.rrd"), metavar="FILE.rrd",
                   help="write the telemetry recording here (default demo.rrd)")
    p.add_argument("--no-rerun-save", action="store_true", help="do not write a recording")
    p.add_argument("--rerun-connect", metavar="URL", help="stream to a viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    p.add_argument("--rerun-serve", action="store_true", help="serve the recording over gRPC")
    p.add_argument("--gamepad", action="store_true",
                   help="drive from a gamepad (teleop runs beside the daemon, goals over Zenoh; paced)")
    p.add_argument("--gamepad-device", metavar="PATH", help="evdev device of the pad (default: the first gamepad)")
    p.add_argument("--gamepad-events", type=Path, metavar="FILE",
                   help="replay a recorded event file (robotd teleop --record) instead of a device")
    p.add_argument("--gamepad-seconds", type=float, default=30.0, help="length of a gamepad run (default 30 s)")
    p.add_argument("--can-log", type=Path, metavar="FILE.log",
                   help="write every CAN frame sent and received to this candump log (--backend can only)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


def run(args: argparse.Namespace) -> int:
    from robotd.demo import DemoSettings, run_demo
    from robotd.demo_report import format_table
    from robotd.telemetry import TelemetrySettings

    telemetry = TelemetrySettings(
        save=None if args.no_rerun_save else args.rerun_save, connect=args.rerun_connect, serve=args.rerun_serve
    )
    settings = DemoSettings(
        design=args.design, backend=args.backend, segment_seconds=args.segment_seconds,
        settle_seconds=args.settle_seconds, hotplug=args.hotplug, hotplug_port=args.hotplug_port,
        realtime=args.realtime, policy=args.policy, telemetry=telemetry,
        gamepad=args.gamepad or args.gamepad_events is not None, gamepad_device=args.gamepad_device,
        gamepad_events=args.gamepad_events, gamepad_seconds=args.gamepad_seconds, can_log=args.can_log,
    )
    summary = run_demo(settings)
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"robotd demo: design {args.design} on the {args.backend} backend, {summary['policy']}")
    if "UNTRAINED" in summary["policy"]:
        print("WARNING: no trained policy ships yet; the robot is driven by an untrained policy", file=sys.stderr)
    print(format_table(summary))
    if summary["recording"]:
        print(f"telemetry: {summary['recording']} (open it with: rerun {summary['recording']})")
    return 0
