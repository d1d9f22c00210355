"""Training the dynamics model (GNN or an MLP baseline) on rollouts.

The schedule is the paper's (PAPER_FACTS.md): Adam (lr 1e-3, weight decay
1e-4), multi-step NLL with discount 0.95, a sequence-length curriculum
(1 -> 9 predicted steps, +1 every ``seq_every`` steps) and a designs-per-step
curriculum (``designs_start``, +1 every ``designs_every`` steps). All designs
of a step are batched into ONE GraphBatch and one backward pass: the same
gradient as accumulating per-design losses (each weighted by its share of
module outputs), at a fraction of the cost.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from modules_hw.catalog import Catalog
from modules_hw.design import Design
from policy.data import Rollouts
from policy.gnn import GNNConfig, ModularGNN
from policy.graph import GraphBatch
from policy.layouts import model_in_dims, model_out_dims
from policy.model import DynamicsModel, TypeStates, normalisation_stats

__all__ = ["TrainConfig", "ModelTrainer", "build_core", "ARCHS", "Batch", "ModelRun", "run_model_training"]

ARCHS = ("gnn", "hc-mlp", "trunk-mlp")


@dataclass(frozen=True)
class TrainConfig:
    """Schedule of model training (defaults: the paper's)."""

    steps: int = 10000
    """Optimiser steps in total."""
    batch_per_design: int = 500
    """Windows per design per step."""
    lr: float = 1e-3
    """Adam learning rate."""
    weight_decay: float = 1e-4
    """Adam weight decay."""
    discount: float = 0.95
    """Per-step discount of the multi-step loss."""
    nll_beta: float = 0.0
    """beta of the beta-NLL loss (:meth:`DynamicsModel.loss`); 0 is the paper's plain Gaussian NLL."""
    seq_start: int = 1
    """Predicted steps at the start of the sequence-length curriculum."""
    seq_max: int = 9
    """Predicted steps at the end of the curriculum."""
    seq_every: int = 1000
    """Optimiser steps between sequence-length increments."""
    designs_start: int = 6
    """Designs per step at the start of the designs curriculum."""
    designs_every: int = 1500
    """Optimiser steps between increments of designs per step."""
    val_every: int = 500
    """Optimiser steps between validations."""
    val_horizon: int = 9
    """Predicted steps of the validation error."""
    val_windows: int = 400
    """Validation windows per design (fixed, drawn once)."""
    normalise: bool = True
    """Standardise model inputs and output deltas with training-data statistics."""
    seed: int = 0
    """Seed of window sampling and design choice."""

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Batch:
    """Windows of several designs packed per module type."""

    graph: GraphBatch
    states: TypeStates
    """[H+1, n_t, S_t] true world-frame states."""
    actions: TypeStates
    """[H, n_t, A_t] actions."""


def build_core(arch: str, catalog: Catalog, designs: Sequence[str], config: GNNConfig,
               in_dims: Mapping[str, int] | None = None, out_dims: Mapping[str, int] | None = None) -> nn.Module:
    """The network of an architecture, sized by ``config`` (MLPs use its hidden width and layers)."""
    from policy.mlp import HardwareConditionedMLP, SharedTrunkMLP

    ind = dict(in_dims or model_in_dims(catalog))
    outd = dict(out_dims or model_out_dims(catalog))
    if arch == "gnn":
        return ModularGNN(catalog, ind, outd, config)
    if arch == "hc-mlp":
        return HardwareConditionedMLP(catalog, ind, outd, config)
    if arch == "trunk-mlp":
        return SharedTrunkMLP(catalog, ind, outd, config, designs)
    raise ValueError(f"unknown architecture {arch!r}; choose one of {', '.join(ARCHS)}")


def make_batch(catalog: Catalog, data: Mapping[str, Rollouts], names: Sequence[str],
               windows: Sequence[tuple[np.ndarray, np.ndarray]]) -> Batch:
    """Pack per-design windows (states [H+1, n, S], actions [H, n, A]) into one batch."""
    designs = [data[n].design for n in names]
    graph = GraphBatch.from_designs(designs, [w[0].shape[1] for w in windows])
    sd = {t.name: t.state_dim for t in catalog.types}
    ad = {t.name: t.action_dim for t in catalog.types}
    states = graph.pack([torch.from_numpy(s) for s, _ in windows], sd)
    actions = graph.pack([torch.from_numpy(a) for _, a in windows], ad)
    return Batch(graph, states, actions)


class ModelTrainer:
    """Trains a :class:`DynamicsModel` on per-design training rollouts; validates on held-out ones."""

    def __init__(self, model: DynamicsModel, train: Mapping[str, Rollouts], val: Mapping[str, Rollouts],
                 config: TrainConfig) -> None:
        self.model = model
        self.train_data = dict(train)
        self.val_data = dict(val)
        self.cfg = config
        self.names = sorted(self.train_data)
        self.step = 0
        self.rng = np.random.default_rng(config.seed)
        self.opt = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        self.history: list[dict[str, Any]] = []
        self._val_batch = self._fixed_val_batch()
        self._val_scales: dict[str, dict[str, torch.Tensor]] = {}

    def fit_normalisation(self, windows: int = 2000) -> None:
        """Set the model's normalisation from training windows of one step."""
        batch = self._batch(self.names, 1, windows)
        self.model.set_normalisation(normalisation_stats(self.model.catalog, batch.states, batch.actions))

    def horizon(self, step: int) -> int:
        c = self.cfg
        return min(c.seq_start + step // max(c.seq_every, 1), c.seq_max)

    def designs_per_step(self, step: int) -> int:
        c = self.cfg
        return min(c.designs_start + step // max(c.designs_every, 1), len(self.names))

    def _batch(self, names: Sequence[str], horizon: int, n: int) -> Batch:
        windows = [self.train_data[m].sample(self.rng, horizon, n) for m in names]
        return make_batch(self.model.catalog, self.train_data, names, windows)

    def _fixed_val_batch(self) -> Batch | None:
        if not self.val_data:
            return None
        names = sorted(self.val_data)
        # One generator per design: a design's windows do not depend on which others are validated.
        windows = [self.val_data[m].sample(np.random.default_rng((self.cfg.seed + 1, zlib.crc32(m.encode()))),
                                           self.cfg.val_horizon, self.cfg.val_windows) for m in names]
        return make_batch(self.model.catalog, self.val_data, names, windows)

    def train_step(self) -> float:
        """One optimiser step over a random subset of designs; returns the loss."""
        k = self.designs_per_step(self.step)
        pick = sorted(self.rng.choice(len(self.names), size=k, replace=False))
        batch = self._batch([self.names[i] for i in pick], self.horizon(self.step), self.cfg.batch_per_design)
        self.model.train()
        loss = self.model.loss(batch.graph, batch.states, batch.actions, self.cfg.discount, self.cfg.nll_beta)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.step += 1
        return float(loss.detach())

    def validate(self) -> dict[str, Any]:
        """Multi-step validation error per design and against the constant baseline.

        The error unit is each design's validation one-step delta std per
        dimension (floored: :meth:`_val_scale`), so runs on different training
        sets compare directly.
        """
        if self._val_batch is None:
            return {}
        self.model.eval()
        out: dict[str, Any] = {"step": self.step, "designs": {}}
        names = sorted(self.val_data)
        for g, name in enumerate(names):
            single = self._design_slice(self._val_batch, g, name)
            err, base = self.model.multistep_error(single.graph, single.states, single.actions,
                                                   self._val_scale(name))
            out["designs"][name] = {"error": float(err.mean()), "baseline": float(base.mean()),
                                    "error_per_step": [float(e) for e in err]}
        vals = out["designs"].values()
        out["error"] = float(np.mean([v["error"] for v in vals]))
        out["baseline"] = float(np.mean([v["baseline"] for v in vals]))
        self.history.append(out)
        return out

    def _val_scale(self, name: str) -> dict[str, torch.Tensor]:
        """Error unit: the std of every one-step delta in the design's validation data.

        All valid transitions are used, not only the sampled windows: some
        dimensions (a car's pitch and vertical speed) barely move except in
        rare bumps, and a std estimated from a few hundred windows can be 10x
        too small, which lets those dimensions swamp the error. Some barely
        move at all (an all-wheel body's height and roll: std 1e-4 of a
        legged body's), so each unit is floored at a tenth of the type's std
        pooled over all validated designs; without the floor a prediction
        wrong by a millimetre in height counted a million times its weight.
        """
        if not self._val_scales:
            own: dict[str, dict[str, torch.Tensor]] = {}
            for design in sorted(self.val_data):
                data = self.val_data[design]
                ep, start = data.window_starts(1)
                batch = make_batch(self.model.catalog, self.val_data, [design], [data.windows(ep, start, 1)])
                stats = normalisation_stats(self.model.catalog, batch.states, batch.actions)
                own[design] = {k: v["out_std"] for k, v in stats.items()}
            for t in self.model.catalog.names:
                present = [own[d][t] for d in own if t in own[d]]
                pooled = torch.stack(present).pow(2).mean(0).sqrt() if present else torch.ones(1)
                for design in own:
                    unit = torch.maximum(own[design][t], 0.1 * pooled) if t in own[design] else torch.ones(1)
                    self._val_scales.setdefault(design, {})[t] = unit.clamp_min(1e-6)
        return self._val_scales[name]

    def _design_slice(self, batch: Batch, g: int, name: str) -> Batch:
        graph = batch.graph
        design, count = graph.groups[g]
        single = GraphBatch.from_designs([design], [count])
        states = {t: v[:, graph.row_offset[g][t] : graph.row_offset[g][t] + single.num_modules[t]]
                  for t, v in batch.states.items()}
        actions = {t: v[:, graph.row_offset[g][t] : graph.row_offset[g][t] + single.num_modules[t]]
                   for t, v in batch.actions.items()}
        return Batch(single, states, actions)

    def run(self, steps: int, progress: bool = True,
            on_validate: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
        """Train until ``steps`` optimiser steps in total; validate periodically and at the end."""
        from tqdm import tqdm

        result: dict[str, Any] = {}
        bar = tqdm(total=steps, initial=self.step, disable=not progress, desc="model", unit="step")
        while self.step < steps:
            loss = self.train_step()
            bar.update(1)
            if self.step % 10 == 0:
                bar.set_postfix(loss=f"{loss:.3f}", H=self.horizon(self.step))
            if self.step % self.cfg.val_every == 0 or self.step == steps:
                result = self.validate()
                bar.write(f"step {self.step}: val error {result.get('error', float('nan')):.4f} "
                          f"(constant baseline {result.get('baseline', float('nan')):.4f})")
                if on_validate is not None:
                    on_validate(result)
        bar.close()
        return result or self.validate()

    def state_dict(self) -> dict[str, Any]:
        """Resumable trainer state (optimiser, step, RNG) next to the model weights."""
        return {"opt": self.opt.state_dict(), "step": self.step, "rng": self.rng.bit_generator.state,
                "history": self.history}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.opt.load_state_dict(state["opt"])
        self.step = int(state["step"])
        self.rng.bit_generator.state = state["rng"]
        self.history = list(state.get("history", []))


def designs_of(data: Mapping[str, Rollouts]) -> list[Design]:
    return [data[n].design for n in sorted(data)]


@dataclass(frozen=True)
class ModelRun:
    """One model training run from rollouts to a checkpoint (``robotd train --stage model``)."""

    data_dir: str
    """Directory of ``<design>.npz`` rollout files."""
    designs: tuple[str, ...]
    """Design names to train on."""
    out: str
    """Checkpoint directory to write (and to resume from)."""
    arch: str = "gnn"
    """gnn, hc-mlp or trunk-mlp."""
    gnn: GNNConfig = GNNConfig()
    """Network sizes (the MLPs use ``hidden`` and ``mlp_layers``)."""
    train: TrainConfig = TrainConfig()
    """Schedule."""
    val_fraction: float = 0.1
    """Share of each design's episodes held out for validation."""
    max_episodes: int | None = None
    """Use at most this many training episodes per design (data-size experiments)."""
    resume: bool = False
    """Continue from ``out`` if it holds a checkpoint of this run."""
    progress: bool = True
    """Show a progress bar."""


def run_model_training(run: ModelRun) -> dict[str, Any]:
    """Train, validating and checkpointing every ``val_every`` steps; returns the last validation."""
    from pathlib import Path

    from modules_hw.catalog import DEFAULT_CATALOG
    from policy.checkpoint import load_checkpoint, make_manifest, save_checkpoint
    from policy.data import load_rollouts

    data = load_rollouts(Path(run.data_dir), list(run.designs))
    splits = {n: r.split(run.val_fraction, seed=run.train.seed) for n, r in data.items()}
    train = {n: s[0] if run.max_episodes is None else s[0].select(slice(0, run.max_episodes))
             for n, s in splits.items()}
    val = {n: s[1] for n, s in splits.items()}
    out = Path(run.out)
    resumed = run.resume and (out / "trainer.pt").is_file()
    if resumed:
        module, _ = load_checkpoint(out, kind="model")
        assert isinstance(module, DynamicsModel)
        model = module
    else:
        core = build_core(run.arch, DEFAULT_CATALOG, list(run.designs), run.gnn)
        model = DynamicsModel(DEFAULT_CATALOG, core, normalise=run.train.normalise)
    trainer = ModelTrainer(model, train, val, run.train)
    if resumed:
        trainer.load_state_dict(torch.load(out / "trainer.pt", weights_only=True))
    else:
        trainer.fit_normalisation()
    dt = next(iter(data.values())).dt

    def save(result: dict[str, Any]) -> None:
        manifest = make_manifest(
            "model", run.arch, DEFAULT_CATALOG, run.gnn, dt=dt, designs=list(run.designs),
            normalisation={"enabled": run.train.normalise}, evaluation=result,
            train_config=run.train.to_json(), data_dir=str(run.data_dir), step=trainer.step,
            train_episodes={n: r.num_episodes for n, r in train.items()},
            parameters=sum(p.numel() for p in model.parameters()))
        save_checkpoint(out, model, manifest, extra={"trainer.pt": trainer.state_dict()})

    result = trainer.run(run.train.steps, progress=run.progress, on_validate=save)
    save(result)
    return result
