"""Configuration of the MBRL training run (``robotd train --config FILE``).

A TOML file with top-level keys of :class:`MBRLConfig` and one table per
section (``[sim]``, ``[collect]``, ``[model]``, ``[trajopt]``, ``[bc]``, ``[dagger]``, ``[eval]``).
Every key is optional (defaults are the paper's numbers where it gives
them); unknown keys are errors, so a typo never goes unnoticed.
``configs/paper.toml`` holds the paper's sizes, ``configs/cpu.toml`` a run
that fits about an hour on two CPU cores.

A config may start from another: a top-level ``base = "other.toml"`` (a
path relative to the file) takes every setting of that file, and the keys
given beside it replace the base's one by one (within a table, key by key).
Bases may have bases; :func:`resolve_toml` gives the merged settings and
:func:`dump_toml` writes them as one self-contained file (the run directory
keeps that one as ``RUN/config.toml``).
"""

from __future__ import annotations

import dataclasses
import json
import textwrap
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from modules_hw.design import DesignError, design_set
from modules_hw.errors import RobotdError
from policy.gnn import GNNConfig

if TYPE_CHECKING:
    from sim_backend.env import SimConfig

__all__ = [
    "TrainConfigError",
    "SimSection",
    "CollectConfig",
    "ModelConfig",
    "TrajOptConfig",
    "START_STATES",
    "BCConfig",
    "DaggerConfig",
    "EvalConfig",
    "MBRLConfig",
    "load_config",
    "resolve_toml",
    "with_absolute_paths",
    "dump_toml",
    "config_to_dict",
    "sim_of_manifest",
]


class TrainConfigError(RobotdError, ValueError):
    """A training configuration that is missing, malformed or inconsistent."""


@dataclass(frozen=True)
class SimSection:
    """The simulated world of the whole run (``[sim]``): the random rollouts, the MPC runs, the student's
    start states and every evaluation happen in it, and it is fixed for the life of a run (an extension
    may not change it, and a model fit refuses rollouts recorded in another world). The checkpoint
    manifest keeps it in ``train_config.sim``, so ``robotd eval`` and the simulated demo use the world a
    policy was trained in."""

    contact_stiffness: float = 0.0
    """Soft ground contacts: stiffness [N/m] (``sim_backend.env.SimConfig.contact_stiffness``). 0: PyBullet's
    rigid contacts, the paper's (and the shipped policy's)."""
    contact_damping: float = 300.0
    """Damping of the soft contacts [N s/m] (only with a stiffness)."""

    def __post_init__(self) -> None:
        if not self.contact_stiffness >= 0:
            raise TrainConfigError(f"sim.contact_stiffness must be >= 0 [N/m] (0: rigid contacts), "
                                   f"got {self.contact_stiffness!r}")
        if not self.contact_damping >= 0:
            raise TrainConfigError(f"sim.contact_damping must be >= 0 [N s/m], got {self.contact_damping!r}")

    def world(self) -> SimConfig:
        """The simulator settings of this world."""
        from sim_backend.env import SimConfig

        return SimConfig().with_contacts(self.contact_stiffness, self.contact_damping)


def sim_of_manifest(manifest: dict[str, Any]) -> SimConfig:
    """The world a checkpoint was trained in (its ``sim``, else its ``train_config.sim``; rigid contacts, the
    world of every checkpoint written before ``[sim]`` existed, when it has neither)."""
    stored = manifest.get("sim") or (manifest.get("train_config") or {}).get("sim") or {}
    return _build(SimSection, stored, "checkpoint manifest train_config [sim]").world()


