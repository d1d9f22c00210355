"""Rollout data sets: loading, splitting, window sampling, and a synthetic system.

The on-disk format (written by ``sim_backend.rollouts``; read here with
numpy only, no PyBullet): one ``<dir>/<design>.npz`` per design with

- ``states`` float32 [N, T+1, S]: module states concatenated in
  ``design.modules`` order (catalog layouts, world frame for the body);
- ``actions`` float32 [N, T, A]: normalised joint commands in action order;
- ``torques`` float32 [N, T, A]: measured applied torques [Nm];
- ``valid`` bool [N, T]: step t -> t+1 is usable (false after a flip);
- ``meta``: a JSON string with at least ``design`` and ``dt``
  (also per-module state slices and joint names).

:func:`synthetic_rollouts` makes data in the same format from a small
known dynamical system that couples limbs to the body through their ports,
for tests and benchmarks that must not depend on the simulator.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from modules_hw.design import Design
from modules_hw.errors import RobotdError

__all__ = ["DataError", "Rollouts", "load_rollouts", "save_rollouts", "synthetic_rollouts", "smooth_actions"]


class DataError(RobotdError, ValueError):
    """A rollout file that is missing, malformed or does not fit its design."""


@dataclass(frozen=True)
class Rollouts:
    """All rollouts of one design."""

    design: Design
    states: np.ndarray
    """float32 [N, T+1, S]."""
    actions: np.ndarray
    """float32 [N, T, A]."""
    valid: np.ndarray
    """bool [N, T]."""
    dt: float
    torques: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def num_episodes(self) -> int:
        return int(self.states.shape[0])

    def select(self, episodes: np.ndarray | slice) -> Rollouts:
        tq = None if self.torques is None else self.torques[episodes]
        return Rollouts(self.design, self.states[episodes], self.actions[episodes], self.valid[episodes],
                        self.dt, tq, self.meta)

    def split(self, val_fraction: float, seed: int = 0) -> tuple[Rollouts, Rollouts]:
        """(train, validation) by whole episodes."""
        order = np.random.default_rng(seed).permutation(self.num_episodes)
        n_val = max(1, round(val_fraction * self.num_episodes))
        return self.select(np.sort(order[n_val:])), self.select(np.sort(order[:n_val]))

    def window_starts(self, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """(episode, start step) of every window of ``horizon`` valid steps."""
        v = self.valid.astype(np.int64)
        c = np.concatenate([np.zeros((v.shape[0], 1), np.int64), np.cumsum(v, axis=1)], axis=1)
        ok = (c[:, horizon:] - c[:, :-horizon]) == horizon if horizon <= v.shape[1] else np.zeros((v.shape[0], 0))
        ep, t = np.nonzero(ok)
        return ep, t

    def windows(self, ep: np.ndarray, t: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """states [H+1, n, S] and actions [H, n, A] of the given windows."""
        steps = t[None, :] + np.arange(horizon + 1)[:, None]
        states = self.states[ep[None, :], steps]
        actions = self.actions[ep[None, :], steps[:-1]]
        return states, actions

    def sample(self, rng: np.random.Generator, horizon: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        """``n`` random windows (with replacement) of ``horizon`` valid steps."""
        ep, t = self.window_starts(horizon)
        if ep.size == 0:
            raise DataError(f"{self.design.label()}: no run of {horizon} valid steps in the data")
        pick = rng.integers(0, ep.size, size=n)
        return self.windows(ep[pick], t[pick], horizon)


def _design_dims(design: Design) -> tuple[int, int]:
    cat = design.catalog
    return sum(cat[m.type].state_dim for m in design.modules), design.num_joints


def save_rollouts(path: Path, r: Rollouts) -> None:
    """Write one design's rollouts in the on-disk format."""
    meta = {"design": r.design.label(), "dt": r.dt, **{k: v for k, v in r.meta.items() if k not in ("design", "dt")}}
    torques = np.zeros_like(r.actions) if r.torques is None else r.torques
    np.savez(path, states=r.states.astype(np.float32), actions=r.actions.astype(np.float32),
             torques=torques.astype(np.float32), valid=r.valid.astype(bool), meta=np.array(json.dumps(meta)))


def load_rollouts(directory: Path, names: list[str]) -> dict[str, Rollouts]:
    """Load ``<directory>/<name>.npz`` for each design name."""
    out = {}
    for name in names:
        path = Path(directory) / f"{name}.npz"
        if not path.is_file():
            raise DataError(f"no rollouts for design {name!r}: {path} is missing (run `robotd collect` first)")
        out[name] = _load_one(path, Design.parse(name))
    return out


def _load_one(path: Path, design: Design) -> Rollouts:
    try:
        with np.load(path, allow_pickle=False) as z:
            states, actions, valid = z["states"], z["actions"], z["valid"].astype(bool)
            torques = z["torques"] if "torques" in z.files else None
            meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
    except (OSError, KeyError, ValueError) as exc:
        raise DataError(f"{path}: not a readable rollout file ({exc})") from exc
    s_dim, a_dim = _design_dims(design)
    n, t1 = states.shape[0], states.shape[1]
    if states.shape != (n, t1, s_dim) or actions.shape != (n, t1 - 1, a_dim) or valid.shape != (n, t1 - 1):
        raise DataError(
            f"{path}: shapes states {states.shape}, actions {actions.shape}, valid {valid.shape} do not fit "
            f"design {design.label()} (state width {s_dim}, {a_dim} joints)"
        )
    if meta.get("design", design.label()) != design.label():
        raise DataError(f"{path}: holds design {meta['design']!r}, expected {design.label()!r}")
    dt = float(meta.get("dt", 1.0 / 12.0))
    return Rollouts(design, states.astype(np.float32), actions.astype(np.float32), valid, dt, torques, meta)


