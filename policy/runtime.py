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
The earlier paths (per-type torch, stacked NumPy) live in
``bench/inference_paths.py`` as the benchmark's baselines.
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
from policy.checkpoint import CheckpointError, check_design, load_checkpoint
from policy.gnn import GNNConfig, ModularGNN
from policy.goals import GoalLimits
from policy.graph import GraphBatch
from policy.heading import HeadingHold, is_rate

__all__ = ["PolicyRunner", "PolicyOutputError", "PolicyInputError", "CompiledPlan", "ASYMMETRIC"]

ASYMMETRIC = "asymmetric"
"""``inference.mirror_average`` value: mirror-average only on designs that are not their own mirror image."""


class PolicyOutputError(RobotdError, RuntimeError):
    """The policy produced a non-finite output (never sent to the actuators)."""


class PolicyInputError(RobotdError, ValueError):
    """Per-module policy inputs that do not fit the design."""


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

    def __init__(self, net: nn.Module, manifest: Mapping[str, Any], design: Design | None = None,
                 mirror_average: bool | str | None = None, heading_hold: float | None = None, *,
                 inference: Mapping[str, Any] | None = None) -> None:
        if manifest.get("kind") != "policy":
            raise ValueError(f"PolicyRunner needs a policy checkpoint, not a {manifest.get('kind')!r} one")
        self.net = net.eval()
        self.manifest = dict(manifest)
        overrides = {k: v for k, v in (("mirror_average", mirror_average), ("heading_hold", heading_hold))
                     if v is not None}
        overrides.update(inference or {})  # any inference setting; None removes the checkpoint's
        if overrides:
            merged = {**self.manifest.get("inference", {}), **overrides}
            self.manifest["inference"] = {k: v for k, v in merged.items() if v is not None}
        inference = self.manifest.get("inference", {})
        if not isinstance(inference, Mapping) or not (
                isinstance(setting := inference.get("mirror_average", False), bool) or setting == ASYMMETRIC):
            raise CheckpointError(f"manifest 'inference' must be an object with a 'mirror_average' of true, false "
                                  f"or {ASYMMETRIC!r}, got {inference!r}")
        self.mirror_average: bool | str = setting
        """Average each output with the mirrored output for the mirrored inputs (:meth:`act`): True, False,
        or ``"asymmetric"``: only on a design that is not its own mirror image, since on one that is, from a
        symmetric start and on a straight goal, the average keeps every command symmetric and no gait that
        alternates sides can start (docs/policy_report.md). The manifest's ``inference.mirror_average``
        unless given."""
        hold = inference.get("heading_hold", 0.0)
        if not is_rate(hold):
            raise CheckpointError(f"manifest 'inference.heading_hold' must be a gain >= 0 [1/s] (0: off), "
                                  f"got {hold!r}")
        self.heading_hold = float(hold)
        """Gain [1/s] of the heading hold the controllers driving this policy put around it
        (:meth:`new_heading_hold`, :mod:`policy.heading`); 0: off. The manifest's
        ``inference.heading_hold`` unless given. :meth:`act` itself never changes the goal."""
        cap = inference.get("heading_turn_cap")
        if cap is not None and not is_rate(cap):
            raise CheckpointError(f"manifest 'inference.heading_turn_cap' must be a yaw rate >= 0 [rad/s] "
                                  f"(absent: none), got {cap!r}")
        self.heading_turn_cap = None if cap is None else float(cap)
        """The heading hold's turn cap [rad/s] (:attr:`policy.heading.HeadingHold.turn_cap`; None: none), on the
        designs :meth:`turn_cap_for` says."""
        min_legs = inference.get("heading_turn_cap_min_legs", 0)
        if isinstance(min_legs, bool) or not isinstance(min_legs, int) or min_legs < 0:
            raise CheckpointError(f"manifest 'inference.heading_turn_cap_min_legs' must be a whole number >= 0 "
                                  f"(absent: 0, the cap on every design), got {min_legs!r}")
        if min_legs and cap is None:
            raise CheckpointError("manifest 'inference.heading_turn_cap_min_legs' is set but there is no "
                                  "'inference.heading_turn_cap' for it to limit")
        self.heading_turn_cap_min_legs = min_legs
        """The turn cap applies on designs with at least this many legs (0: on every design). Legs stall when
        asked for turns near the yaw-rate limit, wheels do not (docs/policy_report.md, "Heading hold")."""
        self.dt = float(manifest.get("dt", 1.0 / 12.0))
        self.goal_limits: dict[str, float] = dict(manifest.get("goal_limits", {}))
        self.design = design
        self._in_dims = {t: int(v) for t, v in manifest["in_dims"].items()}
        self._out_dims = {t: int(v) for t, v in manifest["out_dims"].items()}
        if design is not None:
            self._bind(design)

    @classmethod
    def from_checkpoint(cls, source: str | Path | tuple[nn.Module, Mapping[str, Any]],
                        design: Design | None = None, mirror_average: bool | str | None = None,
                        heading_hold: float | None = None, *,
                        inference: Mapping[str, Any] | None = None) -> PolicyRunner:
        """From a checkpoint directory or an already loaded ``(module, manifest)``; ``inference`` overrides
        any of the manifest's inference settings (a value of None removes the setting)."""
        if isinstance(source, tuple):
            net, manifest = source
        else:
            net, manifest = load_checkpoint(source, kind="policy")
        return cls(net, manifest, design, mirror_average, heading_hold, inference=inference)

    def averages(self, design: Design) -> bool:
        """Whether :meth:`act` mirror-averages on ``design`` (:attr:`mirror_average`)."""
        return self.mirror_average is True or (self.mirror_average == ASYMMETRIC and not design.is_symmetric())

    def for_design(self, design: Design) -> PolicyRunner:
        """A runner for another design with the same weights (and the same inference settings)."""
        return PolicyRunner(self.net, self.manifest, design)

    @property
    def limits(self) -> GoalLimits:
        """Goal limits and control period as a :class:`~policy.goals.GoalLimits`."""
        g = self.goal_limits
        return GoalLimits(max_speed=float(g.get("max_speed", 0.314)), max_yaw_rate=float(g.get("max_yaw_rate", 1.1)),
                          dt=self.dt)

    def turn_cap_for(self, design: Design) -> float | None:
        """The heading hold's turn cap on ``design`` [rad/s]: :attr:`heading_turn_cap` where the design has at
        least :attr:`heading_turn_cap_min_legs` legs (modules of type ``leg``), else None (no cap)."""
        if self.heading_turn_cap is None or design.count("leg") < self.heading_turn_cap_min_legs:
            return None
        return self.heading_turn_cap

    def new_heading_hold(self) -> HeadingHold | None:
        """A fresh heading hold for one controller of this policy on its design (None when :attr:`heading_hold`
        is 0). The turn cap is :meth:`turn_cap_for` the bound design; a runner without a design gets the cap
        only if it applies on every design."""
        if self.heading_hold == 0.0:
            return None
        limits = self.limits
        if self.design is not None:
            cap = self.turn_cap_for(self.design)
        else:
            cap = self.heading_turn_cap if self.heading_turn_cap_min_legs == 0 else None
        return HeadingHold(self.heading_hold, limits.max_yaw_rate, limits.max_speed, turn_cap=cap)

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
        self._twin: PolicyRunner | None = None
        if self.averages(design):
            from policy.mirror import policy_input_mirror

            twin = design.mirror()
            self._twin = PolicyRunner(self.net, self.manifest, twin, mirror_average=False)
            self._in_mirror = policy_input_mirror(design)
            self._in_splits = np.cumsum([self._in_dims[m.type] for m in twin.modules])[:-1]
            # per module of ``design``: its place in the mirror design's order, and its output signs
            where = {m.uid: i for i, m in enumerate(twin.modules)}
            joints = {t.name: np.array([j.mirror_sign for j in t.joints], dtype=np.float32)
                      for t in design.catalog.types}
            self._out_back = [(where[m.uid], np.tile(joints[m.type], 2)) for m in design.modules]

    def act(self, inputs: Sequence[np.ndarray]) -> list[np.ndarray]:
        """Per-module inputs (design order, :func:`policy.layouts.policy_inputs`) -> mean outputs.

        Each output is the module's normalised [u_1..u_J, tau_1..tau_J]
        (empty for a module without joints). Raises PolicyOutputError on a
        non-finite output and PolicyInputError on inputs of the wrong shape.

        With :attr:`mirror_average` the output is the mean of the network's
        output and the mirror image (``policy.mirror``) of its output on the
        mirror design for the mirrored inputs, each clipped to [-1, 1] first:
        the policy then does exactly the mirror of what it does in the
        mirrored situation (a symmetric design at rest told to go straight
        gets a symmetric command). It costs a second forward pass.
        """
        if self.design is None:
            raise PolicyInputError("this PolicyRunner holds weights only: bind a design with for_design(design)")
        if len(inputs) != len(self._rows):
            raise PolicyInputError(f"{self.design.label()} has {len(self._rows)} modules, got {len(inputs)} inputs")
        out = self._act_once(inputs)
        if self._twin is None:
            return out
        try:
            flat = np.concatenate([np.asarray(x, dtype=np.float64).reshape(-1) for x in inputs])
            mirrored = self._twin._act_once(np.split(self._in_mirror(flat), self._in_splits))
        except (ValueError, IndexError) as exc:
            raise PolicyInputError(f"policy input of the wrong size for {self.design.label()}: {exc}") from exc
        # both clipped to the actions' range first, as every consumer clips (an average of two actions)
        return [0.5 * (np.clip(y, -1.0, 1.0) + np.clip(mirrored[j], -1.0, 1.0) * sign)
                for y, (j, sign) in zip(out, self._out_back, strict=True)]

    def _act_once(self, inputs: Sequence[np.ndarray]) -> list[np.ndarray]:
        assert self.design is not None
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
