"""Iterative compositional RL (Algorithm 1, Section 5.3), made sound and finite.

Each iteration:
1. solve the refinement (15)-(17) for the task property P(<> F_targ) >= 1 - delta,
   with hard lower bounds p_c >= (the planning value of c) and hard upper
   bounds p_c <= that value for capped subsystems and, where the backend
   declares capability bounds, p_c <= inf_s sigma*_c(s) from the start;
2. train the uncapped subsystem with the largest gap p_c - value for
   N_train steps (with `loop.batch` k > 1, the k largest gaps together, on
   the executor's workers); cap it (UBConst) once it has used N_max steps;
3. re-estimate it;
4. replan the meta-policy and evaluate the composite system (exactly where
   the backend is exact, and by rollouts).

Two estimators, two kinds of guarantee:

- `exact` (backends declaring Capability.EXACT): the planning value is the
  exact inf_s sigma_c(s) of the executed policy's table, so the HLM value is
  Theorem 1's bound, exact for the tabular model; the run ends `satisfied`
  as soon as it reaches 1 - delta.
- `rollouts`: the planning value is a working estimate (the worst entry
  state's rollout mean - certify_margin), which may decide what to train but
  never grants a guarantee.  When the working values meet 1 - delta, the loop
  freezes the policies, fixes the route, and makes a certification attempt on
  fresh rollouts that spends its own share alpha_j of alpha = 1 - confidence
  (`vcrl.verify.certify`); only a passing attempt ends the run `satisfied`,
  with confidence 1 - alpha whatever the loop looked at before.  A failed
  attempt's alpha is spent, and its short subsystems are trained again.

Task transfer (`vcrl.transfer`) may start a run with subsystems inherited
from a library (`LoopState.inherited`): their policies, and in rollouts mode
their final certifications from earlier runs.  An inherited certificate
stands in an attempt while its subsystem is not trained again; the alpha of
every inherited certificate is charged to the run from the start, and the
attempts share only alpha - that (so the run's confidence is still
1 - alpha).  An attempt whose route stands wholly on inherited certificates
draws no rollouts and spends no alpha, unless entry sets are sampled (the
continuous labyrinth): there the end-to-end certificate is drawn afresh in
every attempt, and the inherited bounds enter only the HLM bound reported
beside it, which holds for the sampled entry distributions.

What to train next comes from the decomposition; `loop.schedule`
(`vcrl.icrl.schedule`) may add soft caps to it (headroom below sigma*,
stalled subsystems), falling back to the hard caps alone when no route meets
them.  Soft caps never touch planning values, guarantees or verdicts.

The run ends `infeasible` when no route can reach 1 - delta under the caps
(the reason says, for each blocking cap, whether it is sigma* or a budget
cap), and `budget_exhausted` when the global step budget, or the number of
certification attempts, is spent.  Capped subsystems are never trained
again, so with the budget every run ends.  A run that would end `satisfied`
ends `contradicted` instead when its final empirical check (rollouts of the
composed system; in the real environment for a system with a model) lies
beyond its confidence below the guarantee (`ICRL._satisfied`,
CONTRADICTION_ALPHA): the guarantee then holds for a model that does not
stand for the system.

The loop talks to its environment only through the `Backend` protocol
(`vcrl.icrl.backend`) and persists through a `Recorder` (the run directory),
so it imports no environment, learner, CLI or plotting code.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from typing import Any, Protocol

import numpy as np

from vcrl.hlm import HLM, build_hlm, max_reach
from vcrl.hlm.planning import Plan, ShortestPathGraph
from vcrl.icrl.backend import Backend, Capability, bounded_backend, exact_backend
from vcrl.icrl.config import ICRLConfig
from vcrl.icrl.executor import EstimateTask, Executor, LocalExecutor, TrainTask
from vcrl.icrl.schedule import scheduled_decomposition
from vcrl.icrl.state import LoopState, SubsystemRecord
from vcrl.properties import Reach
from vcrl.spec import Spec
from vcrl.synthesis import Decomposition, allocate
from vcrl.synthesis.exact import explain_infeasible
from vcrl.verify import composite_success, subsystem_success
from vcrl.verify.certify import CERTIFY_POWER, SubsystemCertificate, attempt_alpha, rollouts_to_certify
from vcrl.verify.estimate import clopper_pearson_lower, clopper_pearson_upper, subsystem_confidence

STATUSES = ("satisfied", "infeasible", "budget_exhausted", "contradicted")
#: how far below 1 - delta a bound must lie before it proves anything (float64 value iteration is good to ~1e-12)
_PROOF_SLACK = 1e-9
_CERTIFY = 4  # seed purpose of certification rollouts: a stream of their own, never shared with estimation
_FINAL_CHECK = 5  # seed purpose of a final empirical check drawn at the end (see ICRL._satisfied)
#: A run that would end `satisfied` ends `contradicted` when a one-sided Clopper-Pearson upper bound on its
#: final empirical check, at confidence 1 - CONTRADICTION_ALPHA, lies below the guaranteed success.  Where the
#: guarantee holds, that happens with probability at most CONTRADICTION_ALPHA: a false alarm is a false
#: statement too, so the level is stringent, and a model that is far from the environment (Taxi's fickle
#: passenger: 0.7 against 1.0) is still flagged by a few hundred rollouts.
CONTRADICTION_ALPHA = 1e-6


class Recorder(Protocol):
    """Where the loop commits its progress (`vcrl.rundir.RunDir`)."""

    def checkpoint(
        self, state: LoopState, policies: dict[str, Any], backend: Backend, train_rows: list[dict] | None = None
    ) -> None: ...


def derive_seed(*parts: int) -> int:
    """A deterministic 31-bit seed from integers (run seed, iteration, subsystem index, purpose)."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0] & 0x7FFFFFFF)


