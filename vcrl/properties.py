"""The task property, kept apart from the model (as in Storm and PRISM: model, property, engine).

The high-level model says what the subsystems do; the property says what the
composition must achieve; synthesis takes both.  The paper's task is a
reachability property: P^{s_0}(<> F_targ) >= 1 - delta (Section 3.3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Reach:
    """Reach the target from the initial state with probability at least `threshold` (= 1 - delta)."""

    threshold: float

    def __post_init__(self):
        t = self.threshold
        if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t) or not 0.0 <= t <= 1.0:
            raise ValueError(f"a reach threshold must lie in [0, 1], got {t!r}")

    @classmethod
    def from_delta(cls, delta: float) -> Reach:
        """P(<> F_targ) >= 1 - delta."""
        if isinstance(delta, bool) or not isinstance(delta, int | float) or not 0.0 <= delta <= 1.0:
            raise ValueError(f"delta must lie in [0, 1], got {delta!r}")
        return cls(1.0 - float(delta))

    @property
    def delta(self) -> float:
        return 1.0 - self.threshold

    def __str__(self) -> str:
        return f'P>={self.threshold:.10g} [F "target"]'
