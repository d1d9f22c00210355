"""Running a policy checkpoint on one design, fast at batch 1.

:class:`PolicyRunner` binds the shared weights to one design: it precomputes
the design's graph indices and preallocated inputs, so a control tick only
copies the per-module inputs in, runs the network and copies the means out.
For a GNN checkpoint the design's forward pass is a :class:`CompiledPlan`: a
flat list of NumPy calls on preallocated buffers, one matmul per layer and
module type with the biases folded in, all LSTM gates in one matmul, the
gathers as strided copies, the work no output needs left out and subnormal
weights flushed (NumPy's per-call overhead at batch 1 is far lower than
eager PyTorch's). The same weights serve every design
(:meth:`PolicyRunner.for_design`), zero-shot for designs never trained on.
:class:`DesignPlan` (stacked, zero-padded types; torch) with its NumPy
executor :class:`NumpyPlan`, and the per-type :class:`FrozenGNN`, are the
earlier paths, kept for comparison.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from modules_hw.design import Design
from modules_hw.errors import RobotdError
from policy.checkpoint import check_design, load_checkpoint
from policy.gnn import GNNConfig, ModularGNN
from policy.goals import GoalLimits
from policy.graph import GraphBatch

__all__ = ["PolicyRunner", "PolicyOutputError", "PolicyInputError", "CompiledPlan", "FrozenGNN", "DesignPlan",
           "NumpyPlan"]


class PolicyOutputError(RobotdError, RuntimeError):
    """The policy produced a non-finite output (never sent to the actuators)."""


class PolicyInputError(RobotdError, ValueError):
    """Per-module policy inputs that do not fit the design."""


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


Op = Callable[[], object]
"""One precomputed NumPy call of a :class:`CompiledPlan` (buffers bound in)."""



def _linears_of(seq: nn.Module) -> list[nn.Linear]:
    return [m for m in seq.modules() if isinstance(m, nn.Linear)]


def _with_bias(layer: nn.Linear) -> np.ndarray:
    """[in + 1, out]: the transposed weights, then the bias as a row (multiplied by a ones column)."""
    return np.concatenate([layer.weight.detach().t().numpy(), layer.bias.detach().numpy()[None]])


def _as_slice(v: np.ndarray) -> slice | None:
    """Integers ``v`` (in order) as a slice, None if not evenly spaced."""
    if len(v) == 1:
        return slice(int(v[0]), int(v[0]) + 1)
    step = int(v[1] - v[0])
    if step == 0 or not (np.diff(v) == step).all():
        return None
    stop = int(v[-1]) + step
    return slice(int(v[0]), stop if stop >= 0 else None, step)


def _copy_op(dst: np.ndarray, src: np.ndarray, rows: np.ndarray, ports: np.ndarray, slots: np.ndarray) -> Op:
    """Copy message slots ``src[slots]`` into ``dst[rows, ports]``: one strided copy where the indices allow."""
    for fixed, moving, by_row in ((rows, ports, True), (ports, rows, False)):
        if (fixed == fixed[0]).all():
            order = np.argsort(moving, kind="stable")
            run, from_ = _as_slice(moving[order]), _as_slice(slots[order])
            if run is not None and from_ is not None:
                view = dst[int(fixed[0]), run] if by_row else dst[run, int(fixed[0])]
                return partial(np.copyto, view, src[from_])

    def scatter() -> None:
        dst[rows, ports] = src[slots]
    return scatter


class _TypeBuffers:
    """Preallocated activations of one module type in a :class:`CompiledPlan`.

    ``cin`` [n, incoming | x | 1 | h | 1] is the cell's input and holds the
    state: the message gather writes the incoming part, the input and
    update MLPs write x, the cell writes h; the ones columns add biases.
    """

    def __init__(self, rows: int, in_dim: int, ports: int, cfg: GNNConfig) -> None:
        m, k, width, mp = cfg.message, cfg.lstm_hidden, cfg.internal, ports * cfg.message
        self.inp = np.zeros((rows, in_dim + 1), dtype=np.float32)
        self.inp[:, -1] = 1.0
        self.cin = np.zeros((rows, mp + width + 1 + k + 1), dtype=np.float32)
        self.cin[:, mp + width] = 1.0
        self.cin[:, -1] = 1.0
        self.cin0 = self.cin[:, : mp + width + 1]  # the first step's cell input: h is still zero
        self.x, self.x1 = self.cin[:, mp : mp + width], self.cin[:, mp : mp + width + 1]
        self.h, self.h1 = self.cin[:, mp + width + 1 : -1], self.cin[:, mp + width + 1 :]
        self.incoming = self.cin[:, :mp].reshape(rows, ports, m)
        assert np.shares_memory(self.incoming, self.cin)
        # hidden activations with a ones column; a ReLU over the whole buffer keeps it (against an array
        # of zeros: NumPy's array-array loop is about twice as fast as the one with a scalar)
        self.hid = tuple(np.ones((rows, cfg.hidden + 1), dtype=np.float32) for _ in range(2))
        self.zeros = np.zeros((rows, cfg.hidden + 1), dtype=np.float32)
        self.msg = tuple(np.zeros((rows, mp), dtype=np.float32) for _ in range(2))  # by step parity
        self.dx = np.zeros((rows, width), dtype=np.float32)
        self.c, self.tmp = np.zeros((rows, k), dtype=np.float32), np.zeros((rows, k), dtype=np.float32)
        self.gates = np.zeros((rows, 4 * k), dtype=np.float32)
        half = np.concatenate([np.ones(k), np.full(3 * k, 0.5)]).astype(np.float32)
        self.scale, self.shift = np.tile(half, (rows, 1)), np.tile(1.0 - half, (rows, 1))


class CompiledPlan:
    """A :class:`ModularGNN` forward for one graph of one design, compiled to a flat list of NumPy calls.

    Each module type present runs on its own rows (no padding across types).
    Every linear layer is one ``matmul`` into a preallocated buffer, with
    its bias folded in as a weight row that a constant ones column of the
    input multiplies. A type's cell input buffer (:class:`_TypeBuffers`)
    is written in place by the message gather, the MLPs and the cell, so
    all gates are one matmul without a concatenation. The gate columns are
    reordered to (g, i, o, f) with the sigmoid gates' weights halved
    (exact), so one ``tanh`` over all gates and one affine map give
    ``sigmoid(z) = 0.5 + 0.5 tanh(z / 2)``; the first step skips the zero
    state (h rows and the forget gate). Work no output depends on is left
    out: in the last step, the cell and update of types without outputs
    (the policy's body) and the messages only they read. A type's
    messages for the next step are computed right after its update (into
    the other of two buffers), so weights used twice are read again while
    more likely still in cache (at batch 1 the forward is bound by fetching
    the weights, a few MB at the paper's sizes). The means equal the module's forward to float32
    rounding (tests: within 1e-5).

    ``inputs[t]`` [n_t, in_t] are buffer views the caller writes into; a
    call returns :attr:`output`, the means of all output types (type ``t``
    at ``output_slices[t]``, [n_t * out_t] row-major), overwritten by the
    next call.
    """

    def __init__(self, gnn: ModularGNN, graph: GraphBatch) -> None:
        if graph.num_graphs != 1:
            raise ValueError("a CompiledPlan runs one graph")
        self.config = cfg = gnn.config
        self.types = types = [t for t in gnn.catalog.names if graph.num_modules[t] > 0]
        k = cfg.lstm_hidden
        out_types = [t for t in types if gnn.net(t).out is not None and gnn.out_dims[t] > 0]
        sources = _sources(graph, types)
        # liveness, last step first: a type's cell runs in a step if its state is needed after it
        live = set(out_types)
        running: list[set[str]] = []
        for _ in range(cfg.n_int):
            running.append(set(live))
            live |= {s for t in live for s in sources[t]}
        running.reverse()
        sends = [{s for t in run for s in sources[t]} for run in running]  # senders read in each step
        nets = {t: gnn.net(t) for t in types}
        buf = {t: _TypeBuffers(graph.num_modules[t], gnn.in_dims[t], graph.num_ports[t], cfg) for t in types}
        self.inputs = {t: buf[t].inp[:, :-1] for t in types}
        self.output = np.zeros(sum(graph.num_modules[t] * gnn.out_dims[t] for t in out_types), dtype=np.float32)
        self.output_slices: dict[str, slice] = {}
        ops: list[Op] = []
        msg_w = {t: _put(_with_bias(nets[t].msg)) for t in types if any(t in s for s in sends)}
        mlps = {t: {name: _mlp_weights(seq) for name, seq in (("inp", nets[t].inp), ("update", nets[t].update))}
                for t in types}
        cells = {t: _cell_weights(nets[t].cell, graph.num_ports[t] * cfg.message, cfg.internal, k) for t in types}
        at = 0

        def messages(t: str, parity: int) -> None:
            b = buf[t]
            ops.extend([partial(np.matmul, b.x1, msg_w[t], out=b.msg[parity]),
                        partial(np.tanh, b.msg[parity], out=b.msg[parity])])

        def outputs(t: str) -> None:
            nonlocal at
            net, rows, width = nets[t], graph.num_modules[t], gnn.out_dims[t]
            assert net.out is not None
            self.output_slices[t] = slice(at, at + rows * width)
            out = self.output[at : at + rows * width].reshape(rows, width)
            _mlp_ops(ops, _mlp_weights(net.out, keep=width), buf[t].x1, buf[t], out)
            at += rows * width

        for t in types:
            if t in live:
                _mlp_ops(ops, mlps[t]["inp"], buf[t].inp, buf[t], buf[t].x)
                if cfg.n_int and t in sends[0]:
                    messages(t, 0)
                if not cfg.n_int and t in out_types:
                    outputs(t)
        for step, run in enumerate(running):
            for t in (t for t in types if t in run):
                b = buf[t]
                for s, (rows, ports, slots) in sources[t].items():
                    ops.append(_copy_op(b.incoming, buf[s].msg[step % 2].reshape(-1, cfg.message), rows, ports, slots))
                ops += _cell_ops(b, *cells[t], k, first=step == 0)
                _mlp_ops(ops, mlps[t]["update"], b.h1, b, b.dx)
                ops.append(partial(np.add, b.x, b.dx, out=b.x))
                if step + 1 < cfg.n_int and t in sends[step + 1]:
                    messages(t, (step + 1) % 2)
                if step + 1 == cfg.n_int and t in out_types:
                    outputs(t)
        self._ops = ops
        self.num_ops = len(ops)
        self.matmul_flops = sum(2 * op.args[0].shape[0] * op.args[1].shape[0] * op.args[1].shape[1] for op in ops
                                if isinstance(op, partial) and op.func is np.matmul)
        """Multiply-add FLOPs of the matmuls of one call (biases included as a weight row)."""

    def __call__(self) -> np.ndarray:
        """Run the forward; returns :attr:`output`."""
        for op in self._ops:
            op()
        return self.output


_TINY = np.finfo(np.float32).tiny


def _put(a: np.ndarray) -> np.ndarray:
    """Weights as a contiguous float32 array, subnormal values flushed to zero.

    Weight decay leaves many subnormal weights in a trained checkpoint (6% of
    the shipped policy's), and a matmul that meets them runs up to 30x slower
    (the CPU handles each in microcode). Zeroing them changes a mean by less
    than 1e-36.
    """
    w = np.array(a, dtype=np.float32, order="C")  # a copy, row-major (a transposed one would take a slower BLAS path)
    w[np.abs(w) < _TINY] = 0.0
    return w


def _mlp_weights(seq: nn.Module, keep: int | None = None) -> list[np.ndarray]:
    """An MLP's layers as [in + 1, out] arrays; ``keep``: only the last layer's first outputs (the means)."""
    layers = [_with_bias(lin) for lin in _linears_of(seq)]
    if keep is not None:
        layers[-1] = layers[-1][:, :keep]
    return [_put(w) for w in layers]


def _mlp_ops(ops: list[Op], layers: list[np.ndarray], x: np.ndarray, b: _TypeBuffers, out: np.ndarray) -> None:
    """Append a ReLU MLP: ``x`` (ending in a ones column) -> ``out`` through the hidden buffers of ``b``."""
    for i, w in enumerate(layers):
        if i == len(layers) - 1:
            ops.append(partial(np.matmul, x, w, out=out))
        else:
            h = b.hid[i % 2]
            ops += [partial(np.matmul, x, w, out=h[:, : w.shape[1]]), partial(np.maximum, h, b.zeros, out=h)]
            x = h


def _cell_weights(cell: nn.Linear, mp: int, width: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """A cell's weights for the rows [incoming | x | 1 | h | 1], gate columns (g, i, o, f), sigmoid gates halved.

    The second array is a view of the first for the first step: no h rows, no forget gate.
    """
    wt = cell.weight.detach().t().numpy()
    full = np.zeros((mp + width + 1 + k + 1, 4 * k), dtype=np.float32)
    full[: mp + width] = wt[: mp + width]
    full[mp + width] = cell.bias.detach().numpy()
    full[mp + width + 1 : mp + width + 1 + k] = wt[mp + width :]
    i, f, g, o = (np.arange(j * k, (j + 1) * k) for j in range(4))
    full = full[:, np.concatenate([g, i, o, f])]
    full[:, k:] *= 0.5
    full = _put(full)
    return full, full[: mp + width + 1, : 3 * k]
def _sources(graph: GraphBatch, types: list[str]) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """Per receiving type, per sending type: (rows, ports, sender's message slot) of each connected port."""
    out: dict[str, dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    for t in types:
        src = graph.incoming_src[t].numpy().reshape(graph.num_modules[t], graph.num_ports[t])
        per = {}
        for s in types:
            off, size = graph.slot_offset[s], graph.num_modules[s] * graph.num_ports[s]
            rows, ports = np.nonzero((src >= off) & (src < off + size))
            if len(rows):
                per[s] = (rows, ports, src[rows, ports] - off)
        out[t] = per
    return out


def _cell_ops(b: _TypeBuffers, w: np.ndarray, w_first: np.ndarray, k: int, first: bool) -> list[Op]:
    """One LSTM-style cell: gates (g, i, o, f), then c and h (h written into the cell input buffer)."""
    if first:  # c = i * g, h = o * tanh(c)
        g, x, w, scale, shift = b.gates[:, : 3 * k], b.cin0, w_first, b.scale[:, : 3 * k], b.shift[:, : 3 * k]
    else:
        g, x, scale, shift = b.gates, b.cin, b.scale, b.shift
    c, tmp = b.c, b.tmp
    ops: list[Op] = [partial(np.matmul, x, w, out=g), partial(np.tanh, g, out=g),
                     partial(np.multiply, g, scale, out=g), partial(np.add, g, shift, out=g)]
    tanh_g, sig_i, sig_o = g[:, :k], g[:, k : 2 * k], g[:, 2 * k : 3 * k]
    if first:
        ops.append(partial(np.multiply, sig_i, tanh_g, out=c))
    else:
        ops += [partial(np.multiply, c, g[:, 3 * k :], out=c), partial(np.multiply, sig_i, tanh_g, out=tmp),
                partial(np.add, c, tmp, out=c)]
    ops += [partial(np.tanh, c, out=tmp), partial(np.multiply, sig_o, tmp, out=b.h)]
    return ops


class PolicyRunner:
    """One policy instance for one design (see the module docstring).

    ``design`` may be left out to hold the weights only; :meth:`for_design`
    then binds a design (sharing the weights).
    """

    def __init__(self, net: nn.Module, manifest: Mapping[str, Any], design: Design | None = None) -> None:
        if manifest.get("kind") != "policy":
            raise ValueError(f"PolicyRunner needs a policy checkpoint, not a {manifest.get('kind')!r} one")
        self.net = net.eval()
        self.manifest = dict(manifest)
        self.dt = float(manifest.get("dt", 1.0 / 12.0))
        self.goal_limits: dict[str, float] = dict(manifest.get("goal_limits", {}))
        self.design = design
        self._in_dims = {t: int(v) for t, v in manifest["in_dims"].items()}
        self._out_dims = {t: int(v) for t, v in manifest["out_dims"].items()}
        if design is not None:
            self._bind(design)

    @classmethod
    def from_checkpoint(cls, source: str | Path | tuple[nn.Module, Mapping[str, Any]],
                        design: Design | None = None) -> PolicyRunner:
        """From a checkpoint directory or an already loaded ``(module, manifest)``."""
        if isinstance(source, tuple):
            net, manifest = source
        else:
            net, manifest = load_checkpoint(source, kind="policy")
        return cls(net, manifest, design)

    def for_design(self, design: Design) -> PolicyRunner:
        """A runner for another design with the same weights."""
        return PolicyRunner(self.net, self.manifest, design)

    @property
    def limits(self) -> GoalLimits:
        """Goal limits and control period as a :class:`~policy.goals.GoalLimits`."""
        g = self.goal_limits
        return GoalLimits(max_speed=float(g.get("max_speed", 0.314)), max_yaw_rate=float(g.get("max_yaw_rate", 1.1)),
                          dt=self.dt)

    def _bind(self, design: Design) -> None:
        check_design(self.manifest, design)
        self._graph = GraphBatch.repeat(design, 1)
        self._inputs = {t: torch.zeros(self._graph.num_modules.get(t, 0), d) for t, d in self._in_dims.items()}
        self._views = {t: x.numpy() for t, x in self._inputs.items()}
        tpl = self._graph.templates[0]
        self._rows = [(m.type, int(tpl.rank[i])) for i, m in enumerate(design.modules)]
        self._plan: CompiledPlan | None = None
        if isinstance(self.net, ModularGNN):
            plan = self._plan = CompiledPlan(self.net, self._graph)
            # per module: a view into the plan's input buffer, and where its means lie in plan.output
            self._slots = [plan.inputs[t][r] for t, r in self._rows]
            spans = []
            for t, r in self._rows:
                at = plan.output_slices.get(t)
                d = self._out_dims[t]
                spans.append(slice(0, 0) if at is None else slice(at.start + r * d, at.start + (r + 1) * d))
            self._spans = spans

    def act(self, inputs: Sequence[np.ndarray]) -> list[np.ndarray]:
        """Per-module inputs (design order, :func:`policy.layouts.policy_inputs`) -> mean outputs.

        Each output is the module's normalised [u_1..u_J, tau_1..tau_J]
        (empty for a module without joints). Raises PolicyOutputError on a
        non-finite output and PolicyInputError on inputs of the wrong shape.
        """
        if self.design is None:
            raise PolicyInputError("this PolicyRunner holds weights only: bind a design with for_design(design)")
        if len(inputs) != len(self._rows):
            raise PolicyInputError(f"{self.design.label()} has {len(self._rows)} modules, got {len(inputs)} inputs")
        if self._plan is not None:
            return self._act_plan(inputs)
        try:
            for (t, r), x in zip(self._rows, inputs, strict=True):
                self._views[t][r] = x
        except ValueError as exc:
            raise PolicyInputError(f"policy input of the wrong size for {self.design.label()}: {exc}") from exc
        with torch.inference_mode():
            means = {t: v[0].numpy() for t, v in self.net(self._graph, self._inputs).items()}
        result = [means[t][r].copy() for t, r in self._rows]
        return self._checked(result, all(np.isfinite(v).all() for v in means.values()))

    def _act_plan(self, inputs: Sequence[np.ndarray]) -> list[np.ndarray]:
        assert self._plan is not None and self.design is not None
        try:
            for view, x in zip(self._slots, inputs, strict=True):
                view[...] = x
        except ValueError as exc:
            raise PolicyInputError(f"policy input of the wrong size for {self.design.label()}: {exc}") from exc
        means = self._plan().copy()
        return self._checked([means[s] for s in self._spans], bool(np.isfinite(means).all()))

    def _checked(self, result: list[np.ndarray], finite: bool) -> list[np.ndarray]:
        assert self.design is not None
        if not finite:
            bad = [m.uid for y, m in zip(result, self.design.modules, strict=True) if not np.isfinite(y).all()]
            raise PolicyOutputError(f"non-finite policy output for module(s) {', '.join(bad)} of "
                                    f"{self.design.label()}; the commands were not sent")
        return result
