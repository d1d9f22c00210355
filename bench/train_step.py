"""Training-step time of the MBRL loop's two serial stages at one and at two torch threads.

The model fit and behaviour cloning run in the loop's main process, one
after the other, with the config's ``threads`` (``robotd train --threads``
overrides it); the other stages spread their work over worker processes.
This bench times one model-fit step (all 12 training designs, the longest
sequence length) and one cloning step at a config's sizes, at 1 and at 2
threads in the same process, alternating blocks of steps so that both
settings meet the same machine. The data are synthetic rollouts and
random cloning pairs of the right shapes: the step's cost depends on the
shapes, not on the values.

Usage: .venv/bin/python bench/train_step.py [--config configs/cpu_beta.toml] [--repeats 5]
Last line: ``bc_speedup_2_threads: value``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch

from modules_hw.catalog import DEFAULT_CATALOG
from modules_hw.design import Design
from policy.bc import BCData, bc_step
from policy.data import synthetic_rollouts
from policy.mbrl_config import MBRLConfig, load_config
from policy.model import DynamicsModel
from policy.policy_net import PolicyLayout, build_policy
from policy.torch_setup import configure_torch
from policy.train_model import ModelTrainer, TrainConfig, build_core

ROOT = Path(__file__).resolve().parents[1]


def model_stepper(cfg: MBRLConfig) -> Callable[[], float]:
    m = cfg.model
    data = {n: synthetic_rollouts(Design.from_name(n), 40, 100, seed=i) for i, n in enumerate(cfg.designs)}
    train = {n: r.split(0.1)[0] for n, r in data.items()}
    model = DynamicsModel(DEFAULT_CATALOG, build_core("gnn", DEFAULT_CATALOG, list(cfg.designs), m.gnn()))
    tc = TrainConfig(batch_per_design=m.batch_per_design, lr=m.lr, nll_beta=m.nll_beta, seq_start=m.max_seq_len,
                     seq_max=m.max_seq_len, designs_start=len(cfg.designs))
    trainer = ModelTrainer(model, train, {}, tc)
    trainer.fit_normalisation()
    return trainer.train_step


def bc_stepper(cfg: MBRLConfig, pairs: int = 850) -> Callable[[], float]:
    gen = torch.Generator().manual_seed(0)
    data = []
    for n in cfg.designs:
        design = Design.from_name(n)
        lay, joints = PolicyLayout.of(design), design.num_joints
        data.append(BCData(design, torch.randn(pairs, lay.in_dim, generator=gen),
                           torch.rand(pairs, joints, generator=gen) * 2 - 1,
                           torch.rand(pairs, joints, generator=gen) * 2 - 1, torch.ones(pairs, joints),
                           torch.full((lay.in_dim,), 0.01)))
    net = build_policy(DEFAULT_CATALOG, cfg.bc.gnn())
    opt = torch.optim.Adam(net.parameters(), lr=cfg.bc.lr, weight_decay=cfg.bc.weight_decay)
    return lambda: bc_step(net, opt, data, cfg.bc, gen)


def alternate(step: Callable[[], float], per_block: int, repeats: int) -> dict[int, list[float]]:
    """Median-ready times [s] of one step at 1 and 2 threads, in alternating blocks of ``per_block`` steps."""
    times: dict[int, list[float]] = {1: [], 2: []}
    for threads in (1, 2):  # warm-up at both settings
        torch.set_num_threads(threads)
        step()
    for _ in range(repeats):
        for threads in (1, 2):
            torch.set_num_threads(threads)
            t0 = time.perf_counter()
            for _ in range(per_block):
                step()
            times[threads].append((time.perf_counter() - t0) / per_block)
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "cpu_beta.toml")
    ap.add_argument("--repeats", type=int, default=5, help="blocks per thread setting")
    a = ap.parse_args()
    cfg = load_config(a.config)
    configure_torch()
    print(f"config {a.config.name}: {len(cfg.designs)} designs; model hidden {cfg.model.hidden}, batch "
          f"{cfg.model.batch_per_design} x {len(cfg.designs)}, {cfg.model.max_seq_len} predicted steps; policy hidden "
          f"{cfg.bc.hidden}, batch {cfg.bc.batch_per_design} x {len(cfg.designs)}")
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    rows = []
    for name, stepper, per_block in (("model fit", model_stepper(cfg), 3), ("cloning", bc_stepper(cfg), 20)):
        t = alternate(stepper, per_block, a.repeats)
        one, two = statistics.median(t[1]), statistics.median(t[2])
        rows.append((name, one, two))
        print(f"{name}: 1 thread {one * 1e3:.1f} ms/step, 2 threads {two * 1e3:.1f} ms/step, "
              f"speed-up {one / two:.2f}x (blocks: 1 thread {', '.join(f'{v * 1e3:.0f}' for v in t[1])}; "
              f"2 threads {', '.join(f'{v * 1e3:.0f}' for v in t[2])})")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    print("| stage | 1 thread [ms/step] | 2 threads [ms/step] | speed-up |")
    print("| --- | ---: | ---: | ---: |")
    for name, one, two in rows:
        print(f"| {name} | {one * 1e3:.1f} | {two * 1e3:.1f} | {one / two:.2f}x |")
    print(f"model_speedup_2_threads: {rows[0][1] / rows[0][2]:.2f}")
    print(f"bc_speedup_2_threads: {rows[1][1] / rows[1][2]:.2f}")


if __name__ == "__main__":
    main()
