"""Batched box-DDP on the learned model against mpc.pytorch, same model, same cost.

One solve: 64 trajectories of llllll, T = 20, 12 iterations, controls in
[-1, 1], the paper's cost (policy.cost.paper_cost), goals from the paper's
training distribution, starts at rest with joint noise. The model is a
``DynamicsModel`` around a randomly initialised ``ModularGNN`` at the
paper's sizes (hidden 350, internal 100, message 50, N_int 2), with its
output scale set so that one step moves each state entry by about
``--delta-scale`` (a random network at unit scale would throw the robot
around by radians per step).

mpc.pytorch gets the same dynamics (an ``nn.Module``), its own autograd
linearisation (``GradMethods.AUTO_DIFF``), the cost as its ``QuadCost``
(exact: the paper's cost is quadratic; yaw stays far from +-pi so no
wrapping is needed) and its own slew-rate penalty with the previous
control. Both final control sequences are scored with the same cost on
the same rollout. Ours refines every trajectory through all the
iterations, as mpc.pytorch does (``--converge-tol 0``), and relinearises
while a step still gains more than 1e-6 of the cost
(``--relinearize-tol``); the planner's looser defaults stop earlier
(``--converge-tol 1e-7 --relinearize-tol 1e-4``: about 20 % faster, final
cost 2e-6 above mpc.pytorch's).

    .venv/bin/pip install --no-deps mpc==0.0.6   # the comparison, optional
    .venv/bin/python bench/trajopt.py [--batch 64] [--iterations 12] [--hidden 350]
"""

from __future__ import annotations

import argparse
import math
import time
import warnings
from dataclasses import replace

import numpy as np
import torch
from torch import Tensor, nn

from modules_hw.catalog import DEFAULT_CATALOG
from modules_hw.design import Design
from policy.cost import CostConfig, PlanConfig, ResidualCost, paper_cost, plan
from policy.data import synthetic_rollouts
from policy.ddp import DDPConfig, rollout
from policy.gnn import GNNConfig, ModularGNN
from policy.goals import sample_goal_velocities, velocity_to_displacement
from policy.layouts import model_in_dims, model_out_dims
from policy.linearize import ModelDynamics, PreviousControl, jacobians
from policy.model import DynamicsModel
from policy.train_model import ModelTrainer, TrainConfig


def make_model(hidden: int, train_steps: int, design: Design, seed: int) -> tuple[DynamicsModel, str]:
    """A GNN model at the paper's sizes, briefly trained on the synthetic system of ``policy.data``."""
    torch.manual_seed(seed)
    cat = DEFAULT_CATALOG
    model = DynamicsModel(cat, ModularGNN(cat, model_in_dims(cat), model_out_dims(cat), GNNConfig(hidden=hidden)))
    data = synthetic_rollouts(design, episodes=200, steps=40, seed=seed)
    train, val = data.split(0.1, seed=seed)
    cfg = TrainConfig(steps=train_steps, batch_per_design=128, seq_start=2, seq_max=2, designs_start=1,
                      val_every=max(train_steps, 1), val_horizon=4, val_windows=100, seed=seed)
    trainer = ModelTrainer(model, {design.label(): train}, {design.label(): val}, cfg)
    trainer.fit_normalisation()
    t0 = time.perf_counter()
    result = trainer.run(train_steps, progress=True) if train_steps > 0 else trainer.validate()
    note = (f"trained {train_steps} steps on the synthetic system in {time.perf_counter() - t0:.0f} s, "
            f"4-step val error {result.get('error', float('nan')):.3f} "
            f"(constant baseline {result.get('baseline', float('nan')):.3f})")
    return model.eval().requires_grad_(False), note


def start_states(design: Design, batch: int, rng: np.random.Generator) -> Tensor:
    parts = []
    for node in design.modules:
        mtype = design.catalog[node.type]
        s = np.zeros((batch, mtype.state_dim))
        if mtype.floating_base:
            s[:, mtype.state_fields.index("z")] = 0.2  # the synthetic system rides at 0.2 m
            s[:, mtype.state_fields.index("yaw")] = rng.uniform(-0.5, 0.5, batch)
        else:
            angled = [j for j in mtype.joints if not j.continuous]
            for i, jt in enumerate(angled):
                s[:, i] = jt.nominal + rng.uniform(-math.pi / 8, math.pi / 8, batch)
        parts.append(s)
    return torch.tensor(np.concatenate(parts, 1), dtype=torch.float32)


def _autograd_loop(f: ModelDynamics, x: Tensor, u: Tensor) -> None:
    """One backward pass per output row, the way mpc.pytorch's AUTO_DIFF linearises (per time step)."""
    xs, us = x.clone().requires_grad_(True), u.clone().requires_grad_(True)
    y = f(xs, us)
    for j in range(y.shape[1]):
        torch.autograd.grad(y[:, j].sum(), [xs, us], retain_graph=True)


