"""Planning in the HLM: max_reach against brute force, evaluate against an independent solver."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import (
    LEFT,
    RIGHT,
    bellman_max_reach,
    brute_max_reach,
    n_deterministic_policies,
    policy_values,
    small_spec_dicts,
    spec_dict,
    sub,
    transition_matrix,
)
from hypothesis import given, settings
from hypothesis import strategies as st

from vcrl.hlm import MetaPolicy, build_hlm, evaluate, max_reach, success_probability
from vcrl.hlm.generate import random_spec
from vcrl.spec import spec_from_dict


def random_p(rng, n):
    """Parameters with exact zeros and ones mixed in, to exercise zero-weight and removed edges."""
    p = rng.random(n)
    r = rng.random(n)
    p[r < 0.15] = 0.0
    p[(r >= 0.15) & (r < 0.3)] = 1.0
    return p


def walk(hlm, path):
    """Follow a route of subsystem names from the initial class; returns the visited classes."""
    s, seen = hlm.initial, [hlm.initial]
    for name in path:
        k = hlm.index[name]
        assert s in hlm.sources[k], f"{name} is not available in class {s}"
        s = int(hlm.succ[k])
        seen.append(s)
    return seen


def check_plan(hlm, p, oracle=brute_max_reach, plan=None):
    """max_reach(hlm, p) (or the given plan) against the oracle's optimal values; returns the plan."""
    plan = max_reach(hlm, p) if plan is None else plan
    brute = oracle(hlm, p)
    np.testing.assert_allclose(plan.values, brute, rtol=0, atol=1e-12)
    assert plan.value == pytest.approx(brute[hlm.initial], abs=1e-12)
    # The returned policy really achieves the values, from every state.
    np.testing.assert_allclose(policy_values(hlm, p, plan.policy.rows), brute, rtol=0, atol=1e-12)
    # The success of following the path: the product of its p if it ends at the goal, else 0.  It is the
    # optimal value in every case (the oracle's, not the planner's, decides which case this is).
    visited = walk(hlm, plan.path)
    along = math.prod(p[hlm.index[n]] for n in plan.path) if visited[-1] == hlm.goal else 0.0
    assert along == pytest.approx(brute[hlm.initial], rel=1e-12, abs=1e-300)
    if brute[hlm.initial] > 0:  # the goal is reachable: the path is a simple route that ends there
        assert len(set(visited)) == len(visited)
        assert visited[-1] == hlm.goal
    return plan


def test_check_plan_catches_a_wrong_plan():
    """Negative control: check_plan fails for a plan whose values are off, or whose path is not optimal."""
    import dataclasses

    h = two_room_cycle()
    p = np.array([0.9, 0.3, 0.8, 0.7, 0.5])
    right = check_plan(h, p)
    wrong_values = right.values.copy()
    wrong_values[h.initial] = 0.3  # the direct route's value, not the optimum 0.63
    wrong_value = dataclasses.replace(right, value=0.3, values=wrong_values)
    wrong_path = dataclasses.replace(right, path=("ga",))  # the right values, but a path worth 0.3 < 0.63
    for wrong in (wrong_value, wrong_path):
        with pytest.raises(AssertionError):
            check_plan(h, p, plan=wrong)


# ---------------------------------------------------------------- hand-written HLMs


def two_room_cycle():
    """A: a (A->B), ga (A->goal); B: b (B->A), gb (B->goal), pit (B->fail)."""
    d = spec_dict(
        [
            sub("a", ["s0"], ["m"]),
            sub("ga", ["s0"], ["g"]),
            sub("b", ["m"], ["s0"]),
            sub("gb", ["m"], ["g"]),
            sub("pit", ["m"], ["lava"]),
        ]
    )
    return build_hlm(spec_from_dict(d))


def test_oracle_on_a_hand_example():
    """The oracle itself against a closed form: the two-room cycle under a stochastic policy."""
    h = two_room_cycle()
    pa, pga, pb, pgb, ppit = 0.9, 0.3, 0.8, 0.7, 0.5
    p = np.array([pa, pga, pb, pgb, ppit])
    alpha, beta, gamma = 0.6, 0.3, 0.2  # A: a w.p. alpha; B: b w.p. beta, pit w.p. gamma
    A, B = h.class_of("s0"), h.class_of("m")
    rows = [{} for _ in range(h.n_states)]
    rows[A] = {0: alpha, 1: 1 - alpha}
    rows[B] = {2: beta, 3: 1 - beta - gamma, 4: gamma}
    # V_A = alpha pa V_B + (1 - alpha) pga;  V_B = beta pb V_A + (1 - beta - gamma) pgb
    va = (alpha * pa * (1 - beta - gamma) * pgb + (1 - alpha) * pga) / (1 - alpha * beta * pa * pb)
    vb = beta * pb * va + (1 - beta - gamma) * pgb
    got = policy_values(h, p, rows)
    assert got[A] == pytest.approx(va, abs=1e-14)
    assert got[B] == pytest.approx(vb, abs=1e-14)
    # and value iteration from zero converges to the same least fixed point
    P = transition_matrix(h, p, rows)
    x = np.zeros(h.n_states)
    x[h.goal] = 1
    for _ in range(2000):
        x = P @ x
    assert x[A] == pytest.approx(va, abs=1e-12)


