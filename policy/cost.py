"""The paper's trajectory cost, as weighted squared residuals of the states and controls.

Every term of the paper's cost is a weight times a squared residual that is
linear in ``tau_t = [x_t, u_t]`` (angles wrapped to +-pi), so the cost is
held in one generic form, :class:`ResidualCost`:

    l_t(tau_t) = sum_i w_{t,i} r_{t,i}^2,   r_t = S tau_t - ref_t

with exact gradients ``2 S' W r`` and Hessians ``2 S' W S``. The same
numbers give mpc.pytorch's ``QuadCost`` (:meth:`ResidualCost.quad_cost`).

The state the cost sees is the design's flat world-frame state (modules in
design order, per the catalog's layout) followed by the previous control,
so the slew term ``u_t - u_{t-1}`` is a residual of ``tau_t`` too (see
:func:`policy.linearize.with_previous_control`).

Rows of :func:`paper_cost` (PAPER_FACTS.md, "Cost weights"):

- body x, y toward targets moving linearly from the start pose to the goal
  displacement (dx, dy in the start's yaw frame) over the horizon, 110 each;
  yaw likewise toward ``yaw_0 + dyaw``, 25; height toward 0.23 m, 5; roll
  30, pitch 25 (toward 0);
- every control 0.01; every control's change from the previous step 7;
- joint angles, by a rule on the catalog's joint data (no type names):
  in a module type that has a continuous joint, its other joints steer that
  joint (wheel steering): weight ``steer`` toward their nominal angle; in a
  module type without one, every joint is articulated (leg joints): weight
  ``joint`` toward nominal, ``first_joint_scale`` times that on its first
  joint; the optional alternating-tripod term replaces the nominal target
  of articulated joint ``gait_joint`` by ``nominal + A sin(2 pi t / P + phase)``,
  the phase being pi on even ports.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from modules_hw.design import Design
from modules_hw.errors import RobotdError
from policy.ddp import CostQuadratic, DDPConfig, solve
from policy.linearize import Mode, ModelDynamics, PreviousControl, design_angle_mask

if TYPE_CHECKING:
    from policy.model import DynamicsModel

__all__ = [
    "CostError",
    "CostConfig",
    "ResidualCost",
    "JointTerm",
    "joint_terms",
    "paper_cost",
    "PlanConfig",
    "Plan",
    "plan",
]


class CostError(RobotdError, ValueError):
    """A cost whose inputs do not fit the design or each other."""


@dataclass(frozen=True)
class CostConfig:
    """Weights and targets of the paper's trajectory cost."""

    xy: float = 110.0
    """Weight of the body's x and y tracking errors [1/m^2]."""
    yaw: float = 25.0
    """Weight of the body's yaw tracking error [1/rad^2]."""
    height: float = 5.0
    """Weight of the body's height error."""
    height_target: float = 0.23
    """Target body height [m]."""
    roll: float = 30.0
    """Weight of the body's roll (toward 0)."""
    pitch: float = 25.0
    """Weight of the body's pitch (toward 0)."""
    control: float = 0.01
    """Weight of every normalised control."""
    slew: float = 7.0
    """Weight of every control's change from the previous step (incl. the one applied before the horizon)."""
    steer: float = 0.4
    """Weight of steering joints (non-continuous joints of a type with a continuous joint) toward nominal."""
    joint: float = 3.0
    """Weight of articulated joints (types without a continuous joint) toward nominal."""
    first_joint_scale: float = 0.5
    """Factor on the weight of an articulated module's first joint."""
    gait_amplitude: float = 0.0
    """Alternating-tripod amplitude [rad]; 0 turns the term off (the paper's value: 0.65)."""
    gait_period: float = 1.25
    """Alternating-tripod period [s]."""
    gait_joint: int = 1
    """Index of the articulated joint that the tripod term drives (1: the second joint)."""
    dt: float = 1.0 / 12.0
    """Control period [s] (for the tripod term's clock)."""


