"""Evaluation results as CSV, a markdown table, JSON and a box plot of training vs transfer designs.

Saved evaluations (``eval.csv``) of several policies can be set side by side,
a table of the set means and a box plot like the paper's figure::

    python -m policy.eval_report --png docs/cmp.png gnn=runs/r/final/eval.csv hc-mlp=runs/r/baselines/hc-mlp-eval/eval.csv
"""

from __future__ import annotations

import argparse
import csv
import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from modules_hw.design import training_designs
from policy.evaluate import DesignResult
from policy.goals import TEST_GOAL_NAMES
from policy.rundir import atomic_path, atomic_write_text

__all__ = ["goal_names", "set_means", "window_means", "to_json", "to_csv", "from_csv", "to_markdown", "compare_table", "box_plot",
           "write_all", "main"]

REFERENCE = {"train": "0.66-0.71", "transfer": "0.59-0.61", "llllll": "0.73", "wnwwnw": "0.80"}
"""The authors' reference results (PAPER_FACTS.md)."""

CSV_HEADER = ("design", "set", "mean", *TEST_GOAL_NAMES, "flipped")
"""The columns of ``eval.csv`` (:func:`to_csv`, :func:`from_csv`) on the test goals; on other goals
(``robotd eval --goals validation``) their names stand in place of the six."""


def goal_names(results: Sequence[DesignResult]) -> tuple[str, ...]:
    """The goals every result ran (the test goals for none); results of different goal sets are refused."""
    names = {r.goals for r in results}
    if len(names) > 1:
        raise ValueError(f"results of different goal sets cannot share a report: {sorted(names)}")
    return names.pop() if names else TEST_GOAL_NAMES


def _header(goals: Sequence[str]) -> list[str]:
    return ["design", "set", "mean", *goals, "flipped"]


def _split(results: Sequence[DesignResult]) -> dict[str, list[DesignResult]]:
    train = set(training_designs())
    return {
        "train": [r for r in results if r.design in train],
        "transfer": [r for r in results if r.design not in train],
    }


def set_means(results: Sequence[DesignResult]) -> dict[str, float]:
    """Mean metric over the training designs, the transfer designs and all (present sets only)."""
    out = {name: float(np.mean([r.mean for r in rs])) for name, rs in _split(results).items() if rs}
    out["all"] = float(np.mean([r.mean for r in results])) if results else float("nan")
    return out


def window_means(results: Sequence[DesignResult]) -> dict[str, list[float]]:
    """Mean V per 10-step window over the training designs, the transfer designs and all (sets whose
    results all carry windows; ``{}`` for results read back from an ``eval.csv``)."""
    if not results or not all(r.per_window for r in results):
        return {}
    sets = {**{k: rs for k, rs in _split(results).items() if rs}, "all": list(results)}
    return {k: [float(v) for v in np.mean([r.per_window for r in rs], axis=0)] for k, rs in sets.items()}


def to_json(results: Sequence[DesignResult]) -> dict[str, Any]:
    """Per-design values and set means (and per window, where the results have them)."""
    def design(r: DesignResult) -> dict[str, Any]:
        out: dict[str, Any] = {"mean": r.mean, "per_goal": list(r.per_goal), "flipped": r.flipped}
        return {**out, "per_window": list(r.per_window)} if r.per_window else out

    out = {
        "goals": list(goal_names(results)),
        "designs": {r.design: design(r) for r in results},
        "means": set_means(results),
        "min_transfer": min((r.mean for r in _split(results)["transfer"]), default=None),
    }
    by_window = window_means(results)
    return {**out, "means_by_window": by_window} if by_window else out


