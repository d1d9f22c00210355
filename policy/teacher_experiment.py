"""What makes the MPC teacher work: the model's loss horizon and the random data's action speed.

For one design, dynamics models are trained on random rollouts in a few
variants and each is judged three ways: the multi-step validation error,
the action-response probe (:mod:`policy.model_probe`) and what matters in
the end, the velocity-matching metric of MPC (box-DDP on the model,
executed in PyBullet) on the six test goals.

Variants (``--variants``, comma-separated):

- ``h1``: one-step loss (sequence length 1);
- ``h9``: the paper's 9-step loss, curriculum 1 -> 9 over the first 80 % of the steps;
- ``h9-fast``: as ``h9``, plus ``--fast-rollouts`` extra rollouts whose spline
  knots are ``--fast-knots`` steps apart instead of 10.

    python -m policy.teacher_experiment --design wnwwnw --rollouts 320 --fast-rollouts 100 \\
        --steps 1500 --work runs/teacher --out docs/teacher_experiment.md

Data are collected into ``--work`` once and reused.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from modules_hw.catalog import DEFAULT_CATALOG
from modules_hw.design import Design
from policy.torch_setup import configure_torch

__all__ = ["run_variant", "main"]

VARIANTS = ("h1", "h9", "h9-fast")


def _data(work: Path, design: Design, rollouts: int, knots: int, tag: str) -> Path:
    from sim_backend.rollouts import collect, design_file

    out = work / f"data-{tag}"
    if not design_file(out, design).exists():
        per_joint = -(-rollouts // design.num_joints)
        collect([design], per_joint, out, workers=2, seed=11 if tag == "fast" else 0, knot_every=knots)
    return out


def run_variant(variant: str, design: Design, data: list[Path], steps: int, batch: int,
                mpc_iters: tuple[int, int] = (10, 6)) -> dict[str, Any]:
    """Train one variant's model, then probe it and run MPC on the six test goals."""
    from policy.data import load_rollouts
    from policy.gnn import GNNConfig
    from policy.mbrl_model import merge_rollouts
    from policy.model import DynamicsModel
    from policy.model_probe import action_response, mpc_score
    from policy.train_model import ModelTrainer, TrainConfig, build_core

    name = design.label()
    parts = [load_rollouts(p, [name])[name] for p in data]
    train, val = parts[0].split(0.1, seed=0)
    if len(parts) > 1:
        train = merge_rollouts([train, *parts[1:]])
    horizon = 1 if variant == "h1" else 9
    cfg = TrainConfig(steps=steps, batch_per_design=batch, lr=2e-3, seq_start=1, seq_max=horizon,
                      seq_every=max(1, int(0.8 * steps) // horizon), designs_start=1, val_every=10**9,
                      val_horizon=4, val_windows=100)
    torch.manual_seed(0)
    core = build_core("gnn", DEFAULT_CATALOG, [name], GNNConfig(hidden=64, internal=48, message=16, lstm_hidden=24))
    model = DynamicsModel(DEFAULT_CATALOG, core, normalise=True)
    trainer = ModelTrainer(model, {name: train}, {name: val}, cfg)
    trainer.fit_normalisation()
    tic = time.perf_counter()
    while trainer.step < steps:
        trainer.train_step()
    seconds = time.perf_counter() - tic
    val_res = trainer.validate()
    model.eval().requires_grad_(False)
    probe = action_response(model, design)
    _, scores = mpc_score(model, design, mpc_iters)
    return {"variant": variant, "train_rollouts": int(train.num_episodes), "steps": steps, "batch": batch,
            "train_seconds": seconds, "val_error": float(val_res["error"]), "val_baseline": float(val_res["baseline"]),
            "probe": asdict(probe), "mpc_per_goal": [float(s) for s in scores], "mpc_metric": float(np.mean(scores))}


def _table(rows: list[dict[str, Any]]) -> str:
    lines = ["| variant | train rollouts | val error (baseline) | response R2 x / y / yaw | gain x / y / yaw "
             "| MPC metric (+x +y +yaw -x -y -yaw) |", "| --- | ---: | ---: | ---: | ---: | --- |"]
    for r in rows:
        p = r["probe"]
        lines.append(
            f"| {r['variant']} | {r['train_rollouts']} | {r['val_error']:.2f} ({r['val_baseline']:.2f}) | "
            + " / ".join(f"{v:.2f}" for v in p["r2"]) + " | " + " / ".join(f"{v:.2f}" for v in p["gain"])
            + f" | **{r['mpc_metric']:.3f}** (" + " ".join(f"{v:.2f}" for v in r["mpc_per_goal"]) + ") |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m policy.teacher_experiment", description=__doc__.split("\n")[0])
    p.add_argument("--design", default="wnwwnw")
    p.add_argument("--rollouts", type=int, default=320, help="random rollouts with knots every 10 steps")
    p.add_argument("--fast-rollouts", type=int, default=100)
    p.add_argument("--fast-knots", type=int, default=3)
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--work", type=Path, default=Path("runs/teacher"))
    p.add_argument("--out", type=Path, default=None, help="write the table (.md) and the rows (.json beside it)")
    argv = sys.argv[1:] if argv is None else argv
    args = p.parse_args(argv)
    configure_torch(1)
    design = Design.from_name(args.design)
    base = _data(args.work, design, args.rollouts, 10, "base")
    rows = []
    for v in args.variants.split(","):
        if v not in VARIANTS:
            p.error(f"unknown variant {v!r}; known: {', '.join(VARIANTS)}")
        data = [base] + ([_data(args.work, design, args.fast_rollouts, args.fast_knots, "fast")] if v == "h9-fast" else [])
        rows.append(run_variant(v, design, data, args.steps, args.batch))
        print(json.dumps(rows[-1]), flush=True)
    table = _table(rows)
    print(table)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.with_suffix(".json").write_text(json.dumps(rows, indent=1))
        args.out.write_text(f"`python -m policy.teacher_experiment {' '.join(argv)}`\n\n{table}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