@dataclass(frozen=True)
class ResidualCost:
    """``sum_t sum_i w_{t,i} (S tau_t - ref_t)_i^2`` for ``tau_t = [x_t, u_t]``; rows in ``wrap`` wrapped."""

    selection: Tensor
    """``S [R, n + m]``."""
    weights: Tensor
    """``w [T, R]``."""
    ref: Tensor
    """``ref [T, B, R]``."""
    wrap: Tensor
    """``[R]`` bool: residuals wrapped to +-pi (angles)."""
    n: int
    """State dimension (the first ``n`` columns of ``S``)."""

    def residual(self, x: Tensor, u: Tensor) -> Tensor:
        tau = torch.cat([x, u], -1)
        r = tau @ self.selection.T.to(tau.dtype) - self.ref.to(tau.dtype)
        return torch.where(self.wrap, torch.remainder(r + math.pi, 2 * math.pi) - math.pi, r)

    def value(self, x: Tensor, u: Tensor) -> Tensor:
        """Total cost ``[..., B]`` of ``x [..., T, B, n]``, ``u [..., T, B, m]``."""
        r = self.residual(x, u)
        return (self.weights.to(r.dtype)[:, None, :] * r * r).sum((-1, -3))

    def stage_values(self, x: Tensor, u: Tensor) -> Tensor:
        """Cost per step ``[T, B]``."""
        r = self.residual(x, u)
        return (self.weights.to(r.dtype)[:, None, :] * r * r).sum(-1)

    def quadratic(self, x: Tensor, u: Tensor) -> CostQuadratic:
        """Exact gradients and Hessians at ``x [T, B, n]``, ``u [T, B, m]``."""
        s = self.selection.to(x.dtype)
        w = self.weights.to(x.dtype)
        grad = 2.0 * (w[:, None, :] * self.residual(x, u)) @ s  # [T, B, n + m]
        hess = 2.0 * torch.einsum("ri,tr,rj->tij", s, w, s)[:, None]  # [T, 1, n+m, n+m]
        n = self.n
        return CostQuadratic(grad[..., :n], grad[..., n:], hess[..., :n, :n], hess[..., n:, n:], hess[..., n:, :n])

    def select(self, index: Tensor) -> ResidualCost:
        """The cost of trajectories ``index`` only."""
        return replace(self, ref=self.ref[:, index])

    def quad_cost(self) -> tuple[Tensor, Tensor]:
        """mpc.pytorch's ``QuadCost(C [T, B, d, d], c [T, B, d])``: ``1/2 tau'C tau + c'tau`` (no wrapping)."""
        s, w = self.selection, self.weights
        hess = 2.0 * torch.einsum("ri,tr,rj->tij", s, w, s)
        lin = -2.0 * (w[:, None, :] * self.ref) @ s
        batch = self.ref.shape[1]
        return hess[:, None].expand(-1, batch, -1, -1).contiguous(), lin


@dataclass(frozen=True)
class JointTerm:
    """One joint angle's cost row: where it sits in the state, its weight and target."""

    state_index: int
    """Index of the angle in the design's flat state."""
    weight: float
    """Weight of its squared error."""
    nominal: float
    """Target angle [rad] (before the optional tripod term)."""
    gait_phase: float | None
    """Phase of the tripod term [rad] when this joint carries it, else None."""


def joint_terms(design: Design, config: CostConfig) -> list[JointTerm]:
    """The per-joint weight table of a design, derived from the catalog (module docstring)."""
    terms: list[JointTerm] = []
    offset = 0
    for node in design.modules:
        mtype = design.catalog[node.type]
        if not mtype.floating_base:
            steering = any(j.continuous for j in mtype.joints)
            angled = [j for j in mtype.joints if not j.continuous]
            for i, jt in enumerate(angled):
                weight = config.steer if steering else config.joint * (config.first_joint_scale if i == 0 else 1.0)
                gait = not steering and config.gait_amplitude > 0 and i == config.gait_joint
                phase = math.pi * (((node.port or 1) - 1) % 2) if gait else None
                terms.append(JointTerm(offset + i, weight, jt.nominal, phase))
        offset += mtype.state_dim
    return terms


