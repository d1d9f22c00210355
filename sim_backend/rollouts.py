"""Random-rollout collection: the paper's smooth random actions on every design.

Actions: knots every 10 control steps drawn from N(0, 0.75) per joint, a
natural cubic spline between them, clipped to [-1, 1]. ``knot_every`` may
list several spacings, cycled over the rollout index (e.g. ``(10, 10, 3)``:
every third rollout has knots every 3 steps); faster actions decorrelate a
step's action from the velocities already in the state, which the model
needs to learn what an action does from rest (docs/model_learning.md).
``actions="periodic"`` draws another family instead (not the paper's):
one frequency per rollout in [0.5, 1.5] Hz, and per joint a sine of that
frequency with its own amplitude in [0.3, 1] and phase. Every joint then
cycles in step with the others, which walks a legged design somewhere in
most rollouts and rarely flips it (a hexapod: 97 % of steps upright against
71 % under the splines, twice the net displacement; docs/model_learning.md,
"Does the model know walking?"). ``actions="gait"`` (designs with legs
only; not the paper's) drives the legs with random scripted gaits of
:mod:`sim_backend.gaits`, closed-loop, a new heading, turn, amplitude and
period every ``GAIT_SEGMENT`` steps, with N(0, ``GAIT_NOISE``) added to
their actions; other joints follow the splines. Each design gets
``rollouts_per_joint x num_joints`` rollouts of T = 100 steps, run in
worker processes (each keeps its envs between tasks). Every rollout has
its own seed derived from (seed, design, rollout index), so the data do not
depend on the number of workers or on scheduling.

On-disk format (version 1): one uncompressed ``<out>/<design>.npz`` per
design, read with ``np.load(path)`` (no pickle):

==========  ===================  ==================================================
array       shape / dtype        content
==========  ===================  ==================================================
states      [N, T+1, S] float32  flat module states (design.modules order, catalog
                                 layout; ``meta.modules[i].slice`` splits them)
actions     [N, T, A] float32    actions u in [-1, 1], ``meta.joint_names`` order
torques     [N, T, A] float32    applied joint torques [Nm] after each step
valid       [N, T] bool          step t ended upright; False from the step a
                                 rollout flipped on (its later states repeat the
                                 flipped state, torques are zero)
meta        0-d str              JSON: format, version, design (name), design_tree,
                                 modules (uid, type, slice, fields), joint_names,
                                 vmax, effort, dt, seed, T, start_noise, catalog, sim
==========  ===================  ==================================================

``load_rollouts(path)`` returns a :class:`Rollouts` with the arrays, the
Design and helpers to split flat states into module states.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from modules_hw.catalog import DEFAULT_CATALOG
from modules_hw.design import Design
from sim_backend.env import ModularEnv, SimConfig, SimError, state_slices
from sim_backend.gaits import GAIT_GAIN, gait_actions, has_legs, is_leg, random_gait_params

log = logging.getLogger(__name__)

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "RolloutFormatError",
    "Rollouts",
    "smooth_random_actions",
    "periodic_random_actions",
    "ACTION_FAMILIES",
    "rollout",
    "collect",
    "load_rollouts",
    "design_file",
]

FORMAT = "robotd-rollouts"
FORMAT_VERSION = 1
CHUNK = 10
"""Most rollouts per worker task (fewer for small designs, so work spreads evenly)."""
ACTION_FAMILIES = ("spline", "periodic", "gait")
"""The random action families :func:`collect` draws from (module docstring)."""
GAIT_SEGMENT = 25
"""Steps between new random gaits in the "gait" family."""
GAIT_NOISE = 0.1
"""Std of the Gaussian noise added to the gait's leg actions."""


class RolloutFormatError(ValueError):
    """A rollout file that is not in the expected format or version."""


