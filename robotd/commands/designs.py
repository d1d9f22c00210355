"""``robotd designs``: list the designs of the paper's design space."""

from __future__ import annotations

import argparse
import json

from modules_hw.design import design_set

HELP = "list designs (train: the 12 symmetric training designs, transfer: the other 132, all: 144)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", dest="which", choices=["train", "transfer", "all"], default="all")
    p.add_argument("--json", action="store_true", help="print a JSON list of names")


def run(args: argparse.Namespace) -> int:
    names = design_set(args.which)
    if args.json:
        print(json.dumps(names))
    else:
        print("\n".join(names))
    return 0
