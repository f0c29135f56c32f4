"""Decomposition and refinement: exact against SCIP, against brute force, on the labyrinth, and properties."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from conftest import (
    LEFT,
    RIGHT,
    bellman_max_reach,
    brute_decomposition,
    brute_max_reach,
    route_optimum,
    simple_routes,
    small_spec_dicts,
    spec_dict,
    sub,
)
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from vcrl.hlm import HLM, build_hlm
from vcrl.hlm.generate import random_spec
from vcrl.properties import Reach
from vcrl.spec import spec_from_dict
from vcrl.synthesis import ExactSolver, allocate, make_solver
from vcrl.synthesis import decompose as _decompose


def task_of(model) -> Reach:
    """The task property the spec file states (P >= 1 - delta), passed to synthesis explicitly."""
    spec = model.spec if isinstance(model, HLM) else model
    return Reach.from_delta(spec.task.delta)


def decompose(model, solver="exact", **options):
    return _decompose(model, task_of(model), solver, **options)


LEFT_P = 0.95 ** (1 / 4)
RIGHT_P = 0.95 ** (1 / 5)


def req_array(hlm, res):
    return np.array([res.requirements[n] for n in hlm.names])


def check_result(hlm, res, tol=1e-9):
    """Everything a result must satisfy, checked with the independent oracles."""
    lower, upper = hlm.lower, hlm.upper
    required = 1.0 - hlm.spec.task.delta
    assert res.required_success == pytest.approx(required)
    assert res.predicted_success == pytest.approx(bellman_max_reach(hlm, lower)[hlm.initial], abs=1e-12)
    if res.status == "infeasible":
        assert res.requirements is None and res.objective is None
        best = bellman_max_reach(hlm, upper)[hlm.initial]
        assert best < required
        assert res.reason is not None
        assert res.reason.best_success == pytest.approx(best, abs=1e-12)
        return
    assert res.status == "optimal"
    assert set(res.requirements) == set(hlm.names)
    p = req_array(hlm, res)
    assert np.all(p >= lower - tol), "a requirement below its estimate"
    assert np.all(p <= upper + tol), "a requirement above its cap"
    assert res.objective == pytest.approx(float((p - lower).sum()), abs=1e-9)
    assert bellman_max_reach(hlm, np.clip(p, 0, 1))[hlm.initial] >= required - tol
    # The reported path is a route to the goal whose product is plan_success and meets the target
    # (with delta = 1 nothing is required and the path may be any walk).
    s = hlm.initial
    for name in res.path:
        k = hlm.index[name]
        assert s in hlm.sources[k]
        s = int(hlm.succ[k])
    if required > 0:
        assert s == hlm.goal
    assert res.plan_success == pytest.approx(math.prod(res.requirements[n] for n in res.path), abs=1e-12)
    assert res.plan_success >= required - tol


# ---------------------------------------------------------------- the labyrinth


def test_labyrinth_first_plan(labyrinth):
    h = build_hlm(labyrinth)
    res = decompose(labyrinth)
    check_result(h, res)
    assert res.status == "optimal"
    assert res.path == LEFT
    for n in h.names:
        assert res.requirements[n] == pytest.approx(LEFT_P if n in LEFT else 0.0, abs=1e-9)
    assert res.objective == pytest.approx(4 * 0.95**0.25, abs=1e-9)
    assert res.objective == pytest.approx(3.949, abs=5e-4)
    assert res.plan_success == pytest.approx(0.95, abs=1e-12)
    assert res.predicted_success == 0.0


def test_labyrinth_c4_converged_moves_right(labyrinth):
    spec = labyrinth.with_estimates({"c4": 0.88}, {"c4": True})
    h = build_hlm(spec)
    res = decompose(spec)
    check_result(h, res)
    assert res.path == RIGHT
    for n in h.names:
        expected = RIGHT_P if n in RIGHT else (0.88 if n == "c4" else 0.0)
        assert res.requirements[n] == pytest.approx(expected, abs=1e-9)
    assert res.objective == pytest.approx(5 * 0.95 ** (1 / 5), abs=1e-9)


def test_labyrinth_c4_not_converged_stays_left(labyrinth):
    spec = labyrinth.with_estimates({"c4": 0.88})
    res = decompose(spec)
    # left: c4 held at 0.88 costs nothing, the other three meet at (0.95/0.88)^(1/3) > 1: impossible,
    # so c4 rises too.  All four at 0.95^(1/4) = 0.98726 > 0.88: cost 4 * 0.98726 - 0.88.
    assert res.path == LEFT
    assert res.objective == pytest.approx(4 * LEFT_P - 0.88, abs=1e-9)


def test_labyrinth_partial_estimates_water_level(labyrinth):
    # c0 estimate 0.99 is above the level 0.95^(1/4), so it stays; the other three share 0.95/0.99.
    spec = labyrinth.with_estimates({"c0": 0.99})
    h = build_hlm(spec)
    res = decompose(spec)
    check_result(h, res)
    mu = (0.95 / 0.99) ** (1 / 3)
    assert res.path == LEFT
    assert res.requirements["c0"] == pytest.approx(0.99, abs=1e-12)
    for n in ("c4", "c5", "c9"):
        assert res.requirements[n] == pytest.approx(mu, abs=1e-9)
    assert res.objective == pytest.approx(3 * mu, abs=1e-9)


def test_labyrinth_one_subsystem_left_to_learn(labyrinth):
    spec = labyrinth.with_estimates({"c0": 1.0, "c5": 1.0, "c9": 1.0})
    res = decompose(spec)
    assert res.path == LEFT
    assert res.requirements["c4"] == pytest.approx(0.95, abs=1e-12)
    assert res.objective == pytest.approx(0.95, abs=1e-12)


def test_labyrinth_estimates_already_enough(labyrinth):
    est = {n: 0.99 for n in labyrinth.names}
    spec = labyrinth.with_estimates(est)
    res = decompose(spec)
    assert res.status == "optimal" and res.objective == 0.0
    assert res.requirements == est
    assert res.predicted_success == pytest.approx(0.99**4)


def test_labyrinth_delta_edges(labyrinth):
    res = decompose(labyrinth.with_delta(0.0))
    assert res.status == "optimal" and res.path == LEFT
    assert res.objective == pytest.approx(4.0)
    res = decompose(labyrinth.with_delta(1.0))
    assert res.status == "optimal" and res.objective == 0.0
    res = decompose(labyrinth.with_delta(0.1))
    assert res.objective == pytest.approx(4 * 0.9**0.25, abs=1e-9)


def test_labyrinth_infeasible_everything_capped(labyrinth):
    caps = {n: 0.9 for n in labyrinth.names}
    spec = labyrinth.with_estimates(caps, {n: True for n in caps})
    res = decompose(spec)
    check_result(build_hlm(spec), res)
    assert res.status == "infeasible"
    assert res.reason.best_success == pytest.approx(0.9**4)
    assert res.reason.required == pytest.approx(0.95)
    routes = {r.path: r for r in res.reason.routes}
    assert set(routes) == {LEFT, RIGHT}
    assert set(routes[LEFT].blocking) == set(LEFT)
    assert set(routes[RIGHT].blocking) == set(RIGHT)
    assert routes[LEFT].max_success == pytest.approx(0.9**4)
    assert routes[RIGHT].max_success == pytest.approx(0.9**5)
    msg = str(res.reason)
    for n in LEFT + RIGHT:
        assert n in msg
    assert "0.6561" in msg


def test_labyrinth_infeasible_two_blockers(labyrinth):
    spec = labyrinth.with_estimates({"c4": 0.88, "c8": 0.9}, {"c4": True, "c8": True})
    h = build_hlm(spec)
    res = decompose(spec)
    check_result(h, res)
    assert res.status == "infeasible"
    assert res.reason.best_success == pytest.approx(0.9)
    routes = {r.path: r for r in res.reason.routes}
    assert routes[RIGHT].blocking == ("c8",)
    assert routes[LEFT].blocking == ("c4",)
    assert res.reason.routes[0].path == RIGHT  # the best route first
    msg = str(res.reason)
    assert "c4" in msg and "c8" in msg and "0.9" in msg


def test_infeasible_without_any_route():
    # the only subsystem into the target starts from a state nothing reaches
    d = spec_dict([sub("a", ["s0"], ["m"]), sub("b", ["island"], ["g"])])
    spec = spec_from_dict(d)
    res = decompose(spec)
    assert res.status == "infeasible"
    assert res.reason.best_success == 0.0
    assert res.reason.routes == ()
    assert "no route" in str(res.reason)


@pytest.mark.parametrize("delta", [0.5, 1 - 1e-9, 0.9999999999999999])
def test_unreachable_goal_with_delta_near_one_is_infeasible(delta):
    """Regression: with no route and 0 < 1 - delta < 1e-12 the exact solver hit an AssertionError."""
    d = spec_dict([sub("k0", ["s0"], ["dead"]), sub("k1", ["x"], ["g"])], delta=delta)
    res = decompose(spec_from_dict(d))
    assert res.status == "infeasible"
    assert res.reason.best_success == 0.0


def test_unreachable_goal_with_delta_one_is_trivially_optimal():
    d = spec_dict([sub("k0", ["s0"], ["dead"]), sub("k1", ["x"], ["g"])], delta=1.0)
    res = decompose(spec_from_dict(d))
    assert res.status == "optimal" and res.objective == 0.0


def test_cap_a_hair_below_a_tiny_target():
    """Regression: a cap 5e-13 below a target of 1e-6 passed the absolute-slack feasibility test,
    then no route got an allocation and the solver crashed with a TypeError."""
    d = spec_dict([sub("k0", ["s0"], ["g"], estimate=9.999995e-07, converged=True)], delta=1 - 1e-06)
    res = decompose(spec_from_dict(d))
    assert res.status == "infeasible"
    assert res.reason.best_success == pytest.approx(9.999995e-07, rel=1e-12)


def test_cap_within_relative_tolerance_of_target():
    d = spec_dict([sub("k0", ["s0"], ["g"], estimate=0.95 - 5e-14, converged=True)], delta=0.05)
    res = decompose(spec_from_dict(d))
    assert res.status == "optimal" and res.objective == 0.0


def test_labyrinth_scip_agrees(labyrinth):
    for spec in (labyrinth, labyrinth.with_estimates({"c4": 0.88}, {"c4": True})):
        a, b = decompose(spec), decompose(spec, "scip")
        check_result(build_hlm(spec), b, tol=1e-7)
        assert a.status == b.status == "optimal"
        assert a.objective == pytest.approx(b.objective, abs=1e-5)
        assert b.path == a.path


def test_unknown_solver(labyrinth):
    with pytest.raises(ValueError, match="nope"):
        decompose(labyrinth, "nope")
    with pytest.raises(ValueError):
        make_solver("nope")


def test_initial_state_in_target_is_trivially_optimal():
    spec = spec_from_dict(spec_dict([sub("a", ["g"], ["g"], estimate=0.3)], initial="g"))
    res = decompose(spec)
    assert res.status == "optimal" and res.objective == 0.0 and res.path == ()
    assert res.requirements == {"a": 0.3}


# ---------------------------------------------------------------- exact against SCIP


def _random_case(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 11))
    kw = dict(
        seed=seed,
        p_estimate=float(rng.uniform(0.2, 0.9)),
        p_converged=float(rng.uniform(0.0, 0.7)),
        p_back=float(rng.uniform(0.0, 0.3)),
        p_dead=float(rng.uniform(0.05, 0.4)),
        p_shared=float(rng.uniform(0.0, 0.4)),
    )
    if rng.random() < 0.3:
        kw["delta"] = float(rng.choice([0.0, 0.001, 0.01, 0.05, 0.2, 0.6]))
    return random_spec(n, **kw)


N_SCIP = 220


@pytest.fixture(scope="module")
def scip_cases():
    pytest.importorskip("pyscipopt")
    out = []
    for seed in range(N_SCIP):
        h = build_hlm(_random_case(seed))
        out.append((seed, h, decompose(h, "exact"), decompose(h, "scip")))
    return out


def test_scip_sample_is_varied(scip_cases):
    """Guard the sample itself: enough infeasible, trivial and non-trivial cases, with cycles and multi-state sets."""
    statuses = [e.status for _, _, e, _ in scip_cases]
    nontrivial = [e for _, _, e, _ in scip_cases if e.status == "optimal" and e.objective > 1e-6]
    assert len(scip_cases) >= 200
    assert statuses.count("infeasible") >= 10
    assert len(nontrivial) >= 80
    assert sum(bool(h.cycles()) for _, h, _, _ in scip_cases) >= 20
    assert sum(any(len(c.entry) > 1 for c in h.spec.subsystems) for _, h, _, _ in scip_cases) >= 100
    assert sum(any(c.converged for c in h.spec.subsystems) for _, h, _, _ in scip_cases) >= 100
    assert sum(int(h.fail) in set(map(int, h.succ)) for _, h, _, _ in scip_cases) >= 20


def test_exact_matches_scip(scip_cases):
    bad = []
    for seed, h, e, s in scip_cases:
        if e.status != s.status:
            bad.append((seed, e.status, s.status))
        elif e.status == "optimal" and abs(e.objective - s.objective) > 1e-5:
            bad.append((seed, e.objective, s.objective))
    assert not bad, f"exact and SCIP disagree (seed, exact, scip): {bad[:10]}"


def test_exact_results_valid_on_scip_sample(scip_cases):
    for seed, h, e, _ in scip_cases:
        check_result(h, e)


def test_scip_results_valid_on_scip_sample(scip_cases):
    for seed, h, _, s in scip_cases:
        check_result(h, s, tol=1e-6)


# ---------------------------------------------------------------- exact against brute force


@pytest.mark.parametrize("seed", range(40))
def test_exact_matches_route_enumeration(seed):
    h = build_hlm(_random_case(10_000 + seed))
    status, obj = brute_decomposition(h)
    res = decompose(h)
    assert res.status == status
    if status == "optimal":
        assert res.objective == pytest.approx(obj, abs=1e-6)


@settings(max_examples=120, deadline=None)
@given(small_spec_dicts())
def test_exact_matches_route_enumeration_hypothesis(d):
    h = build_hlm(spec_from_dict(d))
    status, obj = brute_decomposition(h)
    res = decompose(h)
    check_result(h, res)
    assert res.status == status
    if status == "optimal":
        assert res.objective == pytest.approx(obj, abs=1e-6)


def test_route_oracle_sanity():
    """The SLSQP route oracle itself against closed forms."""
    assert route_optimum([0, 0], [1, 1], 0.81) == pytest.approx(1.8, abs=1e-7)
    assert route_optimum([0.95, 0], [1, 1], 0.9) == pytest.approx(0.9 / 0.95, abs=1e-7)
    assert route_optimum([0, 0], [0.5, 1], 0.45) == pytest.approx(0.5 + 0.9, abs=1e-7)
    assert route_optimum([0, 0], [0.5, 1], 0.6) is None
    assert route_optimum([0.9, 0.9], [1, 1], 0.8) == 0.0


def grid_check(hlm, steps=21):
    """Assumption-free oracle: every grid point in the box that meets the target costs at least the optimum.

    Feasibility at a grid point is decided by brute force over all
    deterministic memoryless policies; the optimal decomposition may use any
    policy, but for fixed p a deterministic one is optimal (MDP theory).
    """
    lower, upper = hlm.lower, hlm.upper
    required = 1 - hlm.spec.task.delta
    axes = [np.unique(np.r_[np.linspace(lo, hi, steps), lo, hi]) for lo, hi in zip(lower, upper)]
    best = math.inf
    for point in itertools.product(*axes):
        p = np.array(point)
        cost = float((p - lower).sum())
        if cost < best and brute_max_reach(hlm, p)[hlm.initial] >= required - 1e-12:
            best = cost
    return best


TINY = [
    # two routes sharing a subsystem, with a detour through a cycle
    spec_dict(
        [
            sub("a", ["s0"], ["m"]),
            sub("b", ["m"], ["g"], estimate=0.5),
            sub("c", ["s0"], ["g"], estimate=0.6, converged=True),
        ],
        delta=0.2,
    ),
    spec_dict(
        [
            sub("a", ["s0"], ["m"], estimate=0.7),
            sub("back", ["m"], ["s0"], estimate=0.99),
            sub("b", ["m"], ["g"], estimate=0.3),
        ],
        delta=0.3,
    ),
    spec_dict(
        [
            sub("x", ["s0"], ["g"], estimate=0.8, converged=True),
            sub("y", ["s0"], ["m"], estimate=0.95),
            sub("z", ["m"], ["g"], estimate=0.2),
        ],
        delta=0.1,
    ),
    spec_dict(
        [
            sub("x", ["s0"], ["g"], estimate=0.5, converged=True),
            sub("y", ["s0"], ["m"], estimate=0.8, converged=True),
            sub("z", ["m"], ["g"], estimate=0.2),
        ],
        delta=0.3,
    ),
]


@pytest.mark.parametrize("d", TINY)
def test_exact_against_grid_search(d):
    h = build_hlm(spec_from_dict(d))
    res = decompose(h)
    grid = grid_check(h)
    if res.status == "infeasible":
        assert grid == math.inf
        return
    check_result(h, res)
    assert res.objective <= grid + 1e-9  # no feasible grid point is cheaper
    assert grid - res.objective < 0.1  # and the grid gets close (step 0.05 on at most three axes)


def test_grid_example_by_hand():
    # route a-b: a free, b >= 0.5: min a + (b - 0.5) with ab >= 0.8 -> a = b = sqrt(0.8) (> 0.5): cost 2 sqrt(0.8) - 0.5
    # route c: capped at 0.6 < 0.8: infeasible.
    h = build_hlm(spec_from_dict(TINY[0]))
    res = decompose(h)
    assert res.path == ("a", "b")
    assert res.objective == pytest.approx(2 * math.sqrt(0.8) - 0.5, abs=1e-9)
    assert res.requirements["c"] == 0.6


def test_cheaper_long_route_beats_short_expensive_one():
    # direct: one subsystem from 0 to 0.9 costs 0.9; long: three at 0.99 estimates need 0.9^(1/3)... none:
    # 0.99^3 = 0.970 >= 0.9 already, so the long route is free.
    d = spec_dict(
        [
            sub("direct", ["s0"], ["g"]),
            sub("l1", ["s0"], ["m1"], estimate=0.99),
            sub("l2", ["m1"], ["m2"], estimate=0.99),
            sub("l3", ["m2"], ["g"], estimate=0.99),
        ],
        delta=0.1,
    )
    res = decompose(spec_from_dict(d))
    assert res.objective == 0.0 and res.path == ("l1", "l2", "l3")
    d["subsystems"][1]["estimate"] = 0.5
    res = decompose(spec_from_dict(d))
    # long route now costs 0.9/0.99^2 - 0.5 = 0.418..., cheaper than direct 0.9
    assert res.path == ("l1", "l2", "l3")
    assert res.objective == pytest.approx(0.9 / 0.99**2 - 0.5, abs=1e-9)


# ---------------------------------------------------------------- allocate (one route, closed form)


@pytest.mark.parametrize("seed", range(60))
def test_allocate_matches_slsqp(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 8))
    lower = np.where(rng.random(n) < 0.4, 0.0, rng.random(n))
    upper = np.where(rng.random(n) < 0.3, np.maximum(lower, rng.random(n)), 1.0)
    required = float(rng.uniform(0.3, 1.0))
    got = allocate(lower, upper, math.log(required))
    expected = route_optimum(lower, upper, required)
    if expected is None:
        assert got is None
        return
    p, cost = got
    assert np.all(p >= lower - 1e-12) and np.all(p <= upper + 1e-12)
    assert np.prod(p) >= required * (1 - 1e-9)
    assert cost == pytest.approx(float((p - lower).sum()), abs=1e-12)
    assert cost == pytest.approx(expected, abs=1e-6)


def test_allocate_by_hand():
    p, cost = allocate(np.zeros(4), np.ones(4), math.log(0.95))
    assert np.allclose(p, LEFT_P) and cost == pytest.approx(4 * LEFT_P)
    assert allocate(np.zeros(2), np.array([0.5, 1.0]), math.log(0.6)) is None
    p, cost = allocate(np.array([0.0, 0.0]), np.array([0.6, 1.0]), math.log(0.5))
    # free level sqrt(0.5) = 0.707 > 0.6 cap, so p0 = 0.6, p1 = 0.5/0.6
    assert p == pytest.approx([0.6, 0.5 / 0.6]) and cost == pytest.approx(0.6 + 0.5 / 0.6)
    p, cost = allocate(np.array([0.9, 0.9]), np.ones(2), math.log(0.5))
    assert cost == 0.0 and list(p) == [0.9, 0.9]


# ---------------------------------------------------------------- properties


@settings(max_examples=80, deadline=None)
@given(small_spec_dicts(), st.integers(0, 5), st.floats(0.0, 1.0))
def test_raising_an_estimate_never_lowers_predicted_success(d, which, raise_to):
    spec = spec_from_dict(d)
    k = which % len(spec.subsystems)
    c = spec.subsystems[k]
    assume(raise_to >= c.estimate)
    higher = spec.with_estimates({c.name: raise_to})
    a, b = decompose(spec), decompose(higher)
    assert b.predicted_success >= a.predicted_success - 1e-12
    # and the capped reach (what refinement can ever achieve) never falls when an unconverged estimate rises
    if not c.converged:
        assert (a.status == "optimal") <= (b.status == "optimal")


@settings(max_examples=80, deadline=None)
@given(small_spec_dicts(), st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_raising_delta_never_raises_the_objective(d, d1, d2):
    lo, hi = sorted((d1, d2))
    spec = spec_from_dict(d)
    a, b = decompose(spec.with_delta(lo)), decompose(spec.with_delta(hi))
    if a.status == "optimal":
        assert b.status == "optimal"
        assert b.objective <= a.objective + 1e-9


@settings(max_examples=100, deadline=None)
@given(small_spec_dicts())
def test_requirements_within_estimates_and_caps(d):
    spec = spec_from_dict(d)
    h = build_hlm(spec)
    res = decompose(h)
    check_result(h, res)
    if res.status == "optimal":
        for c in spec.subsystems:
            r = res.requirements[c.name]
            assert r >= c.estimate - 1e-12
            assert r <= (c.estimate if c.converged else 1.0) + 1e-12
            if c.name not in res.path:
                assert r == c.estimate  # off the route nothing needs to be learnt
    if res.predicted_success >= 1 - spec.task.delta:
        assert res.status == "optimal" and res.objective == 0.0


@settings(max_examples=60, deadline=None)
@given(small_spec_dicts())
def test_simple_routes_oracle_covers_exact_path(d):
    """The exact path is one of the oracle's simple routes."""
    h = build_hlm(spec_from_dict(d))
    res = decompose(h)
    if res.status == "optimal" and res.path and h.spec.task.delta < 1:
        routes = {tuple(h.names[k] for k in ks) for ks in simple_routes(h)}
        assert res.path in routes


