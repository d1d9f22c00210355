"""The dynamics model: frames, the step API under torch.func, and a does-it-learn run."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from modules_hw.catalog import DEFAULT_CATALOG as CAT
from modules_hw.design import Design
from policy.data import DataError, load_rollouts, save_rollouts, synthetic_rollouts
from policy.gnn import GNNConfig
from policy.graph import GraphBatch
from policy.model import DynamicsModel, integrate, model_state, state_delta, wrap_angle
from policy.train_model import ModelTrainer, TrainConfig, build_core

TINY = GNNConfig(internal=32, message=16, lstm_hidden=16, hidden=64, mlp_layers=1)


def _random_states(mtype_name: str, n: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    mt = CAT[mtype_name]
    s = torch.randn(n, mt.state_dim, generator=gen, dtype=torch.float64)
    mask = torch.tensor(mt.angle_mask)
    return torch.where(mask, wrap_angle(3 * s), s)


@pytest.mark.parametrize("type_name", CAT.names)
def test_frame_conversion_round_trips(type_name: str) -> None:
    mt = CAT[type_name]
    s0, s1 = _random_states(type_name, 200, 0), _random_states(type_name, 200, 1)
    delta = state_delta(mt, s0, s1)
    assert delta.shape == s0.shape
    back = integrate(mt, s0, delta)
    diff = state_delta(mt, s1, back)  # angle-aware difference
    torch.testing.assert_close(diff, torch.zeros_like(diff), atol=1e-9, rtol=0)
    mask = torch.tensor(mt.angle_mask)
    assert (delta[:, mask].abs() <= math.pi + 1e-9).all()


def test_base_frame_is_yaw_aligned() -> None:
    body = CAT.root
    s = torch.zeros(1, 12, dtype=torch.float64)
    s[0, 5] = math.pi / 2  # facing +y
    s[0, 6:9] = torch.tensor([0.0, 1.0, 0.0])  # moving +y in the world = forward
    x = model_state(body, s)
    assert x.shape == (1, 9)
    torch.testing.assert_close(x[0, 3:6], torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    s1 = s.clone()
    s1[0, 1] = 0.5  # moved 0.5 m along world +y = 0.5 m forward
    torch.testing.assert_close(state_delta(body, s, s1)[0, :2], torch.tensor([0.5, 0.0], dtype=torch.float64))


def _model(seed: int = 0) -> DynamicsModel:
    torch.manual_seed(seed)
    return DynamicsModel(CAT, build_core("gnn", CAT, ["lwllwl"], TINY))


def test_step_works_under_torch_func() -> None:
    model = _model()
    design = Design.from_name("lwllwl")
    graph = GraphBatch.repeat(design, 1)
    r = synthetic_rollouts(design, 4, 3, seed=0)
    s = torch.from_numpy(r.states[:, 0])  # [4, S]
    a = torch.from_numpy(r.actions[:, 0])  # [4, A]

    def f(si: torch.Tensor, ai: torch.Tensor) -> torch.Tensor:
        out = model.step(graph, si[None], ai[None])
        assert isinstance(out, torch.Tensor)
        return out[0]

    jac = torch.func.vmap(torch.func.jacfwd(f, argnums=(0, 1)))(s, a)
    assert jac[0].shape == (4, s.shape[1], s.shape[1]) and jac[1].shape == (4, s.shape[1], a.shape[1])
    # Forward-mode Jacobian agrees with finite differences.
    eps = 1e-3
    j = 5
    da = torch.zeros_like(a[0])
    da[j] = eps
    fd = (f(s[0], a[0] + da) - f(s[0], a[0] - da)) / (2 * eps)
    torch.testing.assert_close(jac[1][0, :, j], fd, atol=2e-3, rtol=2e-2)
    # The batched step gives the same as the vmapped one.
    batched = model.step(GraphBatch.repeat(design, 4), s, a)
    assert isinstance(batched, torch.Tensor)
    torch.testing.assert_close(batched, torch.func.vmap(f)(s, a), atol=1e-5, rtol=1e-5)


def test_rollout_files_round_trip_and_bad_files_are_refused(tmp_path) -> None:  # type: ignore[no-untyped-def]
    design = Design.from_name("wnwwnw")
    r = synthetic_rollouts(design, 3, 5)
    save_rollouts(tmp_path / "wnwwnw.npz", r)
    back = load_rollouts(tmp_path, ["wnwwnw"])["wnwwnw"]
    np.testing.assert_array_equal(back.states, r.states)
    assert back.dt == pytest.approx(1 / 12)
    with pytest.raises(DataError, match="robotd collect"):
        load_rollouts(tmp_path, ["llllll"])
    (tmp_path / "llllll.npz").write_bytes(b"not a zip")
    with pytest.raises(DataError, match="not a readable rollout file"):
        load_rollouts(tmp_path, ["llllll"])
    save_rollouts(tmp_path / "lwllwl.npz", r)  # wnwwnw data under another name
    with pytest.raises(DataError, match="do not fit design lwllwl"):
        load_rollouts(tmp_path, ["lwllwl"])


def test_windows_skip_invalid_steps() -> None:
    r = synthetic_rollouts(Design.from_name("wnwwnw"), 2, 10)
    r.valid[0, 4:] = False
    ep, t = r.window_starts(3)
    for e, s in zip(ep, t, strict=True):
        assert r.valid[e, s : s + 3].all()
    assert (ep == 0).sum() == 2 and (ep == 1).sum() == 8


@pytest.mark.parametrize(("arch", "steps"), [("gnn", 120), ("hc-mlp", 250), ("trunk-mlp", 250)])
def test_model_learns_well_below_constant_baseline(arch: str, steps: int) -> None:
    torch.set_num_threads(1)
    names = ["lwllwl", "wnwwnw"]
    data = {n: synthetic_rollouts(Design.from_name(n), 50, 30, seed=i) for i, n in enumerate(names)}
    train = {n: r.split(0.2)[0] for n, r in data.items()}
    val = {n: r.split(0.2)[1] for n, r in data.items()}
    torch.manual_seed(0)
    model = DynamicsModel(CAT, build_core(arch, CAT, names, TINY))
    cfg = TrainConfig(lr=3e-3, batch_per_design=96, seq_every=40, seq_max=3, designs_start=2,
                      val_every=1000, val_horizon=4, val_windows=150)
    trainer = ModelTrainer(model, train, val, cfg)
    trainer.fit_normalisation()
    before = trainer.validate()
    result = trainer.run(steps, progress=False)
    assert result["error"] < 0.5 * result["baseline"], result
    assert result["error"] < 0.5 * before["error"]
    for d in result["designs"].values():
        assert d["error_per_step"][0] < 0.5  # one-step error, in units of the one-step delta std


def test_validation_unit_is_floored_for_dimensions_that_barely_move() -> None:
    """A dimension nearly constant in one design is measured against a tenth of its pooled std."""
    names = ["lwllwl", "wnwwnw"]
    data = {n: synthetic_rollouts(Design.from_name(n), 20, 10, seed=i) for i, n in enumerate(names)}
    data["wnwwnw"].states[:, :, 3] = 0.0  # the car's body never rolls
    model = DynamicsModel(CAT, build_core("gnn", CAT, names, TINY))
    trainer = ModelTrainer(model, data, data, TrainConfig(val_windows=20, val_horizon=2))
    car, walker = trainer._val_scale("wnwwnw")["body"], trainer._val_scale("lwllwl")["body"]
    # pooled std of the roll delta: sqrt((walker^2 + 0^2) / 2); the car gets a tenth of it
    assert car[3].item() == pytest.approx(0.1 * walker[3].item() / math.sqrt(2), rel=1e-4)
    assert walker[3].item() > 1e-3  # the walker rolls: its own std is its unit
    assert torch.all(car[6:8] > 0.1 * walker[6:8] / math.sqrt(2))  # moving dims keep their own std


def test_beta_nll_gives_every_mean_a_squared_error_gradient() -> None:
    """beta 0 is the plain NLL; beta 1 makes each mean's gradient that of 0.5 (target - mu)^2 (variance held)."""
    model = _model(3)
    model.eval()
    design = Design.from_name("lwllwl")
    r = synthetic_rollouts(design, 6, 2, seed=4)
    graph = GraphBatch.repeat(design, 6)
    sd = {t.name: t.state_dim for t in CAT.types}
    ad = {t.name: t.action_dim for t in CAT.types}
    states = graph.pack([torch.from_numpy(r.states[:, :2]).transpose(0, 1)], sd)
    actions = graph.pack([torch.from_numpy(r.actions[:, :1]).transpose(0, 1)], ad)
    # Per-type mean gradients through the core's outputs, by hooking the predicted (mu, logvar).
    grads: dict[float, dict[str, torch.Tensor]] = {}
    preds: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
    real_predict = model.predict

    def predict(*args):  # type: ignore[no-untyped-def]
        out = real_predict(*args)
        for t, (mu, lv) in out.items():
            mu.retain_grad()
            preds[t] = (mu, lv)
        return out

    model.predict = predict  # type: ignore[method-assign]
    plain = None
    for beta in (0.0, 1.0):
        loss = model.loss(graph, states, actions, discount=0.95, nll_beta=beta)
        if beta == 0.0:
            plain = float(loss.detach())
        loss.backward()
        grads[beta] = {t: mu.grad.clone() for t, (mu, _) in preds.items()}  # type: ignore[union-attr]
        model.zero_grad()
    model.predict = real_predict  # type: ignore[method-assign]
    assert plain is not None and math.isfinite(plain)
    count = sum(mu.numel() for mu, _ in preds.values())
    for mt in CAT.types:
        if mt.name not in preds:
            continue
        mu, lv = preds[mt.name]
        target = (state_delta(mt, states[mt.name][0], states[mt.name][1]) - model._buf("out_mean", mt.name)) \
            / model._buf("out_std", mt.name)
        var = torch.exp(lv.detach())
        torch.testing.assert_close(grads[0.0][mt.name], (mu.detach() - target) / var / count)
        torch.testing.assert_close(grads[1.0][mt.name], (mu.detach() - target) / count)
