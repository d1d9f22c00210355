"""The model-based RL loop of the paper, resumable stage by stage.

Stages, each recorded by a marker in the run directory (:mod:`policy.rundir`):

1. ``collect``: smooth random rollouts of every training design;
2. per iteration ``i`` (1..N):
   ``model_i``   fit (i = 1) or refit the dynamics model on all data so far
                 (refits: lr x factor, ``new_data_fraction`` of each batch
                 from the newest TrajOpt data);
   ``trajopt_i`` MPC with box-DDP on the model, executed in PyBullet
                 (seeds zeros in iteration 1, then the policy on the model;
                 starts from rest, then partly resampled earlier states);
   ``dagger_i``  (``[dagger] runs_per_design`` > 0, i > 1 or an ``init_policy``;
                 not in the paper) the previous policy drives every design in PyBullet and
                 the MPC teacher on model i labels the states it reaches
                 (:mod:`policy.dagger`), or with ``[dagger] search`` a search around the
                 student's own actions in PyBullet;
   ``bc_i``      behaviour cloning of the GNN policy on iteration i's data
                 (and its DAgger labels), warm-started from the previous policy;
   ``eval_i``    the velocity-matching metric of the policy in PyBullet (with
                 ``[bc] keep_best``, not in the paper, the best policy before it,
                 ``init_policy``'s included (stage ``eval_0``), stays iteration i's
                 when it scored higher than the cloning);
   A search-only run (``dagger.search`` with ``bc.mpc_runs`` off,
   :attr:`~policy.mbrl_config.MBRLConfig.model_free`) has no ``collect``,
   ``model_i`` or ``trajopt_i`` stages: nothing it clones needs a model.
3. ``final``: the best iteration's policy (by its mean metric on the
   per-iteration designs) evaluated on ``eval.final_designs`` and exported
   with its results to ``RUN/policy``.

A config's ``init_policy`` (a trained policy checkpoint, e.g. the shipped
one) stands for iteration 0's policy: iteration 1 is then seeded, started,
relabelled and warm-started from it as later iterations are from their
predecessor, and ``collect.policy_runs_per_design`` adds its own runs to the
model's data (:mod:`policy.policy_runs`).

An interrupted run started again with the same config resumes at the first
unfinished stage; a config that differs only in more ``iterations`` extends
a run, finished or not; per-iteration metrics go to ``metrics.csv``/``.png``,
seconds per stage to ``timing.csv``/``.md``. Every stage simulates the world of
the config's ``[sim]`` table (rigid contacts unless it sets a contact stiffness).
"""

from __future__ import annotations

import json
import multiprocessing
import sys
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from modules_hw.catalog import DEFAULT_CATALOG
from modules_hw.design import Design, design_set
from policy import eval_report
from policy.checkpoint import CheckpointError, load_checkpoint, make_manifest, read_manifest, save_checkpoint
from policy.evaluate import EvalSettings, default_workers, evaluate_designs, velocity_matching
from policy.gnn import ModularGNN
from policy.goals import DEFAULT_LIMITS, VALIDATION_GOALS, sample_goal_velocities
from policy.mbrl_config import (
    MBRLConfig,
    TrainConfigError,
    TrajOptConfig,
    config_from_dict,
    config_to_dict,
    dump_toml,
    load_config,
    resolve_toml,
    with_absolute_paths,
)
from policy.mbrl_model import fit_model
from policy.policy_net import build_policy
from policy.rundir import RunDir, atomic_write_text
from policy.torch_setup import configure_torch
from policy.trajdata import TrajData, load_trajdata, save_trajdata
from sim_backend.env import SimConfig
from sim_backend.gaits import has_legs

__all__ = ["Loop", "run_from_config", "check_resume", "EXTEND_MAY_CHANGE", "RESUME_MAY_CHANGE", "finalise",
           "CheckpointPolicy", "check_init_policy"]


class CheckpointPolicy:
    """A picklable controller factory: the policy checkpoint at ``path`` through PolicyRunner."""

    def __init__(self, path: str | Path, mirror_average: bool | str | None = None,
                 heading_hold: float | None = None, inference: dict[str, Any] | None = None) -> None:
        self.path = str(path)
        self.mirror_average = mirror_average
        """None: the checkpoint's own inference setting."""
        self.heading_hold = heading_hold
        """Heading-hold gain [1/s] (0: the policy alone); None: the checkpoint's own inference setting."""
        self.inference = dict(inference or {})
        """Other inference settings over the checkpoint's (:class:`policy.runtime.PolicyRunner`; None removes)."""

    def __call__(self, design: Design) -> Any:
        from policy.evaluate import runner_controller
        from policy.runtime import PolicyRunner

        return runner_controller(PolicyRunner.from_checkpoint(self.path, design, self.mirror_average,
                                                              self.heading_hold, inference=self.inference))


