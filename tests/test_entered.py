"""Entry sets restricted to where subsystems are entered (Corollary 1), and impossibility only when proved
(Proposition 2): docs/theorem1.md.

The oracle is an independent dynamic program over the product of a layout's
MDP with its subsystems, written here from the layout's raw moves
(`vcrl.envs.tabular.move`, the slip matrix) and the subsystems as the layout
dict declares them (not as vcrl restricts them):

    V(x)       = max over c with x in I_c of W_c(x, T_c)     (a decision at x; 0 if no entry set holds x)
    W_c(y, 0)  = done_c(y);  W_c(y, k) = done_c(y) if y in F_c, 0 on lava,
                 else max_a sum_b slip[a, b] W_c(move(y, b), k - 1)
    done_c(y)  = 1 if y is a target state, else V(y)

iterated from V = 0 to its least fixed point.  V(s_0) is the best any
composed system of these subsystems can do: the meta-policy may read the
state (not just its HLM class) and the subsystem policies the steps left,
so it bounds vcrl's composed systems from above.  Evaluating fixed tables
and a fixed meta-policy the same way gives the exact success of what a run
produced, independently of vcrl.verify.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vcrl.backends.labyrinth import LabyrinthBackend
from vcrl.envs.layout import LAVA, layout_from_dict
from vcrl.envs.tabular import move, slip_matrix
from vcrl.hlm import build_hlm
from vcrl.icrl import ICRL, ICRLConfig
from vcrl.icrl.loop import planned
from vcrl.spec import decision_states, entered_sets, restrict_entries, spec_from_dict

# ---------------------------------------------------------------- the oracle


class Product:
    """An MDP's raw outcomes (next[s, a, k] with probability prob[s, a, k]; failure states absorbing) with its
    declared subsystems (name -> (entry, exit, T_c) as sets of states), for the product dynamic program above."""

    def __init__(self, states, nxt, prob, fail, target, declared: dict[str, tuple[set, set, int]]):
        self.states, self.nxt, self.prob, self.fail = list(states), nxt, prob, fail
        self.index = {s: i for i, s in enumerate(self.states)}
        self.target = self._mask(target)
        self.subs = {n: (self._mask(entry), self._mask(exit_), int(h)) for n, (entry, exit_, h) in declared.items()}

    @classmethod
    def of_layout(cls, layout, declared):
        """From the layout's raw moves and slip matrix: outcome b of action a is "b happened" (lava fails)."""
        states = list(layout.states)
        index = {s: i for i, s in enumerate(states)}
        moved = np.array([[index[move(layout, s, b)] for b in range(3)] for s in states])
        slip = slip_matrix(layout.slip, layout.convention)  # P(action b happens | a chosen)
        nxt = np.broadcast_to(moved[:, None, :], (len(states), 3, 3))
        prob = np.broadcast_to(slip[None], (len(states), 3, 3))
        fail = np.array([layout.cells[x, y] == LAVA for x, y, _ in states])
        return cls(states, nxt, prob, fail, layout.target, declared)

    @classmethod
    def of_toy_text(cls, env, failure: set, target: set, declared):
        """From Gymnasium's own `env.unwrapped.P`: a terminated transition ends the episode (nothing moves
        after it); the failure states fail."""
        P, n, a_n = env.unwrapped.P, env.unwrapped.observation_space.n, env.unwrapped.action_space.n
        width = max(len(P[s][a]) for s in range(n) for a in range(a_n))
        nxt = np.tile(np.arange(n)[:, None, None], (1, a_n, width))
        prob = np.zeros((n, a_n, width))
        terminal = {t for s in range(n) for a in range(a_n) for p, t, _, done in P[s][a] if done and p > 0}
        for s in range(n):
            for a in range(a_n):
                if s in terminal:
                    prob[s, a, 0] = 1.0
                    continue
                for k, (p, t, _, _) in enumerate(P[s][a]):
                    nxt[s, a, k], prob[s, a, k] = t, p
        fail = np.array([s in failure for s in range(n)])
        return cls(range(n), nxt, prob, fail, target, declared)

    def _mask(self, states) -> np.ndarray:
        m = np.zeros(len(self.states), bool)
        m[[self.index[s] for s in states]] = True
        return m

    def _completion(self, name: str, done: np.ndarray, table: np.ndarray | None) -> np.ndarray:
        """P(c completes, weighted by `done` at its exit) from every state within T_c: the best policy's
        (table None, value iteration over the steps left) or a fixed table's; failure beats the exit."""
        _, exit_, horizon = self.subs[name]
        ok = exit_ & ~self.fail
        w = np.where(ok, done, 0.0)
        for _ in range(horizon):
            q = (self.prob * w[self.nxt]).sum(axis=2)  # Q(s, a) with one step fewer to go
            best = q.max(axis=1) if table is None else (table * q).sum(axis=1)
            w = np.where(ok, done, np.where(self.fail, 0.0, best))
        return w

    def values(self, tables=None, choice=None, iterations: int = 2000) -> np.ndarray:
        """V at every state: the best composed system (tables None), or fixed tables with a fixed meta choice
        (`choice(x)` -> subsystem name or None at a decision in state x)."""
        v = np.zeros(len(self.states))
        picks = None
        if tables is not None:
            picks = {
                n: np.array([entry[i] and choice(s) == n for i, s in enumerate(self.states)])
                for n, (entry, _, _) in self.subs.items()
            }
        for _ in range(iterations):
            done = np.where(self.target, 1.0, v)
            new = np.zeros_like(v)
            for n, (entry, _, _) in self.subs.items():
                if picks is None:
                    new = np.where(entry, np.maximum(new, self._completion(n, done, None)), new)
                else:
                    new = np.where(picks[n], self._completion(n, done, tables[n]), new)
            if np.max(np.abs(new - v)) < 1e-14:
                return new
            v = new
        return v

    def sigma_star(self, name: str) -> np.ndarray:
        """sigma*_c at every state: the best policy's P(reach F_c within T_c), failure states failing."""
        return self._completion(name, np.ones(len(self.states)), None)


