"""Simulation throughput: our env against bare PyBullet, and collection with 1 vs 2 workers.

For llllll and wnwwnw: control steps per second on one core through
``ModularEnv.step`` (clip, velocity targets, 20 physics steps, read joints
and base, build module states) and through bare PyBullet on the same world
(velocity targets + 20 ``stepSimulation`` calls, nothing read back), the
same smooth random actions, alternating step by step so both meet the same
contacts and the same load from other processes.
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


def _interleaved(env: ModularEnv, actions: np.ndarray) -> tuple[float, float]:
    """CPU seconds of ``env.step`` and of bare PyBullet calls (same control law, nothing read back).

    The two alternate step by step on the same world, so both see the same
    contacts and the same load from other processes.
    """
    env.reset(seed=0)
    c, b, idx = env.client, env.body_id, env.joint_indices
    forces, vmax, substeps = env.force_limit.tolist(), env.vmax, env.config.substeps
    clock = time.process_time
    env_t = bare_t = 0.0
    for u in actions:
        t0 = clock()
        env.step(u)
        t1 = clock()
        v = (np.clip(u, -1, 1) * vmax).tolist()
        p.setJointMotorControlArray(b, idx, p.VELOCITY_CONTROL, targetVelocities=v, forces=forces, physicsClientId=c)
        for _ in range(substeps):
            p.stepSimulation(physicsClientId=c)
        t2 = clock()
        env_t, bare_t = env_t + t1 - t0, bare_t + t2 - t1
    return env_t, bare_t


def step_rates(name: str, steps: int, repeats: int) -> tuple[float, float]:
    """(env steps/s, bare steps/s) for one design, summed over ``repeats`` runs from the same reset."""
    with ModularEnv(Design.from_name(name)) as env:
        actions = smooth_random_actions(np.random.default_rng(0), env.num_joints, T=steps)
        env_t = bare_t = 0.0
        for _ in range(repeats):
            e, b = _interleaved(env, actions)
            env_t, bare_t = env_t + e, bare_t + b
    return steps * repeats / env_t, steps * repeats / bare_t


def _cpu_seconds() -> tuple[float, float]:
    """(CPU seconds of this process, of its finished child processes)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime, kids.ru_utime + kids.ru_stime


def collect_timing(designs: list[str], per_joint: int, steps: int, workers: int) -> tuple[float, float, float]:
    """(wall seconds, CPU seconds of all processes, CPU seconds of this parent process) of one ``collect``."""
    with tempfile.TemporaryDirectory() as out:
        wall, (own, kids) = time.perf_counter(), _cpu_seconds()
        collect(designs, per_joint, out, workers=workers, seed=0, T=steps, show_progress=False)
        wall, (own2, kids2) = time.perf_counter() - wall, _cpu_seconds()
        return wall, own2 - own + kids2 - kids, own2 - own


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
        wall, cpu, parent = timing[workers] = collect_timing(designs, args.collect_per_joint, 100, workers)
        print(f"  {workers} worker(s): wall {wall:6.1f} s  CPU {cpu:6.1f} s (parent {parent:5.1f} s)  "
              f"load average at start {load:.2f}")
    print(f"collect speed-up, 2 workers over 1 (wall): {timing[1][0] / timing[2][0]:.2f}x")
    print(f"CPU seconds, 2 workers / 1 worker (parallel overhead): {timing[2][1] / timing[1][1]:.2f}")
    serial = timing[2][2] / timing[2][1]
    bound = timing[1][1] / (timing[2][2] + (timing[2][1] - timing[2][2]) / 2)
    print(f"serial share (parent CPU) with 2 workers: {serial:.1%}; estimated speed-up on 2 idle cores {bound:.2f}x")
    print(f"load average after: {os.getloadavg()[0]:.2f} (other processes share the cores)")
    if args.plot:
        _plot(rates, args.plot)
        print(f"plot: {args.plot}")
    overhead = np.mean([bare / env - 1 for env, bare in rates.values()])
    print(f"sim_overhead_pct: {100 * overhead:.1f}")


if __name__ == "__main__":
    main()