class Loop:
    """One training run (see the module docstring)."""

    def __init__(self, config: MBRLConfig, run: RunDir, progress: bool = True) -> None:
        self.cfg = config
        self.run = run
        self.progress = progress
        self.names = list(config.designs)

    # -- paths ------------------------------------------------------------------

    def it_dir(self, i: int) -> Path:
        return self.run.path / f"iter{i}"

    def model_path(self, i: int) -> Path:
        return self.it_dir(i) / "model"

    def policy_path(self, i: int) -> Path:
        return self.it_dir(i) / "policy"

    def traj_path(self, i: int, name: str) -> Path:
        return self.it_dir(i) / "trajopt" / f"{name}.npz"

    def previous_policy(self, i: int) -> Path | None:
        """The policy iteration ``i`` goes on from: iteration ``i - 1``'s, for iteration 1 the config's
        ``init_policy`` (None when it has none: the paper's start from nothing)."""
        if i > 1:
            return self.policy_path(i - 1)
        return Path(self.cfg.init_policy) if self.cfg.init_policy else None

    def dagger_path(self, i: int) -> Path:
        return self.it_dir(i) / "dagger"

    def cloned_path(self, i: int) -> Path:
        """Where iteration ``i``'s cloning is moved when ``bc.keep_best`` keeps the previous policy instead."""
        return self.it_dir(i) / "policy_cloned"

    # -- the loop ---------------------------------------------------------------

    def execute(self) -> dict[str, Any]:
        with_model = not self.cfg.model_free  # a search-only run needs no data, model or MPC runs
        if with_model:
            self.run.run_stage("collect", self.collect)
        if self.cfg.bc.keep_best and self.cfg.init_policy:
            self.run.run_stage("eval_0", self.evaluate_init)
        for i in range(1, self.cfg.iterations + 1):
            if with_model:
                self.run.run_stage(f"model_{i}", lambda i=i: self.model(i))  # type: ignore[misc]
                self.run.run_stage(f"trajopt_{i}", lambda i=i: self.trajopt(i))  # type: ignore[misc]
            if self.runs_dagger(i):
                self.run.run_stage(f"dagger_{i}", lambda i=i: self.dagger(i))  # type: ignore[misc]
            self.run.run_stage(f"bc_{i}", lambda i=i: self.bc(i))  # type: ignore[misc]
            self.run.run_stage(f"eval_{i}", lambda i=i: self.evaluate(i))  # type: ignore[misc]
        return self.run.run_stage("final", lambda: finalise(self.run.path, self.cfg, self.progress))

    def collect(self) -> dict[str, Any]:
        from sim_backend.rollouts import collect

        c = self.cfg.collect
        files = collect(self.names, c.rollouts_per_joint, self.run.path / "data" / "random",
                        workers=default_workers(c.workers), seed=self.cfg.seed, T=c.steps,
                        show_progress=self.progress, knot_every=c.knot_every, sim=self.cfg.sim.world())
        files += self._extra()
        joints = {d: Design.from_name(d).num_joints for d in self.names}
        n = sum(c.rollouts_per_joint * j for j in joints.values())
        n += sum(k * (1 if f == "policy" else joints[d]) for f, _, names, k in self._extra_dirs() for d in names)
        return {"files": len(files), "rollouts": n, "steps": n * c.steps}

    def _extra_dirs(self) -> list[tuple[str, Path, list[str], int]]:
        """(family, directory, designs, count) of the extra data the config asks for: rollouts per joint of
        the periodic and gait action families, runs per design of the ``init_policy`` (family "policy")."""
        c = self.cfg.collect
        legged = [d for d in self.names if has_legs(Design.from_name(d))]
        wanted = (("periodic", self.names, c.periodic_per_joint), ("gait", legged, c.gait_per_joint),
                  ("policy", self.names, c.policy_runs_per_design))
        return [(f, self.run.path / "data" / f, names, k) for f, names, k in wanted if k and names]

    def _extra(self) -> list[Path]:
        """Collect the extra rollouts (``collect.periodic_per_joint``, ``gait_per_joint``,
        ``policy_runs_per_design``) that ``data/`` lacks."""
        from policy.policy_runs import collect_policy_runs
        from sim_backend.rollouts import collect

        c = self.cfg.collect
        workers, world = default_workers(c.workers), self.cfg.sim.world()
        files = []
        for family, out, names, k in self._extra_dirs():
            if family == "policy":
                files += collect_policy_runs(Path(self.cfg.init_policy), names, k, out, c.steps, c.policy_noise,
                                             self.cfg.seed, world, workers, self.progress)
            else:
                files += collect(names, k, out, workers=workers, seed=self.cfg.seed, T=c.steps,
                                 show_progress=self.progress, actions=family, sim=world)
        return files

    def model(self, i: int) -> dict[str, Any]:
        self._extra()  # a no-op once collected; an extension that adds them collects them here
        earlier = [{n: load_trajdata(self.traj_path(k, n)) for n in self.names} for k in range(1, i)]
        previous = self.model_path(i - 1) if i > 1 else None
        extra = {out: names for _, out, names, _ in self._extra_dirs()}
        return fit_model(self.cfg, self.run.path / "data" / "random", earlier, previous, self.model_path(i),
                         seed=self.cfg.seed, progress=self.progress, extra_dirs=extra)

    def trajopt(self, i: int) -> dict[str, Any]:
        rng = np.random.default_rng([self.cfg.seed, i])
        t = self.cfg.trajopt
        tasks = []
        for n in self.names:
            goals = sample_goal_velocities(rng, t.runs_per_design, stratified=t.stratified_goals)
            tasks.append(_TrajTask(n, goals, self._starts(i, n, rng, goals), int(rng.integers(2**31)), t,
                                   self.model_path(i), self.previous_policy(i),
                                   self.traj_path(i, n), self.cfg.sim.world()))
        workers = default_workers(t.workers)
        if workers <= 1:
            outs = [_trajopt_design(task) for task in self._bar(tasks, f"trajopt {i}")]
        else:
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
                # pool.map yields each design's result in order as it is ready: the bar moves as they finish
                outs = list(self._bar(pool.map(_trajopt_design, tasks), f"trajopt {i}", total=len(tasks)))
        scores = [v for o in outs for v in o["scores"]]
        clock = {k: sum(o["seconds"].get(k, 0.0) for o in outs) for k in outs[0]["seconds"]}
        return {"mpc_metric": float(np.mean(scores)), "plan_cost": float(np.mean([o["cost"] for o in outs])),
                "runs": len(scores), **{f"seconds_{k}": v for k, v in clock.items()},
                **{f"mpc_metric_{o['design']}": float(np.mean(o["scores"])) for o in outs}}

    def _starts(self, i: int, name: str, rng: np.random.Generator, goals: np.ndarray) -> np.ndarray | None:
        """Start states of iteration ``i``'s runs of ``name`` (NaN rows: from rest), or None (all from rest)."""
        from policy.mpc import resample_starts, student_starts

        t = self.cfg.trajopt
        student = self.previous_policy(i) if t.start_states == "student" else None
        # the MPC's own earlier states exist from iteration 2 on, a student from iteration 1 with an init_policy
        n_re = int(round(t.resample_fraction * t.runs_per_design)) if i > 1 or student else 0
        if n_re == 0:
            return None
        if student is not None:
            design = Design.from_name(name)
            drive = CheckpointPolicy(student, heading_hold=0.0)(design)  # the student alone, as it was trained
            picked = student_starts(design, drive, goals[:n_re], t.replans * t.execute, rng, t.start_joint_noise,
                                    sim=self.cfg.sim.world())
        else:
            earlier = TrajData.concat([load_trajdata(self.traj_path(k, name)) for k in range(1, i)])
            picked = resample_starts(rng, earlier, n_re, t.start_joint_noise)
        starts = np.full((t.runs_per_design, picked.shape[-1]), np.nan)
        starts[:n_re] = picked
        return starts

    def runs_dagger(self, i: int) -> bool:
        """Whether iteration ``i`` has a ``dagger`` stage: DAgger is on, there is a student (``i`` > 1 or an
        ``init_policy``), and its cloning has not run yet (an extension that turns DAgger on relabels from its
        first new cloning on, not the finished ones)."""
        return (self.previous_policy(i) is not None and self.cfg.dagger.runs_per_design > 0
                and (self.run.done(f"dagger_{i}") or not self.run.done(f"bc_{i}")))

    def dagger(self, i: int) -> dict[str, Any]:
        """The previous iteration's student (for iteration 1 the ``init_policy``) drives, the teacher on model
        ``i`` (or with ``dagger.search`` the search in PyBullet) labels (:mod:`policy.dagger`)."""
        from policy.dagger import label_designs, make_tasks, summarise

        d = self.cfg.dagger
        student = self.previous_policy(i)
        assert student is not None, "runs_dagger(i) holds only with a student"
        workers = default_workers(self.cfg.trajopt.workers)
        tasks = make_tasks(self.cfg, self.names, np.random.default_rng([self.cfg.seed, i, 20111]),
                           d.runs_per_design, self.model_path(i), student, self.dagger_path(i),
                           d.every, workers, zero_seeds=d.zero_seeds, verify=d.verify,
                           search=d.search, search_std=d.search_std, start_noise_share=d.start_noise_share,
                           search_tail=d.search_tail)
        self.dagger_path(i).mkdir(parents=True, exist_ok=True)
        outs = label_designs(tasks, workers, self.progress)
        return {**summarise(outs), **{f"dagger_student_metric_{o['design']}": o["student_metric"] for o in outs}}

    def bc(self, i: int) -> dict[str, Any]:
        from policy.bc import train_bc

        its = self.cloned_iterations(i)
        data = self.cloning_pairs(its)
        torch.manual_seed(self.cfg.seed + i)
        start = self.previous_policy(i)
        net: ModularGNN = (
            load_checkpoint(start, kind="policy")[0].train()  # type: ignore[assignment]
            if start is not None else build_policy(DEFAULT_CATALOG, self.cfg.bc.gnn())
        )
        result = train_bc(net, data, self.cfg.bc, seed=self.cfg.seed + i, progress=self.progress)
        save_checkpoint(self.policy_path(i), net, self.policy_manifest(i, cloned_iterations=its))
        return {"bc_train_loss": result.train_loss, "bc_val_loss": result.val_loss,
                "bc_val_u_mse": result.val_u_mse, "pairs": result.pairs, "bc_steps": result.steps,
                "bc_first_iteration": its[0]}

    def dagger_dirs(self, iterations: Iterable[int]) -> list[Path]:
        """The label directories of those of ``iterations`` whose ``dagger`` stage has finished, then the
        config's ``dagger.label_dirs`` (labels made elsewhere)."""
        own = [self.dagger_path(k) for k in iterations if self.run.done(f"dagger_{k}")]
        return own + [Path(p) for p in self.cfg.dagger.label_dirs]

    def cloning_pairs(self, iterations: Iterable[int]) -> list[Any]:
        """Every design's behaviour-cloning pairs (:class:`policy.bc.BCData`) from the MPC runs of ``iterations``
        and the DAgger labels of those of them that have a finished ``dagger`` stage (``dagger.repeat`` times);
        with ``bc.mpc_runs`` off, the DAgger labels alone."""
        from policy.bc import bc_pairs
        from policy.dagger import labels_only_pairs, with_dagger_pairs

        its = list(iterations)
        labelled = self.dagger_dirs(its)
        if not self.cfg.bc.mpc_runs:
            return labels_only_pairs([Design.from_name(n) for n in self.names], labelled, self.cfg.bc)
        pairs = [bc_pairs(TrajData.concat([load_trajdata(self.traj_path(k, n)) for k in its]), self.cfg.bc)
                 for n in self.names]
        return with_dagger_pairs(pairs, labelled, self.cfg.bc, self.cfg.dagger.repeat) if labelled else pairs

    def cloned_iterations(self, i: int) -> list[int]:
        """Whose MPC runs iteration ``i``'s cloning uses: the last ``bc.data_iterations`` up to ``i``."""
        n = self.cfg.bc.data_iterations
        return list(range(1 if n == 0 else max(1, i - n + 1), i + 1))

    def policy_manifest(self, i: int, **extra: Any) -> dict[str, Any]:
        """The manifest of iteration ``i``'s cloned policy (``extra``: more fields, e.g. a note)."""
        return make_manifest(
            "policy", "gnn", DEFAULT_CATALOG, self.cfg.bc.gnn(), dt=DEFAULT_LIMITS.dt,
            goal_limits={"max_speed": DEFAULT_LIMITS.max_speed, "max_yaw_rate": DEFAULT_LIMITS.max_yaw_rate},
            designs=self.names, trained=True, iteration=i, train_config=config_to_dict(self.cfg), **extra,
        )

    def evaluate(self, i: int) -> dict[str, Any]:
        """Evaluate iteration ``i``'s cloning; with ``bc.keep_best``, keep the best policy before it if that
        scored higher (:meth:`best_before`; on :func:`selection_figure`)."""
        cloned = self.cloned_path(i) if self.cloned_path(i).exists() else self.policy_path(i)  # a rerun: moved
        figures = self.figures(cloned, self.it_dir(i) / "eval")
        kept: dict[str, Any] = {}
        best = self.best_before(i) if self.cfg.bc.keep_best else None
        if best is not None:
            j, before = best
            kept = {"kept_best": int(selection_figure(before) > selection_figure(figures)),
                    **{"cloned_" + k.removeprefix("policy_"): v for k, v in figures.items()}}
            if kept["kept_best"]:
                self.keep(i, j, before["policy_metric_all"], figures["policy_metric_all"])
                kept["kept_iteration"] = j
                figures = before
        row: dict[str, Any] = {"iteration": i}
        for stage in (f"model_{i}", f"trajopt_{i}", f"dagger_{i}", f"bc_{i}"):
            if not self.run.done(stage):
                continue  # a dagger stage the config does not run
            row.update({k: v for k, v in self.run.summary(stage).items() if isinstance(v, int | float)})
        row.update(figures)
        row.update(kept)
        self.run.append_metrics(row)
        return {**figures, **kept}

    def evaluate_init(self) -> dict[str, Any]:
        """Stage ``eval_0`` (``bc.keep_best`` with an ``init_policy``): the init policy's evaluation, the first
        policy later clonings must beat (its report in ``RUN/eval_init``)."""
        return self.figures(Path(self.cfg.init_policy), self.run.path / "eval_init")

    def figures(self, policy: Path, out: Path) -> dict[str, float]:
        """``policy``'s figures on the per-iteration designs, its report written to ``out``:
        ``policy_metric_<set>``, the paper's test from rest, and with ``eval.start_noise_seeds`` N > 0
        ``policy_noise_metric_<set>``, the mean of N evaluations from perturbed rest poses (seeds 0, 6, ...),
        and ``policy_select_<set>``, the mean over all 1 + N start sets (what :func:`selection_figure` takes).
        With ``eval.validation_goals`` N' the start sets run the validation goals instead (the test goals from
        rest alone; start seeds 0, N', 2 N', ...): ``policy_val_metric_<set>`` from rest,
        ``policy_val_noise_metric_<set>`` and ``policy_select_<set>`` as before."""
        names = design_set(self.cfg.eval.designs)
        results = _evaluate(policy, names, self.cfg, self.progress)
        eval_report.write_all(results, out)
        figures = {f"policy_metric_{k}": v for k, v in eval_report.set_means(results).items()}
        n, goals = self.cfg.eval.start_noise_seeds, self.cfg.eval.validation_goals
        if goals:
            val = [eval_report.set_means(_evaluate(policy, names, self.cfg, self.progress, start_seed=start,
                                                  validation_goals=goals))
                   for start in [None, *(goals * k for k in range(n))]]  # seeds goals apart: no start twice
            for s, rest in val[0].items():
                figures[f"policy_val_metric_{s}"] = rest
                if n:
                    figures[f"policy_val_noise_metric_{s}"] = float(np.mean([m[s] for m in val[1:]]))
                figures[f"policy_select_{s}"] = float(np.mean([m[s] for m in val]))
        elif n:
            noisy = [eval_report.set_means(_evaluate(policy, names, self.cfg, self.progress, start_seed=6 * k))
                     for k in range(n)]
            for key, rest in list(figures.items()):
                s = key.removeprefix("policy_metric_")
                values = [m[s] for m in noisy]
                figures[f"policy_noise_metric_{s}"] = float(np.mean(values))
                figures[f"policy_select_{s}"] = float((rest + sum(values)) / (1 + n))
        return figures

    def best_before(self, i: int) -> tuple[int, dict[str, float]] | None:
        """The best-scoring policy before iteration ``i``'s cloning, as (iteration, its ``policy_*`` figures of
        :meth:`figures`), 0 for the init policy: of the evaluated ones, the init policy (stage ``eval_0``) and
        iterations 1 to ``i - 1`` (the first of equals, on :func:`selection_figure`). None when there is none
        (iteration 1 of a run from nothing)."""
        scored = [(j, self.run.summary(f"eval_{j}")) for j in range(i) if self.run.done(f"eval_{j}")]
        figures = [(j, {k: float(v) for k, v in s.items() if k.startswith("policy_")}) for j, s in scored]
        return max(figures, key=lambda f: selection_figure(f[1])) if figures else None

    def keep(self, i: int, j: int, metric: float, cloned_metric: float) -> None:
        """Make iteration ``i``'s policy a copy of iteration ``j``'s (0: the init policy), with a ``kept`` entry in
        its manifest; the cloning is moved to :meth:`cloned_path`."""
        source = self.policy_path(j) if j > 0 else Path(self.cfg.init_policy)
        cloned = self.cloned_path(i)
        if not cloned.exists():
            self.policy_path(i).rename(cloned)
        net, manifest = load_checkpoint(source, kind="policy")
        manifest["kept"] = {"iteration": i, "from": str(source), "metric_all": metric,
                            "cloned_metric_all": cloned_metric, "cloned": str(cloned)}
        save_checkpoint(self.policy_path(i), net, manifest)
        self.run.log(f"iteration {i}: kept {source} ({metric:.3f}) over the new cloning ({cloned_metric:.3f}), "
                     f"which is in {cloned}")

    def _bar(self, items: Iterable[Any], desc: str, total: int | None = None) -> Any:
        from tqdm import tqdm

        return tqdm(items, desc=desc, unit="design", total=total, disable=not self.progress)


