"""The modular GNN policy: layouts of its flat per-design inputs and outputs.

The policy is a :class:`policy.gnn.ModularGNN` with the per-type widths of
:mod:`policy.layouts` (body: roll, pitch, yaw-frame angular velocity and the
goal displacement; limbs: joint angles and velocities; outputs per joint:
normalised velocity set point and feed-forward torque). This module turns
flat world-frame states of a design (the rollout format) into flat policy
inputs, and maps joint-order actions and torques into the output layout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from modules_hw.catalog import Catalog
from modules_hw.design import Design
from policy import layouts
from policy.gnn import GNNConfig, ModularGNN
from policy.graph import GraphBatch

__all__ = [
    "PolicyLayout",
    "build_policy",
    "policy_forward",
    "noise_std",
    "init_weights",
]


def build_policy(catalog: Catalog, config: GNNConfig) -> ModularGNN:
    """A fresh GNN policy with the policy layouts of ``catalog`` (see :func:`init_weights`)."""
    net = ModularGNN(catalog, layouts.policy_in_dims(catalog), layouts.policy_out_dims(catalog), config)
    init_weights(net)
    return net


def init_weights(net: torch.nn.Module) -> None:
    """He-uniform weights, zero biases on every linear layer.

    With PyTorch's default initialisation the signal through the GNN's
    chain of about 16 layers (input MLP, two rounds of message, cell and
    update MLP, output MLP) shrinks to about 1e-6 of its input, so the
    outputs barely depend on the inputs at first and behaviour cloning
    stalls; with He initialisation the sensitivity starts near 0.1.
    """
    for mod in net.modules():
        if isinstance(mod, torch.nn.Linear):
            torch.nn.init.kaiming_uniform_(mod.weight, nonlinearity="relu")
            torch.nn.init.zeros_(mod.bias)


@dataclass(frozen=True)
class PolicyLayout:
    """Index tables of one design's flat states, policy inputs and policy outputs."""

    design: Design
    state_slices: tuple[slice, ...]
    """Per module: its columns in the flat state (catalog layout, design order)."""
    u_cols: np.ndarray
    """Per joint (joint order): the output column of its velocity set point."""
    tau_cols: np.ndarray
    """Per joint (joint order): the output column of its feed-forward torque."""
    in_dim: int
    """Width of the flat policy input."""
    out_dim: int
    """Width of the flat policy output."""

    @classmethod
    def of(cls, design: Design) -> PolicyLayout:
        key = design.label()
        hit = _LAYOUTS.get(key)
        if hit is None:
            hit = _LAYOUTS[key] = _layout(design)
        return hit

    def inputs(self, flat_states: np.ndarray, goal_displacement: np.ndarray) -> np.ndarray:
        """Flat states ``[..., S]`` + goal displacements ``[..., 3]`` -> flat policy inputs ``[..., in_dim]``."""
        states = [flat_states[..., s] for s in self.state_slices]
        parts = layouts.policy_inputs(self.design, states, np.asarray(goal_displacement))
        return np.concatenate(parts, axis=-1)

    def actions(self, outputs: np.ndarray) -> np.ndarray:
        """Flat policy outputs ``[..., out_dim]`` -> velocity set points ``[..., J]`` in [-1, 1]."""
        return np.clip(outputs[..., self.u_cols], -1.0, 1.0)


_LAYOUTS: dict[str, PolicyLayout] = {}


def _layout(design: Design) -> PolicyLayout:
    cat = design.catalog
    slices, start = [], 0
    u_cols: list[int] = []
    tau_cols: list[int] = []
    out_start = 0
    for m in design.modules:
        t = cat[m.type]
        slices.append(slice(start, start + t.state_dim))
        start += t.state_dim
        u_cols += [out_start + k for k in range(t.num_joints)]
        tau_cols += [out_start + t.num_joints + k for k in range(t.num_joints)]
        out_start += 2 * t.num_joints
    in_dims = layouts.policy_in_dims(cat)
    in_dim = sum(in_dims[m.type] for m in design.modules)
    return PolicyLayout(design, tuple(slices), np.array(u_cols, dtype=np.int64),
                        np.array(tau_cols, dtype=np.int64), in_dim, out_start)


def noise_std(design: Design, rpy: float, ang_vel: float, joint_angle: float, joint_vel: float) -> np.ndarray:
    """Measurement-noise std per flat policy-input column (the goal gets none)."""
    parts = []
    for m in design.modules:
        t = design.catalog[m.type]
        if t.floating_base:
            n_goal = layouts.GOAL_DIM
            parts.append(np.array([rpy, rpy, ang_vel, ang_vel, ang_vel] + [0.0] * n_goal))
        else:
            parts.append(np.where(np.array(t.angle_mask), joint_angle, joint_vel))
    return np.concatenate(parts).astype(np.float32)


def policy_forward(
    net: ModularGNN, designs: list[Design], flat_inputs: list[torch.Tensor]
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per design group: flat inputs ``[n_g, in_dim]`` -> (mean, log-variance) ``[n_g, out_dim]``."""
    counts = [int(x.shape[0]) for x in flat_inputs]
    graph = GraphBatch.from_designs(designs, counts)
    if len(graph.groups) != len(designs):
        raise ValueError("policy_forward needs distinct consecutive designs (merge equal ones first)")
    per_type = graph.pack(flat_inputs, net.in_dims)
    out = net(graph, per_type)
    means = graph.unpack({t: out[t][0] for t in out}, net.out_dims)
    logvars = graph.unpack({t: out[t][1] for t in out}, net.out_dims)
    return list(zip(means, logvars, strict=True))
