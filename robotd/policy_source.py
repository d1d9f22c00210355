"""Where the control loop gets its policy: one set of weights, one instance per design.

:class:`PolicySource` is what the control loop needs from a checkpoint: the
control period, the goal limits, and :meth:`PolicySource.for_design`,
which builds the policy for a discovered design from the same weights
(zero-shot for designs never trained on) or refuses with a
:class:`~robotd.errors.CheckpointError` naming the missing module type.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

import numpy as np

from modules_hw.design import Design
from modules_hw.errors import RobotdError
from policy.goals import DEFAULT_LIMITS, GoalLimits

try:
    from policy.checkpoint import CheckpointError  # type: ignore[import-not-found,unused-ignore]
except ImportError:  # pragma: no cover - until the checkpoint module exists

    class CheckpointError(RobotdError):  # type: ignore[no-redef]
        """A checkpoint that is corrupt, incomplete or does not fit the design."""

__all__ = ["CheckpointError", "DesignPolicy", "PolicySource", "GnnPolicySource", "load_policy_source", "SHIPPED_POLICY"]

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


class _GnnDesignPolicy:
    def __init__(self, net: object, design: Design) -> None:
        import torch

        from policy.policy_net import PolicyLayout

        self._torch = torch
        self._net = net
        self._design = design
        self._layout = PolicyLayout.of(design)
        dims = [2 * design.catalog[m.type].num_joints for m in design.modules]
        self._splits = np.cumsum(dims)[:-1]

    def __call__(self, inputs: Sequence[np.ndarray]) -> list[np.ndarray]:
        from policy.policy_net import policy_forward

        flat = np.concatenate([np.asarray(x, np.float32) for x in inputs])[None, :]
        with self._torch.inference_mode():
            mean, _ = policy_forward(self._net, [self._design], [self._torch.from_numpy(flat)])[0]  # type: ignore[arg-type]
        return list(np.split(mean[0].numpy().astype(float), self._splits))


class GnnPolicySource:
    """A modular GNN policy held in memory (weights shared by every design)."""

    def __init__(self, net: object, limits: GoalLimits, description: str) -> None:
        self._net = net
        self._limits = limits
        self._description = description

    @property
    def dt(self) -> float:
        return self._limits.dt

    @property
    def limits(self) -> GoalLimits:
        return self._limits

    @property
    def description(self) -> str:
        return self._description

    def for_design(self, design: Design) -> DesignPolicy:
        known = set(getattr(self._net, "in_dims", {}))
        for m in design.modules:
            if known and m.type not in known:
                raise CheckpointError(
                    f"the policy has no networks for module type {m.type!r} (module {m.uid!r}); "
                    f"it knows {', '.join(sorted(known))}: train a checkpoint that includes it"
                )
        return _GnnDesignPolicy(self._net, design)

    @classmethod
    def fresh(cls, seed: int = 0) -> GnnPolicySource:
        """A freshly initialised (untrained) policy of the paper's sizes."""
        import torch

        from modules_hw.catalog import DEFAULT_CATALOG
        from policy.gnn import GNNConfig
        from policy.policy_net import build_policy

        torch.manual_seed(seed)
        net = build_policy(DEFAULT_CATALOG, GNNConfig(hidden=250)).eval()
        return cls(net, DEFAULT_LIMITS, "freshly initialised policy (UNTRAINED: the robot will not walk)")


def load_policy_source(path: Path | None) -> PolicySource:
    """The checkpoint at ``path``; else the shipped policy; else a fresh one with a loud warning."""
    if path is None and SHIPPED_POLICY.exists():
        path = SHIPPED_POLICY
    if path is None:
        log.warning("NO TRAINED POLICY: robotd/assets/policy is missing; using a freshly initialised policy")
        return GnnPolicySource.fresh()
    if not Path(path).exists():
        raise CheckpointError(f"policy checkpoint {path} does not exist; give --policy PATH or train one")
    return _from_checkpoint(Path(path))


def _from_checkpoint(path: Path) -> PolicySource:
    try:
        from policy.runtime import PolicyRunner  # type: ignore[import-not-found]
    except ImportError as exc:
        raise CheckpointError(f"cannot load {path}: the checkpoint loader is not installed ({exc})") from exc
    runner = PolicyRunner.from_checkpoint(path)
    return GnnPolicySource(runner.net, runner.limits, f"policy {path}")
