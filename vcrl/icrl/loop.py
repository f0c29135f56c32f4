"""Iterative compositional RL (Algorithm 1, Section 5.3), made sound and finite.

Each iteration:
1. solve the refinement (15)-(17) for the task property P(<> F_targ) >= 1 - delta,
   with hard lower bounds p_c >= (certified estimate of c) and hard upper
   bounds p_c <= estimate for capped subsystems and, where the backend
   declares capability bounds, p_c <= inf_s sigma*_c(s) from the start;
2. train the uncapped subsystem with the largest gap p_c - estimate for
   N_train steps; cap it (UBConst) once it has used N_max steps;
3. re-estimate it: exactly (backends declaring Capability.EXACT) or by a
   Clopper-Pearson lower bound from rollouts;
4. replan the meta-policy on the certified values and evaluate the composite
   system (exactly where the backend is exact, and by rollouts).
The run ends `satisfied` when the guaranteed success (the HLM value with
certified p_c, Theorem 1) reaches 1 - delta, `infeasible` when no route can
under the caps, and `budget_exhausted` when the global step budget is spent.
Capped subsystems are never trained again, so with the budget every run ends.

The loop talks to its environment only through the `Backend` protocol
(`vcrl.icrl.backend`) and persists through a `Recorder` (the run directory),
so it imports no environment, learner, CLI or plotting code.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict
from typing import Any, Protocol

import numpy as np

from vcrl.hlm import HLM, build_hlm, max_reach
from vcrl.hlm.planning import Plan
from vcrl.icrl.backend import Backend, bounded_backend, exact_backend
from vcrl.icrl.config import ICRLConfig
from vcrl.icrl.state import LoopState, SubsystemRecord
from vcrl.properties import Reach
from vcrl.spec import Spec
from vcrl.synthesis import Decomposition, decompose
from vcrl.verify import composite_success, subsystem_success
from vcrl.verify.estimate import clopper_pearson_lower, clopper_pearson_upper, subsystem_confidence

STATUSES = ("satisfied", "infeasible", "budget_exhausted")


class Recorder(Protocol):
    """Where the loop commits its progress (`vcrl.rundir.RunDir`)."""

    def checkpoint(
        self, state: LoopState, policies: dict[str, Any], backend: Backend, train_rows: list[dict] | None = None
    ) -> None: ...


def derive_seed(*parts: int) -> int:
    """A deterministic 31-bit seed from integers (run seed, iteration, subsystem index, purpose)."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0] & 0x7FFFFFFF)


def certified_spec(spec: Spec, state: LoopState) -> Spec:
    """The spec with certified lower bounds as estimates, capped flags and capability bounds."""
    lower, capped, caps = {}, {}, {}
    for c in spec.subsystems:
        r = state.subsystems[c.name]
        cap = r.optimal
        lower[c.name] = min(r.lower_bound, cap) if cap is not None else r.lower_bound
        capped[c.name] = r.capped
        caps[c.name] = cap
    return spec.with_estimates(lower, capped, caps)


def guaranteed_plan(spec: Spec, state: LoopState) -> tuple[HLM, Plan]:
    """The HLM with certified p_c, and the meta-policy maximising its reach: that value is Theorem 1's bound."""
    hlm = build_hlm(certified_spec(spec, state))
    return hlm, max_reach(hlm, hlm.lower)


