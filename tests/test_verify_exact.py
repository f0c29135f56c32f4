"""Exact verification on small MDPs, against oracles that share no code with vcrl.verify.

Oracles:
- subtask success: depth-first enumeration of every path of the subsystem run;
- optimal success: expectimax over the tree of histories (any history-dependent policy);
- composite success: per-run exit distributions by path enumeration, composed by
  unrolling decisions to a fixed depth, which sandwiches the exact value
  between the mass already at the target and that plus the mass still running,
  and composed exactly by a dense linear solve over decision states
  (`conftest.reach_probabilities`);
- closed forms for a hand-built chain with an HLM cycle;
- the induced DTMC solved by scipy and model-checked by Storm.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest
from conftest import reach_probabilities
from hypothesis import given, settings
from hypothesis import strategies as st

from vcrl.hlm import MetaPolicy, build_hlm, evaluate, max_reach
from vcrl.mdp import TabularMDP
from vcrl.spec import Spec, Subsystem, Task, validate
from vcrl.verify import (
    compose,
    composite_success,
    greedy_optimal_table,
    greedy_stage_actions,
    induced_dtmc,
    optimal_q_values,
    optimal_subtask_success,
    optimal_upper_bounds,
    policy_table,
    subsystem_success,
    subtask_success,
    subtask_success_batch,
    verify_composite,
)
from vcrl.verify.policies import reach_q_values, softmax_policies

SEEDS = st.integers(0, 2**32 - 1)


# ---------------------------------------------------------------- random instances


def random_mdp(rng, n_states=None, n_actions=None, n_outcomes=None) -> TabularMDP:
    """A small MDP over integer states with some absorbing (lava) states and zero-probability padding."""
    n = n_states or int(rng.integers(2, 7))
    a = n_actions or int(rng.integers(1, 4))
    k = n_outcomes or int(rng.integers(1, 3))
    nxt = rng.integers(0, n, size=(n, a, k))
    probs = rng.dirichlet(np.ones(k), size=(n, a))
    probs[rng.random((n, a, k)) < 0.15] = 0.0  # exact zeros and deterministic rows
    probs[probs.sum(axis=2) == 0, 0] = 1.0
    probs /= probs.sum(axis=2, keepdims=True)
    lava = rng.random(n) < 0.12
    nxt[lava] = np.arange(n)[lava, None, None]
    probs[lava] = 0.0
    probs[lava, :, 0] = 1.0
    return TabularMDP(tuple(range(n)), tuple(f"a{i}" for i in range(a)), nxt, probs, lava)


def random_policy(rng, mdp: TabularMDP) -> np.ndarray:
    pi = rng.dirichlet(np.ones(mdp.n_actions), size=mdp.n_states)
    det = rng.random(mdp.n_states) < 0.3  # some deterministic rows
    pi[det] = np.eye(mdp.n_actions)[rng.integers(0, mdp.n_actions, det.sum())]
    return pi


def random_spec(rng, n: int, max_subsystems: int = 4, lava_states=None) -> Spec:
    """A composable spec over states 0..n-1, built from classes so composability holds by construction.

    Non-target states are split into classes and free states; each subsystem is
    available on some classes (its entry set is their union) and exits into
    exactly the target, a subset of one class, or a subset of the free states.
    Lava may lie anywhere, entry and exit sets included.
    """
    order = rng.permutation(n)
    n_target = min(int(rng.integers(1, max(2, n // 3) + 1)), n - 1)
    target = frozenset(int(s) for s in order[:n_target])
    rest = [int(s) for s in order[n_target:]]
    n_classes = int(rng.integers(1, min(3, len(rest)) + 1))
    role = rng.integers(-1, n_classes, size=len(rest))
    role[:n_classes] = np.arange(n_classes)  # every class holds a state
    classes = [[s for s, r in zip(rest, role, strict=True) if r == q] for q in range(n_classes)]
    free = [s for s, r in zip(rest, role, strict=True) if r == -1]
    subs = []
    m = int(rng.integers(1, max_subsystems + 1))
    for i in range(m):
        avail = [q for q in range(n_classes) if rng.random() < 0.5] or [int(rng.integers(n_classes))]
        entry = frozenset(s for q in avail for s in classes[q])
        kind = "target" if i == m - 1 else rng.choice(["target", "target", "class", "class", "class", "free"])
        if kind == "free" and not free:
            kind = "class"
        if kind == "target":
            exit_ = target
        else:
            pool = classes[int(rng.integers(n_classes))] if kind == "class" else free
            size = int(rng.integers(1, len(pool) + 1))
            exit_ = frozenset(int(s) for s in rng.choice(pool, size=size, replace=False))
        subs.append(Subsystem(f"k{i}", entry, exit_, int(rng.integers(1, 5))))
    # start off lava where possible, so that most draws are not trivially 0
    lava = set() if lava_states is None else set(lava_states)
    initial = min(subs[0].entry, key=lambda s: (s in lava, s))
    return validate(Spec(Task(initial, target), tuple(subs)))


def random_meta(rng, hlm, deficit: bool = False) -> MetaPolicy:
    return MetaPolicy(random_meta_probs(rng, hlm, deficit))


def random_meta_probs(rng, hlm, deficit: bool = False) -> np.ndarray:
    """A random stationary meta-policy as a dense (n_hlm_states, n_subsystems) array."""
    probs = np.zeros((hlm.n_states, hlm.n_subsystems))
    for s, acts in enumerate(hlm.actions):
        if not acts:
            continue
        row = rng.dirichlet(np.ones(len(acts)))
        if rng.random() < 0.3:
            row = np.eye(len(acts))[rng.integers(len(acts))]
        if deficit and rng.random() < 0.3:
            row = row * rng.random()
        probs[s, list(acts)] = row
    return probs


# ---------------------------------------------------------------- oracles


def enumerate_runs(mdp, pi, start, exit_set, horizon):
    """Every path of one subsystem run from `start`, as (probability, final state, outcome) triples.

    Outcome 'exit' (first entry into the exit set), 'lava' or 'timeout';
    lava fails even inside the exit set; an exit start succeeds at once.
    """
    lava = mdp.absorbing

    def walk(s, prob, steps):
        if lava[s]:
            yield prob, s, "lava"
        elif s in exit_set:
            yield prob, s, "exit"
        elif steps == horizon:
            yield prob, s, "timeout"
        else:
            for a in range(mdp.n_actions):
                for k in range(mdp.next_states.shape[2]):
                    p = prob * pi[s, a] * mdp.probs[s, a, k]
                    if p > 0:
                        yield from walk(int(mdp.next_states[s, a, k]), p, steps + 1)

    yield from walk(start, 1.0, 0)


def brute_exit_distribution(mdp, pi, start, exit_set, horizon) -> dict:
    out: dict = {}
    for p, s, what in enumerate_runs(mdp, pi, start, exit_set, horizon):
        if what == "exit":
            out[s] = out.get(s, 0.0) + p
    return out


def brute_success(mdp, pi, start, exit_set, horizon) -> float:
    return math.fsum(brute_exit_distribution(mdp, pi, start, exit_set, horizon).values())


def expectimax(mdp, start, exit_set, horizon, avoid=frozenset()) -> float:
    """The best reach probability of any history-dependent policy: max over actions at every history node.

    A history that enters `avoid` fails (the constrained objective !avoid U<=T exit)."""
    lava = mdp.absorbing

    def best(history):
        s = history[-1]
        if lava[s] or s in avoid:
            return 0.0
        if s in exit_set:
            return 1.0
        if len(history) - 1 == horizon:
            return 0.0
        return max(
            sum(
                mdp.probs[s, a, k] * best(history + (int(mdp.next_states[s, a, k]),))
                for k in range(mdp.next_states.shape[2])
                if mdp.probs[s, a, k] > 0
            )
            for a in range(mdp.n_actions)
        )

    return best((start,))


def staged_success(mdp, stages, start, exit_set, horizon) -> float:
    """Reach probability within `horizon` of the clocked policy that plays stages[k - 1][s] with k steps to go,
    by enumerating its outcome tree."""

    def value(s, left):
        if mdp.absorbing[s]:
            return 0.0
        if s in exit_set:
            return 1.0
        if left == 0:
            return 0.0
        a = int(stages[left - 1][s])
        return sum(
            mdp.probs[s, a, k] * value(int(mdp.next_states[s, a, k]), left - 1)
            for k in range(mdp.next_states.shape[2])
            if mdp.probs[s, a, k] > 0
        )

    return value(start, horizon)


def unrolled_composite(mdp, spec, hlm, meta, policies, depth):
    """(mass at the target, mass still running) after `depth` decisions, from path-enumerated runs.

    Semantics from Section 3.3, written out directly: at a decision state d the
    meta-policy picks c w.p. pi([d], c) (missing mass stops); c's run ends at an
    exit e (target: success; in no entry set: failure; else decide at e), or fails.
    """
    subs = {c.name: c for c in spec.subsystems}
    target = spec.task.target

    @cache
    def runs(name, d):
        c = subs[name]
        return tuple(brute_exit_distribution(mdp, policies[name], d, set(c.exit), c.horizon).items())

    @cache
    def value(d, m):
        if m == 0:
            return 0.0, 1.0
        h = hlm.class_of(d)
        done = alive = 0.0
        for k, w in enumerate(meta.probs[h]):
            if w <= 0:
                continue
            for e, p in runs(hlm.names[k], d):
                if e in target:
                    done += w * p
                elif any(e in c.entry for c in spec.subsystems):
                    x, y = value(e, m - 1)
                    done += w * p * x
                    alive += w * p * y
        return done, alive

    if spec.task.initial_state in target:
        return 1.0, 0.0
    return value(spec.task.initial_state, depth)


def solved_composite(mdp, spec, hlm, meta, policies) -> float:
    """The same semantics as `unrolled_composite`, solved exactly as a Markov chain over decision states.

    Nodes: the decision states reachable from the initial one, then goal and
    fail; the row of d holds w * P(run of c from d ends at e), from path
    enumeration, and the missing mass goes to fail. Reach probabilities by a
    graph precomputation and a dense solve (`conftest.reach_probabilities`).
    """
    target = spec.task.target
    if spec.task.initial_state in target:
        return 1.0
    subs = {c.name: c for c in spec.subsystems}
    entries = set().union(*(c.entry for c in spec.subsystems))
    nodes, rows, todo = [spec.task.initial_state], {}, [spec.task.initial_state]
    while todo:
        d = todo.pop()
        row: dict = {}
        for k, w in enumerate(meta.probs[hlm.class_of(d)]):
            if w <= 0:
                continue
            c = subs[hlm.names[k]]
            for e, p in brute_exit_distribution(mdp, policies[c.name], d, set(c.exit), c.horizon).items():
                key = "goal" if e in target else e if e in entries else "fail"
                row[key] = row.get(key, 0.0) + w * p
                if key == e and e not in nodes:
                    nodes.append(e)
                    todo.append(e)
        rows[d] = row
    n = len(nodes)
    pos = {s: i for i, s in enumerate(nodes)} | {"goal": n, "fail": n + 1}
    chain = np.zeros((n + 2, n + 2))
    chain[n, n] = chain[n + 1, n + 1] = 1.0
    for d, row in rows.items():
        for key, v in row.items():
            chain[pos[d], pos[key]] += v
        chain[pos[d], n + 1] += 1.0 - sum(row.values())
    return float(reach_probabilities(chain, n)[0])


def random_system(seed: int, deficit: bool = True):
    rng = np.random.default_rng(seed)
    mdp = random_mdp(rng)
    spec = random_spec(rng, mdp.n_states, lava_states=np.flatnonzero(mdp.absorbing))
    hlm = build_hlm(spec)
    policies = {c.name: random_policy(rng, mdp) for c in spec.subsystems}
    return rng, mdp, spec, hlm, policies, random_meta(rng, hlm, deficit=deficit)


# ---------------------------------------------------------------- subtask success


@settings(max_examples=150, deadline=None)
@given(SEEDS, st.integers(0, 4))
def test_subtask_success_equals_path_enumeration(seed, horizon):
    rng = np.random.default_rng(seed)
    mdp = random_mdp(rng)
    pi = random_policy(rng, mdp)
    states = np.arange(mdp.n_states)
    exit_set = {int(s) for s in rng.choice(states, size=int(rng.integers(1, mdp.n_states + 1)), replace=False)}
    res = subtask_success(mdp, pi, states.tolist(), exit_set, horizon)
    oracle = [brute_success(mdp, pi, int(s), exit_set, horizon) for s in states]
    np.testing.assert_allclose(res.values, oracle, rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.state_values, oracle, rtol=0, atol=1e-12)
    assert res.infimum == pytest.approx(min(oracle), abs=1e-12)
    assert res.mean == pytest.approx(np.mean(oracle), abs=1e-12)
    assert res.values[res.entry.index(res.argmin)] == res.infimum
    batch = subtask_success_batch(mdp, np.stack([pi, pi]), states.tolist(), exit_set, horizon)
    np.testing.assert_allclose(batch, np.stack([oracle, oracle]), rtol=0, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(SEEDS, st.integers(0, 4))
def test_optimal_success_equals_history_expectimax(seed, horizon):
    rng = np.random.default_rng(seed)
    mdp = random_mdp(rng, n_actions=int(rng.integers(1, 3)))
    states = list(range(mdp.n_states))
    exit_set = {int(s) for s in rng.choice(states, size=int(rng.integers(1, 3)), replace=False)}
    best = optimal_subtask_success(mdp, states, exit_set, horizon)
    oracle = [expectimax(mdp, s, exit_set, horizon) for s in states]
    np.testing.assert_allclose(best.values, oracle, rtol=0, atol=1e-12)
    for _ in range(5):  # no policy beats it
        sigma = subtask_success(mdp, random_policy(rng, mdp), states, exit_set, horizon)
        assert np.all(sigma.values <= best.values + 1e-12)
    # avoid=A: the best of the policies that never enter A (avoid wins over exit)
    avoid = {int(s) for s in rng.choice(states, size=int(rng.integers(1, 3)), replace=False)}
    fenced = optimal_subtask_success(mdp, states, exit_set, horizon, avoid=avoid)
    want = [expectimax(mdp, s, exit_set, horizon, frozenset(avoid)) for s in states]
    np.testing.assert_allclose(fenced.values, want, rtol=0, atol=1e-12)
    assert np.all(fenced.values <= best.values + 1e-12) and all(fenced.values[s] == 0.0 for s in avoid)
    np.testing.assert_array_equal(optimal_subtask_success(mdp, states, exit_set, horizon, avoid=()).values, best.values)
    if horizon == 0:
        with pytest.raises(ValueError, match="horizon"):
            optimal_q_values(mdp, exit_set, horizon)
        with pytest.raises(ValueError, match="horizon"):
            greedy_stage_actions(mdp, exit_set, horizon)
        return
    # the greedy action with k steps to go, every k: run by the clock, it attains sigma* (an optimal policy)
    stages = greedy_stage_actions(mdp, exit_set, horizon)
    assert stages.shape == (horizon, mdp.n_states)
    clocked = [staged_success(mdp, stages, s, exit_set, horizon) for s in states]
    np.testing.assert_allclose(clocked, oracle, rtol=0, atol=1e-12)
    # Q_T(s, a): one step, then the best any policy does with T - 1 steps left
    q = optimal_q_values(mdp, exit_set, horizon)
    want = np.array(
        [
            [
                sum(
                    mdp.probs[s, a, k] * expectimax(mdp, int(mdp.next_states[s, a, k]), exit_set, horizon - 1)
                    for k in range(mdp.next_states.shape[2])
                    if mdp.probs[s, a, k] > 0
                )
                for a in range(mdp.n_actions)
            ]
            for s in states
        ]
    )
    np.testing.assert_allclose(q, want, rtol=0, atol=1e-12)
    free = [s for s in states if s not in exit_set and not mdp.absorbing[s]]
    np.testing.assert_allclose(q[free].max(axis=1), best.values[free], rtol=0, atol=1e-12)
    # the greedy table: deterministic, and every chosen action is optimal with T steps to go
    table = greedy_optimal_table(mdp, exit_set, horizon)
    assert set(np.unique(table)) <= {0.0, 1.0} and np.all(table.sum(axis=1) == 1.0)
    chosen = table.argmax(axis=1)
    assert np.all(q[np.arange(len(q)), chosen] >= q.max(axis=1) - 1e-12)


def test_subtask_conventions():
    """Entry in the exit set succeeds at step 0; lava fails even in the exit set; horizon 0 allows no step."""
    # 0 -> 1 -> 2 deterministically; 3 is lava reached from 1 with the second action.
    nxt = np.array([[[1], [1]], [[2], [3]], [[2], [2]], [[3], [3]]])
    probs = np.ones((4, 2, 1))
    mdp = TabularMDP((0, 1, 2, 3), ("a", "b"), nxt, probs, np.array([False, False, False, True]))
    go = np.array([[1.0, 0.0]] * 4)
    half = np.array([[1.0, 0.0], [0.5, 0.5], [1.0, 0.0], [1.0, 0.0]])
    assert subtask_success(mdp, go, [0, 1, 2], {2}, 2).as_dict() == {0: 1.0, 1: 1.0, 2: 1.0}
    assert subtask_success(mdp, go, [0], {2}, 1).infimum == 0.0
    assert subtask_success(mdp, go, [0, 2], {2}, 0).as_dict() == {0: 0.0, 2: 1.0}
    r = subtask_success(mdp, half, [0, 1, 3], {2, 3}, 5)
    assert r.as_dict() == {0: 0.5, 1: 0.5, 3: 0.0}
    assert r.argmin == 3 and r.infimum == 0.0
    assert optimal_subtask_success(mdp, [0, 1], {2}, 2).as_dict() == {0: 1.0, 1: 1.0}


def test_policy_forms_and_validation():
    rng = np.random.default_rng(3)
    mdp = random_mdp(rng, 5, 3, 2)
    table = random_policy(rng, mdp)
    want = subtask_success(mdp, table, [0, 1], {4}, 3).values
    by_index = subtask_success(mdp, lambda idx: table[idx], [0, 1], {4}, 3).values
    obs = np.eye(5)  # one-hot observations
    by_obs = subtask_success(mdp, lambda x: table[np.argmax(x, axis=1)], [0, 1], {4}, 3, observations=obs).values
    np.testing.assert_array_equal(by_index, want)
    np.testing.assert_array_equal(by_obs, want)
    np.testing.assert_array_equal(policy_table(mdp, table), table)
    with pytest.raises(ValueError, match="shape"):
        subtask_success(mdp, table[:4], [0], {4}, 3)
    with pytest.raises(ValueError, match="sums to"):
        subtask_success(mdp, table * 1.1, [0], {4}, 3)
    with pytest.raises(ValueError, match="non-negative"):
        subtask_success(mdp, table - 1.0, [0], {4}, 3)
    with pytest.raises(KeyError):
        subtask_success(mdp, table, [9], {4}, 3)
    with pytest.raises(ValueError, match="empty"):
        subtask_success(mdp, table, [0], set(), 3)
    with pytest.raises(ValueError, match="horizon"):
        subtask_success(mdp, table, [0], {4}, -1)


def test_subsystem_helpers_and_caps():
    rng = np.random.default_rng(4)
    mdp = random_mdp(rng, 6, 2, 2)
    spec = random_spec(rng, 6)
    pi = random_policy(rng, mdp)
    for c in spec.subsystems:
        a = subsystem_success(mdp, c, pi)
        b = subtask_success(mdp, pi, c.entry, c.exit, c.horizon)
        np.testing.assert_array_equal(a.values, b.values)
    caps = optimal_upper_bounds(mdp, spec)
    assert set(caps) == set(spec.names)
    for c in spec.subsystems:
        assert subsystem_success(mdp, c, pi).infimum <= caps[c.name] + 1e-12
        assert caps[c.name] == pytest.approx(
            min(expectimax(mdp, s, set(c.exit), c.horizon) for s in c.entry), abs=1e-12
        )
    capped = spec.with_estimates(upper_bounds=caps)  # usable as hard caps
    assert [c.upper for c in capped.subsystems] == [caps[c.name] for c in spec.subsystems]


def test_softmax_and_goal_directed_policies():
    logits = np.array([[[0.0, 1.0], [2.0, 2.0]]])
    pi = softmax_policies(logits, 0.5)
    np.testing.assert_allclose(pi.sum(-1), 1.0)
    assert pi[0, 0, 1] == pytest.approx(1 / (1 + math.exp(-2)))
    rng = np.random.default_rng(5)
    mdp = random_mdp(rng, 6, 3, 2)
    q = reach_q_values(mdp, {5})
    greedy = softmax_policies(q, 1e-4)
    states = [s for s in range(6) if not mdp.absorbing[s]]
    assert np.all(
        subtask_success(mdp, greedy, states, {5}, 12).values
        >= subtask_success(mdp, np.full((6, 3), 1 / 3), states, {5}, 12).values - 1e-9
    )


# ---------------------------------------------------------------- composition


def cycle_system(p, q, r, alpha):
    """States A=0, B=1, G=2 (target), L=3 (lava); cAB: A->B w.p. p, cBA: B->A w.p. q, cAG: A->G w.p. r.

    With pi(A) = alpha cAG + (1-alpha) cAB and pi(B) = cBA, the composite
    success is x_A = alpha r / (1 - (1 - alpha) p q), the HLM cycle c6/c7 in miniature.
    """
    nxt = np.array([[[1, 3], [2, 3]], [[0, 3], [1, 1]], [[2, 2], [2, 2]], [[3, 3], [3, 3]]])
    probs = np.array([[[p, 1 - p], [r, 1 - r]], [[q, 1 - q], [1, 0]], [[1, 0], [1, 0]], [[1, 0], [1, 0]]])
    mdp = TabularMDP((0, 1, 2, 3), ("go", "goal"), nxt, probs, np.array([False, False, False, True]))
    spec = validate(
        Spec(
            Task(0, frozenset({2})),
            (
                Subsystem("cAB", frozenset({0}), frozenset({1}), 1),
                Subsystem("cBA", frozenset({1}), frozenset({0}), 1),
                Subsystem("cAG", frozenset({0}), frozenset({2}), 1),
            ),
        )
    )
    hlm = build_hlm(spec)
    choice = np.zeros((hlm.n_states, 3))
    a, b = hlm.class_of(0), hlm.class_of(1)
    choice[a, [0, 2]] = [1 - alpha, alpha]
    choice[b, 1] = 1.0
    go = np.array([[1.0, 0.0]] * 4)
    policies = {"cAB": go, "cBA": go, "cAG": np.array([[0.0, 1.0]] * 4)}
    return mdp, spec, hlm, MetaPolicy(choice), policies


@pytest.mark.parametrize(
    "p,q,r,alpha",
    [(0.9, 0.8, 0.7, 0.3), (1.0, 1.0, 0.5, 0.01), (0.5, 0.2, 1.0, 1.0), (1.0, 1.0, 1.0, 0.0), (0.3, 0.9, 0.0, 0.5)],
)
def test_cycle_closed_form(p, q, r, alpha):
    mdp, spec, hlm, meta, policies = cycle_system(p, q, r, alpha)
    want = alpha * r / (1 - (1 - alpha) * p * q) if alpha > 0 else 0.0
    res = verify_composite(mdp, spec, meta, policies)
    assert res.value == pytest.approx(want, abs=1e-14)
    assert res.decisions == (0, 1)
    assert res.decision_values[1] == pytest.approx(q * want, abs=1e-14)
    assert set(res.subtasks) == ({"cAB"} if alpha < 1 else set()) | ({"cAG"} if alpha > 0 else set()) | {"cBA"}
    assert res.subtasks["cBA"].infimum == pytest.approx(q)
    dtmc = induced_dtmc(mdp, hlm, meta, policies)
    assert dtmc.reach_probability()[dtmc.initial] == pytest.approx(want, abs=1e-14)
    # here every entry set is one state, so the HLM with p_c = sigma_c is exact (Theorem 1 with equality)
    assert evaluate(hlm, [p, q, r], meta)[hlm.initial] == pytest.approx(want, abs=1e-14)


@settings(max_examples=120, deadline=None)
@given(SEEDS)
def test_composite_sandwiched_by_unrolled_paths(seed):
    rng, mdp, spec, hlm, policies, meta = random_system(seed)
    exact = composite_success(mdp, spec, meta, policies)
    done, alive = unrolled_composite(mdp, spec, hlm, meta, policies, depth=40)
    assert done - 1e-12 <= exact <= done + alive + 1e-12
    if alive < 1e-12:
        assert exact == pytest.approx(done, abs=1e-12)
    # the exact value, not just a bracket: the decision-state chain solved independently
    assert exact == pytest.approx(solved_composite(mdp, spec, hlm, meta, policies), abs=1e-12)


@settings(max_examples=80, deadline=None)
@given(SEEDS)
def test_induced_dtmc_agrees_with_composite(seed):
    rng, mdp, spec, hlm, policies, meta = random_system(seed)
    dtmc = induced_dtmc(mdp, spec, meta, policies)
    rows = np.asarray(dtmc.matrix.sum(axis=1)).ravel()
    np.testing.assert_allclose(rows, 1.0, atol=1e-12)
    assert np.all(dtmc.matrix.data > 0)
    assert np.all(dtmc.steps_left[dtmc.subsystem >= 0] >= 1)
    exact = composite_success(mdp, spec, meta, policies)
    assert dtmc.reach_probability()[dtmc.initial] == pytest.approx(exact, abs=1e-12)


def test_composite_batch_matches_single_systems():
    rng = np.random.default_rng(11)
    mdp = random_mdp(rng, 6, 2, 2)
    spec = random_spec(rng, 6)
    hlm = build_hlm(spec)
    batch = {c.name: np.stack([random_policy(rng, mdp) for _ in range(4)]) for c in spec.subsystems}
    metas = np.stack([random_meta_probs(rng, hlm) for _ in range(4)])
    system = compose(mdp, spec, batch)
    got = system.success(metas)
    for b in range(4):
        single = {n: pi[b] for n, pi in batch.items()}
        assert got[b] == pytest.approx(composite_success(mdp, spec, MetaPolicy(metas[b]), single), abs=1e-13)
        for c in spec.subsystems:
            np.testing.assert_allclose(
                system.sigma(c.name)[b], subsystem_success(mdp, c, single[c.name]).values, atol=1e-13
            )
    shared = system.success(MetaPolicy(metas[0]))
    assert shared[0] == pytest.approx(got[0])
    infima = system.infima()
    assert infima.shape == (4, hlm.n_subsystems)
    for b in range(4):
        for k, c in enumerate(spec.subsystems):
            want = min(brute_success(mdp, batch[c.name][b], s, set(c.exit), c.horizon) for s in c.entry)
            assert infima[b, k] == pytest.approx(want, abs=1e-12)


def test_composite_validation():
    mdp, spec, hlm, meta, policies = cycle_system(0.9, 0.8, 0.7, 0.3)
    with pytest.raises(KeyError, match="cBA"):
        composite_success(mdp, spec, meta, {"cAB": policies["cAB"], "cAG": policies["cAG"]})
    bad = meta.probs.copy()
    bad[hlm.class_of(1), 0] = 0.5  # cAB is not available at B
    with pytest.raises(ValueError, match="not available"):
        composite_success(mdp, spec, MetaPolicy(bad), policies)
    over = meta.probs.copy()
    over[hlm.class_of(0)] = [0.8, 0.0, 0.8]
    with pytest.raises(ValueError, match="sums to"):
        composite_success(mdp, spec, MetaPolicy(over), policies)
    # a meta-policy that chooses nothing at B stops there: only the direct route counts
    stop = meta.probs.copy()
    stop[hlm.class_of(1)] = 0.0
    assert composite_success(mdp, spec, MetaPolicy(stop), policies) == pytest.approx(0.3 * 0.7)
    # policies may also be listed in spec order
    listed = [policies[n] for n in spec.names]
    assert composite_success(mdp, spec, meta, listed) == composite_success(mdp, hlm, meta, policies)


def test_exit_set_on_lava_never_succeeds():
    """A subsystem whose whole exit set is lava fails (lava wins), and so does every route through it."""
    mdp, _, _, _, policies = cycle_system(0.9, 0.8, 0.7, 0.3)
    spec = validate(
        Spec(
            Task(0, frozenset({2})),
            (
                Subsystem("cAL", frozenset({0}), frozenset({3}), 2),
                Subsystem("cAG", frozenset({0}), frozenset({2}), 1),
            ),
        )
    )
    hlm = build_hlm(spec)
    pols = {"cAL": policies["cAB"], "cAG": policies["cAG"]}
    system = compose(mdp, spec, pols)
    assert system.infima()[0, 0] == 0.0
    meta = np.zeros((hlm.n_states, 2))
    meta[hlm.initial] = [0.5, 0.5]
    assert system.success(meta)[0] == pytest.approx(0.5 * 0.7)
    dtmc = induced_dtmc(mdp, spec, MetaPolicy(meta), pols)
    assert dtmc.reach_probability()[dtmc.initial] == pytest.approx(0.5 * 0.7)


def test_initial_state_in_target():
    mdp, _, _, _, policies = cycle_system(0.9, 0.8, 0.7, 0.3)
    spec = validate(Spec(Task(2, frozenset({2})), (Subsystem("cAG", frozenset({0, 2}), frozenset({2}), 1),)))
    hlm = build_hlm(spec)
    only = {"cAG": policies["cAG"]}
    assert composite_success(mdp, spec, MetaPolicy(np.zeros((hlm.n_states, 1))), only) == 1.0
    dtmc = induced_dtmc(mdp, spec, MetaPolicy(np.zeros((hlm.n_states, 1))), only)
    assert dtmc.initial == dtmc.goal


# ---------------------------------------------------------------- Theorem 1 on random small systems


@settings(max_examples=300, deadline=None)
@given(SEEDS)
def test_theorem1_random_small_systems(seed):
    """composite >= HLM value with p_c = inf_s sigma_c(s), for the HLM-optimal and a random meta-policy.

    The two sides share no DP: p_c comes from path enumeration, the composite
    from vcrl's exit distributions and decision-state solve.
    """
    rng, mdp, spec, hlm, policies, _ = random_system(seed, deficit=False)
    system = compose(mdp, spec, policies)
    p = np.array(
        [min(brute_success(mdp, policies[c.name], s, set(c.exit), c.horizon) for s in c.entry) for c in spec.subsystems]
    )
    p = np.minimum(p, 1.0)  # a sum of path probabilities can round to 1 + 1e-16
    np.testing.assert_allclose(system.infima()[0], p, rtol=0, atol=1e-12)
    plan = max_reach(hlm, p)
    assert system.success(plan.policy)[0] >= plan.value - 1e-12
    meta = random_meta(rng, hlm)
    assert system.success(meta)[0] >= evaluate(hlm, p, meta)[hlm.initial] - 1e-12


# ---------------------------------------------------------------- Storm on small systems


@settings(max_examples=40, deadline=None)
@given(SEEDS)
def test_storm_agrees_on_small_systems(seed):
    import stormpy  # noqa: F401  (a required test dependency: fail, never skip, without it)

    from vcrl.verify.storm import storm_reach_probability

    rng, mdp, spec, hlm, policies, meta = random_system(seed)
    dtmc = induced_dtmc(mdp, spec, meta, policies)
    assert storm_reach_probability(dtmc) == pytest.approx(composite_success(mdp, spec, meta, policies), abs=1e-9)


def test_storm_agrees_on_cycle():
    import stormpy  # noqa: F401  (a required test dependency: fail, never skip, without it)

    from vcrl.verify.storm import storm_reach_probability

    mdp, spec, hlm, meta, policies = cycle_system(0.95, 0.99, 0.6, 0.05)
    dtmc = induced_dtmc(mdp, spec, meta, policies)
    want = 0.05 * 0.6 / (1 - 0.95 * 0.95 * 0.99)
    assert storm_reach_probability(dtmc) == pytest.approx(want, abs=1e-10)
