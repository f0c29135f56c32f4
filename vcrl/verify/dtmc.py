"""The composed system unrolled into an explicit Markov chain, for solvers and model checkers (e.g. Storm).

Nodes are (env state, active subsystem, steps left), decisions and two sinks;
solving the chain checks `vcrl.verify.composite` by an independent route.
Lava wins, as there: an absorbing state fails even in an exit set or the
target, the initial state included.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order
from scipy.sparse.linalg import spsolve_triangular

from vcrl.hlm.model import HLM
from vcrl.hlm.planning import MetaPolicy
from vcrl.mdp import TabularMDP
from vcrl.spec import Spec
from vcrl.verify.composite import _as_hlm, _layout, _meta_probs, _policy_lookup, _used
from vcrl.verify.subtask import _exit_mask, _state_indices
from vcrl.verify.successors import _chain, _successors
from vcrl.verify.tables import PolicyLike, policy_table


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
            z = spsolve_triangular(
                (sp.identity(len(running), format="csr") - q_rr).tocsr(), rhs, lower=False, unit_diagonal=True
            )
            z = np.asarray(z).reshape(len(running), len(deciding) + 1)
        else:
            z = np.zeros((0, len(deciding) + 1))
        schur = np.eye(len(deciding)) - q_dd - q_dr @ z[:, :-1]
        x_d = np.linalg.solve(schur, b_d + q_dr @ z[:, -1]) if len(deciding) else np.zeros(0)
        out[deciding] = x_d
        out[running] = z[:, :-1] @ x_d + z[:, -1]
        return out


def induced_dtmc(
    mdp: TabularMDP,
    model: Spec | HLM,
    meta_policy: MetaPolicy,
    policies: Mapping[str, PolicyLike] | Sequence[PolicyLike],
    *,
    observations: np.ndarray | None = None,
) -> InducedDTMC:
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
        d_src: list[int] = []
        d_dst: list[int] = []
        d_val: list[float] = []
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
            d_src.append(int(decision_node[d]))
            d_dst.append(target)
            d_val.append(w)
        rest = 1.0 - sum(d_val)
        if rest > 0:
            d_src.append(int(decision_node[d]))
            d_dst.append(fail)
            d_val.append(rest)
        edges.append((np.array(d_src, dtype=np.int64), np.array(d_dst, dtype=np.int64), np.array(d_val)))
    rows, cols, vals = (np.concatenate(part) for part in zip(*edges, strict=True))

    size = len(env)
    m = sp.coo_matrix((vals, (rows, cols)), shape=(size, size)).tocsr()  # sums duplicates
    s0 = mdp.index[spec.task.initial_state]  # a target state succeeds at once, unless it is lava (lava wins)
    initial = goal if target_mask[s0] and not lava[s0] else int(decision_node[layout.decision_index[0]])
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