def to_csv(results: Sequence[DesignResult]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(_header(goal_names(results)))
    train = set(training_designs())
    for r in results:
        w.writerow([r.design, "train" if r.design in train else "transfer", f"{r.mean:.4f}",
                    *(f"{v:.4f}" for v in r.per_goal), r.flipped])
    return buf.getvalue()


def from_csv(text: str, source: str = "eval.csv") -> list[DesignResult]:
    """Read back what :func:`to_csv` wrote (values as written, to 4 decimals)."""
    rows = list(csv.reader(io.StringIO(text)))
    if not rows or rows[0][:3] != list(CSV_HEADER[:3]) or rows[0][-1] != CSV_HEADER[-1] or len(rows[0]) < 5:
        raise ValueError(f"{source}: not an evaluation CSV (expected the header {','.join(CSV_HEADER)}, "
                         "or other goals' names in place of the six)")
    header = rows[0]
    goals = tuple(header[3:-1])
    out = []
    for n, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise ValueError(f"{source}, line {n}: {len(row)} fields, expected {len(header)}")
        try:
            per_goal = tuple(float(v) for v in row[3:-1])
            flipped = int(row[-1])
        except ValueError as e:
            raise ValueError(f"{source}, line {n}: {e}") from None
        if not all(math.isfinite(v) for v in per_goal):
            raise ValueError(f"{source}, line {n}: non-finite metric for {row[0]}")
        out.append(DesignResult(row[0], per_goal, flipped, goals=goals))
    return out


def to_markdown(results: Sequence[DesignResult], max_rows: int = 200) -> str:
    """A summary table of the sets, then one row per design."""
    means, goals = set_means(results), goal_names(results)
    test_goals = goals == TEST_GOAL_NAMES  # the paper's reference is on the test goals only
    lines = ["| set | designs | mean V | paper reference |", "| --- | ---: | ---: | --- |"]
    for name, rs in _split(results).items():
        if rs:
            reference = REFERENCE[name] if test_goals else "none (not the test goals)"
            lines.append(f"| {name} | {len(rs)} | {means[name]:.3f} | {reference} |")
    by_window = window_means(results)
    if by_window:  # steps 0-10, 10-20, ... of every test run
        n = len(next(iter(by_window.values())))
        lines += ["", "| set | " + " | ".join(f"window {k + 1}" for k in range(n)) + " |",
                  "| --- | " + " | ".join("---:" for _ in range(n)) + " |"]
        lines += [f"| {name} | " + " | ".join(f"{v:.3f}" for v in vs) + " |" for name, vs in by_window.items()]
    lines += ["", "| design | set | mean | " + " | ".join(goals) + " | flipped |",
              "| --- | --- | ---: | " + " | ".join("---:" for _ in goals) + " | ---: |"]
    train = set(training_designs())
    for r in sorted(results, key=lambda r: (r.design not in train, -r.mean))[:max_rows]:
        cells = " | ".join(f"{v:.2f}" for v in r.per_goal)
        lines.append(f"| {r.design} | {'train' if r.design in train else 'transfer'} | {r.mean:.3f} | {cells} | {r.flipped} |")
    return "\n".join(lines) + "\n"


def compare_table(results_by_policy: Mapping[str, Sequence[DesignResult]]) -> str:
    """One row per policy: set means, transfer designs above 0, the worst one, the hexapod, the car, flips."""
    lines = ["| policy | training designs | transfer designs | transfer above 0 | worst transfer | llllll | wnwwnw "
             "| flipped runs |", "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]

    def cell(v: float | None) -> str:
        return "" if v is None else f"{v:.3f}"

    for policy, results in results_by_policy.items():
        sets, by_name = _split(results), {r.design: r.mean for r in results}
        means = set_means(results)
        transfer = [r.mean for r in sets["transfer"]]
        above = f"{sum(v > 0 for v in transfer)} of {len(transfer)}" if transfer else ""
        lines.append(f"| {policy} | {cell(means.get('train'))} | {cell(means.get('transfer'))} | {above} "
                     f"| {cell(min(transfer, default=None))} | {cell(by_name.get('llllll'))} "
                     f"| {cell(by_name.get('wnwwnw'))} | {sum(r.flipped for r in results)} |")
    return "\n".join(lines) + "\n"


def box_plot(results_by_policy: Mapping[str, Sequence[DesignResult]], path: Path) -> None:
    """Box plot of per-design means: training vs transfer set, one pair per policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data, labels = [], []
    for policy, results in results_by_policy.items():
        for name, rs in _split(results).items():
            if rs:
                data.append([r.mean for r in rs])
                labels.append(f"{policy}\n{name} ({len(rs)})")
    fig, ax = plt.subplots(figsize=(max(4.0, 1.6 * len(data)), 3.6))
    ax.boxplot(data, showmeans=True)
    ax.set_xticks(range(1, len(labels) + 1), labels, fontsize=8)
    ax.axhline(0.0, color="grey", lw=0.8, ls="--")
    ax.set_ylabel("velocity matching metric V")
    ax.set_title("per-design metric: training vs transfer designs", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def write_all(results: Sequence[DesignResult], out: Path, label: str = "gnn") -> dict[str, Path]:
    """eval.csv, eval.md and eval.png in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {"csv": out / "eval.csv", "md": out / "eval.md", "png": out / "eval.png"}
    atomic_write_text(paths["csv"], to_csv(results))
    atomic_write_text(paths["md"], to_markdown(results))
    box_plot({label: results}, paths["png"])
    return paths


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="set saved evaluations (eval.csv) side by side: a table and a box plot")
    p.add_argument("evals", nargs="+", metavar="LABEL=CSV", help="a policy's label and its eval.csv")
    p.add_argument("--png", type=Path, default=None, help="write the box plot here")
    args = p.parse_args(argv)
    by_policy: dict[str, list[DesignResult]] = {}
    for item in args.evals:
        label, sep, file = item.partition("=")
        if not sep or not label or not file:
            p.error(f"{item!r}: expected LABEL=CSV")
        path = Path(file)
        if not path.is_file():
            p.error(f"{path}: no such file")
        try:
            by_policy[label] = from_csv(path.read_text(), str(path))
        except ValueError as e:
            p.error(str(e))
    try:
        goal_names([r for rs in by_policy.values() for r in rs])
    except ValueError as e:
        p.error(str(e))
    print(compare_table(by_policy), end="")
    if args.png is not None:
        box_plot(by_policy, args.png)
        print(f"wrote {args.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
