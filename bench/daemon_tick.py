"""Daemon tick latency, CPU share, highest tick rate and discovery latency.

    .venv/bin/python bench/daemon_tick.py [--seconds 10] [--ticks 600] [--plot docs/daemon_tick.png]
                                          [--realtime-priority N] [--policy shipped|fresh|DIR]

The policy is the shipped one (``robotd/assets/policy``, what ``robotd demo``
and ``robotd run`` load) unless ``--policy fresh`` (an untrained policy of the
paper's sizes, about 2.5x the shipped one's FLOPs) or a checkpoint directory.

1. Tick latency of the daemon's own work (read, observations, policy,
   checks, write, telemetry enqueue) for llllll with telemetry on, ticks
   paced by ``Daemon.run`` at the policy's 12 Hz: on the sim backend with
   the PyBullet physics (``ModularEnv.advance``) timed apart and
   subtracted, and on the fake backend. Beside it: the CPU time and the
   wall time of the whole ``Daemon.step`` (also the inbox, the link poses
   of the 3D view every ``poses_every`` ticks, events and the periodic
   status), physics apart. The share of CPU time
   the hypervisor stole meanwhile (``/proc/stat``) is printed beside it: on
   a virtual machine, a stolen slice inside a tick lands in the tail.
2. CPU share at 12 Hz for ``--seconds`` paced by ``Daemon.run`` (process
   CPU time over wall time, the telemetry worker included), physics apart.
3. Highest sustainable tick rate: ``Daemon.run`` paced at rising rates on
   the fake backend with telemetry on; sustained = at least 98 % of the
   rate achieved, at most 1 % deadline misses and no telemetry drops.
4. Discovery latency over real Zenoh (Unix socket): all modules of
   llllll declared -> READY, one leg plugged -> design applied, and a hung
   module (SIGSTOP) -> removed.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from modules_hw.agent import EmulatedModules, descriptors_for
from modules_hw.design import Design
from robotd.backends import create_backend
from robotd.control import State, TickRecord
from robotd.daemon import Daemon, DaemonSettings
from robotd.messages import Goal
from robotd.policy_source import SHIPPED_POLICY, RunnerPolicySource
from robotd.telemetry import Telemetry, TelemetrySettings
from robotd.zenoh_config import ZenohSettings, client_config

DESIGN = Design.from_name("llllll")
GOAL = Goal(vx=0.2, wz=0.3, enable=True)
REALTIME_PRIORITY = 0
"""``DaemonSettings.realtime_priority`` of the benched daemons (``--realtime-priority``)."""


class PhysicsTimer:
    """Wraps the sim env's ``advance`` to add up the time spent in physics."""

    def __init__(self, backend: Any) -> None:
        self.total = 0.0
        self.last = 0.0
        self.cpu = 0.0
        self._backend = backend

    def install(self) -> None:
        env = self._backend.env
        inner = env.advance

        def timed() -> Any:
            t0, c0 = time.perf_counter(), time.thread_time()
            out = inner()
            self.last = time.perf_counter() - t0
            self.total += self.last
            self.cpu += time.thread_time() - c0
            return out

        env.advance = timed


def _open(backend_name: str, policy: RunnerPolicySource, tmp: Path, tag: str) -> tuple[Daemon, EmulatedModules]:
    endpoint = f"unixsock-stream/{tmp}/{tag}.sock"
    telemetry = Telemetry(TelemetrySettings(save=tmp / f"{tag}.rrd"))
    settings = DaemonSettings(robot="bench", zenoh=ZenohSettings(listen=(endpoint,)),
                              realtime_priority=REALTIME_PRIORITY)
    daemon = Daemon(settings, create_backend(backend_name, {}), policy, telemetry)
    daemon.open()
    modules = EmulatedModules(descriptors_for(DESIGN, "bench"), lambda: client_config([endpoint], lease_ms=500))
    modules.start()
    _serve_until(daemon, lambda: daemon.state == State.READY, 10.0)
    daemon.step(Goal(enable=False))
    daemon.step(GOAL)
    assert daemon.state == State.ACTIVE, daemon.state
    return daemon, modules


def _close(daemon: Daemon, modules: EmulatedModules) -> int:
    modules.close()
    daemon.close()
    assert daemon.telemetry is not None
    daemon.telemetry.close()
    return daemon.telemetry.drops


def _serve_until(daemon: Daemon, pred: Any, timeout: float) -> float:
    start = time.monotonic()
    while not pred():
        if time.monotonic() - start > timeout:
            raise RuntimeError(f"timed out; daemon state {daemon.state}")
        daemon.service(time.monotonic() + 0.002)
    return time.monotonic() - start


