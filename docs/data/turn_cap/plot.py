"""docs/turn_cap_legs.png from the evaluations beside this file (README.md says what each one is).

    python docs/data/turn_cap/plot.py docs/turn_cap_legs.png

Left: the three controllers on the six goal sets never run before their rules (mean V, all 144
designs). Right: the cap on every design minus no cap, mean V by the number of legs on the design.
Prints the left panel's figures.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
SETS = [("val3", "validation\nseed 3"), ("axis06", "axis\n0.6"), ("val4", "validation\nseed 4"),
        ("axis04", "axis\n0.4"), ("val5", "validation\nseed 5"), ("axis08", "axis\n0.8")]
CONTROLLERS = [("before", "hold, no cap (shipped before)", "tab:orange"),
               ("lc4", "LC4: cap 0.85 on designs with >= 4 legs (ships)", "tab:blue"),
               ("aprime", "A': cap 0.85 on every design", "tab:green")]


def per_design(prefix: str, tag: str) -> dict[str, float]:
    doc = json.loads((HERE / f"{prefix}_{tag}.json").read_text())
    return {name: entry["mean"] for name, entry in doc["designs"].items()}


def main(out: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, gains = [], {}
    for tag, _ in SETS:
        runs = {prefix: per_design(prefix, tag) for prefix, _, _ in CONTROLLERS}
        rows.append([np.mean(list(runs[prefix].values())) for prefix, _, _ in CONTROLLERS])
        before, capped = runs["before"], runs["aprime"]
        gains[tag] = [np.mean([capped[d] - before[d] for d in before if d.count("l") == k]) for k in range(7)]
    table = np.array(rows)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(14, 4.6))
    x, w = np.arange(len(SETS)), 0.27
    for i, (_, label, colour) in enumerate(CONTROLLERS):
        ax1.bar(x + (i - 1) * w, table[:, i], w, label=label, color=colour)
    ax1.set_xticks(x, [s for _, s in SETS])
    ax1.set_ylim(0.45, 0.77)
    ax1.set_ylabel("mean V, all 144 designs")
    ax1.set_title("Six goal sets never run before the rules")
    ax1.legend(fontsize=8, loc="upper left", ncol=2)
    ax1.grid(axis="y", alpha=0.3)
    for tag, label in SETS:
        ax2.plot(range(7), gains[tag], marker="o", label=label.replace("\n", " "))
    ax2.axhline(0, color="k", lw=0.8)
    ax2.axvline(3.5, color="tab:blue", ls=":", lw=1)
    ax2.text(3.6, 0.9 * ax2.get_ylim()[1], "LC4 caps these", color="tab:blue", fontsize=8)
    ax2.set_xlabel("legs on the design")
    ax2.set_ylabel("cap 0.85 - no cap, mean V")
    ax2.set_title("What the cap does, by number of legs")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print("set      " + "  ".join(f"{p:>7}" for p, _, _ in CONTROLLERS))
    for (tag, _), row in zip(SETS, table):
        print(f"{tag:8} " + "  ".join(f"{v:7.4f}" for v in row))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "turn_cap_legs.png")
