"""summary.json: a run's outcome in the documented form (docs/schemas/summary.schema.json)."""

from __future__ import annotations

from vcrl.icrl.config import ICRLConfig
from vcrl.icrl.state import LoopState
from vcrl.spec import Spec


def summary(state: LoopState, config: ICRLConfig, spec: Spec, delta: float, exact: bool) -> dict:
    """The outcome; `exact` says whether the backend verified exactly (Capability.EXACT)."""
    last = state.history[-1] if state.history else None
    reqs = last["requirements"] if last else {}
    subs = {}
    for c in spec.subsystems:
        r = state.subsystems[c.name]
        subs[c.name] = {
            "requirement": reqs.get(c.name),
            "estimate": r.estimate,
            "lower_bound": r.lower_bound,
            "exact": r.exact,
            "optimal": r.optimal,
            "optimality_ratio": r.exact / r.optimal if r.exact is not None and r.optimal else None,
            "steps": r.steps,
            "capped": r.capped,
        }
    return {
        "status": state.status,
        "reason": state.reason,
        "seed": config.seed,
        "iterations": state.iteration,
        "total_steps": state.total_steps,
        "estimation_steps": state.estimation_steps,
        "wall_time_s": state.elapsed_s,
        "delta": delta,
        "path": last["route"] if last else [],
        "predicted_success": last["predicted_success"] if last else 0.0,
        "guaranteed_success": last["guaranteed_success"] if last else 0.0,
        "confidence": None if (exact and config.estimator == "exact") else config.confidence,
        "empirical_success": last["empirical_success"] if last else None,
        "exact_success": (last["exact_success"] if last else None) if exact else None,
        "subsystems": subs,
    }
