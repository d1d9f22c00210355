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
  one batched call (what the paper's authors used; a reference);
- ``"gnn"``: for :class:`ModelDynamics` on a :class:`policy.gnn.ModularGNN`,
  the same Jacobians block by block (:class:`GNNJacobians`): each output
  row goes back only through the networks it depends on, each module's
  input columns forward only through its own input network; several times
  fewer products than ``"rev"``, which it falls back to for other ``f``.

Reverse mode needs ``n`` products against forward mode's ``n + m``; which
one is faster depends on the model; ``bench/trajopt.py`` measures both.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.func import jacfwd, jvp, vjp, vmap

from modules_hw.design import Design
from modules_hw.errors import RobotdError
from policy.model import integrate, model_state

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

Mode = Literal["rev", "loop", "fwd", "fd", "gnn"]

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
    if mode == "gnn":
        structured = _structured(f)
        if structured is not None:
            return structured(x.detach(), u.detach())
        return _jac_rev(f, x.detach(), u.detach(), chunk)
    raise LinearizeError(f"unknown linearisation mode {mode!r}; use 'rev', 'loop', 'fwd', 'fd' or 'gnn'")


def _structured(f: _Fn) -> GNNJacobians | None:
    """The block-structured linearisation of ``f`` when it is a GNN model's dynamics (built once per ``f``)."""
    if not isinstance(f, ModelDynamics):
        return None
    from policy.gnn import ModularGNN

    if not isinstance(f.model.core, ModularGNN):
        return None
    if f._structured is None:
        f._structured = GNNJacobians(f)
    return f._structured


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
        self._structured: GNNJacobians | None = None

    def __call__(self, x: Tensor, u: Tensor) -> Tensor:
        from policy.graph import GraphBatch

        graph = GraphBatch.repeat(self.design, x.shape[0]).to(x.device)
        out = self.model.step(graph, x, u)
        assert isinstance(out, Tensor)
        return out



# -- structured Jacobians of the modular GNN ------------------------------------------------
#
# A module's output row only passes back through that module's output MLP and last update
# MLP; the modules' networks mix only where messages cross an edge. The dense reverse mode
# above pushes every one of the n cotangent rows through every module's MLPs (zeros
# included); here each row goes only where it is non-zero: reverse mode from the outputs
# (per module, tracking which output rows reach which module), forward mode through the
# input MLPs (each module's own few input columns), and the two meet in small products.


def _lin_layers(seq: nn.Sequential) -> list[nn.Linear]:
    return [layer for layer in seq if isinstance(layer, nn.Linear)]


def _mlp_record(lins: list[nn.Linear], x: Tensor) -> tuple[Tensor, list[Tensor]]:
    """Output of an :func:`policy.gnn.mlp` and the 0/1 masks of its ReLUs."""
    masks = []
    for lin in lins[:-1]:
        x = F.linear(x, lin.weight, lin.bias)
        mask = (x > 0).to(x.dtype)
        x = x * mask
        masks.append(mask)
    return F.linear(x, lins[-1].weight, lins[-1].bias), masks


def _mlp_vjp(lins: list[nn.Linear], masks: list[Tensor], g: Tensor, skip_last: bool = False) -> Tensor:
    """Cotangent rows ``g [N, R, out]`` (or ``[N, R, hidden]`` past the last layer) -> ``[N, R, in]``."""
    if not skip_last:
        g = g @ lins[-1].weight
    for i, (lin, mask) in enumerate(zip(reversed(lins[:-1]), reversed(masks), strict=True)):
        g = g.mul_(mask[:, None, :]) if i > 0 or not skip_last else g * mask[:, None, :]
        g = g @ lin.weight
    return g


def _mlp_jvp_t(lins: list[nn.Linear], masks: list[Tensor]) -> Tensor:
    """Transposed Jacobian ``[N, in, out]`` of an MLP from its input (forward mode, one column per input)."""
    t = (lins[0].weight.t()[None] * masks[0][:, None, :]).contiguous()
    for lin, mask in zip(lins[1:-1], masks[1:], strict=True):
        t = F.linear(t, lin.weight).mul_(mask[:, None, :])
    return F.linear(t, lins[-1].weight)


@dataclass
class _Cell:
    """Local derivatives of one LSTM-style update at every point (``[N, lstm_hidden]`` each)."""

    d_o: Tensor
    """dh / d(o gate input)"""
    h_c: Tensor
    """dh / dc"""
    d_i: Tensor
    """dc / d(i gate input)"""
    d_f: Tensor
    """dc / d(f gate input)"""
    d_g: Tensor
    """dc / d(g gate input)"""
    sf: Tensor
    """dc / dc_prev"""


def _cell_vjp(cell: _Cell, weight: Tensor, gh: Tensor | None, gc: Tensor | None) -> tuple[Tensor, Tensor]:
    """Cotangents ``[N, R, .]`` on h and c -> on the cell input ``[incoming, x, h_prev]`` and on c_prev."""
    if gh is None:
        assert gc is not None
        g_c = gc
    else:
        g_c = gh * cell.h_c[:, None]
        if gc is not None:
            g_c += gc
    width = cell.d_i.shape[-1]
    gates = g_c.new_empty(*g_c.shape[:-1], 4 * width)
    for i, d in enumerate((cell.d_i, cell.d_f, cell.d_g)):
        torch.mul(g_c, d[:, None], out=gates[..., i * width : (i + 1) * width])
    if gh is None:
        gates[..., 3 * width :].zero_()
    else:
        torch.mul(gh, cell.d_o[:, None], out=gates[..., 3 * width :])
    return gates @ weight, g_c * cell.sf[:, None]


Rows = tuple[int, ...]


def _put(dst: Tensor, pos: list[int], g: Tensor) -> None:
    """``dst[:, pos] += g`` (a slice where ``pos`` is a contiguous range)."""
    if pos == list(range(pos[0], pos[0] + len(pos))):
        dst[:, pos[0] : pos[0] + len(pos)] += g
    else:
        dst.index_add_(1, torch.tensor(pos, device=g.device), g.to(dst.dtype))


class _Acc:
    """Cotangents on one quantity of every module: the output rows that reach it and ``[N, R, width]``."""

    def __init__(self) -> None:
        self.items: dict[int, tuple[Rows, Tensor]] = {}
        self._owned: set[int] = set()

    def add(self, key: int, rows: Rows, g: Tensor) -> None:
        if key not in self.items:
            self.items[key] = (rows, g)
            return
        rows0, g0 = self.items[key]
        if rows == rows0:
            if key in self._owned:
                g0 += g
            else:
                self.items[key] = (rows, g0 + g)
                self._owned.add(key)
            return
        union = tuple(sorted(set(rows0) | set(rows)))
        if union == rows0:
            if key not in self._owned:
                g0 = g0.clone()
                self._owned.add(key)
            _put(g0, [rows0.index(r) for r in rows], g)
            self.items[key] = (rows0, g0)
            return
        out = g.new_zeros(g.shape[0], len(union), g.shape[-1])
        for rr, gg in ((rows0, g0), (rows, g)):
            _put(out, [union.index(r) for r in rr], gg)
        self.items[key] = (union, out)
        self._owned.add(key)

    def get(self, key: int) -> tuple[Rows, Tensor] | None:
        return self.items.get(key)


def _aligned(a: tuple[Rows, Tensor] | None, b: tuple[Rows, Tensor] | None
             ) -> tuple[Rows, Tensor | None, Tensor | None]:
    """Two cotangents on the same module brought to the same (union of) rows."""
    if a is None or b is None:
        rows = (a or b)[0]  # type: ignore[index]
        return rows, None if a is None else a[1], None if b is None else b[1]
    if a[0] == b[0]:
        return a[0], a[1], b[1]
    union = tuple(sorted(set(a[0]) | set(b[0])))
    out = []
    for rows, g in (a, b):
        full = g.new_zeros(g.shape[0], len(union), g.shape[-1])
        _put(full, [union.index(r) for r in rows], g)
        out.append(full)
    return union, out[0], out[1]


class GNNJacobians:
    """Exact Jacobians of :class:`ModelDynamics` on a :class:`policy.gnn.ModularGNN`, block by block.

    Same values as :func:`jacobians` (up to float rounding) at a fraction
    of its products: the frame changes and normalisation around the core
    are differentiated with ``torch.func`` (cheap), the core by hand.
    """

    def __init__(self, f: ModelDynamics) -> None:
        from policy.gnn import ModularGNN

        core = f.model.core
        if not isinstance(core, ModularGNN):
            raise LinearizeError(f"structured Jacobians need a ModularGNN core, got {type(core).__name__}")
        self.f, self.core, self.cfg = f, core, core.config
        design, cat = f.design, f.design.catalog
        self.types = [m.type for m in design.modules]
        self.nets = [core.net(t) for t in self.types]
        self.mtypes = [cat[t] for t in self.types]
        self.out_dims = [core.out_dims[t] if core.net(t).out is not None else 0 for t in self.types]
        self.in_dims = [core.in_dims[t] for t in self.types]
        self.neighbours: list[dict[int, tuple[int, int]]] = [{} for _ in design.modules]
        for parent, child, port in design.edges():
            self.neighbours[parent][port - 1] = (child, 0)
            self.neighbours[child][0] = (parent, port - 1)
        offs = [0]
        for d in self.out_dims:
            offs.append(offs[-1] + d)
        self.row_off = offs
        s_off, a_off, i_off = [0], [0], [0]
        for mt, d_in in zip(self.mtypes, self.in_dims, strict=True):
            s_off.append(s_off[-1] + mt.state_dim)
            a_off.append(a_off[-1] + mt.action_dim)
            i_off.append(i_off[-1] + d_in)
        self.s_off, self.a_off, self.i_off = s_off, a_off, i_off

    # the parts around the core (flat per point: x [S], u [A])
    def _pre(self, x: Tensor, u: Tensor) -> Tensor:
        model, parts = self.f.model, []
        for k, mt in enumerate(self.mtypes):
            s = x[..., self.s_off[k] : self.s_off[k + 1]]
            a = u[..., self.a_off[k] : self.a_off[k + 1]]
            v = torch.cat([model_state(mt, s), a], -1)
            parts.append((v - model.get_buffer(f"in_mean_{mt.name}")) / model.get_buffer(f"in_std_{mt.name}"))
        return torch.cat(parts, -1)

    def _post(self, x: Tensor, mean: Tensor) -> Tensor:
        model, parts = self.f.model, []
        for k, mt in enumerate(self.mtypes):
            s = x[..., self.s_off[k] : self.s_off[k + 1]]
            d = mean[..., self.row_off[k] : self.row_off[k + 1]]
            parts.append(integrate(mt, s, model.denormalise(mt.name, d)))
        return torch.cat(parts, -1)

    def core_jacobian(self, inp: Tensor) -> tuple[Tensor, Tensor]:
        """Core means ``[N, O]`` and their Jacobian ``[N, O, I]`` w.r.t. the flat core inputs ``[N, I]``."""
        cfg, nets, mods = self.cfg, self.nets, range(len(self.nets))
        n_pts, msg_w = inp.shape[0], cfg.message
        # forward, recording what the backward needs
        ins = [inp[:, self.i_off[k] : self.i_off[k + 1]] for k in mods]
        inp_rec = [_mlp_record(_lin_layers(nets[k].inp), ins[k]) for k in mods]
        xs = [[r[0] for r in inp_rec]]
        h = [inp.new_zeros(n_pts, cfg.lstm_hidden) for _ in mods]
        c = list(h)
        msg_slopes, cells, upd_masks = [], [], []
        for _ in range(cfg.n_int):
            x = xs[-1]
            msg = [nets[k].messages(x[k]) for k in mods]
            msg_slopes.append([1 - m * m for m in msg])
            zero = inp.new_zeros(n_pts, msg_w)
            step_cells, step_masks, x_new, h_new, c_new = [], [], [], [], []
            for k in mods:
                parts = []
                for p in range(nets[k].num_ports):
                    if p in self.neighbours[k]:
                        j, q = self.neighbours[k][p]
                        parts.append(msg[j][:, q * msg_w : (q + 1) * msg_w])
                    else:
                        parts.append(zero)
                z = torch.cat([*parts, x[k], h[k]], -1)
                i, fg, g, o = F.linear(z, nets[k].cell.weight, nets[k].cell.bias).chunk(4, -1)
                si, sf, tg, so = torch.sigmoid(i), torch.sigmoid(fg), torch.tanh(g), torch.sigmoid(o)
                cn = sf * c[k] + si * tg
                tc = torch.tanh(cn)
                hn = so * tc
                up, masks = _mlp_record(_lin_layers(nets[k].update), hn)
                step_cells.append(_Cell(tc * so * (1 - so), so * (1 - tc * tc), tg * si * (1 - si),
                                        c[k] * sf * (1 - sf), si * (1 - tg * tg), sf))
                step_masks.append(masks)
                x_new.append(x[k] + up)
                h_new.append(hn)
                c_new.append(cn)
            cells.append(step_cells)
            upd_masks.append(step_masks)
            xs.append(x_new)
            h, c = h_new, c_new
        means: list[Tensor] = []
        cot_x: dict[int, tuple[Rows, Tensor]] = {}
        for k in mods:
            out_net = nets[k].out
            if self.out_dims[k] == 0 or out_net is None:
                continue
            lins = _lin_layers(out_net)
            y, masks = _mlp_record(lins, xs[-1][k])
            means.append(y[:, : self.out_dims[k]])
            rows = tuple(range(self.row_off[k], self.row_off[k + 1]))
            cot_x[k] = (rows, _mlp_vjp(lins, masks, lins[-1].weight[None, : self.out_dims[k]], skip_last=True))
        # reverse through the propagation steps, each cotangent row only where it is non-zero
        cot_h, cot_c = _Acc(), _Acc()
        for s in reversed(range(cfg.n_int)):
            below = _Acc()
            for k, (rows, g) in cot_x.items():
                below.add(k, rows, g)  # the residual x_s = x_{s-1} + update(h_s)
                cot_h.add(k, rows, _mlp_vjp(_lin_layers(nets[k].update), upd_masks[s][k], g))
            h_below, c_below = _Acc(), _Acc()
            for k in sorted(set(cot_h.items) | set(cot_c.items)):
                rows, gh, gc = _aligned(cot_h.get(k), cot_c.get(k))
                gz, gc_prev = _cell_vjp(cells[s][k], nets[k].cell.weight, gh, gc)
                ports = nets[k].num_ports
                below.add(k, rows, gz[..., ports * msg_w : ports * msg_w + cfg.internal])
                if s > 0:
                    h_below.add(k, rows, gz[..., ports * msg_w + cfg.internal :])
                    c_below.add(k, rows, gc_prev)
                for p, (j, q) in self.neighbours[k].items():  # what port p heard is j's message q
                    cols = slice(q * msg_w, (q + 1) * msg_w)
                    g_msg = gz[..., p * msg_w : (p + 1) * msg_w] * msg_slopes[s][j][:, None, cols]
                    below.add(j, rows, g_msg @ nets[j].msg.weight[cols])
            cot_x, cot_h, cot_c = below.items, h_below, c_below
        jac = inp.new_zeros(n_pts, self.row_off[-1], self.i_off[-1])
        for k, (rows, g) in cot_x.items():
            jt = _mlp_jvp_t(_lin_layers(nets[k].inp), inp_rec[k][1])  # [N, in_k, internal]
            block = g @ jt.transpose(1, 2)
            idx = torch.tensor(rows, device=inp.device)
            jac[:, :, self.i_off[k] : self.i_off[k + 1]].index_copy_(1, idx, block.to(jac.dtype))
        return torch.cat(means, -1), jac

    def __call__(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """``A [N, S, S]`` and ``B [N, S, A]`` at every row of ``x [N, S]``, ``u [N, A]``."""
        with torch.no_grad():
            inp = self._pre(x, u)
            mean, jcore = self.core_jacobian(inp)
            jpre_x, jpre_u = vmap(jacfwd(self._pre, argnums=(0, 1)))(x, u)
            jpost_x, jpost_m = vmap(jacfwd(self._post, argnums=(0, 1)))(x, mean)
            left = jpost_m @ jcore.to(x.dtype)
            return jpost_x + left @ jpre_x, left @ jpre_u


def design_angle_mask(design: Design, extra: int = 0) -> Tensor:
    """``[n + extra]`` bool: which entries of a design's flat state are angles (then ``extra`` False)."""
    flags = [a for m in design.modules for a in design.catalog[m.type].angle_mask]
    return torch.tensor(flags + [False] * extra, dtype=torch.bool)
