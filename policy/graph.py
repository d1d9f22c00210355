"""Batches of design graphs packed for vectorised message passing.

A :class:`GraphBatch` holds many graphs (any mix of designs, a design may
repeat) as index tensors, so one forward pass of the modular GNN runs all
of them with a handful of tensor operations per module type:

- modules are numbered per type: the rows of type ``t`` are ordered by
  graph, then by the module's position in ``design.modules``;
- every module has one message *slot* per port of its type; slots are
  numbered type by type (``slot_offset[t] + row * num_ports + port - 1``)
  and a zero slot (``num_slots``) stands for an empty port;
- ``incoming_src[t]`` [n_t, P_t] names, for each port of each module of
  type ``t``, the slot of the neighbour across that port (the neighbour's
  own port that connects back), so incoming messages are one gather.

Graphs of one design form a *group* (``groups[g] = (design, count)``);
per-design flat vectors (modules' entries concatenated in
``design.modules`` order) are packed into per-type tensors with
:meth:`GraphBatch.pack` and back with :meth:`GraphBatch.unpack`.
Batches are cached per (designs, counts), so building one is cheap.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from modules_hw.catalog import Catalog
from modules_hw.design import Design

__all__ = ["GraphBatch", "DesignTemplate"]

_CACHE: dict[tuple[object, ...], GraphBatch] = {}
_CACHE_MAX = 256


@dataclass(frozen=True)
class DesignTemplate:
    """Per-design index tables that a batch of copies is tiled from."""

    design: Design
    types: tuple[str, ...]
    """Type name of each module, in design order."""
    rank: np.ndarray
    """Position of each module among the design's modules of its type."""
    count_of: dict[str, int]
    """Number of modules of each catalog type in the design."""
    neighbour: dict[str, np.ndarray]
    """Per type [k_t, P_t, 2]: (design index of neighbour, neighbour's port - 1), -1 when empty."""
    slot: np.ndarray
    """Per module: 0 for the root, else the port on the root it sits on (hc-MLP slots)."""

    @classmethod
    def build(cls, design: Design) -> DesignTemplate:
        cat = design.catalog
        types = tuple(m.type for m in design.modules)
        count_of = {t.name: 0 for t in cat.types}
        rank = np.zeros(len(types), dtype=np.int64)
        for i, t in enumerate(types):
            rank[i] = count_of[t]
            count_of[t] += 1
        nb = {t.name: -np.ones((count_of[t.name], t.num_ports, 2), dtype=np.int64) for t in cat.types}
        for parent, child, port in design.edges():
            nb[types[parent]][rank[parent], port - 1] = (child, 0)
            nb[types[child]][rank[child], 0] = (parent, port - 1)
        root = design.root.uid
        slot = np.array([0 if m.parent is None else (m.port if m.parent == root else -1) for m in design.modules])
        return cls(design, types, rank, count_of, nb, slot)