def cpu_times() -> list[int] | None:
    """The machine's CPU time counters (``/proc/stat``, all cores), None where there are none."""
    try:
        with open("/proc/stat") as fh:
            return [int(v) for v in fh.readline().split()[1:]]
    except (OSError, ValueError):
        return None


def steal_share(before: list[int] | None, after: list[int] | None) -> float | None:
    """Share of CPU time the hypervisor ran something else on this machine's cores (``steal``)."""
    if before is None or after is None or len(before) < 8:
        return None
    spent = [b - a for a, b in zip(before, after, strict=True)]
    return spent[7] / max(1, sum(spent))


def tick_latency(policy: RunnerPolicySource, tmp: Path, ticks: int) -> dict[str, Any]:
    """Per tick, paced by ``Daemon.run`` at the policy's rate: wall time of the controller's work and
    CPU time of the whole step, physics apart."""
    out: dict[str, Any] = {}
    for name in ("sim", "fake"):
        daemon, modules = _open(name, policy, tmp, f"lat-{name}")
        timer = PhysicsTimer(daemon.controller.backend)
        if name == "sim":
            timer.install()
        wall: list[float] = []
        cpu: list[float] = []
        whole: list[float] = []
        enqueue = _timed_sink(daemon)
        daemon.step = _measured(_with_goal(daemon.step), timer if name == "sim" else None,  # type: ignore[method-assign]
                                enqueue, wall, cpu, whole)
        daemon.run(threading.Event(), max_ticks=ticks + 10)
        drops = _close(daemon, modules)
        wall_ms, cpu_ms, whole_ms = (1e3 * np.array(a[10:]) for a in (wall, cpu, whole))
        out[name] = {"p50": float(np.percentile(wall_ms, 50)), "p99": float(np.percentile(wall_ms, 99)),
                     "cpu_p50": float(np.percentile(cpu_ms, 50)), "cpu_p99": float(np.percentile(cpu_ms, 99)),
                     "step_p50": float(np.percentile(whole_ms, 50)), "step_p99": float(np.percentile(whole_ms, 99)),
                     "max": float(wall_ms.max()), "drops": drops, "samples": wall_ms,
                     "physics_ms": 1e3 * timer.total / len(wall) if name == "sim" else 0.0}
    return out


def _timed_sink(daemon: Daemon) -> list[float]:
    """Time the controller's telemetry enqueue (its sink, called after ``work_s`` is taken); returns the
    list each tick's enqueue time is appended to."""
    sink = daemon.controller.sink
    assert sink is not None
    times: list[float] = []

    def timed(record: TickRecord) -> object:
        t0 = time.perf_counter()
        try:
            return sink(record)
        finally:
            times.append(time.perf_counter() - t0)

    daemon.controller.sink = timed
    return times


def _measured(step: Any, timer: PhysicsTimer | None, enqueue: list[float], wall: list[float], cpu: list[float],
              whole: list[float]) -> Any:
    """``step`` recording, physics apart: the wall time of the controller's work plus its telemetry enqueue
    (``wall``), the step's CPU time (``cpu``) and the whole step's wall time (``whole``: also the inbox, the
    link poses for the 3D view, events and the periodic status)."""
    def measured(goal: Goal | None = None, lateness: float = 0.0, next_tick: float | None = None) -> TickRecord:
        c0, p0, w0, n0 = time.thread_time(), timer.cpu if timer else 0.0, time.perf_counter(), len(enqueue)
        r: TickRecord = step(goal, lateness, next_tick)
        physics = timer.last if timer else 0.0
        whole.append(time.perf_counter() - w0 - physics)
        cpu.append(time.thread_time() - c0 - ((timer.cpu - p0) if timer else 0.0))
        wall.append(r.work_s + sum(enqueue[n0:]) - physics)
        return r

    return measured


def cpu_share(policy: RunnerPolicySource, tmp: Path, seconds: float) -> dict[str, float]:
    daemon, modules = _open("sim", policy, tmp, "cpu")
    timer = PhysicsTimer(daemon.controller.backend)
    timer.install()
    publisher = threading.Event()

    def feed() -> None:  # goals as teleop would send them, over Zenoh at 20 Hz
        endpoint = daemon.settings.zenoh.listen[0]
        with __import__("zenoh").open(client_config([endpoint])) as s:
            while not publisher.wait(0.05):
                s.put("robotd/bench/goal", Goal(vx=0.2, wz=0.3, enable=True).encode())

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    stop = threading.Event()
    ticks_before, misses_before = daemon.controller.timing.ticks, daemon.controller.timing.misses
    wall0, cpu0 = time.perf_counter(), time.process_time()
    threading.Timer(seconds, stop.set).start()
    daemon.run(stop)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    publisher.set()
    feeder.join()
    ticks = daemon.controller.timing.ticks - ticks_before
    misses = daemon.controller.timing.misses - misses_before
    state = daemon.state
    drops = _close(daemon, modules)
    return {"wall": wall, "ticks": ticks, "rate": ticks / wall, "cpu_pct": 100 * cpu / wall,
            "physics_pct": 100 * timer.cpu / wall, "daemon_pct": 100 * (cpu - timer.cpu) / wall,
            "misses": misses, "drops": drops, "active": float(state == State.ACTIVE)}