def best_composed(layout, declared) -> float:
    p = Product.of_layout(layout, declared)
    return float(p.values()[p.index[tuple(layout.initial_state)]])


# ---------------------------------------------------------------- random layouts with multi-state entries

FACINGS = [0, 1, 2, 3]


@st.composite
def layouts(draw):
    """A small gridworld with lava, a start, a goal and up to three waypoint cells; subsystems between them
    (the start, a waypoint's whole cell or the goal), exiting a waypoint in a random subset of its facings, so
    that entry sets of whole cells hold facings no predecessor exits in; sometimes a subsystem entered where it
    exits, and one that can never run but exits into a waypoint."""
    w, h = draw(st.integers(3, 4)), draw(st.integers(1, 3))
    cells = [(x, y) for x in range(1, w + 1) for y in range(1, h + 1)]
    order = draw(st.permutations(cells))
    n_way = draw(st.integers(1, 3))
    start, goal, ways = order[0], order[1], list(order[2 : 2 + n_way])
    if len(ways) < n_way:
        ways = ways or [order[-1]]
    lava = {c for c in order[2 + n_way :] if draw(st.floats(0, 1)) < 0.2}
    rows = []
    for y in range(h + 2):
        row = ""
        for x in range(w + 2):
            c = (x, y)
            row += (
                "#"
                if x in (0, w + 1) or y in (0, h + 1)
                else "S"
                if c == start
                else "G"
                if c == goal
                else "L"
                if c in lava
                else "."
            )
        rows.append(row)
    d0 = draw(st.sampled_from(FACINGS))
    s0 = (*start, d0)
    nodes = ["S", *range(len(ways)), "G"]
    subs, declared = [], {}
    for i in nodes[:-1]:
        for j in nodes[1:]:
            chain = (i, j) in (("S", 0), (0, "G"))  # a route through the first waypoint's whole cell, always
            if i == j or not (chain or draw(st.booleans())):
                continue
            name = f"c{len(subs)}"
            if i == "S":
                whole = draw(st.booleans())
                entry = [[*start]] if whole else "start"
                entry_set = {(*start, d) for d in FACINGS} if whole else {s0}
            else:
                entry, entry_set = [[*ways[i]]], {(*ways[i], d) for d in FACINGS}
            if j == "G":
                exit_, exit_set = "target", {(*goal, d) for d in FACINGS}
            else:
                ds = draw(st.lists(st.sampled_from(FACINGS), min_size=1, max_size=2, unique=True))
                exit_, exit_set = [[*ways[j], d] for d in ds], {(*ways[j], d) for d in ds}
            a, b = start if i == "S" else ways[i], goal if j == "G" else ways[j]
            horizon = abs(a[0] - b[0]) + abs(a[1] - b[1]) + draw(st.integers(0, 4))  # tight: facings matter
            subs.append({"name": name, "entry": entry, "exit": exit_, "horizon": horizon})
            declared[name] = (entry_set, exit_set, horizon)

    def facings(cell) -> tuple[list, set]:
        ds = draw(st.lists(st.sampled_from(FACINGS), min_size=1, max_size=2, unique=True))
        return [[*cell, d] for d in ds], {(*cell, d) for d in ds}

    if draw(st.integers(0, 3)) == 0:  # a subsystem entered where it exits: it completes at once
        i = draw(st.integers(0, len(ways) - 1))
        exit_, exit_set = facings(ways[i])
        subs.append({"name": f"c{len(subs)}", "entry": [[*ways[i]]], "exit": exit_, "horizon": 2})
        declared[subs[-1]["name"]] = ({(*ways[i], d) for d in FACINGS}, exit_set, 2)
    unused = [c for c in order[2 + n_way :] if c not in lava]
    if unused and draw(st.booleans()):  # a subsystem that can never run (no predecessor exits in its entry)
        exit_, exit_set = facings(ways[0])
        subs.append({"name": f"c{len(subs)}", "entry": [[*unused[0]]], "exit": exit_, "horizon": 3})
        declared[subs[-1]["name"]] = ({(*unused[0], d) for d in FACINGS}, exit_set, 3)
    from_start = any(s["entry"] == "start" or s["entry"] == [[*start]] for s in subs)
    if not from_start or not any(s["exit"] == "target" for s in subs):  # s_0 needs a subsystem, F_targ an exit
        horizon = draw(st.integers(2, 10))
        subs.append({"name": "cg", "entry": "start", "exit": "target", "horizon": horizon})
        declared["cg"] = ({s0}, {(*goal, d) for d in FACINGS}, horizon)
    slip = draw(st.sampled_from([0.0, 0.05, 0.1, 0.2]))
    delta = draw(st.sampled_from([0.02, 0.05, 0.1, 0.2, 0.4]))
    data = {
        "name": "random",
        "map": "\n".join(rows),
        "slip": {"probability": slip, "convention": "paper"},
        "initial_state": list(s0),
        "target": "goal",
        "delta": delta,
        "subsystems": subs,
    }
    return data, declared


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(layouts())
def test_verdicts_are_true_against_the_best_composed_system(case):
    data, declared = case
    layout = layout_from_dict(data)
    loop, state = run_optimal(LabyrinthBackend(layout, trainer="optimal"))
    check_verdicts(loop, state, Product.of_layout(layout, declared), layout.spec(), declared)