def smooth_random_actions(
    rng: np.random.Generator, num_joints: int, T: int = 100, knot_every: int = 10, std: float = 0.75
) -> np.ndarray:
    """[T, num_joints] actions: N(0, std) knots every ``knot_every`` steps, natural cubic spline, clipped."""
    n_knots = -(-T // knot_every) + 1
    knots = rng.normal(0.0, std, size=(n_knots, num_joints))
    t = np.arange(T) / knot_every
    return np.clip(_natural_spline(knots, t), -1.0, 1.0)


def periodic_random_actions(
    rng: np.random.Generator, num_joints: int, T: int = 100, dt: float = 1.0 / 12.0,
    frequency: tuple[float, float] = (0.5, 1.5), amplitude: tuple[float, float] = (0.3, 1.0),
) -> np.ndarray:
    """[T, num_joints] actions ``a_j sin(2 pi f t + phi_j)``: one frequency f [Hz] per call, per joint a_j and phi_j."""
    f = rng.uniform(*frequency)
    a = rng.uniform(*amplitude, size=num_joints)
    phase = rng.uniform(0.0, 2.0 * np.pi, size=num_joints)
    t = np.arange(T)[:, None] * dt
    return np.asarray(np.clip(a * np.sin(2.0 * np.pi * f * t + phase), -1.0, 1.0))


def _natural_spline(y: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Natural cubic spline through y[k] at k = 0, 1, ..., evaluated at t (unit knot spacing)."""
    n = len(y) - 1
    m = np.zeros_like(y)
    if n >= 2:
        a = 4.0 * np.eye(n - 1) + np.eye(n - 1, k=1) + np.eye(n - 1, k=-1)
        m[1:-1] = np.linalg.solve(a, 6.0 * (y[2:] - 2.0 * y[1:-1] + y[:-2]))
    i = np.minimum(t.astype(int), n - 1)
    s = (t - i)[:, None]
    r = 1.0 - s
    return np.asarray(r * y[i] + s * y[i + 1] + ((r**3 - r) * m[i] + (s**3 - s) * m[i + 1]) / 6.0)


def _rollout_rng(seed: int, label: str, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(label.encode()), index]))


def rollout(env: ModularEnv, rng: np.random.Generator, T: int = 100, knot_every: int = 10, actions: str = "spline"
            ) -> tuple[np.ndarray, ...]:
    """One random rollout: (states [T+1, S], actions [T, A], torques [T, A], valid [T]).

    ``actions``: the family, "spline" (knots every ``knot_every`` steps) or "periodic".
    """
    env.reset(seed=int(rng.integers(2**31)))
    if actions == "periodic":
        u = periodic_random_actions(rng, env.num_joints, T, env.dt)
    else:
        u = smooth_random_actions(rng, env.num_joints, T, knot_every)
    gaits = None
    if actions == "gait":  # closed loop: the legs' actions are computed from the state at each step
        legs = np.concatenate([np.full(len(env.design.catalog[m.type].joints), is_leg(env.design, m))
                               for m in env.design.modules])
        gaits = [random_gait_params(rng) for _ in range(-(-T // GAIT_SEGMENT))]
    states = np.empty((T + 1, env.state_dim))
    torques = np.zeros((T, env.num_joints))
    valid = np.zeros(T, dtype=bool)
    states[0] = env.flat_state()
    for t in range(T):
        if gaits is not None:
            gait = gait_actions(env.design, np.asarray(env.flat_state()), env.vmax, (t + 1) * env.dt,
                                gaits[t // GAIT_SEGMENT])
            u[t, legs] = np.clip(gait[legs] + rng.normal(0.0, GAIT_NOISE, int(legs.sum())), -1.0, 1.0)
        result = env.step(u[t])
        states[t + 1] = env.flat_state()
        torques[t] = result.info["torque"]
        if result.terminated:
            states[t + 2 :] = states[t + 1]
            break
        valid[t] = True
    return states, u, torques, valid


# -- worker processes ---------------------------------------------------------------

_ENVS: dict[tuple[str, bool, SimConfig], ModularEnv] = {}
_MAX_ENVS = 4
"""Envs a worker keeps (tasks come design by design, so older ones are rarely needed again)."""


@dataclass(frozen=True)
class _Task:
    design_json: str
    label: str
    start: int
    stop: int
    seed: int
    T: int
    start_noise: bool
    knot_every: tuple[int, ...] = (10,)
    actions: str = "spline"
    sim: SimConfig = SimConfig()


def _run_task(task: _Task) -> tuple[_Task, tuple[np.ndarray, ...]]:
    key = (task.design_json, task.start_noise, task.sim)
    env = _ENVS.get(key)
    if env is None:
        if len(_ENVS) >= _MAX_ENVS:
            _ENVS.pop(next(iter(_ENVS))).close()
        env = _ENVS[key] = ModularEnv(Design.from_json(task.design_json), start_noise=task.start_noise,
                                      config=task.sim)
    knots = task.knot_every
    parts = [rollout(env, _rollout_rng(task.seed, task.label, i), task.T, knots[i % len(knots)], task.actions)
             for i in range(task.start, task.stop)]
    arrays = tuple(np.stack([p[k] for p in parts]) for k in range(4))
    return task, tuple(a if a.dtype == bool else a.astype(np.float32) for a in arrays)


def design_file(out_dir: Path, design: Design) -> Path:
    """Where a design's rollouts are stored."""
    stem = design.name if design.is_standard else f"design-{zlib.crc32(design.to_json().encode()):08x}"
    return Path(out_dir) / f"{stem}.npz"


def _as_design(d: str | Design) -> Design:
    design = d if isinstance(d, Design) else Design.parse(d)
    if design.catalog != DEFAULT_CATALOG:
        raise ValueError(f"collect runs designs of the default catalog only (workers rebuild them from JSON): {design}")
    return design


def collect(
    designs: Sequence[str | Design],
    rollouts_per_joint: int,
    out_dir: str | Path,
    workers: int | None = None,
    seed: int = 0,
    T: int = 100,
    show_progress: bool = True,
    start_noise: bool = True,
    knot_every: int | Sequence[int] = 10,
    actions: str = "spline",
    sim: SimConfig | None = None,
) -> list[Path]:
    """Collect ``rollouts_per_joint x num_joints`` random rollouts per design; return the files written.

    ``knot_every``: spline knot spacing in control steps, or several cycled over
    the rollout index (module docstring). ``actions``: the action family, one of
    :data:`ACTION_FAMILIES` (``knot_every`` applies to "spline" only). ``sim``: the
    simulated world (default ``SimConfig()``, rigid contacts), recorded in each file.

    A design whose file in ``out_dir`` was collected with the same settings
    (the meta: seed, T, start noise, knot spacing, catalog, simulator) keeps
    its rollouts: only the missing indices are run and appended, so raising
    ``rollouts_per_joint`` extends the data, and the result equals one
    collection of the larger count (each rollout's seed depends on its index
    only). A file with other settings is collected afresh (logged).

    ``workers``: processes (default all cores; 1 runs in this process). Workers are
    spawned (not forked, so a caller holding threads, e.g. torch's, is safe); a
    script that calls this with more than one worker needs the usual
    ``if __name__ == "__main__":`` guard.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ds = [_as_design(d) for d in designs]
    knots = (knot_every,) if isinstance(knot_every, int) else tuple(knot_every)
    if not knots or min(knots) < 1:
        raise ValueError(f"knot_every must be positive control-step counts, got {knot_every!r}")
    if actions not in ACTION_FAMILIES:
        raise ValueError(f"unknown action family {actions!r}; choose one of {', '.join(ACTION_FAMILIES)}")
    if actions == "gait" and (legless := [d.label() for d in ds if not has_legs(d)]):
        raise ValueError(f"the gait action family needs legs; {', '.join(legless)} has none")
    nproc = workers or os.cpu_count() or 1
    world = sim or SimConfig()
    pending = {d.to_json(): _Pending(d, rollouts_per_joint * d.num_joints,
                                     _existing(design_file(out, d), _meta(d, seed, T, start_noise, knots, actions, world)))
               for d in ds}
    tasks = [
        _Task(d.to_json(), d.label(), s, min(s + chunk, p.n), seed, T, start_noise, knots, actions, world)
        for d in ds
        for p in [pending[d.to_json()]]
        for chunk in [max(1, min(CHUNK, (p.n - p.filled) // (4 * nproc)))]
        for s in range(p.filled, p.n, chunk)
    ]
    written = [design_file(out, p.design) for p in pending.values() if p.complete]
    pending = {key: p for key, p in pending.items() if not p.complete}
    with tqdm(total=sum(t.stop - t.start for t in tasks), unit="rollout", disable=not show_progress) as bar:
        for task, arrays in _results(tasks, nproc):
            done = pending[task.design_json].add(task.start, arrays)
            bar.update(task.stop - task.start)
            if done:
                p = pending.pop(task.design_json)
                meta = _meta(p.design, seed, T, start_noise, knots, actions, world)
                written.append(p.save(design_file(out, p.design), meta))
                bar.set_postfix_str(p.design.label()[:20])
    return written


def _results(tasks: list[_Task], workers: int) -> Iterator[tuple[_Task, tuple[np.ndarray, ...]]]:
    if not tasks:  # everything already on disk: no worker to start
        return
    if workers <= 1:
        try:
            yield from map(_run_task, tasks)
        finally:
            _close_envs()
        return
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(min(workers, len(tasks)) or 1) as pool:
        yield from pool.imap_unordered(_run_task, tasks)


def _close_envs() -> None:
    for env in _ENVS.values():
        env.close()
    _ENVS.clear()


def _existing(path: Path, meta: dict[str, Any]) -> tuple[np.ndarray, ...] | None:
    """The arrays (states, actions, torques, valid) of ``path`` if it was collected with ``meta``'s settings."""
    if not path.exists():
        return None
    try:
        old = load_rollouts(path)
    except (RolloutFormatError, OSError, ValueError, KeyError) as exc:
        log.warning("%s: cannot be read (%s); collecting it afresh", path, exc)
        return None
    meta = json.loads(json.dumps(meta))  # as stored: tuples become lists
    try:  # settings added to SimConfig since the file was written take their defaults, as they did then
        stored = old.meta.get("sim")
        old.meta["sim"] = asdict(SimConfig.from_dict(stored)) if isinstance(stored, dict) else stored
    except (SimError, TypeError) as exc:
        log.warning("%s: unreadable simulator settings (%s); collecting it afresh", path, exc)
        return None
    differs = sorted(k for k in meta if old.meta.get(k) != meta[k])
    if differs:
        log.warning("%s: collected with other settings (%s); collecting it afresh", path, ", ".join(differs))
        return None
    return old.states, old.actions, old.torques, old.valid


class _Pending:
    """A design's rollouts as they come back from the workers (after ``prefix``, those already on disk)."""

    def __init__(self, design: Design, n: int, prefix: tuple[np.ndarray, ...] | None = None) -> None:
        self.design, self.n = design, n
        self.prefix = prefix
        self.filled = len(prefix[0]) if prefix is not None else 0
        self.complete = self.filled >= n
        self.arrays: list[np.ndarray] = []

    def add(self, start: int, arrays: tuple[np.ndarray, ...]) -> bool:
        if not self.arrays:  # allocated on first use: only designs in flight hold memory
            self.arrays = [np.zeros((self.n, *a.shape[1:]), a.dtype) for a in arrays]
            for dst, src in zip(self.arrays, self.prefix or (), strict=False):
                dst[: len(src)] = src
            self.prefix = None
        for dst, src in zip(self.arrays, arrays, strict=True):
            dst[start : start + len(src)] = src
        self.filled += len(arrays[0])
        return self.filled >= self.n

    def save(self, path: Path, meta: dict[str, Any]) -> Path:
        tmp = path.with_suffix(".npz.tmp")
        states, actions, torques, valid = self.arrays
        with open(tmp, "wb") as fh:
            np.savez(fh, states=states, actions=actions, torques=torques, valid=valid, meta=np.array(json.dumps(meta)))
        os.replace(tmp, path)
        return path


def _meta(design: Design, seed: int, T: int, start_noise: bool, knots: tuple[int, ...] = (10,),
          actions: str = "spline", sim: SimConfig | None = None) -> dict[str, Any]:
    """A file's meta; "actions" is recorded only for a family other than the paper's splines (older files
    have none and stay valid), and the gait family's settings with it."""
    slices, cfg = state_slices(design), sim or SimConfig()
    joints = [j for m in design.modules for j in design.catalog[m.type].joints]
    return {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "design": design.label(),
        "design_tree": design.to_tree(),
        "modules": [
            {"uid": m.uid, "type": m.type, "slice": [s.start, s.stop], "fields": list(design.catalog[m.type].state_fields)}
            for m, s in zip(design.modules, slices, strict=True)
        ],
        "joint_names": design.joint_names(),
        "vmax": [j.vmax for j in joints],
        "effort": [j.effort for j in joints],
        "dt": cfg.physics_dt * cfg.substeps,
        "seed": seed,
        "T": T,
        "start_noise": start_noise,
        "knot_every": list(knots),
        "catalog": design.catalog.to_json(),
        "sim": asdict(cfg),
        **({"actions": actions} if actions != "spline" else {}),
        **({"gait": {"segment": GAIT_SEGMENT, "noise": GAIT_NOISE, "gain": GAIT_GAIN}} if actions == "gait" else {}),
    }


# -- reading ------------------------------------------------------------------------


@dataclass(frozen=True)
class Rollouts:
    """A design's random rollouts as loaded from disk (see the module docstring)."""

    states: np.ndarray
    """[N, T+1, S] flat module states."""
    actions: np.ndarray
    """[N, T, A] actions in [-1, 1]."""
    torques: np.ndarray
    """[N, T, A] applied joint torques [Nm]."""
    valid: np.ndarray
    """[N, T] step t ended upright."""
    design: Design
    """The design the data come from."""
    meta: dict[str, Any]
    """The decoded ``meta`` JSON."""

    @property
    def slices(self) -> list[slice]:
        """Per-module slices of the flat state, design.modules order."""
        return [slice(*m["slice"]) for m in self.meta["modules"]]

    @property
    def dt(self) -> float:
        return float(self.meta["dt"])

    def __len__(self) -> int:
        return int(self.states.shape[0])

    def module_states(self, flat: np.ndarray | None = None) -> list[np.ndarray]:
        """Split flat states (default: all of ``states``) into per-module arrays along the last axis."""
        arr = self.states if flat is None else flat
        return [arr[..., s] for s in self.slices]


def load_rollouts(path: str | Path) -> Rollouts:
    """Load one design's rollouts (``np.load``, no pickle); checks the format and version."""
    with np.load(Path(path), allow_pickle=False) as data:
        if "meta" not in data.files:
            raise RolloutFormatError(f"{path}: no 'meta' entry; not a rollout file written by robotd collect")
        meta = json.loads(str(data["meta"]))
        if meta.get("format") != FORMAT or meta.get("version") != FORMAT_VERSION:
            raise RolloutFormatError(
                f"{path}: format {meta.get('format')!r} version {meta.get('version')!r}; this code reads "
                f"{FORMAT!r} version {FORMAT_VERSION}: collect the data again with robotd collect"
            )
        arrays = {k: data[k] for k in ("states", "actions", "torques", "valid")}
    return Rollouts(design=Design.from_json(meta["design_tree"]), meta=meta, **arrays)
