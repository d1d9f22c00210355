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

With ``--mpc`` it also scores the model as a teacher: MPC (box-DDP on the
model, executed in PyBullet, the settings of the MBRL configs) on the six
test goals from rest, with the velocity-matching metric per goal and their
mean (:func:`mpc_score`).

    python -m policy.model_probe --model runs/cpu/iter1/model --design wnwwnw
    python -m policy.model_probe --model runs/cpu/iter1/model --design wnwwnw --design llllll --mpc
    python -m policy.model_probe --model runs/cpu/iter1/model --design wnwwnw --mpc --mpc-execute 5 --mpc-iters 12,9
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass

import numpy as np
import torch

from modules_hw.design import Design

__all__ = ["ActionResponse", "action_response", "response_figures", "mpc_score", "main"]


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
                    seed: int = 1) -> ActionResponse:
    """Run the probe (module docstring) for one design; the simulator is built here."""
    from policy.linearize import ModelDynamics
    from sim_backend.env import ModularEnv

    f = ModelDynamics(model, design)  # type: ignore[arg-type]
    rng = np.random.default_rng(seed)
    sim_d, mod_d = np.zeros((samples, 3)), np.zeros((samples, 3))
    with ModularEnv(design) as env:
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
            sim_d[k] = [xs[0] - x0[0], xs[1] - x0[1], _wrap(xs[5] - x0[5])]
            mod_d[k] = [xe[0] - x0[0], xe[1] - x0[1], _wrap(xe[5] - x0[5])]
    r2, gain, rms = response_figures(sim_d, mod_d)
    tup = lambda a: tuple(float(v) for v in a)  # noqa: E731
    return ActionResponse(design.label(), tup(r2), tup(gain), tup(rms), samples, steps)  # type: ignore[arg-type]


def mpc_score(model: torch.nn.Module, design: Design, iters: tuple[int, int] = (10, 6), replans: int = 4,
              seed: int = 0, execute: int = 10) -> tuple[float, list[float]]:
    """The model as a teacher: velocity-matching metric of MPC on the six test goals (mean, per goal).

    Each run is ``replans`` solves of horizon 20 (DDP iterations ``iters``: first solve, later
    ones), executing ``execute`` steps of each.
    """
    from policy.evaluate import velocity_matching
    from policy.goals import DEFAULT_LIMITS, test_goal_velocities
    from policy.mbrl_config import TrajOptConfig
    from policy.mpc import ddp_planner, run_mpc

    goals = test_goal_velocities(DEFAULT_LIMITS)
    tcfg = TrajOptConfig(horizon=20, execute=execute, replans=replans, iters_first=iters[0], iters_after=iters[1])
    res = run_mpc(design, goals, ddp_planner(model, design, 20, DEFAULT_LIMITS.dt), tcfg,  # type: ignore[arg-type]
                  seed=seed)
    scores = [float(velocity_matching(res.data.states[b, :, :12], res.data.goals[b], res.data.dt))
              for b in range(len(goals))]
    return float(np.mean(scores)), scores


def main(argv: list[str] | None = None) -> int:
    from policy.checkpoint import load_checkpoint

    p = argparse.ArgumentParser(prog="python -m policy.model_probe", description=__doc__.split("\n")[0])
    p.add_argument("--model", required=True, help="dynamics-model checkpoint directory")
    p.add_argument("--design", action="append", required=True, help="6-letter design name (repeatable)")
    p.add_argument("--samples", type=int, default=24)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--mpc", action="store_true", help="also score MPC on the model on the six test goals")
    p.add_argument("--mpc-execute", type=int, default=10, choices=(1, 2, 4, 5, 10, 20),
                   help="with --mpc: steps executed per solve (a run is always 40 steps; default 10, the paper's)")
    p.add_argument("--mpc-iters", default="10,6",
                   help="with --mpc: DDP iterations of the first and later solves (default 10,6; the paper: 12,9)")
    p.add_argument("--json", action="store_true", help="print JSON lines instead of a table")
    args = p.parse_args(argv)
    try:
        first, later = (int(v) for v in args.mpc_iters.split(","))
    except ValueError:  # not two integers
        first = later = 0
    if min(first, later) < 1:
        p.error(f"--mpc-iters {args.mpc_iters!r}: give two positive counts, e.g. 12,9")
    torch.set_num_threads(1)
    model, _ = load_checkpoint(args.model, kind="model")
    model.requires_grad_(False)
    if not args.json:
        print(f"{'design':8s} {'R2 x':>7s} {'R2 y':>7s} {'R2 yaw':>7s} {'gain x':>7s} {'gain y':>7s} {'gain yaw':>8s}"
              + ("  MPC (+x +y +yaw -x -y -yaw)" if args.mpc else ""))
    for name in args.design:
        design = Design.from_name(name)
        res = action_response(model, design, args.samples, args.steps)
        row: dict[str, object] = asdict(res)
        mpc = ""
        if args.mpc:
            mean, per_goal = mpc_score(model, design, (first, later), 40 // args.mpc_execute,
                                       execute=args.mpc_execute)
            row["mpc_metric"], row["mpc_per_goal"] = mean, per_goal
            mpc = f"  {mean:6.3f} (" + " ".join(f"{v:.2f}" for v in per_goal) + ")"
        if args.json:
            print(json.dumps(row), flush=True)
        else:
            print(f"{name:8s} " + " ".join(f"{v:7.3f}" for v in res.r2) + " "
                  + " ".join(f"{v:7.3f}" for v in res.gain) + mpc, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
