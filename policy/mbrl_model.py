"""The model stage of the MBRL loop: fit on random data, refit on everything so far.

Training data: the random rollouts less the held-out tenth (and the
periodic and gait rollouts of ``collect.periodic_per_joint`` and
``gait_per_joint`` when given) and every
earlier iteration's TrajOpt runs. The first
fit follows the paper's schedule (curricula on sequence length and designs
per step). A refit continues the previous model at a lower learning rate
with the full sequence length and all designs per step, and draws
``new_data_fraction`` of every design's windows from the newest TrajOpt
data. Validation always uses the same held-out random rollouts, so
the error is comparable across iterations. With ``model.mirror`` every
training episode's mirror image (``policy.mirror``) is trained on too.

A long fit checkpoints itself every ``CHECKPOINT_SECONDS`` (model weights,
optimiser, step, RNG and the training seconds spent, ``trainer.pt`` beside
the weights), so an interrupted stage resumes mid-way with its wall-time
cap counting the time already spent, and a run in progress can be probed
(``python -m policy.model_probe --model RUN/iterN/model``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from modules_hw.catalog import DEFAULT_CATALOG
from policy.checkpoint import load_checkpoint, make_manifest, save_checkpoint
from policy.data import DataError, Rollouts, load_rollouts
from policy.mbrl_config import MBRLConfig
from policy.model import DynamicsModel
from policy.train_model import Batch, ModelTrainer, TrainConfig, build_core, make_batch
from policy.trajdata import TrajData
from sim_backend.env import SimConfig, SimError

__all__ = ["fit_model", "as_rollouts", "merge_rollouts", "mirror_rollouts", "with_mirror_episodes", "MixedTrainer",
           "CHECKPOINT_SECONDS"]

CHECKPOINT_SECONDS = 300.0
"""Wall time between mid-stage checkpoints of a model fit."""
PARTIAL = "trainer.pt"


def as_rollouts(data: TrajData, steps: int | None = None) -> Rollouts:
    """TrajOpt runs as model-training rollouts, padded with invalid steps to ``steps``."""
    n, t, _ = data.actions.shape
    steps = steps or t
    pad = steps - t
    states = np.concatenate([data.states, np.repeat(data.states[:, -1:], pad, 1)], 1)
    actions = np.concatenate([data.actions, np.zeros((n, pad, data.actions.shape[-1]))], 1)
    valid = np.concatenate([data.valid, np.zeros((n, pad), bool)], 1)
    torques = np.concatenate([data.torques, np.zeros((n, pad, data.torques.shape[-1]))], 1)
    return Rollouts(data.design, states.astype(np.float32), actions.astype(np.float32), valid, data.dt,
                    torques.astype(np.float32))


def merge_rollouts(parts: Sequence[Rollouts]) -> Rollouts:
    """Episodes of one design from several sources (padded to the longest)."""
    steps = max(p.actions.shape[1] for p in parts)
    padded = []
    for p in parts:
        if p.actions.shape[1] < steps:
            torques = p.torques if p.torques is not None else np.zeros_like(p.actions)
            p = as_rollouts(TrajData(p.design, p.states, p.actions, torques, p.valid,
                                     np.zeros((len(p.states), 3)), p.dt), steps)
        padded.append(p)
    cat = lambda f: np.concatenate([getattr(p, f) for p in padded])  # noqa: E731
    torques = np.concatenate([p.torques if p.torques is not None else np.zeros_like(p.actions) for p in padded])
    return Rollouts(parts[0].design, cat("states"), cat("actions"), cat("valid"), parts[0].dt, torques)


def mirror_rollouts(data: Rollouts) -> Rollouts:
    """The left/right mirror image of every episode (``policy.mirror``), on the mirror design."""
    from policy.mirror import joint_mirror, state_mirror

    states, joints = state_mirror(data.design), joint_mirror(data.design)
    f32 = lambda a: np.asarray(a, dtype=np.float32)  # noqa: E731
    torques = None if data.torques is None else f32(joints(data.torques))
    return Rollouts(data.design.mirror(), f32(states(data.states)), f32(joints(data.actions)), data.valid,
                    data.dt, torques, data.meta)


def with_mirror_episodes(data: Mapping[str, Rollouts]) -> dict[str, Rollouts]:
    """Each design's episodes and the mirror images of those of its mirror design (itself when symmetric)."""
    out = {}
    for name, rollouts in data.items():
        twins = [mirror_rollouts(r) for r in data.values() if r.design.mirror().label() == name]
        out[name] = merge_rollouts([rollouts, *twins])  # on rollouts.design: the same layout, same label
    return out