@dataclass(frozen=True)
class CollectConfig:
    """Random-action data collection (PAPER_FACTS.md: smooth random actions)."""

    rollouts_per_joint: int = 300
    """Rollouts per actuated joint of each design."""
    steps: int = 100
    """Control steps per rollout."""
    workers: int = 0
    """Worker processes (0: all cores)."""
    knot_every: tuple[int, ...] = (10,)
    """Spline knot spacings [control steps], cycled over rollouts (the paper: 10 only)."""
    periodic_per_joint: int = 0
    """Extra rollouts per joint with periodic random actions (``sim_backend.rollouts``; not the paper's: 0,
    off), in ``RUN/data/periodic``; model fits train on them beside the splines, validation stays on splines."""
    gait_per_joint: int = 0
    """Extra rollouts per joint of random scripted gaits (``sim_backend.gaits``; not the paper's: 0, off) on
    the designs with legs, in ``RUN/data/gait``; used like the periodic ones."""
    policy_runs_per_design: int = 0
    """Extra runs per design driven by the run's ``init_policy`` toward goals from the training distribution,
    with exploration noise (:mod:`policy.policy_runs`; not the paper's: 0, off), in ``RUN/data/policy``;
    model fits train on them like the periodic ones. Needs ``init_policy``."""
    policy_noise: float = 0.3
    """Largest exploration noise std on the policy runs' actions (u in [-1, 1]); runs cycle through 0, 1/3,
    2/3 and 1 times it."""

    def __post_init__(self) -> None:
        if not self.policy_noise >= 0:
            raise TrainConfigError(f"collect.policy_noise must be >= 0, got {self.policy_noise!r}")
        for key in ("periodic_per_joint", "gait_per_joint", "policy_runs_per_design"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise TrainConfigError(f"collect.{key} must be an integer >= 0, got {value!r}")
        if not self.knot_every or any(not isinstance(k, int) or isinstance(k, bool) or k < 1
                                      for k in self.knot_every):
            raise TrainConfigError(f"collect.knot_every must be positive integers, got {self.knot_every!r}")


@dataclass(frozen=True)
class ModelConfig:
    """The learned dynamics model and its training schedule."""

    hidden: int = 350
    """Hidden layer width of the GNN's MLPs."""
    internal: int = 100
    """Internal (node state) width."""
    message: int = 50
    """Message width."""
    lstm_hidden: int = 50
    """Hidden width of the LSTM-style update cell."""
    mlp_layers: int = 2
    """Hidden layers of each MLP (input, update, output)."""
    n_int: int = 2
    """Internal propagation steps per forward pass."""
    first_steps: int = 10000
    """Gradient steps of the first fit (random data)."""
    refit_steps: int = 1000
    """Gradient steps of each later refit."""
    lr: float = 1e-3
    """Adam learning rate of the first fit."""
    refit_lr_factor: float = 0.25
    """Learning rate factor of refits (the paper: lr / 4)."""
    weight_decay: float = 1e-4
    """Adam weight decay."""
    nll_beta: float = 0.0
    """beta of the beta-NLL loss (0: the paper's plain Gaussian NLL; ``DynamicsModel.loss``)."""
    batch_per_design: int = 500
    """Sequences per design per step."""
    new_data_fraction: float = 0.1
    """Fraction of each refit batch drawn from the newest iteration's data."""
    mirror: bool = False
    """Also train on the left/right mirror image of every training episode (``policy.mirror``; a
    symmetric design's mirror episodes join its own, others' join their mirror design's when it is
    trained). The paper: off. Validation stays on the held-out random rollouts, unmirrored. With
    PyBullet's rigid contacts the wheeled designs' mirror episodes are not runs of the simulated robot
    (``policy.mirror``); runs48G10's tenth iteration measured a worse model and teacher on them with it on."""
    max_seq_len: int = 9
    """Longest predicted sequence of the curriculum."""
    seq_len_every: int = 1000
    """Steps per +1 of predicted sequence length."""
    designs_start: int = 6
    """Designs per step at the start of the designs curriculum."""
    designs_every: int = 1500
    """Steps per +1 design per step."""
    val_windows: int = 200
    """Validation windows per design (validated at the end of each fit)."""
    first_max_seconds: float = 0.0
    """Wall-time cap of the first fit [s] (0: none); the fit stops early at the cap."""
    refit_max_seconds: float = 0.0
    """Wall-time cap of each refit [s] (0: none)."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.nll_beta <= 1.0:
            raise TrainConfigError(f"model.nll_beta must lie in [0, 1], got {self.nll_beta!r}")

    def gnn(self) -> GNNConfig:
        """The GNN sizes of the model."""
        return GNNConfig(internal=self.internal, message=self.message, lstm_hidden=self.lstm_hidden,
                         hidden=self.hidden, mlp_layers=self.mlp_layers, n_int=self.n_int)


START_STATES = ("mpc", "student")
"""The values of ``[trajopt] start_states``."""


@dataclass(frozen=True)
class TrajOptConfig:
    """MPC with box-DDP on the model, executed in simulation."""

    runs_per_design: int = 100
    """MPC runs (one goal each) per design and iteration."""
    horizon: int = 20
    """Planning horizon T (states)."""
    execute: int = 10
    """Steps executed per solve before replanning."""
    replans: int = 4
    """Solves per run (run length = replans x execute)."""
    iters_first: int = 12
    """DDP iterations of a run's first solve."""
    iters_after: int = 9
    """DDP iterations of each later solve."""
    resample_fraction: float = 0.5
    """From iteration 2 on: fraction of runs starting from an earlier state (see ``start_states``)."""
    start_states: str = "mpc"
    """Where those starts come from: ``"mpc"`` (the paper) upright states of the earlier iterations'
    MPC runs; ``"student"`` the previous iteration's policy driving the robot toward the run's own goal
    in PyBullet for a random 1 .. replans x execute steps, so the teacher labels the states its student
    reaches (DAgger-like; ``policy.mpc.student_starts``)."""
    start_joint_noise: float = 0.15
    """Std of the joint-angle noise added to resampled start states [rad]."""
    gait_amplitude: float = 0.0
    """Amplitude of the optional alternating-tripod cost term [rad] (0: off; the paper's value 0.65)."""
    stratified_goals: bool = False
    """Draw each design's goal headings one per sector of the circle (``policy.goals``); the paper: i.i.d."""
    workers: int = 1
    """Processes planning designs in parallel (each with one torch thread when more than one)."""


@dataclass(frozen=True)
class BCConfig:
    """Behaviour cloning of the GNN policy on the latest TrajOpt data (or several iterations')."""

    hidden: int = 250
    """Hidden layer width of the policy's MLPs."""
    internal: int = 100
    """Internal (node state) width."""
    message: int = 50
    """Message width."""
    lstm_hidden: int = 50
    """Hidden width of the LSTM-style update cell."""
    mlp_layers: int = 2
    """Hidden layers of each MLP (input, update, output)."""
    n_int: int = 2
    """Internal propagation steps."""
    steps: int = 7000
    """Gradient steps per iteration (warm-started from the previous policy)."""
    lr: float = 3e-3
    """Adam learning rate."""
    weight_decay: float = 1e-4
    """Adam weight decay."""
    batch_per_design: int = 500
    """Samples per design per step (all designs every step)."""
    torque_weight: float = 0.25
    """Weight of the feed-forward torque NLL."""
    nll_beta: float = 0.0
    """beta-NLL exponent of the cloning loss in [0, 1] (0: the paper's plain Gaussian NLL).
    The validation loss stays the plain NLL, comparable across betas."""
    max_seconds: float = 0.0
    """Wall-time cap of each BC stage [s] (0: none); training stops early at the cap."""
    lr_final_factor: float = 1.0
    """Cosine-anneal the learning rate to lr x this over the budget (1: constant, the paper's).
    The budget is ``steps`` or ``max_seconds``, whichever runs out first, so a capped stage
    still ends annealed."""
    data_iterations: int = 1
    """Clone on the MPC runs of this many iterations, the latest and those before it (1: the latest
    only, the paper's; 0: every iteration so far). With a few hundred runs per iteration the student
    overfits one iteration's; the shipped policy was cloned on five (docs/policy_report.md)."""
    mirror: bool = False
    """Also clone the left/right mirror image of every training pair (``policy.mirror``; a symmetric
    design's mirror pairs join its own, others' join their mirror design's). The paper: off. Held-out
    pairs are split off first and are not mirrored."""
    keep_best: bool = False
    """Keep the best policy before an iteration's cloning when it scored higher than the cloning on the
    per-iteration evaluation (``[eval] designs``): of ``init_policy`` (evaluated once, stage ``eval_0``)
    and the earlier iterations' policies. The iteration's policy is then a copy of it, with a ``kept``
    entry in its manifest, and the cloning stays beside it in ``iterN/policy_cloned``; the next
    iteration seeds, starts, relabels and warm-starts from it. The paper: off (every cloning is its
    iteration's policy). On, a run that goes on from a policy better than its first teachers does not
    clone it away (docs/policy_report.md, "Going on from the shipped policy")."""
    mpc_runs: bool = True
    """Clone the MPC runs' pairs (the paper's data). False: the DAgger labels alone, e.g. labels checked in
    the simulator (``dagger.verify``), so that a student better than its teacher's MPC runs learns only
    from actions that did at least as well as its own; needs DAgger in every iteration
    (``dagger.runs_per_design`` and ``init_policy``). Not the paper's."""
    noise_rpy: float = 2e-3
    """Measurement noise std on roll and pitch [rad]."""
    noise_ang_vel: float = 5e-3
    """Measurement noise std on angular velocity [rad/s]."""
    noise_joint_angle: float = 2e-5
    """Measurement noise std on joint angles [rad]."""
    noise_joint_vel: float = 5e-2
    """Measurement noise std on joint velocities [rad/s]."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.nll_beta <= 1.0:
            raise TrainConfigError(f"bc.nll_beta must lie in [0, 1], got {self.nll_beta!r}")
        if self.data_iterations < 0:
            raise TrainConfigError(f"bc.data_iterations must be 0 (all) or more, got {self.data_iterations!r}")

    def gnn(self) -> GNNConfig:
        """The GNN sizes of the policy."""
        return GNNConfig(internal=self.internal, message=self.message, lstm_hidden=self.lstm_hidden,
                         hidden=self.hidden, mlp_layers=self.mlp_layers, n_int=self.n_int)


@dataclass(frozen=True)
class DaggerConfig:
    """DAgger relabelling (``[dagger]``, :mod:`policy.dagger`; not in the paper): from the second iteration
    on, the previous iteration's student drives every training design in simulation and the MPC teacher on
    the new model labels the states it reaches; the cloning takes those labels beside the MPC runs."""

    runs_per_design: int = 0
    """Student runs per design and iteration, goals from the training distribution (0: off, the paper's)."""
    every: int = 2
    """Label every k-th state of a run (each label is one box-DDP plan of ``trajopt.iters_first`` iterations)."""
    repeat: int = 4
    """Each label is cloned this many times (oversampled beside the MPC runs' pairs)."""
    zero_seeds: bool = False
    """Also plan every label from zero seeds and keep whichever plan costs less on the model (twice the
    DDP work): the student's rollout alone can hold a plan in the student's local optimum. With ``verify``
    the simulator chooses between the two plans (and the student's own actions) instead of the model's cost."""
    verify: bool = False
    """Check every label in PyBullet (:func:`policy.dagger.verify_labels`): the teacher's plan and the
    student's own actions each run the metric's 10-step window from the student's state, and the student's
    action replaces the label where it got closer to the goal (a teacher on a learned model may plan worse
    than the student it labels)."""
    search: int = 0
    """Label with no model (:func:`policy.dagger.search_plans`; not the paper's): at each picked state, this
    many candidates each add one offset (per joint, N(0, ``search_std`` squared), held over the metric's
    10-step window) to the student's own next actions; each runs in PyBullet and the label is the first
    action of the best one where it beats the student (the ``verify`` check; implied). 0: the MPC teacher
    on the iteration's model. With ``bc.mpc_runs`` off as well nothing needs a model or MPC runs, so the
    run has no ``collect``, ``model_i`` or ``trajopt_i`` stages (:attr:`MBRLConfig.model_free`): each
    iteration is then a round of search labels, cloning and evaluation (configs/cpu_search.toml)."""
    search_std: float = 0.15
    """Std of the search's offsets (the actions' range is [-1, 1])."""
    search_tail: int = 0
    """The check's branches go on this many steps more with the student driving and are scored as a whole
    (0: the 10-step window alone)."""
    label_dirs: tuple[str, ...] = ()
    """Label directories made elsewhere (``python -m policy.dagger --out DIR``, another run's ``iterN/dagger``)
    that every cloning of the run takes beside its own iterations' labels, e.g. the earlier rounds of a search
    the run goes on from. A relative path is taken from the directory of the config file that sets it. A
    directory may hold some of the training designs only (e.g. more labels of the hexapod)."""
    start_noise_share: float = 0.0
    """This share of the student's runs starts from a perturbed rest pose (the start noise of ``robotd eval
    --start-noise``, seeds of 1000 and up, so never an evaluation start), the rest from the settled one."""

    def __post_init__(self) -> None:
        if self.runs_per_design < 0 or self.every < 1 or self.repeat < 1:
            raise TrainConfigError(f"[dagger]: runs_per_design must be 0 (off) or more and every and repeat at "
                                   f"least 1, got {self.runs_per_design!r}, {self.every!r}, {self.repeat!r}")
        if self.search < 0 or self.search_std <= 0 or self.search_tail < 0:
            raise TrainConfigError(f"[dagger]: search and search_tail must be 0 or more and search_std above 0, "
                                   f"got {self.search!r}, {self.search_tail!r}, {self.search_std!r}")
        if not 0.0 <= self.start_noise_share <= 1.0:
            raise TrainConfigError(f"[dagger]: start_noise_share must lie in [0, 1], got {self.start_noise_share!r}")
        if self.search and self.zero_seeds:
            raise TrainConfigError("[dagger]: search plans with no model, so zero_seeds (a second DDP plan) does "
                                   "not apply; leave one of them out")


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation with the velocity-matching metric in PyBullet."""

    designs: str = "train"
    """Designs evaluated after every iteration (train, transfer, all or names)."""
    final_designs: str = "all"
    """Designs evaluated for the shipped checkpoint."""
    windows: int = 4
    """10-step metric windows per test goal."""
    workers: int = 0
    """Worker processes (0: all cores)."""
    start_noise_seeds: int = 0
    """Not in the paper: each iteration's evaluation also runs the test goals from this many perturbed rest
    poses (``robotd eval --start-noise``, seeds 0, 6, 12, ...: no start drawn twice), and ``bc.keep_best``
    and the exported iteration are chosen on the mean over all 1 + N start sets instead of the six runs from
    rest alone, whose figure moves by 0.02 between clonings of the same quality (docs/policy_report.md). 0:
    the from-rest metric alone. Fixed for a run's life: every evaluation it compares must have the same."""
    validation_goals: int = 0
    """Not in the paper: N > 0 chooses (``bc.keep_best``, the exported iteration) on N validation goals
    (``robotd eval --goals validation --goal-count N``, seed 0), from rest and from the ``start_noise_seeds``
    start sets (start seeds 0, N, 2 N, ...), instead of on the test goals, so that the test figures a run
    reports are free of its own choices. The test goals from rest are still run and reported. 0: choose on
    the test goals. Fixed for a run's life."""

    def __post_init__(self) -> None:
        if self.windows < 1 or self.workers < 0 or self.start_noise_seeds < 0 or self.validation_goals < 0:
            raise TrainConfigError(f"[eval]: windows must be at least 1 and workers, start_noise_seeds and "
                                   f"validation_goals 0 or more, got {self.windows!r}, {self.workers!r}, "
                                   f"{self.start_noise_seeds!r}, {self.validation_goals!r}")


@dataclass(frozen=True)
class MBRLConfig:
    """The whole run: random data, then iterations of model -> TrajOpt -> BC."""

    designs: tuple[str, ...] = ()
    """Training designs (6-letter names); empty means the paper's 12."""
    iterations: int = 3
    """Outer iterations."""
    seed: int = 0
    """Seed of every random choice in the run."""
    threads: int = 2
    """torch threads in the main process."""
    init_policy: str = ""
    """A policy checkpoint the run starts from (not in the paper; empty: none, the paper's start). It
    stands for iteration 0's policy: iteration 1's MPC is seeded by it and its resampled runs start where
    it drives (``trajopt.start_states``), iteration 1's DAgger stage (when on) labels its states, and
    iteration 1's cloning is warm-started from it, so its widths must be ``[bc]``'s. A relative path is
    taken from the config file's directory. ``collect.policy_runs_per_design`` adds its runs to the model's
    data. So a new run can go on from the shipped policy (``robotd/assets/policy``) instead of from nothing."""
    sim: SimSection = field(default_factory=SimSection)
    collect: CollectConfig = field(default_factory=CollectConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    trajopt: TrajOptConfig = field(default_factory=TrajOptConfig)
    bc: BCConfig = field(default_factory=BCConfig)
    dagger: DaggerConfig = field(default_factory=DaggerConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def __post_init__(self) -> None:
        if not self.designs:
            object.__setattr__(self, "designs", tuple(design_set("train")))
        if self.iterations < 1:
            raise TrainConfigError("iterations must be at least 1")
        if self.trajopt.execute > self.trajopt.horizon:
            raise TrainConfigError("trajopt.execute must not exceed trajopt.horizon")
        if self.collect.policy_runs_per_design and not self.init_policy:
            raise TrainConfigError("collect.policy_runs_per_design needs a policy to drive: set init_policy")
        if not self.bc.mpc_runs and not (self.dagger.runs_per_design and self.init_policy):
            raise TrainConfigError("bc.mpc_runs = false clones the DAgger labels alone, so every iteration needs "
                                   "them: set dagger.runs_per_design and init_policy")
        if self.dagger.search and not self.dagger.runs_per_design:
            raise TrainConfigError("dagger.search labels the student's runs: set dagger.runs_per_design")
        if self.trajopt.start_states not in START_STATES:
            raise TrainConfigError(f"trajopt.start_states must be one of {', '.join(START_STATES)}, "
                                   f"got {self.trajopt.start_states!r}")

    @property
    def model_free(self) -> bool:
        """A run with no dynamics model: the labels come from the search in the simulator
        (``dagger.search``) and the cloning takes them alone (``bc.mpc_runs`` off), so the ``collect``,
        ``model_i`` and ``trajopt_i`` stages have nothing to give and do not run."""
        return bool(self.dagger.search) and not self.bc.mpc_runs


T = TypeVar("T")


def _build(cls: type[T], data: dict[str, Any], where: str) -> T:
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise TrainConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(fields)}")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        default = getattr(cls(), name)
        if dataclasses.is_dataclass(default):
            if not isinstance(value, dict):
                raise TrainConfigError(f"{where}: [{name}] must be a table")
            kwargs[name] = _build(type(default), value, f"{where} [{name}]")
        elif name == "label_dirs":
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise TrainConfigError(f"{where}: {name} must be a list of strings, got {value!r}")
            kwargs[name] = tuple(value)
        elif isinstance(default, tuple):
            if isinstance(value, list):
                kwargs[name] = tuple(value)
            elif isinstance(value, int) and not isinstance(value, bool):
                kwargs[name] = (value,)
            else:
                kwargs[name] = tuple(design_set(str(value)))
        elif isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
            kwargs[name] = float(value)
        elif type(value) is not type(default):
            raise TrainConfigError(f"{where}: {name} must be a {type(default).__name__}, got {value!r}")
        else:
            kwargs[name] = value
    return cls(**kwargs)


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise TrainConfigError(f"config file {path} does not exist; see configs/cpu.toml") from None
    except tomllib.TOMLDecodeError as exc:
        raise TrainConfigError(f"config file {path} is not valid TOML: {exc}") from None


def resolve_toml(path: Path) -> tuple[dict[str, Any], list[Path]]:
    """The settings of a config file with its ``base`` chain merged in, and the chain (the file first).

    Raises TrainConfigError for a missing or malformed file anywhere in the chain, a ``base`` that is not
    a string, or a cycle.
    """
    chain: list[Path] = []
    layers: list[dict[str, Any]] = []
    current = Path(path)
    while True:
        if current.resolve() in [c.resolve() for c in chain]:
            names = " -> ".join(str(c) for c in [*chain, current])
            raise TrainConfigError(f"config bases form a cycle: {names}")
        data = _read_toml(current)
        chain.append(current)
        layers.append(data)
        base = data.pop("base", None)
        if base is None:
            break
        if not isinstance(base, str) or not base:
            raise TrainConfigError(f"{current}: base must be the path of another config file, got {base!r}")
        target = current.parent / base
        if not target.is_file():
            raise TrainConfigError(f"{current}: base {base!r} does not exist (looked for {target})")
        current = target
    merged: dict[str, Any] = {}
    for layer in reversed(layers):  # the farthest base first, the file itself last
        for key, value in layer.items():
            if isinstance(value, dict) and isinstance(merged.get(key), dict):
                merged[key] = {**merged[key], **value}
            else:
                merged[key] = value
    return merged, chain


def _toml_value(value: Any, where: str) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)  # 0.5, 1e-05, inf and nan are all TOML floats
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a TOML basic string
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v, where) for v in value) + "]"
    raise TrainConfigError(f"{where}: cannot write {value!r} to TOML")


