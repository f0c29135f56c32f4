"""A system with a model as an ICRL backend: trained and verified on the model, checked in the real environment.

`SystemBackend` is a `TabularBackend` (exact verification, sigma* caps and
training on the system's tabular model) whose rollouts run in the *real*
Gymnasium environment the system file names, never in the model: the
model's fidelity was checked when the file loaded (`vcrl.envs.fidelity`),
and the empirical composite check (`composite_rollouts`, also `vcrl verify`'s
fresh check) and the subsystem estimates (`estimate`) are what the
environment itself does with the certified policies.  So a model that does
not stand for the environment shows as an empirical success below the
guarantee, which the loop reports as `contradicted`.

An episode starts a fresh environment episode (`StateAccess.new_episode`,
seeded per episode) and puts it in the task's initial state (or a
subsystem's entry state); at each step the running subsystem's policy table
is read at the model state read from the environment, and the action goes to
`env.step` (for MiniGrid after vcrl's slip: the executed action is drawn
from row `chosen` of the slip matrix, as `SlipWrapper` does).  The
semantics are those of `vcrl.verify.composite`: a subsystem runs until it
first reaches its exit set (a decision by the meta-policy over HLM classes,
or success when that exit set is the target), enters a failure (absorbing)
state, or uses up T_c; a failure state is a failure even where it lies in an
exit set.  Where the environment ends the episode (`terminated`) elsewhere,
nothing more can happen: the model's terminal states are self-loops, so a
subsystem that must act there fails.  `truncated` is ignored (vcrl's horizons
bound every subsystem); a state the model does not know ends the episode as a
failure.  Seeded and deterministic: one generator for episode seeds, one for
actions, meta-policy and slip draws.
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import cached_property
from typing import Any

import numpy as np

from vcrl.backends.tabular import TabularBackend
from vcrl.envs.fidelity import state_access
from vcrl.envs.system import System, make_env
from vcrl.hlm.model import HLM
from vcrl.hlm.planning import MetaPolicy
from vcrl.icrl.backend import CompositeRollouts
from vcrl.learn import TabularTrainer
from vcrl.verify.estimate import Estimate, estimate_from_counts, split_rollouts
from vcrl.verify.subtask import _exit_mask

_SUCCESS, _FAIL = -1, -2
MAX_DECISIONS = 1000  # meta-policy decisions per composite episode (as vcrl.verify.montecarlo)


class SystemBackend(TabularBackend):
    """A model system's backend: the model for training and exact verification, the environment for rollouts."""

    def __init__(self, system: System, trainer: TabularTrainer):
        assert system.mdp is not None and system.model is not None
        super().__init__(system.mdp, system.spec, trainer)
        self.system = system
        self.fidelity = system.fidelity  # the fidelity check's report (None if the file was loaded unchecked)
        self.access = state_access(system.model, system.seed)
        self._env: Any = None
        self._slip_cdf: np.ndarray | None = None
        if system.model == "minigrid":
            from vcrl.envs.minigrid_model import _slip

            slip = system.slip or {}
            self._slip_cdf = np.cumsum(
                _slip(float(slip.get("probability", 0.0)), str(slip.get("convention", "paper"))), axis=1
            )

    @property
    def policy(self) -> dict:
        """The certified policy, as summary.json names it; it runs in the real environment (see the module)."""
        return super().policy | {
            "executed": "its table over the model's states, read at the real environment's state and sampled in "
            "float64: every estimate, certificate and composite check runs it in the environment itself"
        }

    def _environment(self) -> Any:
        if self._env is None:
            self._env = make_env(self.system.env, self.system.source)
            self._env.reset(seed=self.system.seed)
        return self._env

    def _run(
        self, env: Any, state: int, k: int, tables: np.ndarray, rng: np.random.Generator, ended: bool
    ) -> tuple[int, bool, int, int]:
        """Run subsystem k from model state `state` in `env`: (outcome, ended, state, steps), the outcome
        _SUCCESS (its exit set reached, at `state`) or _FAIL."""
        mdp, c = self.mdp, self.spec.subsystems[k]
        exits = self._exits[k]
        if exits[state]:
            return _SUCCESS, ended, state, 0
        cdf = tables[k]
        for t in range(c.horizon):
            if ended:
                return _FAIL, ended, state, t
            a = min(int(np.searchsorted(cdf[state], rng.random(), side="right")), mdp.n_actions - 1)
            if self._slip_cdf is not None:
                a = min(int(np.searchsorted(self._slip_cdf[a], rng.random(), side="right")), mdp.n_actions - 1)
            _, _, terminated, _, _ = env.step(a)
            ended = bool(terminated)
            nxt = mdp.index.get(self.access.read(env))
            if nxt is None:  # the environment left the model's states: nothing the model can say
                return _FAIL, True, state, t + 1
            state = nxt
            if mdp.absorbing[state]:
                return _FAIL, ended, state, t + 1
            if exits[state]:
                return _SUCCESS, ended, state, t + 1
        return _FAIL, ended, state, c.horizon

    def _start(self, env: Any, state, seed: int) -> int:
        self.access.new_episode(env, seed)
        self.access.place(env, state)
        return self.mdp.index[state]

    @cached_property
    def _exits(self) -> list[np.ndarray]:
        """Per subsystem, its exit states that are not failure states (failure wins)."""
        return [_exit_mask(self.mdp, c.exit) for c in self.spec.subsystems]

    def _cdfs(self, states: Mapping[str, Any]) -> np.ndarray:
        return np.stack([np.cumsum(self.table(c.name, states.get(c.name)), axis=1) for c in self.spec.subsystems])

    def estimate(self, name: str, state, n_rollouts: int, confidence: float, seed: int) -> Estimate:
        """Episodes of `name` in the real environment from each entry state (split evenly), with the
        Clopper-Pearson lower bound on the worst one."""
        k = self.spec.names.index(name)
        c = self.spec.subsystems[k]
        starts = sorted(c.entry, key=self.mdp.index.__getitem__)
        per = split_rollouts(n_rollouts, len(starts))
        tables = self._cdfs({name: state})
        env = self._environment()
        seeds = np.random.default_rng(seed).integers(2**31, size=(len(starts), per))
        rng = np.random.default_rng([seed, 1])
        succ, steps = np.zeros(len(starts), dtype=np.int64), 0
        for i, s0 in enumerate(starts):
            for e in range(per):
                at = self._start(env, s0, int(seeds[i, e]))
                outcome, _, _, n = self._run(env, at, k, tables, rng, False)
                succ[i] += outcome == _SUCCESS
                steps += n
        return estimate_from_counts(succ, np.full(len(starts), per), confidence, steps)

    def composite_rollouts(
        self, hlm: HLM, meta_policy: MetaPolicy, states: Mapping[str, Any], n_rollouts: int, seed: int
    ) -> CompositeRollouts:
        """Episodes of the composition in the real environment from the initial state (see the module docstring)."""
        spec = self.spec
        tables = self._cdfs(states)
        to_target = [c.exit == spec.task.target for c in spec.subsystems]
        env = self._environment()
        seeds = np.random.default_rng(seed).integers(2**31, size=n_rollouts)
        rng = np.random.default_rng([seed, 1])
        s0 = spec.task.initial_state
        wins, steps = 0, 0
        for e in range(n_rollouts):
            state = self._start(env, s0, int(seeds[e]))
            ended, decisions = False, 0
            while True:
                h = hlm.class_of(self.mdp.states[state])
                if h == hlm.goal:
                    wins += 1
                    break
                k = meta_policy.draw(h, rng.random()) if meta_policy.rows[h] else None
                decisions += 1
                if k is None or decisions > MAX_DECISIONS:
                    break
                outcome, ended, state, n = self._run(env, state, k, tables, rng, ended)
                steps += n
                if outcome == _FAIL:
                    break
                if to_target[k]:
                    wins += 1
                    break
        return CompositeRollouts(wins, int(n_rollouts), steps)
