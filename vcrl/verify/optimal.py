"""sigma*_c: the best reach probability within T_c steps that any policy attains, by value iteration.

One finite-horizon value iteration serves four uses: `optimal_subtask_success`
(sigma*_c, a hard cap on p_c that no training can beat), `optimal_q_values`
(the Q-values with T steps to go), `greedy_stage_actions` (the greedy action
with k steps to go, every k: an optimal policy that reads the clock) and
`greedy_optimal_table` (its last row: the `optimal` trainer's deterministic
stationary policy). The recursion, with exit and
lava states held fixed (lava wins, as everywhere in this package):

    V_0 = 1_F,  Q_k(s, a) = sum_s' P(s, a, s') V_{k-1}(s'),  V_k = max_a Q_k off F and lava.

`optimal_subtask_success(..., avoid=A)` is the constrained variant, PCTL's
Pmax [ !A U<=T F ]: states of A fail like lava (and win over F), so it is
the best success of policies that never enter A, for example a subsystem
that must not leave its room.
"""

from __future__ import annotations

import weakref
from collections import deque
from collections.abc import Collection

import numpy as np
import scipy.sparse as sp

from vcrl.mdp import TabularMDP
from vcrl.spec import Spec, State, Subsystem
from vcrl.verify.policies import reach_q_values
from vcrl.verify.subtask import SubtaskResult, _check_horizon, _exit_mask, _state_indices, _subtask_result
from vcrl.verify.successors import _successors

_TIE = 1e-12  # greedy_optimal_table: actions this close to the best Q-value count as optimal


_STEPS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _step_matrix(mdp: TabularMDP) -> sp.csr_matrix:
    """P as a sparse (S * A, S) matrix over distinct successors: row s * A + a holds P(s, a, .)."""
    cached = _STEPS.get(mdp)
    if cached is None:
        succ = _successors(mdp)
        n, a, width = succ.weight.shape
        cached = sp.csr_matrix(
            (succ.weight.ravel(), np.repeat(succ.succ, a, axis=0).ravel(), np.arange(0, n * a * width + 1, width)),
            shape=(n * a, n),
        )
        _STEPS[mdp] = cached
    return cached


def _backup(mdp: TabularMDP, value: np.ndarray) -> np.ndarray:
    """Q(s, a) = sum_s' P(s, a, s') value(s'): shape (S, A)."""
    return (_step_matrix(mdp) @ value).reshape(mdp.n_states, mdp.n_actions)


def _value_stages(mdp: TabularMDP, exit_mask: np.ndarray, steps: int, avoid: np.ndarray | None = None):
    """(V_k, Q_k) for k = 0..steps of the recursion above (Q_0 is None), one backup per stage; exit_mask
    already excludes lava, and `avoid` states stay at 0."""
    free = ~exit_mask & ~mdp.absorbing
    if avoid is not None:
        exit_mask, free = exit_mask & ~avoid, free & ~avoid
    value = exit_mask.astype(float)
    yield value, None
    for _ in range(steps):
        q = _backup(mdp, value)
        value = np.where(free, q.max(axis=1), value)
        yield value, q


def _optimal_values(mdp: TabularMDP, exit_mask: np.ndarray, steps: int, avoid: np.ndarray | None = None) -> np.ndarray:
    """V_steps of the recursion above."""
    return deque(_value_stages(mdp, exit_mask, steps, avoid), maxlen=1)[0][0]


def optimal_q_values(mdp: TabularMDP, exit_states: Collection[State], horizon: int) -> np.ndarray:
    """Q_T(s, a): the best probability of reaching the exit set within `horizon` steps after action a in s.

    Shape (S, A); Q_T = backup of V_{T-1}, so max_a Q_T = sigma*_c off the exit
    set and lava. Needs horizon >= 1.
    """
    horizon = _check_horizon(horizon)
    if horizon < 1:
        raise ValueError("Q-values need a horizon of at least 1")
    return _backup(mdp, _optimal_values(mdp, _exit_mask(mdp, exit_states), horizon - 1))


