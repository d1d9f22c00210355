"""CAN path benchmark: codec and virtual-bus throughput, bus load per tick, highest tick rate.

Figures:

1. frames/s through the codec alone (encode + decode of Set_Input_Vel);
2. frames/s through codec + python-can virtual bus + Notifier + the can
   backend's feedback cache (encode, send, receive thread, decode, store);
3. bus utilisation per tick for llllll (18 joints) at 12 Hz on a 1 Mbit/s
   classic CAN bus, from frame bit lengths (worst-case bit stuffing), with
   the ODrive's default cyclic feedback (encoder + torques every 10 ms,
   heartbeat every 100 ms, IMU every 10 ms), and measured by the backend
   against emulated axes;
4. the highest tick rate the bus allows for 18 joints: (a) commands only
   on top of the default cyclic feedback, (b) feedback at the tick rate
   (one encoder estimate and one torque frame per joint per tick);
5. whether the can backend keeps up with that rate: its own work per tick
   (write 18 frames + read) p50 / p99 against emulated axes.

Run: ``.venv/bin/python bench/can_path.py [--seconds 3] [--plot docs/can_path_bus_load.png]``.
"""

from __future__ import annotations

import argparse
import threading
import time
import uuid

import can
import numpy as np

from modules_hw import odrive as od
from modules_hw.backend import JointCommand
from modules_hw.design import Design
from modules_hw.odrive_emulator import EmulatorConfig, FirstOrderPlant
from robotd.backends.can import CanBackend
from robotd.backends.can_feedback import BitCounter, FeedbackCache
from robotd.can_hil import HilConfig, emulated_can_robot

BITRATE = 1_000_000
FRAME8 = od.frame_bits(8)  # every frame on this path carries 8 data bytes


def codec_rate(n: int = 50_000) -> float:
    frame = od.InputVel(5, 1.25, -0.5)
    t = time.perf_counter()
    for _ in range(n):
        od.decode(od.encode(frame))
    return n / (time.perf_counter() - t)


def bus_rate(n: int = 20_000) -> float:
    channel = f"bench-{uuid.uuid4().hex[:8]}"
    tx, rx = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    cache = FeedbackCache({i: i for i in range(18)}, 18, None, BitCounter())
    notifier = can.Notifier(rx, [cache], timeout=0.05)
    t = time.perf_counter()
    for k in range(n):
        tx.send(od.encode(od.EncoderEstimates(k % 18, 0.5, 0.1)))
    while cache_frames(cache) < n and time.perf_counter() - t < 30:
        time.sleep(0.001)
    rate = cache_frames(cache) / (time.perf_counter() - t)
    notifier.stop()
    tx.shutdown()
    rx.shutdown()
    return rate


def cache_frames(cache: FeedbackCache) -> int:
    return cache.frames_received


def cyclic_bits_per_s(joints: int, cfg: EmulatorConfig, imu: bool = True) -> float:
    per_axis = 2 * FRAME8 / cfg.encoder_period_s + FRAME8 / cfg.heartbeat_period_s
    return joints * per_axis + (2 * FRAME8 / cfg.imu_period_s if imu else 0.0)


def tick_limits(joints: int, cfg: EmulatorConfig) -> tuple[float, float]:
    """(a) commands only over cyclic feedback, (b) command + encoder + torque per joint per tick."""
    free = BITRATE - cyclic_bits_per_s(joints, cfg)
    a = free / (joints * FRAME8)
    b_fixed = joints * FRAME8 / cfg.heartbeat_period_s + 2 * FRAME8 / cfg.imu_period_s
    b = (BITRATE - b_fixed) / (3 * joints * FRAME8)
    return a, b


def run_backend(design: Design, rate_hz: float, seconds: float, cfg: EmulatorConfig) -> dict[str, float]:
    """Drive the backend at ``rate_hz`` against emulated axes; its own time per tick and the measured load."""
    channel = f"bench-{uuid.uuid4().hex[:8]}"
    n = design.num_joints
    hil = HilConfig(emulator=cfg, hardware_seed=None, physics_dt=min(1 / 240, cfg.encoder_period_s))
    with emulated_can_robot(design, channel, plant=FirstOrderPlant(n), config=hil) as robot:
        backend = CanBackend(interface="virtual", allow_uncalibrated=True, feedback_timeout_s=0.2)
        backend.configure(design, robot.transports)
        backend.activate()
        backend.read()  # starts the bit count
        work, bits, misses = [], 0.0, 0
        start = time.perf_counter()
        period, nxt, end = 1.0 / rate_hz, start, start + seconds
        while time.perf_counter() < end:
            t = time.perf_counter()
            backend.write(JointCommand(np.full(n, 0.1), np.zeros(n)))
            fb = backend.read()
            work.append(time.perf_counter() - t)
            bits += fb.info["can_bits_per_tick"]
            nxt += period
            if time.perf_counter() > nxt:
                misses += 1
                nxt = time.perf_counter()
            threading.Event().wait(max(0.0, nxt - time.perf_counter()))
        load = bits / ((time.perf_counter() - start) * BITRATE)  # all bits over all the time
        backend.close()
    w = np.array(work[2:]) * 1e3
    return {"p50_ms": float(np.percentile(w, 50)), "p99_ms": float(np.percentile(w, 99)),
            "load": load, "ticks": float(len(w)), "misses": float(misses)}