@dataclass(frozen=True)
class _TrajTask:
    """One design's MPC runs of one iteration (picklable for worker processes)."""

    design: str
    goals: np.ndarray
    starts: np.ndarray | None
    seed: int
    cfg: TrajOptConfig
    model: Path
    policy: Path | None
    out: Path
    sim: SimConfig


def _trajopt_design(task: _TrajTask) -> dict[str, Any]:
    from policy.mpc import policy_seeder, run_mpc

    configure_torch(1 if task.cfg.workers > 1 else None)
    model, _ = load_checkpoint(task.model, kind="model")
    model.requires_grad_(False)
    design = Design.from_name(task.design)
    seeder = None
    if task.policy is not None:
        policy = load_checkpoint(task.policy, kind="policy")[0]
        seeder = policy_seeder(policy, model, design, task.cfg.horizon)
    planner = _planner(model, design, task.cfg)
    res = run_mpc(design, task.goals, planner, task.cfg, seeder, task.starts, seed=task.seed, sim=task.sim)
    save_trajdata(res.data, task.out)
    seconds = {**res.seconds, **{f"ddp_{k}": v for k, v in getattr(planner, "timings", {}).items()}}
    return {"design": task.design, "scores": _run_scores(res.data), "cost": float(np.mean(res.plan_cost)),
            "seconds": seconds}


