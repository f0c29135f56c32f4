"""Any tabular model as an ICRL backend: exact verification, and training on a JAX env of the same model.

`TabularBackend` wires a `TabularMDP` and a `Spec` (subsystems as sets of the
model's states) to a `TabularTrainer`, and declares `Capability.EXACT`,
`CAPABILITY_BOUNDS` and `FINITE_ENTRY`: the loop verifies each policy table
exactly (`vcrl.verify`), bounds every p_c by sigma*, and certifies per entry
state.  Its trainers: `TabularPPOTrainer`, vcrl's JAX PPO on
`vcrl.envs.tabular_jax` (the model's own dynamics, the state index as input),
and the value-iteration `OracleTrainer`.  Systems of third-party
environments with a model (Gymnasium toy-text, static MiniGrid grids) run
through it; see `vcrl.envs.system`.
"""

from __future__ import annotations

import os

from vcrl.jaxsetup import jax_defaults

os.environ.update(jax_defaults())  # before JAX is imported: the CPU, and the compilation cache

from collections.abc import Mapping
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from vcrl.backends.trainers import JaxPPOTrainer, OracleTrainer, uniform_table
from vcrl.hlm.model import HLM
from vcrl.hlm.planning import MetaPolicy
from vcrl.icrl.backend import Capability, CompositeRollouts
from vcrl.learn import OnUpdate, TabularTrainer
from vcrl.mdp import TabularMDP
from vcrl.spec import Spec
from vcrl.trainer_names import BUILTIN_TRAINERS
from vcrl.verify import SubtaskResult, optimal_subsystem_success
from vcrl.verify.estimate import Estimate, estimate_from_counts, split_rollouts
from vcrl.verify.montecarlo import simulate_composite, simulate_subtask

TRAINERS = BUILTIN_TRAINERS
#: how a tabular backend's certified policy runs, for summary.json (`policy.executed`)
EXECUTED = (
    "its table over the model's states, sampled in float64 (vcrl.verify.montecarlo, vcrl.load_run): every "
    "estimate, certificate and composite check runs exactly this, so the guarantee is exact for it; JAX's float32 "
    "sampling only trains"
)


class TabularPPOTrainer(JaxPPOTrainer):
    """vcrl's JAX PPO on the model's JAX environment (`vcrl.envs.tabular_jax`); input: the state index."""

    def __init__(self, mdp: TabularMDP, spec: Spec, ppo: Mapping[str, Any]):
        self.mdp, self.spec, self.ppo = mdp, spec, dict(ppo)

    @cached_property
    def algo(self):
        from vcrl.envs import tabular_jax as tj
        from vcrl.learn.ppo import PPO, FunctionalEnv, PPOConfig

        env = FunctionalEnv(
            tj.reset, tj.step, tj.state_index, tj.start, n_actions=self.mdp.n_actions, n_categories=self.mdp.n_states
        )
        return PPO(env, PPOConfig(**self.ppo))

    @cached_property
    def env_params(self) -> dict[str, Any]:
        """Every subsystem's arrays, padded to one shape so that all share one compilation."""
        from vcrl.envs import tabular_jax as tj

        e = max(len(c.entry) for c in self.spec.subsystems)
        return {c.name: tj.make_params(self.mdp, c.entry, c.exit, c.horizon, e) for c in self.spec.subsystems}

    def table(self, subsystem: str, state) -> np.ndarray:
        import jax.numpy as jnp

        return self.algo.action_probs(state.params, jnp.arange(self.mdp.n_states, dtype=jnp.int32))

    def rollouts(
        self, subsystem: str, state, starts: np.ndarray, n_per_start: int, horizon: int, seed: int
    ) -> tuple[np.ndarray, int]:
        """Episodes of the policy's table on the model, sampled in float64: the certified policy itself (the JAX
        environment's float32 sampling trains, it certifies nothing)."""
        exit_states = self.spec.subsystem(subsystem).exit
        table = self.table(subsystem, state)
        return simulate_subtask(self.mdp, table, starts, exit_states, horizon, n_per_start, np.random.default_rng(seed))


def tabular_backend(
    mdp: TabularMDP,
    spec: Spec,
    trainer: str = "ppo",
    ppo: Mapping[str, Any] | None = None,
    model_based: Mapping[str, Any] | None = None,
) -> TabularBackend:
    """A model's backend with trainer `ppo` (JAX PPO on the model's JAX env), `optimal` (value iteration) or
    `model-based` (`vcrl.backends.model_based`, settings `model_based`)."""
    if trainer not in TRAINERS:
        raise ValueError(f"unknown trainer '{trainer}': choose one of {', '.join(TRAINERS)}")
    if model_based is not None and trainer != "model-based":
        raise ValueError(f"model_based settings need trainer model-based, not {trainer!r}")
    chosen: TabularTrainer
    if trainer == "optimal":
        chosen = OracleTrainer(mdp, spec)
    elif trainer == "model-based":
        from vcrl.backends.model_based import ModelBasedTrainer

        chosen = ModelBasedTrainer(mdp, spec, model_based)
    else:
        chosen = TabularPPOTrainer(mdp, spec, ppo or {})
    return TabularBackend(mdp, spec, chosen)


