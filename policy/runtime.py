"""Running a policy checkpoint on one design, fast at batch 1.

:class:`PolicyRunner` binds the shared weights to one design: it precomputes
the design's graph indices and preallocated per-type input tensors, so a
control tick only copies the per-module inputs in, runs the network under
``torch.inference_mode`` and copies the means out. The same weights serve
every design (:meth:`PolicyRunner.for_design`), zero-shot for designs never
trained on.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from modules_hw.design import Design
from modules_hw.errors import RobotdError
from policy.checkpoint import check_design, load_checkpoint
from policy.gnn import ModularGNN
from policy.goals import GoalLimits
from policy.graph import GraphBatch

__all__ = ["PolicyRunner", "PolicyOutputError", "PolicyInputError"]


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


def _run(layers: Layers, x: torch.Tensor) -> torch.Tensor:
    last = len(layers) - 1
    for i, (wt, b) in enumerate(layers):
        x = torch.addmm(b, x, wt)
        if i < last:
            x = torch.relu_(x)
    return x


class FrozenGNN:
    """Inference-only copy of a :class:`ModularGNN` (weights snapshot, pre-transposed for addmm).

    Gives the same means as the module's forward at about half the cost for
    one graph; used by :class:`PolicyRunner` for GNN checkpoints.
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
        self._fast = FrozenGNN(net) if isinstance(net, ModularGNN) else None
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
        try:
            for (t, r), x in zip(self._rows, inputs, strict=True):
                self._views[t][r] = x
        except ValueError as exc:
            raise PolicyInputError(f"policy input of the wrong size for {self.design.label()}: {exc}") from exc
        with torch.inference_mode():
            if self._fast is not None:
                means = {t: v.numpy() for t, v in self._fast(self._graph, self._inputs).items()}
            else:
                means = {t: v[0].numpy() for t, v in self.net(self._graph, self._inputs).items()}
        result = [means[t][r].copy() for t, r in self._rows]
        if not all(np.isfinite(v).all() for v in means.values()):
            bad = [m.uid for y, m in zip(result, self.design.modules, strict=True) if not np.isfinite(y).all()]
            raise PolicyOutputError(f"non-finite policy output for module(s) {', '.join(bad)} of "
                                    f"{self.design.label()}; the commands were not sent")
        return result
