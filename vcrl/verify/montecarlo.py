"""Monte Carlo rollouts of the composed system over a tabular MDP (the empirical curve of Figure 4).

Semantics are those of `vcrl.verify.exact.composite_success`: at a decision
state the meta-policy picks a subsystem from the state's HLM class; the
subsystem's policy runs until it first reaches its exit set (a new decision,
or success if that set is F_targ), enters an absorbing (lava) state or uses up
its horizon (both failures).  All rollouts advance together, vectorised.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from vcrl.hlm.model import HLM
from vcrl.hlm.planning import MetaPolicy
from vcrl.mdp import TabularMDP


def simulate_composite(
    mdp: TabularMDP,
    hlm: HLM,
    meta_policy: MetaPolicy,
    tables: Mapping[str, np.ndarray],
    n_rollouts: int,
    rng: np.random.Generator,
    max_decisions: int = 1000,
) -> tuple[int, int]:
    """Run `n_rollouts` episodes of the composition from the initial state; return (successes, env steps)."""
    n_s, m = mdp.n_states, hlm.n_subsystems
    cls = np.array([hlm.class_of(s) for s in mdp.states], dtype=np.int64)
    exit_mask = np.zeros((m, n_s), bool)
    horizon = np.zeros(m, dtype=np.int64)
    to_target = np.zeros(m, bool)
    pi = np.zeros((m, n_s, mdp.n_actions))
    for k, c in enumerate(hlm.spec.subsystems):
        exit_mask[k, mdp.indices(c.exit)] = True
        horizon[k] = c.horizon
        to_target[k] = c.exit == hlm.spec.task.target
        if c.name in tables:
            pi[k] = tables[c.name]
    exit_mask &= ~mdp.absorbing
    meta = np.zeros((hlm.n_states, m))
    for s, row in enumerate(meta_policy.rows):
        for k, v in row.items():
            meta[s, k] = v
    outcome_cdf = np.cumsum(mdp.probs, axis=2)
    pi_cdf = np.cumsum(pi, axis=2)
    meta_cdf = np.cumsum(meta, axis=1)

    state = np.full(n_rollouts, mdp.index[hlm.spec.task.initial_state], dtype=np.int64)
    active = np.full(n_rollouts, -1, dtype=np.int64)
    left = np.zeros(n_rollouts, dtype=np.int64)
    decisions = np.zeros(n_rollouts, dtype=np.int64)
    status = np.zeros(n_rollouts, dtype=np.int8)  # 0 running, 1 success, 2 failure
    steps = 0

    def decide(idx: np.ndarray) -> None:
        c = cls[state[idx]]
        goal = c == hlm.goal
        status[idx[goal]] = 1
        idx, c = idx[~goal], c[~goal]
        u = rng.random(len(idx))
        k = (u[:, None] >= meta_cdf[c]).sum(axis=1)
        none = (k >= m) | (meta_cdf[c, -1] <= u) | (decisions[idx] >= max_decisions)
        status[idx[none]] = 2
        idx, k = idx[~none], k[~none]
        active[idx], left[idx] = k, horizon[k]
        decisions[idx] += 1
        # a subsystem started inside its own exit set has succeeded at once
        done = exit_mask[k, state[idx]]
        if done.any():
            finish(idx[done])

    def finish(idx: np.ndarray) -> None:
        tgt = to_target[active[idx]]
        status[idx[tgt]] = 1
        if (~tgt).any():
            decide(idx[~tgt])

    decide(np.arange(n_rollouts))
    while True:
        idx = np.flatnonzero(status == 0)
        if len(idx) == 0:
            break
        k, s = active[idx], state[idx]
        a = (rng.random(len(idx))[:, None] >= pi_cdf[k, s]).sum(axis=1).clip(0, mdp.n_actions - 1)
        o = (rng.random(len(idx))[:, None] >= outcome_cdf[s, a]).sum(axis=1).clip(0, mdp.probs.shape[2] - 1)
        state[idx] = mdp.next_states[s, a, o]
        left[idx] -= 1
        steps += len(idx)
        lava = mdp.absorbing[state[idx]]
        status[idx[lava]] = 2
        reached = ~lava & exit_mask[k, state[idx]]
        timeout = ~lava & ~reached & (left[idx] <= 0)
        status[idx[timeout]] = 2
        if reached.any():
            finish(idx[reached])
    return int((status == 1).sum()), steps