def _with_goal(step: Any) -> Any:
    """``Daemon.step`` given the bench's goal in-process each tick (staleness never zeroes the policy)."""
    def stepped(goal: Goal | None = None, lateness: float = 0.0, next_tick: float | None = None) -> TickRecord:
        return step(GOAL, lateness, next_tick)  # type: ignore[no-any-return]

    return stepped


RATES = (12, 25, 50, 100, 200, 300, 400, 600, 800)


def max_rate(policy: RunnerPolicySource, tmp: Path, seconds: float) -> dict[str, Any]:
    """Run ``Daemon.run`` paced at each rate; sustainable: >= 98 % of the rate, <= 1 % misses, no drops."""
    rows = []
    for hz in RATES:
        daemon, modules = _open("fake", policy, tmp, f"rate{hz}")
        assert daemon.telemetry is not None
        timing = daemon.controller.timing
        t0, m0, d0 = timing.ticks, timing.misses, daemon.telemetry.drops
        stop = threading.Event()
        feeder = threading.Timer(seconds, stop.set)
        feeder.start()
        start = time.perf_counter()
        # goals in-process each tick, so staleness never zeroes the policy at high rates
        daemon.controller.set_goal(GOAL)
        daemon.step = _with_goal(daemon.step)  # type: ignore[method-assign]
        daemon.run(stop, period=1.0 / hz)
        wall = time.perf_counter() - start
        ticks, misses = timing.ticks - t0, timing.misses - m0
        drops = daemon.telemetry.drops - d0
        _close(daemon, modules)
        ok = ticks / wall >= 0.98 * hz and misses <= 0.01 * ticks and drops == 0
        rows.append({"hz": hz, "achieved": ticks / wall, "misses": misses, "drops": drops, "ok": ok})
    best = max((r["hz"] for r in rows if r["ok"]), default=0)
    return {"rows": rows, "best": best}


HUNG = """
import sys, time, zenoh
from modules_hw.agent import ModuleAgent
from modules_hw.descriptor import Descriptor
from robotd.zenoh_config import client_config
s = zenoh.open(client_config([sys.argv[1]], lease_ms=int(sys.argv[2])))
t0 = time.monotonic()  # CLOCK_MONOTONIC: the same clock as the daemon's process
ModuleAgent(s, Descriptor("leg-p2", "leg", "bench", "body", 2))
print(t0, flush=True)
time.sleep(60)
"""


def discovery(policy: RunnerPolicySource, tmp: Path, repeats: int) -> dict[str, list[float]]:
    endpoint = f"unixsock-stream/{tmp}/disc.sock"
    zs = ZenohSettings(listen=(endpoint,))
    daemon = Daemon(DaemonSettings(robot="bench", zenoh=zs), create_backend("fake", {}), policy).open()
    stop = threading.Event()
    runner = threading.Thread(target=daemon.run, args=(stop,), daemon=True)
    runner.start()
    factory = lambda: client_config([endpoint], lease_ms=zs.module_lease_ms)  # noqa: E731
    full: list[float] = []
    one: list[float] = []
    hung: list[float] = []
    limbs = EmulatedModules(descriptors_for(Design.from_name("lnllll"), "bench"), factory)
    for _ in range(repeats):
        daemon.ready_at = None
        t0 = time.monotonic()
        limbs.start()
        while daemon.ready_at is None or daemon.controller.design is None or \
                daemon.controller.design.label() != "lnllll":
            time.sleep(0.001)
        full.append(daemon.ready_at - t0)
        one.append(_plug_one(daemon, endpoint, zs.module_lease_ms, hung))
        limbs.close()
        while daemon.state != State.DISCOVERING:
            time.sleep(0.005)
    stop.set()
    runner.join()
    daemon.close()
    return {"join_all": full, "join_one": one, "hung": hung}