def dump_toml(data: dict[str, Any], header: str = "") -> str:
    """TOML text for settings of the shape configs have (top-level values, then one level of tables)."""
    lines = [f"# {part}" for line in header.splitlines() for part in textwrap.wrap(line, 76) or [""]]
    tables = {k: v for k, v in data.items() if isinstance(v, dict)}
    if lines:
        lines.append("")
    lines += [f"{k} = {_toml_value(v, k)}" for k, v in data.items() if k not in tables]
    for name, table in tables.items():
        lines += ["", f"[{name}]"]
        for k, v in table.items():
            if isinstance(v, dict):
                raise TrainConfigError(f"[{name}] {k}: nested tables are not config settings")
            lines.append(f"{k} = {_toml_value(v, f'[{name}] {k}')}")
    return "\n".join(lines) + "\n"


def load_config(path: Path) -> MBRLConfig:
    """Read and validate a training config (its ``base`` chain merged in); raise TrainConfigError naming
    the problem."""
    data, chain = resolve_toml(Path(path))
    where = str(path) if len(chain) == 1 else f"{path} (with bases {', '.join(str(c) for c in chain[1:])})"
    data = with_absolute_paths(data, chain, where)
    try:
        return _build(MBRLConfig, data, where)
    except DesignError as exc:
        raise TrainConfigError(f"{where}: {exc}") from None


