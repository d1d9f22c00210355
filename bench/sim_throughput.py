"""Simulation throughput: our env against bare PyBullet, and collection with 1 vs 2 workers.

For llllll and wnwwnw: control steps per second on one core through
``ModularEnv.step`` (clip, velocity targets, 20 physics steps, read joints
and base, build module states) and through bare PyBullet on the same world
(velocity targets + 20 ``stepSimulation`` calls, nothing read back), the
same smooth random actions from the same reset. Blocks alternate and the
fastest of several repeats counts, since other processes share the cores.
Times are CPU seconds of this process (robust to other load). Then
``collect`` with 1 and 2 workers on the same rollouts: wall-clock speed-up
(which other processes on the cores eat into) and total CPU seconds (which
shows what parallel running itself costs).

    .venv/bin/python bench/sim_throughput.py [--repeats 5] [--steps 100] [--plot docs/sim_throughput.png]

The last line is ``sim_overhead_pct: VALUE`` (mean over the two designs).
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import pybullet as p

from modules_hw.design import Design
from sim_backend.env import ModularEnv
from sim_backend.rollouts import collect, smooth_random_actions


def _env_block(env: ModularEnv, actions: np.ndarray) -> float:
    env.reset(seed=0)
    start = time.process_time()
    for u in actions:
        env.step(u)
    return time.process_time() - start


def _bare_block(env: ModularEnv, actions: np.ndarray) -> float:
    """The same world stepped with PyBullet calls only (same control law, nothing read back)."""
    env.reset(seed=0)
    c, b, idx = env.client, env.body_id, env.joint_indices
    targets = (np.clip(actions, -1, 1) * env.vmax).tolist()
    forces = env.force_limit.tolist()
    substeps = env.config.substeps
    start = time.process_time()
    for v in targets:
        p.setJointMotorControlArray(b, idx, p.VELOCITY_CONTROL, targetVelocities=v, forces=forces, physicsClientId=c)
        for _ in range(substeps):
            p.stepSimulation(physicsClientId=c)
    return time.process_time() - start


def step_rates(name: str, steps: int, repeats: int) -> tuple[float, float]:
    """(env steps/s, bare steps/s) for one design, best of ``repeats`` alternating blocks."""
    with ModularEnv(Design.from_name(name)) as env:
        actions = smooth_random_actions(np.random.default_rng(0), env.num_joints, T=steps)
        env_t, bare_t = [], []
        for _ in range(repeats):
            env_t.append(_env_block(env, actions))
            bare_t.append(_bare_block(env, actions))
    return steps / min(env_t), steps / min(bare_t)


def _cpu_seconds() -> float:
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def collect_timing(designs: list[str], per_joint: int, steps: int, workers: int) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process and its workers) of one ``collect``."""
    with tempfile.TemporaryDirectory() as out:
        wall, cpu = time.perf_counter(), _cpu_seconds()
        collect(designs, per_joint, out, workers=workers, seed=0, T=steps, show_progress=False)
        return time.perf_counter() - wall, _cpu_seconds() - cpu


def _plot(rates: dict[str, tuple[float, float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(rates)
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.bar(x - 0.2, [rates[n][1] for n in names], 0.4, label="bare PyBullet")
    ax.bar(x + 0.2, [rates[n][0] for n in names], 0.4, label="ModularEnv.step")
    ax.set_xticks(x, names)
    ax.set_ylabel("control steps / s (one core)")
    ax.set_title("Control steps (20 physics steps each), CPU time", fontsize=10)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--steps", type=int, default=100, help="control steps per timed block")
    ap.add_argument("--collect-per-joint", type=int, default=5, help="rollouts per joint in the collect timing")
    ap.add_argument("--plot", type=Path, default=None, help="write a PNG bar chart here")
    args = ap.parse_args()
    print(f"cores: {os.cpu_count()}  load average before: {os.getloadavg()[0]:.2f}")
    rates = {}
    print(f"{'design':8} {'env steps/s':>12} {'bare steps/s':>13} {'env/bare':>9} {'overhead':>9}")
    for name in ("llllll", "wnwwnw"):
        env_rate, bare_rate = step_rates(name, args.steps, args.repeats)
        rates[name] = (env_rate, bare_rate)
        over = bare_rate / env_rate - 1
        print(f"{name:8} {env_rate:12.1f} {bare_rate:13.1f} {env_rate / bare_rate:9.3f} {over:9.1%}")
    designs = ["wnwwnw", "llllll"]
    n = sum(Design.from_name(d).num_joints for d in designs) * args.collect_per_joint
    print(f"collect {n} rollouts x 100 steps of {'+'.join(designs)}:")
    timing = {}
    for workers in (1, 2):
        load = os.getloadavg()[0]
        wall, cpu = timing[workers] = collect_timing(designs, args.collect_per_joint, 100, workers)
        print(f"  {workers} worker(s): wall {wall:6.1f} s  CPU {cpu:6.1f} s  load average at start {load:.2f}")
    print(f"collect speed-up, 2 workers over 1 (wall): {timing[1][0] / timing[2][0]:.2f}x")
    print(f"CPU seconds, 2 workers / 1 worker (parallel overhead): {timing[2][1] / timing[1][1]:.2f}")
    print(f"load average after: {os.getloadavg()[0]:.2f} (other processes share the cores)")
    if args.plot:
        _plot(rates, args.plot)
        print(f"plot: {args.plot}")
    overhead = np.mean([bare / env - 1 for env, bare in rates.values()])
    print(f"sim_overhead_pct: {100 * overhead:.1f}")


if __name__ == "__main__":
    main()
