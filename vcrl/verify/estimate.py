"""Certified estimates of subtask success from rollouts: Clopper-Pearson lower bounds.

Theorem 1 needs p_c <= sigma_c(s) at *every* entry state s, so a finite entry
set is estimated state by state and the subsystem's bound is the smallest
per-state bound, not a bound on the uniform average (the paper's estimate).

Confidence is split by a union bound (Bonferroni), documented here once:
- a task-level confidence 1 - alpha is split evenly across the N subsystems of
  the spec: each subsystem's estimate holds with confidence 1 - alpha / N
  (`subsystem_confidence`), so all estimates hold together with 1 - alpha and
  the HLM value computed from them lower-bounds every meta-policy's success;
- within a subsystem no further split is needed for the infimum: with s* an
  entry state attaining inf_s sigma_c(s), P(min_s L_s > sigma_c(s*)) <=
  P(L_{s*} > sigma_c(s*)) <= alpha / N, so each per-state one-sided
  Clopper-Pearson bound L_s uses the subsystem's confidence 1 - alpha / N and
  the subsystem's bound is min_s L_s.
Each estimate uses fresh rollouts, so a bound is valid, on its own, for the
policy it was computed for.  A loop that re-estimates and stops when a bound
clears a threshold looks at its data many times, so the ICRL loop certifies
only through `vcrl.verify.certify` (alpha spent across attempts, fresh
rollouts each); its working estimates here decide what to train.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import beta


def clopper_pearson_lower(successes, trials, confidence: float):
    """One-sided lower bound L with P(p >= L) >= confidence for k successes in n Bernoulli(p) trials."""
    k, n = np.asarray(successes), np.asarray(trials)
    if np.any(n <= 0) or np.any((k < 0) | (k > n)):
        raise ValueError("need 0 <= successes <= trials and trials > 0")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    lower = np.where(k > 0, beta.ppf(1.0 - confidence, np.maximum(k, 1), n - k + 1), 0.0)
    return float(lower) if lower.ndim == 0 else lower


def clopper_pearson_upper(successes, trials, confidence: float):
    """One-sided upper bound U with P(p <= U) >= confidence."""
    k, n = np.asarray(successes), np.asarray(trials)
    return (
        1.0 - np.asarray(clopper_pearson_lower(n - k, n, confidence))
        if np.ndim(k)
        else 1.0 - clopper_pearson_lower(n - k, n, confidence)
    )


def subsystem_confidence(task_confidence: float, n_subsystems: int) -> float:
    """Confidence of each subsystem's estimate so that all N hold together with `task_confidence`."""
    return 1.0 - (1.0 - task_confidence) / max(1, n_subsystems)


@dataclass(frozen=True)
class Estimate:
    """Rollout estimate of a subsystem: point estimates and a certified lower bound on inf_s sigma_c(s).

    `mean` is the paper's estimate (successes over all rollouts from entry
    states drawn uniformly); `worst_mean` the smallest per-state frequency;
    `lower_bound` the smallest per-state Clopper-Pearson bound, a lower bound
    on inf_s sigma_c(s) with probability >= `confidence`.
    """

    mean: float
    worst_mean: float
    lower_bound: float
    confidence: float
    rollouts: int
    steps: int
    successes: tuple[int, ...]
    trials: tuple[int, ...]

    def to_dict(self) -> dict:
        return {
            "mean": self.mean,
            "worst_mean": self.worst_mean,
            "lower_bound": self.lower_bound,
            "confidence": self.confidence,
            "rollouts": self.rollouts,
            "steps": self.steps,
        }


def estimate_from_counts(successes, trials, confidence: float, steps: int = 0) -> Estimate:
    """Combine per-entry-state counts into an Estimate whose bound covers inf_s sigma_c(s) (see above)."""
    k = np.asarray(successes, dtype=np.int64)
    n = np.asarray(trials, dtype=np.int64)
    lower = np.atleast_1d(clopper_pearson_lower(k, n, confidence))
    return Estimate(
        mean=float(k.sum() / n.sum()),
        worst_mean=float(np.min(k / n)),
        lower_bound=float(lower.min()),
        confidence=float(confidence),
        rollouts=int(n.sum()),
        steps=int(steps),
        successes=tuple(int(x) for x in k),
        trials=tuple(int(x) for x in n),
    )


def split_rollouts(total: int, n_states: int) -> int:
    """Rollouts per entry state so that every state gets at least one and the total is at least `total`."""
    return max(1, -(-int(total) // max(1, n_states)))