# ---------------------------------------------------------------- gurobi (optional)


def test_gurobi_matches_exact():
    pytest.importorskip("gurobipy")
    for seed in range(30):
        h = build_hlm(_random_case(20_000 + seed))
        e, g = decompose(h, "exact"), decompose(h, "gurobi")
        assert e.status == g.status, seed
        check_result(h, g, tol=1e-6)
        if e.status == "optimal":
            assert g.objective == pytest.approx(e.objective, abs=1e-5), seed


def test_gurobi_labyrinth(labyrinth):
    pytest.importorskip("gurobipy")
    res = decompose(labyrinth, "gurobi")
    assert res.path == LEFT
    assert res.objective == pytest.approx(4 * LEFT_P, abs=1e-5)


# ---------------------------------------------------------------- the synthesis certificate


def test_truncated_branch_and_bound_is_not_proven():
    """A search cut short by max_expansions returns a valid decomposition with proven False, not 'optimal'."""
    found = None
    for seed in range(40):
        spec = random_spec(60, seed, p_converged=0.1, estimate_low=0.9)
        base = build_hlm(spec)
        from vcrl.hlm import max_reach

        capped = max_reach(base, base.upper).value
        if capped <= 0:
            continue
        h = build_hlm(spec.with_delta(1.0 - 0.9 * capped))
        full = ExactSolver().solve(h, task_of(h))
        if full.feasible and full.stats.get("expanded", 0) > 1:
            found = (h, full)
            break
    assert found is not None, "no instance needs the branch and bound"
    h, full = found
    assert full.status == "optimal" and full.proven and full.stats["proven"]
    cut = ExactSolver(max_expansions=1).solve(h, task_of(h))
    assert cut.status == "feasible" and not cut.proven and cut.stats["proven"] is False
    assert cut.to_dict()["proven"] is False
    # still a valid decomposition: its route meets the threshold under its requirements
    assert cut.plan_success >= task_of(h).threshold * (1 - 1e-9)
    assert cut.objective >= full.objective - 1e-9


def test_decompose_needs_the_task_property():
    spec = random_spec(5, 0)
    with pytest.raises(TypeError, match="Reach"):
        _decompose(spec, 0.95)
