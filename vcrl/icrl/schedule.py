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
- `adaptive` (the default): both.
- `optimism`: the route whose remaining gap is cheapest, in trainings: each
  route subsystem's gap under the route's own decomposition (`allocate`),
  divided by its observed gain per training over its last
  `stall_trainings` trainings; an untrained subsystem is assumed to close
  its gap in one training (optimism in the face of uncertainty).  Every
  subsystem off that route is held at its value.  Of the lightest
  `MAX_ROUTES` routes only.

Soft caps change only what is trained next.  Planning values, guarantees
and verdicts use the hard caps alone (`vcrl.icrl.loop.planning_spec`): a run
is `satisfied` only from certified values, and `infeasible` only when the
hard caps (sigma* or N_max) rule out 1 - delta on every route.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from vcrl.hlm import build_hlm, max_reach
from vcrl.icrl.state import LoopState, SubsystemRecord
from vcrl.properties import Reach
from vcrl.spec import Spec
from vcrl.synthesis import Decomposition, decompose
from vcrl.synthesis.exact import allocate, caps_reach, simple_paths

if TYPE_CHECKING:
    from vcrl.icrl.config import ICRLConfig

SCHEDULES = ("paper", "headroom", "stall", "adaptive", "optimism")
MAX_ROUTES = 32  # optimism: routes compared per iteration, lightest (largest product of caps) first


def stalled(rec: SubsystemRecord, trainings: int, epsilon: float) -> bool:
    """Whether the value after the last `trainings` trainings rose by less than `epsilon` (`curve` holds the value
    before the first training and after each one)."""
    c = rec.curve
    return not rec.capped and len(c) > trainings and c[-1] - c[-1 - trainings] < epsilon and c[-1] < 1.0


def trainings_to_close(rec: SubsystemRecord, gap: float, trainings: int) -> float:
    """Trainings a subsystem is expected to need for `gap`, at its observed gain per training (optimism:
    one for an untrained subsystem, infinitely many for one that stopped improving or is capped)."""
    if gap <= 1e-12:
        return 0.0
    c = rec.curve
    if len(c) < 2:
        return 1.0
    m = min(trainings, len(c) - 1)
    gain = (c[-1] - c[-1 - m]) / m
    return gap / gain if gain > 0 and not rec.capped else math.inf


def cheapest_route(spec: Spec, state: LoopState, task: Reach, trainings: int) -> set[str] | None:
    """The subsystems of the route with the fewest expected trainings to 1 - delta under the hard caps of
    `spec` (ties: the lighter route), or None when no route is feasible."""
    hlm = build_hlm(spec)
    lower, upper = hlm.lower, hlm.upper
    log_target = math.log(task.threshold) if task.threshold > 0 else -math.inf
    with np.errstate(divide="ignore"):
        weights = np.where(upper > 0, -np.log(np.maximum(upper, 1e-300)), np.inf)
    best: tuple[float, list[int]] | None = None
    for i, ks in enumerate(simple_paths(hlm, weights)):
        if i >= MAX_ROUTES:
            break
        alloc = allocate(lower[ks], upper[ks], log_target)
        if alloc is None:  # lightest first: no later route has a larger product of caps
            break
        cost = sum(
            trainings_to_close(state.subsystems[hlm.names[k]], float(p - lo), trainings)
            for k, p, lo in zip(ks, alloc[0], lower[ks], strict=True)
        )
        if best is None or cost < best[0]:
            best = (cost, ks)
    return None if best is None else {hlm.names[k] for k in best[1]}


def soft_spec(
    spec: Spec, state: LoopState, schedule: str, headroom: float, trainings: int, epsilon: float, task: Reach
) -> Spec:
    """`spec` (the planning spec with its hard caps) with the schedule's soft caps (module docstring)."""
    if schedule not in SCHEDULES:
        raise ValueError(f"unknown schedule {schedule!r}: choose one of {', '.join(SCHEDULES)}")
    caps: dict[str, float | None] = {}
    converged: dict[str, bool] = {}
    if schedule == "optimism":
        route = cheapest_route(spec, state, task, trainings)
        if route is not None:
            converged = {c.name: True for c in spec.subsystems if c.name not in route}
        return spec.with_estimates(converged=converged)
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


def scheduled_decomposition(
    spec: Spec, state: LoopState, config: ICRLConfig, task: Reach
) -> tuple[Decomposition, bool]:
    """What to train next: the decomposition under the schedule's soft caps where they leave a route, else under
    the hard caps of `spec` alone (Algorithm 1's, which alone can make a run infeasible); (decomposition, soft).

    The soft caps are first put to the solver's own feasibility test (`caps_reach`), so that a soft problem
    without a route is dropped without the solver's explanation of it, which only a verdict needs."""
    if config.schedule != "paper":
        soft = soft_spec(
            spec, state, config.schedule, config.headroom, config.stall_trainings, config.stall_epsilon, task
        )
        hlm = build_hlm(soft)
        if caps_reach(max_reach(hlm, hlm.upper).value, task.threshold):
            dec = decompose(hlm, task, config.solver)
            if dec.feasible:
                return dec, True
    return decompose(spec, task, config.solver), False
