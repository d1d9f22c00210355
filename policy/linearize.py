"""Exact Jacobians of batched dynamics, for every linearisation point in one call.

``f(x [N, n], u [N, m]) -> x_next [N, n]`` treats its rows independently (a
batch of samples), so the Jacobian of every sample with respect to input
direction ``e_i`` is one forward-mode product with the tangent ``e_i`` on
all rows at once, and the Jacobian row ``j`` of every sample is one
reverse-mode product with the cotangent ``e_j`` on all rows. ``torch.func``
vmaps these over the basis, so one call linearises all ``T * B`` points:

- ``"rev"``: one forward pass, then ``n`` vector-Jacobian products batched;
- ``"loop"``: one forward pass, then ``n`` plain backward passes, each over
  all points at once (no vmap; no per-time-step loop either);
- ``"fwd"``: ``n + m`` Jacobian-vector products batched (the primal once);
- ``"fd"``: central finite differences, ``2 (n + m)`` perturbed copies in
  one batched call (what the paper's authors used; a reference).

Reverse mode needs ``n`` products against forward mode's ``n + m``; which
one is faster depends on the model; ``bench/trajopt.py`` measures both.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import torch
from torch import Tensor
from torch.func import jvp, vjp, vmap

from modules_hw.design import Design
from modules_hw.errors import RobotdError

if TYPE_CHECKING:
    from policy.model import DynamicsModel

__all__ = [
    "LinearizeError",
    "Mode",
    "jacobians",
    "finite_difference_jacobians",
    "PreviousControl",
    "ModelDynamics",
    "design_angle_mask",
]

Mode = Literal["rev", "loop", "fwd", "fd"]

_Fn = Callable[[Tensor, Tensor], Tensor]


class LinearizeError(RobotdError, ValueError):
    """Inputs to a linearisation that do not fit together."""


def _check(x: Tensor, u: Tensor) -> None:
    if x.dim() != 2 or u.dim() != 2 or x.shape[0] != u.shape[0]:
        raise LinearizeError(
            f"linearisation expects x [N, n] and u [N, m] with the same N, got {tuple(x.shape)} and {tuple(u.shape)}"
        )


def _basis(count: int, rows: int, like: Tensor) -> Tensor:
    """``[count, rows, count]``: basis vector ``i`` repeated on every row (a broadcast view)."""
    eye = torch.eye(count, dtype=like.dtype, device=like.device)
    return eye[:, None, :].expand(count, rows, count)


def _jac_rev(f: _Fn, x: Tensor, u: Tensor, chunk: int | None) -> tuple[Tensor, Tensor]:
    primal = vjp(f, x, u)
    y, pullback = primal[0], primal[1]
    grads = vmap(pullback, chunk_size=chunk)(_basis(y.shape[-1], y.shape[0], y))
    return grads[0].transpose(0, 1), grads[1].transpose(0, 1)


def _jac_loop(f: _Fn, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
    """Reverse mode, one plain backward pass per output row over all points (no vmap)."""
    with torch.enable_grad():
        xs, us = x.clone().requires_grad_(True), u.clone().requires_grad_(True)
        y = f(xs, us)
        rows = [torch.autograd.grad(y[:, j].sum(), [xs, us], retain_graph=j < y.shape[1] - 1)
                for j in range(y.shape[1])]
    return torch.stack([r[0] for r in rows], 1), torch.stack([r[1] for r in rows], 1)


def _jac_fwd(f: _Fn, x: Tensor, u: Tensor, chunk: int | None) -> tuple[Tensor, Tensor]:
    n, m = x.shape[-1], u.shape[-1]
    basis = _basis(n + m, x.shape[0], x)

    def push(tangent: Tensor) -> Tensor:
        return jvp(f, (x, u), (tangent[:, :n], tangent[:, n:]))[1]

    cols = vmap(push, chunk_size=chunk)(basis)  # [n + m, N, n]
    jac = cols.permute(1, 2, 0)
    return jac[..., :n], jac[..., n:]


def finite_difference_jacobians(f: _Fn, x: Tensor, u: Tensor, eps: float = 1e-3) -> tuple[Tensor, Tensor]:
    """Central differences with step ``eps``, all ``2 (n + m)`` perturbations in one call."""
    _check(x, u)
    n, m, rows = x.shape[-1], u.shape[-1], x.shape[0]
    z = torch.cat([x, u], -1)
    delta = eps * torch.eye(n + m, dtype=x.dtype, device=x.device)
    zs = torch.cat([z[None] + delta[:, None], z[None] - delta[:, None]])  # [2(n+m), N, n+m]
    with torch.no_grad():
        ys = f(zs[..., :n].reshape(-1, n), zs[..., n:].reshape(-1, m)).reshape(2, n + m, rows, -1)
    jac = ((ys[0] - ys[1]) / (2 * eps)).permute(1, 2, 0)
    return jac[..., :n], jac[..., n:]


def jacobians(
    f: _Fn, x: Tensor, u: Tensor, mode: Mode = "rev", chunk: int | None = 8, low_precision: bool = False
) -> tuple[Tensor, Tensor]:
    """``A = df/dx [N, n, n]`` and ``B = df/du [N, n, m]`` at every row of ``x [N, n]``, ``u [N, m]``.

    ``f`` must treat rows independently and be composable with ``torch.func``
    (no in-place updates of its inputs, no data-dependent Python control
    flow). ``chunk`` bounds how many basis directions are processed at once
    (memory and cache use); ``None`` does all of them in one batched call.
    ``low_precision`` runs the model's matrix products in bfloat16
    (``torch.autocast``): about 3x faster on CPUs with AMX, at about 1e-2
    relative error in ``B``; the solver still only accepts steps that lower
    the exactly evaluated cost.
    """
    _check(x, u)
    if low_precision:
        with torch.autocast(x.device.type, dtype=torch.bfloat16):
            a, b = jacobians(f, x, u, mode, chunk)
        return a.to(x.dtype), b.to(x.dtype)
    if mode == "rev":
        return _jac_rev(f, x.detach(), u.detach(), chunk)
    if mode == "loop":
        return _jac_loop(f, x.detach(), u.detach())
    if mode == "fwd":
        return _jac_fwd(f, x.detach(), u.detach(), chunk)
    if mode == "fd":
        return finite_difference_jacobians(f, x.detach(), u.detach())
    raise LinearizeError(f"unknown linearisation mode {mode!r}; use 'rev', 'loop', 'fwd' or 'fd'")


@dataclass(frozen=True)
class PreviousControl:
    """Dynamics on ``z = [x, u_prev]``: ``z_next = [f(x, u), u]``, so costs can see the slew ``u - u_prev``.

    Its Jacobians are those of ``f`` placed in blocks (the rest is 0 and
    the identity), so augmenting costs no extra linearisation work.
    """

    f: _Fn
    """The dynamics of the plain state."""
    n: int
    """Dimension of the plain state."""
    mode: Mode = "rev"
    """How :meth:`jacobians` differentiates ``f``."""
    chunk: int | None = 8
    """Basis directions per batched call (memory bound); None: all at once."""
    low_precision: bool = False
    """Differentiate with bfloat16 matrix products (see :func:`jacobians`)."""

    def __call__(self, z: Tensor, u: Tensor) -> Tensor:
        return torch.cat([self.f(z[:, : self.n], u), u], -1)

    def jacobians(self, z: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """Block Jacobians ``[N, n+m, n+m]`` and ``[N, n+m, m]``."""
        n, rows, m = self.n, z.shape[0], u.shape[-1]
        a, b = jacobians(self.f, z[:, :n], u, self.mode, self.chunk, self.low_precision)
        a_aug = a.new_zeros(rows, n + m, n + m)
        a_aug[:, :n, :n] = a
        b_aug = torch.cat([b, torch.eye(m, dtype=b.dtype, device=b.device).expand(rows, m, m)], 1)
        return a_aug, b_aug


class ModelDynamics:
    """The learned model's mean on one design as ``f(x [N, n], u [N, m]) -> x_next [N, n]``.

    States are the design's flat world-frame states, controls its flat
    actions (design order). The graph index tensors for each batch size are
    built once and reused.
    """

    def __init__(self, model: DynamicsModel, design: Design) -> None:
        self.model = model
        self.design = design
        self.state_dim = sum(design.catalog[m.type].state_dim for m in design.modules)
        self.action_dim = design.num_joints

    def __call__(self, x: Tensor, u: Tensor) -> Tensor:
        from policy.graph import GraphBatch

        graph = GraphBatch.repeat(self.design, x.shape[0]).to(x.device)
        out = self.model.step(graph, x, u)
        assert isinstance(out, Tensor)
        return out


def design_angle_mask(design: Design, extra: int = 0) -> Tensor:
    """``[n + extra]`` bool: which entries of a design's flat state are angles (then ``extra`` False)."""
    flags = [a for m in design.modules for a in design.catalog[m.type].angle_mask]
    return torch.tensor(flags + [False] * extra, dtype=torch.bool)
