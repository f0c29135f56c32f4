"""Monte Carlo rollouts over a tabular MDP: one subsystem from its entry states, or the composed system.

Semantics are those of the exact computations (`vcrl.verify.subtask`,
`vcrl.verify.composite`): a subsystem's policy runs until it first reaches its
exit set (success, or for the composition a new decision, or success if that
set is F_targ), enters an absorbing (lava) state or uses up its horizon (both
failures). Lava wins: an absorbing state fails even in an exit set or the
target, and a run started on one (a subsystem's, or the composition's
initial state) fails at once. At a decision state the meta-policy picks a
subsystem from the state's HLM class. Runs advance in lockstep, vectorised
(all runs of the composition; the runs from one start state of a subsystem);
actions and outcomes are drawn by `vcrl.verify.sampling.sample_categorical`.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence

import numpy as np

from vcrl.hlm.model import HLM
from vcrl.hlm.planning import MetaPolicy
from vcrl.mdp import TabularMDP
from vcrl.spec import State
from vcrl.verify.sampling import sample_categorical
from vcrl.verify.subtask import _exit_mask


def _start_index(mdp: TabularMDP, state) -> int:
    """MDP index of a start state; an array or list row (x, y, d) stands for the tuple state."""
    if isinstance(state, (np.ndarray, list)):
        state = tuple(int(v) for v in state)
    return mdp.index[state]


def simulate_subtask(
    mdp: TabularMDP,
    table: np.ndarray,
    starts: Sequence[State] | np.ndarray,
    exit_states: Collection[State],
    horizon: int,
    n_per_start: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, int]:
    """`n_per_start` runs of a subsystem's (S, A) policy table from each start state: (successes per start, env steps).

    A run succeeds when it first enters the exit set (lava excluded) within
    `horizon` steps, at once if it starts there; lava and timeouts fail.
    `starts` lists MDP states, or is an integer array of state rows such as
    (x, y, d). Start states are run one after another, each batch of runs in
    lockstep: every step draws the active runs' actions, then their outcomes.
    """
    table = np.asarray(table)
    if table.shape != (mdp.n_states, mdp.n_actions):
        raise ValueError(f"a policy table must have shape ({mdp.n_states}, {mdp.n_actions}), got {table.shape}")
    exit_mask = _exit_mask(mdp, exit_states)
    action_cdf = np.cumsum(table, axis=1)
    outcome_cdf = np.cumsum(mdp.probs, axis=2)
    succ = np.zeros(len(starts), np.int64)
    steps = 0
    for i, row in enumerate(starts):
        s = np.full(n_per_start, _start_index(mdp, row))
        alive = ~exit_mask[s] & ~mdp.absorbing[s]
        won = exit_mask[s].copy()
        for _ in range(horizon):
            idx = np.flatnonzero(alive)
            if len(idx) == 0:
                break
            a = sample_categorical(rng, action_cdf[s[idx]])
            o = sample_categorical(rng, outcome_cdf[s[idx], a])
            s[idx] = mdp.next_states[s[idx], a, o]
            steps += len(idx)
            hit = exit_mask[s[idx]]
            won[idx[hit]] = True
            alive[idx[hit | mdp.absorbing[s[idx]]]] = False
        succ[i] = int(won.sum())
    return succ, steps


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
        """Decisions at the runs' states; a subsystem started inside its own exit set has succeeded at once, so
        those runs decide again at once (a loop, bounded by max_decisions, not a recursion)."""
        while len(idx):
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
            idx = idx[exit_mask[k, state[idx]]]  # done at once: completed where they started
            tgt = to_target[active[idx]]
            status[idx[tgt]] = 1
            idx = idx[~tgt]

    def finish(idx: np.ndarray) -> None:
        tgt = to_target[active[idx]]
        status[idx[tgt]] = 1
        if (~tgt).any():
            decide(idx[~tgt])

    if mdp.absorbing[mdp.index[hlm.spec.task.initial_state]]:  # lava: every run fails at once, target or not
        return 0, 0
    decide(np.arange(n_rollouts))
    while True:
        idx = np.flatnonzero(status == 0)
        if len(idx) == 0:
            break
        run, at = active[idx], state[idx]
        a = sample_categorical(rng, pi_cdf[run, at])
        o = sample_categorical(rng, outcome_cdf[at, a])
        state[idx] = mdp.next_states[at, a, o]
        left[idx] -= 1
        steps += len(idx)
        lava = mdp.absorbing[state[idx]]
        status[idx[lava]] = 2
        reached = ~lava & exit_mask[run, state[idx]]
        timeout = ~lava & ~reached & (left[idx] <= 0)
        status[idx[timeout]] = 2
        if reached.any():
            finish(idx[reached])
    return int((status == 1).sum()), steps
