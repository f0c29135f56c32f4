"""ICRL's loop parameters (defaults: the paper's, except the schedule and the rollout checks)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from vcrl.fields import from_mapping
from vcrl.icrl.schedule import SCHEDULES
from vcrl.synthesis import SOLVERS

ROLLOUT_CHECKS = ("every", "changes")


@dataclass(frozen=True)
class ICRLConfig:
    """Loop parameters.  The paper's N_train 50k, N_max 500k and delta from the task (0.05); `schedule: paper` and
    `rollout_checks: every` give Algorithm 1 exactly, and the defaults (adaptive, changes) reach the same
    guarantees in fewer steps (benchmarks/results/schedule*.md)."""

    n_train: int = 50_000
    n_max: int = 500_000
    budget: int | None = None  # global training steps; None means 12 * n_max
    delta: float | None = None  # None: the task's delta
    rollouts: int = 300  # composite evaluation per iteration
    estimate_rollouts: int = 300  # per subsystem estimate
    confidence: float = 0.95  # task-level confidence of rollout bounds (split by a union bound)
    estimator: str = "exact"  # "exact" (tabular) or "rollouts" (statistical; certified on fresh rollouts)
    capability_bounds: bool = True  # hard caps inf sigma*_c where the backend knows them
    solver: str = "exact"
    seed: int = 0
    # rollouts mode: the loop plans with (worst entry state's rollout mean - certify_margin) and certifies a route
    # when those values meet 1 - delta; each attempt draws enough fresh rollouts to pass with probability >= 0.9
    # when every route subsystem exceeds its certification requirement by certify_margin (vcrl.verify.certify)
    certify_margin: float = 0.005
    max_certifications: int = 20  # attempts before the run ends budget_exhausted
    # what the decomposition may ask for (vcrl.icrl.schedule): adaptive (the default: headroom and stall), paper
    # (Algorithm 1), headroom, stall or optimism
    schedule: str = "adaptive"
    headroom: float = 2.0  # headroom, adaptive: p_c <= 1 - (1 + headroom) (1 - sigma*_c)
    stall_trainings: int = 2  # stall, adaptive: converged when the last this many trainings (optimism: gain window)
    stall_epsilon: float = 0.01  # ... raised the value by less than this
    # exact estimator only: which rollouts are drawn (they inform, they certify nothing there).  "every": the
    # paper's, a rollout estimate per training and a composite check per iteration; "changes": the subsystem's
    # point estimate is its exact mean over entry states, and the composite check runs on the first iteration,
    # when the route changes, at a cap and on the last iteration (vcrl.icrl.loop.ICRL._evaluate)
    rollout_checks: str = "changes"
    # subsystems trained (and re-estimated) together in each iteration, the largest gaps first: 1 is Algorithm 1's
    # one per iteration; more lets an executor run them in parallel (vcrl.icrl.executor)
    batch: int = 1

    def __post_init__(self):
        for name in ("n_train", "n_max", "rollouts", "estimate_rollouts", "batch"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if self.budget is not None and (
            isinstance(self.budget, bool) or not isinstance(self.budget, int) or self.budget <= 0
        ):
            raise ValueError(f"budget must be a positive integer, got {self.budget!r}")
        if self.delta is not None and not (isinstance(self.delta, int | float) and 0.0 <= self.delta <= 1.0):
            raise ValueError(f"delta must lie in [0, 1], got {self.delta!r}")
        if not (isinstance(self.confidence, float) and 0.0 < self.confidence < 1.0):
            raise ValueError(f"confidence must lie in (0, 1), got {self.confidence!r}")
        if self.estimator not in ("exact", "rollouts"):
            raise ValueError(f"estimator must be 'exact' or 'rollouts', got {self.estimator!r}")
        if not isinstance(self.capability_bounds, bool):
            raise ValueError(f"capability_bounds must be true or false, got {self.capability_bounds!r}")
        if not isinstance(self.solver, str) or self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {self.solver!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        m = self.certify_margin
        if isinstance(m, bool) or not isinstance(m, int | float) or not 0.0 < m < 1.0:
            raise ValueError(f"certify_margin must lie in (0, 1), got {m!r}")
        k = self.max_certifications
        if isinstance(k, bool) or not isinstance(k, int) or k <= 0:
            raise ValueError(f"max_certifications must be a positive integer, got {k!r}")
        if self.rollout_checks not in ROLLOUT_CHECKS:
            raise ValueError(f"rollout_checks must be one of {', '.join(ROLLOUT_CHECKS)}, got {self.rollout_checks!r}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {', '.join(SCHEDULES)}, got {self.schedule!r}")
        h = self.headroom
        if isinstance(h, bool) or not isinstance(h, int | float) or not math.isfinite(h) or h < 0.0:
            raise ValueError(f"headroom must be a number >= 0, got {h!r}")
        t = self.stall_trainings
        if isinstance(t, bool) or not isinstance(t, int) or t <= 0:
            raise ValueError(f"stall_trainings must be a positive integer, got {t!r}")
        e = self.stall_epsilon
        if isinstance(e, bool) or not isinstance(e, int | float) or not 0.0 < e < 1.0:
            raise ValueError(f"stall_epsilon must lie in (0, 1), got {e!r}")

    @property
    def alpha(self) -> float:
        """The error probability the whole run's statistical guarantee may spend: 1 - confidence."""
        return 1.0 - self.confidence

    @property
    def total_budget(self) -> int:
        return self.budget if self.budget is not None else 12 * self.n_max

    @classmethod
    def from_dict(cls, data: dict) -> ICRLConfig:
        return from_mapping(cls, data, "loop parameters")
