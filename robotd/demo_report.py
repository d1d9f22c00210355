"""The demo's summary: commanded vs achieved body velocity and the velocity-matching metric.

Per goal segment the body states of the ticks the robot was ACTIVE give
the achieved displacement per 10-step window (:mod:`policy.evaluate`, the
paper's metric); the achieved velocity is the mean window displacement
divided by the window's duration, in the yaw frame at each window's start.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from policy.evaluate import WINDOW, velocity_matching, window_displacements
from policy.goals import TEST_GOAL_NAMES
from robotd.control import State, TickRecord

if TYPE_CHECKING:
    from robotd.daemon import Daemon
    from robotd.demo import DemoSettings, ExternalGoals, ScriptedGoals
    from robotd.policy_source import PolicySource

__all__ = ["SegmentLog", "summarise", "format_table"]


@dataclass
class SegmentLog:
    """Body states and designs per goal segment (ACTIVE ticks only)."""

    states: dict[int, list[np.ndarray]] = field(default_factory=dict)
    designs: dict[int, list[str]] = field(default_factory=dict)
    ticks: int = 0

    def add(self, tick: int, segment: int | None, record: TickRecord) -> None:
        self.ticks += 1
        if segment is None or record.state != State.ACTIVE or record.feedback is None:
            return
        base = record.feedback.base_state
        if base is not None:
            self.states.setdefault(segment, []).append(np.asarray(base, float).copy())
        label = record.design.label() if record.design else "?"
        seen = self.designs.setdefault(segment, [])
        if label not in seen:
            seen.append(label)


def _segment(log: SegmentLog, k: int, goal: np.ndarray, dt: float) -> dict[str, Any]:
    states = np.array(log.states.get(k, []))
    out: dict[str, Any] = {
        "name": TEST_GOAL_NAMES[k] if k < len(TEST_GOAL_NAMES) else f"goal{k}",
        "goal": [round(float(x), 4) for x in goal],
        "designs": log.designs.get(k, []),
        "active_ticks": len(states),
        "achieved": None,
        "metric": None,
    }
    if len(states) > WINDOW:
        achieved = window_displacements(states).mean(axis=0) / (WINDOW * dt)
        out["achieved"] = [round(float(x), 4) for x in achieved]
        out["metric"] = round(velocity_matching(states, goal, dt), 4)
    return out


def summarise(
    log: SegmentLog,
    goals: ScriptedGoals | ExternalGoals,
    velocities: np.ndarray,
    dt: float,
    daemon: Daemon,
    policy: PolicySource,
    settings: DemoSettings,
) -> dict[str, Any]:
    """The JSON-able summary of a demo run."""
    segments = [_segment(log, k, velocities[k], dt) for k in range(len(velocities))]
    scores = [s["metric"] for s in segments if s["metric"] is not None]
    designs: list[str] = []
    for s in segments:
        designs += [d for d in s["designs"] if d not in designs]
    return {
        "design": settings.design,
        "designs": designs,
        "backend": settings.backend,
        "world": settings.sim.describe() if settings.sim is not None and settings.backend != "fake" else None,
        "goals": "gamepad" if settings.gamepad else "scripted",
        "policy": policy.description,
        "heading_hold": hold.gain if (hold := daemon.controller.heading_hold) is not None else 0.0,
        "heading_turn_cap": hold.turn_cap if hold is not None else None,
        "dt": dt,
        "ticks": log.ticks,
        "segments": segments,
        "metric": round(float(np.mean(scores)), 4) if scores else None,
        "metric_definition": "policy.evaluate.velocity_matching (10-step windows, weights 110/110/25)",
        "events": [{"kind": e.kind, "level": e.level, "message": e.message} for e in daemon.events],
        "timing": daemon.controller.timing.summary(),
        "telemetry_drops": daemon.telemetry.drops if daemon.telemetry else 0,
        "recording": str(settings.telemetry.save) if settings.telemetry.save else None,
    }


def format_table(summary: dict[str, Any]) -> str:
    """A plain-text table of commanded vs achieved velocity per segment, and the metric."""
    head = f"{'goal':<6} {'commanded vx vy wz':>24}  {'achieved vx vy wz':>24}  {'V':>7}  design"
    lines = [head, "-" * len(head)]
    for s in summary["segments"]:
        cmd = " ".join(f"{x:+7.3f}" for x in s["goal"])
        ach = " ".join(f"{x:+7.3f}" for x in s["achieved"]) if s["achieved"] else f"{'n/a':>23}"
        metric = f"{s['metric']:+7.3f}" if s["metric"] is not None else f"{'n/a':>7}"
        lines.append(f"{s['name']:<6} {cmd:>24}  {ach:>24}  {metric}  {','.join(s['designs'])}")
    overall = summary["metric"]
    lines.append(f"velocity-matching metric (mean of segments): {overall:+.3f}" if overall is not None
                 else "velocity-matching metric: n/a (no body states from this backend)")
    return "\n".join(lines)
