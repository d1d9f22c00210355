"""Box-constrained DDP: optimality on linear-quadratic problems, the box, monotone cost, batching."""

from __future__ import annotations

import itertools

import pytest
import torch

from policy.cost import ResidualCost
from policy.ddp import DDPConfig, DDPError, box_qp, rollout, solve

F64 = torch.float64


def _lq(n: int = 4, m: int = 2, horizon: int = 6, batch: int = 5, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    a = torch.eye(n, dtype=F64) + 0.1 * torch.randn(n, n, generator=g, dtype=F64)
    b = 0.3 * torch.randn(n, m, generator=g, dtype=F64)
    weights = torch.ones(horizon, n + m, dtype=F64)
    weights[:, n:] = 0.1
    ref = torch.randn(horizon, batch, n + m, generator=g, dtype=F64)
    ref[..., n:] = 0.0
    cost = ResidualCost(torch.eye(n + m, dtype=F64), weights, ref, torch.zeros(n + m, dtype=torch.bool), n)
    x0 = torch.randn(batch, n, generator=g, dtype=F64)

    def f(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x @ a.T + u @ b.T

    return f, cost, x0, a, b, ref


def _condensed(a, b, x0, ref, control_weight: float):
    """The LQ problem as least squares in the stacked controls: ||M u - r||^2."""
    n, m = b.shape
    horizon, batch = ref.shape[:2]
    rows, rhs = [], []
    gk, xk = torch.zeros(n, horizon * m, dtype=F64), x0.T.clone()
    for t in range(horizon):
        rows.append(gk.clone())
        rhs.append(ref[t, :, :n].T - xk)
        gk = a @ gk
        gk[:, t * m : (t + 1) * m] += b
        xk = a @ xk
    mat = torch.cat(rows + [control_weight**0.5 * torch.eye(horizon * m, dtype=F64)])
    vec = torch.cat(rhs + [torch.zeros(horizon * m, batch, dtype=F64)])
    return mat, vec


def _to_controls(z: torch.Tensor, horizon: int, m: int) -> torch.Tensor:
    return z.T.reshape(-1, horizon, m).transpose(0, 1)


def test_unconstrained_lq_reaches_least_squares_optimum() -> None:
    f, cost, x0, a, b, ref = _lq()
    res = solve(f, cost, x0, torch.zeros(6, 5, 2, dtype=F64), DDPConfig(iterations=4, lower=-1e3, upper=1e3))
    mat, vec = _condensed(a, b, x0, ref, 0.1)
    u_star = _to_controls(torch.linalg.lstsq(mat, vec).solution, 6, 2)
    assert torch.allclose(res.u, u_star, atol=1e-8)
    assert torch.allclose(res.cost, cost.value(rollout(f, x0, u_star), u_star), rtol=1e-10)


def _projected_gradient(mat, vec, lo: float, hi: float, iters: int = 20000):
    """FISTA on the box-constrained least-squares problem (a slow, sure reference)."""
    step = 1.0 / torch.linalg.matrix_norm(mat.T @ mat, ord=2)
    z = torch.zeros(mat.shape[1], vec.shape[1], dtype=F64)
    y, t = z.clone(), 1.0
    for _ in range(iters):
        z_new = (y - step * (mat.T @ (mat @ y - vec))).clamp(lo, hi)
        t_new = (1 + (1 + 4 * t * t) ** 0.5) / 2
        y = z_new + (t - 1) / t_new * (z_new - z)
        z, t = z_new, t_new
    return z


def test_box_constrained_lq_reaches_the_constrained_optimum_and_respects_the_box() -> None:
    f, cost, x0, a, b, ref = _lq(seed=1)
    ref[..., :4] *= 6.0  # far targets: the box is active
    res = solve(f, cost, x0, torch.zeros(6, 5, 2, dtype=F64), DDPConfig(iterations=30, lower=-0.5, upper=0.5))
    assert res.u.min() >= -0.5 and res.u.max() <= 0.5
    assert (res.u.abs() > 0.5 - 1e-9).float().mean() > 0.2  # really constrained
    mat, vec = _condensed(a, b, x0, ref, 0.1)
    u_ref = _to_controls(_projected_gradient(mat, vec, -0.5, 0.5), 6, 2)
    j_ref = cost.value(rollout(f, x0, u_ref), u_ref)
    assert torch.allclose(res.cost, j_ref, rtol=1e-6)
    assert torch.allclose(res.u, u_ref, atol=1e-4)


def _enumerate_box_qp(h, g, lo, hi):
    """Exact minimiser of a small box QP: try every active set, keep the best feasible KKT point."""
    m = g.shape[0]
    best, best_val = None, float("inf")
    for pattern in itertools.product((0, 1, 2), repeat=m):  # free, at lower, at upper
        x = torch.where(torch.tensor(pattern) == 1, lo, hi).clone()
        free = torch.tensor([p == 0 for p in pattern])
        if free.any():
            hf = h[free][:, free]
            rhs = -(g[free] + h[free][:, ~free] @ x[~free])
            x[free] = torch.linalg.solve(hf, rhs)
        if (x < lo - 1e-12).any() or (x > hi + 1e-12).any():
            continue
        val = float(0.5 * x @ h @ x + g @ x)
        if val < best_val:
            best, best_val = x, val
    assert best is not None
    return best


def test_box_qp_matches_active_set_enumeration() -> None:
    g = torch.Generator().manual_seed(3)
    batch, m = 40, 3
    root = torch.randn(batch, m, m, generator=g, dtype=F64)
    h = root @ root.transpose(1, 2) + 0.1 * torch.eye(m, dtype=F64)
    lin = 3.0 * torch.randn(batch, m, generator=g, dtype=F64)
    lo, hi = -torch.ones(batch, m, dtype=F64), torch.ones(batch, m, dtype=F64)
    sol = box_qp(h, lin, lo, hi, torch.zeros(batch, m, dtype=F64), iterations=20)
    ref = torch.stack([_enumerate_box_qp(h[i], lin[i], lo[i], hi[i]) for i in range(batch)])
    assert torch.allclose(sol.x, ref, atol=1e-7)
    clamped = (ref.abs() > 1 - 1e-9).any(1)
    assert clamped.float().mean() > 0.5 and bool(sol.ok.all())


def test_one_step_problem_equals_clamped_qp_optimum() -> None:
    """One control step: DDP's answer is the exact box-QP optimum (box active)."""
    g = torch.Generator().manual_seed(4)
    n, m, batch = 3, 3, 8
    b = torch.randn(n, m, generator=g, dtype=F64)
    weights = torch.tensor([[1.0] * n + [0.05] * m] * 2, dtype=F64)
    ref = torch.zeros(2, batch, n + m, dtype=F64)
    ref[1, :, :n] = 4.0 * torch.randn(batch, n, generator=g, dtype=F64)
    cost = ResidualCost(torch.eye(n + m, dtype=F64), weights, ref, torch.zeros(n + m, dtype=torch.bool), n)
    x0 = torch.zeros(batch, n, dtype=F64)
    res = solve(lambda x, u: x + u @ b.T, cost, x0, torch.zeros(2, batch, m, dtype=F64), DDPConfig(iterations=3))
    # cost of u_0 = |B u - r|^2 + 0.05 |u|^2 = 1/2 u'Hu + g'u + const
    h = 2 * (b.T @ b + 0.05 * torch.eye(m, dtype=F64))
    lin = -2 * ref[1, :, :n] @ b
    exact = torch.stack([_enumerate_box_qp(h, lin[i], -torch.ones(m, dtype=F64), torch.ones(m, dtype=F64))
                         for i in range(batch)])
    assert (exact.abs() > 1 - 1e-9).any(1).all()
    assert torch.allclose(res.u[0], exact, atol=1e-8)
    assert torch.allclose(res.u[1], torch.zeros_like(res.u[1]))


def _mlp_problem(batch: int, seed: int = 0, dtype: torch.dtype = F64):
    g = torch.Generator().manual_seed(seed)
    n, m, horizon = 6, 3, 10
    w1 = 0.8 * torch.randn(n + m, 32, generator=g, dtype=dtype)
    w2 = 0.5 * torch.randn(32, n, generator=g, dtype=dtype)

    def f(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x + 0.3 * torch.tanh(torch.cat([x, u], -1) @ w1) @ w2

    weights = torch.ones(horizon, n + m, dtype=dtype)
    weights[:, n:] = 0.01
    ref = torch.zeros(horizon, batch, n + m, dtype=dtype)
    ref[..., :n] = torch.randn(batch, n, generator=g, dtype=dtype)
    cost = ResidualCost(torch.eye(n + m, dtype=dtype), weights, ref, torch.zeros(n + m, dtype=torch.bool), n)
    x0 = torch.randn(batch, n, generator=g, dtype=dtype)
    u0 = 0.5 * torch.randn(horizon, batch, m, generator=g, dtype=dtype).clamp(-1, 1)
    return f, cost, x0, u0


def test_cost_never_increases_on_nonlinear_dynamics() -> None:
    f, cost, x0, u0 = _mlp_problem(batch=16)
    res = solve(f, cost, x0, u0, DDPConfig(iterations=12))
    steps = res.history[1:] - res.history[:-1]
    assert (steps <= 0).all()
    assert ((steps < 0) == res.accepted).all()
    assert (res.history[-1] < 0.7 * res.history[0]).all()
    assert res.u.min() >= -1 and res.u.max() <= 1
    assert torch.allclose(cost.value(rollout(f, x0, res.u), res.u), res.cost)


def test_batched_equals_unbatched() -> None:
    f, cost, x0, u0 = _mlp_problem(batch=3, seed=2)
    together = solve(f, cost, x0, u0, DDPConfig(iterations=4))
    for i in range(3):
        one = ResidualCost(cost.selection, cost.weights, cost.ref[:, i : i + 1], cost.wrap, cost.n)
        alone = solve(f, one, x0[i : i + 1], u0[:, i : i + 1], DDPConfig(iterations=4))
        assert torch.allclose(alone.u[:, 0], together.u[:, i], atol=1e-9)
        assert torch.allclose(alone.history[:, 0], together.history[:, i], rtol=1e-9)


def test_float32_dynamics_work_and_shapes_are_checked() -> None:
    f, cost, x0, u0 = _mlp_problem(batch=3, dtype=torch.float32)
    res = solve(f, cost, x0, u0, DDPConfig(iterations=3))
    assert res.u.dtype == torch.float32 and (res.history[-1] <= res.history[0]).all()
    with pytest.raises(DDPError, match="same B"):
        solve(f, cost, x0[:2], u0)


def test_jacobians_are_reused_only_for_unchanged_or_converged_trajectories() -> None:
    f, cost, x0, u0 = _mlp_problem(batch=6, seed=5)
    exact = solve(f, cost, x0, u0, DDPConfig(iterations=8, relinearize_tol=0.0))
    # every trajectory is linearised first, then again only after an accepted step
    expected = (u0.shape[0] - 1) * (6 + int(exact.accepted[:-1].sum()))
    assert exact.timings["linearized_points"] == expected
    reuse = solve(f, cost, x0, u0, DDPConfig(iterations=8, relinearize_tol=1e-3))
    assert reuse.timings["linearized_points"] < expected
    assert ((reuse.history[1:] - reuse.history[:-1]) <= 0).all()
    assert torch.allclose(reuse.cost, exact.cost, rtol=2e-2)


def test_refining_on_kept_jacobians_ends_lower_with_fewer_linearisations() -> None:
    f, cost, x0, u0 = _mlp_problem(batch=8, seed=3)
    stop = solve(f, cost, x0, u0, DDPConfig(iterations=10, relinearize_tol=1e-2))
    refine = solve(f, cost, x0, u0, DDPConfig(iterations=10, relinearize_tol=1e-2, converge_tol=1e-9))
    exact = solve(f, cost, x0, u0, DDPConfig(iterations=10, relinearize_tol=1e-9))
    assert ((refine.history[1:] - refine.history[:-1]) <= 0).all()
    assert (refine.cost <= stop.cost).all() and (refine.cost < stop.cost).any()
    assert refine.timings["linearized_points"] < exact.timings["linearized_points"]
    assert torch.allclose(cost.value(rollout(f, x0, refine.u), refine.u), refine.cost)
    with pytest.raises(DDPError, match="converge_tol"):
        DDPConfig(relinearize_tol=1e-4, converge_tol=1e-3)
