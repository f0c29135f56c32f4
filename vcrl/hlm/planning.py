"""Planning and policy evaluation in the HLM (Sections 4.2 and 5.3).

Every HLM action c either moves to the single successor succ(c) with
probability p_c or fails, so the maximal probability of reaching the goal
satisfies V(s) = max_c p_c V(succ(c)), V(goal) = 1, V(fail) = 0.  With weights
-log p_c >= 0 this is a shortest-path problem: Dijkstra gives the optimal
values and a deterministic memoryless meta-policy whose decisions form a tree
towards the goal, so it follows one simple path from every state.  Values are
recomputed as exact products along that tree.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra
from scipy.sparse.linalg import spsolve

from vcrl.hlm.model import HLM


@dataclass(frozen=True)
class MetaPolicy:
    """A stationary HLM policy: rows[s] maps subsystem index -> probability of running it in state s.

    Construct it from such rows, or from a dense (n_states, n_subsystems)
    array of probabilities (`MetaPolicy(array)`); `probs` gives the dense view.
    Rows are sparse so that HLMs with thousands of subsystems stay small.
    """

    rows: tuple

    def __post_init__(self):
        rows = self.rows
        if isinstance(rows, np.ndarray):
            rows = tuple({int(k): float(v) for k, v in enumerate(r) if v > 0} for r in rows)
        object.__setattr__(self, "rows", tuple(dict(r) for r in rows))

    @classmethod
    def deterministic(cls, hlm: HLM, choice: Mapping[int, str | int]) -> MetaPolicy:
        """From a map HLM state -> subsystem (name or index); states left out choose nothing."""
        rows: list[dict[int, float]] = [{} for _ in range(hlm.n_states)]
        for s, c in choice.items():
            k = hlm.index[c] if isinstance(c, str) else int(c)
            if k not in hlm.actions[s]:
                raise ValueError(f"subsystem '{hlm.names[k]}' is not available in HLM state {hlm.states[s].label}")
            rows[s] = {k: 1.0}
        return cls(tuple(rows))

    @property
    def probs(self) -> np.ndarray:
        """Dense view, as wide as the largest subsystem index used + 1; `dense(n)` gives a fixed width."""
        return self.dense(1 + max((k for r in self.rows for k in r), default=-1))

    def dense(self, n_subsystems: int) -> np.ndarray:
        """The (n_states, n_subsystems) array of probabilities."""
        n = n_subsystems
        out = np.zeros((len(self.rows), n))
        for s, r in enumerate(self.rows):
            for k, v in r.items():
                out[s, k] = v
        return out

    def draw(self, s: int, u: float) -> int | None:
        """The subsystem index drawn in state s by the uniform number u in [0, 1) (inverse CDF over the row in
        index order), or None: an empty row, or u beyond a row summing to less than 1 (the rest is stopping,
        a failure, as in `vcrl.verify.montecarlo`)."""
        row = self.rows[s]
        if not row:
            return None
        ks = sorted(row)
        cdf = np.cumsum([row[k] for k in ks])
        return None if u >= cdf[-1] else ks[int((u >= cdf).sum())]

    def choice(self, s: int) -> int | None:
        """The subsystem index chosen deterministically in state s, or None."""
        r = self.rows[s]
        return next(iter(r)) if len(r) == 1 and next(iter(r.values())) == 1.0 else None

    def path(self, hlm: HLM, start: int | None = None) -> tuple[str, ...]:
        """Subsystems run from `start` (default: the initial class) under this deterministic policy.

        Stops at the goal or the failure class, at a state with no deterministic
        choice, or before repeating a state (a cycle).
        """
        s = hlm.initial if start is None else start
        seen, out = set(), []
        while s not in (hlm.goal, hlm.fail) and s not in seen:
            seen.add(s)
            k = self.choice(s)
            if k is None:
                break
            out.append(hlm.names[k])
            s = int(hlm.succ[k])
        return tuple(out)


@dataclass(frozen=True)
class Plan:
    """An optimal meta-policy for fixed parameters p, with its exact values."""

    value: float  # max P(reach goal) from the initial class
    values: np.ndarray  # per HLM state
    policy: MetaPolicy
    path: tuple[str, ...]


def _edge_arrays(hlm: HLM) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(state, subsystem, successor) columns of the HLM's edges."""
    arr = np.array(hlm.edges(), dtype=np.int64).reshape(-1, 3)
    return arr[:, 0], arr[:, 1], arr[:, 2]


