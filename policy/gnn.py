"""The modular graph neural network: one set of networks per module type.

Per module type there is an input function, one message function per port,
an LSTM-style update cell (its hidden state reset at every forward pass)
followed by an MLP whose output is added to the internal state (a residual
update: it keeps the module's own input in view and trains much faster),
and an output function giving a Gaussian (mean and a
soft-clamped log-variance). Each of ``n_int`` propagation steps sends a
message out of every port; a module's incoming messages are concatenated
in its port order, zeros for an empty port, so a module can tell where it
sits. All modules of a type share weights; the parameter count does not
depend on the designs. The forward pass is vectorised per module type with
the gather indices of :class:`policy.graph.GraphBatch` (no loop over
modules or samples). The same class is the dynamics model's core and the
policy.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from modules_hw.catalog import Catalog
from policy.graph import GraphBatch

__all__ = ["GNNConfig", "ModularGNN", "TypeNet", "soft_clamp", "gaussian_nll", "mlp", "Outputs", "loop_forward"]

Outputs = dict[str, tuple[Tensor, Tensor]]
"""Per module type: (mean [n_t, out_dim], log-variance [n_t, out_dim])."""


@dataclass(frozen=True)
class GNNConfig:
    """Sizes of the modular GNN (defaults: the paper's model, PAPER_FACTS.md)."""

    internal: int = 100
    """Width of a module's internal state."""
    message: int = 50
    """Width of one message (one per port)."""
    lstm_hidden: int = 50
    """Hidden size of the LSTM-style update cell."""
    hidden: int = 350
    """Width of the hidden layers of the input, update and output MLPs (350 model, 250 policy)."""
    mlp_layers: int = 2
    """Number of hidden layers in each of those MLPs."""
    n_int: int = 2
    """Internal propagation steps per forward pass."""
    logvar_min: float = -10.0
    """Soft lower bound of the output log-variance."""
    logvar_max: float = 0.5
    """Soft upper bound of the output log-variance."""

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> GNNConfig:
        known = set(cls.__dataclass_fields__)
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown GNN config fields {sorted(unknown)}; known: {sorted(known)}")
        return cls(**dict(data))

    @classmethod
    def policy(cls) -> GNNConfig:
        """The paper's policy sizes (hidden 250)."""
        return cls(hidden=250)


def mlp(n_in: int, n_out: int, hidden: int, layers: int) -> nn.Sequential:
    """``layers`` hidden ReLU layers of width ``hidden``, then a linear layer."""
    mods: list[nn.Module] = []
    width = n_in
    for _ in range(layers):
        mods += [nn.Linear(width, hidden), nn.ReLU()]
        width = hidden
    mods.append(nn.Linear(width, n_out))
    return nn.Sequential(*mods)


CHUNK_ROWS = 4096
"""Rows per block in :class:`_FusedMLP` (larger blocks measured faster on this 2-core host than 512, 1024 or 2048)."""

_ALIGN = 16
"""Float32 entries per 64-byte cache line: the padded row width of the fused nodes' buffers."""


def _padded(width: int) -> int:
    """``width`` plus a column of ones (the bias column), rounded up to a cache line."""
    return -(-(width + 1) // _ALIGN) * _ALIGN


def _bias_folded(w: Tensor, b: Tensor) -> Tensor:
    """``[w, b, 0...]`` [out, _padded(in)]: times a row ``[x, 1, 0...]`` it gives ``w x + b``."""
    out, width = w.shape
    wb = w.new_zeros(out, _padded(width))
    wb[:, :width] = w
    wb[:, width] = b
    return wb


def _ones_padded(rows: int, width: int, like: Tensor) -> Tensor:
    """An uninitialised [rows, _padded(width)] buffer whose column ``width`` is 1 and the rest of the padding 0."""
    buf = like.new_empty(rows, _padded(width))
    tail = buf[:, width:]
    row = like.new_zeros(1, tail.shape[1])
    row[0, 0] = 1.0
    tail.copy_(row.expand_as(tail))  # one pass (indexed assignment of a scalar column is several times slower)
    return buf


class _FusedMLP(torch.autograd.Function):
    """An :func:`mlp` on 2-D inputs as one autograd node with a hand-written backward.

    Every layer's input is kept with a column of ones (rows padded to a
    cache line), and the bias is that column of the layer's weight, so
    each layer is one plain ``mm`` (no bias broadcast into the output) and
    each weight's gradient, bias included, one ``addmm_``. The layers run
    over blocks of :data:`CHUNK_ROWS` rows through all layers (into
    preallocated activation tensors), so each block's elementwise work and
    next matmul read it from cache rather than memory; the backward goes
    block by block too, applying each ReLU's mask in place and skipping
    the input gradient when the input needs none. Not for ``torch.func``
    transforms (:func:`run_mlp` falls back to plain ops there) nor double
    backward.
    """

    @staticmethod
    def forward(ctx: Any, x: Tensor, *params: Tensor) -> Tensor:
        weights, biases = params[0::2], params[1::2]
        folded = [_bias_folded(w, b) for w, b in zip(weights, biases, strict=True)]
        rows, last = x.shape[0], len(weights) - 1
        acts = [_ones_padded(rows, x.shape[1], x)]
        acts[0][:, : x.shape[1]] = x
        acts += [_ones_padded(rows, w.shape[0], x) for w in weights[:-1]]
        out = x.new_empty(rows, weights[-1].shape[0])
        for s in range(0, rows, CHUNK_ROWS):
            h = acts[0][s : s + CHUNK_ROWS]
            for i, wb in enumerate(folded):
                if i == last:
                    torch.mm(h, wb.t(), out=out[s : s + CHUNK_ROWS])
                    break
                dst = acts[i + 1][s : s + CHUNK_ROWS, : wb.shape[0]]
                torch.mm(h, wb.t(), out=dst)
                torch.relu_(dst)
                h = acts[i + 1][s : s + CHUNK_ROWS]
        ctx.save_for_backward(*acts, *weights)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:
        saved = ctx.saved_tensors
        n = len(saved) // 2
        acts, weights = saved[:n], saved[n:]
        grad_wb = [w.new_zeros(w.shape[0], a.shape[1]) for w, a in zip(weights, acts, strict=True)]
        rows = acts[0].shape[0]
        grad_x = acts[0].new_empty(rows, weights[0].shape[1]) if ctx.needs_input_grad[0] else None
        for s in range(0, rows, CHUNK_ROWS):
            g = grad[s : s + CHUNK_ROWS]
            for i in reversed(range(n)):
                a = acts[i][s : s + CHUNK_ROWS]
                grad_wb[i].addmm_(g.t(), a)
                if i > 0:
                    g = g.mm(weights[i])
                    torch.ops.aten.threshold_backward.grad_input(g, a[:, : g.shape[1]], 0, grad_input=g)
                elif grad_x is not None:
                    torch.mm(g, weights[0], out=grad_x[s : s + CHUNK_ROWS])
        grads: list[Tensor | None] = [grad_x]
        for w, gwb in zip(weights, grad_wb, strict=True):
            width = w.shape[1]
            grads += [gwb[:, :width].contiguous(), gwb[:, width].contiguous()]
        return tuple(grads)


class _FusedCell(torch.autograd.Function):
    """The LSTM-style update cell (gates, new cell state, new hidden state) as one node with a hand-written backward.

    ``cat([incoming, x, h])`` is written once into a buffer with a column
    of ones so the gate pre-activations, bias included, are one ``mm``.
    The ``g`` gate's rows of the weight are doubled so that one in-place
    ``sigmoid`` over all four gates gives ``tanh(g) = 2 sigmoid(2 g) - 1``
    too. ``first`` (zero hidden and cell state) skips the terms of ``h``
    and ``c``. Same values as the plain ops within float rounding; not for
    ``torch.func`` transforms nor double backward.
    """

    @staticmethod
    def forward(ctx: Any, incoming: Tensor, x: Tensor, h: Tensor, c: Tensor, w: Tensor, b: Tensor,
                first: bool) -> tuple[Tensor, Tensor]:
        hid = w.shape[0] // 4
        pm, width = incoming.shape[1], incoming.shape[1] + x.shape[1]
        k = width if first else w.shape[1]  # the first step's zero h contributes nothing
        buf = _ones_padded(x.shape[0], k, x)
        buf[:, :pm] = incoming
        buf[:, pm:width] = x
        if not first:
            buf[:, width:k] = h
        wb = _bias_folded(w[:, :k], b)
        wb[2 * hid : 3 * hid] *= 2.0
        gates = torch.mm(buf, wb.t()).sigmoid_()
        si, sf, tg, so = gates.chunk(4, dim=-1)
        tg.mul_(2.0).sub_(1.0)
        c_new = si * tg if first else torch.addcmul(sf * c, si, tg)
        tc = torch.tanh(c_new)
        h_new = so * tc
        ctx.first, ctx.split = first, (pm, width, k)
        ctx.save_for_backward(buf, w, gates, c, tc)
        return h_new, c_new

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, dh: Tensor, dc: Tensor) -> tuple[Tensor | None, ...]:
        buf, w, gates, c, tc = ctx.saved_tensors
        first = ctx.first
        si, sf, tg, so = gates.chunk(4, dim=-1)
        dgates = torch.empty_like(gates)
        d_i, d_f, d_g, d_o = dgates.chunk(4, dim=-1)
        # d_o = dh * tc * so * (1 - so); dct = dc + dh * so * (1 - tc^2)
        torch.mul(dh, tc, out=d_o)
        dso = so * (1.0 - so)
        d_o.mul_(dso)
        dct = torch.mul(tc, tc).neg_().add_(1.0).mul_(so).mul_(dh).add_(dc)
        torch.mul(dct, tg, out=d_i).mul_(si * (1.0 - si))
        torch.mul(dct, si, out=d_g).mul_(torch.mul(tg, tg).neg_().add_(1.0))
        if first:
            d_f.zero_()
        else:
            torch.mul(dct, c, out=d_f).mul_(sf * (1.0 - sf))
        pm, width, k = ctx.split
        need = ctx.needs_input_grad
        grad_w = grad_b = None
        if need[4] or need[5]:
            grad_wb = torch.mm(dgates.t(), buf)
            grad_b = grad_wb[:, k].contiguous()
            if k == w.shape[1]:
                grad_w = grad_wb[:, :k].contiguous()
            else:
                grad_w = w.new_zeros(w.shape)
                grad_w[:, :k] = grad_wb[:, :k]
        d_buf = torch.mm(dgates, w[:, :k])
        return (d_buf[:, :pm] if need[0] else None,
                d_buf[:, pm:width] if need[1] else None,
                d_buf[:, width:k] if need[2] and not first else None,
                dct.mul_(sf) if need[3] and not first else None,
                grad_w if need[4] else None,
                grad_b if need[5] else None,
                None)


def _linears(seq: nn.Sequential) -> list[Tensor]:
    return [p for layer in seq if isinstance(layer, nn.Linear) for p in (layer.weight, layer.bias)]


FUSE_MIN_ROWS = 128
"""Fewer rows than this run as plain ops (the fused nodes' fixed costs do not pay off there)."""


def _fuse(x: Tensor, *params: Tensor) -> bool:
    """Whether to use a fused node: a 2-D input of at least :data:`FUSE_MIN_ROWS` rows, autograd recording, no
    ``torch.func`` transform or compile."""
    return (x.dim() == 2 and x.shape[0] >= FUSE_MIN_ROWS and torch.is_grad_enabled()
            and not torch.compiler.is_compiling()
            and not torch._C._are_functorch_transforms_active()
            and (x.requires_grad or any(p.requires_grad for p in params)))


def run_mlp(seq: nn.Sequential, x: Tensor) -> Tensor:
    """Apply an :func:`mlp` with functional calls (skips per-module call overhead at small batch).

    When autograd records (and no ``torch.func`` transform is active) a
    2-D input goes through :class:`_FusedMLP`, one node for the whole MLP.
    """
    params = _linears(seq)
    if _fuse(x, *params):
        out: Tensor = _FusedMLP.apply(x, *params)
        return out
    for layer in seq:
        if isinstance(layer, nn.Linear):
            x = F.linear(x, layer.weight, layer.bias)
        else:
            x = torch.relu_(x)  # in place on the fresh linear output: one less tensor to allocate
    return x


def soft_clamp(x: Tensor, lo: float, hi: float) -> Tensor:
    """Smoothly clamp to [lo, hi] (softplus on both sides, gradient never zero)."""
    x = hi - F.softplus(hi - x)
    return lo + F.softplus(x - lo)


def gaussian_nll(mean: Tensor, logvar: Tensor, target: Tensor, beta: float = 0.0) -> Tensor:
    """Elementwise Gaussian negative log-likelihood of the GNN's outputs (without the constant).

    ``beta`` > 0 is the beta-NLL of Seitzer et al. (2022): each term times the
    predicted variance to the power ``beta``, held constant in the gradient, so
    that a target the network predicts badly cannot lose its mean's gradient
    by raising its variance (beta 1: the mean's gradient is that of a squared error).
    """
    nll = 0.5 * (logvar + (target - mean).square() * torch.exp(-logvar))
    return nll * torch.exp(beta * logvar.detach()) if beta else nll


class TypeNet(nn.Module):
    """The networks of one module type."""

    def __init__(self, in_dim: int, out_dim: int, num_ports: int, cfg: GNNConfig) -> None:
        super().__init__()
        self.num_ports = num_ports
        self.out_dim = out_dim
        self.inp = mlp(in_dim, cfg.internal, cfg.hidden, cfg.mlp_layers)
        # One linear message function per port, stored as one [P * M] layer.
        self.msg = nn.Linear(cfg.internal, num_ports * cfg.message)
        self.cell = nn.Linear(num_ports * cfg.message + cfg.internal + cfg.lstm_hidden, 4 * cfg.lstm_hidden)
        self.update = mlp(cfg.lstm_hidden, cfg.internal, cfg.hidden, cfg.mlp_layers)
        self.out: nn.Sequential | None = mlp(cfg.internal, 2 * out_dim, cfg.hidden, cfg.mlp_layers) if out_dim > 0 else None

    def messages(self, x: Tensor) -> Tensor:
        """Outgoing messages [n, P * M] (port p's message in columns p*M:(p+1)*M)."""
        return torch.tanh(F.linear(x, self.msg.weight, self.msg.bias))

    def step(self, x: Tensor, incoming: Tensor, h: Tensor, c: Tensor,
             first: bool = False) -> tuple[Tensor, Tensor, Tensor]:
        """One LSTM-style update: (internal state + MLP(h), h, c).

        ``first`` promises that ``h`` and ``c`` are zero (the first
        propagation step), which lets the fused node skip their terms.
        """
        w, b = self.cell.weight, self.cell.bias
        if _fuse(x, incoming, h, c, w, b):
            h, c = _FusedCell.apply(incoming, x, h, c, w, b, first)
        else:
            gates = F.linear(torch.cat([incoming, x, h], dim=-1), w, b)
            i, f, g, o = gates.chunk(4, dim=-1)
            c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
            h = torch.sigmoid(o) * torch.tanh(c)
        return x + run_mlp(self.update, h), h, c


class ModularGNN(nn.Module):
    """Modular GNN over a :class:`GraphBatch`; see the module docstring.

    ``in_dims``/``out_dims`` give the per-module input and output widths per
    type name (an output width of 0 is allowed: that type only relays
    messages, e.g. the body in the policy).
    """

    def __init__(
        self,
        catalog: Catalog,
        in_dims: Mapping[str, int],
        out_dims: Mapping[str, int],
        config: GNNConfig | None = None,
    ) -> None:
        super().__init__()
        self.catalog = catalog
        self.config = config or GNNConfig()
        self.in_dims = {t: int(in_dims[t]) for t in catalog.names}
        self.out_dims = {t: int(out_dims[t]) for t in catalog.names}
        self.nets = nn.ModuleDict(
            {t.name: TypeNet(self.in_dims[t.name], self.out_dims[t.name], t.num_ports, self.config)
             for t in catalog.types}
        )

    def net(self, type_name: str) -> TypeNet:
        """The networks of one module type."""
        net = self.nets[type_name]
        assert isinstance(net, TypeNet)
        return net

    def forward(self, graph: GraphBatch, inputs: Mapping[str, Tensor]) -> Outputs:
        """Per-type inputs [n_t, in_dim] -> per-type (mean, log-variance) [n_t, out_dim]."""
        present = [t for t in self.catalog.names if graph.num_modules[t] > 0]
        x = self._propagate(graph.incoming_src, inputs, present)
        return self._outputs(graph, x, inputs[present[0]])

    def forward_tensors(self, incoming_src: Mapping[str, Tensor], inputs: Mapping[str, Tensor]) -> Outputs:
        """:meth:`forward` taking the batch's ``incoming_src`` only, row counts read from the inputs' shapes."""
        cfg = self.config
        present = [t for t in self.catalog.names if t in inputs and inputs[t].shape[0] > 0]
        x = self._propagate(incoming_src, inputs, present)
        out: Outputs = {}
        for t in present:
            net = self.net(t)
            if net.out is not None:
                mean, raw = run_mlp(net.out, x[t]).chunk(2, dim=-1)
                out[t] = (mean, soft_clamp(raw, cfg.logvar_min, cfg.logvar_max))
        return out

    def _propagate(self, incoming_src: Mapping[str, Tensor], inputs: Mapping[str, Tensor],
                   present: list[str]) -> dict[str, Tensor]:
        """Input functions, then ``n_int`` rounds of messages and updates; the types' internal states."""
        cfg = self.config
        ref = inputs[present[0]]
        x = {t: run_mlp(self.net(t).inp, inputs[t]) for t in present}
        h = {t: ref.new_zeros(x[t].shape[0], cfg.lstm_hidden) for t in present}
        c = dict(h)
        zero_slot = ref.new_zeros(1, cfg.message)
        for k in range(cfg.n_int):
            msgs = [self.net(t).messages(x[t]).reshape(-1, cfg.message) for t in present]
            slots = torch.cat(msgs + [zero_slot])
            for t in present:
                incoming = slots.index_select(0, incoming_src[t])
                incoming = incoming.reshape(x[t].shape[0], self.net(t).num_ports * cfg.message)
                x[t], h[t], c[t] = self.net(t).step(x[t], incoming, h[t], c[t], first=k == 0)
        return x

    def _outputs(self, graph: GraphBatch, x: Mapping[str, Tensor], ref: Tensor) -> Outputs:
        out: Outputs = {}
        cfg = self.config
        for t in self.catalog.names:
            net = self.net(t)
            if net.out is None or t not in x:
                empty = ref.new_zeros(graph.num_modules[t], self.out_dims[t])
                out[t] = (empty, empty)
                continue
            mean, raw = run_mlp(net.out, x[t]).chunk(2, dim=-1)
            out[t] = (mean, soft_clamp(raw, cfg.logvar_min, cfg.logvar_max))
        return out

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


def loop_forward(gnn: ModularGNN, design: Any, inputs: list[Tensor]) -> list[tuple[Tensor, Tensor]]:
    """The same network evaluated module by module (the straightforward way).

    ``inputs`` holds one [N, in_dim] tensor per module in design order. Used
    as the reference in tests and the baseline in ``bench/gnn_throughput.py``.
    """
    cfg = gnn.config
    nets = [gnn.net(m.type) for m in design.modules]
    neighbours: list[dict[int, tuple[int, int]]] = [{} for _ in design.modules]
    for parent, child, port in design.edges():
        neighbours[parent][port - 1] = (child, 0)
        neighbours[child][0] = (parent, port - 1)
    x = [net.inp(v) for net, v in zip(nets, inputs, strict=True)]
    n = inputs[0].shape[0]
    h = [inputs[0].new_zeros(n, cfg.lstm_hidden) for _ in nets]
    c = list(h)
    for _ in range(cfg.n_int):
        msgs = [net.messages(xi) for net, xi in zip(nets, x, strict=True)]
        for i, net in enumerate(nets):
            parts = []
            for p in range(net.num_ports):
                if p in neighbours[i]:
                    j, q = neighbours[i][p]
                    parts.append(msgs[j][:, q * cfg.message : (q + 1) * cfg.message])
                else:
                    parts.append(inputs[0].new_zeros(n, cfg.message))
            incoming = torch.cat(parts, dim=-1) if parts else inputs[0].new_zeros(n, 0)
            x[i], h[i], c[i] = net.step(x[i], incoming, h[i], c[i])
    outs = []
    for net, xi in zip(nets, x, strict=True):
        if net.out is None:
            empty = xi.new_zeros(n, 0)
            outs.append((empty, empty))
            continue
        mean, raw = net.out(xi).chunk(2, dim=-1)
        outs.append((mean, soft_clamp(raw, cfg.logvar_min, cfg.logvar_max)))
    return outs