class TabularBackend:
    """ICRL's view of a tabular model: a trainer, exact verification, sigma* bounds, rollouts in the model."""

    capabilities = frozenset({Capability.EXACT, Capability.CAPABILITY_BOUNDS, Capability.FINITE_ENTRY})

    def __init__(self, mdp: TabularMDP, spec: Spec, trainer: TabularTrainer):
        self.mdp, self.spec, self.trainer = mdp, spec, trainer
        self._tables: dict[str, tuple[Any, np.ndarray]] = {}  # the last table per subsystem, by policy state

    def train(self, name: str, state, n_steps: int, seed: int, on_update: OnUpdate | None = None):
        return self.trainer.train(name, state, n_steps, seed, on_update)

    def steps(self, state) -> int:
        return 0 if state is None else self.trainer.steps(state)

    def table(self, name: str, state) -> np.ndarray:
        """The policy as an (S, A) table over the model's states (uniform when untrained)."""
        if state is None:
            return uniform_table(self.mdp)
        cached = self._tables.get(name)
        if cached is not None and cached[0] is state:
            return cached[1]
        table = self.trainer.table(name, state)
        self._tables[name] = (state, table)
        return table

    @cached_property
    def _optimal(self) -> dict[str, SubtaskResult]:
        """sigma*_c at every entry state, per subsystem (one finite-horizon value iteration each)."""
        return {c.name: optimal_subsystem_success(self.mdp, c) for c in self.spec.subsystems}

    def capability_bounds(self) -> dict[str, float]:
        """inf_s sigma*_c(s) per subsystem: no policy can exceed it (a sound hard upper bound on p_c)."""
        return {n: r.infimum for n, r in self._optimal.items()}

    def capability_ceilings(self) -> dict[str, float]:
        """sup_s sigma*_c(s) per subsystem over its entry states: no policy succeeds more often from any of them."""
        return {n: float(r.values.max()) for n, r in self._optimal.items()}

    def estimate(self, name: str, state, n_rollouts: int, confidence: float, seed: int) -> Estimate:
        """Rollouts from each entry state, with a Clopper-Pearson lower bound on the worst one."""
        c = self.spec.subsystem(name)
        starts = np.array(sorted(c.entry), dtype=np.int64)
        per = split_rollouts(n_rollouts, len(starts))
        if state is None:
            succ, steps = simulate_subtask(
                self.mdp, uniform_table(self.mdp), starts, c.exit, c.horizon, per, np.random.default_rng(seed)
            )
        else:
            succ, steps = self.trainer.rollouts(name, state, starts, per, c.horizon, seed)
        return estimate_from_counts(succ, np.full(len(starts), per), confidence, steps)

    def composite_rollouts(
        self, hlm: HLM, meta_policy: MetaPolicy, states: Mapping[str, Any], n_rollouts: int, seed: int
    ) -> CompositeRollouts:
        """Monte Carlo episodes of the composition in the model (the executed policy tables)."""
        tables = {n: self.table(n, states.get(n)) for n in hlm.names}
        succ, steps = simulate_composite(self.mdp, hlm, meta_policy, tables, n_rollouts, np.random.default_rng(seed))
        return CompositeRollouts(int(succ), int(n_rollouts), int(steps))

    def save(self, name: str, state, path: Path, extra: dict) -> None:
        c = self.spec.subsystem(name)
        header = {"name": c.name, "entry": _listed(c.entry), "exit": _listed(c.exit), "horizon": c.horizon}
        self.trainer.save(name, state, path, header, extra)

    def load(self, name: str, path: Path):
        return self.trainer.load(name, path)

    @property
    def policy_suffix(self) -> str:
        """The suffix of the trainer's policy files: the run directory names them <subsystem>-<steps><suffix>."""
        return self.trainer.policy_suffix

    @property
    def policy(self) -> dict:
        """The certified policy, as summary.json names it: the trainer, "sampling" or "greedy", and how it runs."""
        return {"trainer": self.trainer.name, "kind": self.trainer.kind, "executed": EXECUTED}

    def config(self) -> dict:
        section = "model_based" if self.trainer.name == "model-based" else "ppo"
        return {"trainer": self.trainer.name, section: self.trainer.config(), "policy": self.policy}


def _listed(states) -> list:
    return [list(s) if isinstance(s, tuple) else s for s in sorted(states)]