def time_linearisation(f: ModelDynamics, x: Tensor, u: Tensor) -> None:
    """Milliseconds per linearisation point of each way to get the Jacobians."""
    print(f"linearisation of {x.shape[0]} points (n = {x.shape[1]}, m = {u.shape[1]}), ms per point:")
    ways = {
        "gnn (block-structured, exact)": lambda: jacobians(f, x, u, "gnn"),
        "rev (vjp, vmap over 48 rows), chunk 8": lambda: jacobians(f, x, u, "rev", 8),
        "rev, all rows at once": lambda: jacobians(f, x, u, "rev", None),
        "loop (a plain backward pass per row, all points)": lambda: jacobians(f, x, u, "loop"),
        "loop, bfloat16 matrix products": lambda: jacobians(f, x, u, "loop", low_precision=True),
        "fwd (jvp, vmap over n+m columns), chunk 8": lambda: jacobians(f, x, u, "fwd", 8),
        "rev, bfloat16 matrix products": lambda: jacobians(f, x, u, "rev", 8, low_precision=True),
        "central finite differences, one batched call": lambda: jacobians(f, x, u, "fd"),
        "autograd loop over rows (mpc.pytorch's way)": lambda: _autograd_loop(f, x, u),
    }
    with torch.no_grad():
        t0 = time.perf_counter()
        f(x, u)
        print(f"  {'one forward pass (for scale)':50s} {1e3 * (time.perf_counter() - t0) / x.shape[0]:8.3f}")
    for name, run in ways.items():
        t0 = time.perf_counter()
        run()
        print(f"  {name:50s} {1e3 * (time.perf_counter() - t0) / x.shape[0]:8.3f}")


class _Dx(nn.Module):
    """The model's mean as an nn.Module for mpc.pytorch."""

    def __init__(self, f: ModelDynamics) -> None:
        super().__init__()
        self.f = f

    def forward(self, x: Tensor, u: Tensor) -> Tensor:
        return self.f(x, u)


def run_mpc_pytorch(f: ModelDynamics, no_slew: ResidualCost, x0: Tensor,
                    prev: Tensor, horizon: int, iterations: int, slew: float) -> tuple[Tensor, float] | None:
    try:
        from mpc import mpc as mpc_lib
    except ImportError:
        print("mpc.pytorch is not installed: .venv/bin/pip install --no-deps mpc==0.0.6 to compare")
        return None
    n, m, batch = f.state_dim, f.action_dim, x0.shape[0]
    c_full, c_lin = no_slew.quad_cost()
    keep = torch.cat([torch.arange(n), torch.arange(n + m, n + 2 * m)])  # [x, u]: drop u_prev
    big_c = c_full[:, :, keep][:, :, :, keep].contiguous()
    small_c = c_lin[:, :, keep].contiguous()
    solver = mpc_lib.MPC(
        n, m, horizon, u_lower=-1.0, u_upper=1.0, lqr_iter=iterations,
        grad_method=mpc_lib.GradMethods.AUTO_DIFF, exit_unconverged=False, detach_unconverged=False,
        backprop=False, verbose=-1, n_batch=batch, slew_rate_penalty=2.0 * slew, prev_ctrl=prev,
        u_init=torch.zeros(horizon, batch, m),
    )
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, u, _ = solver(x0, mpc_lib.QuadCost(big_c, small_c), _Dx(f))
    return u.detach(), time.perf_counter() - t0


