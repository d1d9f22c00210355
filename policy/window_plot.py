"""Plot teachers and policies on the six test goals, per 10-step window and per goal, over a set of designs.

    python -m policy.window_plot docs/teacher_student.png \\
        --teacher "teacher: MPC on iteration 6's model=teacher.jsonl" \\
        "shipped=ship.json" "iteration 8=it8.json" [--designs train]

A teacher file holds the JSON lines of ``python -m policy.model_probe --mpc --json``
(one per design); a policy file is the output of ``robotd eval --json``. Each curve
is the mean over the ``--designs`` set (default: the 12 training designs), which
every file must cover.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from modules_hw.design import design_set
from policy.goals import TEST_GOAL_NAMES

__all__ = ["teacher_series", "policy_series", "plot", "split_label", "save_figure", "main"]

Series = tuple[np.ndarray, np.ndarray]
"""(V per window, V per goal), means over designs."""


def teacher_series(path: Path, names: list[str]) -> Series:
    """Means over ``names`` of ``model_probe --mpc --json`` lines."""
    rows = {r["design"]: r for r in (json.loads(line) for line in path.read_text().splitlines() if line.strip())}
    missing = [n for n in names if n not in rows or "mpc_per_window" not in rows[n]]
    if missing:
        raise ValueError(f"{path}: no MPC windows for {', '.join(missing)} (model_probe --mpc --json, every design)")
    return (np.mean([rows[n]["mpc_per_window"] for n in names], axis=0),
            np.mean([rows[n]["mpc_per_goal"] for n in names], axis=0))


def policy_series(path: Path, names: list[str]) -> Series:
    """Means over ``names`` of a ``robotd eval --json`` output."""
    data = json.loads(path.read_text())
    if tuple(data.get("goals", TEST_GOAL_NAMES)) != TEST_GOAL_NAMES:
        raise ValueError(f"{path}: not an evaluation on the six test goals (goals {data['goals']})")
    designs = data["designs"]
    missing = [n for n in names if n not in designs or "per_window" not in designs[n]]
    if missing:
        raise ValueError(f"{path}: no windows for {', '.join(missing)} (robotd eval --json on those designs)")
    return (np.mean([designs[n]["per_window"] for n in names], axis=0),
            np.mean([designs[n]["per_goal"] for n in names], axis=0))


def plot(series: dict[str, Series], out: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (by_window, by_goal) = plt.subplots(1, 2, figsize=(11, 4.2))
    for (label, (w, g)), marker in zip(series.items(), "osd^v<>", strict=False):
        by_window.plot(np.arange(1, len(w) + 1), w, marker=marker, label=label)
        by_goal.plot(range(len(g)), g, marker=marker, label=label)
    n = max(len(w) for w, _ in series.values())
    by_window.set_xticks(range(1, n + 1), [f"{10 * k}-{10 * (k + 1)}" for k in range(n)])
    by_window.set_xlabel("control steps of each test run")
    by_window.set_ylabel("velocity-matching metric")
    by_window.set_title("per 10-step window")
    by_goal.set_xticks(range(len(TEST_GOAL_NAMES)), list(TEST_GOAL_NAMES))
    by_goal.set_title("per test goal")
    for ax in (by_window, by_goal):
        ax.grid(alpha=0.3)
    by_window.legend(fontsize=8, loc="lower left")
    fig.suptitle(title)
    save_figure(fig, out)


def save_figure(fig: Any, out: Path) -> None:
    """Lay out ``fig``, write it to the PNG ``out`` (its directory made) and close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def split_label(spec: str) -> tuple[str, Path]:
    """``LABEL=FILE`` as (label, path); ValueError naming the spec when either part is missing."""
    label, sep, path = spec.rpartition("=")
    if not sep or not label or not path:
        raise ValueError(f"{spec!r}: give LABEL=FILE")
    return label, Path(path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m policy.window_plot", description=__doc__.split("\n")[0])
    p.add_argument("out", type=Path, help="PNG to write")
    p.add_argument("policies", nargs="*", metavar="LABEL=EVAL.json", help="robotd eval --json outputs")
    p.add_argument("--teacher", action="append", default=[], metavar="LABEL=PROBE.jsonl",
                   help="model_probe --mpc --json lines (repeatable)")
    p.add_argument("--designs", default="train", help="the designs averaged over (default: train)")
    p.add_argument("--title", default="the same test goals from rest")
    args = p.parse_intermixed_args(argv)
    names = design_set(args.designs)
    series: dict[str, Series] = {}
    for spec, read in [(t, teacher_series) for t in args.teacher] + [(s, policy_series) for s in args.policies]:
        try:
            label, path = split_label(spec)
            series[label] = read(path, names)
        except (OSError, ValueError, KeyError) as exc:
            p.error(str(exc))
    if not series:
        p.error("nothing to plot: give --teacher LABEL=FILE or LABEL=EVAL.json")
    plot(series, args.out, f"{args.title} ({args.designs}, {len(names)} designs)")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