def test_max_reach_two_room_cycle_values():
    h = two_room_cycle()
    A, B = h.class_of("s0"), h.class_of("m")
    # direct: 0.3; via B: 0.9 * 0.7 = 0.63
    plan = check_plan(h, np.array([0.9, 0.3, 0.8, 0.7, 0.5]))
    assert plan.value == pytest.approx(0.63)
    assert plan.path == ("a", "gb")
    assert plan.values[B] == pytest.approx(0.7)
    # direct route better
    plan = check_plan(h, np.array([0.9, 0.95, 0.8, 0.7, 0.5]))
    assert plan.path == ("ga",)
    assert plan.values[B] == pytest.approx(0.8 * 0.95)  # B is better off going back to A
    assert plan.policy.choice(B) == h.index["b"]
    assert plan.values[A] == pytest.approx(0.95)


def test_max_reach_all_ones_reaches_with_certainty(labyrinth):
    h = build_hlm(labyrinth)
    plan = check_plan(h, np.ones(12))
    assert plan.value == 1.0
    assert plan.path in (LEFT, RIGHT)


def test_max_reach_all_zero(labyrinth):
    h = build_hlm(labyrinth)
    plan = max_reach(h, np.zeros(12))
    assert plan.value == 0.0
    assert np.all(plan.values[np.arange(12) != h.goal] == 0) and plan.values[h.goal] == 1.0


def test_labyrinth_routes(labyrinth):
    h = build_hlm(labyrinth)
    p = {n: 0.9 for n in h.names}
    plan = check_plan(h, h.params(p))
    assert plan.path == LEFT and plan.value == pytest.approx(0.9**4)
    p["c4"] = 0.5
    plan = check_plan(h, h.params(p))
    assert plan.path == RIGHT and plan.value == pytest.approx(0.9**5)
    # the cycle leads nowhere, even with certainty on c6/c7
    p = {n: 0.0 for n in h.names} | {"c1": 1.0, "c2": 1.0, "c6": 1.0, "c7": 1.0}
    plan = check_plan(h, h.params(p))
    assert plan.value == 0.0
    assert plan.values[h.class_of((10, 5, 1))] == 0.0


def test_dead_ends_and_self_loops():
    d = spec_dict(
        [
            sub("spin", ["s0"], ["s0"]),
            sub("pit", ["s0"], ["lava"]),
            sub("go", ["s0"], ["m"]),
            sub("stuck", ["m"], ["m"]),
            sub("out", ["m"], ["g"]),
        ]
    )
    h = build_hlm(spec_from_dict(d))
    check_plan(h, np.array([1.0, 1.0, 0.5, 1.0, 0.5]))
    plan = check_plan(h, np.array([1.0, 1.0, 0.5, 1.0, 0.0]))
    assert plan.value == 0.0


def test_parallel_subsystems_pick_the_best():
    d = spec_dict([sub(f"p{k}", ["s0"], ["g"]) for k in range(4)])
    h = build_hlm(spec_from_dict(d))
    plan = check_plan(h, np.array([0.2, 0.9, 0.4, 0.9]))
    assert plan.value == pytest.approx(0.9)
    assert plan.path in (("p1",), ("p3",))


def test_initial_is_goal():
    h = build_hlm(spec_from_dict(spec_dict([sub("a", ["g"], ["g"])], initial="g")))
    plan = max_reach(h, [0.0])
    assert plan.value == 1.0 and plan.path == ()


def test_max_reach_rejects_bad_parameters(labyrinth):
    h = build_hlm(labyrinth)
    with pytest.raises(ValueError):
        max_reach(h, np.full(12, 1.1))
    with pytest.raises(ValueError):
        max_reach(h, np.full(12, -0.1))


# ---------------------------------------------------------------- random HLMs against brute force


@pytest.mark.parametrize("seed", range(60))
def test_max_reach_matches_brute_force_on_random_specs(seed):
    rng = np.random.default_rng(1000 + seed)
    spec = random_spec(int(rng.integers(2, 11)), seed=seed, p_back=0.3, p_dead=0.15, p_shared=0.3)
    h = build_hlm(spec)
    # enumeration of every deterministic policy where that is cheap, Bellman iteration otherwise
    oracle = brute_max_reach if n_deterministic_policies(h) <= 3000 else bellman_max_reach
    for _ in range(3):
        check_plan(h, random_p(rng, h.n_subsystems), oracle)


@settings(max_examples=150, deadline=None)
@given(small_spec_dicts(), st.integers(0, 2**32 - 1))
def test_max_reach_matches_brute_force_hypothesis(d, seed):
    h = build_hlm(spec_from_dict(d))
    check_plan(h, random_p(np.random.default_rng(seed), h.n_subsystems))


