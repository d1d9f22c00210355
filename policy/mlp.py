"""MLP baselines with the same forward API as :class:`policy.gnn.ModularGNN`.

- :class:`HardwareConditionedMLP`: one MLP for every design. Its input has a
  slot for the root and for each root port; a slot holds the module's input
  zero-padded to the widest module input, plus a one-hot of its type (all
  zeros for an empty port). Its output has the same slots, zero-padded.
- :class:`SharedTrunkMLP`: shared hidden layers with an input and an output
  layer per training design; it cannot run a design it was not built for.

Both return per-type Gaussian outputs (mean, soft-clamped log-variance) so
the dynamics model, its loss and the trainer work unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from modules_hw.catalog import Catalog
from modules_hw.design import Design
from policy.gnn import GNNConfig, Outputs, mlp, soft_clamp
from policy.graph import GraphBatch

__all__ = ["HardwareConditionedMLP", "SharedTrunkMLP"]


class HardwareConditionedMLP(nn.Module):
    """An MLP over fixed per-port slots with one-hot module types (see the module docstring)."""

    def __init__(self, catalog: Catalog, in_dims: Mapping[str, int], out_dims: Mapping[str, int],
                 config: GNNConfig) -> None:
        super().__init__()
        self.catalog = catalog
        self.config = config
        self.in_dims = {t: int(in_dims[t]) for t in catalog.names}
        self.out_dims = {t: int(out_dims[t]) for t in catalog.names}
        self.num_slots = 1 + catalog.root.num_ports
        self.in_max = max(self.in_dims.values())
        self.out_max = max(max(self.out_dims.values()), 1)
        self.slot_width = self.in_max + len(catalog.names)
        self.net = mlp(self.num_slots * self.slot_width, self.num_slots * 2 * self.out_max,
                       config.hidden, config.mlp_layers)

    def forward(self, graph: GraphBatch, inputs: Mapping[str, Tensor]) -> Outputs:
        for tpl in graph.templates:
            if not tpl.design.is_standard:
                raise ValueError(f"the hardware-conditioned MLP needs every module on the body; "
                                 f"{tpl.design.label()} has deeper modules")
        ref = next(iter(inputs.values()))
        x = ref.new_zeros(graph.num_graphs * self.num_slots, self.slot_width)
        flat_idx = {t: graph.graph_of[t] * self.num_slots + graph.slot_of[t] for t in self.catalog.names}
        for i, t in enumerate(self.catalog.names):
            n = graph.num_modules[t]
            if n == 0:
                continue
            onehot = ref.new_zeros(n, len(self.catalog.names))
            onehot[:, i] = 1.0
            pad = ref.new_zeros(n, self.in_max - self.in_dims[t])
            x = x.index_copy(0, flat_idx[t], torch.cat([inputs[t], pad, onehot], dim=-1))
        y = self.net(x.reshape(graph.num_graphs, -1)).reshape(-1, 2 * self.out_max)
        out: Outputs = {}
        c = self.config
        for t in self.catalog.names:
            rows = y.index_select(0, flat_idx[t])
            d = self.out_dims[t]
            out[t] = (rows[:, :d], soft_clamp(rows[:, self.out_max : self.out_max + d], c.logvar_min, c.logvar_max))
        return out


class SharedTrunkMLP(nn.Module):
    """Shared hidden layers, an input and an output layer per design (see the module docstring)."""

    def __init__(self, catalog: Catalog, in_dims: Mapping[str, int], out_dims: Mapping[str, int],
                 config: GNNConfig, designs: Sequence[str]) -> None:
        super().__init__()
        self.catalog = catalog
        self.config = config
        self.in_dims = {t: int(in_dims[t]) for t in catalog.names}
        self.out_dims = {t: int(out_dims[t]) for t in catalog.names}
        self.design_names = [Design.parse(n, catalog).label() for n in designs]
        if not self.design_names:
            raise ValueError("a shared-trunk MLP needs at least one design")
        h = config.hidden
        self.heads_in = nn.ModuleDict({n: nn.Linear(self._width(n, self.in_dims), h) for n in self.design_names})
        layers: list[nn.Module] = [nn.ReLU()]
        for _ in range(config.mlp_layers - 1):
            layers += [nn.Linear(h, h), nn.ReLU()]
        self.trunk = nn.Sequential(*layers)
        self.heads_out = nn.ModuleDict(
            {n: nn.Linear(h, 2 * self._width(n, self.out_dims)) for n in self.design_names})

    def _width(self, name: str, dims: Mapping[str, int]) -> int:
        design = Design.parse(name, self.catalog)
        return sum(dims[m.type] for m in design.modules)

    def forward(self, graph: GraphBatch, inputs: Mapping[str, Tensor]) -> Outputs:
        flat = graph.unpack(inputs, self.in_dims)
        means, logvars = [], []
        c = self.config
        for (design, _), x in zip(graph.groups, flat, strict=True):
            name = design.label()
            if name not in self.heads_in:
                raise ValueError(f"the shared-trunk MLP has no layers for design {name}: it only runs "
                                 f"{', '.join(self.design_names)}")
            y = self.heads_out[name](self.trunk(self.heads_in[name](x)))
            mean, raw = y.chunk(2, dim=-1)
            means.append(mean)
            logvars.append(soft_clamp(raw, c.logvar_min, c.logvar_max))
        mean_t = graph.pack(means, self.out_dims)
        logvar_t = graph.pack(logvars, self.out_dims)
        return {t: (mean_t[t], logvar_t[t]) for t in self.catalog.names}