class GraphBatch:
    """Index tensors for B graphs, per module type (see the module docstring)."""

    def __init__(self, catalog: Catalog, groups: Sequence[tuple[Design, int]]) -> None:
        self.catalog = catalog
        self.groups: tuple[tuple[Design, int], ...] = tuple(groups)
        self.templates = tuple(DesignTemplate.build(d) for d, _ in self.groups)
        self.type_names = catalog.names
        self.num_graphs = sum(n for _, n in self.groups)
        self._build_rows()
        self._build_slots()
        self._build_columns()

    # -- construction ---------------------------------------------------------

    @classmethod
    def from_designs(cls, designs: Sequence[Design], counts: Sequence[int] | None = None) -> GraphBatch:
        """B graphs, one per entry of ``designs`` (each repeated ``counts[i]`` times if given).

        Consecutive equal designs are merged into one group. Cached.
        """
        if not designs:
            raise ValueError("a GraphBatch needs at least one design")
        counts = [1] * len(designs) if counts is None else list(counts)
        if len(counts) != len(designs) or any(c < 0 for c in counts):
            raise ValueError("counts must give one non-negative count per design")
        catalog = designs[0].catalog
        groups: list[tuple[Design, int]] = []
        for d, c in zip(designs, counts, strict=True):
            if d.catalog is not catalog and d.catalog != catalog:
                raise ValueError("all designs of a GraphBatch must share one catalog")
            if groups and groups[-1][0].label() == d.label():
                groups[-1] = (groups[-1][0], groups[-1][1] + c)
            else:
                groups.append((d, c))
        key = (id(catalog), tuple((d.label(), c) for d, c in groups))
        hit = _CACHE.get(key)
        if hit is not None:
            return hit
        batch = cls(catalog, groups)
        if len(_CACHE) >= _CACHE_MAX:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = batch
        return batch

    @classmethod
    def repeat(cls, design: Design, count: int) -> GraphBatch:
        """``count`` copies of one design."""
        return cls.from_designs([design], [count])

    def _build_rows(self) -> None:
        # row_offset[g][t]: first row of type t belonging to group g
        self.row_offset: list[dict[str, int]] = []
        n = {t: 0 for t in self.type_names}
        graph_of: dict[str, list[np.ndarray]] = {t: [] for t in self.type_names}
        slot_of: dict[str, list[np.ndarray]] = {t: [] for t in self.type_names}
        first_graph = 0
        for tpl, (_, count) in zip(self.templates, self.groups, strict=True):
            self.row_offset.append(dict(n))
            for t in self.type_names:
                k = tpl.count_of[t]
                mods = [i for i, ty in enumerate(tpl.types) if ty == t]
                graph_of[t].append(np.repeat(np.arange(count) + first_graph, k))
                slot_of[t].append(np.tile(tpl.slot[mods], count))
                n[t] += count * k
            first_graph += count
        self.num_modules: dict[str, int] = n
        self.graph_of = {t: torch.from_numpy(np.concatenate(v)) for t, v in graph_of.items()}
        """Per type: graph index of each row."""
        self.slot_of = {t: torch.from_numpy(np.concatenate(v)) for t, v in slot_of.items()}
        """Per type: 0 for the root, else the root port the module sits on (-1 deeper)."""

    def _build_slots(self) -> None:
        ports = {t.name: t.num_ports for t in self.catalog.types}
        self.num_ports = ports
        self.slot_offset: dict[str, int] = {}
        total = 0
        for t in self.type_names:
            self.slot_offset[t] = total
            total += self.num_modules[t] * ports[t]
        self.num_slots = total
        src: dict[str, list[np.ndarray]] = {t: [] for t in self.type_names}
        for g, (tpl, (_, count)) in enumerate(zip(self.templates, self.groups, strict=True)):
            for t in self.type_names:
                src[t].append(self._group_sources(g, tpl, t, count))
        self.incoming_src = {
            t: torch.from_numpy(np.concatenate(v).reshape(-1)) for t, v in src.items()
        }
        """Per type: flattened [n_t * P_t] slot index of the neighbour across each port."""

    def _group_sources(self, g: int, tpl: DesignTemplate, t: str, count: int) -> np.ndarray:
        nb = tpl.neighbour[t]  # [k, P, 2]
        k, p = nb.shape[0], nb.shape[1]
        out = np.full((count, k, p), self.num_slots, dtype=np.int64)
        if k == 0 or p == 0:
            return out.reshape(-1, p)
        empty = nb[..., 0] < 0
        j = np.where(empty, 0, nb[..., 0])
        jtype = np.array([tpl.types[i] for i in j.reshape(-1)]).reshape(k, p)
        for u in self.type_names:  # loop over types, not modules
            sel = (jtype == u) & ~empty
            if not sel.any():
                continue
            ku, pu = tpl.count_of[u], self.num_ports[u]
            base = self.slot_offset[u] + (self.row_offset[g][u] + tpl.rank[j[sel]]) * pu + nb[..., 1][sel]
            per_sample = np.arange(count)[:, None] * ku * pu
            out[:, sel] = base[None, :] + per_sample
        return out.reshape(-1, p)

    def _build_columns(self) -> None:
        self._col_cache: dict[tuple[tuple[str, int], ...], list[tuple[dict[str, torch.Tensor], torch.Tensor]]] = {}

    def _columns(self, dims: Mapping[str, int]) -> list[tuple[dict[str, torch.Tensor], torch.Tensor]]:
        """Per group: per type the columns of its modules in a flat vector, and the inverse permutation."""
        key = tuple((t, int(dims[t])) for t in self.type_names)
        hit = self._col_cache.get(key)
        if hit is not None:
            return hit
        out = []
        for tpl in self.templates:
            starts = np.cumsum([0] + [dims[t] for t in tpl.types])
            per_type: dict[str, np.ndarray] = {}
            for t in self.type_names:
                mods = [i for i, ty in enumerate(tpl.types) if ty == t]
                per_type[t] = np.concatenate(
                    [np.arange(starts[i], starts[i + 1]) for i in mods] or [np.zeros(0, np.int64)]
                ).astype(np.int64)
            order = np.concatenate([per_type[t] for t in self.type_names]).astype(np.int64)
            inverse = np.argsort(order)
            out.append(({t: torch.from_numpy(v) for t, v in per_type.items()}, torch.from_numpy(inverse)))
        self._col_cache[key] = out
        return out

    # -- packing --------------------------------------------------------------

    def flat_dim(self, group: int, dims: Mapping[str, int]) -> int:
        """Width of a flat per-design vector of group ``group`` for per-type ``dims``."""
        return sum(int(dims[t]) for t in self.templates[group].types)

    def pack(self, flat: Sequence[torch.Tensor], dims: Mapping[str, int]) -> dict[str, torch.Tensor]:
        """Per-group flat tensors [..., count_g, D_g] -> per-type tensors [..., n_t, dims[t]].

        Leading dimensions (e.g. time) are kept and must agree across groups.
        """
        if len(flat) != len(self.groups):
            raise ValueError(f"pack needs {len(self.groups)} tensors (one per design group), got {len(flat)}")
        cols = self._columns(dims)
        out: dict[str, torch.Tensor] = {}
        for t in self.type_names:
            dim = int(dims[t])
            parts = []
            for x, (c, _), (_, count), tpl in zip(flat, cols, self.groups, self.templates, strict=True):
                lead = x.shape[:-2]
                if dim == 0:
                    parts.append(x.new_zeros(*lead, count * tpl.count_of[t], 0))
                else:
                    parts.append(x.index_select(-1, c[t]).reshape(*lead, -1, dim))
            out[t] = torch.cat(parts, dim=-2)
        return out

    def unpack(self, per_type: Mapping[str, torch.Tensor], dims: Mapping[str, int]) -> list[torch.Tensor]:
        """Per-type tensors [..., n_t, dims[t]] -> per-group flat tensors [..., count_g, D_g] (design order)."""
        cols = self._columns(dims)
        out = []
        for g, (_, count) in enumerate(self.groups):
            tpl = self.templates[g]
            pieces = []
            for t in self.type_names:
                k = tpl.count_of[t]
                start = self.row_offset[g][t]
                rows = per_type[t][..., start : start + count * k, :]
                pieces.append(rows.reshape(*rows.shape[:-2], count, k * int(dims[t])))
            out.append(torch.cat(pieces, dim=-1).index_select(-1, cols[g][1]))
        return out

    def to(self, device: torch.device | str) -> GraphBatch:
        """Move the index tensors (in place; returns self)."""
        for d in (self.graph_of, self.slot_of, self.incoming_src):
            for t in d:
                d[t] = d[t].to(device)
        return self

    def __repr__(self) -> str:
        groups = ", ".join(f"{d.label()}x{c}" for d, c in self.groups)
        return f"GraphBatch({groups})"