def run_optimal(backend):
    """ICRL with the value-iteration trainer: a few small trainings, so that runs end in milliseconds."""
    loop = ICRL(backend, ICRLConfig(n_train=10, n_max=20, rollouts=20))
    return loop, loop.run()


def check_verdicts(loop, state, product: Product, spec, declared) -> None:
    """Every claim of the run against the product: impossibility only where no composed system reaches 1 - delta;
    the final guarantee (and `satisfied`) below the exact success of the run's own tables and meta-policy
    (Corollary 1); and no composed system above the HLM with sup over the entered states of sigma*_c
    (Proposition 2)."""
    s0, delta = product.index[spec.task.initial_state], spec.task.delta
    best = float(product.values()[s0])
    if "no policy can reach" in state.reason or "no route" in state.reason:  # claims of impossibility
        assert best < 1 - delta, (state.reason, best)
    hlm = build_hlm(loop.spec)
    if state.reason.startswith("not certifiable by Theorem 1"):  # with p_c = inf over the entry sets of sigma*_c
        inf_star = {
            c.name: min(product.sigma_star(c.name)[product.index[x]] for x in c.entry) for c in loop.spec.subsystems
        }
        assert _hlm_max_reach(hlm, inf_star) < 1 - delta, state.reason
    _, plan = planned(loop.spec, state)

    def choice(x):
        k = plan.policy.choice(hlm.class_of(x))
        return None if k is None else hlm.names[k]

    tables = {n: loop.backend.table(n, loop.policies.get(n)) for n in declared}
    exact = float(product.values(tables, choice)[s0])
    assert exact >= state.history[-1]["guaranteed_success"] - 1e-9
    if state.status == "satisfied":
        assert exact >= 1 - delta - 1e-9
    entered = entered_sets(spec_from_dict(_spec_data(spec, declared)))
    pbar = {n: (max(product.sigma_star(n)[product.index[x]] for x in e) if e else 0.0) for n, e in entered.items()}
    assert best <= _hlm_max_reach(hlm, pbar) + 1e-9


