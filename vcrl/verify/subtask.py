"""sigma_c(s) = P^s(<>_{<=T_c} F_c | pi_c), exactly: finite-horizon reachability of one subsystem (Section 3.2).

Theorem 1 needs its infimum over I_c (Section 5.1). Conventions, shared by
every exact computation in this package:

* Lava wins: an absorbing state fails even if it lies in an exit set, and a
  subsystem started on one fails at once.
* An entry state that lies in the subsystem's own exit set succeeds at step 0.
* Horizon 0 allows no step.
"""

from __future__ import annotations

from collections.abc import Collection, Iterable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from vcrl.mdp import TabularMDP
from vcrl.spec import State, Subsystem
from vcrl.verify.successors import _chain, _Successors, _successors
from vcrl.verify.tables import PolicyLike, _stack_policies, policy_table


def _state_indices(mdp: TabularMDP, states: Iterable[State], what: str) -> np.ndarray:
    states = list(states)
    if not states:
        raise ValueError(f"the {what} set is empty")
    unknown = [s for s in states if s not in mdp.index]
    if unknown:
        raise KeyError(f"{what} states not in the MDP: {unknown[:5]!r}")
    return mdp.indices(states)


def _check_horizon(horizon) -> int:
    if isinstance(horizon, bool) or int(horizon) != horizon or horizon < 0:
        raise ValueError(f"the horizon must be a non-negative integer, got {horizon!r}")
    return int(horizon)


def _exit_mask(mdp: TabularMDP, exit_states) -> np.ndarray:
    mask = np.zeros(mdp.n_states, bool)
    mask[_state_indices(mdp, exit_states, "exit")] = True
    return mask & ~mdp.absorbing  # lava wins


def _exit_values(
    succ: _Successors, chain: np.ndarray, group: np.ndarray, n_groups: int, lava: np.ndarray, horizon: int
) -> np.ndarray:
    """V[b, s, g] = P(the first exit-set state reached within `horizon` steps lies in group g | s).

    `group[s]` is the exit group of state s, or -1 for a non-exit state; lava
    states must already carry -1. Backward recursion (Section 3.2's
    P^s(<>_{<=T} F)), written on the transient states Q = non-exit, non-lava:
    V_0 = 0 and V_k = Q_pi V_{k-1} + b_pi, where b_pi[s, g] is the one-step
    probability of entering group g; exit states then get their indicator.
    The B chains are stacked into one block-diagonal CSR matrix, so each of
    the `horizon` steps is one sparse product.
    """
    b_n, n, width = chain.shape
    if n_groups == 0:  # every exit state is lava: nothing can succeed
        return np.zeros((b_n, n, 0))
    nxt = succ.succ
    transient = (group < 0) & ~lava
    nxt_group = np.where(transient[:, None], group[nxt], -1)  # (S, J): group entered, from transient rows
    rhs = np.stack([np.einsum("bsj,sj->bs", chain, (nxt_group == g).astype(float)) for g in range(n_groups)], axis=-1)
    q_data = chain * (transient[nxt] & transient[:, None])
    values = np.zeros((b_n * n, n_groups))
    if horizon > 0:
        offsets = (np.arange(b_n, dtype=np.int64) * n)[:, None, None]
        q = sp.csr_matrix(
            (q_data.ravel(), (nxt[None] + offsets).ravel(), np.arange(0, b_n * n * width + 1, width)),
            shape=(b_n * n, b_n * n),
        )
        flat_rhs = rhs.reshape(b_n * n, n_groups)
        if n_groups == 1:
            v, r = values[:, 0], flat_rhs[:, 0]
            for _ in range(horizon):
                v = q @ v + r
            values[:, 0] = v
        else:
            for _ in range(horizon):
                values = q @ values + flat_rhs
    values = np.clip(values.reshape(b_n, n, n_groups), 0.0, 1.0)  # rounding can leave 1 + 1e-16
    exits = np.flatnonzero(group >= 0)
    values[:, exits, :] = 0.0
    values[:, exits, group[exits]] = 1.0
    return values


_CHUNK = 128  # policies per block-diagonal matrix: large enough to amortise, small enough for the cache