class MixedTrainer(ModelTrainer):
    """A trainer that draws a fixed fraction of each design's windows from the newest data."""

    def __init__(self, model: DynamicsModel, train: Mapping[str, Rollouts], val: Mapping[str, Rollouts],
                 config: TrainConfig, newest: Mapping[str, Rollouts], fraction: float) -> None:
        super().__init__(model, train, val, config)
        self.newest = dict(newest)
        self.fraction = fraction

    def _batch(self, names: Sequence[str], horizon: int, n: int) -> Batch:
        n_new = int(round(self.fraction * n))
        windows = []
        for m in names:
            s, a = self.train_data[m].sample(self.rng, horizon, n - n_new)
            if n_new and m in self.newest and self.newest[m].window_starts(horizon)[0].size:
                s2, a2 = self.newest[m].sample(self.rng, horizon, n_new)
                s, a = np.concatenate([s, s2], 1), np.concatenate([a, a2], 1)
            windows.append((s, a))
        return make_batch(self.model.catalog, self.train_data, names, windows)


def _train_config(cfg: MBRLConfig, refit: bool, n_designs: int, seed: int) -> TrainConfig:
    m = cfg.model
    steps = m.refit_steps if refit else m.first_steps
    return TrainConfig(
        steps=steps, batch_per_design=m.batch_per_design, lr=m.lr * (m.refit_lr_factor if refit else 1.0),
        weight_decay=m.weight_decay, nll_beta=m.nll_beta, seq_start=m.max_seq_len if refit else 1,
        seq_max=m.max_seq_len,
        seq_every=m.seq_len_every, designs_start=n_designs if refit else min(m.designs_start, n_designs),
        designs_every=m.designs_every, val_every=max(steps, 1), val_horizon=m.max_seq_len,
        val_windows=m.val_windows, seed=seed,
    )


def _train(trainer: ModelTrainer, steps: int, max_seconds: float, progress: bool, spent: float = 0.0,
           checkpoint: Callable[[float], None] | None = None) -> dict[str, Any]:
    """``steps`` optimiser steps or until the wall-time cap (``spent`` seconds of it already used), then
    one validation; ``checkpoint(seconds_spent)`` is called every ``CHECKPOINT_SECONDS``."""
    from tqdm import tqdm

    start = time.monotonic() - spent
    last = time.monotonic()
    cap = max_seconds if max_seconds > 0 else float("inf")
    with tqdm(total=steps, initial=trainer.step, desc="model", unit="step", disable=not progress) as bar:
        while trainer.step < steps:
            if time.monotonic() - start > cap:
                bar.write(f"model: wall-time cap of {max_seconds:.0f} s reached after {trainer.step} steps")
                break
            loss = trainer.train_step()
            bar.update(1)
            if trainer.step % 10 == 0:
                bar.set_postfix(loss=f"{loss:.3f}", H=trainer.horizon(trainer.step))
            if checkpoint is not None and time.monotonic() - last > CHECKPOINT_SECONDS:
                checkpoint(time.monotonic() - start)
                last = time.monotonic()
    return trainer.validate()