def save_plot(path: str, history: Tensor, t_ours: float, mpc: tuple[float, float] | None) -> None:
    """Mean cost per DDP iteration (ours) beside mpc.pytorch's final cost, and both wall times."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.5))
    ax1.plot(history.mean(1).numpy(), marker="o", label="ours (batched box-DDP)")
    if mpc is not None:
        ax1.axhline(mpc[0], color="C1", ls="--", label="mpc.pytorch, final")
    ax1.set(xlabel="DDP iteration", ylabel="mean cost over the batch", title="cost")
    ax1.legend()
    names, times = ["ours"], [t_ours]
    if mpc is not None:
        names.append("mpc.pytorch")
        times.append(mpc[1])
    ax2.bar(names, times, color=["C0", "C1"][: len(names)])
    ax2.set(ylabel="wall time [s]", title="one batched solve")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"plot written to {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--design", default="llllll")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--iterations", type=int, default=12)
    ap.add_argument("--hidden", type=int, default=350, help="model hidden width (paper: 350)")
    ap.add_argument("--train-steps", type=int, default=150, help="brief model training (0: random weights)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a shared 2-core box)")
    ap.add_argument("--chunk", type=int, default=8)
    ap.add_argument("--bf16", action="store_true", help="linearise with bfloat16 matrix products")
    ap.add_argument("--also-bf16", action="store_true", help="also time a solve with bfloat16 Jacobians")
    ap.add_argument("--mode", default="gnn", choices=["gnn", "rev", "loop", "fwd", "fd"],
                    help="how the model is linearised (gnn: block-structured exact Jacobians)")
    ap.add_argument("--skip-mpc", action="store_true")
    ap.add_argument("--linearisation", action="store_true", help="also time the ways to linearise")
    ap.add_argument("--plot", default="", help="write a PNG of cost per iteration and wall times here")
    ap.add_argument("--relinearize-tol", type=float, default=1e-6,
                    help="keep a trajectory's Jacobians once a step gains less than this fraction "
                         f"(default 1e-6; the planner's default is {DDPConfig().relinearize_tol:g})")
    ap.add_argument("--converge-tol", type=float, default=0.0,
                    help="stop refining a trajectory below this relative gain (between it and "
                         "--relinearize-tol: refine on kept Jacobians; default 0: refine through "
                         "every iteration, as mpc.pytorch does)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    design = Design.from_name(args.design)
    model, note = make_model(args.hidden, args.train_steps, design, seed=0)
    print(note)
    f = ModelDynamics(model, design)
    rng = np.random.default_rng(0)
    x0 = start_states(design, args.batch, rng)
    goals = torch.tensor(velocity_to_displacement(sample_goal_velocities(rng, args.batch)), dtype=torch.float32)
    prev = torch.zeros(args.batch, f.action_dim)
    print(f"{design.label()}: n = {f.state_dim}, m = {f.action_dim}, B = {args.batch}, T = {args.horizon}, "
          f"{args.iterations} iterations, model hidden {args.hidden} "
          f"({sum(p.numel() for p in model.parameters())} parameters), threads {args.threads}")
    if args.linearisation:
        few = min(8, args.batch)
        z = rollout(f, x0[:few], torch.zeros(args.horizon, few, f.action_dim))[:-1].reshape(-1, f.state_dim)
        time_linearisation(f, z, 0.5 * torch.ones(z.shape[0], f.action_dim))
    ddp = DDPConfig(iterations=args.iterations, relinearize_tol=args.relinearize_tol,
                    converge_tol=min(args.converge_tol, args.relinearize_tol))
    cfg = PlanConfig(horizon=args.horizon, ddp=ddp, linearize=args.mode, chunk=args.chunk, low_precision=args.bf16)
    warm = PlanConfig(horizon=args.horizon, ddp=DDPConfig(iterations=1))
    plan(model, design, x0[:2], goals[:2], config=warm)  # first-call set-up, not timed
    cost = paper_cost(design, x0, goals, args.horizon, cfg.cost)
    dyn = PreviousControl(f, f.state_dim)
    z0 = torch.cat([x0, prev], -1)

    def score(u: Tensor) -> float:
        return float(cost.value(rollout(dyn, z0, u), u).mean())

    def ours_with(config: PlanConfig, label: str) -> tuple[Tensor, float, float]:
        t0 = time.perf_counter()
        res = plan(model, design, x0, goals, config=config)
        wall = time.perf_counter() - t0
        print(f"{label}: mean final cost {score(res.actions):.6f}, {wall:.2f} s  "
              + ", ".join(f"{k} {v:.2f}" for k, v in res.timings.items()))
        return res.history, wall, score(res.actions)

    print(f"seed (zeros) mean cost {score(torch.zeros(args.horizon, args.batch, f.action_dim)):.4f}")
    history, t_ours, j_ours = ours_with(cfg, "ours")
    extra = ours_with(replace(cfg, low_precision=True), "ours, bfloat16 Jacobians") if args.also_bf16 else None
    if args.skip_mpc:
        if args.plot:
            save_plot(args.plot, history, t_ours, None)
        print("speedup_vs_mpc_pytorch: n/a (skipped)")
        return
    no_slew = paper_cost(design, x0, goals, args.horizon, replace(cfg.cost, slew=0.0))
    got = run_mpc_pytorch(f, no_slew, x0, prev, args.horizon, args.iterations, CostConfig().slew)
    if got is None:
        if args.plot:
            save_plot(args.plot, history, t_ours, None)
        print("speedup_vs_mpc_pytorch: n/a (mpc not installed)")
        return
    u_mpc, t_mpc = got
    j_mpc = score(u_mpc.clamp(-1, 1))
    print(f"mpc.pytorch: mean final cost {j_mpc:.6f}, {t_mpc:.2f} s")
    if extra is not None:
        print(f"bfloat16 Jacobians: final cost / mpc.pytorch {extra[2] / j_mpc:.6f}, speedup {t_mpc / extra[1]:.2f}")
    print(f"final cost ours / mpc.pytorch: {j_ours / j_mpc:.8f} (ours - theirs: {j_ours - j_mpc:+.2e}, "
          f"{'equal or lower' if j_ours <= j_mpc else 'HIGHER'})")
    if args.plot:
        save_plot(args.plot, history, t_ours, (j_mpc, t_mpc))
    print(f"speedup_vs_mpc_pytorch: {t_mpc / t_ours:.2f}")


if __name__ == "__main__":
    main()