class ICRL:
    """Algorithm 1 over a backend; `run` continues from `state` (a fresh LoopState, or a resumed one)."""

    def __init__(
        self,
        backend: Backend,
        config: ICRLConfig,
        recorder: Recorder | None = None,
        on_event: Callable[[dict], None] | None = None,
    ):
        self.backend = backend
        self.config = config
        self.recorder = recorder
        self.on_event = on_event or (lambda event: None)
        self.spec: Spec = backend.spec
        self.delta = config.delta if config.delta is not None else self.spec.task.delta
        self.task = Reach.from_delta(self.delta)
        self.exact = exact_backend(backend)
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

    def _estimate(self, name: str, state: LoopState, iteration: int) -> None:
        """Re-estimate subsystem `name`: exact sigma where the backend is exact, plus rollouts (point estimate)."""
        cfg, be, rec = self.config, self.backend, state.subsystems[name]
        k = self.spec.names.index(name)
        policy = self.policies.get(name)
        conf = subsystem_confidence(cfg.confidence, len(self.spec.subsystems))
        est = be.estimate(name, policy, cfg.estimate_rollouts, conf, derive_seed(cfg.seed, iteration, k, 1))
        state.estimation_steps += est.steps
        rec.estimate = est.mean
        if self.exact is not None:
            exact = subsystem_success(self.exact.mdp, self.spec.subsystem(name), self.exact.table(name, policy))
            rec.exact, rec.exact_mean = exact.infimum, exact.mean
        rec.lower_bound = rec.exact if cfg.estimator == "exact" and rec.exact is not None else est.lower_bound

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
            spec_i = certified_spec(self.spec, state)
            dec = decompose(spec_i, self.task, cfg.solver)
            if not dec.feasible:
                state.status, state.reason = "infeasible", str(dec.reason)
                break
            assert dec.requirements is not None
            gaps = {
                c.name: dec.requirements[c.name] - spec_i.subsystem(c.name).estimate
                for c in self.spec.subsystems
                if not state.subsystems[c.name].capped
            }
            name = max(gaps, key=lambda n: (gaps[n], -self.spec.names.index(n)), default=None)
            if name is None or gaps[name] <= 1e-12:
                # every requirement is met by certified values: the guarantee holds
                state.status, state.reason = "satisfied", "every requirement is met"
                break
            if state.total_steps >= budget:
                state.status, state.reason = (
                    "budget_exhausted",
                    f"the global budget of {budget} training steps is spent",
                )
                break
            rec = state.subsystems[name]
            n_steps = min(cfg.n_train, budget - state.total_steps)
            iteration = state.iteration + 1
            self._emit("train", iteration=iteration, subsystem=name, steps=n_steps, requirement=dec.requirements[name])
            rows: list[dict] = []

            def log_update(metrics: dict, iteration=iteration, name=name, rows=rows) -> None:
                rows.append({"iteration": iteration, "subsystem": name, "update": len(rows) + 1, **metrics})

            t0 = time.perf_counter()
            k = self.spec.names.index(name)
            policy = be.train(name, self.policies.get(name), n_steps, derive_seed(cfg.seed, k, 0), log_update)
            train_time = time.perf_counter() - t0
            trained = be.steps(policy) - rec.steps
            self.policies[name] = policy
            rec.steps += trained
            state.total_steps += trained
            self._estimate(name, state, iteration)
            if rec.steps >= cfg.n_max:
                rec.capped = True
            record = self._evaluate(state, dec, name, trained, train_time)
            state.iteration += 1
            record["wall_time_s"] = time.perf_counter() - it_start
            state.history.append(record)
            state.elapsed_s = time.perf_counter() - t_start
            if record["guaranteed_success"] >= 1.0 - self.delta:
                state.status, state.reason = "satisfied", "the guaranteed success reaches 1 - delta"
            if self.recorder is not None:
                self.recorder.checkpoint(state, {name: policy}, be, rows)
            self._emit("iteration", record=record)
            if state.status is not None:
                break
        if not state.history:  # ended before any training (e.g. infeasible from the start): record the plan
            t0 = time.perf_counter()
            record = self._evaluate(state, dec, None, 0, 0.0)
            record["iteration"] = 0
            record["wall_time_s"] = time.perf_counter() - t0
            state.history.append(record)
        state.elapsed_s = time.perf_counter() - t_start
        if self.recorder is not None:
            self.recorder.checkpoint(state, {}, be)
        return state

    def _evaluate(
        self, state: LoopState, dec: Decomposition, trained: str | None, n_steps: int, train_time: float
    ) -> dict:
        """Replan on certified values and evaluate the composition (the curves of Figure 4)."""
        cfg, be = self.config, self.backend
        hlm, plan = guaranteed_plan(self.spec, state)  # guaranteed: certified p_c (Theorem 1)
        point = hlm.params({n: state.subsystems[n].estimate for n in hlm.names})
        predicted = max_reach(hlm, point)  # the paper's prediction: point estimates
        exact = None
        if self.exact is not None:
            tables = {n: self.exact.table(n, self.policies.get(n)) for n in hlm.names}
            exact = float(composite_success(self.exact.mdp, hlm, plan.policy, tables))
        comp = be.composite_rollouts(
            hlm, plan.policy, self.policies, cfg.rollouts, derive_seed(cfg.seed, state.iteration + 1, 0, 2)
        )
        state.estimation_steps += comp.steps
        k, n = comp.successes, comp.rollouts
        conf = 0.95
        empirical = {
            "mean": k / n,
            "lower": float(clopper_pearson_lower(k, n, 1 - (1 - conf) / 2)),
            "upper": float(clopper_pearson_upper(k, n, 1 - (1 - conf) / 2)),
            "rollouts": n,
        }
        return {
            "iteration": state.iteration + 1,
            "trained": trained,
            "steps_trained": n_steps,
            "train_steps_per_s": n_steps / train_time if train_time > 0 else None,
            "total_steps": state.total_steps,
            "estimation_steps": state.estimation_steps,
            "requirements": dec.requirements or {n: None for n in state.subsystems},
            "objective": dec.objective,
            "decomposition_proven": dec.proven,
            "planned_route": list(dec.path),
            "subsystems": {
                n: asdict(r) | {"requirement": (dec.requirements or {}).get(n)} for n, r in state.subsystems.items()
            },
            "route": list(plan.path),
            "predicted_success": predicted.value,
            "predicted_route": list(predicted.path),
            "guaranteed_success": plan.value,
            "empirical_success": empirical,
            "exact_success": exact,
        }
