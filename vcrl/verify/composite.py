"""The composed system and its exact success probability P^{s_0}(<> F_targ | pi, pi_c1..pi_cm) (Section 3.3).

A meta-policy stationary over HLM classes picks a subsystem at each decision
state; the subsystem runs until it first reaches its own exit set (a new
decision), exhausts its horizon (failure) or enters an absorbing (lava)
state (failure); completing a subsystem whose exit set is F_targ is success.
A meta-policy row that sums to less than 1 stops (fails) with the rest.
Lava wins (`vcrl.verify.subtask`): an absorbing state fails even in an exit
set or the target, and so does a run whose initial state is one.
Each subsystem's exit distribution comes from one finite-horizon DP
(`vcrl.verify.subtask`); a linear system over decision states resolves HLM
cycles exactly.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from vcrl.hlm.model import HLM, build_hlm
from vcrl.hlm.planning import MetaPolicy
from vcrl.mdp import TabularMDP
from vcrl.spec import Spec, State
from vcrl.verify.subtask import SubtaskResult, _exit_mask, _exit_rows, _state_indices
from vcrl.verify.successors import _successors
from vcrl.verify.tables import PolicyLike, _check_rows, _stack_policies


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
    # an initial target state is success at once, unless it is lava (lava wins: it fails at once, value 0)
    decisions = [s0] if s0 not in spec.task.target or mdp.absorbing[mdp.index[s0]] else []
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
        raise ValueError(
            f"the meta-policy runs subsystem '{hlm.names[k]}' in class {hlm.states[s].label}, where it is not available"
        )
    _check_rows(probs, "meta-policy", exact_one=False)
    return np.clip(probs, 0.0, None)


def _used(layout: _Layout, meta: np.ndarray) -> list[int]:
    """Subsystems the meta-policy runs with positive probability at some decision state."""
    if len(layout.decisions) == 0:
        return []
    return [int(k) for k in np.flatnonzero(meta[:, layout.decision_class, :].max(axis=(0, 1)) > 0)]


def _policy_lookup(hlm: HLM, policies) -> dict[str, Any]:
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


def compose(
    mdp: TabularMDP,
    model: Spec | HLM,
    policies,
    *,
    subsystems: Iterable[str] | None = None,
    observations: np.ndarray | None = None,
) -> ComposedSystem:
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
        values = _exit_rows(
            succ, batches[k], layout.groups[k], len(layout.group_target[k]), mdp.absorbing, c.horizon, rows
        )
        values = np.broadcast_to(values, (b_n, *values.shape[1:]))
        entry[k] = tuple(mdp.states[i] for i in entry_idx)
        entry_exits[k] = np.ascontiguousarray(values[:, : len(entry_idx)])
        decision_exits[k] = np.ascontiguousarray(values[:, len(entry_idx) :])
    return ComposedSystem(hlm, layout, b_n, entry, entry_exits, decision_exits)


@dataclass(frozen=True)
class CompositeResult:
    """The composed system's exact success probability, with its per-decision-state parts.

    `decision_values[i]` is P(reach F_targ | a decision is due at decisions[i]);
    decisions[0] is the initial state, so `value == decision_values[0]` unless
    the initial state is already a target state off lava (value 1). `subtasks` holds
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


def composite_success(
    mdp: TabularMDP,
    model: Spec | HLM,
    meta_policy: MetaPolicy,
    policies: Mapping[str, PolicyLike] | Sequence[PolicyLike],
    *,
    observations: np.ndarray | None = None,
) -> float:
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


def verify_composite(
    mdp: TabularMDP,
    model: Spec | HLM,
    meta_policy: MetaPolicy,
    policies: Mapping[str, PolicyLike] | Sequence[PolicyLike],
    *,
    observations: np.ndarray | None = None,
) -> CompositeResult:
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
