"""The cloning learning-curve figure of ``docs/policy_report.md`` from its JSON.

::

    python -m policy.bc_curve docs/bc_curve.json docs/bc_curve.png

The JSON maps a series key to ``{"label": str, "rows": [{"step", "metric_train", "val_loss", ...}]}``,
one row per cloning (``python -m policy.bc_rerun ... --steps N`` prints a row's figures). The
figure has two panels against cloning steps: the policy metric on the training designs and the
held-out NLL.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

__all__ = ["plot_curves", "main"]


def plot_curves(series: dict[str, dict], png: Path) -> Path:
    """Draw every series of ``series`` (the JSON's layout) into ``png``; returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    for key, s in series.items():
        rows = sorted(s["rows"], key=lambda r: r["step"])
        steps = [r["step"] for r in rows]
        left.plot(steps, [r["metric_train"] for r in rows], "o-", label=s.get("label", key))
        right.plot(steps, [r["val_loss"] for r in rows], "o-", label=s.get("label", key))
    left.set_ylabel("policy metric, 12 training designs")
    right.set_ylabel("held-out NLL")
    for ax in (left, right):
        ax.set_xlabel("cloning steps")
        ax.grid(alpha=0.3)
    left.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("json", type=Path, help="the curves (e.g. docs/bc_curve.json)")
    ap.add_argument("png", type=Path, help="the figure to write")
    args = ap.parse_args(argv)
    plot_curves(json.loads(args.json.read_text()), args.png)
    print(args.png)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