def planning_spec(spec: Spec, state: LoopState) -> Spec:
    """The spec with the planning values as estimates, capped flags and capability bounds."""
    lower, capped, caps = {}, {}, {}
    for c in spec.subsystems:
        r = state.subsystems[c.name]
        cap = r.optimal
        lower[c.name] = min(r.lower_bound, cap) if cap is not None else r.lower_bound
        capped[c.name] = r.capped
        caps[c.name] = cap
    return spec.with_estimates(lower, capped, caps)


def planned(spec: Spec, state: LoopState) -> tuple[HLM, Plan]:
    """The HLM with the planning values, and the meta-policy maximising its reach.

    With the exact estimator its value is Theorem 1's bound; with rollouts it
    is a working value, not a guarantee."""
    hlm = build_hlm(planning_spec(spec, state))
    return hlm, max_reach(hlm, hlm.lower)


def attempt_bounds(spec: Spec, attempt: Mapping[str, Any]) -> dict[str, float]:
    """The p_c an attempt certifies, from its recorded counts alone: each route subsystem's minimum
    per-entry-state Clopper-Pearson bound at the recorded confidence, and 0 for the others."""
    bounds = {name: SubsystemCertificate.from_dict(d).bound for name, d in attempt["subsystems"].items()}
    return {c.name: bounds.get(c.name, 0.0) for c in spec.subsystems}


def hlm_certificate_value(spec: Spec, attempt: Mapping[str, Any]) -> float:
    """The HLM bound of an attempt: the HLM's maximal reach with `attempt_bounds` as p_c (Theorem 1)."""
    hlm = build_hlm(spec.with_estimates(attempt_bounds(spec, attempt)))
    return max_reach(hlm, hlm.lower).value


def certified_values(spec: Spec, state: LoopState, statistical: bool) -> dict[str, float]:
    """The p_c behind a run's guaranteed success: the exact infima (exact estimator), or the bounds of
    the passing certification attempt (rollouts estimator; all 0 when none passed)."""
    if not statistical:
        return {c.name: float(state.subsystems[c.name].lower_bound) for c in spec.subsystems}
    attempts = state.certifications()
    passing = next((a for a in attempts if a["passed"]), None)
    return attempt_bounds(spec, passing) if passing is not None else {c.name: 0.0 for c in spec.subsystems}


def certificate_value(spec: Spec, attempt: Mapping[str, Any]) -> float:
    """Recompute the success an attempt certifies from its recorded counts alone (iterations.jsonl): the
    end-to-end bound where the attempt has one (entry sets that are sampled), else the HLM bound."""
    e2e = attempt.get("end_to_end")
    if e2e is not None:
        return float(clopper_pearson_lower(e2e["successes"], e2e["rollouts"], e2e["confidence"]))
    return hlm_certificate_value(spec, attempt)


def certified_reason(state: LoopState, confidence: float) -> str:
    """The reason a run gives when its last certification attempt (the last record's last one) passed."""
    last = state.history[-1]["certifications"][-1]
    lib = [n for n, d in last["subsystems"].items() if "inherited" in d]
    how = (
        "on fresh rollouts"
        if not lib
        else f"from library certificates of {', '.join(lib)}"
        + (" and fresh rollouts" if len(lib) < len(last["subsystems"]) else "")
    )
    if "end_to_end" in last and lib:  # sampled entry sets: the end-to-end rollouts grant it
        how = f"on fresh end-to-end rollouts (the HLM bound beside it uses library certificates of {', '.join(lib)})"
    return (
        f"certified {how} at attempt {state.attempts}: the guaranteed success reaches 1 - delta with confidence "
        f"{confidence:g}"
    )


