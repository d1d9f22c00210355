"""Tick timing statistics: work time percentiles and deadline misses."""

from __future__ import annotations

from collections import deque

import numpy as np

__all__ = ["TimingStats"]


class TimingStats:
    """Rolling tick statistics against a control period.

    A tick misses its deadline when it starts more than half a period late
    or its work takes longer than the period.
    """

    def __init__(self, period: float, window: int = 2000) -> None:
        self.period = period
        self.ticks = 0
        self.misses = 0
        self._work: deque[float] = deque(maxlen=window)
        self._late: deque[float] = deque(maxlen=window)

    def record(self, work: float, lateness: float = 0.0) -> bool:
        """Add one tick; return True when it missed its deadline."""
        self.ticks += 1
        self._work.append(work)
        self._late.append(lateness)
        missed = lateness > 0.5 * self.period or work > self.period
        self.misses += missed
        return missed

    def percentile(self, q: float) -> float:
        """Work time percentile ``q`` (0-100) over the window [s]; 0 before any tick."""
        return float(np.percentile(np.fromiter(self._work, float), q)) if self._work else 0.0

    def summary(self) -> dict[str, float]:
        late = np.fromiter(self._late, float) if self._late else np.zeros(1)
        return {
            "ticks": float(self.ticks),
            "deadline_misses": float(self.misses),
            "work_p50_ms": 1e3 * self.percentile(50),
            "work_p99_ms": 1e3 * self.percentile(99),
            "late_p99_ms": 1e3 * float(np.percentile(late, 99)),
        }
