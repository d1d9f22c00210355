"""`robotd demo --backend can --json` walks the robot through the CAN path like the sim backend does.

Both runs unplug a module mid-run (``--hotplug``): the emulated robot loses it from the physics
and the bus, as the sim backend rebuilds its world without it.

The sim demo runs in lock-step (deterministic); the CAN demo is paced to the wall clock through
emulated drives, so its body velocities vary from run to run. What must match exactly is compared
exactly (designs per segment, the design / state events, no fault); body velocities are compared
per axis with tolerances set from the measured spread. With the policy shipped on 17 Dec 2026
(runs48G8), whose legs walk, the body's velocity over a segment depends on when the commands land.
Over 1-s segments six CAN runs on the 2-core machine (`python bench/can_vs_sim.py 3 1`, beside policy
evaluations) differed from the sim run by up to 0.133 m/s in vy and 0.221 rad/s in wz (0.078 and
0.186 with the policy before), too close to the goals themselves; over 2-s segments, which the test
now uses, by at most 0.103 m/s in vx, vy, 0.094 rad/s in wz and 0.047 in the metric
(`python bench/can_vs_sim.py 3`, twice). The tolerances below leave about 2x margin on those. A CAN
path that did not move the robot would miss the metric by about 0.42 (the sim run's).

With the policy shipped on 18 Dec 2026 (runs48G9, iterations 8 + 9) `python bench/can_vs_sim.py 3 2`
gave at most 0.032 m/s, 0.092 rad/s and 0.011 in the metric on the idle machine, and 0.054 m/s,
0.109 rad/s and 0.025 beside a model refit. Only with the two cores oversubscribed (a CI run beside
two training workers and two evaluation workers) did the CAN run lag its wall-clock pace enough to
miss the metric (0.260 against 0.419): the failure messages carry the CAN run's timing to tell that
case from a broken CAN path.

With the policy shipped after it (runs/soft, iterations 2 to 6; soft ground contacts in both demos)
`python bench/can_vs_sim.py 3 2` on the idle machine gave at most 0.033 m/s, 0.061 rad/s and 0.012 in
the metric (sim metric 0.412), inside the tolerances with more margin than before. The policy shipped
after that (the same runs, the cloning's learning rate annealed): at most 0.019 m/s, 0.022 rad/s and
0.007 (sim metric 0.474). The one after that (three rounds of DAgger labels; sim metric 0.475), six CAN
runs: at most 0.015 m/s in vx, 0.070 m/s in vy, 0.144 rad/s in wz and 0.066 in the metric, four of them
about 0.06 off in the metric (one tick's offset carried on by its gait), so the margin was 1.4-1.5x.
The one shipped now (four rounds; sim metric 0.503), six CAN runs: at most 0.062 m/s, 0.071 rad/s and
0.036 in the metric, about 3x margin (docs/benchmarks.md).

The policy shipped on 23 Dec 2026 (the search teacher's fourth round; sim metric 0.627) turns faster in the
lock-step sim run (+-0.57-0.60 rad/s in the yaw segments) and turns slower through the CAN path: six CAN runs
on the idle machine gave 0.44-0.60 rad/s there, at most 0.249 rad/s off (vx, vy at most 0.054 and 0.063
m/s, the metric at most 0.042). The yaw tolerance is now 0.4 rad/s, 1.6x that spread; a CAN path that did
not turn the robot would still miss it by about 0.6 rad/s.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from modules_hw import odrive as od

ROBOTD = [sys.executable, "-m", "robotd.cli"]
TOL_TRANSLATION = 0.2
"""m/s, per vx / vy component (measured spread 0.103)."""
TOL_YAW = 0.4
"""rad/s, wz (measured spread 0.249 with the policy shipped on 23 Dec 2026, 0.094 before; the goal's yaw rate
is 0.825, the sim run's about 0.6)."""
TOL_METRIC = 0.1
"""Velocity-matching metric (measured spread 0.047)."""
ORDERED_KINDS = ("design", "state", "fault")
"""Events whose order is the design sequence."""
UNORDERED_KINDS = ("module_joined", "module_left")
"""Module joins / leaves arrive over Zenoh in any order."""


def demo(backend: str, tmp_path: Path, *extra: str) -> dict[str, Any]:
    out = subprocess.run(
        [*ROBOTD, "demo", "--backend", backend, "--json", "--hotplug", "--segment-seconds", "2", "--no-rerun-save",
         *extra],
        capture_output=True, text=True, timeout=180, cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    summary: dict[str, Any] = json.loads(out.stdout)
    return summary


def events(summary: dict[str, Any]) -> tuple[list[str], Counter[str]]:
    ordered = [e["message"] for e in summary["events"] if e["kind"] in ORDERED_KINDS]
    others = Counter(f"{e['kind']}: {e['message']}" for e in summary["events"] if e["kind"] in UNORDERED_KINDS)
    return ordered, others


def test_events_compare_the_design_sequence_not_join_order() -> None:
    a = {"events": [{"kind": "module_joined", "message": "x joined"}, {"kind": "module_joined", "message": "y joined"},
                    {"kind": "state", "message": "DISCOVERING -> READY"}]}
    b = {"events": [{"kind": "module_joined", "message": "y joined"}, {"kind": "module_joined", "message": "x joined"},
                    {"kind": "state", "message": "DISCOVERING -> READY"}]}
    assert events(a) == events(b)
    b["events"].append({"kind": "fault", "message": "stale"})
    assert events(a) != events(b)


@pytest.mark.slow
def test_can_demo_matches_the_sim_demo(tmp_path: Path) -> None:
    can, sim = demo("can", tmp_path, "--can-log", "bus.log"), demo("sim", tmp_path)
    assert can["backend"] == "can" and sim["backend"] == "sim"
    assert [s["designs"] for s in can["segments"]] == [s["designs"] for s in sim["segments"]]
    assert can["designs"] == sim["designs"] == ["llllll", "lnllll"]
    assert not any(e["kind"] == "fault" for e in can["events"])
    assert events(can) == events(sim), "the same joins, leaves, designs and state changes"
    timing = f"CAN run's timing {can['timing']} (deadline misses mean an overloaded machine)"
    for c, s in zip(can["segments"], sim["segments"], strict=True):
        assert c["goal"] == s["goal"]
        assert c["active_ticks"] >= s["active_ticks"] - 2, "the CAN path stayed ACTIVE (no fault)"
        # same policy, same physics, through CAN frames and emulated drives: close body velocities
        (cvx, cvy, cwz), (svx, svy, swz) = c["achieved"], s["achieved"]
        assert (cvx, cvy) == pytest.approx((svx, svy), abs=TOL_TRANSLATION), f"{c['name']}; {timing}"
        assert cwz == pytest.approx(swz, abs=TOL_YAW), f"{c['name']}; {timing}"
    assert can["metric"] == pytest.approx(sim["metric"], abs=TOL_METRIC), timing
    commands = logged_commands(tmp_path / "bus.log")
    assert commands[od.Cmd.SET_INPUT_VEL] >= 6 * 3 * 50, "a Set_Input_Vel per joint per ACTIVE tick"
    assert commands[od.Cmd.GET_ENCODER_ESTIMATES] > commands[od.Cmd.SET_INPUT_VEL], "and the feedback received"
    assert commands[od.Cmd.ESTOP] == 0


def logged_commands(path: Path) -> Counter[int]:
    """ODrive command id -> frames in a candump log (``(stamp) channel ID#DATA`` lines)."""
    counts: Counter[int] = Counter()
    for line in path.read_text().splitlines():
        frame = line.split()[2]
        counts[int(frame.split("#")[0], 16) & 0x1F] += 1
    return counts
