"""Behaviour cloning: pairs are (observation t, action t+1), noise and masks apply, and it learns."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from modules_hw.catalog import DEFAULT_CATALOG
from modules_hw.design import Design
from policy.bc import bc_pairs, evaluate_bc, train_bc
from policy.gnn import GNNConfig
from policy.mbrl_config import BCConfig
from policy.policy_net import PolicyLayout, build_policy
from policy.trajdata import TrajData, load_trajdata, save_trajdata

TINY = GNNConfig(internal=24, message=8, lstm_hidden=12, hidden=48)


def _synthetic(name: str, runs: int, steps: int, seed: int) -> TrajData:
    """Runs whose action at t+1 depends on the goal and the body's roll at t."""
    d = Design.from_name(name)
    rng = np.random.default_rng(seed)
    s_dim = sum(d.catalog[m.type].state_dim for m in d.modules)
    states = rng.normal(0, 0.1, (runs, steps + 1, s_dim))
    goals = np.stack([rng.uniform(-0.3, 0.3, runs), np.zeros(runs), rng.uniform(-1, 1, runs)], -1)
    target = 0.6 * np.tanh(goals[:, None, 0] / 0.1) + 2.0 * states[:, :steps, 3]  # from step t
    actions = np.zeros((runs, steps, d.num_joints))
    actions[:, 1:] = np.clip(target[:, :-1], -1, 1)[..., None]  # executed at t+1
    effort = np.array([j.effort for m in d.modules for j in d.catalog[m.type].joints])
    torques = 0.2 * actions * effort
    torques[:, :, 0] = 0.0  # missing torque labels: masked
    valid = np.ones((runs, steps), bool)
    return TrajData(d, states, actions, torques, valid, goals)


def test_pairs_use_next_action_and_mask_zero_torques(tmp_path: Path) -> None:
    data = _synthetic("lnwwnl", runs=3, steps=6, seed=0)
    data = replace(data, valid=data.valid.copy())
    data.valid[0, 3:] = False  # run 0 flipped at step 3
    path = save_trajdata(data, tmp_path / "lnwwnl.npz")
    back = load_trajdata(path)
    np.testing.assert_allclose(back.actions, data.actions, atol=1e-6)
    pairs = bc_pairs(back, BCConfig())
    assert len(pairs) == 3 * 5 - 3  # steps 1..5 per run; run 0 loses steps 3, 4, 5
    layout = PolicyLayout.of(data.design)
    assert pairs.inputs.shape == (len(pairs), layout.in_dim)
    # first pair: observation of run 0 at step 0, action of step 1
    np.testing.assert_allclose(pairs.u[0].numpy(), data.actions[0, 1], atol=1e-6)
    np.testing.assert_allclose(pairs.inputs[0, :2].numpy(), data.states[0, 0, 3:5], atol=1e-6)
    assert pairs.tau_mask[:, 0].sum() == 0 and pairs.tau_mask[:, 1:].all()
    # noise: rpy 2e-3 on the body's roll/pitch, none on the goal
    np.testing.assert_allclose(pairs.noise[:8].numpy(), [2e-3, 2e-3, 5e-3, 5e-3, 5e-3, 0, 0, 0], rtol=1e-6)


def test_behaviour_cloning_learns_the_goal_dependence() -> None:
    torch.manual_seed(0)
    torch.set_num_threads(1)
    cfg = BCConfig(steps=200, batch_per_design=64, lr=3e-3)
    data = [bc_pairs(_synthetic(n, runs=40, steps=12, seed=i), cfg) for i, n in enumerate(["wnwwnw", "lnllnl"])]
    net = build_policy(DEFAULT_CATALOG, TINY)
    before = evaluate_bc(net, data, cfg.torque_weight)
    result = train_bc(net, data, cfg, seed=0, progress=False)
    variance = float(np.mean([float(d.u.var()) for d in data]))
    assert result.val_u_mse < 0.1 * variance, (result, variance)
    assert result.val_loss < before[0] - 0.5
    assert result.pairs > 0


