"""What smaller hidden widths of the dynamics GNN cost in accuracy, and what they save in step time.

At batch 500 the training step is compute-bound (bench/gnn_throughput.py),
so beyond a faster step the lever is fewer FLOPs. This trains the dynamics
model (paper sizes except the hidden width of the input, update and output
MLPs) briefly on the same small synthetic data (policy.data.synthetic_rollouts:
lagged joints, a body pushed by its limbs; no simulator) for each hidden
width, and reports:

- the multi-step validation error (units of the one-step delta std, mean
  over the predicted steps; the zero-change baseline is 1-ish) after the
  same number of steps with the same windows and seeds;
- the median training-step time of that run and the model's matmul FLOPs
  per training sample (forward + backward), both relative to hidden 350.

A short schedule says which widths learn as fast per step, not what each
converges to. Last line: ``val_error_ratio_h<smallest>_vs_h<first>: value``. Usage:

    .venv/bin/python bench/gnn_hidden_sizes.py [--steps 120] [--hidden 350 175 88] [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from dataclasses import replace

import torch

from modules_hw.catalog import DEFAULT_CATALOG as CAT
from modules_hw.design import Design
from policy.data import synthetic_rollouts
from policy.gnn import GNNConfig, ModularGNN
from policy.graph import GraphBatch
from policy.model import DynamicsModel
from policy.train_model import ModelTrainer, TrainConfig, build_core

DESIGNS = ("llllll", "wnwwnw", "lwllwl")


def flops_per_sample(gnn: ModularGNN) -> float:
    """Matmul FLOPs of one forward + backward per graph, averaged over :data:`DESIGNS`."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from gnn_throughput import step_flops

    graph = GraphBatch.from_designs([Design.from_name(n) for n in DESIGNS])
    return step_flops(gnn, graph) / len(DESIGNS)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=120, help="optimiser steps per width")
    parser.add_argument("--hidden", type=int, nargs="+", default=[350, 175, 88])
    parser.add_argument("--batch", type=int, default=64, help="windows per design per step")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    train = {n: synthetic_rollouts(Design.from_name(n), 24, 60, seed=1) for n in DESIGNS}
    val = {n: synthetic_rollouts(Design.from_name(n), 8, 60, seed=2) for n in DESIGNS}
    tc = TrainConfig(steps=args.steps, batch_per_design=args.batch, seq_start=1, seq_max=3,
                     seq_every=max(args.steps // 3, 1), designs_start=len(DESIGNS), val_every=args.steps,
                     val_horizon=5, val_windows=200)
    print(f"threads {args.threads}; load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}; "
          f"{args.steps} steps x {args.batch} windows x {len(DESIGNS)} designs (synthetic), horizon 1-3")
    rows = []
    for hidden in args.hidden:
        cfg = replace(GNNConfig(), hidden=hidden)
        torch.manual_seed(0)
        model = DynamicsModel(CAT, build_core("gnn", CAT, list(DESIGNS), cfg))
        trainer = ModelTrainer(model, train, val, replace(tc))
        trainer.fit_normalisation()
        first = trainer.validate()
        times = []
        for _ in range(args.steps):
            t = time.perf_counter()
            trainer.train_step()
            times.append(time.perf_counter() - t)
        last = trainer.validate()
        core = model.core
        assert isinstance(core, ModularGNN)
        rows.append((hidden, core.num_parameters(), flops_per_sample(core), statistics.median(times),
                     first["error"], last["error"], last["baseline"]))
    ref = rows[0]
    print(f"| hidden | parameters | FLOPs/sample (rel.) | step [ms] (rel.) | val. error start | "
          f"val. error after {args.steps} | zero-change baseline |")
    print("|---|---|---|---|---|---|---|")
    for hidden, params, fl, step, e0, e1, base in rows:
        print(f"| {hidden} | {params:,} | {fl / 1e6:.1f} M ({fl / ref[2]:.2f}) | {step * 1e3:.0f} ({step / ref[3]:.2f}) "
              f"| {e0:.3f} | {e1:.3f} | {base:.3f} |")
    print(f"load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    small = rows[-1]
    print(f"val_error_ratio_h{small[0]}_vs_h{ref[0]}: {small[5] / ref[5]:.2f}")


if __name__ == "__main__":
    main()