def _planner(model: torch.nn.Module, design: Design, t: TrajOptConfig) -> Any:
    from policy.mpc import ddp_planner

    return ddp_planner(model, design, t.horizon, DEFAULT_LIMITS.dt, t.gait_amplitude)


def _run_scores(data: TrajData) -> list[float]:
    """The metric of each executed MPC run against its own goal (body state = first module)."""
    return [velocity_matching(data.states[b, :, :12], data.goals[b], data.dt) for b in range(len(data))]


def _evaluate(policy: Path, names: list[str], cfg: MBRLConfig, progress: bool,
              start_seed: int | None = None, validation_goals: int = 0) -> list[Any]:
    """The test goals (or ``validation_goals`` validation goals, seed 0) on ``names``: from the settled rest
    pose, or from perturbed ones drawn from ``start_seed``."""
    settings = EvalSettings(windows=cfg.eval.windows, start_noise=start_seed is not None, seed=start_seed or 0,
                            sim=cfg.sim.world(), goals="validation" if validation_goals else "test",
                            goal_count=validation_goals or VALIDATION_GOALS)
    return evaluate_designs(names, CheckpointPolicy(policy), settings, default_workers(cfg.eval.workers), progress)


def selection_figure(figures: dict[str, Any]) -> float:
    """What ``bc.keep_best`` and the export compare of an evaluation stage's figures: the mean over all start
    sets (``policy_select_all``) with ``eval.start_noise_seeds`` or ``eval.validation_goals``, the from-rest
    metric otherwise."""
    return float(figures.get("policy_select_all", figures["policy_metric_all"]))


