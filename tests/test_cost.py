"""The paper's trajectory cost: weight table from the catalog, targets, exact derivatives."""

from __future__ import annotations

import math

import pytest
import torch
from torch.func import hessian, jacrev

from modules_hw.design import Design
from policy.cost import CostConfig, CostError, joint_terms, paper_cost

F64 = torch.float64


def _on_target(design: Design, batch: int, horizon: int, goals: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
    """States that follow the targets exactly, joints at nominal, zero controls and previous controls."""
    m = design.num_joints
    frac = torch.linspace(0, 1, horizon, dtype=F64)[:, None]
    x = x0.expand(horizon, batch, -1).clone()
    yaw0 = x0[:, 5]
    x[..., 0] = x0[:, 0] + frac * (torch.cos(yaw0) * goals[:, 0] - torch.sin(yaw0) * goals[:, 1])
    x[..., 1] = x0[:, 1] + frac * (torch.sin(yaw0) * goals[:, 0] + torch.cos(yaw0) * goals[:, 1])
    x[..., 5] = yaw0 + frac * goals[:, 2]
    return torch.cat([x, x.new_zeros(horizon, batch, m)], -1)


def _start(design: Design, batch: int) -> torch.Tensor:
    parts = []
    for node in design.modules:
        mtype = design.catalog[node.type]
        s = torch.zeros(batch, mtype.state_dim, dtype=F64)
        if mtype.floating_base:
            s[:, 0], s[:, 1], s[:, 2] = 0.3, -0.2, 0.23
            s[:, 5] = torch.linspace(-2.0, 2.0, batch, dtype=F64)
        else:
            for i, jt in enumerate(j for j in mtype.joints if not j.continuous):
                s[:, i] = jt.nominal
        parts.append(s)
    return torch.cat(parts, -1)


def test_weight_table_follows_the_catalog_rule() -> None:
    terms = joint_terms(Design.from_name("lwnnnn"), CostConfig())
    # body has 12 entries; the leg's three angles come next, then its velocities, then the wheel
    assert [(t.state_index, t.weight) for t in terms] == [(12, 1.5), (13, 3.0), (14, 3.0), (18, 0.4)]
    shoulder = Design.from_name("lwnnnn").catalog["leg"].joint("shoulder").nominal  # solved from the stance geometry
    assert shoulder == pytest.approx(0.1857, abs=1e-4)
    assert [t.nominal for t in terms] == [math.pi / 2, shoulder, math.pi / 2, 0.0]
    assert all(t.gait_phase is None for t in terms)
    gait = joint_terms(Design.from_name("llnnnn"), CostConfig(gait_amplitude=0.65))
    phases = [t.gait_phase for t in gait if t.gait_phase is not None]
    assert phases == [0.0, math.pi]  # port 1 and port 2 legs in opposite tripods


def test_zero_cost_on_target_and_hand_computed_errors() -> None:
    design, batch, horizon = Design.from_name("lwllwl"), 4, 20
    x0 = _start(design, batch)
    goals = torch.tensor([[0.5, 0.0, 0.0], [0.0, 0.4, 0.3], [-0.2, 0.1, -1.0], [0.0, 0.0, 0.0]], dtype=F64)
    cost = paper_cost(design, x0, goals, horizon)
    x = _on_target(design, batch, horizon, goals, x0)
    u = torch.zeros(horizon, batch, design.num_joints, dtype=F64)
    assert torch.allclose(cost.value(x, u), torch.zeros(batch, dtype=F64), atol=1e-20)
    x2 = x.clone()
    x2[7, :, 0] += 0.1  # 0.1 m off in x at one step: 110 * 0.01
    x2[3, :, 5] += 2 * math.pi + 0.2  # yaw off by 0.2 after wrapping: 25 * 0.04
    u2 = u.clone()
    u2[0, :, 4] = 0.5  # control 0.01 * 0.25, slew 7 * 0.25 at step 0 and again at step 1 (back to 0)
    x2[1, :, cost.n - design.num_joints + 4] = 0.5  # the previous control that step 1 sees
    expected = 1.1 + 1.0 + 0.0025 + 2 * 7 * 0.25
    assert torch.allclose(cost.value(x2, u2), torch.full((batch,), expected, dtype=F64))


def test_targets_move_in_the_start_yaw_frame() -> None:
    design = Design.from_name("wnwwnw")
    x0 = _start(design, 1)
    x0[:, 5] = math.pi / 2
    cost = paper_cost(design, x0, torch.tensor([[1.0, 0.0, 0.5]], dtype=F64), horizon=5)
    assert torch.allclose(cost.ref[-1, 0, :2], torch.tensor([0.3, 0.8], dtype=F64))  # forward = +y world
    assert torch.allclose(cost.ref[:, 0, 5], math.pi / 2 + 0.5 * torch.linspace(0, 1, 5, dtype=F64))
    assert torch.allclose(cost.ref[2, 0, :2], torch.tensor([0.3, 0.3], dtype=F64))


def test_derivatives_are_exact() -> None:
    design, batch, horizon = Design.from_name("lwllwl"), 2, 4
    x0 = _start(design, batch)
    cost = paper_cost(design, x0, torch.tensor([[0.3, 0.1, 0.2], [0.0, -0.2, -0.4]], dtype=F64), horizon,
                      CostConfig(gait_amplitude=0.65))
    g = torch.Generator().manual_seed(0)
    x = cost.ref.new_zeros(horizon, batch, cost.n) + 0.2 * torch.randn(horizon, batch, cost.n, generator=g,
                                                                       dtype=F64)
    u = 0.5 * torch.randn(horizon, batch, design.num_joints, generator=g, dtype=F64)
    q = cost.quadratic(x, u)
    for t in range(horizon):
        for b in range(batch):
            def stage(tau: torch.Tensor, t: int = t, b: int = b) -> torch.Tensor:
                xs = x.clone()
                us = u.clone()
                xs = torch.cat([xs[:t], tau[None, None, : cost.n].expand(1, batch, -1), xs[t + 1:]])
                us = torch.cat([us[:t], tau[None, None, cost.n:].expand(1, batch, -1), us[t + 1:]])
                return cost.stage_values(xs, us)[t, b]
            tau = torch.cat([x[t, b], u[t, b]])
            grad, hess = jacrev(stage)(tau), hessian(stage)(tau)
            assert torch.allclose(torch.cat([q.lx[t, b], q.lu[t, b]]), grad, atol=1e-10)
            assert torch.allclose(q.lxx[t, 0], hess[: cost.n, : cost.n], atol=1e-10)
            assert torch.allclose(q.luu[t, 0], hess[cost.n:, cost.n:], atol=1e-10)
            assert torch.allclose(q.lux[t, 0], hess[cost.n:, : cost.n], atol=1e-10)


def test_quad_cost_form_equals_the_cost_up_to_a_constant() -> None:
    design, batch, horizon = Design.from_name("llllll"), 3, 6
    x0 = _start(design, batch)
    x0[:, 5] = 0.1  # no wrapping near the targets
    cost = paper_cost(design, x0, torch.tensor([[0.2, 0.1, 0.3]] * batch, dtype=F64), horizon)
    big_c, small_c = cost.quad_cost()
    g = torch.Generator().manual_seed(1)
    values = []
    for _ in range(3):
        x = x0.expand(horizon, -1, -1)
        x = torch.cat([x, torch.zeros(horizon, batch, design.num_joints, dtype=F64)], -1)
        x = x + 0.1 * torch.randn(x.shape, generator=g, dtype=F64)
        u = 0.3 * torch.randn(horizon, batch, design.num_joints, generator=g, dtype=F64)
        tau = torch.cat([x, u], -1)
        quad = (0.5 * torch.einsum("tbi,tbij,tbj->b", tau, big_c, tau) + (small_c * tau).sum((0, 2)))
        values.append(cost.value(x, u) - quad)
    assert torch.allclose(values[0], values[1]) and torch.allclose(values[0], values[2])


def test_shape_errors_name_the_design() -> None:
    design = Design.from_name("wnwwnw")
    with pytest.raises(CostError, match="wnwwnw"):
        paper_cost(design, torch.zeros(2, 5, dtype=F64), torch.zeros(2, 3, dtype=F64))
