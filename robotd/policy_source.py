"""Where the control loop gets its policy: one set of weights, one instance per design.

:class:`PolicySource` is what the control loop needs from a checkpoint: the
control period, the goal limits, and :meth:`PolicySource.for_design`,
which builds the policy for a discovered design from the same weights
(zero-shot for designs never trained on) or refuses with a
:class:`~robotd.errors.CheckpointError` naming the missing module type.
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from modules_hw.design import Design
from policy.checkpoint import CheckpointError, fresh_policy_checkpoint
from policy.goals import GoalLimits
from policy.runtime import PolicyRunner

if TYPE_CHECKING:
    from sim_backend.env import SimConfig

__all__ = [
    "CheckpointError", "DesignPolicy", "PolicySource", "RunnerPolicySource", "GnnPolicySource",
    "load_policy_source", "training_world", "SHIPPED_POLICY",
]

log = logging.getLogger(__name__)

SHIPPED_POLICY = Path(__file__).parent / "assets" / "policy"
"""Where the trained policy that ships with the package lives."""


class DesignPolicy(Protocol):
    """The policy instantiated for one design."""

    def __call__(self, inputs: Sequence[np.ndarray]) -> list[np.ndarray]:
        """Per-module policy inputs (design order) -> per-module normalised outputs (mean)."""
        ...


class PolicySource(Protocol):
    """A loaded checkpoint, seen from the daemon."""

    @property
    def dt(self) -> float:
        """Control period the policy was trained at [s]."""
        ...

    @property
    def limits(self) -> GoalLimits:
        """Goal limits (speed, yaw rate) and the goal horizon."""
        ...

    @property
    def description(self) -> str:
        """One line saying what was loaded (path, trained or fresh)."""
        ...

    def for_design(self, design: Design) -> DesignPolicy:
        """The policy for ``design``; CheckpointError when a module type is unknown to it."""
        ...


class RunnerPolicySource:
    """A checkpoint loaded into a :class:`policy.runtime.PolicyRunner` (weights shared by every design)."""

    def __init__(self, runner: PolicyRunner, description: str) -> None:
        self._runner = runner
        self._description = description

    @property
    def dt(self) -> float:
        return self._runner.dt

    @property
    def limits(self) -> GoalLimits:
        return self._runner.limits

    @property
    def description(self) -> str:
        return self._description

    @property
    def trained(self) -> bool:
        return bool(self._runner.manifest.get("trained", True))

    @property
    def manifest(self) -> dict[str, Any]:
        """The checkpoint's manifest."""
        return self._runner.manifest

    @property
    def heading_hold(self) -> float:
        """The checkpoint's heading-hold gain [1/s] (``inference.heading_hold``; 0: off)."""
        return self._runner.heading_hold

    @property
    def heading_turn_cap(self) -> float | None:
        """The checkpoint's heading-hold turn cap [rad/s] (``inference.heading_turn_cap``; None: none)."""
        return self._runner.heading_turn_cap

    @property
    def heading_turn_cap_min_legs(self) -> int:
        """The checkpoint's cap applies on designs with at least this many legs
        (``inference.heading_turn_cap_min_legs``; 0: on every design)."""
        return self._runner.heading_turn_cap_min_legs

    def heading_turn_cap_for(self, design: Design) -> float | None:
        """The checkpoint's turn cap on ``design`` [rad/s] (None: none; :meth:`PolicyRunner.turn_cap_for`)."""
        return self._runner.turn_cap_for(design)

    def for_design(self, design: Design) -> DesignPolicy:
        return self._runner.for_design(design).act

    @classmethod
    def load(cls, path: Path) -> RunnerPolicySource:
        runner = PolicyRunner.from_checkpoint(path)
        trained = bool(runner.manifest.get("trained", True))
        return cls(runner, f"policy {path}" + ("" if trained else " (UNTRAINED: the robot will not walk)"))

    @classmethod
    def fresh(cls, seed: int = 0) -> RunnerPolicySource:
        """A freshly initialised (untrained) policy of the paper's sizes."""
        with tempfile.TemporaryDirectory(prefix="robotd-fresh-policy-") as tmp:
            path = fresh_policy_checkpoint(Path(tmp) / "policy", seed=seed)
            runner = PolicyRunner.from_checkpoint(path)
        return cls(runner, "freshly initialised policy (UNTRAINED: the robot will not walk)")


GnnPolicySource = RunnerPolicySource
"""Older name of :class:`RunnerPolicySource`."""


def training_world(policy: PolicySource) -> SimConfig:
    """The simulated world ``policy`` was trained in (its manifest's ``train_config.sim``; rigid contacts for a
    source without a manifest or a checkpoint that records none). Simulated robots driven by it use this world."""
    from policy.mbrl_config import TrainConfigError, sim_of_manifest

    try:
        return sim_of_manifest(getattr(policy, "manifest", None) or {})
    except TrainConfigError as exc:
        raise CheckpointError(f"{policy.description}: {exc}") from exc


def load_policy_source(path: Path | None) -> PolicySource:
    """The checkpoint at ``path``; else the shipped policy; else a fresh one with a loud warning."""
    if path is None and SHIPPED_POLICY.exists():
        path = SHIPPED_POLICY
    if path is None:
        log.warning("NO TRAINED POLICY: robotd/assets/policy is missing; using a freshly initialised policy")
        return RunnerPolicySource.fresh()
    if not Path(path).exists():
        raise CheckpointError(f"policy checkpoint {path} does not exist; give --policy PATH or train one")
    return RunnerPolicySource.load(Path(path))