def best_iteration(run: RunDir, iterations: int) -> int:
    """The finished iteration whose policy scored best on the per-iteration designs (:func:`selection_figure`)."""
    scores = {}
    for i in range(1, iterations + 1):
        if run.done(f"eval_{i}"):
            s = run.summary(f"eval_{i}")
            scores[i] = selection_figure(s) if "policy_metric_all" in s else -np.inf
    if not scores:
        raise TrainConfigError(f"{run.path}: no iteration has finished its evaluation yet; nothing to export")
    return max(scores, key=lambda k: scores[k])


def finalise(run_dir: Path, cfg: MBRLConfig, progress: bool = True, designs: str | None = None) -> dict[str, Any]:
    """Evaluate the best finished iteration's policy on ``designs`` and export it to ``RUN/policy``."""
    run = RunDir(run_dir)
    best = best_iteration(run, cfg.iterations)
    src = run.path / f"iter{best}" / "policy"
    spec = designs or cfg.eval.final_designs
    results = _evaluate(src, design_set(spec), cfg, progress)
    eval_report.write_all(results, run.path / "final")
    net, manifest = load_checkpoint(src, kind="policy")
    manifest["evaluation"] = {
        **eval_report.to_json(results), "designs_spec": spec, "windows": cfg.eval.windows,
        "world": cfg.sim.world().describe(),
        "command": f"robotd eval --policy {run.path / 'policy'} --designs {spec}",
    }
    manifest["source_iteration"] = best
    save_checkpoint(run.path / "policy", net, manifest)
    return {"best_iteration": best, **{f"final_metric_{k}": v for k, v in eval_report.set_means(results).items()}}