class ShortestPathGraph:
    """The HLM action graph prepared for repeated shortest-path queries with per-subsystem weights.

    Parallel subsystems between the same pair of classes are reduced to the
    lightest one before each query, so csgraph sees a simple graph.
    """

    def __init__(self, hlm: HLM):
        self.hlm = hlm
        src, ks, dst = _edge_arrays(hlm)
        order = np.lexsort((ks, dst, src))
        self.src, self.ks, self.dst = src[order], ks[order], dst[order]
        n = hlm.n_states
        pair = self.src * n + self.dst
        self.starts = np.flatnonzero(np.r_[True, pair[1:] != pair[:-1]]) if len(pair) else np.zeros(0, np.int64)
        gs, gt = self.src[self.starts], self.dst[self.starts]
        self.group_of = {(int(a), int(b)): g for g, (a, b) in enumerate(zip(gs, gt))}
        self.group = np.repeat(np.arange(len(self.starts)), np.diff(np.r_[self.starts, len(self.ks)]))
        # CSR structure of the class graph, both orientations, built once: each query only fills in weights
        # (csgraph treats an infinite weight as a missing edge).
        self.csr = {}
        for reverse, (rows, cols) in ((True, (gt, gs)), (False, (gs, gt))):
            m = sp.csr_matrix((np.arange(1, len(gs) + 1, dtype=np.float64), (rows, cols)), shape=(n, n))
            self.csr[reverse] = (m.indices, m.indptr, m.data.astype(np.int64) - 1)

    def query(self, weights: np.ndarray, reverse: bool = True):
        """Distances to the goal (reverse=True) or from the initial class, predecessors, and a lookup
        best(s, t) of the lightest subsystem leading from class s to class t.

        `weights[k]` >= 0 is the length of subsystem k; np.inf removes it.
        """
        n = self.hlm.n_states
        w = weights[self.ks]
        if len(w) == 0:
            dist = np.full(n, np.inf)
            dist[self.hlm.goal if reverse else self.hlm.initial] = 0.0
            return dist, np.full(n, -9999), None
        mins = np.minimum.reduceat(w, self.starts)

        def best(a: int, b: int) -> int:
            """The lightest subsystem from class a to class b (the first, by subsystem order, among ties)."""
            g = self.group_of[(a, b)]
            lo = self.starts[g]
            hi = self.starts[g + 1] if g + 1 < len(self.starts) else len(w)
            return int(self.ks[lo + int(np.argmax(w[lo:hi] == mins[g]))])

        indices, indptr, perm = self.csr[reverse]
        g = sp.csr_matrix((mins[perm], indices, indptr), shape=(n, n))
        origin = self.hlm.goal if reverse else self.hlm.initial
        dist, pred = dijkstra(g, directed=True, indices=origin, return_predecessors=True)
        return dist, pred, best

    def path_from_initial(self, weights: np.ndarray) -> tuple[float, list[int]] | None:
        """Lightest path initial -> goal: its length and subsystem indices, or None if unreachable."""
        hlm = self.hlm
        dist, pred, best = self.query(weights, reverse=False)
        if not np.isfinite(dist[hlm.goal]):
            return None
        out, t = [], hlm.goal
        while t != hlm.initial:
            s = int(pred[t])
            out.append(best(s, t))
            t = s
        return float(dist[hlm.goal]), out[::-1]


