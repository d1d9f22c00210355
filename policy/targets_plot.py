"""Plot policies against the metric's targets: training and transfer means, hexapod, car, worst transfer design.

    python -m policy.targets_plot docs/search_targets.png "round 4=round4.json" "rounds 2-5 averaged=soup.json"

Each file is the output of ``robotd eval --designs all --json`` (or a checkpoint manifest's ``evaluation``,
the same shape). One panel per figure, one bar per policy, the target as a dashed line (the issue's: 0.71,
0.61, 0.73, 0.80 and above 0; docs/policy_report.md).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from policy.window_plot import save_figure, split_label

__all__ = ["TARGETS", "figures", "plot", "main"]

TARGETS = {"12 training designs": 0.71, "132 transfer designs": 0.61, "hexapod llllll": 0.73, "car wnwwnw": 0.80,
           "worst transfer design": 0.0}
"""Each panel's figure and its target."""


def figures(evaluation: dict[str, Any]) -> dict[str, float]:
    """The panels' values of one ``robotd eval --designs all --json`` output."""
    means, designs = evaluation["means"], evaluation["designs"]
    missing = [k for k in ("train", "transfer") if k not in means] + [
        n for n in ("llllll", "wnwwnw") if n not in designs]
    if missing or evaluation.get("min_transfer") is None:
        raise ValueError(f"no figure for {', '.join(missing) or 'min_transfer'}: evaluate on --designs all")
    return {"12 training designs": float(means["train"]), "132 transfer designs": float(means["transfer"]),
            "hexapod llllll": float(designs["llllll"]["mean"]), "car wnwwnw": float(designs["wnwwnw"]["mean"]),
            "worst transfer design": float(evaluation["min_transfer"])}


def plot(rows: dict[str, dict[str, float]], out: Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(rows)
    ys = list(range(len(labels)))[::-1]  # the first policy on top
    fig, axes = plt.subplots(1, len(TARGETS), figsize=(2.6 * len(TARGETS) + 1.5, 1.2 + 0.32 * len(labels)),
                             sharey=True)
    for ax, (name, target) in zip(axes, TARGETS.items(), strict=True):
        values = [rows[k][name] for k in labels]
        ax.barh(ys, values, color=["tab:green" if v >= target else "tab:orange" for v in values])
        ax.axvline(target, color="k", linestyle="--", linewidth=1)
        lo, hi = min([*values, target]), max([*values, target])
        pad = max(0.02, 0.3 * (hi - lo))
        ax.set_xlim(lo - pad, hi + pad)
        for y, v in zip(ys, values, strict=True):
            ax.annotate(f"{v:.4f}", (v, y), xytext=(2, 0), textcoords="offset points", va="center", fontsize=7)
        ax.set_title(f"{name}\n(target {'above ' if target == 0 else ''}{target:g})", fontsize=9)
        ax.tick_params(axis="x", labelsize=7)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(ys, labels, fontsize=8)
    if title:
        fig.suptitle(title)
    save_figure(fig, out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m policy.targets_plot", description=__doc__.split("\n")[0])
    p.add_argument("out", type=Path, help="PNG to write")
    p.add_argument("policies", nargs="+", metavar="LABEL=EVAL.json", help="robotd eval --designs all --json outputs")
    p.add_argument("--title", default="velocity-matching metric against the targets (green: met)")
    args = p.parse_args(argv)
    rows = {}
    for spec in args.policies:
        try:
            label, path = split_label(spec)
            rows[label] = figures(json.loads(path.read_text()))
        except (OSError, ValueError, KeyError) as exc:
            p.error(f"{spec}: {exc}")
    plot(rows, args.out, args.title)
    for label, row in rows.items():
        print(f"{label}: " + ", ".join(f"{k} {v:.3f}" for k, v in row.items()))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