def resolved_config_text(config_path: Path) -> str:
    """``config_path`` as one self-contained TOML file, its ``base`` chain merged in (``RUN/config.toml``)."""
    data, chain = resolve_toml(config_path)
    absolute = with_absolute_paths(data, chain, str(config_path))
    if len(chain) == 1 and absolute == data:
        return Path(config_path).read_text()  # kept as written, comments included
    done = [f"its settings merged over those of {' <- '.join(str(c) for c in chain[1:])}"] if len(chain) > 1 else []
    done += ["its init_policy and label_dirs as absolute paths"] if absolute != data else []
    return dump_toml(absolute, f"{config_path}, resolved: {'; '.join(done)}.\nKeys: policy/mbrl_config.py.")


def check_init_policy(cfg: MBRLConfig) -> None:
    """Raise TrainConfigError when the config's ``init_policy`` cannot start its run: not a GNN policy
    checkpoint, or widths other than ``[bc]``'s (iteration 1's cloning is warm-started from it)."""
    if not cfg.init_policy:
        return
    try:
        manifest = read_manifest(cfg.init_policy, kind="policy")
    except CheckpointError as exc:
        raise TrainConfigError(f"init_policy: {exc}") from None
    if manifest.get("arch") != "gnn":
        raise TrainConfigError(f"init_policy {cfg.init_policy}: a {manifest.get('arch')!r} policy; a run clones "
                               "GNN policies")
    want = asdict(cfg.bc.gnn())
    stored = manifest.get("config", {})
    differ = [f"{k} {stored.get(k)!r} (config {v!r})" for k, v in want.items() if stored.get(k) != v]
    if differ:
        raise TrainConfigError(f"init_policy {cfg.init_policy}: its widths differ from [bc]'s: {', '.join(differ)}; "
                               "iteration 1's cloning is warm-started from it, so they must be the same")


