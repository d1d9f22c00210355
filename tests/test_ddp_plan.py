"""plan(): box-DDP on a learned model of a design with the paper's cost."""

from __future__ import annotations

import torch

from modules_hw.catalog import DEFAULT_CATALOG
from modules_hw.design import Design
from policy.cost import PlanConfig, paper_cost, plan
from policy.ddp import DDPConfig, rollout
from policy.gnn import GNNConfig, ModularGNN
from policy.layouts import model_in_dims, model_out_dims
from policy.linearize import ModelDynamics, PreviousControl
from policy.model import DynamicsModel


def test_plan_lowers_the_paper_cost_within_the_box() -> None:
    torch.manual_seed(0)
    cat, design, batch = DEFAULT_CATALOG, Design.from_name("wnwwnw"), 6
    core = ModularGNN(cat, model_in_dims(cat), model_out_dims(cat), GNNConfig(hidden=32, internal=16, message=8,
                                                                             lstm_hidden=8))
    model = DynamicsModel(cat, core).requires_grad_(False)
    f = ModelDynamics(model, design)
    x0 = torch.zeros(batch, f.state_dim)
    x0[:, 2] = 0.23
    goals = torch.tensor([[0.4, 0.0, 0.0], [0.0, 0.4, 0.0], [0.0, 0.0, 0.8]] * 2)
    config = PlanConfig(horizon=8, ddp=DDPConfig(iterations=5))
    result = plan(model, design, x0, goals, config=config)
    assert result.states.shape == (8, batch, f.state_dim) and result.actions.shape == (8, batch, f.action_dim)
    assert result.actions.abs().max() <= 1.0
    assert (result.history[1:] <= result.history[:-1]).all() and (result.cost < result.history[0]).all()
    # the plan is what the model does under its actions, and its cost is the paper cost of that
    dyn = PreviousControl(f, f.state_dim)
    z = rollout(dyn, torch.cat([x0, torch.zeros(batch, f.action_dim)], -1), result.actions)
    assert torch.allclose(z[..., : f.state_dim], result.states, atol=1e-5)
    cost = paper_cost(design, x0, goals, 8)
    assert torch.allclose(cost.value(z, result.actions), result.cost, rtol=1e-5)
