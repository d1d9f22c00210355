"""Does the learned model know what an action does? Constant actions from rest, model vs PyBullet.

A model can reach a low multi-step validation error on smooth random data
and still be useless for planning: under smooth actions the action of a
step is almost a function of the joint and body velocities already in the
state, so "velocities persist" explains most of every delta and the model
may learn no response to the action itself. Planning starts from rest,
where that response is everything.

The probe: from ``samples`` rest poses (the env's reset), hold one random
constant action (uniform in [-1, 1] per joint) for ``steps`` control steps,
in PyBullet and recursively on the model's mean. Per body displacement
(x, y, yaw over the steps), it reports

- ``r2``: ``1 - mean((sim - model)^2) / mean(sim^2)`` (1: exact; 0: no
  better than predicting no motion; negative: worse);
- ``gain``: the least-squares factor ``model ~ gain x sim`` (1: the right
  size; 0: no response; below 1: under-predicted).

With ``--data DIR`` it also replays recorded rollouts (``DIR/<design>.npz``,
e.g. a run's ``data/random``): from a true state, the recorded actions are
fed to the model for H steps, and the model's body displacement is compared
with the recorded one, per horizon (:func:`rollout_response`). Beside it
stands the same figure for "velocity persists" (the true velocity at the
start, held): a model that only extrapolates velocities scores about that
at one step and falls behind it over longer horizons, where the response
to the actions has to carry the prediction.

With ``--data DIR --by-goal`` the rollouts are MPC runs (a run's
``iterN/trajopt``): the replay is reported per goal axis, for the runs whose
goal is mostly along x, along y or a turn (:func:`replay_by_goal_axis`),
each window start 10 steps apart. It answers whether the model is worse
along the runs the teacher does badly than along the others.

With ``--gait`` (designs with legs) it drives a scripted alternating gait
in PyBullet, forward and backward along x (:func:`gait_response`): each
leg's first joint swings along the body, its second lifts the foot during
the swing, legs that follow each other around the body half a cycle apart
(an alternating tripod on a hexapod, a trot on four legs), joint angles held on their targets by a proportional velocity
command (``sim_backend.gaits``). The recorded actions are then fed to the model from the same
start. It answers whether the model knows walking: a hexapod walks about
0.3 m/s this way.

With ``--mpc`` it also scores the model as a teacher: MPC (box-DDP on the
model, executed in PyBullet, the settings of the MBRL configs) on the six
test goals from rest, with the velocity-matching metric per goal and their
mean (:func:`mpc_score`).

    python -m policy.model_probe --model runs/cpu/iter1/model --design wnwwnw
    python -m policy.model_probe --model runs/cpu/iter1/model --design wnwwnw --design llllll --mpc
    python -m policy.model_probe --model runs/cpu/iter1/model --design wnwwnw --mpc --mpc-execute 5 --mpc-iters 12,9
    python -m policy.model_probe --model runs/cpu/iter1/model --design llllll --data runs/cpu/data/random
    python -m policy.model_probe --model runs/cpu/iter1/model --design llllll --gait
    python -m policy.model_probe --model runs/cpu/iter3/model --design wnwwnw --data runs/cpu/iter3/trajopt --by-goal
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from modules_hw.catalog import BASE_STATE_FIELDS
from modules_hw.design import Design
from sim_backend import gaits

if TYPE_CHECKING:
    from policy.data import Rollouts
    from policy.goals import GoalLimits
    from policy.trajdata import TrajData
    from sim_backend.env import SimConfig

__all__ = ["ActionResponse", "action_response", "response_figures", "HorizonResponse", "rollout_response",
           "GOAL_AXES", "goal_axis", "replay_by_goal_axis", "GaitResponse", "gait_actions", "gait_response",
           "mpc_score", "mpc_windows", "main"]


@dataclass(frozen=True)
class ActionResponse:
    """Model vs simulator body displacements under constant actions from rest."""

    design: str
    r2: tuple[float, float, float]
    """Per x, y, yaw (module docstring)."""
    gain: tuple[float, float, float]
    """Per x, y, yaw (module docstring)."""
    sim_rms: tuple[float, float, float]
    """RMS of the simulator's displacements [m, m, rad] (the scale of what is to be predicted)."""
    samples: int
    steps: int


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.asarray((a + np.pi) % (2 * np.pi) - np.pi)


