"""Random task specifications for tests and benchmarks.

Locations 0..m-1 stand for rooms; location i holds 1-3 environment states
(i, j).  A spine of subsystems leads from each location a few locations on,
so some route always exists.  Each other subsystem's entry set is one location's states, sometimes two
locations' (so it is available in several HLM classes), and its exit set is a
whole later location, an earlier one (a cycle), a fresh state in no entry set
(an exit into the failure class), or the target.  Sets made of whole locations
keep every collection composable.
"""

from __future__ import annotations

import numpy as np

from vcrl.spec import Spec, Subsystem, Task, validate

TARGET = frozenset({("goal", 0), ("goal", 1)})


def random_spec(
    n_subsystems: int,
    seed: int = 0,
    *,
    delta: float | None = None,
    p_estimate: float = 0.6,
    p_converged: float = 0.3,
    p_back: float = 0.1,
    p_dead: float = 0.05,
    p_shared: float = 0.1,
    estimate_low: float = 0.0,
    horizon: int = 100,
) -> Spec:
    """A composable spec with `n_subsystems` subsystems, cycles, dead ends and shared entry sets.

    Estimates are drawn uniformly from [estimate_low, 1) with probability
    p_estimate (else 0); a non-zero estimate is converged with probability
    p_converged.  delta is drawn from [0.01, 0.5) unless given.
    """
    if n_subsystems < 1:
        raise ValueError("need at least one subsystem")
    rng = np.random.default_rng(seed)
    m = max(2, n_subsystems // 2)
    locations = [frozenset((i, j) for j in range(int(rng.integers(1, 4)))) for i in range(m)]
    subs = []
    reach = 3  # how far forward an exit may jump: routes are long, as in a labyrinth
    for k in range(n_subsystems):
        if k < m:  # the spine: location k leads a little further on, the last one to the target
            src = k
            entry = locations[src]
            last = k == m - 1 or k == n_subsystems - 1
            exit_ = TARGET if last else locations[min(m - 1, k + int(rng.integers(1, reach + 1)))]
        else:
            src = int(rng.integers(0, m))
            entry = locations[src]
            if rng.random() < p_shared:
                entry = entry | locations[int(rng.integers(0, m))]
            u = rng.random()
            if src >= m - 3 and u < 0.5:
                exit_ = TARGET
            elif u < p_dead:
                exit_ = frozenset({("dead", k)})
            elif u < p_dead + p_back:
                exit_ = locations[int(rng.integers(0, src + 1))]
            else:
                exit_ = locations[min(m - 1, src + int(rng.integers(1, reach + 1)))]
        estimate = float(np.round(rng.uniform(estimate_low, 1.0), 4)) if rng.random() < p_estimate else 0.0
        converged = bool(rng.random() < p_converged) and estimate > 0
        subs.append(Subsystem(f"c{k}", entry, exit_, horizon, estimate, converged))
    d = float(np.round(rng.uniform(0.01, 0.5), 4)) if delta is None else delta
    return validate(Spec(Task((0, 0), TARGET, d), tuple(subs)))
