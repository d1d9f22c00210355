"""Batched control-limited DDP (Tassa, Mansard and Todorov, ICRA 2014).

Solves, for ``B`` trajectories at once,

    min_u  sum_{t=0}^{T-1} l_t(x_t, u_t)   s.t.  x_{t+1} = f(x_t, u_t),  lower <= u_t <= upper

with ``T`` states ``x_0 .. x_{T-1}`` (``x_0`` given) and ``T`` controls; the
last control only enters the cost. This is the convention of mpc.pytorch,
which the paper's authors built on, so both solve the same problem.

Each iteration linearises the dynamics at all ``(T - 1) * B`` points in one
batched call, runs the backward pass (a batch of small dense problems per
step: a box-constrained QP on the control Hessian solved by projected Newton,
the feedback rows of clamped controls zeroed), then a forward pass that
tries every line-search step size at once (the batch grows by the number of
step sizes) and, per trajectory, keeps the best candidate only if it lowers
the cost. The cost therefore never increases. Regularisation follows
Tassa's quadratic schedule, per trajectory.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import torch
from torch import Tensor

from modules_hw.errors import RobotdError
from policy.linearize import jacobians

__all__ = [
    "Dynamics",
    "Linearizer",
    "Cost",
    "CostQuadratic",
    "DDPConfig",
    "DDPResult",
    "DDPError",
    "BoxQPSolution",
    "box_qp",
    "rollout",
    "solve",
]


class DDPError(RobotdError, ValueError):
    """A trajectory optimisation problem with inconsistent shapes or settings."""


class Dynamics(Protocol):
    """Time-invariant, differentiable dynamics ``x_next = f(x [N, n], u [N, m])``."""

    def __call__(self, x: Tensor, u: Tensor, /) -> Tensor: ...


Linearizer = Callable[[Tensor, Tensor], tuple[Tensor, Tensor]]
"""``(x [N, n], u [N, m]) -> (A [N, n, n], B [N, n, m])``, the Jacobians of the dynamics."""


@dataclass(frozen=True)
class CostQuadratic:
    """Gradients and Hessians of the stage costs at every step (``T`` steps, ``B`` trajectories).

    Hessians may have a singleton batch dimension when shared by all trajectories.
    """

    lx: Tensor
    """``[T, B, n]``"""
    lu: Tensor
    """``[T, B, m]``"""
    lxx: Tensor
    """``[T, B or 1, n, n]``"""
    luu: Tensor
    """``[T, B or 1, m, m]``"""
    lux: Tensor
    """``[T, B or 1, m, n]``"""


class Cost(Protocol):
    """A sum of stage costs ``l_t(x_t, u_t)`` over the horizon."""

    def value(self, x: Tensor, u: Tensor) -> Tensor:
        """Total cost ``[..., B]`` of states ``[..., T, B, n]`` and controls ``[..., T, B, m]``."""
        ...

    def quadratic(self, x: Tensor, u: Tensor) -> CostQuadratic:
        """Derivatives at states ``[T, B, n]`` and controls ``[T, B, m]``."""
        ...

    def select(self, index: Tensor) -> Cost:
        """The cost of the trajectories ``index`` only (in that order)."""
        ...


@dataclass(frozen=True)
class DDPConfig:
    """Settings of the box-constrained DDP solver."""

    iterations: int = 12
    """DDP iterations (the paper: 12 on the first solve, 9 on later ones)."""
    lower: float = -1.0
    """Lower control bound (all controls)."""
    upper: float = 1.0
    """Upper control bound (all controls)."""
    alphas: tuple[float, ...] = (1.0, 0.5, 0.25, 0.1, 0.03, 0.01)
    """Line-search step sizes on the feed-forward term, all tried in one batched rollout."""
    reg_init: float = 1e-3
    """Initial regularisation mu (added to the next step's value Hessian)."""
    reg_min: float = 1e-6
    """Below this mu is set to zero."""
    reg_max: float = 1e10
    """Largest mu; trajectories that would need more keep their controls."""
    reg_factor: float = 2.0
    """Tassa's delta_0 of the quadratic regularisation schedule."""
    relinearize_tol: float = 1e-4
    """Once an accepted step lowers a trajectory's cost by less than this fraction, its Jacobians
    are kept for the next iterations (no new linearisation) and, unless ``converge_tol`` is
    smaller, the trajectory is left as it is (no more linearisation, backward or forward passes).

    A rejected step leaves a trajectory unchanged, so it is retried (larger
    regularisation) with the same, still exact, Jacobians. 0: never stop early.
    """
    converge_tol: float | None = None
    """A trajectory is left alone once an accepted step lowers its cost by less than this fraction.

    Between ``converge_tol`` and ``relinearize_tol`` it keeps refining on the
    Jacobians of its last linearisation (backward and forward passes only;
    near the optimum they barely change); a step on such kept Jacobians that
    is rejected relinearises at the current trajectory instead of growing
    the regularisation. None: the same as ``relinearize_tol``.
    """
    backward_retries: int = 8
    """Backward passes tried with growing mu before giving up on a trajectory this iteration."""
    qp_iterations: int = 10
    """Projected-Newton iterations of the box QP (fixed, vectorised)."""
    qp_steps: int = 8
    """Step sizes 1, 1/2, ... tried at once in the box QP's projected line search."""
    qp_armijo: float = 0.1
    """Armijo fraction of the box QP's line search."""
    dtype: torch.dtype = torch.float64
    """Precision of the backward pass (small dense matrices; cheap in double)."""

    def __post_init__(self) -> None:
        if self.iterations < 0 or not self.alphas or self.lower >= self.upper:
            raise DDPError(f"DDP config needs iterations >= 0, some alphas and lower < upper: {self}")
        if self.converge_tol is not None and not 0 <= self.converge_tol <= self.relinearize_tol:
            raise DDPError(f"converge_tol must lie in [0, relinearize_tol], got {self.converge_tol}")

    @property
    def stop_tol(self) -> float:
        """The convergence tolerance in effect (``converge_tol`` or ``relinearize_tol``)."""
        return self.relinearize_tol if self.converge_tol is None else self.converge_tol


@dataclass
class DDPResult:
    """Optimised trajectories and what the solver did to get them."""

    x: Tensor
    """States ``[T, B, n]`` (``x[0]`` is the start)."""
    u: Tensor
    """Controls ``[T, B, m]`` inside the bounds."""
    cost: Tensor
    """Final cost per trajectory ``[B]``."""
    history: Tensor
    """Cost per trajectory after each iteration ``[iterations + 1, B]`` (row 0: the seed)."""
    accepted: Tensor
    """Whether each iteration's step was taken ``[iterations, B]``."""
    k: Tensor
    """Feed-forward terms of the last backward pass ``[T, B, m]``."""
    K: Tensor
    """Feedback gains of the last backward pass ``[T, B, m, n]``."""
    reg: Tensor
    """Final regularisation per trajectory ``[B]``."""
    timings: dict[str, float] = field(default_factory=dict)
    """Seconds spent per phase (linearize, cost, backward, forward) and ``linearized_points``."""


def rollout(f: Dynamics, x0: Tensor, u: Tensor) -> Tensor:
    """States ``[T, B, n]`` from ``x0 [B, n]`` under controls ``u [T, B, m]`` (last control unused)."""
    xs = [x0]
    for t in range(u.shape[0] - 1):
        xs.append(f(xs[-1], u[t]))
    return torch.stack(xs)


# -- box-constrained QP -------------------------------------------------------------------


@dataclass(frozen=True)
class BoxQPSolution:
    """Solution of ``min 1/2 x'Hx + g'x, lower <= x <= upper`` for a batch."""

    x: Tensor
    """Minimiser ``[B, m]``."""
    free: Tensor
    """Controls not clamped at the solution ``[B, m]`` (float 0/1)."""
    chol: Tensor
    """Cholesky factor of H restricted to the free set (identity on clamped rows) ``[B, m, m]``."""
    ok: Tensor
    """False where the free Hessian is not positive definite ``[B]``."""


def _free_set(x: Tensor, grad: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
    eps = 1e-10
    clamped = ((x <= lower + eps) & (grad > 0)) | ((x >= upper - eps) & (grad < 0))
    return (~clamped).to(x.dtype)


def _masked_cholesky(h: Tensor, free: Tensor) -> tuple[Tensor, Tensor]:
    """Cholesky of H on the free set, identity elsewhere; ``ok`` per batch entry."""
    eye = torch.eye(h.shape[-1], dtype=h.dtype, device=h.device)
    hf = h * free[..., :, None] * free[..., None, :] + eye * (1.0 - free)[..., None, :]
    chol, info = torch.linalg.cholesky_ex(hf)
    ok = info == 0
    return torch.where(ok[:, None, None], chol, eye), ok


def _quad(h: Tensor, g: Tensor, x: Tensor) -> Tensor:
    return 0.5 * (x * (h @ x[..., None])[..., 0]).sum(-1) + (g * x).sum(-1)


def box_qp(
    h: Tensor, g: Tensor, lower: Tensor, upper: Tensor, x0: Tensor,
    iterations: int = 10, steps: int = 8, armijo: float = 0.1,
) -> BoxQPSolution:
    """Projected Newton (Bertsekas 1982, as used by Tassa 2014), fixed iterations, batched."""
    x = torch.minimum(torch.maximum(x0, lower), upper)
    scales = 0.5 ** torch.arange(steps, dtype=h.dtype, device=h.device)
    for _ in range(iterations):
        grad = g + (h @ x[..., None])[..., 0]
        free = _free_set(x, grad, lower, upper)
        chol, ok = _masked_cholesky(h, free)
        step = -torch.cholesky_solve((grad * free)[..., None], chol)[..., 0] * free * ok[:, None]
        cand = torch.minimum(torch.maximum(x + scales[:, None, None] * step, lower), upper)
        q0, qc = _quad(h, g, x), _quad(h, g, cand)
        good = (q0 - qc) >= armijo * (grad * (x - cand)).sum(-1)
        first = torch.argmax(good.to(torch.int8), dim=0)
        best = cand[first, torch.arange(x.shape[0], device=x.device)]
        x = torch.where(good.any(0)[:, None], best, x)
    grad = g + (h @ x[..., None])[..., 0]
    free = _free_set(x, grad, lower, upper)
    chol, ok = _masked_cholesky(h, free)
    return BoxQPSolution(x, free, chol, ok)


# -- backward pass ------------------------------------------------------------------------


@dataclass
class _Gains:
    k: Tensor
    K: Tensor
    ok: Tensor


def _sym(a: Tensor) -> Tensor:
    return 0.5 * (a + a.transpose(-1, -2))


def _backward(
    a: Tensor, b: Tensor, q: CostQuadratic, u: Tensor, k_prev: Tensor, mu: Tensor,
    lower: Tensor, upper: Tensor, cfg: DDPConfig,
) -> _Gains:
    """One backward pass; A ``[T-1, B, n, n]``, B ``[T-1, B, n, m]``, all in ``cfg.dtype``."""
    steps, batch, n = q.lx.shape
    vx = torch.zeros(batch, n, dtype=cfg.dtype, device=u.device)
    vxx = torch.zeros(batch, n, n, dtype=cfg.dtype, device=u.device)
    eye = torch.eye(n, dtype=cfg.dtype, device=u.device)
    ks, gains, ok = [], [], torch.ones(batch, dtype=torch.bool, device=u.device)
    for t in reversed(range(steps)):
        qx, qu, qxx, quu, qux = q.lx[t], q.lu[t], q.lxx[t], q.luu[t], q.lux[t]
        quu_r, qux_r = quu.expand(batch, -1, -1), qux.expand(batch, -1, -1)
        if t < steps - 1:
            at, bt = a[t], b[t]
            at_t, bt_t = at.transpose(-1, -2), bt.transpose(-1, -2)
            qx = qx + (at_t @ vx[..., None])[..., 0]
            qu = qu + (bt_t @ vx[..., None])[..., 0]
            qxx = qxx + at_t @ vxx @ at
            quu = quu + bt_t @ vxx @ bt
            qux = qux + bt_t @ vxx @ at
            vreg = vxx + mu[:, None, None] * eye
            quu_r = _sym(q.luu[t] + bt_t @ vreg @ bt)
            qux_r = q.lux[t] + bt_t @ vreg @ at
        sol = box_qp(quu_r, qu, lower - u[t], upper - u[t], k_prev[t],
                     cfg.qp_iterations, cfg.qp_steps, cfg.qp_armijo)
        ok = ok & sol.ok
        kt = sol.x
        gain = -torch.cholesky_solve(qux_r * sol.free[..., None], sol.chol) * sol.free[..., None]
        quu_b = quu.expand(batch, -1, -1)
        gain_t = gain.transpose(-1, -2)
        vx = qx + (gain_t @ (quu_b @ kt[..., None]))[..., 0] + (gain_t @ qu[..., None])[..., 0] \
            + (qux.transpose(-1, -2) @ kt[..., None])[..., 0]
        vxx = _sym(qxx + gain_t @ quu_b @ gain + gain_t @ qux + qux.transpose(-1, -2) @ gain)
        ks.append(kt)
        gains.append(gain)
    return _Gains(torch.stack(ks[::-1]), torch.stack(gains[::-1]), ok)


# -- forward pass -------------------------------------------------------------------------


def _wrap(d: Tensor, angle_mask: Tensor | None) -> Tensor:
    if angle_mask is None:
        return d
    return torch.where(angle_mask, torch.remainder(d + math.pi, 2 * math.pi) - math.pi, d)


def _forward(
    f: Dynamics, x: Tensor, u: Tensor, gains: _Gains, alphas: Tensor,
    lower: Tensor, upper: Tensor, angle_mask: Tensor | None,
) -> tuple[Tensor, Tensor]:
    """Candidates ``[S, T, B, .]`` for every step size in ``alphas`` [S], in one batched rollout."""
    n_alpha, (steps, batch, n) = alphas.shape[0], x.shape
    k = gains.k.to(u.dtype)
    gain = gains.K.to(u.dtype)
    xt = x[0].expand(n_alpha, batch, n)
    xs, us = [], []
    for t in range(steps):
        dx = _wrap(xt - x[t], angle_mask)
        ut = u[t] + alphas[:, None, None] * k[t] + (gain[t] @ dx[..., None])[..., 0]
        ut = torch.minimum(torch.maximum(ut, lower), upper)
        xs.append(xt)
        us.append(ut)
        if t < steps - 1:
            xt = f(xt.reshape(n_alpha * batch, n), ut.reshape(n_alpha * batch, -1)).reshape(n_alpha, batch, n)
    return torch.stack(xs, 1), torch.stack(us, 1)


# -- the solver ---------------------------------------------------------------------------


def _bounds(value: float | Tensor, like: Tensor) -> Tensor:
    return torch.as_tensor(value, dtype=like.dtype, device=like.device).broadcast_to(like.shape[1:])


def _update_reg(mu: Tensor, delta: Tensor, grow: Tensor, cfg: DDPConfig) -> tuple[Tensor, Tensor]:
    """Tassa's schedule: grow where ``grow``, shrink elsewhere (per trajectory)."""
    d0 = cfg.reg_factor
    delta = torch.where(grow, torch.clamp(delta * d0, min=d0), torch.clamp(delta / d0, max=1.0 / d0))
    mu_up = torch.clamp(mu * delta, min=cfg.reg_min)
    mu_down = mu * delta
    mu_down = torch.where(mu_down < cfg.reg_min, torch.zeros_like(mu), mu_down)
    return torch.clamp(torch.where(grow, mu_up, mu_down), max=cfg.reg_max), delta


def _checked(x0: Tensor, u_init: Tensor) -> None:
    if u_init.dim() != 3 or x0.dim() != 2 or u_init.shape[1] != x0.shape[0]:
        raise DDPError(
            f"expected x0 [B, n] and u_init [T, B, m] with the same B, got {tuple(x0.shape)} "
            f"and {tuple(u_init.shape)}"
        )
    if u_init.shape[0] < 2:
        raise DDPError("the horizon needs at least 2 steps (states x_0 and x_1)")


def _linearize(lin: Linearizer, x: Tensor, u: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    steps, batch, n = x.shape
    m = u.shape[-1]
    a, b = lin(x[:-1].reshape(-1, n), u[:-1].reshape(-1, m))
    return a.reshape(steps - 1, batch, n, n).to(dtype), b.reshape(steps - 1, batch, n, m).to(dtype)


def _relinearize(
    lin: Linearizer, x: Tensor, u: Tensor, dtype: torch.dtype, fresh: Tensor, a: Tensor, b: Tensor
) -> tuple[Tensor, Tensor]:
    """Jacobians at every step, recomputed only for the trajectories marked ``fresh``."""
    if bool(fresh.all()):
        return _linearize(lin, x, u, dtype)
    idx = fresh.nonzero()[:, 0]
    if idx.numel() > 0:
        a_new, b_new = _linearize(lin, x[:, idx], u[:, idx], dtype)
        a, b = a.clone(), b.clone()
        a[:, idx], b[:, idx] = a_new, b_new
    return a, b


def _as_dtype(q: CostQuadratic, dtype: torch.dtype) -> CostQuadratic:
    return CostQuadratic(*(t.to(dtype) for t in (q.lx, q.lu, q.lxx, q.luu, q.lux)))


@dataclass
class _State:
    """The solver's per-trajectory state (full batch)."""

    x: Tensor
    u: Tensor
    j: Tensor
    mu: Tensor
    delta: Tensor
    k: Tensor
    gain: Tensor
    a: Tensor
    b: Tensor
    fresh: Tensor
    """Needs new Jacobians (its last step changed it by more than the tolerance)."""
    stale: Tensor
    """Its Jacobians were taken at an earlier trajectory (kept under ``relinearize_tol``)."""
    done: Tensor
    """Converged: its last accepted step improved it by less than the tolerance; left alone."""


@dataclass(frozen=True)
class _Setup:
    f: Dynamics
    cost: Cost
    lin: Linearizer
    cfg: DDPConfig
    lower: Tensor
    upper: Tensor
    alphas: Tensor
    angle_mask: Tensor | None


def solve(
    f: Dynamics,
    cost: Cost,
    x0: Tensor,
    u_init: Tensor,
    config: DDPConfig = DDPConfig(),
    linearizer: Linearizer | None = None,
    angle_mask: Tensor | None = None,
) -> DDPResult:
    """Optimise controls ``u_init [T, B, m]`` from starts ``x0 [B, n]``; see the module docstring.

    ``linearizer`` defaults to exact Jacobians of ``f`` by :func:`policy.linearize.jacobians`.
    ``angle_mask`` ``[n]`` marks state entries whose differences are wrapped to +-pi.
    """
    _checked(x0, u_init)
    cfg = config
    lower, upper = _bounds(cfg.lower, u_init[0]), _bounds(cfg.upper, u_init[0])
    setup = _Setup(f, cost, linearizer or (lambda x, u: jacobians(f, x, u)), cfg, lower, upper,
                   torch.tensor(cfg.alphas, dtype=x0.dtype, device=x0.device), angle_mask)
    clock = dict.fromkeys(("linearize", "cost", "backward", "forward", "linearized_points"), 0.0)
    with torch.no_grad():
        u = torch.minimum(torch.maximum(u_init, lower), upper)
        x = rollout(f, x0, u)
        j = cost.value(x, u)
    batch, n, dev = x0.shape[0], x0.shape[1], x0.device
    mu = torch.full((batch,), cfg.reg_init, dtype=cfg.dtype, device=dev)
    flags = torch.ones(batch, dtype=torch.bool, device=dev)
    st = _State(x, u, j, mu, torch.ones_like(mu), torch.zeros_like(u, dtype=cfg.dtype),
                torch.zeros(*u.shape, n, dtype=cfg.dtype, device=dev), torch.empty(0), torch.empty(0),
                flags, ~flags, ~flags)
    history, accepted = [j.clone()], []
    for _ in range(cfg.iterations):
        accepted.append(_iterate(setup, st, clock))
        history.append(st.j.clone())
    acc = torch.stack(accepted) if accepted else torch.zeros(0, batch, dtype=torch.bool)
    return DDPResult(st.x, st.u, st.j, torch.stack(history), acc, st.k, st.gain, st.mu, clock)


def _iterate(s: _Setup, st: _State, clock: dict[str, float]) -> Tensor:
    """One DDP iteration on the trajectories that have not converged; returns which took a step."""
    cfg, steps = s.cfg, st.u.shape[0]
    take = torch.zeros_like(st.done)
    idx = (~st.done).nonzero()[:, 0]
    if idx.numel() == 0:
        return take
    t0 = time.perf_counter()
    clock["linearized_points"] += float(st.fresh.sum()) * (steps - 1)
    st.a, st.b = _relinearize(s.lin, st.x, st.u, cfg.dtype, st.fresh, st.a, st.b)
    t1 = time.perf_counter()
    sub = s.cost if idx.numel() == st.done.numel() else s.cost.select(idx)
    x, u, j = st.x[:, idx], st.u[:, idx], st.j[idx]
    with torch.no_grad():
        q = _as_dtype(sub.quadratic(x, u), cfg.dtype)
        t2 = time.perf_counter()
        gains, mu, delta = _backward_with_retries(
            st.a[:, idx], st.b[:, idx], q, u, st.k[:, idx], st.mu[idx], st.delta[idx],
            s.lower.to(cfg.dtype), s.upper.to(cfg.dtype), cfg)
        t3 = time.perf_counter()
        xs, us = _forward(s.f, x, u, gains, s.alphas, s.lower, s.upper, s.angle_mask)
        js = torch.nan_to_num(sub.value(xs, us), nan=math.inf)
        best, cols = torch.argmin(js, dim=0), torch.arange(idx.numel(), device=idx.device)
        j_best = js[best, cols]
        ok = (j_best < j) & gains.ok
        small = (j - j_best) <= cfg.relinearize_tol * j.abs()
        tiny = (j - j_best) <= cfg.stop_tol * j.abs()
        stale = st.stale[idx]
        st.x[:, idx] = torch.where(ok[None, :, None], xs[best, :, cols].transpose(0, 1), x)
        st.u[:, idx] = torch.where(ok[None, :, None], us[best, :, cols].transpose(0, 1), u)
        st.j[idx] = torch.where(ok, j_best, j)
        mu_new, delta_new = _update_reg(mu, delta, ~ok, cfg)
        keep_reg = ~ok & stale  # rejected on kept Jacobians: relinearise rather than regularise more
        st.mu[idx] = torch.where(keep_reg, mu, mu_new)
        st.delta[idx] = torch.where(keep_reg, delta, delta_new)
        st.k[:, idx], st.gain[:, idx] = gains.k, gains.K
        st.fresh[idx] = (ok & ~small) | keep_reg
        st.stale[idx] = ok & small & ~tiny
        st.done[idx], take[idx] = ok & tiny, ok
    clock["linearize"] += t1 - t0
    clock["cost"] += t2 - t1
    clock["backward"] += t3 - t2
    clock["forward"] += time.perf_counter() - t3
    return take


def _backward_with_retries(
    a: Tensor, b: Tensor, q: CostQuadratic, u: Tensor, k_prev: Tensor, mu: Tensor, delta: Tensor,
    lower: Tensor, upper: Tensor, cfg: DDPConfig,
) -> tuple[_Gains, Tensor, Tensor]:
    """Backward pass; where it fails (Hessian not positive definite) grow mu and retry."""
    ud = u.to(cfg.dtype)
    gains = _backward(a, b, q, ud, k_prev, mu, lower, upper, cfg)
    for _ in range(cfg.backward_retries):
        if bool(gains.ok.all()):
            break
        mu, delta = _update_reg(mu, delta, ~gains.ok, cfg)
        retry = _backward(a, b, q, ud, k_prev, mu, lower, upper, cfg)
        keep = gains.ok
        gains = _Gains(
            torch.where(keep[None, :, None], gains.k, retry.k),
            torch.where(keep[None, :, None, None], gains.K, retry.K),
            keep | retry.ok,
        )
    bad = ~gains.ok
    gains = _Gains(gains.k.masked_fill(bad[None, :, None], 0.0),
                   gains.K.masked_fill(bad[None, :, None, None], 0.0), gains.ok)
    return gains, mu, delta
