"""The ``robotd`` command line: one console script, one module per subcommand.

Each subcommand lives in ``robotd/commands/<name>.py`` and defines
``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``.
Command modules import their heavy dependencies (PyBullet, training code)
inside ``run`` only, so ``robotd run`` on a robot never loads them.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from robotd.errors import RobotdError

COMMANDS: dict[str, str] = {
    "demo": "robotd.commands.demo",
    "run": "robotd.commands.run",
    "modules": "robotd.commands.modules",
    "teleop": "robotd.commands.teleop",
    "calib": "robotd.commands.calib",
    "designs": "robotd.commands.designs",
    "collect": "robotd.commands.collect",
    "train": "robotd.commands.train",
    "eval": "robotd.commands.eval",
}
"""Subcommand name -> module implementing it."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="robotd", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module_path in COMMANDS.items():
        try:
            module = importlib.import_module(module_path)
        except ModuleNotFoundError as exc:
            if exc.name != module_path:
                raise
            continue  # command not built yet
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    level = [logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args._run(args) or 0)
    except RobotdError as exc:
        print(f"robotd {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