def _neglog(p: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        return np.where(p > 0, -np.log(np.clip(p, 1e-300, 1.0)), np.inf)


def max_reach(hlm: HLM, p, graph: ShortestPathGraph | None = None) -> Plan:
    """The meta-policy maximising P(reach goal) for parameters p, with its exact values."""
    p = hlm.params(p)
    if np.any((p < 0) | (p > 1)):
        raise ValueError("parameters must lie in [0, 1]")
    graph = graph or ShortestPathGraph(hlm)
    dist, pred, best = graph.query(_neglog(p), reverse=True)
    # pred[s] is the next class on the shortest path from s to the goal.
    values = np.zeros(hlm.n_states)
    values[hlm.goal] = 1.0
    done = np.zeros(hlm.n_states, bool)
    done[hlm.goal] = True
    choice: dict[int, int] = {}
    for start in np.flatnonzero(np.isfinite(dist)):
        chain: list[int] = []  # walk the tree towards the goal until a state with a known value
        s = int(start)
        while not done[s]:
            chain.append(s)
            s = int(pred[s])
        for s in reversed(chain):
            t = int(pred[s])
            choice[s] = best(s, t)
            values[s] = p[choice[s]] * values[t]
            done[s] = True
    # Classes that cannot reach the goal still get a (useless) deterministic choice.
    for s, acts in enumerate(hlm.actions):
        if acts and s not in choice:
            choice[s] = acts[0]
    policy = MetaPolicy.deterministic(hlm, choice)
    return Plan(float(values[hlm.initial]), values, policy, policy.path(hlm))


def evaluate(hlm: HLM, p, policy: MetaPolicy) -> np.ndarray:
    """P(reach goal) from every HLM state under a (possibly stochastic) meta-policy.

    The reach probabilities solve x = P_pi x + b on the states that reach the
    goal with positive probability (found by graph search); every other state
    has value 0, which makes the remaining linear system non-singular.
    """
    p = hlm.params(p)
    n = hlm.n_states
    if len(policy.rows) != n:
        raise ValueError(f"the meta-policy has {len(policy.rows)} rows, the HLM {n} states")
    src, ks, dst = _edge_arrays(hlm)
    w = np.array([policy.rows[a].get(k, 0.0) for a, k in zip(src, ks, strict=True)]) * p[ks]
    pos = w > 0
    src, ks, dst, w = src[pos], ks[pos], dst[pos], w[pos]
    # States that reach the goal with positive probability: backward search from the goal.
    preds: list[list[int]] = [[] for _ in range(n)]
    for a, b in zip(src, dst, strict=True):
        preds[b].append(int(a))
    live = np.zeros(n, bool)
    live[hlm.goal] = True
    stack = [hlm.goal]
    while stack:
        t = stack.pop()
        for s in preds[t]:
            if not live[s]:
                live[s] = True
                stack.append(s)
    values = np.zeros(n)
    values[hlm.goal] = 1.0
    unknown = np.flatnonzero(live & (np.arange(n) != hlm.goal))
    if len(unknown):
        pos_of = -np.ones(n, dtype=np.int64)
        pos_of[unknown] = np.arange(len(unknown))
        to_goal = dst == hlm.goal
        inner = live[src] & live[dst] & ~to_goal & (src != hlm.goal)
        a = sp.identity(len(unknown), format="csr") - sp.csr_matrix(
            (w[inner], (pos_of[src[inner]], pos_of[dst[inner]])), shape=(len(unknown), len(unknown))
        )
        b = np.bincount(pos_of[src[to_goal & live[src]]], weights=w[to_goal & live[src]], minlength=len(unknown))
        values[unknown] = np.atleast_1d(spsolve(a.tocsc(), b))
    return values


def success_probability(hlm: HLM, p, policy: MetaPolicy) -> float:
    """P(reach goal) from the initial class under `policy` with parameters p."""
    return float(evaluate(hlm, p, policy)[hlm.initial])
