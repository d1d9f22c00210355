"""How far the CAN demo's body velocities land from the sim demo's: the spread behind tests/test_can_demo.py.

    python bench/can_vs_sim.py [RUNS [SEGMENT_SECONDS]]

Runs ``robotd demo --json --hotplug --segment-seconds S`` (default 2, as
tests/test_can_demo.py does) once with the sim
backend (lock-step, deterministic) and RUNS times (default 3) with the CAN
backend (emulated drives, paced to the wall clock), and prints per CAN run
the largest per-segment differences in vx, vy, wz and the metric, then the
largest over all runs (to set the test's tolerances from); the last line is
the largest wz difference, the widest of them relative to its tolerance.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from typing import Any

DEMO = [sys.executable, "-m", "robotd.cli", "demo", "--json", "--hotplug", "--no-rerun-save"]


def demo(backend: str, cwd: str, segment_seconds: float) -> dict[str, Any]:
    out = subprocess.run([*DEMO, "--backend", backend, "--segment-seconds", str(segment_seconds)],
                         capture_output=True, text=True, timeout=300, cwd=cwd)
    if out.returncode != 0:
        raise SystemExit(f"robotd demo --backend {backend} failed:\n{out.stderr[-2000:]}")
    result: dict[str, Any] = json.loads(out.stdout)
    return result


def main() -> None:
    runs = int(sys.argv[1]) if len(sys.argv) > 1 else 3
    segment_seconds = float(sys.argv[2]) if len(sys.argv) > 2 else 2.0
    with tempfile.TemporaryDirectory() as cwd:
        sim = demo("sim", cwd, segment_seconds)
        print("sim:", ", ".join(f"{s['name']} {[round(v, 3) for v in s['achieved']]}" for s in sim["segments"]),
              f"metric {sim['metric']:.3f}")
        worst = [0.0, 0.0, 0.0, 0.0]
        for i in range(runs):
            can = demo("can", cwd, segment_seconds)
            d = [[abs(a - b) for a, b in zip(c["achieved"], s["achieved"], strict=True)]
                 for c, s in zip(can["segments"], sim["segments"], strict=True)]
            row = [max(x[k] for x in d) for k in range(3)] + [abs(can["metric"] - sim["metric"])]
            worst = [max(a, b) for a, b in zip(worst, row, strict=True)]
            print(f"can run {i + 1}/{runs}: max |dvx| {row[0]:.3f} m/s, |dvy| {row[1]:.3f} m/s, "
                  f"|dwz| {row[2]:.3f} rad/s, |dmetric| {row[3]:.3f}", flush=True)
    print(f"largest: vx {worst[0]:.3f} m/s, vy {worst[1]:.3f} m/s, wz {worst[2]:.3f} rad/s, metric {worst[3]:.3f}")
    print(f"can_vs_sim_max_dwz: {worst[2]:.3f}")


if __name__ == "__main__":
    main()
