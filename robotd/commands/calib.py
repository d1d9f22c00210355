"""``robotd calib``: calibration procedures over CAN and the records they write.

Examples::

    robotd calib zero --design llllll --module p1 --direction=1,-1,1 --gear 8
    robotd calib imu --design llllll
    robotd calib show
    robotd calib check --design llllll

Node ids come from ``--node-ids`` or, with ``--design``, are numbered in
joint order from ``--first-node`` (the emulated robot's layout). Records
go to ``--calib-dir``, else $ROBOTD_CALIB_DIR, else ~/.config/robotd/calib.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

HELP = "calibration: zero offsets at the reference pose, gyro bias at rest, show and check the records"


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="calib_command", metavar="ACTION", required=True)
    zero = sub.add_parser("zero", help="present positions at the reference pose become the zero offsets")
    imu = sub.add_parser("imu", help="gyro bias with the body at rest")
    show = sub.add_parser("show", help="print the records")
    check = sub.add_parser("check", help="check every module of a design against its record")
    for q in (zero, imu, show, check):
        q.add_argument("--calib-dir", help="calibration directory (default $ROBOTD_CALIB_DIR or ~/.config/robotd/calib)")
    for q in (zero, imu, check):
        _bus_options(q)
    zero.add_argument("--module", required=True, help="uid of the module to zero")
    zero.add_argument("--type", dest="module_type", help="its module type (default: from --design)")
    zero.add_argument("--node-ids", help="its node ids in joint order, e.g. 1,2,3 (default: from --design)")
    zero.add_argument("--direction", help="per joint +1/-1, e.g. --direction=-1,1,1 (write = when it starts with -; default: the record's, else +1)")
    zero.add_argument("--gear", help="gear ratio, one for all joints or one per joint (default: the record's, else 1)")
    imu.add_argument("--module", help="uid of the module carrying the IMU (default: the design's root)")
    show.add_argument("--module", help="only this uid")
    show.add_argument("--json", action="store_true", help="print the records as JSON")


def _bus_options(q: argparse.ArgumentParser) -> None:
    q.add_argument("--interface", default="socketcan", help="python-can interface (default socketcan)")
    q.add_argument("--channel", default="can0", help="CAN channel (default can0)")
    q.add_argument("--bitrate", type=int, default=1_000_000, help="bitrate [bit/s] (default 1000000)")
    q.add_argument("--design", help="design name or JSON: module types and node-id layout")
    q.add_argument("--first-node", type=int, default=1, help="node id of the design's first joint (default 1)")
    q.add_argument("--imu-node", type=int, default=63, help="node id of the IMU frames (default 63)")
    q.add_argument("--seconds", type=float, default=0.5, help="listening window [s] (default 0.5)")


def run(args: argparse.Namespace) -> int:
    from calib.store import CalibrationStore

    store = CalibrationStore(args.calib_dir)
    if args.calib_command == "show":
        return _show(store, args)
    actions = {"zero": _zero, "imu": _imu, "check": _check}
    return actions[args.calib_command](store, args)


def _design(args: argparse.Namespace) -> Any:
    from modules_hw.design import Design
    from robotd.errors import ConfigError

    if not args.design:
        raise ConfigError("this action needs --design (or --type and --node-ids)")
    return Design.parse(args.design)


def _layout(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    from robotd.can_hil import sequential_transports

    return sequential_transports(_design(args), args.channel, args.first_node, args.imu_node)


def _open_bus(args: argparse.Namespace) -> Any:
    import can

    from robotd.errors import ConfigError

    try:
        return can.Bus(interface=args.interface, channel=args.channel, bitrate=args.bitrate)
    except (can.CanError, OSError, ValueError) as exc:
        raise ConfigError(f"cannot open CAN bus {args.interface}:{args.channel}: {exc}") from exc


def _ints(text: str | None) -> list[int] | None:
    return [int(v) for v in text.split(",")] if text else None


def _zero(store: Any, args: argparse.Namespace) -> int:
    from calib.procedures import listen, zero_offsets
    from modules_hw.catalog import DEFAULT_CATALOG

    if args.module_type and args.node_ids:
        mtype, nodes = DEFAULT_CATALOG[args.module_type], _ints(args.node_ids) or []
    else:
        design = _design(args)
        mtype = design.catalog[design.modules[design.index(args.module)].type]
        nodes = _ints(args.node_ids) or _layout(args)[args.module]["can"]["node_ids"]
    gears = [float(g) for g in args.gear.split(",")] if args.gear else None
    if gears is not None and len(gears) == 1:
        gears = gears * mtype.num_joints
    bus = _open_bus(args)
    try:
        sample = listen(bus, nodes, args.seconds)
    finally:
        bus.shutdown()
    record = zero_offsets(args.module, mtype, sample, nodes, store.load(args.module), _ints(args.direction), gears)
    path = store.save(record)
    for name, j in record.joints.items():
        print(f"{args.module}.{name}: offset {j.offset:+.4f} rad, direction {j.direction:+d}, gear {j.gear:g}")
    print(f"wrote {path}")
    return 0


def _imu(store: Any, args: argparse.Namespace) -> int:
    from calib.procedures import gyro_bias, listen

    design = _design(args) if args.design else None
    uid = args.module or (design.root.uid if design else "body")
    root_type = design.root.type if design else "body"
    bus = _open_bus(args)
    try:
        sample = listen(bus, [], args.seconds, imu_node_id=args.imu_node)
    finally:
        bus.shutdown()
    record = gyro_bias(uid, root_type, sample, store.load(uid))
    path = store.save(record)
    assert record.imu is not None
    print(f"{uid}: gyro bias {list(record.imu.gyro_bias)} rad/s")
    print(f"wrote {path}")
    return 0


def _show(store: Any, args: argparse.Namespace) -> int:
    uids = [args.module] if args.module else store.uids()
    records = [r for r in (store.load(u) for u in uids) if r is not None]
    if args.json:
        print(json.dumps([r.to_dict() for r in records], indent=2))
        return 0
    print(f"calibration directory: {store.directory}")
    if not records:
        print("no records")
    for r in records:
        print(f"{r.uid} ({r.module_type}, updated {r.updated or 'unknown'})")
        for name, j in r.joints.items():
            print(f"  {name:10s} offset {j.offset:+.4f} rad  direction {j.direction:+d}  gear {j.gear:g}  "
                  f"torque constant {j.torque_constant:g}")
        if r.imu is not None:
            print(f"  imu        gyro bias {list(r.imu.gyro_bias)} rad/s")
    return 0 if records or not args.module else 1


def _check(store: Any, args: argparse.Namespace) -> int:
    from calib.procedures import check_imu, check_module, listen

    design = _design(args)
    layout = _layout(args)
    nodes = [n for addr in layout.values() for n in addr["can"].get("node_ids", [])]
    bus = _open_bus(args)
    try:
        sample = listen(bus, nodes, args.seconds, imu_node_id=args.imu_node)
    finally:
        bus.shutdown()
    rows = []
    for m in design.modules:
        mtype = design.catalog[m.type]
        if mtype.joints:
            rows += check_module(m.uid, mtype, store.load(m.uid), sample, layout[m.uid]["can"]["node_ids"])
        if mtype.has_imu:
            rows.append(check_imu(m.uid, store.load(m.uid), sample))
    for r in rows:
        print(f"{'ok  ' if r.ok else 'FAIL'} {r.uid:6s} {r.item:22s} {r.value}")
    bad = sum(not r.ok for r in rows)
    print(f"{len(rows) - bad}/{len(rows)} checks passed")
    return 0 if bad == 0 else 1
