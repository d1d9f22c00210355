"""PolicyRunner: one instance per design from shared weights, fast path equal to the module."""

from __future__ import annotations

from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import torch

from modules_hw.catalog import DEFAULT_CATALOG as CAT
from modules_hw.design import Design, all_designs
from policy.checkpoint import CheckpointError, fresh_policy_checkpoint, load_checkpoint, make_manifest
from policy.gnn import GNNConfig, ModularGNN
from policy.graph import GraphBatch
from policy.layouts import model_in_dims, model_out_dims, policy_in_dims, policy_inputs, policy_out_dims
from policy.runtime import CompiledPlan, PolicyInputError, PolicyOutputError, PolicyRunner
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
    base = PolicyRunner.from_checkpoint((net, manifest), mirror_average=False)  # the network's own outputs
    for name in all_designs()[::7] + ["llllll", "wnwwnw", "lllllw"]:
        design = Design.from_name(name)
        runner = base.for_design(design)
        for seed in range(3):
            inputs = _inputs(design, seed)
            for a, b in zip(runner.act(inputs), _reference(net, runner, inputs), strict=True):
                np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("config", [GNNConfig.policy(), replace(TINY, n_int=1), replace(TINY, n_int=3, mlp_layers=1),
                                    replace(TINY, mlp_layers=0)], ids=["paper", "n_int1", "n_int3", "linear"])
def test_compiled_plan_matches_the_module_across_calls(config: GNNConfig) -> None:
    """Slice and scatter gathers, empty ports, three types; buffers reused across calls keep nothing stale."""
    torch.manual_seed(1)
    net = ModularGNN(CAT, policy_in_dims(CAT), policy_out_dims(CAT), config).eval()
    base = PolicyRunner.from_checkpoint((net, make_manifest("policy", "gnn", CAT, config)))
    for name in ["llllll", "lwllwl", "wnwwnw", "lnwwnl", "lllwww"]:
        runner = base.for_design(Design.from_name(name))
        for seed in (0, 1, 0):
            inputs = _inputs(runner.design, seed)  # type: ignore[arg-type]
            for a, b in zip(runner.act(inputs), _reference(net, runner, inputs), strict=True):
                np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_compiled_plan_with_outputs_on_every_type() -> None:
    """The model's sizes: the body has outputs too, so no step's work is left out."""
    torch.manual_seed(2)
    net = ModularGNN(CAT, model_in_dims(CAT), model_out_dims(CAT), TINY).eval()
    graph = GraphBatch.repeat(Design.from_name("lwwwwl"), 1)
    plan = CompiledPlan(net, graph)
    gen = torch.Generator().manual_seed(0)
    inputs = {t: torch.randn(graph.num_modules[t], model_in_dims(CAT)[t], generator=gen) for t in CAT.names}
    for t in plan.types:
        plan.inputs[t][...] = inputs[t].numpy()
    out = plan()
    with torch.no_grad():
        ref = net(graph, inputs)
    assert set(plan.output_slices) == set(plan.types) == {"body", "leg", "wheel"}
    for t, at in plan.output_slices.items():
        np.testing.assert_allclose(out[at].reshape(graph.num_modules[t], -1), ref[t][0].numpy(), rtol=1e-5, atol=1e-6)


def test_compiled_plan_leaves_out_the_bodys_last_update() -> None:
    """For the policy (body without outputs) the last step needs only the body's messages and the legs' cells."""
    net = ModularGNN(CAT, policy_in_dims(CAT), policy_out_dims(CAT), TINY).eval()
    plan = CompiledPlan(net, GraphBatch.repeat(Design.from_name("llllll"), 1))
    rows = [op.args[0].shape[0] for op in plan._ops if isinstance(op, partial) and op.func is np.matmul]
    # body (1 row): input MLP 3, messages 2, cell 1, update MLP 3; legs (6 rows): 3 + 1 + 2 x (1 + 3) + output 3
    assert (rows.count(1), rows.count(6)) == (9, 15)


def test_subnormal_weights_are_flushed_without_changing_the_means() -> None:
    """Subnormal weights (weight decay leaves many) are zeroed in the plan: same means, no slow float path."""
    torch.manual_seed(3)
    net = ModularGNN(CAT, policy_in_dims(CAT), policy_out_dims(CAT), TINY).eval()
    tiny = float(np.finfo(np.float32).tiny)
    with torch.no_grad():
        for p in net.parameters():
            p[torch.rand(p.shape) < 0.3] = tiny / 4
    runner = PolicyRunner.from_checkpoint((net, make_manifest("policy", "gnn", CAT, TINY)), Design.from_name("lwllwl"))
    inputs = _inputs(runner.design)  # type: ignore[arg-type]
    for a, b in zip(runner.act(inputs), _reference(net, runner, inputs), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    weights = [a for op in runner._plan._ops if isinstance(op, partial) and op.func is np.matmul  # type: ignore[union-attr]
               for a in op.args[1:2]]
    assert weights and not any(((w != 0) & (np.abs(w) < tiny)).any() for w in weights)


def test_compiled_plan_weights_are_row_major() -> None:
    """Every matmul weight is row-major: a column-major one (a transposed torch weight) takes a slower BLAS path."""
    net = ModularGNN(CAT, policy_in_dims(CAT), policy_out_dims(CAT), TINY).eval()
    plan = CompiledPlan(net, GraphBatch.repeat(Design.from_name("lwllwl"), 1))
    weights = [op.args[1] for op in plan._ops if isinstance(op, partial) and op.func is np.matmul]
    assert len(weights) > 20
    assert all(w.strides[1] == w.itemsize and w.strides[0] >= w.shape[1] * w.itemsize for w in weights)
