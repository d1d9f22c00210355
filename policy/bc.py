"""Behaviour cloning of the GNN policy on trajectory-optimisation data.

Pairs are (observation at t, action at t+1): the policy sees the previous
control step's observation (PAPER_FACTS.md). Labels per joint: the
executed velocity set point u in [-1, 1] and the feed-forward torque
label = applied torque / effort (zero labels masked). Loss: Gaussian NLL
of both, the torque term weighted (0.25). Measurement noise is added to
the inputs of every batch. Every step uses all designs at once, one
vectorised forward pass over a GraphBatch of all of them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from modules_hw.design import Design
from policy.gnn import ModularGNN, gaussian_nll
from policy.goals import DEFAULT_LIMITS, GoalLimits, velocity_to_displacement
from policy.mbrl_config import BCConfig
from policy.policy_net import PolicyLayout, noise_std, policy_forward
from policy.trajdata import TrajData

__all__ = ["BCData", "bc_pairs", "mirror_pairs", "with_mirror_pairs", "gaussian_nll", "BCResult", "annealed_lr",
           "bc_step", "train_bc"]


@dataclass(frozen=True)
class BCData:
    """One design's behaviour-cloning pairs as tensors."""

    design: Design
    inputs: Tensor
    """[M, in_dim] flat policy inputs (observation at t), noise-free."""
    u: Tensor
    """[M, J] velocity set point labels (action at t+1)."""
    tau: Tensor
    """[M, J] torque labels (torque / effort) of step t+1."""
    tau_mask: Tensor
    """[M, J] 1 where the torque label is non-zero."""
    noise: Tensor
    """[in_dim] measurement-noise std per input column."""

    def __len__(self) -> int:
        return int(self.inputs.shape[0])


def bc_pairs(traj: TrajData, cfg: BCConfig, limits: GoalLimits = DEFAULT_LIMITS) -> BCData:
    """All valid (observation t, action t+1) pairs of one design's runs."""
    layout = PolicyLayout.of(traj.design)
    n_steps = traj.actions.shape[1]
    obs = traj.states[:, : n_steps - 1]
    goal = np.broadcast_to(velocity_to_displacement(traj.goals, limits)[:, None, :], (*obs.shape[:2], 3))
    keep = traj.valid[:, 1:n_steps].reshape(-1)
    effort = traj.effort()
    inputs = layout.inputs(obs, goal).reshape(-1, layout.in_dim)[keep]
    u = traj.actions[:, 1:n_steps].reshape(-1, traj.design.num_joints)[keep]
    tau = (traj.torques[:, 1:n_steps] / effort).reshape(-1, traj.design.num_joints)[keep]
    std = noise_std(traj.design, cfg.noise_rpy, cfg.noise_ang_vel, cfg.noise_joint_angle, cfg.noise_joint_vel)
    f = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)  # noqa: E731
    return BCData(traj.design, f(inputs), f(np.clip(u, -1, 1)), f(np.clip(tau, -1, 1)), f(tau != 0), f(std))


def mirror_pairs(data: BCData) -> BCData:
    """The left/right mirror image of every pair (``policy.mirror``), on the mirror design."""
    from policy.mirror import joint_mirror, policy_input_mirror

    design = data.design.mirror()
    inputs, joints = policy_input_mirror(data.design), joint_mirror(data.design)
    order = torch.as_tensor(joints.index)
    return BCData(design, inputs.torch(data.inputs), joints.torch(data.u), joints.torch(data.tau),
                  data.tau_mask[:, order], data.noise[torch.as_tensor(inputs.index)])


def with_mirror_pairs(data: Sequence[BCData]) -> list[BCData]:
    """``data`` and its mirror pairs, merged per design label (a symmetric design is its own mirror)."""
    merged: dict[str, list[BCData]] = {}
    for d in list(data) + [mirror_pairs(d) for d in data]:
        merged.setdefault(d.design.label(), []).append(d)

    def cat(parts: list[BCData], field: str) -> Tensor:
        return torch.cat([getattr(p, field) for p in parts])

    return [BCData(ps[0].design, cat(ps, "inputs"), cat(ps, "u"), cat(ps, "tau"), cat(ps, "tau_mask"), ps[0].noise)
            for ps in merged.values()]


def _loss(out: tuple[Tensor, Tensor], layout: PolicyLayout, u: Tensor, tau: Tensor, mask: Tensor,
          torque_weight: float, beta: float = 0.0) -> Tensor:
    mean, logvar = out
    uc, tc = torch.from_numpy(layout.u_cols), torch.from_numpy(layout.tau_cols)
    nll_u = gaussian_nll(mean[:, uc], logvar[:, uc], u, beta).mean()
    nll_tau = (gaussian_nll(mean[:, tc], logvar[:, tc], tau, beta) * mask).sum() / mask.sum().clamp(min=1.0)
    return nll_u + torque_weight * nll_tau