def _plug_one(daemon: Daemon, endpoint: str, lease_ms: int, hung: list[float]) -> float:
    proc = subprocess.Popen([sys.executable, "-c", HUNG, endpoint, str(lease_ms)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        t0 = float(proc.stdout.readline())  # just before the agent declared its token
        while daemon.design_at is None or daemon.design_at < t0:
            time.sleep(0.001)
        joined = (daemon.design_at or t0) - t0
        proc.send_signal(signal.SIGSTOP)
        t1 = time.monotonic()
        while daemon.controller.design is not None and daemon.controller.design.label() == "llllll":
            time.sleep(0.001)
        hung.append(time.monotonic() - t1)
        return joined
    finally:
        proc.kill()
        proc.wait()


def plot(path: Path, lat: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for name in ("sim", "fake"):
        ax.hist(lat[name]["samples"], bins=60, alpha=0.6,
                label=f"{name} backend" + (" (physics apart)" if name == "sim" else ""))
    ax.axvline(2.0, color="k", ls="--", label="2 ms target (p99)")
    ax.set_xlabel("daemon work per tick [ms]")
    ax.set_ylabel("ticks")
    ax.set_title("llllll, telemetry on, 1 torch thread")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    logging.getLogger("robotd").setLevel(logging.ERROR)
    logging.getLogger("modules_hw").setLevel(logging.ERROR)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ticks", type=int, default=600)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--rate-seconds", type=float, default=2.0, help="seconds per paced rate")
    p.add_argument("--plot", type=Path, default=None)
    p.add_argument("--realtime-priority", type=int, default=0,
                   help="SCHED_FIFO priority of the control loop (DaemonSettings.realtime_priority; 0: off)")
    p.add_argument("--policy", default="shipped", help="shipped (default), fresh (paper sizes) or a checkpoint dir")
    args = p.parse_args()
    global REALTIME_PRIORITY
    REALTIME_PRIORITY = args.realtime_priority
    if args.policy == "fresh":
        policy = RunnerPolicySource.fresh()
    else:
        policy = RunnerPolicySource.load(SHIPPED_POLICY if args.policy == "shipped" else Path(args.policy))
    print(f"{policy.description}; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory(prefix="robotd-bench-") as tmp_name:
        tmp = Path(tmp_name)
        t_start = time.perf_counter()
        before = cpu_times()
        lat = tick_latency(policy, tmp, args.ticks)
        steal = steal_share(before, cpu_times())
        print(f"[{time.perf_counter() - t_start:.0f} s]"
              + (f" hypervisor steal during the latency runs: {steal:.1%} of the CPU time" if steal is not None else ""))
        for name in ("sim", "fake"):
            r = lat[name]
            print(f"tick {name:4s}: wall p50 {r['p50']:.3f} ms p99 {r['p99']:.3f} ms max {r['max']:.2f} ms | "
                  f"CPU p50 {r['cpu_p50']:.3f} ms p99 {r['cpu_p99']:.3f} ms | whole step wall p50 "
                  f"{r['step_p50']:.3f} ms p99 {r['step_p99']:.3f} ms | telemetry drops {r['drops']}"
                  + (f"  (physics {r['physics_ms']:.2f} ms/tick apart)" if name == "sim" else ""))
        cpu = cpu_share(policy, tmp, args.seconds)
        print(f"[{time.perf_counter() - t_start:.0f} s]")
        print(f"12 Hz for {cpu['wall']:.1f} s: {cpu['ticks']} ticks ({cpu['rate']:.2f} Hz), CPU {cpu['cpu_pct']:.1f} % "
              f"of one core = daemon {cpu['daemon_pct']:.1f} % + physics {cpu['physics_pct']:.1f} %, "
              f"deadline misses {cpu['misses']}, telemetry drops {cpu['drops']}")
        rate = max_rate(policy, tmp, args.rate_seconds)
        for r in rate["rows"]:
            print(f"  paced at {r['hz']:4d} Hz: achieved {r['achieved']:7.1f} Hz, deadline misses {r['misses']:4d}, "
                  f"telemetry drops {r['drops']:4d} -> {'sustained' if r['ok'] else 'NOT sustained'}")
        print(f"highest sustainable tick rate (fake backend, llllll, telemetry on): {rate['best']} Hz")
        print(f"[{time.perf_counter() - t_start:.0f} s]")
        disc = discovery(policy, tmp, args.repeats)
        print(f"[{time.perf_counter() - t_start:.0f} s]")
        for key, what in (("join_all", "6 modules declared -> READY"), ("join_one", "one leg declared -> READY"),
                          ("hung", "hung module (SIGSTOP) -> removed")):
            ms = 1e3 * np.array(disc[key])
            print(f"{what}: median {np.median(ms):.1f} ms, max {ms.max():.1f} ms over {len(ms)}")
    if args.plot:
        plot(args.plot, lat)
        print(f"plot: {args.plot}")
    print(f"load average at the end: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores"
          + (f"; control loop at SCHED_FIFO priority {REALTIME_PRIORITY}" if REALTIME_PRIORITY else ""))
    print(f"daemon_tick_p99_ms: {lat['sim']['p99']:.3f}")


if __name__ == "__main__":
    main()
