"""Exact verification of subsystems and their composition over a tabular MDP.

Three quantities, all computed exactly (up to floating point) from a
`TabularMDP`, with no sampling:

* sigma_c(s) = P^s(<>_{<=T_c} F_c | pi_c), the probability that subsystem c's
  policy reaches its exit set within its horizon (Section 3.2), for every
  entry state; Theorem 1 needs its infimum over I_c (Section 5.1).
* sigma*_c(s), the best such probability any policy can reach.
* P^{s_0}(<> F_targ | pi, pi_c1..pi_cm), the success probability of the
  composed system (Section 3.3): a meta-policy stationary over HLM classes
  picks a subsystem at each decision state, the subsystem runs until it first
  reaches its own exit set (a new decision), exhausts its horizon (failure) or
  enters an absorbing (lava) state (failure); completing a subsystem whose
  exit set is F_targ is success.

Conventions shared by every function here:

* Lava wins: an absorbing state fails even if it lies in an exit set, and a
  subsystem started on one fails at once.
* An entry state that lies in the subsystem's own exit set succeeds at step 0.
* A meta-policy row that sums to less than 1 stops (fails) with the rest.
* Subsystem policies are stationary Markov policies over the MDP's states:
  an (S, A) table of action probabilities, or a callable; see `policy_table`.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Union

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order
from scipy.sparse.linalg import spsolve_triangular

from vcrl.hlm.model import HLM, build_hlm
from vcrl.hlm.planning import MetaPolicy
from vcrl.mdp import TabularMDP
from vcrl.spec import Spec, State, Subsystem

PolicyLike = Union[np.ndarray, Callable[[np.ndarray], np.ndarray]]
_ATOL = 1e-9  # tolerance on probability rows (policy and meta-policy)


# --------------------------------------------------------------------------- policies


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


# --------------------------------------------------------------------------- compressed dynamics


@dataclass(frozen=True, eq=False)
class _Successors:
    """Distinct successors per state: succ[s, j] and R[s, a, j] = P(s -a-> succ[s, j]).

    The (S, A, K) table can list one successor under several outcomes (the
    slip model does); merging them gives the narrowest fixed-width form, and
    P_pi[s, j] = sum_a pi(s, a) R[s, a, j] is then one small product.
    """

    succ: np.ndarray  # (S, J) int64, padded with s itself at zero probability
    weight: np.ndarray  # (S, A, J) float64


_SUCCESSORS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _successors(mdp: TabularMDP) -> _Successors:
    cached = _SUCCESSORS.get(mdp)
    if cached is not None:
        return cached
    n, a, k = mdp.next_states.shape
    s_idx = np.broadcast_to(np.arange(n)[:, None, None], (n, a, k)).ravel()
    a_idx = np.broadcast_to(np.arange(a)[None, :, None], (n, a, k)).ravel()
    nxt, prob = mdp.next_states.ravel().astype(np.int64), mdp.probs.ravel()
    keep = prob > 0
    s_idx, a_idx, nxt, prob = s_idx[keep], a_idx[keep], nxt[keep], prob[keep]
    pairs, inverse = np.unique(s_idx * n + nxt, return_inverse=True)
    pair_state = pairs // n
    first = np.searchsorted(pair_state, np.arange(n))  # every state has >= 1 successor
    slot = np.arange(len(pairs)) - first[pair_state]
    width = int(slot.max()) + 1
    succ = np.repeat(np.arange(n, dtype=np.int64)[:, None], width, axis=1)
    succ[pair_state, slot] = pairs % n
    weight = np.zeros((n, a, width))
    np.add.at(weight, (s_idx, a_idx, slot[inverse]), prob)
    out = _Successors(succ, weight)
    _SUCCESSORS[mdp] = out
    return out


def _chain(succ: _Successors, pi: np.ndarray) -> np.ndarray:
    """P_pi[b, s, j]: the Markov chain induced by each policy of a (B, S, A) batch."""
    return np.einsum("bsa,saj->bsj", pi, succ.weight, optimize=True)


# --------------------------------------------------------------------------- finite-horizon reachability


def _exit_values(succ: _Successors, chain: np.ndarray, group: np.ndarray, n_groups: int,
                 lava: np.ndarray, horizon: int) -> np.ndarray:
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
    rhs = np.stack([np.einsum("bsj,sj->bs", chain, (nxt_group == g).astype(float)) for g in range(n_groups)],
                   axis=-1)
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


def _exit_rows(succ: _Successors, pi: np.ndarray, group: np.ndarray, n_groups: int, lava: np.ndarray,
               horizon: int, rows: np.ndarray) -> np.ndarray:
    """`_exit_values` for a (B, S, A) policy batch, in chunks, keeping only the given state rows."""
    out = np.empty((len(pi), len(rows), n_groups))
    for i in range(0, len(pi), _CHUNK):
        chain = _chain(succ, pi[i:i + _CHUNK])
        out[i:i + _CHUNK] = _exit_values(succ, chain, group, n_groups, lava, horizon)[:, rows]
    return out


def _state_indices(mdp: TabularMDP, states: Iterable[State], what: str) -> np.ndarray:
    states = list(states)
    if not states:
        raise ValueError(f"the {what} set is empty")
    unknown = [s for s in states if s not in mdp.index]
    if unknown:
        raise KeyError(f"{what} states not in the MDP: {unknown[:5]!r}")
    return mdp.indices(states)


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


def _check_horizon(horizon) -> int:
    if isinstance(horizon, bool) or int(horizon) != horizon or horizon < 0:
        raise ValueError(f"the horizon must be a non-negative integer, got {horizon!r}")
    return int(horizon)


def _exit_mask(mdp: TabularMDP, exit_states) -> np.ndarray:
    mask = np.zeros(mdp.n_states, bool)
    mask[_state_indices(mdp, exit_states, "exit")] = True
    return mask & ~mdp.absorbing  # lava wins


def subtask_success(mdp: TabularMDP, policy: PolicyLike, entry: Collection[State], exit: Collection[State],
                    horizon: int, *, observations: np.ndarray | None = None) -> SubtaskResult:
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


def subsystem_success(mdp: TabularMDP, subsystem: Subsystem, policy: PolicyLike, *,
                      observations: np.ndarray | None = None) -> SubtaskResult:
    """`subtask_success` for a `vcrl.spec.Subsystem` (its I_c, F_c and T_c)."""
    return subtask_success(mdp, policy, subsystem.entry, subsystem.exit, subsystem.horizon,
                           observations=observations)


def subtask_success_batch(mdp: TabularMDP, policies: np.ndarray, entry: Collection[State],
                          exit: Collection[State], horizon: int) -> np.ndarray:
    """sigma_c at the entry states (index order) for a batch of (B, S, A) policy tables: shape (B, |I_c|)."""
    horizon = _check_horizon(horizon)
    entry_idx = _state_indices(mdp, entry, "entry")
    group = np.where(_exit_mask(mdp, exit), 0, -1)
    pi = _stack_policies(mdp, policies, None)
    return _exit_rows(_successors(mdp), pi, group, 1, mdp.absorbing, horizon, entry_idx)[..., 0]


def optimal_subtask_success(mdp: TabularMDP, entry: Collection[State], exit: Collection[State],
                            horizon: int) -> SubtaskResult:
    """sigma*_c(s) = max over all policies of P^s(<>_{<=T} F_c), by finite-horizon value iteration.

    V_0 = 1_F and V_k(s) = max_a sum_s' P(s, a, s') V_{k-1}(s') off F and lava.
    For a finite-horizon reachability objective a deterministic policy that
    depends on (state, steps left) is optimal among all history-dependent
    ones, so V_T is the best any policy can do; its infimum over I_c is a
    hard cap on p_c, like the refinement's UBConst (Section 5.2), that no training can beat.
    """
    horizon = _check_horizon(horizon)
    entry_idx = _state_indices(mdp, entry, "entry")
    exit_mask = _exit_mask(mdp, exit)
    free = ~exit_mask & ~mdp.absorbing
    succ = _successors(mdp)
    n, a, width = succ.weight.shape
    step = sp.csr_matrix(  # rows (s, a), columns s': P(s, a, s')
        (succ.weight.ravel(), np.repeat(succ.succ, a, axis=0).ravel(), np.arange(0, n * a * width + 1, width)),
        shape=(n * a, n),
    )
    value = exit_mask.astype(float)
    for _ in range(horizon):
        best = (step @ value).reshape(n, a).max(axis=1)
        value = np.where(free, best, value)
    return _subtask_result(mdp, entry_idx, np.clip(value, 0.0, 1.0), horizon)


def optimal_subsystem_success(mdp: TabularMDP, subsystem: Subsystem) -> SubtaskResult:
    """`optimal_subtask_success` for a `vcrl.spec.Subsystem`."""
    return optimal_subtask_success(mdp, subsystem.entry, subsystem.exit, subsystem.horizon)


def optimal_upper_bounds(mdp: TabularMDP, spec: Spec) -> dict[str, float]:
    """inf_s sigma*_c(s) per subsystem name: hard caps for `Spec.with_estimates(upper_bounds=...)`."""
    return {c.name: optimal_subsystem_success(mdp, c).infimum for c in spec.subsystems}


# --------------------------------------------------------------------------- composition


@dataclass(frozen=True, eq=False)
class _Layout:
    """Where composite runs can be: decision states and, per subsystem, how its exits are grouped.

    Decision states are the initial state and every exit state of a class
    other than goal and fail; for subsystem k, exit group g < len(decision
    exits) is one decision state, then come the merged target exits (worth 1)
    and the merged exits of the failure class (worth 0).
    """

    hlm: HLM
    decisions: tuple[State, ...]  # decision states; decisions[0] is the initial state
    decision_index: np.ndarray  # their MDP indices
    decision_class: np.ndarray  # their HLM classes
    groups: tuple[np.ndarray, ...]  # per subsystem: (S,) exit group or -1
    group_target: tuple[np.ndarray, ...]  # per subsystem: (G,) decision position, -1 goal, -2 fail


def _layout(mdp: TabularMDP, hlm: HLM) -> _Layout:
    spec = hlm.spec
    named = {spec.task.initial_state} | set(spec.task.target)
    for c in spec.subsystems:
        named |= c.entry | c.exit
    unknown = [s for s in named if s not in mdp.index]
    if unknown:
        raise KeyError(f"the spec names states that are not in the MDP: {sorted(map(repr, unknown))[:5]}")
    s0 = spec.task.initial_state
    decisions = [s0] if s0 not in spec.task.target else []
    for c in spec.subsystems:
        for e in sorted(c.exit, key=mdp.index.__getitem__):
            h = hlm.class_of(e)
            if h not in (hlm.goal, hlm.fail) and e not in decisions:
                decisions.append(e)
    decision_index = np.array([mdp.index[s] for s in decisions], dtype=np.int64) if decisions else np.zeros(0, np.int64)
    pos = {s: i for i, s in enumerate(decisions)}
    groups, targets = [], []
    for c in spec.subsystems:
        group = -np.ones(mdp.n_states, dtype=np.int64)
        exit_mask = _exit_mask(mdp, c.exit)
        target: list[int] = []  # per group: decision position, -1 (goal) or -2 (fail)
        for e in sorted(c.exit, key=mdp.index.__getitem__):
            i = mdp.index[e]
            if not exit_mask[i]:
                continue  # lava: not an exit
            h = hlm.class_of(e)
            where = -1 if h == hlm.goal else -2 if h == hlm.fail else pos[e]
            if where < 0 and where in target:  # goal exits share one group, and so do fail exits
                group[i] = target.index(where)
            else:
                group[i] = len(target)
                target.append(where)
        groups.append(group)
        targets.append(np.array(target, dtype=np.int64))
    return _Layout(
        hlm=hlm,
        decisions=tuple(decisions),
        decision_index=decision_index,
        decision_class=np.array([hlm.class_of(s) for s in decisions], dtype=np.int64),
        groups=tuple(groups),
        group_target=tuple(targets),
    )


def _as_hlm(model: Spec | HLM) -> HLM:
    return model if isinstance(model, HLM) else build_hlm(model)


def _meta_probs(hlm: HLM, meta_policy) -> np.ndarray:
    """Meta-policy probabilities as (B, n_hlm_states, n_subsystems), validated against availability."""
    if isinstance(meta_policy, MetaPolicy):
        rows = meta_policy.rows
        if len(rows) != hlm.n_states:
            raise ValueError(f"the meta-policy has {len(rows)} rows for an HLM with {hlm.n_states} states")
        probs = np.zeros((hlm.n_states, hlm.n_subsystems))
        for s, row in enumerate(rows):
            for k, v in row.items():
                if not 0 <= int(k) < hlm.n_subsystems:
                    raise ValueError(f"the meta-policy names subsystem index {k}, out of range")
                probs[s, int(k)] = v
    else:
        probs = np.asarray(meta_policy, dtype=float)
    if probs.ndim == 2:
        probs = probs[None]
    if probs.ndim != 3 or probs.shape[1:] != (hlm.n_states, hlm.n_subsystems):
        raise ValueError(f"a meta-policy must have shape ({hlm.n_states}, {hlm.n_subsystems}), got {probs.shape[-2:]}")
    allowed = np.zeros((hlm.n_states, hlm.n_subsystems), bool)
    for s, acts in enumerate(hlm.actions):
        allowed[s, list(acts)] = True
    if np.any(probs[:, ~allowed] > 0):
        b, s, k = np.argwhere(probs * ~allowed > 0)[0]
        raise ValueError(f"the meta-policy runs subsystem '{hlm.names[k]}' in class {hlm.states[s].label}, "
                         "where it is not available")
    _check_rows(probs, "meta-policy", exact_one=False)
    return np.clip(probs, 0.0, None)


def _used(layout: _Layout, meta: np.ndarray) -> list[int]:
    """Subsystems the meta-policy runs with positive probability at some decision state."""
    if len(layout.decisions) == 0:
        return []
    return [int(k) for k in np.flatnonzero(meta[:, layout.decision_class, :].max(axis=(0, 1)) > 0)]


def _policy_lookup(hlm: HLM, policies) -> dict[str, object]:
    if isinstance(policies, Mapping):
        unknown = set(policies) - set(hlm.names)
        if unknown:
            raise KeyError(f"policies given for unknown subsystems: {', '.join(sorted(map(str, unknown)))}")
        return dict(policies)
    seq = list(policies)
    if len(seq) != hlm.n_subsystems:
        raise ValueError(f"expected {hlm.n_subsystems} subsystem policies in spec order, got {len(seq)}")
    return dict(zip(hlm.names, seq, strict=True))


@dataclass(frozen=True, eq=False)
class ComposedSystem:
    """Subsystem policies compiled against a spec, for a batch of B systems at once.

    For every compiled subsystem k, `entry_exits[k][b, i, g]` is the
    probability that system b's policy, started at the i-th entry state
    (MDP index order), first reaches F_k within T_k at exit group g (see
    `_Layout`), and `decision_exits[k]` is the same from every decision
    state. That is all any meta-policy needs (Section 3.3), so `success`
    evaluates many meta-policies without redoing a DP.
    """

    hlm: HLM
    layout: _Layout
    batch_size: int
    entry: Mapping[int, tuple[State, ...]]
    entry_exits: Mapping[int, np.ndarray]
    decision_exits: Mapping[int, np.ndarray]

    @property
    def compiled(self) -> tuple[str, ...]:
        """Names of the subsystems that have policies, in spec order."""
        return tuple(self.hlm.names[k] for k in sorted(self.entry_exits))

    def sigma(self, name: str) -> np.ndarray:
        """sigma_c at c's entry states: shape (B, |I_c|)."""
        k = self.hlm.index[name]
        if k not in self.entry_exits:
            raise KeyError(f"subsystem '{name}' was not compiled (no policy given)")
        return np.minimum(self.entry_exits[k].sum(axis=-1), 1.0)

    def infima(self) -> np.ndarray:
        """inf_s sigma_c(s) per system and subsystem, shape (B, m); NaN for subsystems without a policy.

        These are the p_c of Theorem 1 certified by the policies themselves.
        """
        out = np.full((self.batch_size, self.hlm.n_subsystems), np.nan)
        for k in self.entry_exits:
            out[:, k] = self.sigma(self.hlm.names[k]).min(axis=1)
        return out

    def decision_values(self, meta_policy) -> np.ndarray:
        """P(reach F_targ | a decision is due at each decision state): shape (B, n_decisions)."""
        meta = _meta_probs(self.hlm, meta_policy)
        if len(meta) not in (1, self.batch_size):
            raise ValueError(f"{len(meta)} meta-policies for a batch of {self.batch_size} systems")
        meta = np.broadcast_to(meta, (self.batch_size, *meta.shape[1:]))
        missing = [self.hlm.names[k] for k in _used(self.layout, meta) if k not in self.decision_exits]
        if missing:
            raise KeyError(f"no policy for subsystems the meta-policy runs: {', '.join(missing)}")
        if len(self.layout.decisions) == 0:
            return np.zeros((self.batch_size, 0))
        return _solve_decisions(self.layout, meta, self.decision_exits)

    def success(self, meta_policy) -> np.ndarray:
        """Exact P^{s_0}(<> F_targ) of each system under `meta_policy` (one, or one per system): shape (B,)."""
        if len(self.layout.decisions) == 0:  # the initial state is a target state
            _meta_probs(self.hlm, meta_policy)
            return np.ones(self.batch_size)
        return self.decision_values(meta_policy)[:, 0]


def compose(mdp: TabularMDP, model: Spec | HLM, policies, *, subsystems: Iterable[str] | None = None,
            observations: np.ndarray | None = None) -> ComposedSystem:
    """Compile subsystem policies into a `ComposedSystem` by one finite-horizon DP per subsystem.

    `policies` maps names to policies (or lists them in spec order); each is
    an (S, A) table, a callable (see `policy_table`), or a (B, S, A) batch.
    Batches must share B; single policies are shared by all B systems.
    `subsystems` restricts compilation to those names (default: all given).
    """
    hlm = _as_hlm(model)
    layout = _layout(mdp, hlm)
    lookup = _policy_lookup(hlm, policies)
    names = list(lookup) if subsystems is None else list(subsystems)
    ks = sorted(hlm.index[n] for n in names)
    batches = {}
    for k in ks:
        name = hlm.names[k]
        if name not in lookup:
            raise KeyError(f"no policy for subsystem '{name}'")
        batches[k] = _stack_policies(mdp, lookup[name], observations)
    sizes = {len(p) for p in batches.values()} - {1}
    if len(sizes) > 1:
        raise ValueError(f"policy batches have different sizes: {sorted(sizes)}")
    b_n = sizes.pop() if sizes else 1
    succ = _successors(mdp)
    entry, entry_exits, decision_exits = {}, {}, {}
    for k in ks:
        c = hlm.spec.subsystems[k]
        entry_idx = _state_indices(mdp, c.entry, "entry")
        rows = np.concatenate([entry_idx, layout.decision_index])
        values = _exit_rows(succ, batches[k], layout.groups[k], len(layout.group_target[k]), mdp.absorbing,
                            c.horizon, rows)
        values = np.broadcast_to(values, (b_n, *values.shape[1:]))
        entry[k] = tuple(mdp.states[i] for i in entry_idx)
        entry_exits[k] = np.ascontiguousarray(values[:, :len(entry_idx)])
        decision_exits[k] = np.ascontiguousarray(values[:, len(entry_idx):])
    return ComposedSystem(hlm, layout, b_n, entry, entry_exits, decision_exits)


@dataclass(frozen=True)
class CompositeResult:
    """The composed system's exact success probability, with its per-decision-state parts.

    `decision_values[i]` is P(reach F_targ | a decision is due at decisions[i]);
    decisions[0] is the initial state, so `value == decision_values[0]` unless
    the initial state is already a target state (value 1). `subtasks` holds
    sigma_c for each subsystem the meta-policy runs.
    """

    value: float
    decisions: tuple[State, ...]
    decision_values: np.ndarray
    subtasks: Mapping[str, SubtaskResult]


def _solve_decisions(layout: _Layout, meta: np.ndarray, exits: Mapping[int, np.ndarray]) -> np.ndarray:
    """Solve x = A x + r over decision states for each batch member, exactly.

    x(d) = sum_c pi([d], c) sum_g E_c(d, g) y_g with y = x(e) for a decision
    exit e, 1 for F_targ, 0 for the failure class (Section 3.3's semantics;
    HLM cycles such as c6/c7 make A non-nilpotent, hence a linear solve
    rather than unrolling). Decision states that cannot reach the target
    have value 0; pinning them makes I - A non-singular on the rest, since
    from each remaining state the target is reached with positive probability.
    """
    b_n = meta.shape[0]
    n_d = len(layout.decisions)
    a = np.zeros((b_n, n_d, n_d))
    r = np.zeros((b_n, n_d))
    for k, e_k in exits.items():
        w = meta[:, layout.decision_class, k]  # (B, n_d)
        rows = np.flatnonzero(w.max(axis=0) > 0)
        if not len(rows):
            continue
        for g, t in enumerate(layout.group_target[k]):
            contrib = w[:, rows] * e_k[:, rows, g]
            if t >= 0:
                a[:, rows, t] += contrib
            elif t == -1:
                r[:, rows] += contrib
    support = a > 0
    live = r > 0
    for _ in range(n_d):
        grown = live | np.any(support & live[:, None, :], axis=2)
        if np.array_equal(grown, live):
            break
        live = grown
    system = np.eye(n_d)[None] - a * (live[:, :, None] & live[:, None, :])
    x = np.linalg.solve(system, (r * live)[..., None])[..., 0]
    return np.clip(x, 0.0, 1.0)


def _system_for(mdp, model, meta_policy, policies, observations) -> tuple[ComposedSystem, np.ndarray]:
    hlm = _as_hlm(model)
    meta = _meta_probs(hlm, meta_policy)
    used = _used(_layout(mdp, hlm), meta)
    lookup = _policy_lookup(hlm, policies)
    missing = [hlm.names[k] for k in used if hlm.names[k] not in lookup]
    if missing:
        raise KeyError(f"no policy for subsystems the meta-policy runs: {', '.join(missing)}")
    system = compose(mdp, hlm, lookup, subsystems=[hlm.names[k] for k in used], observations=observations)
    return system, meta


def composite_success(mdp: TabularMDP, model: Spec | HLM, meta_policy: MetaPolicy,
                      policies: Mapping[str, PolicyLike] | Sequence[PolicyLike], *,
                      observations: np.ndarray | None = None) -> float:
    """P^{s_0}(<> F_targ | meta_policy, pi_c1..pi_cm) exactly (Section 3.3; Theorem 1's left side).

    `model` is the spec or its HLM; `policies` maps subsystem names to
    policies (or lists them in spec order); only subsystems the meta-policy
    runs need one. Each of those gets one finite-horizon DP for its exit
    distribution, then a linear system over decision states resolves HLM
    cycles exactly.
    """
    system, meta = _system_for(mdp, model, meta_policy, policies, observations)
    if system.batch_size != 1:
        raise ValueError("composite_success takes single policies; use compose(...).success for batches")
    return float(system.success(meta)[0])


def verify_composite(mdp: TabularMDP, model: Spec | HLM, meta_policy: MetaPolicy,
                     policies: Mapping[str, PolicyLike] | Sequence[PolicyLike], *,
                     observations: np.ndarray | None = None) -> CompositeResult:
    """`composite_success` with its details: values at every decision state and sigma_c of each subsystem run."""
    system, meta = _system_for(mdp, model, meta_policy, policies, observations)
    if system.batch_size != 1:
        raise ValueError("verify_composite takes single policies; use compose(...).success for batches")
    x = system.decision_values(meta)[0]
    value = 1.0 if len(system.layout.decisions) == 0 else float(x[0])
    subtasks = {}
    for k in sorted(system.entry_exits):
        c = system.hlm.spec.subsystems[k]
        idx = _state_indices(mdp, c.entry, "entry")
        sigma = np.minimum(system.entry_exits[k][0].sum(axis=-1), 1.0)
        subtasks[c.name] = SubtaskResult(system.entry[k], idx, sigma, None, c.horizon)
    return CompositeResult(value, system.layout.decisions, x, subtasks)


# --------------------------------------------------------------------------- induced DTMC


@dataclass(frozen=True, eq=False)
class InducedDTMC:
    """The composed system as an explicit Markov chain over (env state, active subsystem, steps left).

    Node i is either a running subsystem (`subsystem[i] >= 0`, at MDP state
    `env_state[i]` with `steps_left[i] >= 1` actions left), a decision due at
    `env_state[i]` (`subsystem[i] == -1`), or one of the sinks `goal` and
    `fail` (`subsystem[i] == -2`). `matrix` is row-stochastic; only nodes
    reachable from `initial` are kept. The probability of eventually reaching
    `goal` from `initial` equals `composite_success`.
    """

    matrix: sp.csr_matrix
    initial: int
    goal: int
    fail: int
    env_state: np.ndarray
    subsystem: np.ndarray
    steps_left: np.ndarray

    @property
    def n_states(self) -> int:
        return self.matrix.shape[0]

    def reach_probability(self) -> np.ndarray:
        """P(<> goal) from every node, by sparse direct elimination (nodes that cannot reach goal get 0).

        Decision nodes cut every cycle (a running node only moves to a node
        with one step fewer left, numbered later), so with R the running and
        D the decision nodes that can reach goal, I - Q_RR is unit upper
        triangular: one triangular solve gives x_R in terms of x_D, and a
        small dense Schur system over D gives x_D.
        """
        n = self.n_states
        live = np.zeros(n, bool)
        live[breadth_first_order(self.matrix.T.tocsr(), self.goal, directed=True, return_predecessors=False)] = True
        out = np.zeros(n)
        out[self.goal] = 1.0
        running = np.flatnonzero(live & (self.subsystem >= 0))
        deciding = np.flatnonzero(live & (self.subsystem == -1))
        m = self.matrix
        b_r = np.asarray(m[running][:, [self.goal]].todense()).ravel()
        b_d = np.asarray(m[deciding][:, [self.goal]].todense()).ravel()
        q_rr, q_rd = m[running][:, running].tocsr(), m[running][:, deciding]
        q_dr, q_dd = m[deciding][:, running], m[deciding][:, deciding].toarray()
        coo = q_rr.tocoo()
        if np.any(coo.row >= coo.col):
            raise ValueError("running nodes must only lead to later-numbered running nodes")
        if len(running):
            rhs = np.column_stack([q_rd.toarray(), b_r])
            z = spsolve_triangular((sp.identity(len(running), format="csr") - q_rr).tocsr(), rhs,
                                   lower=False, unit_diagonal=True)
            z = np.asarray(z).reshape(len(running), len(deciding) + 1)
        else:
            z = np.zeros((0, len(deciding) + 1))
        schur = np.eye(len(deciding)) - q_dd - q_dr @ z[:, :-1]
        x_d = np.linalg.solve(schur, b_d + q_dr @ z[:, -1]) if len(deciding) else np.zeros(0)
        out[deciding] = x_d
        out[running] = z[:, :-1] @ x_d + z[:, -1]
        return out


def induced_dtmc(mdp: TabularMDP, model: Spec | HLM, meta_policy: MetaPolicy,
                 policies: Mapping[str, PolicyLike] | Sequence[PolicyLike], *,
                 observations: np.ndarray | None = None) -> InducedDTMC:
    """Build the composed system's DTMC node by node (for model checkers such as Storm).

    Independent of `composite_success`: it unrolls each subsystem run over
    its steps left instead of using exit distributions, and keeps decisions
    as explicit nodes, so solving it checks the DP-plus-linear-system route.
    """
    hlm = _as_hlm(model)
    spec = hlm.spec
    meta = _meta_probs(hlm, meta_policy)
    if len(meta) != 1:
        raise ValueError("induced_dtmc takes a single meta-policy")
    meta = meta[0]
    succ = _successors(mdp)
    n = mdp.n_states
    lava = mdp.absorbing
    target_mask = np.zeros(n, bool)
    target_mask[_state_indices(mdp, spec.task.target, "target")] = True
    layout = _layout(mdp, hlm)
    used = _used(layout, meta[None])
    lookup = _policy_lookup(hlm, policies)
    missing = [hlm.names[k] for k in used if hlm.names[k] not in lookup]
    if missing:
        raise KeyError(f"no policy for subsystems the meta-policy runs: {', '.join(missing)}")
    batches = {k: policy_table(mdp, lookup[hlm.names[k]], observations)[None] for k in used}

    goal, fail = 0, 1
    env, sub, left = [-1, -1], [-2, -2], [0, 0]
    edges: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = [
        (np.array([goal, fail]), np.array([goal, fail]), np.ones(2))
    ]
    decision_node = -np.ones(n, dtype=np.int64)
    for d in layout.decision_index:
        decision_node[d] = len(env)
        env.append(int(d))
        sub.append(-1)
        left.append(0)

    def exit_node(k: int, states: np.ndarray) -> np.ndarray:
        """The node entered when subsystem k completes at `states` (all in F_k)."""
        h = np.array([hlm.class_of(mdp.states[s]) for s in states], dtype=np.int64)
        return np.where(h == hlm.goal, goal, np.where(h == hlm.fail, fail, decision_node[states]))

    # Running nodes (s, k, t): layer t holds the states seen with t actions left.
    node_of: dict[int, np.ndarray] = {}
    for k in used:
        c = spec.subsystems[k]
        exit_mask = _exit_mask(mdp, c.exit)
        transient = ~exit_mask & ~lava
        starts = layout.decision_index[meta[layout.decision_class, k] > 0]
        layer = np.unique(starts[transient[starts]])
        ids = -np.ones((c.horizon + 1, n), dtype=np.int64)
        chain = _chain(succ, batches[k])[0]
        for t in range(c.horizon, 0, -1):
            ids[t, layer] = np.arange(len(env), len(env) + len(layer))
            env += layer.tolist()
            sub += [k] * len(layer)
            left += [t] * len(layer)
            nxt = succ.succ[layer]
            layer = np.unique(nxt[(chain[layer] > 0) & transient[nxt]])
        node_of[k] = ids
        exit_states = np.flatnonzero(exit_mask)
        exit_dst = -np.ones(n, dtype=np.int64)
        exit_dst[exit_states] = exit_node(k, exit_states)
        for t in range(c.horizon, 0, -1):
            layer = np.flatnonzero(ids[t] >= 0)
            nxt, p = succ.succ[layer].ravel(), chain[layer].ravel()
            src = np.repeat(ids[t, layer], succ.succ.shape[1])
            dst = np.full(len(nxt), fail, dtype=np.int64)  # lava, or out of time
            dst[exit_mask[nxt]] = exit_dst[nxt[exit_mask[nxt]]]
            if t > 1:
                run = transient[nxt]
                dst[run] = ids[t - 1, nxt[run]]
            keep = p > 0
            edges.append((src[keep], dst[keep], p[keep]))

    # Decision nodes: run subsystem k with probability pi([d], k); the rest of the row fails.
    for d, h in zip(layout.decision_index, layout.decision_class, strict=True):
        src, dst, val = [], [], []
        for k in hlm.actions[h]:
            w = float(meta[h, k])
            if w <= 0:
                continue
            c = spec.subsystems[k]
            if lava[d]:
                target = fail
            elif _exit_mask(mdp, c.exit)[d]:
                target = int(exit_node(k, np.array([d]))[0])  # done at step 0
            else:
                target = int(node_of[k][c.horizon, d])
            src.append(decision_node[d])
            dst.append(target)
            val.append(w)
        rest = 1.0 - sum(val)
        if rest > 0:
            src.append(decision_node[d])
            dst.append(fail)
            val.append(rest)
        edges.append((np.array(src, dtype=np.int64), np.array(dst, dtype=np.int64), np.array(val)))
    rows, cols, vals = (np.concatenate(part) for part in zip(*edges, strict=True))

    size = len(env)
    m = sp.coo_matrix((vals, (rows, cols)), shape=(size, size)).tocsr()  # sums duplicates
    initial = goal if target_mask[mdp.index[spec.task.initial_state]] else int(decision_node[layout.decision_index[0]])
    # Keep what the initial node reaches (plus both sinks), renumbered in order.
    reach = np.zeros(size, bool)
    reach[breadth_first_order(m, initial, directed=True, return_predecessors=False)] = True
    reach[[goal, fail]] = True
    keep = np.flatnonzero(reach)
    renum = -np.ones(size, dtype=np.int64)
    renum[keep] = np.arange(len(keep))
    m = m[keep][:, keep].tocsr()
    env_a, sub_a, left_a = (np.asarray(v, dtype=np.int64)[keep] for v in (env, sub, left))
    return InducedDTMC(m, int(renum[initial]), int(renum[goal]), int(renum[fail]), env_a, sub_a, left_a)