def run_from_config(config_path: Path, run_dir: Path, threads: int | None = None) -> int:
    """``robotd train --config FILE --run DIR``: run or resume the whole loop; returns an exit code.

    ``threads`` (``--threads``) overrides the config's ``threads`` for this invocation.
    """
    cfg = load_config(config_path)
    check_init_policy(cfg)
    if threads is not None:
        if threads < 1:
            raise TrainConfigError(f"--threads must be at least 1, got {threads}")
        cfg = replace(cfg, threads=threads)
    run = RunDir(run_dir)
    stored = run.path / "config.json"
    current = json.dumps(config_to_dict(cfg), indent=1, sort_keys=True)
    if stored.exists():
        before = config_to_dict(config_from_dict(json.loads(stored.read_text()), str(stored)))
        started, changed = check_resume(json.loads(json.dumps(before)), json.loads(current), run_dir)
        if started < cfg.iterations:
            run.log(f"extending the run from {started} to {cfg.iterations} iterations")
            run.marker("final").unlink(missing_ok=True)  # the best of more iterations is exported again
        after = json.loads(current)
        refits = [k for k in changed if k not in RESUME_MAY_CHANGE]
        for first, keys in changes_by_first_iteration(run, refits, cfg.iterations, started).items():
            _record_changes(run, first, before, after, keys)
        cores = [k for k in changed if k in RESUME_MAY_CHANGE]
        if cores:  # they apply from the next stage on
            first = next((i for i in range(1, cfg.iterations + 1) if not run.done(f"eval_{i}")), cfg.iterations)
            _record_changes(run, first, before, after, cores)
    atomic_write_text(stored, current)
    atomic_write_text(run.path / "config.toml", resolved_config_text(config_path))
    configure_torch(cfg.threads)
    run.log(f"run {run_dir} with {config_path}: {len(cfg.designs)} designs, {cfg.iterations} iterations")
    summary = Loop(cfg, run, progress=sys.stderr.isatty() or True).execute()
    run.log(f"finished: {json.dumps(summary, default=float)}")
    return 0


EXTEND_MAY_CHANGE = ("model.nll_beta", "model.refit_steps", "model.refit_max_seconds", "model.refit_lr_factor",
                     "model.new_data_fraction", "model.mirror", "collect.periodic_per_joint",
                     "collect.gait_per_joint",
                     "trajopt.runs_per_design", "trajopt.iters_first", "trajopt.iters_after",
                     "trajopt.start_states", "bc.steps", "bc.max_seconds", "bc.mirror", "bc.data_iterations",
                     "bc.keep_best", "bc.mpc_runs",
                     "dagger.runs_per_design", "dagger.every", "dagger.repeat",
                     "dagger.zero_seeds", "dagger.verify", "dagger.search", "dagger.search_std",
                     "dagger.search_tail", "dagger.start_noise_share", "dagger.label_dirs")
"""Settings an extension may change: they govern only the stages of the iterations to come (the model refits;
periodic and gait rollouts missing from ``RUN/data/periodic`` and ``RUN/data/gait`` are collected before the
next model stage; the number of MPC runs per design, their DDP iterations and where the resampled ones
start; the cloning budget, whether it clones mirror pairs, the MPC runs at all and how many iterations' runs
it clones; whether and how much the student's states are relabelled, whether the labels are checked in the
simulator and whether (and how) the search in the simulator makes them instead of the MPC teacher;
whether a cloning that scores lower than the best policy before it replaces it). The sizes of the networks,
the cost and everything an earlier stage's results depend on stay fixed, and a run with no model
(:attr:`~policy.mbrl_config.MBRLConfig.model_free`) may not go on with one."""

