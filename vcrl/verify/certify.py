"""Statistical certificates that hold under adaptive stopping: alpha spent across attempts, fresh rollouts each.

The ICRL loop looks at its data many times (it re-estimates, picks routes,
stops when a bound clears 1 - delta), so no working estimate may grant a
guarantee.  A guarantee comes only from a *certification attempt*:

1. the policies are frozen and the route is fixed from the working estimates,
   before the attempt's rollouts are drawn;
2. attempt j spends alpha_j = alpha * 6 / (pi^2 j^2), so sum_j alpha_j <= alpha
   over any number of attempts (the Basel sum, pi^2 / 6);
3. alpha_j is split evenly over the k subsystems the attempt certifies (a union
   bound); each gets one-sided Clopper-Pearson bounds at 1 - alpha_j / k from
   rollouts at each of its entry states, and its bound is their minimum (no
   further split is needed for the infimum, see `vcrl.verify.estimate`);
4. the verdict uses only the attempt's own bounds: the HLM value with those
   bounds on the route (0 elsewhere) must reach the threshold.

Then P(some attempt passes with a bound above the truth) <= sum_j alpha_j <=
alpha, whatever the loop did before or between attempts: every `satisfied`
holds with confidence 1 - alpha.  A failed attempt's alpha is spent.

The number of rollouts follows one documented rule (`rollouts_to_certify`):
with n rollouts per entry state, if every route subsystem's success exceeds
its certification requirement r_c by `margin` at every entry state, all its
bounds reach r_c -- and so the attempt passes, since prod r_c >= 1 - delta --
with probability >= `power` (0.9).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import beta, binom

from vcrl.verify.estimate import clopper_pearson_lower

#: The pass probability the rollout rule is sized for.
CERTIFY_POWER = 0.9
#: More rollouts than this per entry state are never drawn (a requirement of 1 cannot be certified).
MAX_ROLLOUTS = 1_000_000


def attempt_alpha(alpha: float, attempt: int) -> float:
    """alpha_j = alpha * 6 / (pi^2 j^2) for attempt j = 1, 2, ...: the shares sum to alpha."""
    if attempt < 1:
        raise ValueError(f"attempts are numbered from 1, got {attempt}")
    return alpha * 6.0 / (math.pi**2 * attempt**2)


def _min_successes(n: int, requirement: float, alpha: float) -> int | None:
    """The fewest successes out of n whose one-sided CP bound at 1 - alpha reaches `requirement`
    (the bound increases with the successes, so bisect); None when even n out of n does not."""

    def bound(k: int) -> float:
        return float(beta.ppf(alpha, k, n - k + 1)) if k > 0 else 0.0

    if bound(n) < requirement:
        return None
    lo, hi = 0, n  # bound(lo) < requirement <= bound(hi)
    if requirement <= 0.0:
        return 0
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if bound(mid) >= requirement:
            hi = mid
        else:
            lo = mid
    return hi


def _pass_probability(n: int, requirement: float, q: float, alpha: float) -> float:
    """P(CP lower bound at 1 - alpha from Binomial(n, q) successes >= requirement)."""
    k = _min_successes(n, requirement, alpha)
    return 0.0 if k is None else float(binom.sf(k - 1, n, q))


def rollouts_to_certify(requirement: float, margin: float, alpha: float, power: float) -> int:
    """The smallest n (found by bisection) such that n rollouts from an entry state whose success is at
    least requirement + margin give a one-sided Clopper-Pearson bound at 1 - alpha of at least
    `requirement` with probability >= `power`; MAX_ROLLOUTS when no n up to it does."""
    if not 0.0 <= requirement <= 1.0 or margin <= 0 or not 0 < alpha < 1 or not 0 < power < 1:
        raise ValueError("need 0 <= requirement <= 1, margin > 0, 0 < alpha < 1 and 0 < power < 1")
    if requirement <= 0.0:
        return 1
    q = min(1.0, requirement + margin)
    lo, hi = 0, 1
    while _pass_probability(hi, requirement, q, alpha) < power:
        lo, hi = hi, hi * 2
        if hi >= MAX_ROLLOUTS:
            return MAX_ROLLOUTS
    while hi - lo > 1:  # f(lo) < power <= f(hi)
        mid = (lo + hi) // 2
        if _pass_probability(mid, requirement, q, alpha) >= power:
            hi = mid
        else:
            lo = mid
    return hi


@dataclass(frozen=True)
class SubsystemCertificate:
    """One subsystem's part of an attempt: per-entry-state counts and the bound they give."""

    successes: tuple[int, ...]
    trials: tuple[int, ...]
    confidence: float  # of each per-state bound: 1 - alpha_j / k
    requirement: float  # what the rollout count was sized for (not used by the verdict)

    @property
    def bound(self) -> float:
        """min over entry states of the one-sided Clopper-Pearson bound: a bound on inf_s sigma_c(s)."""
        return float(
            np.min(clopper_pearson_lower(np.asarray(self.successes), np.asarray(self.trials), self.confidence))
        )

    def to_dict(self) -> dict:
        return {
            "successes": list(self.successes),
            "trials": list(self.trials),
            "confidence": self.confidence,
            "requirement": self.requirement,
            "bound": self.bound,
        }

    @classmethod
    def from_dict(cls, d: dict) -> SubsystemCertificate:
        return cls(
            tuple(int(x) for x in d["successes"]),
            tuple(int(x) for x in d["trials"]),
            float(d["confidence"]),
            float(d["requirement"]),
        )
