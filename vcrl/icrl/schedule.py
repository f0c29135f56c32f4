"""Training schedules: which requirements the decomposition may ask for, given what the loop already knows.

Algorithm 1 (`schedule: paper`) decomposes with the hard caps only: a
capped subsystem's value, and sigma*_c where the backend knows it.  So on
the labyrinth it plans the short left route, whose c4 must reach 0.984
against sigma* = 0.9877, and trains c4 to N_max before the right route,
where every sigma* is 1, is tried.  The other schedules add *soft caps* to
the spec the decomposition sees, and fall back to the hard caps alone when
no route is feasible under them:

- `headroom`: a requirement must leave a subsystem `headroom` times its
  unavoidable failure: p_c <= 1 - (1 + headroom) (1 - sigma*_c) (never below
  its current value).  A route that needs a subsystem near its sigma* is
  taken only when no other route can do.
- `stall`: a subsystem whose value has improved by less than
  `stall_epsilon` over its last `stall_trainings` trainings is treated as
  converged at its value (the refinement's upper-bound constraint, earlier
  than N_max); it is trained again when every route needs it (the fallback).
- `adaptive`: both.

Soft caps change only what is trained next.  Planning values, guarantees
and verdicts use the hard caps alone (`vcrl.icrl.loop.planning_spec`): a run
is `satisfied` only from certified values, and `infeasible` only when the
hard caps (sigma* or N_max) rule out 1 - delta on every route.
"""

from __future__ import annotations

from vcrl.icrl.state import LoopState, SubsystemRecord
from vcrl.spec import Spec

SCHEDULES = ("paper", "headroom", "stall", "adaptive")


def stalled(rec: SubsystemRecord, trainings: int, epsilon: float) -> bool:
    """Whether the value after the last `trainings` trainings rose by less than `epsilon` (`curve` holds the value
    before the first training and after each one)."""
    c = rec.curve
    return not rec.capped and len(c) > trainings and c[-1] - c[-1 - trainings] < epsilon and c[-1] < 1.0


def soft_spec(spec: Spec, state: LoopState, schedule: str, headroom: float, trainings: int, epsilon: float) -> Spec:
    """`spec` (the planning spec with its hard caps) with the schedule's soft caps (module docstring)."""
    if schedule not in SCHEDULES:
        raise ValueError(f"unknown schedule {schedule!r}: choose one of {', '.join(SCHEDULES)}")
    caps: dict[str, float | None] = {}
    converged: dict[str, bool] = {}
    for c in spec.subsystems:
        rec = state.subsystems[c.name]
        if rec.capped:
            continue
        value = c.estimate  # the planning value (at most the hard cap)
        if schedule in ("stall", "adaptive") and stalled(rec, trainings, epsilon):
            converged[c.name] = True  # capped at its planning value (eq. 17)
        elif schedule in ("headroom", "adaptive") and c.upper_bound is not None:
            caps[c.name] = max(value, min(c.upper_bound, 1.0 - (1.0 + headroom) * (1.0 - c.upper_bound)))
    return spec.with_estimates(converged=converged, upper_bounds=caps)