def test_annealed_learning_rate_runs_from_lr_to_its_final_factor() -> None:
    from policy.bc import annealed_lr

    lrs = [annealed_lr(3e-3, 0.1, s) for s in np.linspace(-0.5, 1.5, 41)]
    assert lrs[0] == 3e-3 and abs(lrs[-1] - 3e-4) < 1e-12
    assert abs(annealed_lr(3e-3, 0.1, 0.5) - 3e-3 * 0.55) < 1e-12
    assert all(a >= b for a, b in zip(lrs, lrs[1:], strict=False))
    assert annealed_lr(3e-3, 1.0, 0.7) == 3e-3  # factor 1: constant, the paper's


def test_annealed_cloning_ends_at_the_final_rate_under_a_step_or_time_budget(monkeypatch) -> None:  # noqa: ANN001
    """The optimiser's last rate is lr x final factor whether the steps or the wall-time cap end training."""
    from policy import bc as bc_mod

    seen: list[float] = []
    step = torch.optim.Adam.step

    def record(self, *a, **k):  # noqa: ANN001, ANN002, ANN003, ANN202
        seen.append(self.param_groups[0]["lr"])
        return step(self, *a, **k)

    monkeypatch.setattr(torch.optim.Adam, "step", record)
    torch.set_num_threads(1)
    data = [bc_pairs(_synthetic("wnwwnw", runs=8, steps=6, seed=0), BCConfig())]
    cfg = BCConfig(steps=20, batch_per_design=8, lr=1e-3, lr_final_factor=0.1)
    bc_mod.train_bc(build_policy(DEFAULT_CATALOG, TINY), data, cfg, progress=False)
    assert seen[0] == 1e-3 and seen[-1] < 1.2e-4 and len(seen) == 20
    # a wall clock that advances 1 s per reading, a 5 s cap: stopped early, yet annealed
    clock = iter(range(10**6))
    monkeypatch.setattr(bc_mod.time, "monotonic", lambda: float(next(clock)))
    seen.clear()
    result = bc_mod.train_bc(build_policy(DEFAULT_CATALOG, TINY), data,
                             replace(cfg, steps=1000, max_seconds=5.0), progress=False)
    assert result.steps < 10 and seen[-1] < 0.25e-3


def test_beta_nll_gives_the_mean_a_squared_error_gradient_at_beta_one() -> None:
    """beta 0: d/dmean = (mean - y) / var (the paper's NLL); beta 1: (mean - y), whatever the variance."""
    from policy.bc import gaussian_nll

    target = torch.tensor([0.3, -0.2, 0.9])
    logvar = torch.tensor([-2.0, 0.0, 1.5])
    for beta, expect in ((0.0, lambda m: (m - target) / logvar.exp()), (1.0, lambda m: m - target)):
        mean = torch.tensor([0.1, 0.4, -0.5], requires_grad=True)
        lv = logvar.clone().requires_grad_(True)
        gaussian_nll(mean, lv, target, beta).sum().backward()
        torch.testing.assert_close(mean.grad, 0.5 * 2 * expect(mean.detach()))
        # the variance's own gradient keeps the plain NLL's sign, scaled by var^beta
        plain = 0.5 * (1 - (target - mean.detach()).square() * torch.exp(-logvar))
        torch.testing.assert_close(lv.grad, plain * torch.exp(beta * logvar))


def test_bc_nll_beta_outside_zero_one_is_refused() -> None:
    import pytest

    from policy.mbrl_config import TrainConfigError

    with pytest.raises(TrainConfigError, match=r"bc\.nll_beta must lie in \[0, 1\], got -0\.5"):
        BCConfig(nll_beta=-0.5)


def test_behaviour_cloning_with_beta_nll_still_learns() -> None:
    torch.manual_seed(0)
    torch.set_num_threads(1)
    cfg = BCConfig(steps=200, batch_per_design=64, lr=3e-3, nll_beta=1.0)
    data = [bc_pairs(_synthetic(n, runs=40, steps=12, seed=i), cfg) for i, n in enumerate(["wnwwnw", "lnllnl"])]
    result = train_bc(build_policy(DEFAULT_CATALOG, TINY), data, cfg, seed=0, progress=False)
    variance = float(np.mean([float(d.u.var()) for d in data]))
    assert result.val_u_mse < 0.1 * variance, (result, variance)
