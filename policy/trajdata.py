"""Trajectory-optimisation data of one design: MPC runs executed in simulation.

Stored like random rollouts (``sim_backend.rollouts``, format
``robotd-rollouts`` version 1: ``states``, ``actions``, ``torques``,
``valid``, ``meta``) with one more array, ``goals`` [N, 3] (the run's goal
velocity vx, vy [m/s], wz [rad/s] in the body's yaw frame), so the model
refit reads them with the same loader as the random data.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from modules_hw.design import Design
from policy.rundir import atomic_path

if TYPE_CHECKING:
    from sim_backend.env import SimConfig

__all__ = ["TrajData", "save_trajdata", "load_trajdata", "TRAJ_FORMAT"]

TRAJ_FORMAT = ("robotd-rollouts", 1)
"""(format, version) of the files (the rollout format plus ``goals``)."""


@dataclass(frozen=True)
class TrajData:
    """MPC runs of one design (see the module docstring)."""

    design: Design
    states: np.ndarray
    """[N, T+1, S] flat module states (catalog layout, design order), world frame."""
    actions: np.ndarray
    """[N, T, A] executed actions u in [-1, 1] (joint order)."""
    torques: np.ndarray
    """[N, T, A] applied joint torques [Nm] during each step."""
    valid: np.ndarray
    """[N, T] step t ended upright."""
    goals: np.ndarray
    """[N, 3] goal velocity per run (yaw frame)."""
    dt: float = 1.0 / 12.0
    """Control period [s]."""

    def __len__(self) -> int:
        return int(self.states.shape[0])

    def effort(self) -> np.ndarray:
        """Effort limit per joint [Nm] (joint order)."""
        return np.array([j.effort for m in self.design.modules for j in self.design.catalog[m.type].joints])

    @staticmethod
    def concat(parts: list[TrajData]) -> TrajData:
        """Runs of one design from several batches (same horizon)."""
        if not parts:
            raise ValueError("nothing to concatenate")
        cat = lambda name: np.concatenate([getattr(p, name) for p in parts])  # noqa: E731
        return TrajData(parts[0].design, cat("states"), cat("actions"), cat("torques"), cat("valid"),
                        cat("goals"), parts[0].dt)


def _meta(data: TrajData, source: str, sim: SimConfig | None) -> dict[str, Any]:
    d = data.design
    joints = [j for m in d.modules for j in d.catalog[m.type].joints]
    modules, start = [], 0
    for m in d.modules:
        t = d.catalog[m.type]
        modules.append({"uid": m.uid, "type": m.type, "slice": [start, start + t.state_dim],
                        "fields": list(t.state_fields)})
        start += t.state_dim
    return {
        "format": TRAJ_FORMAT[0], "version": TRAJ_FORMAT[1], "design": d.label(), "design_tree": d.to_tree(),
        "modules": modules, "joint_names": d.joint_names(), "vmax": [j.vmax for j in joints],
        "effort": [j.effort for j in joints], "dt": data.dt, "T": int(data.actions.shape[1]),
        "start_noise": False, "catalog": d.catalog.to_json(), "source": source,
        **({"sim": asdict(sim)} if sim is not None else {}),
    }


def save_trajdata(data: TrajData, path: Path, source: str = "trajopt", sim: SimConfig | None = None) -> Path:
    """Write atomically (uncompressed npz, no pickle). ``source``: what made the runs (meta ``source``);
    ``sim``: the simulated world they ran in, recorded in the meta as the random rollouts record it, so
    a model fit refuses them in a run of another world."""
    arrays = {
        "states": data.states.astype(np.float32), "actions": data.actions.astype(np.float32),
        "torques": data.torques.astype(np.float32), "valid": data.valid.astype(bool),
        "goals": data.goals.astype(np.float32), "meta": np.array(json.dumps(_meta(data, source, sim))),
    }
    with atomic_path(Path(path)) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]
    return Path(path)


def load_trajdata(path: Path) -> TrajData:
    with np.load(Path(path), allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        if (meta.get("format"), meta.get("version")) != TRAJ_FORMAT or "goals" not in z.files:
            raise ValueError(f"{path}: not a trajectory-optimisation data file of this version")
        return TrajData(Design.from_json(meta["design_tree"]), z["states"].astype(np.float64),
                        z["actions"].astype(np.float64), z["torques"].astype(np.float64), z["valid"],
                        z["goals"].astype(np.float64), float(meta["dt"]))