def _state_dim(design: Design) -> int:
    return sum(design.catalog[m.type].state_dim for m in design.modules)


def _body_rows(design: Design) -> dict[str, int]:
    fields = design.catalog[design.root.type].state_fields
    return {name: fields.index(name) for name in ("x", "y", "z", "roll", "pitch", "yaw")}


def _body_refs(x0: Tensor, goals: Tensor, rows: dict[str, int], horizon: int, config: CostConfig) -> Tensor:
    """``[T, B, 6]`` targets of x, y, z, roll, pitch, yaw."""
    frac = torch.linspace(0.0, 1.0, horizon, dtype=x0.dtype, device=x0.device)[:, None]
    yaw0 = x0[:, rows["yaw"]]
    c, s = torch.cos(yaw0), torch.sin(yaw0)
    dx = c * goals[:, 0] - s * goals[:, 1]
    dy = s * goals[:, 0] + c * goals[:, 1]
    tx = x0[:, rows["x"]] + frac * dx
    ty = x0[:, rows["y"]] + frac * dy
    tyaw = yaw0 + frac * goals[:, 2]
    z = torch.full_like(tx, config.height_target)
    zero = torch.zeros_like(tx)
    return torch.stack([tx, ty, z, zero, zero, tyaw], -1)


def _joint_refs(terms: list[JointTerm], t0: Tensor, horizon: int, config: CostConfig) -> Tensor:
    """``[T, B, J]`` joint targets (nominal, or the tripod's sinusoid)."""
    steps = torch.arange(horizon, dtype=t0.dtype, device=t0.device)[:, None]
    clock = 2 * math.pi * (t0[None, :] + steps * config.dt) / config.gait_period  # [T, B]
    cols = [
        torch.full_like(clock, term.nominal) if term.gait_phase is None
        else term.nominal + config.gait_amplitude * torch.sin(clock + term.gait_phase)
        for term in terms
    ]
    return torch.stack(cols, -1) if cols else clock.new_zeros(horizon, t0.shape[0], 0)


def paper_cost(
    design: Design,
    x0: Tensor,
    goals: Tensor,
    horizon: int = 20,
    config: CostConfig = CostConfig(),
    t0: Tensor | None = None,
) -> ResidualCost:
    """The paper's cost for ``B`` trajectories of one design.

    ``x0 [B, n]``: start states (flat world frame); ``goals [B, 3]``: dx, dy
    in the start's yaw frame [m] and dyaw [rad] over the horizon; ``t0 [B]``:
    start times [s] of the tripod clock (default 0). The cost's state is
    ``[x, u_prev]`` (``n + m`` entries) and its control ``u`` (``m``).
    """
    n, m = _state_dim(design), design.num_joints
    if x0.dim() != 2 or x0.shape[1] != n or goals.shape != (x0.shape[0], 3):
        raise CostError(
            f"design {design.label()} has {n} state entries: expected x0 [B, {n}] and goals [B, 3], "
            f"got {tuple(x0.shape)} and {tuple(goals.shape)}"
        )
    rows, terms = _body_rows(design), joint_terms(design, config)
    batch, dim = x0.shape[0], n + 2 * m
    r_body, r_joint = 6, len(terms)
    sel = torch.zeros(r_body + r_joint + 2 * m, dim, dtype=x0.dtype)
    for i, name in enumerate(("x", "y", "z", "roll", "pitch", "yaw")):
        sel[i, rows[name]] = 1.0
    for i, term in enumerate(terms):
        sel[r_body + i, term.state_index] = 1.0
    ctrl = torch.arange(m)
    sel[r_body + r_joint + ctrl, n + m + ctrl] = 1.0  # u_t
    sel[r_body + r_joint + m + ctrl, n + m + ctrl] = 1.0  # u_t - u_prev
    sel[r_body + r_joint + m + ctrl, n + ctrl] = -1.0
    c = config
    w = torch.tensor([c.xy, c.xy, c.height, c.roll, c.pitch, c.yaw] + [t.weight for t in terms]
                     + [c.control] * m + [c.slew] * m, dtype=x0.dtype)
    start = torch.zeros(batch, dtype=x0.dtype) if t0 is None else t0.to(x0.dtype)
    ref = torch.cat([
        _body_refs(x0, goals.to(x0.dtype), rows, horizon, c),
        _joint_refs(terms, start, horizon, c),
        x0.new_zeros(horizon, batch, 2 * m),
    ], -1)
    wrap = torch.zeros(sel.shape[0], dtype=torch.bool)
    wrap[[3, 4, 5]] = True
    dev = x0.device
    return ResidualCost(sel.to(dev), w.expand(horizon, -1).to(dev), ref, wrap.to(dev), n + m)