# ---------------------------------------------------------------- evaluate


def random_rows(hlm, rng, leak=True):
    rows = [{} for _ in range(hlm.n_states)]
    for s, acts in enumerate(hlm.actions):
        if not acts:
            continue
        w = rng.dirichlet(np.ones(len(acts)))
        if leak and rng.random() < 0.2:
            w *= rng.random()  # some probability of running nothing
        w[rng.random(len(acts)) < 0.2] = 0.0
        rows[s] = {int(k): float(x) for k, x in zip(acts, w) if x > 0}
    return rows


@pytest.mark.parametrize("seed", range(40))
def test_evaluate_stochastic_policies(seed):
    rng = np.random.default_rng(seed)
    spec = random_spec(int(rng.integers(2, 13)), seed=500 + seed, p_back=0.3, p_shared=0.3)
    h = build_hlm(spec)
    for _ in range(3):
        p = random_p(rng, h.n_subsystems)
        rows = random_rows(h, rng)
        expected = policy_values(h, p, rows)
        got = evaluate(h, p, MetaPolicy(tuple(rows)))
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-10)
        assert success_probability(h, p, MetaPolicy(tuple(rows))) == pytest.approx(expected[h.initial], abs=1e-10)


def test_evaluate_two_room_cycle_closed_form():
    h = two_room_cycle()
    p = np.array([0.95, 0.1, 0.99, 0.2, 0.0])
    alpha, beta = 0.7, 0.6
    A, B = h.class_of("s0"), h.class_of("m")
    dense = np.zeros((h.n_states, h.n_subsystems))
    dense[A, 0], dense[A, 1] = alpha, 1 - alpha
    dense[B, 2], dense[B, 3] = beta, 1 - beta
    va = (alpha * 0.95 * (1 - beta) * 0.2 + (1 - alpha) * 0.1) / (1 - alpha * beta * 0.95 * 0.99)
    vals = evaluate(h, p, MetaPolicy(dense))
    assert vals[A] == pytest.approx(va, abs=1e-13)
    assert vals[B] == pytest.approx(beta * 0.99 * va + (1 - beta) * 0.2, abs=1e-13)
    assert vals[h.goal] == 1.0 and vals[h.fail] == 0.0


def test_evaluate_certain_cycle_never_reaches():
    """A policy that loops forever with probability one has value zero (no singular solve)."""
    h = two_room_cycle()
    p = np.array([1.0, 1.0, 1.0, 1.0, 1.0])
    pol = MetaPolicy.deterministic(h, {h.class_of("s0"): "a", h.class_of("m"): "b"})
    vals = evaluate(h, p, pol)
    assert vals[h.class_of("s0")] == 0.0 and vals[h.class_of("m")] == 0.0


def test_evaluate_deterministic_policies_against_the_oracles(labyrinth):
    """evaluate on max_reach's policy: the oracle's linear solve of that policy, and the brute-force optimum."""
    h = build_hlm(labyrinth)
    rng = np.random.default_rng(3)
    for _ in range(10):
        p = random_p(rng, 12)
        plan = max_reach(h, p)
        got = evaluate(h, p, plan.policy)
        np.testing.assert_allclose(got, policy_values(h, p, plan.policy.rows), rtol=0, atol=1e-12)
        np.testing.assert_allclose(got, brute_max_reach(h, p), rtol=0, atol=1e-12)


def test_evaluate_labyrinth_mixed_route(labyrinth):
    h = build_hlm(labyrinth)
    p = np.full(12, 0.9)
    dense = np.zeros((12, 12))
    for s, acts in enumerate(h.actions):
        for k in acts:
            dense[s, k] = 1.0 / len(acts)
    # half left (0.9^4), half right (0.9 * (0.5 * 0 [c2 into the cycle] + 0.5 * 0.9^4))
    expected = 0.5 * 0.9**4 + 0.5 * 0.9 * 0.5 * 0.9**4
    assert success_probability(h, p, MetaPolicy(dense)) == pytest.approx(expected, abs=1e-13)


def test_evaluate_rejects_wrong_shape(labyrinth):
    h = build_hlm(labyrinth)
    with pytest.raises(ValueError):
        evaluate(h, np.ones(12), MetaPolicy(tuple({} for _ in range(5))))


def test_meta_policy_deterministic_rejects_unavailable(labyrinth):
    h = build_hlm(labyrinth)
    with pytest.raises(ValueError, match="c9"):
        MetaPolicy.deterministic(h, {h.initial: "c9"})


def test_meta_policy_path_stops_at_cycle(labyrinth):
    h = build_hlm(labyrinth)
    pol = MetaPolicy.deterministic(
        h, {h.initial: "c1", h.class_of((5, 2, 1)): "c2", h.class_of((10, 5, 1)): "c6", h.class_of((10, 13, 1)): "c7"}
    )
    assert pol.path(h) == ("c1", "c2", "c6", "c7")
    assert success_probability(h, np.ones(12), pol) == 0.0
