"""The `exact` backend: a globally optimal solver of (10)-(17) that needs no external solver.

Why it is exact (the argument, proved in docs/exact-decomposition.md):

1. For fixed p, a maximal-reach meta-policy can be taken deterministic and
   memoryless (Section 4.2), and since every HLM action has a single
   successor, it follows one simple path P from the initial class.  Its reach
   probability is prod_{c in P} p_c; a simple path uses each subsystem at most
   once, because using c twice would visit succ(c) twice.
2. Lowering p_c to its lower bound l_c off the path leaves that product
   unchanged and does not raise the objective sum_c (p_c - l_c) (eq. 15).
   So the optimum is min over simple paths P of
       OPT(P) = min sum_{c in P} (p_c - l_c)  s.t.  sum_{c in P} log p_c >= log(1 - delta),
                                                   l_c <= p_c <= u_c,
   which is convex in p (a linear objective over a convex set, log being concave).
3. OPT(P) has a closed form (KKT): p_c = clip(mu, l_c, u_c) for one water level mu.
4. Over paths we use Lagrangian duality: for lambda >= 0,
       h_P(lambda) = lambda log(1 - delta) + sum_{c in P} g_c(lambda),
       g_c(lambda) = min_{l_c <= q <= u_c} (q - l_c - lambda log q),
   and h_P(lambda) <= OPT(P).  g_c >= 0, so min_P h_P(lambda) is a shortest path
   (Dijkstra), and it lower-bounds the optimum.  We maximise this bound over
   lambda by bisection on its supergradient, keep every path met as a primal
   candidate, and close any remaining duality gap by a best-first search over
   simple paths, bounding each partial path by max_k h(lambda_k) on a grid of
   multipliers, until the smallest open bound reaches the best candidate (in
   the spirit of Handler and Zang's method for constrained shortest paths).
   The result is optimal up to `tol` when `proven`; a search cut short by
   `max_expansions` returns its best candidate with status "feasible".
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from vcrl.hlm.model import HLM
from vcrl.hlm.planning import ShortestPathGraph, max_reach
from vcrl.properties import Reach
from vcrl.synthesis.result import Decomposition, Infeasibility, Route

PROB_TOL = 1e-12  # slack when comparing reach probabilities
OBJ_TOL = 1e-9  # optimality gap accepted between the dual bound and the best path


def _log(x: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        return np.log(x)


def allocate(lower: np.ndarray, upper: np.ndarray, log_target: float) -> tuple[np.ndarray, float] | None:
    """Solve OPT(P) for one path in closed form: (p, cost), or None if the caps make it infeasible.

    Minimises sum(p - lower) subject to sum(log p) >= log_target and
    lower <= p <= upper.  The KKT conditions give p = clip(mu, lower, upper);
    the water level mu is found exactly on the segment between breakpoints
    where sum(log clip(mu)) crosses log_target.
    """
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    if log_target == -math.inf or _log(lower).sum() >= log_target:
        return lower.copy(), 0.0
    top = _log(upper).sum()
    if top < log_target - PROB_TOL:
        return None
    if top <= log_target:  # tight: only the caps themselves reach the target
        return upper.copy(), float((upper - lower).sum())
    points = np.unique(np.concatenate([lower, upper]))
    points = points[points > 0]
    levels = np.array([_log(np.clip(b, lower, upper)).sum() for b in points])
    k = int(np.argmax(levels >= log_target))
    b, prev = points[k], (points[k - 1] if k > 0 else 0.0)
    free = (lower <= prev) & (upper >= b)
    fixed = _log(np.where(upper <= prev, upper, lower))[~free].sum()
    mu = math.exp((log_target - fixed) / int(free.sum()))
    p = np.clip(mu, lower, upper)
    return p, float((p - lower).sum())


def caps_reach(capped: float, required: float) -> bool:
    """Whether the best reach the caps allow (`capped`) meets `required`: the solver's feasibility test, in log
    space with allocate()'s relative slack."""
    if required <= 0:
        return True
    return capped > 0 and math.log(capped) >= math.log(required) - PROB_TOL