def plot(path: str, joints: int, cfg: EmulatorConfig) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = np.linspace(1, 400, 400)
    a = (cyclic_bits_per_s(joints, cfg) + f * joints * FRAME8) / BITRATE
    fixed = joints * FRAME8 / cfg.heartbeat_period_s + 2 * FRAME8 / cfg.imu_period_s
    b = (fixed + f * 3 * joints * FRAME8) / BITRATE
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(f, 100 * a, label="commands + cyclic feedback (encoder, torques @100 Hz)")
    ax.plot(f, 100 * b, label="command + encoder + torques per joint per tick")
    ax.axhline(100, color="k", lw=0.8)
    ax.axvline(12, color="gray", ls=":", label="12 Hz policy rate")
    ax.set(xlabel="tick rate [Hz]", ylabel="bus load [% of 1 Mbit/s]", ylim=(0, 150),
           title=f"{joints} ODrive axes on one classic CAN bus (worst-case stuffing)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="seconds per backend run")
    parser.add_argument("--plot", default="docs/can_path_bus_load.png", help="PNG of bus load vs tick rate")
    args = parser.parse_args()
    design = Design.from_name("llllll")
    joints, cfg = design.num_joints, EmulatorConfig()
    print(f"frame: 8 data bytes = {od.frame_bits(8, worst_case_stuffing=False)} bits, {FRAME8} with worst-case stuffing")
    codec = codec_rate()
    print(f"codec encode+decode:              {codec:10.0f} frames/s")
    bus = bus_rate()
    print(f"codec + virtual bus + notifier:   {bus:10.0f} frames/s ({bus / codec:.2f} x codec alone)")
    cyc = cyclic_bits_per_s(joints, cfg)
    cmd = joints * FRAME8
    at12 = (cyc + 12 * cmd) / BITRATE
    print(f"llllll @ 12 Hz: commands {cmd} bits/tick, cyclic feedback {cyc / 12:.0f} bits/tick, "
          f"total {(cyc + 12 * cmd) / 12:.0f} bits/tick = {100 * at12:.1f} % of 1 Mbit/s")
    a, b = tick_limits(joints, cfg)
    print(f"highest tick rate, 18 joints: (a) commands over cyclic feedback {a:.0f} Hz; "
          f"(b) feedback at the tick rate {b:.0f} Hz")
    m12 = run_backend(design, 12.0, args.seconds, cfg)
    print(f"backend @ 12 Hz: work p50 {m12['p50_ms']:.2f} ms p99 {m12['p99_ms']:.2f} ms, "
          f"measured load {100 * m12['load']:.1f} % (model {100 * at12:.1f} %), misses {m12['misses']:.0f}")
    fb_cfg = EmulatorConfig(encoder_period_s=1.0 / b)
    mb = run_backend(design, b, args.seconds, fb_cfg)
    keeps = mb["p99_ms"] < 1e3 / b and mb["misses"] <= 0.01 * mb["ticks"]
    print(f"backend @ {b:.0f} Hz (feedback at tick rate): work p50 {mb['p50_ms']:.2f} ms p99 "
          f"{mb['p99_ms']:.2f} ms vs period {1e3 / b:.2f} ms, deadline misses {mb['misses']:.0f}/{mb['ticks']:.0f}, "
          f"measured load {100 * mb['load']:.1f} % -> keeps up: {'yes' if keeps else 'no'}")
    print(f"backend-side ceiling 1/p99: {1e3 / mb['p99_ms']:.0f} Hz")
    plot(args.plot, joints, cfg)
    print(f"plot: {args.plot}")
    print(f"can_path_max_tick_hz: {b:.0f}")


if __name__ == "__main__":
    main()
