"""The paper's model-learning experiment, scaled to a small machine.

For each design (default wnwwnw, llllll, lwllwl): a GNN and a plain MLP of
comparable parameter count (the shared-trunk MLP with one design, i.e. an
MLP on the concatenated state), each trained on a small and a 10x larger
set of random rollouts; plus one GNN trained on all designs at once with
the large sets. Every run uses the same schedule and is validated on the
same held-out rollouts: multi-step error (units of the one-step delta
std, mean over predicted steps) against the constant (zero-change)
baseline. Writes a markdown table, a JSON file and a PNG.

Usage: python -m policy.model_experiment --data DIR --out docs [--steps N]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from modules_hw.catalog import DEFAULT_CATALOG as CAT
from policy.data import Rollouts, load_rollouts
from policy.gnn import GNNConfig
from policy.model import DynamicsModel
from policy.torch_setup import configure_torch
from policy.train_model import ModelTrainer, TrainConfig, build_core

GNN_SIZE = GNNConfig(internal=48, message=24, lstm_hidden=24, hidden=96, mlp_layers=2)


def mlp_hidden_matching(target: int, names: list[str]) -> int:
    """Hidden width of the MLP whose parameter count is closest to ``target``."""
    best, best_gap = 8, float("inf")
    for h in range(8, 1024, 4):
        core = build_core("trunk-mlp", CAT, names, replace(GNN_SIZE, hidden=h))
        gap = abs(sum(p.numel() for p in core.parameters()) - target)
        if gap < best_gap:
            best, best_gap = h, gap
    return best


def train_one(arch: str, cfg: GNNConfig, train: dict[str, Rollouts], val: dict[str, Rollouts],
              tc: TrainConfig) -> dict[str, Any]:
    torch.manual_seed(tc.seed)
    names = sorted(train)
    model = DynamicsModel(CAT, build_core(arch, CAT, names, cfg), normalise=tc.normalise)
    trainer = ModelTrainer(model, train, val, replace(tc, designs_start=len(names)))
    trainer.fit_normalisation()
    start = time.perf_counter()
    result = trainer.run(tc.steps, progress=False)
    result["seconds"] = time.perf_counter() - start
    result["parameters"] = sum(p.numel() for p in model.core.parameters())
    return result


def run(data_dir: Path, designs: list[str], small: int, steps: int, out: Path) -> list[dict[str, Any]]:
    data = load_rollouts(data_dir, designs)
    splits = {n: r.split(0.1, seed=0) for n, r in data.items()}
    val = {n: s[1] for n, s in splits.items()}
    sizes = {"small": small, "large": 10 * small}
    tc = TrainConfig(steps=steps, batch_per_design=100, lr=2e-3, seq_max=8, seq_every=max(steps // 10, 1),
                     val_every=steps, val_horizon=8, val_windows=300)
    gnn_params = sum(p.numel() for p in build_core("gnn", CAT, designs, GNN_SIZE).parameters())
    rows: list[dict[str, Any]] = []
    for name in designs:
        mlp_cfg = replace(GNN_SIZE, hidden=mlp_hidden_matching(gnn_params, [name]))
        for size, n in sizes.items():
            train = {name: splits[name][0].select(slice(0, n))}
            for arch, cfg in (("gnn", GNN_SIZE), ("mlp", mlp_cfg)):
                res = train_one("gnn" if arch == "gnn" else "trunk-mlp", cfg, train, {name: val[name]}, tc)
                rows.append(_row(name, arch, size, n, res, name))
                print(json.dumps(rows[-1]), flush=True)
    train_all = {n: splits[n][0].select(slice(0, sizes["large"])) for n in designs}
    res = train_one("gnn", GNN_SIZE, train_all, val, tc)
    for name in designs:
        rows.append(_row(name, "gnn-3-designs", "large", sizes["large"], res, name))
        print(json.dumps(rows[-1]), flush=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / "model_learning.json").write_text(json.dumps(rows, indent=1) + "\n")
    plot(rows, out / "model_learning.png")
    return rows


def normalisation_ablation(data_dir: Path, design: str, n: int, steps: int) -> list[dict[str, Any]]:
    """The GNN on one design with and without input/output normalisation."""
    data = load_rollouts(data_dir, [design])
    tr, val = data[design].split(0.1, seed=0)
    tc = TrainConfig(steps=steps, batch_per_design=100, lr=2e-3, seq_max=8, seq_every=max(steps // 10, 1),
                     val_every=steps, val_horizon=8, val_windows=300)
    rows = []
    for normalise in (True, False):
        res = train_one("gnn", GNN_SIZE, {design: tr.select(slice(0, n))}, {design: val},
                        replace(tc, normalise=normalise))
        rows.append(_row(design, f"gnn normalise={normalise}", "large", n, res, design))
        print(json.dumps(rows[-1]), flush=True)
    return rows


def _row(name: str, arch: str, size: str, n: int, res: dict[str, Any], design: str) -> dict[str, Any]:
    d = res["designs"][design]
    return {"design": name, "model": arch, "data": size, "rollouts": n, "parameters": res["parameters"],
            "error": d["error"], "baseline": d["baseline"], "error_per_step": d["error_per_step"],
            "seconds": round(res["seconds"], 1)}


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| design | model | train rollouts | parameters | val error (8-step mean) | vs constant baseline |",
             "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['design']} | {r['model']} | {r['rollouts']} | {r['parameters']:,} | "
                     f"{r['error']:.3f} | {r['error'] / r['baseline']:.1%} |")
    return "\n".join(lines)


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    designs = sorted({r["design"] for r in rows}, key=[r["design"] for r in rows].index)
    keys = [("gnn", "small"), ("gnn", "large"), ("mlp", "small"), ("mlp", "large"), ("gnn-3-designs", "large")]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    width = 0.8 / len(keys)
    for k, (model, size) in enumerate(keys):
        vals = [next((r["error"] for r in rows if r["design"] == d and r["model"] == model and r["data"] == size),
                     np.nan) for d in designs]
        ax.bar(np.arange(len(designs)) + k * width, vals, width, label=f"{model} ({size} data)")
    base = [next(r["baseline"] for r in rows if r["design"] == d) for d in designs]
    for i, b in enumerate(base):
        ax.hlines(b, i - width / 2, i + 0.8 - width / 2, colors="k", linestyles="--",
                  label="constant baseline" if i == 0 else "_nolegend_")
    ax.set_xticks(np.arange(len(designs)) + 0.4 - width / 2, designs)
    ax.set_yscale("log")
    ax.set_ylabel("validation error, 8-step mean (one-step delta std units)")
    ax.set_title("Model learning: GNN vs MLP, small vs 10x data, one GNN for three designs")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True, help="rollouts from robotd collect")
    p.add_argument("--designs", default="wnwwnw,llllll,lwllwl")
    p.add_argument("--small", type=int, default=30, help="rollouts in the small set (large = 10x)")
    p.add_argument("--steps", type=int, default=600, help="optimiser steps per run")
    p.add_argument("--out", type=Path, default=Path("docs"))
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--ablation", metavar="DESIGN", help="only compare the GNN with and without normalisation")
    a = p.parse_args()
    configure_torch(a.threads)
    if a.ablation:
        print(table(normalisation_ablation(a.data, a.ablation, 10 * a.small, a.steps)))
        return
    rows = run(a.data, a.designs.split(","), a.small, a.steps, a.out)
    print(table(rows))


if __name__ == "__main__":
    main()
