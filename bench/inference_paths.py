"""The earlier batch-1 inference paths, kept as same-run baselines of ``bench/gnn_throughput.py``.

:class:`FrozenGNN` runs a :class:`~policy.gnn.ModularGNN` per module type
with frozen weights in torch; :class:`DesignPlan` stacks the types of a
design (zero-padded to common widths) and :class:`NumpyPlan` is its NumPy
executor, the runner's path before :class:`policy.runtime.CompiledPlan`.
Nothing in the daemon uses them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from policy.gnn import ModularGNN
from policy.graph import GraphBatch

__all__ = ["FrozenGNN", "DesignPlan", "NumpyPlan"]


Layers = list[tuple[torch.Tensor, torch.Tensor]]


def _frozen(seq: nn.Module) -> Layers:
    return [(m.weight.detach().t().contiguous(), m.bias.detach().clone()) for m in seq.modules()
            if isinstance(m, nn.Linear)]


def _means_only(layers: Layers, out_dim: int) -> Layers:
    """Drop the log-variance half of an output function's last layer."""
    wt, b = layers[-1]
    return layers[:-1] + [(wt[:, :out_dim].contiguous(), b[:out_dim].clone())]


def _output_layers(gnn: ModularGNN, t: str) -> Layers:
    out = gnn.net(t).out
    return [] if out is None else _means_only(_frozen(out), gnn.out_dims[t])


def _run(layers: Layers, x: torch.Tensor, affine: Any = torch.addmm) -> torch.Tensor:
    """ReLU MLP of frozen layers; ``affine(b, x, w)`` is ``addmm`` (2-D) or ``baddbmm`` (stacked types)."""
    last = len(layers) - 1
    for i, (wt, b) in enumerate(layers):
        x = affine(b, x, wt)
        if i < last:
            x = torch.relu_(x)
    return x


