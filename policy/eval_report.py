"""Evaluation results as CSV, a markdown table, JSON and a box plot of training vs transfer designs."""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from modules_hw.design import training_designs
from policy.evaluate import DesignResult
from policy.goals import TEST_GOAL_NAMES
from policy.rundir import atomic_path, atomic_write_text

__all__ = ["set_means", "to_json", "to_csv", "to_markdown", "box_plot", "write_all"]

REFERENCE = {"train": "0.66-0.71", "transfer": "0.59-0.61", "llllll": "0.73", "wnwwnw": "0.80"}
"""The authors' reference results (PAPER_FACTS.md)."""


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


def to_json(results: Sequence[DesignResult]) -> dict[str, Any]:
    """Per-design values and set means."""
    return {
        "goals": list(TEST_GOAL_NAMES),
        "designs": {r.design: {"mean": r.mean, "per_goal": list(r.per_goal), "flipped": r.flipped} for r in results},
        "means": set_means(results),
        "min_transfer": min((r.mean for r in _split(results)["transfer"]), default=None),
    }


def to_csv(results: Sequence[DesignResult]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["design", "set", "mean", *TEST_GOAL_NAMES, "flipped"])
    train = set(training_designs())
    for r in results:
        w.writerow([r.design, "train" if r.design in train else "transfer", f"{r.mean:.4f}",
                    *(f"{v:.4f}" for v in r.per_goal), r.flipped])
    return buf.getvalue()


def to_markdown(results: Sequence[DesignResult], max_rows: int = 200) -> str:
    """A summary table of the sets, then one row per design."""
    means = set_means(results)
    lines = ["| set | designs | mean V | paper reference |", "| --- | ---: | ---: | --- |"]
    for name, rs in _split(results).items():
        if rs:
            lines.append(f"| {name} | {len(rs)} | {means[name]:.3f} | {REFERENCE[name]} |")
    lines += ["", "| design | set | mean | " + " | ".join(TEST_GOAL_NAMES) + " | flipped |",
              "| --- | --- | ---: | " + " | ".join("---:" for _ in TEST_GOAL_NAMES) + " | ---: |"]
    train = set(training_designs())
    for r in sorted(results, key=lambda r: (r.design not in train, -r.mean))[:max_rows]:
        cells = " | ".join(f"{v:.2f}" for v in r.per_goal)
        lines.append(f"| {r.design} | {'train' if r.design in train else 'transfer'} | {r.mean:.3f} | {cells} | {r.flipped} |")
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