def smooth_actions(rng: np.random.Generator, n: int, steps: int, dim: int, knot_every: int = 10,
                   scale: float = 0.75) -> np.ndarray:
    """Random actions interpolated between knots ~ N(0, scale), clipped to [-1, 1]: [n, steps, dim]."""
    knots = rng.normal(0.0, scale, size=(n, steps // knot_every + 2, dim))
    pos = np.arange(steps) / knot_every
    i = np.floor(pos).astype(int)
    frac = (pos - i)[None, :, None]
    return np.clip(knots[:, i] * (1 - frac) + knots[:, i + 1] * frac, -1.0, 1.0).astype(np.float32)


def synthetic_rollouts(design: Design, episodes: int, steps: int, seed: int = 0, dt: float = 1.0 / 12.0
                       ) -> Rollouts:
    """Rollouts of a known system: lagged joints, a body pushed by its limbs.

    Each limb's joints follow their commands with a first-order lag; the
    body's velocity in its own frame relaxes toward a push that every limb
    exerts along its port's tangent (and a yaw moment from it), so the
    body's motion depends on which limb sits on which port.
    """
    rng = np.random.default_rng(seed)
    actions = smooth_actions(rng, episodes, steps, design.num_joints)
    s_dim, _ = _design_dims(design)
    states = np.zeros((episodes, steps + 1, s_dim), np.float32)
    layout = _layout(design)
    states[:, 0] = _initial(design, layout, rng, episodes)
    for k in range(steps):
        states[:, k + 1] = _synthetic_step(design, layout, states[:, k], actions[:, k], dt)
    valid = np.ones((episodes, steps), bool)
    meta = {"system": "synthetic", "joint_names": design.joint_names(),
            "state_slices": {m.uid: list(sl) for m, sl in zip(design.modules, layout, strict=True)}}
    return Rollouts(design, states, actions, valid, dt, None, meta)


def _layout(design: Design) -> list[tuple[int, int]]:
    out, start = [], 0
    for m in design.modules:
        d = design.catalog[m.type].state_dim
        out.append((start, start + d))
        start += d
    return out


def _initial(design: Design, layout: list[tuple[int, int]], rng: np.random.Generator, n: int) -> np.ndarray:
    s = np.zeros((n, layout[-1][1]), np.float32)
    for m, (a, _) in zip(design.modules, layout, strict=True):
        mt = design.catalog[m.type]
        if mt.floating_base:
            s[:, a + 2] = 0.2
            s[:, a + 5] = rng.uniform(-math.pi, math.pi, n)
            continue
        angles = [j for j in mt.joints if not j.continuous]
        for i, j in enumerate(angles):
            s[:, a + i] = rng.uniform(j.lower, j.upper, n) if math.isfinite(j.lower) else 0.0
    return s


def _synthetic_step(design: Design, layout: list[tuple[int, int]], s: np.ndarray, u: np.ndarray, dt: float
                    ) -> np.ndarray:
    out = s.copy()
    cat = design.catalog
    root_port = {p.index: p for p in cat[design.root.type].ports}
    push = np.zeros((s.shape[0], 3), np.float32)  # body-frame vx, vy, wz
    col = 0
    for m, (a, _) in zip(design.modules, layout, strict=True):
        mt = cat[m.type]
        if mt.floating_base:
            continue
        n_ang = sum(not j.continuous for j in mt.joints)
        vmax = np.array([j.vmax for j in mt.joints], np.float32)
        vel = 0.5 * s[:, a + n_ang : a + n_ang + mt.num_joints] + 0.5 * u[:, col : col + mt.num_joints] * vmax
        col += mt.num_joints
        out[:, a + n_ang : a + n_ang + mt.num_joints] = vel
        for i, j in enumerate(jt for jt in mt.joints if not jt.continuous):
            out[:, a + i] = np.clip(s[:, a + i] + dt * vel[:, i], j.lower, j.upper)
        if m.parent == design.root.uid and m.port in root_port:
            port = root_port[m.port]
            drive = 0.05 * vel.mean(axis=1) * (1.0 + n_ang)
            push += drive[:, None] * np.array([-math.sin(port.yaw), math.cos(port.yaw), 0.5], np.float32)
    _body_step(out, s, push, dt)
    return out


def _body_step(out: np.ndarray, s: np.ndarray, push: np.ndarray, dt: float) -> None:
    yaw = s[:, 5]
    c, si = np.cos(yaw), np.sin(yaw)
    vbx = c * s[:, 6] + si * s[:, 7]
    vby = -si * s[:, 6] + c * s[:, 7]
    vbx, vby = 0.7 * vbx + 0.3 * push[:, 0], 0.7 * vby + 0.3 * push[:, 1]
    wz = 0.7 * s[:, 11] + 0.3 * push[:, 2]
    out[:, 6], out[:, 7] = c * vbx - si * vby, si * vbx + c * vby
    out[:, 11] = wz
    out[:, 0] = s[:, 0] + dt * out[:, 6]
    out[:, 1] = s[:, 1] + dt * out[:, 7]
    out[:, 5] = np.remainder(yaw + dt * wz + math.pi, 2 * math.pi) - math.pi
    out[:, 3] = 0.9 * s[:, 3] + 0.02 * push[:, 1]
    out[:, 4] = 0.9 * s[:, 4] - 0.02 * push[:, 0]