def _check_world(world: SimConfig, data: Mapping[Path, Mapping[str, Rollouts]]) -> None:
    """Raise DataError when a rollout file was recorded in another simulated world than the run's ``[sim]``."""
    for directory, rollouts in data.items():
        for name, r in rollouts.items():
            stored = r.meta.get("sim")
            if not isinstance(stored, dict):
                continue  # written without simulator settings (synthetic data)
            try:
                recorded = SimConfig.from_dict(stored, f"{directory}/{name}.npz")
            except SimError as exc:
                raise DataError(str(exc)) from None
            if recorded != world:
                raise DataError(
                    f"{directory}/{name}.npz was recorded with {recorded.describe()}, but the run's [sim] is "
                    f"{world.describe()}; a run keeps one world: collect its data again in a new run directory"
                )


def fit_model(cfg: MBRLConfig, random_dir: Path, earlier: Sequence[Mapping[str, TrajData]],
              previous: Path | None, out: Path, seed: int, progress: bool = True,
              extra_dirs: Mapping[Path, Sequence[str]] | None = None) -> dict[str, Any]:
    """Fit (``previous`` None) or refit the model; save it as a checkpoint at ``out``; return figures.

    ``extra_dirs``: directories of other rollouts (``<design>.npz``, e.g. periodic or gait actions), each with
    the designs it holds, to train on beside the random ones; validation stays on the random ones.
    """
    names = list(cfg.designs)
    random = load_rollouts(random_dir, names)
    more = [load_rollouts(d, [n for n in held if n in names]) for d, held in (extra_dirs or {}).items()]
    _check_world(cfg.sim.world(), {random_dir: random, **dict(zip(extra_dirs or {}, more, strict=True))})
    train, val = {}, {}
    for n in names:
        tr, va = random[n].split(0.1, seed=cfg.seed)
        extra = [m[n] for m in more if n in m]
        traj = [as_rollouts(e[n]) for e in earlier]
        train[n] = merge_rollouts([tr, *extra, *traj]) if extra or traj else tr
        val[n] = va
    if cfg.model.mirror:
        train = with_mirror_episodes(train)
    refit = previous is not None
    tcfg = _train_config(cfg, refit, len(names), seed)
    resume = (out / PARTIAL).is_file()
    if resume:  # an interrupted fit of this stage: continue it
        model, _ = load_checkpoint(out, kind="model")
    elif previous is not None:
        model, _ = load_checkpoint(previous, kind="model")
    else:
        core = build_core("gnn", DEFAULT_CATALOG, names, cfg.model.gnn())
        model = DynamicsModel(DEFAULT_CATALOG, core, normalise=True)
    assert isinstance(model, DynamicsModel)
    trainer: ModelTrainer
    if refit:
        newest = {n: as_rollouts(earlier[-1][n]) for n in names}
        if cfg.model.mirror:
            newest = with_mirror_episodes(newest)
        trainer = MixedTrainer(model, train, val, tcfg, newest, cfg.model.new_data_fraction)
    else:
        trainer = ModelTrainer(model, train, val, tcfg)
    spent = 0.0
    if resume:
        state = torch.load(out / PARTIAL, weights_only=True)
        trainer.load_state_dict(state)
        spent = float(state.get("seconds", 0.0))
    elif not refit:
        trainer.fit_normalisation()
    model.train()

    def manifest(validation: Mapping[str, Any]) -> dict[str, Any]:
        return make_manifest("model", "gnn", DEFAULT_CATALOG, cfg.model.gnn(), designs=names, sim=asdict(cfg.sim),
                             normalisation={"enabled": True}, train=tcfg.to_json(), step=trainer.step,
                             validation={"error": validation.get("error"), "baseline": validation.get("baseline")})

    def checkpoint(seconds: float) -> None:
        save_checkpoint(out, model, manifest({}), extra={PARTIAL: {**trainer.state_dict(), "seconds": seconds}})

    cap = cfg.model.refit_max_seconds if refit else cfg.model.first_max_seconds
    result = _train(trainer, tcfg.steps, cap, progress, spent, checkpoint)
    save_checkpoint(out, model, manifest(result))
    (out / PARTIAL).unlink(missing_ok=True)
    return {"model_val_error": float(result.get("error", np.nan)),
            "model_val_baseline": float(result.get("baseline", np.nan)), "model_steps": trainer.step,
            "model_train_episodes": int(sum(r.num_episodes for r in train.values()))}
