"""summary.json: a run's outcome in the documented form (docs/schemas/summary.schema.json)."""

from __future__ import annotations

from vcrl.icrl.config import ICRLConfig
from vcrl.icrl.state import LoopState
from vcrl.spec import Spec


def guarantee_statement(state: LoopState, config: ICRLConfig) -> str:
    """What `guaranteed_success` means for this run, in one sentence."""
    statement = _statement(state, config)
    check = state.history[-1].get("contradiction_check") if state.history else None
    if state.status == "contradicted" and check is not None:
        statement += (
            f"; but contradicted by the empirical check: {check['successes']} of {check['rollouts']} composite "
            f"rollouts succeeded, at most {check['upper']:.6g} with confidence {check['confidence']:.10g}"
        )
    return statement


def _statement(state: LoopState, config: ICRLConfig) -> str:
    g = state.history[-1]["guaranteed_success"] if state.history else 0.0
    if state.history and not state.history[-1]["route"] and g >= 1.0:  # nothing runs: no model, no statistics
        return "the composed system succeeds with probability 1: the initial state is a target state"
    if config.estimator == "exact":
        return (
            f"the composed system succeeds with probability at least {g:.6g}, exact for the tabular model "
            "(float64 tables of the executed policies; Theorem 1)"
        )
    if state.status in ("satisfied", "contradicted") and state.attempts:
        last = state.history[-1]["certifications"][-1]
        how = (
            "end to end, on fresh rollouts of the composed system from the initial state, drawn as the "
            "environment starts it; the HLM bound "
            f"{last['hlm_value_conditional']:.6g} holds only for the sampled entry distributions"
            if "end_to_end" in last
            else "on fresh rollouts of each route subsystem from every entry state"
        )
        lib = [n for n, d in last["subsystems"].items() if "inherited" in d]
        if lib and "end_to_end" not in last:  # task transfer: some route subsystems stand on library certificates
            how = (
                f"per route subsystem and entry state: {', '.join(lib)} by their final certifications in earlier "
                "runs (library bounds of the room's local model, which the labyrinth's success is at least)"
                + (", the others on fresh rollouts" if len(lib) < len(last["subsystems"]) else "")
            )
        return (
            f"the composed system succeeds with probability at least {g:.6g} with confidence {config.confidence:g} "
            f"(certified {how}; alpha {config.alpha:.3g} covers all {state.attempts} certification "
            f"attempts, {state.alpha_spent:.3g} of it spent"
            + (
                f", and the {len(state.inherited)} library bounds this run could use, {state.alpha_inherited:.3g} of it"
                if state.inherited
                else ""
            )
            + ")"
        )
    return (
        f"no statistical guarantee: no certification attempt passed ({state.attempts} made, "
        f"alpha {state.alpha_spent:.3g} of {config.alpha:.3g} spent)"
    )


def summary(
    state: LoopState, config: ICRLConfig, spec: Spec, delta: float, exact: bool, policy: dict | None = None
) -> dict:
    """The outcome; `exact` says whether the backend verified exactly (Capability.EXACT); `policy` names the
    certified policy ({"trainer": "sb3:DQN", "kind": "greedy"}: its trainer, and whether its table is the
    distribution actions are sampled from or a greedy one-hot choice), None where the backend does not say."""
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
    statistical = config.estimator == "rollouts"
    path = (last.get("guaranteed_route") or last["route"]) if last else []
    return {
        "status": state.status,
        "reason": state.reason,
        "seed": config.seed,
        "iterations": state.iteration,
        "total_steps": state.total_steps,
        "estimation_steps": state.estimation_steps,
        "certification_steps": state.certification_steps,
        "wall_time_s": state.elapsed_s,
        "delta": delta,
        "path": path,
        "predicted_success": last["predicted_success"] if last else 0.0,
        "planned_success": last["planned_success"] if last else 0.0,
        "guaranteed_success": last["guaranteed_success"] if last else 0.0,
        "confidence": config.confidence if statistical else None,
        "guarantee": guarantee_statement(state, config),
        "certification": (
            {
                "attempts": state.attempts,
                "alpha": config.alpha,
                "alpha_spent": state.alpha_spent,
                **({"alpha_inherited": state.alpha_inherited} if state.inherited else {}),
                "steps": state.certification_steps,
                "margin": config.certify_margin,
            }
            if statistical
            else None
        ),
        # rollouts mode on an exact backend: every certified bound checked against the exact value
        "self_check": dict(state.self_check) if statistical and exact else None,
        "empirical_success": last["empirical_success"] if last else None,
        "exact_success": (last["exact_success"] if last else None) if exact else None,
        "policy": dict(policy) if policy is not None else None,
        "subsystems": subs,
        # the loop's last look before `satisfied`: the guarantee against the empirical check (vcrl.icrl.loop)
        **({"contradiction_check": last["contradiction_check"]} if last and "contradiction_check" in last else {}),
    }