def _exit_rows(
    succ: _Successors,
    pi: np.ndarray,
    group: np.ndarray,
    n_groups: int,
    lava: np.ndarray,
    horizon: int,
    rows: np.ndarray,
) -> np.ndarray:
    """`_exit_values` for a (B, S, A) policy batch, in chunks, keeping only the given state rows."""
    out = np.empty((len(pi), len(rows), n_groups))
    for i in range(0, len(pi), _CHUNK):
        chain = _chain(succ, pi[i : i + _CHUNK])
        out[i : i + _CHUNK] = _exit_values(succ, chain, group, n_groups, lava, horizon)[:, rows]
    return out


@dataclass(frozen=True)
class SubtaskResult:
    """sigma_c(s) for every entry state s of a subtask, and the summaries Theorem 1 and ICRL use.

    `values[i]` belongs to `entry[i]` (entry states in MDP index order);
    `state_values` holds sigma_c(s) for every MDP state, entry or not (None
    where only the entry states were kept).
    """

    entry: tuple[State, ...]
    entry_index: np.ndarray
    values: np.ndarray
    state_values: np.ndarray | None
    horizon: int

    @property
    def infimum(self) -> float:
        """inf over I_c of sigma_c: the certified p_c of Section 5.1 (what Theorem 1 needs)."""
        return float(self.values.min())

    @property
    def argmin(self) -> State:
        """An entry state attaining the infimum (the first in index order)."""
        return self.entry[int(np.argmin(self.values))]

    @property
    def mean(self) -> float:
        """The mean over entry states: what uniform-entry rollouts estimate, not a bound."""
        return float(self.values.mean())

    def as_dict(self) -> dict[State, float]:
        return {s: float(v) for s, v in zip(self.entry, self.values, strict=True)}


def _subtask_result(mdp: TabularMDP, entry_idx: np.ndarray, state_values: np.ndarray, horizon: int) -> SubtaskResult:
    return SubtaskResult(
        entry=tuple(mdp.states[i] for i in entry_idx),
        entry_index=entry_idx,
        values=state_values[entry_idx].copy(),
        state_values=state_values,
        horizon=int(horizon),
    )


def subtask_success(
    mdp: TabularMDP,
    policy: PolicyLike,
    entry: Collection[State],
    exit: Collection[State],
    horizon: int,
    *,
    observations: np.ndarray | None = None,
) -> SubtaskResult:
    """sigma_c(s) = P^s(<>_{<=T} F_c | pi) for every entry state, exactly (Section 3.2).

    The exit set and lava are absorbing, success and failure respectively;
    `policy` is an (S, A) table or a callable (see `policy_table`). Costs
    `horizon` sparse matrix-vector products with about S x (distinct
    successors) entries.
    """
    horizon = _check_horizon(horizon)
    entry_idx = _state_indices(mdp, entry, "entry")
    group = np.where(_exit_mask(mdp, exit), 0, -1)
    pi = policy_table(mdp, policy, observations)[None]
    succ = _successors(mdp)
    values = _exit_values(succ, _chain(succ, pi), group, 1, mdp.absorbing, horizon)[0, :, 0]
    return _subtask_result(mdp, entry_idx, values, horizon)


def subsystem_success(
    mdp: TabularMDP, subsystem: Subsystem, policy: PolicyLike, *, observations: np.ndarray | None = None
) -> SubtaskResult:
    """`subtask_success` for a `vcrl.spec.Subsystem` (its I_c, F_c and T_c)."""
    return subtask_success(mdp, policy, subsystem.entry, subsystem.exit, subsystem.horizon, observations=observations)


def subtask_success_batch(
    mdp: TabularMDP, policies: np.ndarray, entry: Collection[State], exit: Collection[State], horizon: int
) -> np.ndarray:
    """sigma_c at the entry states (index order) for a batch of (B, S, A) policy tables: shape (B, |I_c|)."""
    horizon = _check_horizon(horizon)
    entry_idx = _state_indices(mdp, entry, "entry")
    group = np.where(_exit_mask(mdp, exit), 0, -1)
    pi = _stack_policies(mdp, policies, None)
    return _exit_rows(_successors(mdp), pi, group, 1, mdp.absorbing, horizon, entry_idx)[..., 0]