RESUME_MAY_CHANGE = ("threads", "collect.workers", "trajopt.workers", "eval.workers")
"""Settings any resume may change: how the work is spread over the cores. Rollouts, MPC runs and evaluations
are seeded per item, so these change results only by floating-point summation order, except that a stage
with a wall-time cap (model fits, behaviour cloning) gets through more or fewer steps before it."""


def _first_stage(key: str) -> str:
    """The first stage of an iteration that an :data:`EXTEND_MAY_CHANGE` setting governs (its stage name
    without ``_i``): the model refit for the data and model settings, TrajOpt for the MPC runs, the
    cloning for the cloning and DAgger settings (DAgger relabels only iterations not cloned yet), the
    evaluation for ``bc.keep_best``."""
    if key == "bc.keep_best":
        return "eval"
    return {"trajopt": "trajopt", "bc": "bc", "dagger": "bc"}.get(key.partition(".")[0], "model")


def changes_by_first_iteration(run: RunDir, keys: list[str], iterations: int, started: int) -> dict[int, list[str]]:
    """The changed settings ``keys`` grouped by the first iteration they apply to: the first whose stage they
    govern (:func:`_first_stage`) has not run yet (``started + 1`` when all have)."""
    out: dict[int, list[str]] = {}
    for k in keys:
        stage = _first_stage(k)
        first = next((i for i in range(1, iterations + 1) if not run.done(f"{stage}_{i}")), started + 1)
        out.setdefault(first, []).append(k)
    return dict(sorted(out.items()))


def _differences(stored: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """Dotted keys (``section.key``, or a top-level key) whose values differ, ``iterations`` left out."""
    out = []
    for k in sorted(stored.keys() | current.keys()):
        a, b = stored.get(k), current.get(k)
        if k == "iterations" or a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            out += [f"{k}.{kk}" for kk in sorted(a.keys() | b.keys()) if a.get(kk) != b.get(kk)]
        else:
            out.append(k)
    return out


def _record_changes(run: RunDir, first: int, before: dict[str, Any], after: dict[str, Any],
                    changed: list[str]) -> None:
    """Log the settings a resume changes and append them to ``RUN/config_changes.json``."""
    def value(cfg: dict[str, Any], key: str) -> Any:
        section, _, name = key.partition(".")
        return cfg.get(section, {}).get(name) if name else cfg.get(section)

    changes = {k: [value(before, k), value(after, k)] for k in changed}
    entry = {"from_iteration": first, "changes": changes}
    run.log(f"from iteration {first} on: " + ", ".join(f"{k} {a} -> {b}" for k, (a, b) in changes.items()))
    path = run.path / "config_changes.json"
    history = json.loads(path.read_text()) if path.exists() else []
    atomic_write_text(path, json.dumps([*history, entry], indent=1))


def check_resume(stored: dict[str, Any], current: dict[str, Any], run_dir: Path) -> tuple[int, list[str]]:
    """May a run started with config ``stored`` go on with ``current``?

    Returns the old iteration count and the settings that change. Everything
    must be the same, except that ``iterations`` may grow: the run then goes
    on with the new iterations and exports its best policy again. An
    extension may also change the settings of :data:`EXTEND_MAY_CHANGE`,
    which apply to every stage not run yet (the stages already run keep
    theirs; ``RUN/config_changes.json`` records the change). Any resume
    may change the settings of :data:`RESUME_MAY_CHANGE` (recorded the same
    way). Anything else (fewer iterations included) names the differing
    keys and refuses.
    """
    differ = _differences(stored, current)
    before, now = int(stored["iterations"]), int(current["iterations"])
    allowed = set(RESUME_MAY_CHANGE) | (set(EXTEND_MAY_CHANGE) if now > before else set())
    refused = [k for k in differ if k not in allowed]
    if refused:
        hint = (f"; when adding iterations, only {', '.join(EXTEND_MAY_CHANGE + RESUME_MAY_CHANGE)} may change"
                if now > before else
                f"; resume with the same config (only {', '.join(RESUME_MAY_CHANGE)} may change), more "
                "iterations, or start a new run directory")
        raise TrainConfigError(f"{run_dir} was started with a different config (differs in: {', '.join(refused)})"
                               f"{hint}")
    if now < before:
        raise TrainConfigError(f"{run_dir} was started with {before} iterations; a resume may add iterations, "
                               f"not drop them ({now} asked)")
    if config_from_dict(stored, str(run_dir)).model_free and not config_from_dict(current, str(run_dir)).model_free:
        raise TrainConfigError(f"{run_dir} has no model or MPC runs (dagger.search with bc.mpc_runs off); its "
                               "iterations cannot go on with a model: start a new run directory")
    return before, differ
