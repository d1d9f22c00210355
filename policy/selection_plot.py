"""Candidates' figures on the validation goals against their figures on the test goals, and the choice.

    python -m policy.selection_plot docs/validation_vs_test.png \\
        "round 4=round4_test.json" ... --validation "round 4=round4_val.json" ...

Each test file is the output of ``robotd eval --designs all --json``, each validation file that of
``robotd eval --designs all --goals validation --json``; every label needs both. The candidates are
ranked by their mean over all designs on the validation goals (the selection figure: it never looks at
the test goals); one panel per set (training designs, transfer designs, the hexapod) puts each candidate
at (validation, test), so the plot shows how far the two goal sets agree. Prints the ranking as a table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from policy.goals import TEST_GOAL_NAMES
from policy.window_plot import save_figure, split_label

__all__ = ["PANELS", "pair_figures", "ranking", "plot", "main"]

PANELS = {"train": "12 training designs", "transfer": "132 transfer designs", "llllll": "hexapod llllll"}
"""Each panel's figure: a set mean or one design."""


def _figures(evaluation: dict[str, Any], test: bool, source: str) -> dict[str, float]:
    goals = tuple(evaluation.get("goals", ()))
    if (goals == TEST_GOAL_NAMES) != test:
        want = "the test goals" if test else "validation goals (robotd eval --goals validation)"
        raise ValueError(f"{source}: not an evaluation on {want} (goals {', '.join(goals) or 'none'})")
    means, designs = evaluation["means"], evaluation["designs"]
    missing = [k for k in ("train", "transfer") if k not in means] + [n for n in ("llllll",) if n not in designs]
    if missing:
        raise ValueError(f"{source}: no figure for {', '.join(missing)}: evaluate on --designs all")
    return {"train": float(means["train"]), "transfer": float(means["transfer"]), "all": float(means["all"]),
            "llllll": float(designs["llllll"]["mean"])}


def pair_figures(test: dict[str, Any], validation: dict[str, Any], label: str = "") -> dict[str, dict[str, float]]:
    """``{"test": ..., "validation": ...}``, each the train, transfer, all and hexapod figures of one file."""
    return {"test": _figures(test, True, f"{label} test"), "validation": _figures(validation, False,
                                                                                   f"{label} validation")}


def ranking(rows: dict[str, dict[str, dict[str, float]]]) -> list[str]:
    """Labels from the highest validation figure over all designs down (the first is the choice)."""
    return sorted(rows, key=lambda k: -rows[k]["validation"]["all"])


def plot(rows: dict[str, dict[str, dict[str, float]]], out: Path, title: str = "", chosen: str = "") -> None:
    """The panels; ``chosen`` (default: the first of :func:`ranking`) drawn in red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    chosen = chosen or ranking(rows)[0]
    fig, axes = plt.subplots(1, len(PANELS), figsize=(4.3 * len(PANELS), 4.0))
    for ax, (key, name) in zip(axes, PANELS.items(), strict=True):
        for label, row in rows.items():
            x, y = row["validation"][key], row["test"][key]
            ax.scatter([x], [y], color="tab:red" if label == chosen else "tab:blue", zorder=3)
            ax.annotate(label, (x, y), xytext=(3, 3), textcoords="offset points", fontsize=7)
        ax.set_xlabel("on the validation goals")
        ax.set_ylabel("on the test goals")
        ax.set_title(name, fontsize=10)
        ax.grid(alpha=0.3)
    fig.suptitle(title or f"candidates on the validation goals against the test goals (red: {chosen})", fontsize=10)
    save_figure(fig, out)


def table(rows: dict[str, dict[str, dict[str, float]]]) -> str:
    lines = ["| candidate | validation, all designs | validation train / transfer / hexapod "
             "| test train / transfer / hexapod |", "| --- | ---: | ---: | ---: |"]
    for label in ranking(rows):
        v, t = rows[label]["validation"], rows[label]["test"]
        lines.append(f"| {label} | {v['all']:.4f} | {v['train']:.4f} / {v['transfer']:.4f} / {v['llllll']:.3f} "
                     f"| {t['train']:.4f} / {t['transfer']:.4f} / {t['llllll']:.3f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m policy.selection_plot", description=__doc__.split("\n")[0])
    p.add_argument("out", type=Path, help="PNG to write")
    p.add_argument("tests", nargs="+", metavar="LABEL=TEST.json", help="robotd eval --designs all --json outputs")
    p.add_argument("--validation", action="append", default=[], metavar="LABEL=VAL.json", required=True,
                   help="robotd eval --designs all --goals validation --json output of the same label (repeated)")
    p.add_argument("--chosen", default="", metavar="LABEL",
                   help="the candidate drawn in red (default: the highest on the validation goals), e.g. the one "
                        "kept when a higher one is ahead by less than a margin")
    p.add_argument("--title", default="")
    args = p.parse_args(argv)
    try:
        tests = dict(split_label(s) for s in args.tests)
        vals = dict(split_label(s) for s in args.validation)
    except ValueError as exc:
        p.error(str(exc))
    unpaired = sorted(set(tests) ^ set(vals))
    if unpaired:
        p.error(f"every candidate needs a test and a validation file: {', '.join(unpaired)} has one only")
    rows = {}
    for label, path in tests.items():
        try:
            rows[label] = pair_figures(json.loads(path.read_text()), json.loads(vals[label].read_text()), label)
        except (OSError, ValueError, KeyError) as exc:
            p.error(f"{label}: {exc}")
    if args.chosen and args.chosen not in rows:
        p.error(f"--chosen {args.chosen!r} is not one of the candidates: {', '.join(rows)}")
    plot(rows, args.out, args.title, args.chosen)
    print(table(rows), end="")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