def response_figures(sim: np.ndarray, model: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(r2, gain, sim_rms)`` per column of ``[N, 3]`` simulator and model displacements."""
    sim, model = np.asarray(sim, float), np.asarray(model, float)
    power = (sim**2).sum(0)
    safe = np.where(power > 0, power, 1.0)
    r2 = np.where(power > 0, 1.0 - ((sim - model) ** 2).sum(0) / safe, np.nan)
    gain = np.where(power > 0, (sim * model).sum(0) / safe, np.nan)
    return r2, gain, np.sqrt(power / len(sim))


def action_response(model: torch.nn.Module, design: Design, samples: int = 24, steps: int = 10,
                    seed: int = 1, sim: SimConfig | None = None) -> ActionResponse:
    """Run the probe (module docstring) for one design; the simulator (world ``sim``) is built here."""
    from policy.linearize import ModelDynamics
    from sim_backend.env import ModularEnv

    f = ModelDynamics(model, design)  # type: ignore[arg-type]
    rng = np.random.default_rng(seed)
    sim_d, mod_d = np.zeros((samples, 3)), np.zeros((samples, 3))
    with ModularEnv(design, config=sim) as env:
        for k in range(samples):
            env.reset(seed=seed * 10_000 + k)
            u = rng.uniform(-1.0, 1.0, design.num_joints)
            x0 = np.asarray(env.flat_state(), float)
            xm = torch.as_tensor(x0, dtype=torch.float32)[None]
            ut = torch.as_tensor(u, dtype=torch.float32)[None]
            with torch.no_grad():
                for _ in range(steps):
                    env.step(u)
                    xm = f(xm, ut)
            xs, xe = np.asarray(env.flat_state(), float), xm[0].double().numpy()
            sim_d[k] = _body_displacement(x0[None], xs[None])[0]
            mod_d[k] = _body_displacement(x0[None], xe[None])[0]
    r2, gain, rms = response_figures(sim_d, mod_d)
    tup = lambda a: tuple(float(v) for v in a)  # noqa: E731
    return ActionResponse(design.label(), tup(r2), tup(gain), tup(rms), samples, steps)  # type: ignore[arg-type]


_POSE = [BASE_STATE_FIELDS.index(f) for f in ("x", "y", "yaw")]
_HELD = [BASE_STATE_FIELDS.index(f) for f in ("vx", "vy", "wz")]
"""The body's world velocity and yaw rate: held, they give the displacement of "velocity persists"."""


def _body_displacement(s0: np.ndarray, s1: np.ndarray) -> np.ndarray:
    """[N, 3] body x, y and yaw (wrapped) changes between flat states (the body's state comes first)."""
    d = s1[:, _POSE] - s0[:, _POSE]
    d[:, 2] = _wrap(d[:, 2])
    return d


@dataclass(frozen=True)
class HorizonResponse:
    """Model vs recorded body displacements over ``horizon`` steps of recorded actions."""

    horizon: int
    r2: tuple[float, float, float]
    """Per x, y, yaw, as in :class:`ActionResponse`."""
    gain: tuple[float, float, float]
    persistence_r2: tuple[float, float, float]
    """The same for holding the start's true velocity (world frame) for the whole horizon."""
    persistence_gain: tuple[float, float, float]
    sim_rms: tuple[float, float, float]
    windows: int


def rollout_response(model: torch.nn.Module, data: Rollouts, horizons: tuple[int, ...] = (1, 9, 40),
                     starts: tuple[int, ...] = (10, 50), episodes: int = 60) -> list[HorizonResponse]:
    """Replay recorded actions on the model from true states (module docstring), per horizon.

    Windows start at each of ``starts`` in the first ``episodes`` rollouts
    that stay valid (upright) to the window's end.
    """
    from policy.linearize import ModelDynamics

    f = ModelDynamics(model, data.design)  # type: ignore[arg-type]
    out = []
    for horizon in horizons:
        sim, mod, hold = [], [], []
        for t0 in starts:
            if t0 + horizon > data.actions.shape[1]:
                continue
            ok = np.nonzero(data.valid[:, t0 : t0 + horizon].all(1))[0][:episodes]
            if ok.size == 0:
                continue
            s0 = data.states[ok, t0].astype(np.float64)
            x = torch.as_tensor(data.states[ok, t0], dtype=torch.float32)
            with torch.no_grad():
                for k in range(horizon):
                    x = f(x, torch.as_tensor(data.actions[ok, t0 + k], dtype=torch.float32))
            xe, xs = x.double().numpy(), data.states[ok, t0 + horizon].astype(np.float64)
            sim.append(_body_displacement(s0, xs))
            mod.append(_body_displacement(s0, xe))
            hold.append(s0[:, _HELD] * horizon * data.dt)
        if not sim:
            continue
        s, m, h = np.concatenate(sim), np.concatenate(mod), np.concatenate(hold)
        r2, gain, rms = response_figures(s, m)
        pr2, pgain, _ = response_figures(s, h)
        tup = lambda a: tuple(float(v) for v in a)  # noqa: E731
        out.append(HorizonResponse(horizon, tup(r2), tup(gain), tup(pr2), tup(pgain), tup(rms),  # type: ignore[arg-type]
                                   len(s)))
    return out


GOAL_AXES = ("x", "y", "yaw")
"""What a goal mostly asks for, as :func:`goal_axis` numbers it."""


def goal_axis(goals: np.ndarray, limits: GoalLimits | None = None) -> np.ndarray:
    """Per goal velocity ``[N, 3]`` (vx, vy, yaw rate), the index into :data:`GOAL_AXES` of its largest
    component relative to its limit (the maximum speed for x and y, the maximum yaw rate for yaw)."""
    from policy.goals import DEFAULT_LIMITS

    lim = limits or DEFAULT_LIMITS
    scale = np.array([lim.max_speed, lim.max_speed, lim.max_yaw_rate])
    return np.argmax(np.abs(np.asarray(goals, dtype=float)) / scale, axis=1)


def replay_by_goal_axis(model: torch.nn.Module, data: TrajData, horizons: tuple[int, ...] = (1, 9),
                        every: int = 10) -> dict[str, list[HorizonResponse]]:
    """:func:`rollout_response` on MPC runs, per goal axis (:func:`goal_axis`), with windows starting every
    ``every`` steps of every run; axes without runs are left out."""
    from policy.mbrl_model import as_rollouts

    runs, axis = as_rollouts(data), goal_axis(data.goals)
    starts = tuple(range(0, runs.actions.shape[1], every))
    return {name: rollout_response(model, runs.select(np.nonzero(axis == k)[0]), horizons, starts, len(axis))
            for k, name in enumerate(GOAL_AXES) if np.any(axis == k)}


@dataclass(frozen=True)
class GaitResponse:
    """Body displacement [x, y, yaw] under the scripted gait, forward and backward, in PyBullet and on the model."""

    design: str
    steps: int
    sim: tuple[tuple[float, float, float], ...]
    """Per direction (forward, backward)."""
    model: tuple[tuple[float, float, float], ...]
    gain_x: float
    """Least-squares factor model ~ gain x sim of the x displacements."""


def gait_actions(design: Design, state: np.ndarray, vmax: np.ndarray, t: float, direction: float = 1.0
                 ) -> np.ndarray:
    """The scripted gait's actions at time ``t`` [s] from the flat ``state`` (``sim_backend.gaits``).

    ``direction`` +1 walks toward the body's +x, -1 toward -x.
    """
    return gaits.gait_actions(design, state, vmax, t, gaits.GaitParams(speed=direction))


def gait_response(model: torch.nn.Module, design: Design, steps: int = 40, world: SimConfig | None = None
                  ) -> GaitResponse:
    """Run the scripted gait both ways from rest in PyBullet (world ``world``), then its actions on the model."""
    from policy.linearize import ModelDynamics
    from sim_backend.env import ModularEnv

    if not gaits.has_legs(design):
        raise ValueError(f"{design.label()} has no legs: the scripted gait needs at least one")
    f = ModelDynamics(model, design)  # type: ignore[arg-type]
    sim: list[tuple[float, float, float]] = []
    mod: list[tuple[float, float, float]] = []
    with ModularEnv(design, config=world) as env:
        for direction in (1.0, -1.0):
            env.reset(seed=0)
            x0 = np.asarray(env.flat_state(), float)
            actions = []
            for k in range(steps):
                actions.append(gait_actions(design, np.asarray(env.flat_state(), float), env.vmax, (k + 1) * env.dt,
                                            direction))
                env.step(actions[-1])
            xm = torch.as_tensor(x0, dtype=torch.float32)[None]
            with torch.no_grad():
                for u in actions:
                    xm = f(xm, torch.as_tensor(u, dtype=torch.float32)[None])
            s1 = np.asarray(env.flat_state(), float)[None]
            for out, s_end in ((sim, s1), (mod, xm.double().numpy())):
                dx, dy, dyaw = (float(v) for v in _body_displacement(x0[None], s_end)[0])
                out.append((dx, dy, dyaw))
    sx, mx = np.array([s[0] for s in sim]), np.array([m[0] for m in mod])
    return GaitResponse(design.label(), steps, tuple(sim), tuple(mod), float((sx * mx).sum() / (sx**2).sum()))


def mpc_score(model: torch.nn.Module, design: Design, iters: tuple[int, int] = (10, 6), replans: int = 4,
              seed: int = 0, execute: int = 10, sim: SimConfig | None = None) -> tuple[float, list[float]]:
    """The model as a teacher: velocity-matching metric of MPC on the six test goals (mean, per goal).

    Each run is ``replans`` solves of horizon 20 (DDP iterations ``iters``: first solve, later
    ones), executing ``execute`` steps of each.
    """
    windows = mpc_windows(model, design, iters, replans, seed, execute, sim)
    return float(windows.mean()), [float(v) for v in windows.mean(axis=1)]


def mpc_windows(model: torch.nn.Module, design: Design, iters: tuple[int, int] = (10, 6), replans: int = 4,
                seed: int = 0, execute: int = 10, sim: SimConfig | None = None) -> np.ndarray:
    """V of MPC on the six test goals per goal and 10-step window ``[6, W]`` (:func:`mpc_score`'s runs)."""
    from policy.evaluate import window_matching
    from policy.goals import DEFAULT_LIMITS, test_goal_velocities
    from policy.mbrl_config import TrajOptConfig
    from policy.mpc import ddp_planner, run_mpc

    goals = test_goal_velocities(DEFAULT_LIMITS)
    tcfg = TrajOptConfig(horizon=20, execute=execute, replans=replans, iters_first=iters[0], iters_after=iters[1])
    res = run_mpc(design, goals, ddp_planner(model, design, 20, DEFAULT_LIMITS.dt), tcfg,  # type: ignore[arg-type]
                  seed=seed, sim=sim)
    return np.array([window_matching(res.data.states[b, :, :12], res.data.goals[b], res.data.dt)
                     for b in range(len(goals))])


def main(argv: list[str] | None = None) -> int:
    from policy.checkpoint import load_checkpoint
    from policy.mbrl_config import sim_of_manifest

    p = argparse.ArgumentParser(prog="python -m policy.model_probe", description=__doc__.split("\n")[0])
    p.add_argument("--model", required=True, help="dynamics-model checkpoint directory")
    p.add_argument("--design", action="append", required=True, help="6-letter design name (repeatable)")
    p.add_argument("--samples", type=int, default=24)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--data", help="replay the recorded rollouts DIR/<design>.npz on the model (module docstring)")
    p.add_argument("--horizons", default="1,9,40", help="with --data: replay lengths in steps (default 1,9,40)")
    p.add_argument("--by-goal", action="store_true",
                   help="with --data: DIR holds MPC runs (RUN/iterN/trajopt); replay them per goal axis")
    p.add_argument("--gait", action="store_true", help="drive the scripted gait in PyBullet and on the model")
    p.add_argument("--mpc", action="store_true", help="also score MPC on the model on the six test goals")
    p.add_argument("--mpc-execute", type=int, default=10, choices=(1, 2, 4, 5, 10, 20),
                   help="with --mpc: steps executed per solve (a run is always 40 steps; default 10, the paper's)")
    p.add_argument("--mpc-iters", default="10,6",
                   help="with --mpc: DDP iterations of the first and later solves (default 10,6; the paper: 12,9)")
    p.add_argument("--contact-stiffness", type=float, default=None, metavar="N_PER_M",
                   help="simulate soft ground contacts of this stiffness (0: rigid) instead of the world the "
                        "model was trained in (its manifest's sim)")
    p.add_argument("--json", action="store_true", help="print JSON lines instead of a table")
    args = p.parse_args(argv)
    if args.contact_stiffness is not None and args.contact_stiffness < 0:
        p.error(f"--contact-stiffness {args.contact_stiffness!r}: give a stiffness >= 0 [N/m] (0: rigid)")
    try:
        first, later = (int(v) for v in args.mpc_iters.split(","))
    except ValueError:  # not two integers
        first = later = 0
    if min(first, later) < 1:
        p.error(f"--mpc-iters {args.mpc_iters!r}: give two positive counts, e.g. 12,9")
    try:
        horizons = tuple(int(v) for v in args.horizons.split(","))
    except ValueError:
        horizons = ()
    if args.by_goal and not args.data:
        p.error("--by-goal replays MPC runs: give them with --data DIR (e.g. runs/cpu/iter3/trajopt)")
    if not horizons or min(horizons) < 1:
        p.error(f"--horizons {args.horizons!r}: give positive step counts, e.g. 1,9,40")
    torch.set_num_threads(1)
    model, manifest = load_checkpoint(args.model, kind="model")
    model.requires_grad_(False)
    world = sim_of_manifest(manifest).with_contacts(args.contact_stiffness)
    print(f"simulating {world.describe()}", file=sys.stderr)
    if not args.json:
        print(f"{'design':8s} {'R2 x':>7s} {'R2 y':>7s} {'R2 yaw':>7s} {'gain x':>7s} {'gain y':>7s} {'gain yaw':>8s}"
              + ("  MPC (+x +y +yaw -x -y -yaw; by 10-step window)" if args.mpc else ""))
    for name in args.design:
        design = Design.from_name(name)
        res = action_response(model, design, args.samples, args.steps, sim=world)
        row: dict[str, object] = asdict(res)
        by_goal: dict[str, list[HorizonResponse]] = {}
        replay: list[HorizonResponse] = []
        if args.data and args.by_goal:
            from policy.trajdata import load_trajdata

            by_goal = replay_by_goal_axis(model, load_trajdata(Path(args.data) / f"{name}.npz"), horizons)
            row["replay_by_goal"] = {axis: [asdict(r) for r in rs] for axis, rs in by_goal.items()}
        elif args.data:
            from policy.data import load_rollouts

            replay = rollout_response(model, load_rollouts(Path(args.data), [name])[name], horizons)
            row["replay"] = [asdict(r) for r in replay]
        gait = None
        if args.gait and gaits.has_legs(design):
            gait = gait_response(model, design, world=world)
        if args.gait:
            row["gait"] = None if gait is None else asdict(gait)
        mpc = ""
        if args.mpc:
            windows = mpc_windows(model, design, (first, later), 40 // args.mpc_execute,
                                  execute=args.mpc_execute, sim=world)
            mean, per_goal, per_window = float(windows.mean()), windows.mean(axis=1), windows.mean(axis=0)
            row["mpc_metric"], row["mpc_per_goal"] = mean, [float(v) for v in per_goal]
            row["mpc_per_window"] = [float(v) for v in per_window]
            mpc = (f"  {mean:6.3f} (" + " ".join(f"{v:.2f}" for v in per_goal) + "; by window "
                   + " ".join(f"{v:.2f}" for v in per_window) + ")")
        if args.json:
            print(json.dumps(row), flush=True)
        else:
            print(f"{name:8s} " + " ".join(f"{v:7.3f}" for v in res.r2) + " "
                  + " ".join(f"{v:7.3f}" for v in res.gain) + mpc, flush=True)
            if args.gait and gait is None:
                print("  gait: none (no legs)", flush=True)
            elif gait is not None:
                print(f"  gait, {gait.steps} steps forward / backward: x {gait.sim[0][0]:+.3f} / {gait.sim[1][0]:+.3f} m "
                      f"in PyBullet, {gait.model[0][0]:+.3f} / {gait.model[1][0]:+.3f} m on the model "
                      f"(gain {gait.gain_x:.2f})", flush=True)
            labelled = [("", r) for r in replay] + [(f"{a}-goal runs, ", r) for a, rs in by_goal.items() for r in rs]
            for label, r in labelled:
                print(f"  replay {label}H={r.horizon:<3d} ({r.windows} windows): gain x/y/yaw "
                      + " / ".join(f"{v:.2f}" for v in r.gain) + ", R2 " + " / ".join(f"{v:.2f}" for v in r.r2)
                      + "; velocity held: gain " + " / ".join(f"{v:.2f}" for v in r.persistence_gain)
                      + ", R2 " + " / ".join(f"{v:.2f}" for v in r.persistence_r2), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
