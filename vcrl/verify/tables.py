"""Subsystem policies as validated (S, A) tables of action probabilities.

A subsystem policy is a stationary Markov policy over the MDP's states: an
(S, A) array, a (B, S, A) batch of them, or a callable evaluated once on all
states (see `policy_table`). Rows must be probability distributions (to
1e-9); meta-policy rows, checked by the same `_check_rows`, may sum to less.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from vcrl.mdp import TabularMDP

PolicyLike = np.ndarray | Callable[[np.ndarray], np.ndarray]
_ATOL = 1e-9  # tolerance on probability rows (policy and meta-policy)


def policy_table(mdp: TabularMDP, policy: PolicyLike, observations: np.ndarray | None = None) -> np.ndarray:
    """A subsystem policy as an (S, A) table of action probabilities, validated.

    `policy` is either an (S, A) array, or a callable evaluated once on all
    states at the same time: it receives `observations` (an array whose first
    axis runs over the MDP's states, e.g. one-hot or (x, y, d) rows) or, when
    that is None, the int64 state indices `np.arange(S)`, and must return an
    (S, A) array. Rows must be probability distributions (to 1e-9).
    """
    n, a = mdp.n_states, mdp.n_actions
    if callable(policy):
        x = np.arange(n, dtype=np.int64) if observations is None else np.asarray(observations)
        if len(x) != n:
            raise ValueError(f"observations must have one row per state ({n}), got {len(x)}")
        table = np.asarray(policy(x), dtype=float)
    else:
        table = np.asarray(policy, dtype=float)
    if table.shape != (n, a):
        raise ValueError(f"a policy must give an (S, A) = ({n}, {a}) table, got shape {table.shape}")
    _check_rows(table, "policy")
    return table


def _check_rows(table: np.ndarray, what: str, exact_one: bool = True) -> None:
    if not np.all(np.isfinite(table)) or np.any(table < -_ATOL):
        raise ValueError(f"{what} probabilities must be finite and non-negative")
    sums = table.sum(axis=-1)
    bad = np.abs(sums - 1.0) > _ATOL if exact_one else sums > 1.0 + _ATOL
    if np.any(bad):
        where = np.argwhere(bad)[0]
        raise ValueError(f"{what} row {tuple(int(i) for i in where)} sums to {sums[tuple(where)]!r}, not 1")


def _stack_policies(mdp: TabularMDP, policies, observations) -> np.ndarray:
    """One policy (S, A) or a batch (B, S, A) as a validated (B, S, A) array."""
    if callable(policies):
        return policy_table(mdp, policies, observations)[None]
    arr = np.asarray(policies, dtype=float)
    if arr.ndim == 2:
        return policy_table(mdp, arr)[None]
    if arr.ndim != 3 or arr.shape[1:] != (mdp.n_states, mdp.n_actions):
        raise ValueError(f"a policy batch must have shape (B, {mdp.n_states}, {mdp.n_actions}), got {arr.shape}")
    _check_rows(arr, "policy")
    return arr