def lagrangian_weights(lam: float, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """g_c(lambda) and log q_c(lambda) with q_c = clip(lambda, l_c, u_c); unusable subsystems (u_c = 0) get inf."""
    q = np.clip(lam, lower, upper)
    logq = _log(q)
    g = np.where(upper > 0, q - lower - lam * np.where(q > 0, logq, 0.0), np.inf)
    return np.maximum(g, 0.0), logq


def _bipartite(hlm: HLM, weights: np.ndarray):
    """The action graph with one node per (class, subsystem), so parallel subsystems are distinct paths."""
    import networkx as nx

    g = nx.DiGraph()
    for s, k, t in hlm.edges():
        if np.isfinite(weights[k]):
            g.add_edge(("s", s), ("c", s, k), w=float(weights[k]))
            g.add_edge(("c", s, k), ("s", t), w=0.0)
    return g


def simple_paths(hlm: HLM, weights: np.ndarray):
    """Simple paths from the initial class to the goal, lightest first, as subsystem index lists."""
    import networkx as nx

    g = _bipartite(hlm, weights)
    src, dst = ("s", hlm.initial), ("s", hlm.goal)
    if src not in g or dst not in g:
        return
    try:
        for nodes in nx.shortest_simple_paths(g, src, dst, weight="w"):
            yield [n[2] for n in nodes if n[0] == "c"]
    except nx.NetworkXNoPath:
        return


def explain_infeasible(hlm: HLM, upper: np.ndarray, required: float, max_routes: int = 5) -> Infeasibility:
    """The best reach the caps allow and, for the best few routes, the capped subsystems that block them."""
    with np.errstate(divide="ignore"):
        weights = np.where(upper > 0, -np.log(np.maximum(upper, 1e-300)), np.inf)
    routes = []
    for ks in simple_paths(hlm, weights):
        routes.append(
            Route(
                path=tuple(hlm.names[k] for k in ks),
                max_success=float(np.prod(upper[ks])),
                # caps within 1e-6 of 1 (e.g. sigma* = 1 - 1e-9) block nothing a user can act on
                blocking=tuple(hlm.names[k] for k in ks if upper[k] < 1.0 - 1e-6),
            )
        )
        if len(routes) >= max_routes:
            break
    best = routes[0].max_success if routes else 0.0
    return Infeasibility(best_success=best, required=required, routes=tuple(routes))


class ExactSolver:
    """Globally optimal decomposition and refinement by path enumeration with Lagrangian bounds."""

    name = "exact"

    def __init__(self, tol: float = OBJ_TOL, max_bisections: int = 200, max_expansions: int = 5_000_000):
        self.tol = tol
        self.max_bisections = max_bisections
        self.max_expansions = max_expansions

    def _branch_and_bound(self, hlm, graph, lower, upper, log_target, lam_star, best, consider) -> tuple[int, bool]:
        """Close the duality gap: best-first search over simple paths from the initial class.

        A partial path Q ending in class s is bounded, for every lambda_k on a
        grid around lambda*, by lambda_k log(1 - delta) + sum_Q g(lambda_k) +
        d_k(s), where d_k(s) is the shortest Lagrangian distance from s to the
        goal; every completion of Q costs at least the largest of these bounds.
        The search stops when the smallest open bound reaches the best path found.
        Returns the number of expanded partial paths and whether the search
        closed the gap (False when `max_expansions` cut it short).
        """
        import heapq

        # dense near lambda*, where the near-optimal paths' own multipliers lie, plus a coarse sweep of (0, 1]
        lams = np.unique(
            np.concatenate(
                [lam_star * np.exp(np.r_[np.linspace(-1.0, 1.0, 13), -3, -2, 2, 3]), np.linspace(0.1, 1.0, 6)]
            )
        )
        weights = np.stack([lagrangian_weights(lam, lower, upper)[0] for lam in lams])  # (K, n_subsystems)
        to_goal = np.stack([graph.query(w, reverse=True)[0] for w in weights])  # (K, n_states)
        base = lams * log_target
        actions = [np.array(a, dtype=np.int64) for a in hlm.actions]
        succ = hlm.succ
        g0 = np.zeros(len(lams))
        start = hlm.initial
        heap: list[tuple[float, int, int, np.ndarray, int, Any]] = [
            (float(np.max(base + to_goal[:, start])), 0, start, g0, 1 << start, None)
        ]
        counter, expanded = 1, 0
        while heap:
            bound, _, s, g_acc, visited, trail = heapq.heappop(heap)
            if bound >= best[0] - self.tol:
                return expanded, True
            if expanded >= self.max_expansions:
                return expanded, False  # cut short: a cheaper path may remain unexplored
            if s == hlm.goal:
                ks: list[int] = []
                while trail is not None:
                    k, trail = trail
                    ks.append(k)
                consider(ks[::-1])
                continue
            expanded += 1
            acts = actions[s]
            if len(acts) == 0:
                continue
            nxt = succ[acts]
            g_new = g_acc[:, None] + weights[:, acts]  # (K, n_acts)
            bounds = np.max(base[:, None] + g_new + to_goal[:, nxt], axis=0)
            for j in np.flatnonzero(np.isfinite(bounds) & (bounds < best[0] - self.tol)):
                t = int(nxt[j])
                if visited >> t & 1:
                    continue  # simple paths only
                heapq.heappush(
                    heap, (float(bounds[j]), counter, t, g_new[:, j], visited | (1 << t), (int(acts[j]), trail))
                )
                counter += 1
        return expanded, True

    def solve(self, hlm: HLM, task: Reach) -> Decomposition:
        t0 = time.perf_counter()
        names = hlm.names
        lower, upper = hlm.lower, hlm.upper
        required = task.threshold
        log_target = math.log(required) if required > 0 else -math.inf
        graph = ShortestPathGraph(hlm)
        predicted = max_reach(hlm, lower, graph)

        def done(status, p=None, ks=(), objective=None, reason=None, **stats):
            path = tuple(names[k] for k in ks)
            return Decomposition(
                status=status,
                objective=objective,
                requirements=None if p is None else {n: float(v) for n, v in zip(names, p, strict=True)},
                path=path if p is not None else (reason.routes[0].path if reason and reason.routes else ()),
                plan_success=None if p is None else float(np.prod(p[list(ks)])) if ks else 1.0,
                predicted_success=predicted.value,
                required_success=required,
                solver=self.name,
                wall_time_s=time.perf_counter() - t0,
                reason=reason,
                stats=stats,
            )

        if hlm.initial == hlm.goal:
            return done("optimal", lower.copy(), (), 0.0)
        capped = max_reach(hlm, upper, graph)
        # Feasibility in log space, with the same relative slack as allocate(), so that every
        # route accepted here also gets an allocation (an absolute slack let a goal that no
        # route reaches, or a cap 1e-13 short of a tiny target, through to a crash below).
        if not caps_reach(capped.value, required):
            return done("infeasible", reason=explain_infeasible(hlm, upper, required))
        if predicted.value >= required or log_target == -math.inf:
            # delta = 1 asks nothing; still report a route that reaches the goal where one exists
            route = predicted if predicted.value > 0 or capped.value == 0 else capped
            return done("optimal", lower.copy(), [hlm.index[n] for n in route.path], 0.0)

        best: list = [math.inf, None, None]  # objective, path (subsystem indices), allocation
        seen: set[tuple[int, ...]] = set()

        def consider(ks: list[int]) -> None:
            key = tuple(ks)
            if key in seen:
                return
            seen.add(key)
            sol = allocate(lower[ks], upper[ks], log_target)
            if sol is None:
                return
            p_path, cost = sol
            if cost < best[0] - PROB_TOL or (cost <= best[0] + PROB_TOL and len(ks) < len(best[1])):
                best[:] = [cost, ks, p_path]

        consider([hlm.index[n] for n in capped.path])
        lower_bound, lam_best = 0.0, None

        def dual(lam: float) -> tuple[float, list[int], float]:
            g, logq = lagrangian_weights(lam, lower, upper)
            found = graph.path_from_initial(g)
            assert found is not None  # the capped route exists, so some path has finite weight
            length, ks = found
            consider(ks)
            return lam * log_target + length, ks, float(logq[ks].sum())

        lo, hi = 0.0, 1.0
        bisections = 0
        while True:  # grow hi until the shortest path at hi satisfies the target with q = clip(hi)
            h, ks, logp = dual(hi)
            bisections += 1
            if h > lower_bound:
                lower_bound, lam_best = h, hi
            if logp >= log_target or hi > 1e12:
                break
            lo, hi = hi, hi * 2
        while bisections < self.max_bisections and best[0] - lower_bound > self.tol and hi - lo > 1e-10 * hi:
            mid = 0.5 * (lo + hi)
            h, ks, logp = dual(mid)
            bisections += 1
            if h > lower_bound:
                lower_bound, lam_best = h, mid
            if logp >= log_target:
                hi = mid
            else:
                lo = mid

        expanded, proven = 0, best[0] - lower_bound <= self.tol
        if not proven and lam_best is not None:
            expanded, proven = self._branch_and_bound(hlm, graph, lower, upper, log_target, lam_best, best, consider)
        cost, ks, p_path = best
        p = lower.copy()
        p[ks] = p_path
        return done(
            "optimal" if proven else "feasible",
            p,
            ks,
            float(cost),
            bisections=bisections,
            dual_gap=max(0.0, best[0] - lower_bound),
            expanded=expanded,
            candidate_paths=len(seen),
            proven=proven,
        )