def _spec_data(spec, declared) -> dict:
    """The declared subsystems as a plain spec (states as lists), independent of vcrl's restriction."""
    listed = lambda s: list(s) if isinstance(s, tuple) else s
    return {
        "initial_state": listed(spec.task.initial_state),
        "target": [listed(x) for x in sorted(spec.task.target)],
        "subsystems": [
            {"name": n, "entry": [listed(x) for x in sorted(e)], "exit": [listed(x) for x in sorted(f)], "horizon": h}
            for n, (e, f, h) in declared.items()
        ],
    }


def _hlm_max_reach(hlm, p: dict) -> float:
    """The HLM's maximal reach probability by value iteration over its classes (the Bellman oracle)."""
    from conftest import bellman_max_reach

    return float(bellman_max_reach(hlm, hlm.params(p))[hlm.initial])


# ---------------------------------------------------------------- random FrozenLake systems


@st.composite
def frozen_lakes(draw):
    """A 4x4 FrozenLake (Gymnasium's own random map, slippery or not) as a system file with a model: waypoint
    regions of 1-2 states, subsystems from the start region (the start, and maybe one more state) or a waypoint
    to a waypoint (exiting in part of it) or the goal, each with a horizon tight for the states it is entered
    in, so that the states no predecessor exits in matter to the old rule."""
    from gymnasium.envs.toy_text.frozen_lake import generate_random_map

    desc = generate_random_map(size=4, p=0.8, seed=draw(st.integers(0, 10_000)))
    slippery = draw(st.booleans())
    flat = "".join(desc)
    holes = [i for i, ch in enumerate(flat) if ch == "H"]
    goal = flat.index("G")
    order = draw(st.permutations([i for i, ch in enumerate(flat) if ch == "F"]))
    n_way = draw(st.integers(1, min(2, (len(order) - 1) // 2)))
    ways = [sorted(order[2 * k : 2 * k + draw(st.integers(1, 2))]) for k in range(n_way)]
    if holes and draw(st.booleans()):  # a hole inside a waypoint: exits into it may hold a failure state
        ways[0] = sorted({*ways[0], draw(st.sampled_from(holes))})
    start = [0, order[-1]] if draw(st.booleans()) else [0]  # a start region wider than the initial state
    regions = {
        "start": {"states": start},
        "goal": {"states": [goal]},
        **{f"w{k}": {"states": w} for k, w in enumerate(ways)},
    }
    if holes:
        regions["holes"] = {"states": holes}
    edges = []  # (entry region, exit region, exit states)
    nodes = ["S", *range(n_way), "G"]
    for i in nodes[:-1]:
        for j in nodes[1:]:
            if i == j or not ((i, j) in (("S", 0), (0, "G")) or draw(st.booleans())):
                continue
            if j == "G":
                edges.append(("start" if i == "S" else f"w{i}", "goal", {goal}))
            else:
                part = set(draw(st.lists(st.sampled_from(ways[j]), min_size=1, unique=True)))
                if part <= set(holes):  # an exit of failure states only is refused at load: keep one that is not
                    part.add(next(x for x in ways[j] if x not in holes))
                regions[f"x{len(edges)}"] = {"states": sorted(part)}
                edges.append(("start" if i == "S" else f"w{i}", f"x{len(edges)}", part))
    entered = {"start": {0}} | {f"w{k}": set() for k in range(n_way)}
    for _, x, part in edges:
        for k, w in enumerate(ways):
            if part <= set(w):
                entered[f"w{k}"] |= part
    subs, declared = [], {}
    for entry, exit_, exit_set in edges:
        near = min(
            abs(x // 4 - y // 4) + abs(x % 4 - y % 4)
            for x in entered[entry] or regions[entry]["states"]
            for y in exit_set
        )
        horizon = max(1, near + draw(st.integers(0, 12 if slippery else 1)))
        name = f"c{len(subs)}"
        subs.append({"name": name, "entry": entry, "exit": exit_, "horizon": horizon})
        declared[name] = (set(regions[entry]["states"]), set(exit_set), horizon)
    data = {
        "name": "lake",
        "env": {"id": "FrozenLake-v1", "kwargs": {"desc": desc, "is_slippery": slippery}},
        "model": "toy-text",
        "delta": draw(st.sampled_from([0.05, 0.3, 0.6, 0.9])),
        "initial": "start0",
        "target": "goal",
        **({"failure": "holes"} if holes else {}),
        "regions": {**regions, "start0": {"states": [0]}},
        "subsystems": subs,
    }
    return data, declared, set(holes), goal


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frozen_lakes())
def test_verdicts_are_true_on_frozen_lake_systems(case):
    from vcrl.backends.tabular import tabular_backend
    from vcrl.envs.system import make_env, system_from_dict

    data, declared, holes, goal = case
    system = system_from_dict(data, "lake.yaml")
    loop, state = run_optimal(tabular_backend(system.mdp, system.spec, "optimal"))
    env = make_env(data["env"], "lake.yaml")
    check_verdicts(loop, state, Product.of_toy_text(env, holes, {goal}, declared), system.spec, declared)


# ---------------------------------------------------------------- the corridor of the issue

CORRIDOR = {
    "name": "corridor",
    "map": "#######\n#S...G#\n#######",
    "slip": {"probability": 0.1, "convention": "paper"},
    "start_direction": "east",
    "target": "goal",
    "delta": 0.1,
    "horizon": 20,
    "subsystems": [
        {"name": "A", "entry": "start", "exit": [[3, 1, 0]]},
        {"name": "B", "entry": [[3, 1]], "exit": "target", "horizon": 4},
    ],
}
CORRIDOR_DECLARED = {
    "A": ({(1, 1, 0)}, {(3, 1, 0)}, 20),
    "B": ({(3, 1, d) for d in FACINGS}, {(5, 1, d) for d in FACINGS}, 4),
}


def test_the_corridor_is_satisfied_where_the_old_rule_claimed_impossibility():
    """A exits facing east; B's entry is the whole cell.  The old rule (caps inf over the declared I_B of
    sigma*_B) claimed "no policy can reach 1 - delta: at most 0.6922"; the product says 0.955 >= 0.9."""
    layout = layout_from_dict(CORRIDOR)
    p = Product.of_layout(layout, CORRIDOR_DECLARED)
    best = best_composed(layout, CORRIDOR_DECLARED)
    assert best >= 0.9
    # negative control: the old verdict, from the declared entry sets, is contradicted by the oracle
    sigma_b = p.sigma_star("B")
    old_cap = min(sigma_b[p.index[s]] for s in CORRIDOR_DECLARED["B"][0])
    assert old_cap < 0.9 <= best
    # the figures docs/theorem1.md quotes, from this DP: A succeeds all but surely (20 steps for 2 moves), so the
    # best is about sigma*_B facing east
    assert best == pytest.approx(sigma_b[p.index[(3, 1, 0)]], abs=1e-6)
    assert round(best, 3) == 0.956 and round(old_cap, 3) == 0.693
    assert layout.subsystem("B").entry == frozenset({(3, 1, 0)})  # where A leaves it
    _, state = run_optimal(LabyrinthBackend(layout, trainer="optimal"))
    assert state.status == "satisfied", state.reason


def test_not_certifiable_by_theorem1_is_not_called_impossible():
    """B entered in two facings, one easy and one hard: the infimum misses 1 - delta, the best entry state
    would not, so the verdict must not claim impossibility."""
    data = dict(CORRIDOR, delta=0.1)
    data["subsystems"] = [
        {"name": "A", "entry": "start", "exit": [[3, 1, 0]]},
        {"name": "A2", "entry": "start", "exit": [[3, 1, 2]], "horizon": 20},
        {"name": "B", "entry": [[3, 1]], "exit": "target", "horizon": 4},
    ]
    layout = layout_from_dict(data)
    assert layout.subsystem("B").entry == frozenset({(3, 1, 0), (3, 1, 2)})
    declared = {
        "A": ({(1, 1, 0)}, {(3, 1, 0)}, 20),
        "A2": ({(1, 1, 0)}, {(3, 1, 2)}, 20),
        "B": ({(3, 1, d) for d in FACINGS}, {(5, 1, d) for d in FACINGS}, 4),
    }
    assert best_composed(layout, declared) >= 0.9  # route A then B succeeds often enough
    _, state = run_optimal(LabyrinthBackend(layout, trainer="optimal"))
    assert state.status == "infeasible"
    assert state.reason.startswith("not certifiable by Theorem 1 with these entry sets"), state.reason


def test_a_proved_impossibility_is_called_so():
    layout = layout_from_dict(
        dict(CORRIDOR, subsystems=[CORRIDOR["subsystems"][0], dict(CORRIDOR["subsystems"][1], horizon=1)])
    )
    declared = dict(CORRIDOR_DECLARED, B=(CORRIDOR_DECLARED["B"][0], CORRIDOR_DECLARED["B"][1], 1))
    assert best_composed(layout, declared) < 0.9  # the goal is two cells east: one step cannot reach it
    _, state = run_optimal(LabyrinthBackend(layout, trainer="optimal"))
    assert state.reason.startswith("infeasible: no policy can reach 1 - delta"), state.reason


# ---------------------------------------------------------------- restrict_entries on random specs


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_restricting_keeps_the_reachable_hlm_and_is_idempotent(data):
    from conftest import small_spec_dicts

    spec = spec_from_dict(data.draw(small_spec_dicts(estimates=False)))
    restricted = restrict_entries(spec)
    assert restrict_entries(restricted) == restricted
    h0, h1 = build_hlm(spec), build_hlm(restricted)
    # the decision states, found independently: the classes reachable from the initial one in the original HLM,
    # and the exits of every subsystem available at one of them
    live, stack = set(), [h0.initial]
    while stack:
        s = stack.pop()
        if s in live or s in (h0.goal, h0.fail):
            continue
        live.add(s)
        stack += [int(h0.succ[k]) for k in h0.actions[s]]
    runs = {h0.names[k] for s in live for k in h0.actions[s]}
    decisions = {spec.task.initial_state} | {x for c in spec.subsystems if c.name in runs for x in c.exit}
    decisions -= spec.task.target - {spec.task.initial_state}
    assert decision_states(spec) == decisions
    for a, b in zip(spec.subsystems, restricted.subsystems, strict=True):
        assert b.entry == (a.entry & decisions if a.name in runs else a.entry)
        assert b.exit == a.exit if a.name in runs else b.exit <= a.exit
    # every decision state sits in a class with the same subsystems available, and each subsystem that can run
    # leads to the class with the same subsystems
    for x in decisions:
        assert h0.states[h0.class_of(x)].available == h1.states[h1.class_of(x)].available
    for k in range(h0.n_subsystems):
        if h0.names[k] in runs:
            assert h0.states[h0.succ[k]].available == h1.states[h1.succ[k]].available


def test_a_subsystem_that_can_never_run_keeps_its_entry():
    data = {
        "initial_state": "s0",
        "target": ["g"],
        "subsystems": [
            {"name": "a", "entry": ["s0", "x"], "exit": ["g"], "horizon": 3},
            {"name": "b", "entry": ["y"], "exit": ["g"], "horizon": 3},
        ],
    }
    spec = restrict_entries(spec_from_dict(data))
    assert spec.subsystem("a").entry == frozenset({"s0"})
    assert spec.subsystem("b").entry == frozenset({"y"})


@pytest.mark.parametrize("facings", [[0], [0, 2], [0, 1, 2, 3]])
def test_layout_entry_cells_keep_the_facings_predecessors_exit_in(facings):
    data = dict(CORRIDOR)
    data["subsystems"] = [
        {"name": "A", "entry": "start", "exit": [[3, 1, d] for d in facings]},
        {"name": "B", "entry": [[3, 1]], "exit": "target", "horizon": 4},
    ]
    layout = layout_from_dict(data)
    assert layout.subsystem("B").entry == frozenset((3, 1, d) for d in facings)


def test_a_budget_cap_near_one_is_never_called_impossible():
    """The verdict is decided on whole HLMs, not on the caps a message shows: explain_infeasible leaves caps
    within 1e-6 of 1 out of its `blocking` lists, and the old verdict, read from those lists, called a budget cap
    of 1 - 1e-7 (with 1 - delta = 1 - 1e-8) "no policy can reach 1 - delta"."""
    from vcrl.icrl.loop import planning_spec

    data = dict(CORRIDOR, slip={"probability": 0.0, "convention": "paper"}, delta=1e-8)
    loop = ICRL(LabyrinthBackend(layout_from_dict(data), trainer="optimal"), ICRLConfig(n_train=10, n_max=20))
    state = loop.initial_state()
    assert state.subsystems["B"].optimal == 1.0  # no slip: two steps east within 4
    state.subsystems["A"].lower_bound = 1.0
    b = state.subsystems["B"]
    b.capped, b.lower_bound, b.steps = True, 1 - 1e-7, 20  # trained N_max steps and stuck just below 1
    dec, _ = loop._decompose(planning_spec(loop.spec, state), state)
    assert not dec.feasible and all("B" not in r.blocking for r in dec.reason.routes)  # what the old rule read
    reason = loop._infeasible_reason(dec, state)
    assert reason.startswith("not certifiable under the caps"), reason
    assert "B (budget cap" in reason


# ---------------------------------------------------------------- what D leaves out, and what it keeps


def test_an_initial_target_state_is_satisfied_at_once():
    """s_0 on a target cell that is also in entry sets: nothing runs, nothing is cut (before this was handled,
    the cut made s_0 lie in no entry set: "the initial state lies in no subsystem's entry set")."""
    data = dict(CORRIDOR, target=[[1, 1], [5, 1]])
    data["subsystems"] = [
        {"name": "A", "entry": [[1, 1], [5, 1], [3, 1]], "exit": [[3, 1, 0]]},
        {"name": "B", "entry": [[1, 1], [5, 1], [3, 1]], "exit": "target", "horizon": 4},
    ]
    layout = layout_from_dict(data)
    assert {c.name: c.entry for c in layout.subsystems} == {c["name"]: c["entry"] for c in _declared(data)}
    _, state = run_optimal(LabyrinthBackend(layout, trainer="optimal"))
    assert state.status == "satisfied" and state.history[-1]["guaranteed_success"] == 1.0


def _declared(data) -> list[dict]:
    return [
        {"name": s["name"], "entry": frozenset((x, y, d) for x, y in s["entry"] for d in FACINGS)}
        for s in data["subsystems"]
    ]


def test_a_subsystem_that_can_never_run_adds_nothing_to_where_others_are_entered():
    """C's entry is never reached, so its exit (B's cell facing west) is no state where B can be entered: B
    keeps the facing A exits in, and the run is satisfied.  With every exit in D, B's entry held the west
    facing too, and the verdict was "not certifiable by Theorem 1"."""
    data = dict(CORRIDOR)
    data["subsystems"] = [
        {"name": "A", "entry": "start", "exit": [[3, 1, 0]]},
        {"name": "C", "entry": [[2, 1]], "exit": [[3, 1, 2]]},
        {"name": "B", "entry": [[3, 1]], "exit": "target", "horizon": 4},
    ]
    layout = layout_from_dict(data)
    assert layout.subsystem("B").entry == frozenset({(3, 1, 0)})
    assert layout.subsystem("C").entry == frozenset((2, 1, d) for d in FACINGS)  # can never run: kept
    _, state = run_optimal(LabyrinthBackend(layout, trainer="optimal"))
    assert state.status == "satisfied", state.reason


def test_a_failure_state_in_an_exit_set_is_no_entry_state(tmp_path):
    """Deterministic FrozenLake: A exits in {4, 5}, where 5 is a hole (failure wins), so B is entered at 4 only;
    the best from 4 reaches the goal for sure.  With the hole among B's entry states, B's infimum was 0."""
    from vcrl.backends.tabular import tabular_backend
    from vcrl.envs.system import system_from_dict

    data = {
        "name": "hole-exit",
        "env": {"id": "FrozenLake-v1", "kwargs": {"map_name": "4x4", "is_slippery": False}},
        "model": "toy-text",
        "delta": 0.1,
        "initial": "start",
        "target": "goal",
        "failure": "holes",
        "regions": {
            "start": {"states": [0]},
            "mid": {"states": [4, 5]},
            "goal": {"states": [15]},
            "holes": {"states": [5, 7, 11, 12]},
        },
        "subsystems": [
            {"name": "A", "entry": "start", "exit": "mid", "horizon": 10},
            {"name": "B", "entry": "mid", "exit": "goal", "horizon": 10},
        ],
    }
    system = system_from_dict(data, "hole-exit.yaml")
    assert system.spec.subsystem("B").entry == frozenset({4}) and system.spec.subsystem("A").exit == frozenset({4})
    _, state = run_optimal(tabular_backend(system.mdp, system.spec, "optimal"))
    assert state.status == "satisfied" and state.history[-1]["guaranteed_success"] == pytest.approx(1.0)


def test_a_meta_policy_that_keeps_choosing_a_subsystem_entered_in_its_exit_set_ends():
    """A subsystem whose entry holds its own exit completes at once, forever: the simulator ends the run after
    max_decisions (a loop, no recursion: before it raised RecursionError), as a failure, and so does the exact
    composite (value 0)."""
    from vcrl.envs.tabular import tabular_model
    from vcrl.hlm.planning import MetaPolicy
    from vcrl.verify import composite_success, simulate_composite

    data = dict(CORRIDOR)
    data["subsystems"] = [
        {"name": "A", "entry": [[1, 1], [3, 1]], "exit": [[3, 1, 0]]},
        {"name": "B", "entry": [[1, 1], [3, 1]], "exit": "target", "horizon": 4},
    ]
    layout = layout_from_dict(data)
    hlm, mdp = build_hlm(layout.spec()), tabular_model(layout)
    meta = MetaPolicy.deterministic(hlm, {hlm.initial: "A"})
    tables = {"A": np.full((mdp.n_states, 3), 1 / 3), "B": np.full((mdp.n_states, 3), 1 / 3)}
    succ, _ = simulate_composite(mdp, hlm, meta, tables, 50, np.random.default_rng(0))
    assert succ == 0
    assert composite_success(mdp, hlm, meta, tables) == 0.0