def greedy_stage_actions(mdp: TabularMDP, exit_states: Collection[State], horizon: int) -> np.ndarray:
    """Row k - 1: for every state, the action greedy in Q_k (k steps to go), k = 1..horizon; shape (T, S), int64.

    Executing row T - t - 1 at step t is an optimal policy, which attains
    sigma*_c.  Many actions tie at success ~1 with k steps to go; among those
    within 1e-12 of the best, the one best for discounted reachability
    (`reach_q_values`, discount 0.99, 4 T iterations) wins, else a tied policy
    may turn on the spot forever; remaining ties go to the lowest action index.
    """
    horizon = _check_horizon(horizon)
    if horizon < 1:
        raise ValueError("greedy actions need a horizon of at least 1")
    fast = reach_q_values(mdp, exit_states, discount=0.99, iterations=4 * horizon)
    out = np.empty((horizon, mdp.n_states), np.int64)
    stages = _value_stages(mdp, _exit_mask(mdp, exit_states), horizon)
    next(stages)  # V_0
    for k, (_, q) in enumerate(stages):
        out[k] = np.where(q >= q.max(axis=1, keepdims=True) - _TIE, fast, -np.inf).argmax(axis=1)
    return out


def greedy_optimal_table(mdp: TabularMDP, exit_states: Collection[State], horizon: int) -> np.ndarray:
    """The deterministic stationary policy greedy in Q_T (`greedy_stage_actions`' last row), as an (S, A) 0/1 table.

    sigma*_c needs a policy that depends on the steps left, so this table can
    fall short of it (labyrinth c4: 0.9755 against 0.9877).
    """
    actions = greedy_stage_actions(mdp, exit_states, horizon)[-1]
    table = np.zeros((mdp.n_states, mdp.n_actions))
    table[np.arange(mdp.n_states), actions] = 1.0
    return table


def optimal_subtask_success(
    mdp: TabularMDP,
    entry: Collection[State],
    exit: Collection[State],
    horizon: int,
    *,
    avoid: Collection[State] = (),
) -> SubtaskResult:
    """sigma*_c(s) = max over all policies of P^s(<>_{<=T} F_c), by finite-horizon value iteration (V_T above).

    For a finite-horizon reachability objective a deterministic policy that
    depends on (state, steps left) is optimal among all history-dependent
    ones, so V_T is the best any policy can do; its infimum over I_c is a
    hard cap on p_c, like the refinement's UBConst (Section 5.2), that no training can beat.
    With `avoid`, the best of the policies that never enter those states
    (Pmax [ !avoid U<=T F_c ]); an entry state in `avoid` fails at once.
    """
    horizon = _check_horizon(horizon)
    entry_idx = _state_indices(mdp, entry, "entry")
    mask, avoid = None, list(avoid)
    if avoid:
        mask = np.zeros(mdp.n_states, bool)
        mask[_state_indices(mdp, avoid, "avoid")] = True
    value = _optimal_values(mdp, _exit_mask(mdp, exit), horizon, mask)
    return _subtask_result(mdp, entry_idx, np.clip(value, 0.0, 1.0), horizon)


def optimal_subsystem_success(mdp: TabularMDP, subsystem: Subsystem) -> SubtaskResult:
    """`optimal_subtask_success` for a `vcrl.spec.Subsystem`."""
    return optimal_subtask_success(mdp, subsystem.entry, subsystem.exit, subsystem.horizon)


def optimal_upper_bounds(mdp: TabularMDP, spec: Spec) -> dict[str, float]:
    """inf_s sigma*_c(s) per subsystem name: hard caps for `Spec.with_estimates(upper_bounds=...)`."""
    return {c.name: optimal_subsystem_success(mdp, c).infimum for c in spec.subsystems}
