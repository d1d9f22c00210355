"""`robotd demo --backend can --json` walks the robot through the CAN path like the sim backend does.

Both runs unplug a module mid-run (``--hotplug``): the emulated robot loses it from the physics
and the bus, as the sim backend rebuilds its world without it.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROBOTD = [sys.executable, "-m", "robotd.cli"]


def demo(backend: str, tmp_path: Path) -> dict[str, Any]:
    out = subprocess.run(
        [*ROBOTD, "demo", "--backend", backend, "--json", "--hotplug", "--segment-seconds", "1", "--no-rerun-save"],
        capture_output=True, text=True, timeout=180, cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    summary: dict[str, Any] = json.loads(out.stdout)
    return summary


@pytest.mark.slow
def test_can_demo_matches_the_sim_demo(tmp_path: Path) -> None:
    can, sim = demo("can", tmp_path), demo("sim", tmp_path)
    assert can["backend"] == "can" and sim["backend"] == "sim"
    assert [s["designs"] for s in can["segments"]] == [s["designs"] for s in sim["segments"]]
    assert can["designs"] == sim["designs"] == ["llllll", "lnllll"]
    for c, s in zip(can["segments"], sim["segments"], strict=True):
        assert c["active_ticks"] >= s["active_ticks"] - 2, "the CAN path stayed ACTIVE (no fault)"
        # same policy, same physics, through CAN frames and emulated drives: close body velocities
        assert c["achieved"] == pytest.approx(s["achieved"], abs=0.12), c["name"]
    assert can["metric"] == pytest.approx(sim["metric"], abs=0.1)
    assert not any(e["kind"] == "fault" for e in can["events"])
