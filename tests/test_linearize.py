"""Batched Jacobians of the learned model equal autograd's and finite differences."""

from __future__ import annotations

import pytest
import torch

from modules_hw.catalog import DEFAULT_CATALOG
from modules_hw.design import Design
from policy.gnn import GNNConfig, ModularGNN
from policy.layouts import model_in_dims, model_out_dims
from policy.linearize import (
    GNNJacobians,
    LinearizeError,
    ModelDynamics,
    PreviousControl,
    design_angle_mask,
    finite_difference_jacobians,
    jacobians,
)
from policy.model import DynamicsModel


def _model(dtype: torch.dtype = torch.float64) -> DynamicsModel:
    torch.manual_seed(0)
    cat = DEFAULT_CATALOG
    core = ModularGNN(cat, model_in_dims(cat), model_out_dims(cat), GNNConfig(hidden=24, internal=16, message=8,
                                                                             lstm_hidden=8))
    return DynamicsModel(cat, core).to(dtype)


def _points(design: Design, count: int, dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    f = ModelDynamics(_model(dtype), design)
    x = 0.3 * torch.randn(count, f.state_dim, generator=g, dtype=dtype)
    u = torch.rand(count, f.action_dim, generator=g, dtype=dtype) * 2 - 1
    return x, u


@pytest.mark.parametrize("name", ["wnwwnw", "lwllwl"])
@pytest.mark.parametrize("mode", ["rev", "loop", "fwd", "gnn"])
def test_model_jacobians_equal_autograd(name: str, mode: str) -> None:
    design = Design.from_name(name)
    f = ModelDynamics(_model(), design)
    x, u = _points(design, 5)
    a, b = jacobians(f, x, u, mode, chunk=7)  # type: ignore[arg-type]
    assert a.shape == (5, f.state_dim, f.state_dim) and b.shape == (5, f.state_dim, f.action_dim)
    for i in range(5):
        ja, jb = torch.autograd.functional.jacobian(lambda xi, ui: f(xi[None], ui[None])[0], (x[i], u[i]))
        assert torch.allclose(a[i], ja, atol=1e-10) and torch.allclose(b[i], jb, atol=1e-10)
    assert b.abs().max() > 1e-3  # the controls really act


@pytest.mark.parametrize("name", ["llllll", "lnwwnl"])
@pytest.mark.parametrize("n_int", [1, 3])
def test_block_structured_jacobians_equal_jacrev(name: str, n_int: int) -> None:
    """The "gnn" linearisation equals torch.func.jacrev of the whole step, with normalisation on."""
    torch.manual_seed(2)
    cat, design = DEFAULT_CATALOG, Design.from_name(name)
    core = ModularGNN(cat, model_in_dims(cat), model_out_dims(cat),
                      GNNConfig(hidden=20, internal=12, message=6, lstm_hidden=7, n_int=n_int))
    model = DynamicsModel(cat, core).double().requires_grad_(False)
    stats = {t: {"in_mean": torch.randn(model.in_dims[t]), "in_std": torch.rand(model.in_dims[t]) + 0.5,
                 "out_mean": 0.1 * torch.randn(model.out_dims[t]), "out_std": torch.rand(model.out_dims[t]) + 0.5}
             for t in cat.names}
    model.set_normalisation(stats)
    f = ModelDynamics(model, design)
    x, u = _points(design, 4)
    x[:, 5] = torch.tensor([0.3, -2.0, 3.1, 1.0], dtype=x.dtype)  # body yaw: the frame change matters
    a, b = GNNJacobians(f)(x, u)
    ja, jb = torch.vmap(torch.func.jacrev(lambda xi, ui: f(xi[None], ui[None])[0], argnums=(0, 1)))(x, u)
    assert torch.allclose(a, ja, atol=1e-10) and torch.allclose(b, jb, atol=1e-10)
    assert b.abs().max() > 1e-3 and (a - torch.eye(f.state_dim, dtype=a.dtype)).abs().max() > 1e-3
    assert torch.equal(jacobians(f, x, u, "gnn")[1], b)  # the mode uses it
    # float32, as the planner runs it
    f32 = ModelDynamics(model.float(), design)
    a32, b32 = jacobians(f32, x.float(), u.float(), "gnn")
    assert torch.allclose(a32.double(), ja, atol=1e-5) and torch.allclose(b32.double(), jb, atol=1e-5)


def test_gnn_mode_falls_back_to_reverse_mode() -> None:
    def f(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return torch.sin(x) * u.sum(-1, keepdim=True)

    x, u = torch.randn(3, 4, dtype=torch.float64), torch.randn(3, 2, dtype=torch.float64)
    a, b = jacobians(f, x, u, "gnn")
    ra, rb = jacobians(f, x, u, "rev")
    assert torch.equal(a, ra) and torch.equal(b, rb)
    with pytest.raises(LinearizeError, match="ModularGNN"):
        GNNJacobians(ModelDynamics(DynamicsModel(DEFAULT_CATALOG, torch.nn.Linear(1, 1)), Design.from_name("llllll")))


def test_model_jacobians_match_finite_differences() -> None:
    design = Design.from_name("wnwwnw")
    f = ModelDynamics(_model(), design)
    x, u = _points(design, 6)
    a, b = jacobians(f, x, u)
    a_fd, b_fd = finite_difference_jacobians(f, x, u, eps=1e-6)
    assert torch.allclose(a, a_fd, atol=1e-6) and torch.allclose(b, b_fd, atol=1e-6)


def test_previous_control_blocks() -> None:
    design = Design.from_name("wnwwnw")
    f = ModelDynamics(_model(), design)
    x, u = _points(design, 3)
    n, m = f.state_dim, f.action_dim
    aug = PreviousControl(f, n)
    z = torch.cat([x, torch.rand(3, m, dtype=x.dtype)], -1)
    a, b = aug.jacobians(z, u)
    ref_a, ref_b = jacobians(aug, z, u)
    assert torch.allclose(a, ref_a, atol=1e-12) and torch.allclose(b, ref_b, atol=1e-12)
    assert torch.equal(aug(z, u)[:, n:], u)


def test_angle_mask_and_shape_errors() -> None:
    design = Design.from_name("wnwwnw")
    mask = design_angle_mask(design, extra=2)
    assert mask[:6].tolist() == [False, False, False, True, True, True] and not mask[-2:].any()
    assert int(mask.sum()) == 3 + 4  # roll, pitch, yaw and the four steer angles
    with pytest.raises(LinearizeError, match="same N"):
        jacobians(lambda x, u: x, torch.zeros(3, 2), torch.zeros(4, 1))