def with_absolute_paths(data: dict[str, Any], chain: list[Path], where: str) -> dict[str, Any]:
    """``data`` (settings of :func:`resolve_toml`) with ``init_policy`` an absolute path: a relative one is
    taken from the directory of the file in the ``base`` chain that sets it. Raise TrainConfigError when
    it is not a checkpoint directory."""
    data = _absolute_label_dirs(data, chain, where)
    value = data.get("init_policy")
    if not isinstance(value, str) or not value:
        return data
    setter = next((c for c in chain if "init_policy" in _read_toml(c)), chain[0])
    path = (setter.parent / value).resolve()
    if not (path / "manifest.json").is_file():
        raise TrainConfigError(f"{where}: init_policy {value!r} is not a checkpoint directory (no "
                               f"{path / 'manifest.json'})")
    return {**data, "init_policy": str(path)}


def _absolute_label_dirs(data: dict[str, Any], chain: list[Path], where: str) -> dict[str, Any]:
    """``data`` with ``[dagger] label_dirs`` absolute (from the directory of the file that sets them); raise
    TrainConfigError for one that is not a directory of label files."""
    dagger = data.get("dagger")
    if not isinstance(dagger, dict):
        return data
    values = dagger.get("label_dirs")
    if not isinstance(values, list) or not values:
        return data
    setter = next((c for c in chain if "label_dirs" in _read_toml(c).get("dagger", {})), chain[0])
    paths = []
    for value in values:
        if not isinstance(value, str):
            return data  # _build names the bad value
        path = (setter.parent / value).resolve()
        if not path.is_dir() or not any(path.glob("*.npz")):
            raise TrainConfigError(f"{where}: [dagger] label_dirs {value!r} is not a directory of label files "
                                   f"(no {path}/NAME.npz)")
        paths.append(str(path))
    return {**data, "dagger": {**dagger, "label_dirs": paths}}


def config_from_dict(data: dict[str, Any], where: str) -> MBRLConfig:
    """A config from its stored dict form; keys it lacks (added to the code since) take their defaults."""
    try:
        return _build(MBRLConfig, data, where)
    except DesignError as exc:
        raise TrainConfigError(f"{where}: {exc}") from None


def config_to_dict(config: MBRLConfig) -> dict[str, Any]:
    """JSON-able form (stored in the run directory and the checkpoint manifest)."""
    out = dataclasses.asdict(config)
    out["designs"] = list(config.designs)
    return out
