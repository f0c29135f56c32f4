"""Iterative compositional RL (Algorithm 1, Section 5.3), made sound and finite.

Each iteration:
1. solve the refinement (15)-(17) with hard lower bounds p_c >= (certified
   estimate of c) and hard upper bounds p_c <= estimate for capped subsystems
   and, in tabular environments, p_c <= inf_s sigma*_c(s) from the start;
2. train the uncapped subsystem with the largest gap p_c - estimate for
   N_train steps; cap it (UBConst) once it has used N_max steps;
3. re-estimate it: exactly (tabular) or by a Clopper-Pearson lower bound;
4. replan the meta-policy on the certified values and evaluate the composite
   system (exactly where tabular, and by rollouts).
The run ends `satisfied` when the guaranteed success (the HLM value with
certified p_c, Theorem 1) reaches 1 - delta, `infeasible` when no route can
under the caps, and `budget_exhausted` when the global step budget is spent.
Capped subsystems are never trained again, so with the budget every run ends.

The loop talks to its environment only through a backend object (see
`vcrl.envs.backend.LabyrinthBackend`) and persists through `RunDir`, so it
imports no environment, CLI or plotting code.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from vcrl.hlm import build_hlm, max_reach
from vcrl.spec import Spec
from vcrl.synthesis import SOLVERS, decompose
from vcrl.verify.estimate import clopper_pearson_lower, clopper_pearson_upper, subsystem_confidence

STATUSES = ("satisfied", "infeasible", "budget_exhausted")


@dataclass(frozen=True)
class ICRLConfig:
    """Loop parameters; defaults are the paper's (N_train 50k, N_max 500k, delta from the task: 0.05)."""

    n_train: int = 50_000
    n_max: int = 500_000
    budget: int | None = None  # global training steps; None means 12 * n_max
    delta: float | None = None  # None: the task's delta
    rollouts: int = 300  # composite evaluation per iteration
    estimate_rollouts: int = 300  # per subsystem estimate
    confidence: float = 0.95  # task-level confidence of rollout bounds (split by a union bound)
    estimator: str = "exact"  # "exact" (tabular) or "rollouts" (Clopper-Pearson)
    capability_bounds: bool = True  # hard caps inf sigma*_c in tabular environments
    solver: str = "exact"
    seed: int = 0

    def __post_init__(self):
        for name in ("n_train", "n_max", "rollouts", "estimate_rollouts"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if self.budget is not None and (isinstance(self.budget, bool) or not isinstance(self.budget, int) or self.budget <= 0):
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

    @property
    def total_budget(self) -> int:
        return self.budget if self.budget is not None else 12 * self.n_max

    @classmethod
    def from_dict(cls, data: dict) -> ICRLConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown loop parameters: {', '.join(sorted(unknown))}")
        return cls(**data)


@dataclass
class SubsystemRecord:
    """What the loop knows about one subsystem (JSON-serialisable)."""

    steps: int = 0
    capped: bool = False
    lower_bound: float = 0.0  # certified: exact inf sigma, or a Clopper-Pearson bound
    estimate: float = 0.0  # point estimate (rollout mean from uniform entry states, as the paper)
    exact: float | None = None  # exact inf_s sigma_c(s) where tabular
    exact_mean: float | None = None
    optimal: float | None = None  # inf_s sigma*_c(s) where tabular
    policy_file: str | None = None


@dataclass
class LoopState:
    """The checkpoint: everything needed to continue a run exactly (policies live in their own files)."""

    iteration: int = 0
    total_steps: int = 0
    estimation_steps: int = 0
    subsystems: dict[str, SubsystemRecord] = field(default_factory=dict)
    history: list[dict] = field(default_factory=list)
    status: str | None = None
    reason: str | None = None
    elapsed_s: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> LoopState:
        d = dict(d)
        d["subsystems"] = {k: SubsystemRecord(**v) for k, v in d["subsystems"].items()}
        return cls(**d)


def derive_seed(*parts: int) -> int:
    """A deterministic 31-bit seed from integers (run seed, iteration, subsystem index, purpose)."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0] & 0x7FFFFFFF)


def certified_spec(spec: Spec, state: LoopState, delta: float) -> Spec:
    """The spec with certified lower bounds as estimates, capped flags and capability bounds."""
    lower, capped, caps = {}, {}, {}
    for c in spec.subsystems:
        r = state.subsystems[c.name]
        cap = r.optimal
        lower[c.name] = min(r.lower_bound, cap) if cap is not None else r.lower_bound
        capped[c.name] = r.capped
        caps[c.name] = cap
    return spec.with_estimates(lower, capped, caps).with_delta(delta)


class ICRL:
    """Algorithm 1 over a backend; `run` continues from `state` (a fresh LoopState, or a resumed one)."""

    def __init__(self, backend, config: ICRLConfig, rundir=None, on_event: Callable[[dict], None] | None = None):
        self.backend = backend
        self.config = config
        self.rundir = rundir
        self.on_event = on_event or (lambda event: None)
        self.spec: Spec = backend.spec
        self.delta = config.delta if config.delta is not None else self.spec.task.delta
        self.policies: dict[str, Any] = {}

    # -- state --------------------------------------------------------------------------

    def initial_state(self) -> LoopState:
        state = LoopState(subsystems={c.name: SubsystemRecord() for c in self.spec.subsystems})
        if self.config.capability_bounds and getattr(self.backend, "tabular", False):
            for name, v in self.backend.capability_bounds().items():
                state.subsystems[name].optimal = float(v)
        return state

    def _emit(self, kind: str, **data) -> None:
        self.on_event({"event": kind, **data})

    # -- one estimate ----------------------------------------------------------------------

    def _estimate(self, name: str, state: LoopState, iteration: int) -> None:
        """Re-estimate subsystem `name`: exact sigma where tabular, plus rollouts (point estimate)."""
        cfg, be, rec = self.config, self.backend, state.subsystems[name]
        k = self.spec.names.index(name)
        policy = self.policies.get(name)
        conf = subsystem_confidence(cfg.confidence, len(self.spec.subsystems))
        est = be.estimate(name, policy, cfg.estimate_rollouts, conf, derive_seed(cfg.seed, iteration, k, 1))
        state.estimation_steps += est.steps
        rec.estimate = est.mean
        if getattr(be, "tabular", False):
            exact = be.exact(name, policy)
            rec.exact, rec.exact_mean = exact.infimum, exact.mean
        rec.lower_bound = rec.exact if cfg.estimator == "exact" and rec.exact is not None else est.lower_bound

    # -- the loop ------------------------------------------------------------------------------

    def run(self, state: LoopState | None = None) -> LoopState:
        cfg, be = self.config, self.backend
        state = state or self.initial_state()
        if state.status is not None:
            if self.rundir is not None:  # killed after the final state.json: rewrite the derived files
                self.rundir.checkpoint(state, {}, be)
            return state
        t_start = time.perf_counter() - state.elapsed_s
        budget = cfg.total_budget
        while True:
            it_start = time.perf_counter()
            spec_i = certified_spec(self.spec, state, self.delta)
            dec = decompose(spec_i, cfg.solver)
            if not dec.feasible:
                state.status, state.reason = "infeasible", str(dec.reason)
                break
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
                state.status, state.reason = "budget_exhausted", f"the global budget of {budget} training steps is spent"
                break
            rec = state.subsystems[name]
            n_steps = min(cfg.n_train, budget - state.total_steps)
            self._emit("train", iteration=state.iteration + 1, subsystem=name, steps=n_steps, requirement=dec.requirements[name])
            t0 = time.perf_counter()
            k = self.spec.names.index(name)
            policy = be.train(name, self.policies.get(name), n_steps, derive_seed(cfg.seed, k, 0))
            train_time = time.perf_counter() - t0
            trained = be.steps(policy) - rec.steps
            self.policies[name] = policy
            rec.steps += trained
            state.total_steps += trained
            self._estimate(name, state, state.iteration + 1)
            if rec.steps >= cfg.n_max:
                rec.capped = True
            record = self._evaluate(state, dec, name, trained, train_time)
            state.iteration += 1
            record["wall_time_s"] = time.perf_counter() - it_start
            state.history.append(record)
            state.elapsed_s = time.perf_counter() - t_start
            if record["guaranteed_success"] >= 1.0 - self.delta:
                state.status, state.reason = "satisfied", "the guaranteed success reaches 1 - delta"
            if self.rundir is not None:
                self.rundir.checkpoint(state, {name: policy}, be)
            self._emit("iteration", record=record)
            if state.status is not None:
                break
        if not state.history:  # ended before any training (e.g. infeasible from the start): record the plan
            record = self._evaluate(state, dec, None, 0, 0.0)
            record["iteration"] = 0
            state.history.append(record)
        state.elapsed_s = time.perf_counter() - t_start
        if self.rundir is not None:
            self.rundir.checkpoint(state, {}, be)
        return state

    def _evaluate(self, state: LoopState, dec, trained: str | None, n_steps: int, train_time: float) -> dict:
        """Replan on certified values and evaluate the composition (the curves of Figure 4)."""
        cfg, be = self.config, self.backend
        spec_c = certified_spec(self.spec, state, self.delta)
        hlm = build_hlm(spec_c)
        plan = max_reach(hlm, hlm.lower)  # guaranteed: certified p_c (Theorem 1)
        point = hlm.params({n: state.subsystems[n].estimate for n in hlm.names})
        predicted = max_reach(hlm, point)  # the paper's prediction: point estimates
        comp = be.composite(hlm, plan.policy, self.policies, cfg.rollouts, derive_seed(cfg.seed, state.iteration + 1, 0, 2))
        state.estimation_steps += comp["steps"]
        k, n = comp["successes"], comp["rollouts"]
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
            "planned_route": list(dec.path),
            "subsystems": {
                n: asdict(r) | {"requirement": (dec.requirements or {}).get(n)} for n, r in state.subsystems.items()
            },
            "route": list(plan.path),
            "predicted_success": predicted.value,
            "predicted_route": list(predicted.path),
            "guaranteed_success": plan.value,
            "empirical_success": empirical,
            "exact_success": comp.get("exact"),
        }


def summary(state: LoopState, config: ICRLConfig, spec: Spec, delta: float, tabular: bool) -> dict:
    """summary.json: the run's outcome in the documented form."""
    last = state.history[-1] if state.history else None
    reqs = last["requirements"] if last else {}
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
        "confidence": None if (tabular and config.estimator == "exact") else config.confidence,
        "empirical_success": last["empirical_success"] if last else None,
        "exact_success": (last["exact_success"] if last else None) if tabular else None,
        "subsystems": {
            c.name: {
                "requirement": reqs.get(c.name),
                "estimate": state.subsystems[c.name].estimate,
                "lower_bound": state.subsystems[c.name].lower_bound,
                "exact": state.subsystems[c.name].exact,
                "optimal": state.subsystems[c.name].optimal,
                "optimality_ratio": (
                    state.subsystems[c.name].exact / state.subsystems[c.name].optimal
                    if state.subsystems[c.name].exact is not None and state.subsystems[c.name].optimal
                    else None
                ),
                "steps": state.subsystems[c.name].steps,
                "capped": state.subsystems[c.name].capped,
            }
            for c in spec.subsystems
        },
    }