class FrozenGNN:
    """Inference-only copy of a :class:`ModularGNN` (weights snapshot, pre-transposed for addmm).

    Gives the same means as the module's forward at about half the cost, for
    any batch of graphs (:class:`DesignPlan` is the faster one-graph path).
    """

    def __init__(self, gnn: ModularGNN) -> None:
        self.config = gnn.config
        self.types = gnn.catalog.names
        self.nets = {t: {"inp": _frozen(gnn.net(t).inp), "msg": _frozen(gnn.net(t).msg),
                         "cell": _frozen(gnn.net(t).cell), "upd": _frozen(gnn.net(t).update),
                         "out": _output_layers(gnn, t)}
                     for t in self.types}
        self.out_dims = dict(gnn.out_dims)

    def __call__(self, graph: GraphBatch, inputs: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        cfg = self.config
        present = [t for t in self.types if graph.num_modules[t] > 0]
        x = {t: _run(self.nets[t]["inp"], inputs[t]) for t in present}
        h = {t: x[t].new_zeros(graph.num_modules[t], cfg.lstm_hidden) for t in present}
        c = dict(h)
        zero = x[present[0]].new_zeros(1, cfg.message)
        for _ in range(cfg.n_int):
            msgs = [torch.tanh(_run(self.nets[t]["msg"], x[t])).reshape(-1, cfg.message) for t in present]
            slots = torch.cat(msgs + [zero])
            for t in present:
                incoming = slots.index_select(0, graph.incoming_src[t]).reshape(graph.num_modules[t], -1)
                gates = _run(self.nets[t]["cell"], torch.cat([incoming, x[t], h[t]], dim=-1))
                sig = torch.sigmoid(gates)
                k = cfg.lstm_hidden
                c[t] = sig[:, k : 2 * k] * c[t] + sig[:, :k] * torch.tanh(gates[:, 2 * k : 3 * k])
                h[t] = sig[:, 3 * k :] * torch.tanh(c[t])
                x[t] = x[t] + _run(self.nets[t]["upd"], h[t])
        out = {}
        for t in self.types:
            if t in x and self.nets[t]["out"]:
                out[t] = _run(self.nets[t]["out"], x[t])
            else:
                out[t] = torch.zeros(graph.num_modules[t], self.out_dims[t])
        return out


Stacked = list[tuple[torch.Tensor, torch.Tensor]]
"""Per layer: (weights [T, in, out], bias [T, 1, out]), zero-padded over the stacked types."""


def _stack(per_type: Sequence[Layers], in_width: int | None = None, out_width: int | None = None) -> Stacked:
    """Stack equally deep layer lists of several types, zero-padding the first input and last output widths."""
    depth = len(per_type[0])
    out: Stacked = []
    for i in range(depth):
        rows = max(layers[i][0].shape[0] for layers in per_type) if in_width is None or i > 0 else in_width
        cols = max(layers[i][0].shape[1] for layers in per_type)
        if out_width is not None and i == depth - 1:
            cols = out_width
        w = torch.zeros(len(per_type), rows, cols)
        b = torch.zeros(len(per_type), 1, cols)
        for k, layers in enumerate(per_type):
            wt, bias = layers[i]
            w[k, : wt.shape[0], : wt.shape[1]] = wt
            b[k, 0, : bias.shape[0]] = bias
        out.append((w, b))
    return out


class DesignPlan:
    """Static inference plan of a :class:`ModularGNN` for one graph of one design.

    The T module types present are stacked ([T, R, ...], R the most modules
    of one type, padded rows and columns zero): every layer of every type is
    one ``baddbmm``, the messages of all ports one gather with precomputed
    indices from a preallocated buffer that ends in the zero slot, the first
    update skips the (zero) LSTM state. Padding only adds exact zeros, so the
    means equal the module's forward up to float rounding. ``inputs`` is the
    preallocated [T, R, in] input buffer the caller writes into.
    """

    def __init__(self, gnn: ModularGNN, graph: GraphBatch) -> None:
        if graph.num_graphs != 1:
            raise ValueError("a DesignPlan runs one graph")
        cfg = self.config = gnn.config
        self.types = [t for t in gnn.catalog.names if graph.num_modules[t] > 0]
        self.rows = {t: graph.num_modules[t] for t in self.types}
        n_types, n_rows = len(self.types), max(self.rows.values())
        ports = max(graph.num_ports[t] for t in self.types)
        m, k = cfg.message, cfg.lstm_hidden
        self.inputs = torch.zeros(n_types, n_rows, max(gnn.in_dims[t] for t in self.types))
        nets = [gnn.net(t) for t in self.types]
        self.inp = _stack([_frozen(n.inp) for n in nets], in_width=self.inputs.shape[-1])
        self.msg = _stack([_frozen(n.msg) for n in nets], out_width=ports * m)
        # cell input [incoming (ports * m, padded), x, h]: move each type's x and h rows behind the padding
        cells = []
        for t, n in zip(self.types, nets, strict=True):
            wt, b = _frozen(n.cell)[0]
            width = graph.num_ports[t] * m
            full = torch.zeros(ports * m + cfg.internal + k, 4 * k)
            full[:width] = wt[:width]
            full[ports * m :] = wt[width:]
            cells.append([(full, b)])
        self.cell = _stack(cells)[0]
        no_h = self.cell[0][:, : ports * m + cfg.internal].contiguous()
        self.cell_first = (no_h, self.cell[1])
        self.upd = _stack([_frozen(n.update) for n in nets])
        self.out_types = [t for t in self.types if gnn.net(t).out is not None and gnn.out_dims[t] > 0]
        self.out_index = torch.tensor([self.types.index(t) for t in self.out_types], dtype=torch.long)
        self.all_out = len(self.out_types) == n_types
        self.out = (_stack([_output_layers(gnn, t) for t in self.out_types]) if self.out_types else [])
        # message buffer: slot (type, row, port) at (type * R + row) * ports + port, then the zero slot
        self.msg_buf = torch.zeros(n_types * n_rows * ports + 1, m)
        self.msg_view = self.msg_buf[:-1].view(n_types, n_rows, ports * m)
        plan_slot = np.full(graph.num_slots + 1, n_types * n_rows * ports, dtype=np.int64)
        for ti, t in enumerate(self.types):
            p_t = graph.num_ports[t]
            r, p = np.meshgrid(np.arange(self.rows[t]), np.arange(p_t), indexing="ij")
            plan_slot[graph.slot_offset[t] + r * p_t + p] = (ti * n_rows + r) * ports + p
        gather = np.full((n_types, n_rows, ports), n_types * n_rows * ports, dtype=np.int64)
        for ti, t in enumerate(self.types):
            src = graph.incoming_src[t].numpy().reshape(self.rows[t], graph.num_ports[t])
            gather[ti, : self.rows[t], : graph.num_ports[t]] = plan_slot[src]
        self.gather = torch.from_numpy(gather.reshape(-1))
        self.shape = (n_types, n_rows, ports * m)

    def __call__(self) -> torch.Tensor | None:
        """Means [T_out, R, out] of the types with outputs (row r of type t: module of rank r), None if none."""
        k = self.config.lstm_hidden
        x = _run(self.inp, self.inputs, torch.baddbmm)
        h = c = x  # replaced in the first step (state starts at zero)
        for step in range(self.config.n_int):
            w, b = self.msg[0]
            torch.baddbmm(b, x, w, out=self.msg_view).tanh_()
            incoming = self.msg_buf.index_select(0, self.gather).view(self.shape)
            if step == 0:
                gates = torch.baddbmm(self.cell_first[1], torch.cat([incoming, x], dim=-1), self.cell_first[0])
            else:
                gates = torch.baddbmm(self.cell[1], torch.cat([incoming, x, h], dim=-1), self.cell[0])
            sig = torch.sigmoid(gates)
            g = torch.tanh(gates[..., 2 * k : 3 * k])
            if step == 0:
                c = sig[..., :k] * g
            else:
                c = torch.addcmul(sig[..., k : 2 * k] * c, sig[..., :k], g)
            h = sig[..., 3 * k :] * torch.tanh(c)
            x = x + _run(self.upd, h, torch.baddbmm)
        if not self.out:
            return None
        return _run(self.out, x if self.all_out else x.index_select(0, self.out_index), torch.baddbmm)


def _np_layers(layers: Stacked) -> list[tuple[np.ndarray, np.ndarray]]:
    return [(w.numpy().copy(), b.numpy().copy()) for w, b in layers]


def _np_run(layers: list[tuple[np.ndarray, np.ndarray]], x: np.ndarray) -> np.ndarray:
    last = len(layers) - 1
    for i, (w, b) in enumerate(layers):
        x = np.matmul(x, w)
        x += b
        if i < last:
            np.maximum(x, 0.0, out=x)
    return x


def _sigmoid(x: np.ndarray) -> np.ndarray:
    np.negative(x, out=x)
    np.exp(x, out=x)
    x += 1.0
    return np.reciprocal(x, out=x)


class NumpyPlan:
    """The same static plan as :class:`DesignPlan`, executed with NumPy (float32).

    At batch 1 the network is a few dozen small matrix products, where
    NumPy's per-call overhead (about 1-2 us) is several times lower than
    eager PyTorch's; the arithmetic is the same, so outputs agree with the
    torch plan to float32 rounding (tests: within 1e-5). ``inputs`` is the
    preallocated [T, R, in] buffer the caller writes into.
    """

    def __init__(self, plan: DesignPlan) -> None:
        self.config = plan.config
        self.types, self.out_types = plan.types, plan.out_types
        self.inputs = plan.inputs.numpy().copy()
        self.inp, self.msg, self.upd = _np_layers(plan.inp), _np_layers(plan.msg), _np_layers(plan.upd)
        self.out = _np_layers(plan.out)
        self.cell = (plan.cell[0].numpy().copy(), plan.cell[1].numpy().copy())
        self.cell_first = (plan.cell_first[0].numpy().copy(), plan.cell_first[1].numpy().copy())
        self.msg_buf = np.zeros(tuple(plan.msg_buf.shape), dtype=np.float32)
        self.msg_view = self.msg_buf[:-1].reshape(plan.shape)
        self.gather = plan.gather.numpy().copy()
        self.shape = plan.shape
        self.all_out = plan.all_out
        self.out_index = plan.out_index.numpy().copy()

    def __call__(self) -> np.ndarray | None:
        """Means [T_out, R, out] of the types with outputs, as :meth:`DesignPlan.__call__`."""
        k = self.config.lstm_hidden
        x = _np_run(self.inp, self.inputs)
        h = c = x
        w_msg, b_msg = self.msg[0]
        for step in range(self.config.n_int):
            np.matmul(x, w_msg, out=self.msg_view)
            self.msg_view += b_msg
            np.tanh(self.msg_view, out=self.msg_view)
            incoming = self.msg_buf[self.gather].reshape(self.shape)
            if step == 0:
                w, b = self.cell_first
                gates = np.matmul(np.concatenate([incoming, x], axis=-1), w)
            else:
                w, b = self.cell
                gates = np.matmul(np.concatenate([incoming, x, h], axis=-1), w)
            gates += b
            g = np.tanh(gates[..., 2 * k : 3 * k])
            sig = _sigmoid(gates)
            if step == 0:
                c = sig[..., :k] * g
            else:
                c = sig[..., k : 2 * k] * c + sig[..., :k] * g
            h = sig[..., 3 * k :] * np.tanh(c)
            x = x + _np_run(self.upd, h)
        if not self.out:
            return None
        return _np_run(self.out, x if self.all_out else x[self.out_index])
