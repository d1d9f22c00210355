"""The figures of a finished (or stopped) training run as markdown, for ``docs/policy_report.md``.

::

    python -m policy.report --run runs/cpu --ckpt robotd/assets/policy --png-dir docs --prefix policy_

prints the sections (evaluation against the paper's references, training
curves, per-stage wall time, baselines) and copies the run's PNGs next to
the report. The prose around them is written by hand.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["evaluation_section", "training_section", "timing_section", "baselines_section", "main"]


def _fmt(v: Any) -> str:
    return f"{v:.3f}" if isinstance(v, float) else str(v)


def evaluation_section(evaluation: dict[str, Any]) -> str:
    """Set means and the named designs beside the paper's reference results."""
    designs: dict[str, Any] = evaluation["designs"]
    means: dict[str, float] = evaluation["means"]
    train = [d for d in designs if d in _training()]
    transfer = [d for d in designs if d not in _training()]
    rows = [
        ("12 training designs (mean)", means.get("train"), "0.66 - 0.71", ">= 0.71", len(train)),
        ("transfer designs, zero-shot (mean)", means.get("transfer"), "0.59 - 0.61", ">= 0.61", len(transfer)),
        ("hexapod llllll", designs.get("llllll", {}).get("mean"), "0.73", ">= 0.73", 1),
        ("car wnwwnw", designs.get("wnwwnw", {}).get("mean"), "0.80", ">= 0.80", 1),
    ]
    lines = ["| what | designs | ours | paper | target |", "| --- | ---: | ---: | ---: | ---: |"]
    for what, ours, paper, target, n in rows:
        lines.append(f"| {what} | {n} | {_fmt(ours) if ours is not None else 'n/a'} | {paper} | {target} |")
    if transfer:
        vals = [designs[d]["mean"] for d in transfer]
        lines.append(f"| transfer designs above 0 | {len(transfer)} | {sum(v > 0 for v in vals)} | | all |")
        lines.append(f"| worst transfer design | | {min(vals):.3f} | | > 0 |")
    flips = sum(int(v.get("flipped", 0)) for v in designs.values())
    lines.append(f"| test runs that flipped | {6 * len(designs)} runs | {flips} | | |")
    return "\n".join(lines) + "\n"


def _training() -> set[str]:
    from modules_hw.design import training_designs

    return set(training_designs())


def training_section(run: Path) -> str:
    path = run / "metrics.csv"
    if not path.exists():
        return "(no finished iteration)\n"
    rows = list(csv.DictReader(path.open()))
    keys = ["iteration", "model_val_error", "model_val_baseline", "model_steps", "mpc_metric", "runs",
            "bc_val_u_mse", "bc_steps", "pairs", "policy_metric_train"]
    keys = [k for k in keys if k in rows[0]]
    lines = ["| " + " | ".join(keys) + " |", "| " + " | ".join("---:" for _ in keys) + " |"]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(float(r[k])) if "." in r[k] else r[k] for k in keys) + " |")
    return "\n".join(lines) + "\n"


def timing_section(run: Path) -> str:
    path = run / "timing.md"
    return path.read_text() if path.exists() else "(no timing)\n"


def baselines_section(run: Path, gnn_eval: dict[str, Any]) -> str:
    path = run / "baselines" / "summary.json"
    if not path.exists():
        return "(baselines not trained)\n"
    summary = json.loads(path.read_text())
    lines = ["| policy | training designs | transfer designs |", "| --- | ---: | ---: |"]
    g = gnn_eval["means"]
    lines.append(f"| GNN (shipped) | {_fmt(g.get('train'))} | {_fmt(g.get('transfer', 'n/a'))} |")
    for arch, means in summary.items():
        lines.append(f"| {arch} | {_fmt(means.get('train'))} | {_fmt(means.get('transfer', 'cannot transfer'))} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--ckpt", type=Path, required=True, help="the shipped checkpoint (manifest with evaluation)")
    p.add_argument("--png-dir", type=Path, default=Path("docs"))
    p.add_argument("--prefix", default="policy_")
    args = p.parse_args(argv)
    manifest = json.loads((args.ckpt / "manifest.json").read_text())
    evaluation = manifest["evaluation"]
    for src, name in [("final/eval.png", "eval.png"), ("metrics.png", "training.png")]:
        if (args.run / src).exists():
            shutil.copyfile(args.run / src, args.png_dir / f"{args.prefix}{name}")
    print("## Evaluation\n\n" + evaluation_section(evaluation))
    print("## Training iterations\n\n" + training_section(args.run))
    print("## Wall time per stage\n\n" + timing_section(args.run))
    print("## Baselines\n\n" + baselines_section(args.run, evaluation))
    per = evaluation["designs"]
    print(f"mean over {len(per)} designs: {np.mean([v['mean'] for v in per.values()]):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