def choose_batch(
    first: str, gaps: Mapping[str, float], pending: Sequence[str], k: int, names: Sequence[str]
) -> list[str]:
    """The subsystems trained together in an iteration (loop.batch = k): `first` (the sequential loop's choice),
    then up to k - 1 more, pending ones (short in the last certification attempt) before those with the largest
    gaps p_c - value (ties: layout order); never one whose requirement is met, nor one twice."""
    by_gap = sorted((n for n in gaps if gaps[n] > 1e-12), key=lambda n: (-gaps[n], names.index(n)))
    batch = [first]
    for n in [*pending, *by_gap]:
        if len(batch) >= k:
            break
        if n not in batch:
            batch.append(n)
    return batch


class ICRL:
    """Algorithm 1 over a backend; `run` continues from `state` (a fresh LoopState, or a resumed one).

    The trainings and rollout estimates run on `executor` (default: in this
    process, `LocalExecutor`); where they run does not change the result.

    `on_event` receives one dict per event, its kind in `event`: `train`
    (iteration, subsystem, steps, requirement) before a training, `iteration`
    (record) after it, `capped` (subsystem, steps, value, requirement),
    `replan` (before, after), `certification` (attempt), `contradicted` (the
    final check: guaranteed, successes, rollouts, upper, confidence) and `end`
    (status, reason, iteration)."""

    def __init__(
        self,
        backend: Backend,
        config: ICRLConfig,
        recorder: Recorder | None = None,
        on_event: Callable[[dict], None] | None = None,
        executor: Executor | None = None,
    ):
        self.backend = backend
        self.executor: Executor = executor if executor is not None else LocalExecutor(backend)
        self.config = config
        self.recorder = recorder
        self.on_event = on_event or (lambda event: None)
        self.spec: Spec = backend.spec
        self.delta = config.delta if config.delta is not None else self.spec.task.delta
        self.task = Reach.from_delta(self.delta)
        self.exact = exact_backend(backend)
        if config.estimator == "exact" and self.exact is None:
            raise ValueError(
                f"estimator 'exact' needs an exact backend; {type(backend).__name__} is not: use 'rollouts'"
            )
        self.statistical = config.estimator == "rollouts"
        self.policies: dict[str, Any] = {}

    # -- state --------------------------------------------------------------------------

    def initial_state(self) -> LoopState:
        state = LoopState(subsystems={c.name: SubsystemRecord() for c in self.spec.subsystems})
        bounded = bounded_backend(self.backend)
        if self.config.capability_bounds and bounded is not None:
            for name, v in bounded.capability_bounds().items():
                state.subsystems[name].optimal = float(v)
        return state

    def _emit(self, kind: str, **data) -> None:
        self.on_event({"event": kind, **data})

    # -- one estimate ----------------------------------------------------------------------

    def _estimate(self, names: Sequence[str], state: LoopState, iteration: int) -> None:
        """Re-estimate the subsystems `names` (a batch): exact sigma where the backend is exact, and rollouts
        (run by the executor, one task per subsystem)."""
        cfg, ests = self.config, {}
        rollouts = self.statistical or cfg.rollout_checks == "every"
        if rollouts:
            conf = subsystem_confidence(cfg.confidence, len(self.spec.subsystems))
            tasks = [
                EstimateTask(
                    n,
                    self.policies.get(n),
                    cfg.estimate_rollouts,
                    conf,
                    derive_seed(cfg.seed, iteration, self.spec.names.index(n), 1),
                )
                for n in names
            ]
            ests = dict(zip(names, self.executor.estimate(tasks), strict=True))
        for name in names:
            rec = state.subsystems[name]
            if self.exact is not None:
                exact = subsystem_success(
                    self.exact.mdp, self.spec.subsystem(name), self.exact.table(name, self.policies.get(name))
                )
                rec.exact, rec.exact_mean = exact.infimum, exact.mean
            if rollouts:
                est = ests[name]
                state.estimation_steps += est.steps
                rec.estimate = est.mean
            else:  # exact, rollout_checks "changes": the point estimate's own expectation, without its noise
                assert rec.exact_mean is not None
                rec.estimate = rec.exact_mean
            if self.statistical:
                rec.lower_bound = max(0.0, ests[name].worst_mean - cfg.certify_margin)  # a working value, not a bound
            else:
                assert rec.exact is not None
                rec.lower_bound = rec.exact

    # -- certification (rollouts mode) ------------------------------------------------------

    def _certify(self, state: LoopState, route: tuple[str, ...]) -> bool:
        """One certification attempt on `route` with frozen policies (see the module docstring); True if it passes.

        The attempt is recorded in the last iteration record's `certifications`
        and in the alpha ledger of `state`, before any of its rollouts can
        influence another decision."""
        cfg, be = self.config, self.backend
        j = state.attempts + 1
        finite = Capability.FINITE_ENTRY in be.capabilities
        # library bounds (task transfer) keep their own alpha, charged to this run: its attempts share the rest
        inherited = {n: v for n in route if (v := state.inherits(n)) is not None}
        fresh = [n for n in route if n not in inherited]
        alpha_j = attempt_alpha(cfg.alpha - state.alpha_inherited, j) if fresh or not finite else 0.0
        e2e_alpha = 0.0 if finite else alpha_j / 2  # the end-to-end certificate grants; the HLM bound is reported
        spec_p = planning_spec(self.spec, state)
        working = np.array([spec_p.subsystem(n).estimate for n in route])
        target = math.log(self.task.threshold) if self.task.threshold > 0 else -math.inf
        alloc = allocate(np.zeros(len(route)), working, target)
        assert alloc is not None, "certification is only attempted when the working values meet 1 - delta"
        requirements = dict(zip(route, (float(x) for x in alloc[0]), strict=True))
        share = (alpha_j - e2e_alpha) / max(1, len(fresh))
        n_states = sum(len(self.spec.subsystem(n).entry) for n in fresh)
        power = CERTIFY_POWER ** (1.0 / max(1, n_states))  # every entry state of every fresh subsystem must pass
        subs: dict[str, dict] = {}
        steps = 0
        per_state = {n: rollouts_to_certify(requirements[n], cfg.certify_margin, share, power) for n in fresh}
        tasks = [
            EstimateTask(
                n,
                self.policies.get(n),
                per_state[n] * len(self.spec.subsystem(n).entry),
                1.0 - share,
                derive_seed(cfg.seed, j, self.spec.names.index(n), _CERTIFY),
            )
            for n in fresh
        ]
        fresh_estimates = dict(zip(fresh, self.executor.estimate(tasks), strict=True))
        for name in route:
            lib = inherited.get(name)
            if lib is not None:  # the library's final certification of this very policy: no rollouts drawn here
                entry = dict(lib["certificate"]) | {"steps": 0, "inherited": lib["key"], "alpha": lib["alpha"]}
            else:
                est = fresh_estimates[name]
                steps += est.steps
                cert = SubsystemCertificate(est.successes, est.trials, 1.0 - share, requirements[name])
                entry = cert.to_dict() | {"rollouts_per_state": per_state[name], "steps": est.steps}
            rec = state.subsystems[name]
            if self.exact is not None:  # a free self-check: the bound against the exact value
                # route subsystems have been trained or inherited (working values > 0), hence estimated exactly
                assert rec.exact is not None
                entry["exact"] = rec.exact
                entry["violated"] = bool(entry["bound"] > rec.exact + 1e-12)
                state.self_check["bounds"] += 1
                state.self_check["violations"] += int(entry["violated"])
            subs[name] = entry
        attempt = {"attempt": j, "alpha": alpha_j, "route": list(route), "subsystems": subs, "steps": steps}
        hlm_value = hlm_certificate_value(self.spec, attempt)
        if not finite:  # fresh rollouts of the composed system from the initial state, on the same fixed route
            hlm_w, plan_w = planned(self.spec, state)
            n_e2e = rollouts_to_certify(self.task.threshold, cfg.certify_margin, e2e_alpha, CERTIFY_POWER)
            comp = be.composite_rollouts(
                hlm_w,
                plan_w.policy,
                self.policies,
                n_e2e,
                derive_seed(cfg.seed, j, len(self.spec.subsystems), _CERTIFY),
            )
            attempt["end_to_end"] = {
                "successes": comp.successes,
                "rollouts": comp.rollouts,
                "confidence": 1.0 - e2e_alpha,
                "route": list(plan_w.path),
                "steps": comp.steps,
            }
            steps += comp.steps
            attempt["steps"] = steps
            attempt["hlm_value_conditional"] = hlm_value  # holds for the sampled entry distributions only
        value = certificate_value(self.spec, attempt)
        passed = value >= self.task.threshold
        state.attempts, state.alpha_spent = j, state.alpha_spent + alpha_j
        state.certification_steps += steps
        state.estimation_steps += steps
        attempt |= {
            "alpha_spent": state.alpha_spent,
            "value": value,
            "passed": passed,
            "margin": cfg.certify_margin,
            "requirements": requirements,
        }
        if passed:
            state.certified = value
        else:  # train the short subsystems before the next attempt; a capped one's working cap drops to its bound
            shortfall = {n: subs[n]["bound"] - requirements[n] for n in route}
            short = sorted((n for n in route if shortfall[n] < 0), key=lambda n: shortfall[n])
            if not short:  # the end-to-end bound failed although every subsystem met its requirement
                short = [min(route, key=lambda n: shortfall[n])]
            for n in short:
                state.subsystems[n].lower_bound = min(state.subsystems[n].lower_bound, subs[n]["bound"])
            state.pending = [n for n in short if not state.subsystems[n].capped]
        record = state.history[-1]
        record.setdefault("certifications", []).append(attempt)
        if passed:
            record["guaranteed_success"], record["guaranteed_route"] = value, list(route)
        self._emit("certification", attempt=attempt)
        return passed

    # -- the schedule ------------------------------------------------------------------------

    def _decompose(self, spec_i: Spec, state: LoopState) -> tuple[Decomposition, bool]:
        """The decomposition under the schedule's soft caps where one is feasible, else under the hard caps alone
        (`vcrl.icrl.schedule.scheduled_decomposition`); (decomposition, soft)."""
        return scheduled_decomposition(spec_i, state, self.config, self.task)

    # -- verdicts ---------------------------------------------------------------------------

    def _infeasible_reason(self, dec: Decomposition, state: LoopState) -> str:
        """Why no route reaches 1 - delta under the hard caps, and what that proves (docs/theorem1.md).

        The verdict is decided on whole HLMs, never on the caps a message shows:
        - "infeasible: no policy can reach 1 - delta" only when it is proved: the HLM with p_c = sup over the
          states c can be entered in of sigma*_c misses 1 - delta (Proposition 2: no composed system of these
          subsystems, whatever its policies, does better);
        - else "not certifiable by Theorem 1 with these entry sets" when the sigma* caps alone (p_c = inf over
          entry states of sigma*_c, which bounds every certified p_c) miss it;
        - else "not certifiable under the caps": a budget cap is binding.
        Each shown route names its caps and what they are."""
        reason = dec.reason
        assert reason is not None
        required, hlm = reason.required, build_hlm(self.spec)
        if ShortestPathGraph(hlm).path_from_initial(np.zeros(hlm.n_subsystems)) is None:  # no composed system succeeds
            return f"infeasible: no route of subsystems leads from the initial state to the target (required {required:.10g})"
        bounded = bounded_backend(self.backend)
        ceilings = bounded.capability_ceilings() if bounded is not None and self.config.capability_bounds else None
        ceiling_value = None if ceilings is None else max_reach(hlm, hlm.params(ceilings)).value
        if ceilings is not None and ceiling_value is not None and ceiling_value < required - _PROOF_SLACK:
            proof = explain_infeasible(hlm, hlm.params(ceilings), required)
            shown = [
                f"{'-'.join(r.path)} at most {r.max_success:.10g}"
                + (
                    ", capped by "
                    + ", ".join(
                        f"{n} (sigma* cap: no policy does better than {ceilings[n]:.6g} within T_c from any entry state)"
                        for n in r.blocking
                    )
                    if r.blocking
                    else ""
                )
                for r in proof.routes
            ]
            what = "; ".join(shown) if shown else "no route has a subsystem that can succeed"
            return (
                "infeasible: no policy can reach 1 - delta within the horizons on the tabular model: at most "
                f"{ceiling_value:.10g} < {required:.10g} even with every subsystem at its best from its best entry "
                f"state: {what}"
            )
        inf_caps = {
            c.name: (state.subsystems[c.name].optimal if self.config.capability_bounds else None)
            for c in self.spec.subsystems
        }
        sigma_value = max_reach(hlm, hlm.params({n: 1.0 if v is None else v for n, v in inf_caps.items()})).value
        sigma_only = sigma_value < required - _PROOF_SLACK

        def budget_capped(name: str) -> bool:
            rec = state.subsystems[name]
            return rec.capped and (rec.optimal is None or rec.lower_bound < rec.optimal - 1e-12)

        def cap(name: str) -> str:
            rec = state.subsystems[name]
            if budget_capped(name):
                what = "estimated" if self.statistical else "exact"
                return f"{name} (budget cap: {what} {rec.lower_bound:.6g}, not certifiable after {rec.steps} steps)"
            return f"{name} (sigma* cap: no policy does better than {rec.optimal:.6g} within T_c from its worst entry state)"

        def capped_on(route) -> list[str]:  # every budget cap on the route, however near 1, and the blocking ones
            return [n for n in route.path if n in route.blocking or budget_capped(n)]

        routes = [
            f"{'-'.join(r.path)} at most {r.max_success:.10g}"
            + (f", capped by {', '.join(cap(n) for n in capped_on(r))}" if capped_on(r) else "")
            for r in reason.routes
        ]
        body = f"at most {reason.best_success:.10g} < {required:.10g}: " + (
            "; ".join(routes) if routes else "every route has a subsystem capped at 0"
        )
        if sigma_only:
            best = (
                ""
                if ceiling_value is None
                else (
                    f"; with every subsystem at its best from its best entry state the HLM allows {ceiling_value:.10g}, "
                    "so no impossibility is proved"
                )
            )
            return f"not certifiable by Theorem 1 with these entry sets: {body}{best}"
        return "not certifiable under the caps: " + body

    # -- the loop ------------------------------------------------------------------------------

    def run(self, state: LoopState | None = None) -> LoopState:
        cfg, be = self.config, self.backend
        state = state or self.initial_state()
        if state.status is not None:
            if self.recorder is not None:  # killed after the final state.json: rewrite the derived files
                self.recorder.checkpoint(state, {}, be)
            return state
        t_start = time.perf_counter() - state.elapsed_s
        budget = cfg.total_budget
        while True:
            it_start = time.perf_counter()
            spec_i = planning_spec(self.spec, state)
            dec, soft = self._decompose(spec_i, state)
            if not dec.feasible:
                state.status, state.reason = "infeasible", self._infeasible_reason(dec, state)
                break
            assert dec.requirements is not None
            gaps = {
                c.name: dec.requirements[c.name] - spec_i.subsystem(c.name).estimate
                for c in self.spec.subsystems
                if not state.subsystems[c.name].capped
            }
            name = max(gaps, key=lambda n: (gaps[n], -self.spec.names.index(n)), default=None)
            met = name is None or gaps[name] <= 1e-12
            pending = [n for n in state.pending if not state.subsystems[n].capped]
            if met and pending:  # a failed attempt's short subsystem is trained before the next attempt
                name, met = pending[0], False
            if met and (not self.statistical or self.task.threshold <= 0 or not dec.path):
                # exact planning values meet every requirement, or 1 - delta asks nothing, or the initial
                # state is a target state: no statistical certificate is needed
                if not state.history:  # met before any training: record the plan (and its empirical check)
                    self._record_plan(state, dec)
                self._satisfied(state, "every requirement is met")
                break
            if met:
                if state.attempts >= cfg.max_certifications:
                    state.status = "budget_exhausted"
                    state.reason = f"{cfg.max_certifications} certification attempts made, none passed"
                    break
                if not state.history:  # every route subsystem inherited (task transfer): record the plan first
                    self._record_plan(state, dec)
                passed = self._certify(state, tuple(dec.path))
                state.elapsed_s = time.perf_counter() - t_start
                if passed:
                    self._satisfied(state, certified_reason(state, cfg.confidence))
                    break
                if self.recorder is not None:  # the spent alpha is committed before anything else happens
                    self.recorder.checkpoint(state, {}, be)
                continue
            if state.total_steps >= budget:
                state.status, state.reason = (
                    "budget_exhausted",
                    f"the global budget of {budget} training steps is spent",
                )
                break
            assert name is not None
            iteration = state.iteration + 1
            tasks, left = [], budget - state.total_steps
            for n in choose_batch(name, gaps, pending, cfg.batch, self.spec.names):
                n_steps = min(cfg.n_train, left)
                if n_steps <= 0:
                    break
                left -= n_steps
                tasks.append(
                    TrainTask(n, self.policies.get(n), n_steps, derive_seed(cfg.seed, self.spec.names.index(n), 0))
                )
                self._emit("train", iteration=iteration, subsystem=n, steps=n_steps, requirement=dec.requirements[n])
                if not state.subsystems[n].curve:
                    state.subsystems[n].curve.append(state.subsystems[n].lower_bound)
            t0 = time.perf_counter()
            results = self.executor.train(tasks)
            train_time = time.perf_counter() - t0
            rows: list[dict] = []
            trained: dict[str, int] = {}  # the batch, in training order: subsystem -> steps trained now
            for task, result in zip(tasks, results, strict=True):
                rec = state.subsystems[task.name]
                trained[task.name] = be.steps(result.state) - rec.steps
                self.policies[task.name] = result.state
                rec.steps += trained[task.name]
                state.total_steps += trained[task.name]
                if task.name in state.pending:
                    state.pending.remove(task.name)
                rows += [
                    {"iteration": iteration, "subsystem": task.name, "update": u + 1, **m}
                    for u, m in enumerate(result.updates)
                ]
            self._estimate(list(trained), state, iteration)
            for n in trained:
                rec = state.subsystems[n]
                rec.curve.append(rec.lower_bound)
                if rec.steps >= cfg.n_max:
                    rec.capped = True
                    self._emit(
                        "capped", subsystem=n, steps=rec.steps, value=rec.lower_bound, requirement=dec.requirements[n]
                    )
            if state.history and state.history[-1]["planned_route"] != list(dec.path):
                self._emit("replan", before=state.history[-1]["planned_route"], after=list(dec.path))
            record = self._evaluate(state, dec, trained, train_time)
            record["caps"] = "soft" if soft else "hard"  # which decomposition chose what to train
            state.iteration += 1
            record["wall_time_s"] = time.perf_counter() - it_start
            state.history.append(record)
            state.elapsed_s = time.perf_counter() - t_start
            if not self.statistical and record["guaranteed_success"] >= 1.0 - self.delta:
                self._satisfied(state, "the guaranteed success reaches 1 - delta")
            if self.recorder is not None:
                self.recorder.checkpoint(state, {n: self.policies[n] for n in trained}, be, rows)
            self._emit("iteration", record=record)
            if state.status is not None:
                break
        if not state.history:  # ended before any training (e.g. infeasible from the start): record the plan
            self._record_plan(state, dec)
        state.elapsed_s = time.perf_counter() - t_start
        if self.recorder is not None:
            self.recorder.checkpoint(state, {}, be)
        if state.status == "contradicted":
            self._emit("contradicted", **state.history[-1]["contradiction_check"])
        self._emit("end", status=state.status, reason=state.reason, iteration=state.iteration)
        return state

    def _record_plan(self, state: LoopState, dec: Decomposition) -> None:
        """Record the plan as iteration 0, when the run reaches a verdict before any training."""
        t0 = time.perf_counter()
        record = self._evaluate(state, dec, {}, 0.0)
        record["iteration"] = 0
        record["wall_time_s"] = time.perf_counter() - t0
        state.history.append(record)

    def _satisfied(self, state: LoopState, reason: str) -> None:
        """End the run `satisfied`, unless the final empirical check contradicts the guarantee: then it ends
        `contradicted`, with both numbers in the reason.

        The one point where a run ends satisfied (the last iteration record exists).  The check is that
        record's empirical check, of the plan whose value is the guarantee; where the record has none, or the
        guarantee is about another meta-policy (a rollouts-mode certificate on per-subsystem bounds, whose
        HLM plan may differ from the working plan), a fresh one is drawn, so the final iteration always has an
        empirical check.  Contradicted when the one-sided Clopper-Pearson upper bound on its successes at
        confidence 1 - CONTRADICTION_ALPHA lies below the guaranteed success (see CONTRADICTION_ALPHA).  Where
        the backend has a model, the empirical check runs in the real environment, so a contradiction says
        the model does not stand for it."""
        cfg, record = self.config, state.history[-1]
        guaranteed = float(record["guaranteed_success"])
        hlm, plan = planned(self.spec, state)
        policy = plan.policy
        empirical = record["empirical_success"]
        fresh = empirical is None or "successes" not in empirical
        passing = [a for a in record["certifications"] if a["passed"]]
        if self.statistical and passing and "end_to_end" not in passing[-1]:
            # the certificate bounds the HLM plan of its own per-subsystem bounds (Theorem 1)
            hlm_c = build_hlm(self.spec.with_estimates(attempt_bounds(self.spec, passing[-1])))
            plan_c = max_reach(hlm_c, hlm_c.lower)
            if plan_c.policy.rows != policy.rows:
                hlm, policy, fresh = hlm_c, plan_c.policy, True
        if fresh:
            comp = self.backend.composite_rollouts(
                hlm, policy, self.policies, cfg.rollouts, derive_seed(cfg.seed, state.iteration, 0, _FINAL_CHECK)
            )
            state.estimation_steps += comp.steps
            k, n = comp.successes, comp.rollouts
            if empirical is None:
                record["empirical_success"] = _empirical(k, n)
        else:
            k, n = int(empirical["successes"]), int(empirical["rollouts"])
        upper = float(clopper_pearson_upper(k, n, 1.0 - CONTRADICTION_ALPHA))
        contradicted = upper < guaranteed
        record["contradiction_check"] = {
            "guaranteed": guaranteed,
            "successes": k,
            "rollouts": n,
            "upper": upper,
            "confidence": 1.0 - CONTRADICTION_ALPHA,
            "contradicted": contradicted,
            "fresh": fresh,
        }
        if not contradicted:
            state.status, state.reason = "satisfied", reason
            return
        why = (
            "the tabular model does not stand for the environment"
            if not self.statistical
            else f"the certificate (confidence {cfg.confidence:g}) does not hold for the system the rollouts run"
        )
        state.status = "contradicted"
        state.reason = (
            f"the empirical check contradicts the guarantee: {k} of {n} composite rollouts succeeded, at most "
            f"{upper:.6g} with confidence 1 - {CONTRADICTION_ALPHA:g}, below the guaranteed {guaranteed:.6g}; {why}"
        )

    def _evaluate(self, state: LoopState, dec: Decomposition, trained: Mapping[str, int], train_time: float) -> dict:
        """Replan on the planning values and evaluate the composition (the curves of Figure 4).

        The composite rollouts (the empirical check) run in every iteration, except with the exact estimator
        and `rollout_checks: changes`: there they run on the first iteration, when the route changes, when
        the guarantee reaches 1 - delta, when the budget is spent and when a subsystem is capped (after which
        the run may end infeasible), so the last iteration always has one; `empirical_success` is null in
        between."""
        cfg, be = self.config, self.backend
        hlm, plan = planned(self.spec, state)
        point = hlm.params({n: state.subsystems[n].estimate for n in hlm.names})
        predicted = max_reach(hlm, point)  # the paper's prediction: point estimates
        exact = None
        if self.exact is not None:
            tables = {n: self.exact.table(n, self.policies.get(n)) for n in hlm.names}
            exact = float(composite_success(self.exact.mdp, hlm, plan.policy, tables))
        check = (
            self.statistical
            or cfg.rollout_checks == "every"
            or not state.history
            or state.history[-1]["route"] != list(plan.path)
            or plan.value >= 1.0 - self.delta
            or state.total_steps >= cfg.total_budget
            or any(state.subsystems[n].capped for n in trained)  # capped now: the plan may end here
        )
        empirical = None
        if check:
            comp = be.composite_rollouts(
                hlm, plan.policy, self.policies, cfg.rollouts, derive_seed(cfg.seed, state.iteration + 1, 0, 2)
            )
            state.estimation_steps += comp.steps
            empirical = _empirical(comp.successes, comp.rollouts)
        n_steps = sum(trained.values())
        record: dict[str, Any] = {
            "iteration": state.iteration + 1,
            "trained": next(iter(trained), None),  # the batch's first: the largest gap
            "steps_trained": n_steps,
            "train_steps_per_s": n_steps / train_time if train_time > 0 else None,
            "total_steps": state.total_steps,
            "estimation_steps": state.estimation_steps,
            "requirements": dec.requirements or {n: None for n in state.subsystems},
            "objective": dec.objective,
            "decomposition_proven": dec.proven,
            "planned_route": list(dec.path),
            "subsystems": {
                n: {k: v for k, v in asdict(r).items() if k != "curve"}
                | {"requirement": (dec.requirements or {}).get(n)}
                for n, r in state.subsystems.items()
            },
            "route": list(plan.path),
            "predicted_success": predicted.value,
            "predicted_route": list(predicted.path),
            # exact estimator: the HLM value of exact infima is Theorem 1's bound; rollouts: only a passing
            # certification attempt grants a guarantee (then set to its value), the planning value is not one
            "planned_success": plan.value,
            # (an initial target state needs no certificate: its value 1 is exact in either mode)
            "guaranteed_success": plan.value if not self.statistical or hlm.initial == hlm.goal else 0.0,
            "empirical_success": empirical,
            "exact_success": exact,
            "certifications": [],
        }
        if cfg.batch > 1:  # every subsystem of the batch with its steps (loop.batch 1: `trained` says it all)
            record["batch"] = dict(trained)
        return record


def _empirical(k: int, n: int) -> dict:
    """An empirical check's record: the mean and its two-sided 95% Clopper-Pearson interval."""
    conf = 0.95
    return {
        "mean": k / n,
        "lower": float(clopper_pearson_lower(k, n, 1 - (1 - conf) / 2)),
        "upper": float(clopper_pearson_upper(k, n, 1 - (1 - conf) / 2)),
        "rollouts": n,
        "successes": int(k),
    }