@dataclass(frozen=True)
class BCResult:
    """Training figures of one behaviour-cloning stage."""

    train_loss: float
    """Mean training objective over the last 10% of steps (with ``nll_beta`` if set)."""
    val_loss: float
    """Plain NLL (beta 0) on held-out pairs (noise-free), NaN when there are none."""
    val_u_mse: float
    """Mean squared error of the velocity set points on held-out pairs."""
    pairs: int
    """Training pairs over all designs (their mirror images, with ``mirror``, not counted)."""
    steps: int
    """Optimiser steps taken (fewer than configured when the wall-time cap was reached)."""


def _split(data: BCData, frac: float, gen: torch.Generator) -> tuple[BCData, BCData]:
    perm = torch.randperm(len(data), generator=gen)
    n_val = int(len(data) * frac)
    pick = lambda idx: BCData(data.design, data.inputs[idx], data.u[idx], data.tau[idx],  # noqa: E731
                              data.tau_mask[idx], data.noise)
    return pick(perm[n_val:]), pick(perm[:n_val])


def evaluate_bc(net: ModularGNN, data: Sequence[BCData], torque_weight: float) -> tuple[float, float]:
    """(mean loss, mean squared error of u) over ``data`` without noise."""
    data = [d for d in data if len(d)]
    if not data:
        return float("nan"), float("nan")
    with torch.no_grad():
        outs = policy_forward(net, [d.design for d in data], [d.inputs for d in data])
        losses, mses = [], []
        for d, o in zip(data, outs, strict=True):
            layout = PolicyLayout.of(d.design)
            losses.append(float(_loss(o, layout, d.u, d.tau, d.tau_mask, torque_weight)))
            mses.append(float((o[0][:, torch.from_numpy(layout.u_cols)].clamp(-1, 1) - d.u).square().mean()))
    return float(np.mean(losses)), float(np.mean(mses))


def annealed_lr(lr: float, final_factor: float, spent: float) -> float:
    """Cosine from ``lr`` at ``spent`` = 0 to ``lr * final_factor`` at ``spent`` >= 1."""
    f = 0.5 * (1.0 + math.cos(math.pi * min(max(spent, 0.0), 1.0)))
    return lr * (final_factor + (1.0 - final_factor) * f)


def bc_step(net: ModularGNN, opt: torch.optim.Optimizer, train: Sequence[BCData], cfg: BCConfig,
            gen: torch.Generator) -> float:
    """One optimiser step on ``cfg.batch_per_design`` random pairs of every design (noise added); the loss."""
    idx = [torch.randint(len(d), (cfg.batch_per_design,), generator=gen) for d in train]
    inputs = [d.inputs[i] + torch.randn(len(i), d.inputs.shape[1], generator=gen) * d.noise
              for d, i in zip(train, idx, strict=True)]
    outs = policy_forward(net, [d.design for d in train], inputs)
    loss = torch.stack([
        _loss(o, PolicyLayout.of(d.design), d.u[i], d.tau[i], d.tau_mask[i], cfg.torque_weight, cfg.nll_beta)
        for o, d, i in zip(outs, train, idx, strict=True)
    ]).mean()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return float(loss.detach())


def train_bc(
    net: ModularGNN, data: Sequence[BCData], cfg: BCConfig, seed: int = 0, progress: bool = True,
    val_fraction: float = 0.1,
) -> BCResult:
    """Train ``net`` in place (warm start) on all designs' pairs; every step samples every design."""
    from tqdm import trange

    gen = torch.Generator().manual_seed(seed)
    splits = [_split(d, val_fraction, gen) for d in data if len(d) > 1]
    train = [s[0] for s in splits]
    val = [s[1] for s in splits]
    if not train:
        raise ValueError("behaviour cloning needs at least one design with two or more pairs")
    pairs = sum(len(d) for d in train)
    if cfg.mirror:
        train = with_mirror_pairs(train)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    tail: list[float] = []
    start = time.monotonic()
    deadline = start + cfg.max_seconds if cfg.max_seconds > 0 else float("inf")
    bar = trange(cfg.steps, desc="bc", disable=not progress)
    steps_done = 0
    for step in bar:
        now = time.monotonic()
        if now > deadline:
            bar.write(f"bc: wall-time cap of {cfg.max_seconds:.0f} s reached after {step} steps")
            break
        steps_done = step + 1
        if cfg.lr_final_factor != 1.0:
            spent = step / cfg.steps
            if cfg.max_seconds > 0:
                spent = max(spent, (now - start) / cfg.max_seconds)
            for group in opt.param_groups:
                group["lr"] = annealed_lr(cfg.lr, cfg.lr_final_factor, spent)
        loss = bc_step(net, opt, train, cfg, gen)
        tail = (tail + [loss])[-max(10, cfg.steps // 10):]
        if step % 50 == 0:
            bar.set_postfix(loss=f"{loss:.3f}")
    val_loss, val_mse = evaluate_bc(net, val, cfg.torque_weight)
    return BCResult(float(np.mean(tail)) if tail else float("nan"), val_loss, val_mse, pairs, steps_done)
