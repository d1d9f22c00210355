"""PolicyRunner: one instance per design from shared weights, fast path equal to the module."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from modules_hw.catalog import DEFAULT_CATALOG as CAT
from modules_hw.design import Design, all_designs
from policy.checkpoint import CheckpointError, fresh_policy_checkpoint, load_checkpoint, make_manifest
from policy.gnn import GNNConfig, ModularGNN
from policy.layouts import policy_in_dims, policy_inputs, policy_out_dims
from policy.runtime import PolicyInputError, PolicyOutputError, PolicyRunner
from policy.train_model import build_core

TINY = GNNConfig(internal=16, message=8, lstm_hidden=8, hidden=32, mlp_layers=2)


def _inputs(design: Design, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    states = [rng.normal(size=CAT[m.type].state_dim) for m in design.modules]
    return policy_inputs(design, states, np.array([0.1, -0.05, 0.2]))


def _reference(net: torch.nn.Module, runner: PolicyRunner, inputs: list[np.ndarray]) -> list[np.ndarray]:
    graph = runner._graph
    flat = torch.from_numpy(np.concatenate(inputs).astype(np.float32))[None]
    with torch.no_grad():
        out = net(graph, graph.pack([flat], policy_in_dims(CAT)))
        means = graph.unpack({t: out[t][0] for t in CAT.names}, policy_out_dims(CAT))[0][0].numpy()
    widths = [policy_out_dims(CAT)[m.type] for m in runner.design.modules]  # type: ignore[union-attr]
    return np.split(means, np.cumsum(widths)[:-1])


def test_runner_matches_the_network_on_many_designs(tmp_path: Path) -> None:
    path = fresh_policy_checkpoint(tmp_path / "p", config=TINY)
    net, manifest = load_checkpoint(path, kind="policy")
    base = PolicyRunner.from_checkpoint((net, manifest))
    assert base.dt == pytest.approx(1 / 12) and base.goal_limits["max_speed"] == pytest.approx(0.314)
    assert base.limits.max_yaw_rate == pytest.approx(1.1)
    for name in all_designs()[::11]:
        design = Design.from_name(name)
        runner = base.for_design(design)
        inputs = _inputs(design)
        out = runner.act(inputs)
        assert [o.shape[0] for o in out] == [2 * CAT[m.type].num_joints for m in design.modules]
        for a, b in zip(out, _reference(net, runner, inputs), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
        assert out[0].size == 0  # the body has no joints


def test_mlp_policies_run_through_the_same_runner() -> None:
    torch.manual_seed(0)
    core = build_core("hc-mlp", CAT, [], TINY, policy_in_dims(CAT), policy_out_dims(CAT))
    manifest = make_manifest("policy", "hc-mlp", CAT, TINY)
    design = Design.from_name("lwllwl")
    runner = PolicyRunner.from_checkpoint((core, manifest), design)
    out = runner.act(_inputs(design))
    for a, b in zip(out, _reference(core, runner, _inputs(design)), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_bad_inputs_and_non_finite_outputs_raise(tmp_path: Path) -> None:
    design = Design.from_name("llllll")
    runner = PolicyRunner.from_checkpoint(fresh_policy_checkpoint(tmp_path / "p", config=TINY), design)
    inputs = _inputs(design)
    with pytest.raises(PolicyInputError, match="7 modules, got 6"):
        runner.act(inputs[:6])
    with pytest.raises(PolicyInputError, match="wrong size"):
        runner.act([inputs[0]] + [np.zeros(3)] * 6)
    inputs[2] = np.full_like(inputs[2], np.nan)
    with pytest.raises(PolicyOutputError, match="non-finite policy output .* not sent"):
        runner.act(inputs)
    with pytest.raises(PolicyInputError, match="bind a design"):
        PolicyRunner.from_checkpoint(tmp_path / "p").act(inputs)


def test_unknown_module_type_is_refused_by_name() -> None:
    from modules_hw.catalog import BODY, LEG, Catalog

    legs = Catalog((BODY, LEG))
    net = ModularGNN(legs, policy_in_dims(legs), policy_out_dims(legs), TINY)
    runner = PolicyRunner.from_checkpoint((net, make_manifest("policy", "gnn", legs, TINY)))
    runner.for_design(Design.from_name("llllll"))
    with pytest.raises(CheckpointError, match="'wheel'"):
        runner.for_design(Design.from_name("wnwwnw"))


def test_shipped_policy_plan_matches_the_module_forward() -> None:
    """The static per-design plan gives the shipped weights' module outputs within 1e-5 on every design kind."""
    root = Path(__file__).resolve().parents[1] / "robotd" / "assets" / "policy"
    net, manifest = load_checkpoint(root, kind="policy")
    base = PolicyRunner.from_checkpoint((net, manifest))
    for name in all_designs()[::7] + ["llllll", "wnwwnw", "lllllw"]:
        design = Design.from_name(name)
        runner = base.for_design(design)
        for seed in range(3):
            inputs = _inputs(design, seed)
            for a, b in zip(runner.act(inputs), _reference(net, runner, inputs), strict=True):
                np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