# -- planning on the learned model --------------------------------------------------------


@dataclass(frozen=True)
class PlanConfig:
    """Settings of one batched trajectory optimisation on the learned model."""

    horizon: int = 20
    """States per plan including the start (the paper's T = 20)."""
    ddp: DDPConfig = field(default_factory=DDPConfig)
    """Solver settings (iterations: 12 on a first solve, 9 on later ones)."""
    cost: CostConfig = field(default_factory=CostConfig)
    """Cost weights and targets."""
    linearize: Mode = "gnn"
    """How the model is differentiated: ``gnn`` (exact, block-structured: each output row only through the
    networks it depends on; ``rev`` for dynamics that are not a GNN model), ``rev``, ``loop``, ``fwd`` or
    ``fd``; see :mod:`policy.linearize`."""
    chunk: int | None = 8
    """Basis directions per batched Jacobian call (bounds memory); None: all at once."""
    low_precision: bool = False
    """Linearise with bfloat16 matrix products (faster, about 1e-2 relative error; see policy.linearize)."""


@dataclass
class Plan:
    """Optimised plans for ``B`` trajectories of one design."""

    states: Tensor
    """Planned flat world-frame states ``[T, B, n]`` (row 0: the starts)."""
    actions: Tensor
    """Planned actions ``[T, B, m]`` in [lower, upper]; execute the first ones."""
    cost: Tensor
    """Final cost per trajectory ``[B]``."""
    history: Tensor
    """Cost after each DDP iteration ``[iterations + 1, B]``."""
    timings: dict[str, float]
    """Seconds per solver phase."""


def plan(
    model: DynamicsModel,
    design: Design,
    start_states: Tensor,
    goals: Tensor,
    seeds: Tensor | None = None,
    config: PlanConfig = PlanConfig(),
    prev_actions: Tensor | None = None,
    t0: Tensor | None = None,
) -> Plan:
    """Box-DDP on the model's mean for ``B`` trajectories of ``design``.

    ``start_states [B, n]`` flat world-frame states; ``goals [B, 3]``
    horizon displacements (dx, dy in the start's yaw frame, dyaw);
    ``seeds [T, B, m]`` initial actions (default zeros, e.g. a policy
    rolled out on the model); ``prev_actions [B, m]`` the actions applied
    just before the start (slew term; default zeros); ``t0 [B]`` tripod
    clock at the start [s].
    """
    f = ModelDynamics(model, design)
    n, m, batch = f.state_dim, f.action_dim, start_states.shape[0]
    dtype = start_states.dtype
    if seeds is None:
        seeds = start_states.new_zeros(config.horizon, batch, m)
    if seeds.shape != (config.horizon, batch, m):
        raise CostError(f"seeds must be [T={config.horizon}, B={batch}, m={m}], got {tuple(seeds.shape)}")
    prev = start_states.new_zeros(batch, m) if prev_actions is None else prev_actions.to(dtype)
    cost = paper_cost(design, start_states, goals, config.horizon, config.cost, t0)
    dyn = PreviousControl(f, n, config.linearize, config.chunk, config.low_precision)
    z0 = torch.cat([start_states, prev], -1)
    mask = design_angle_mask(design, m).to(start_states.device)
    res = solve(dyn, cost, z0, seeds.to(dtype), config.ddp, dyn.jacobians, mask)
    return Plan(res.x[..., :n], res.u, res.cost, res.history, res.timings)
