"""Exact verification on the built-in labyrinth: optimal caps, Storm, an independent DP, and MiniGrid rollouts.

(Verification times are measured by benchmarks/bench_verify.py, not asserted here.)
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import reach_within, storm_bounded_pmax

from vcrl.hlm import MetaPolicy, build_hlm, max_reach
from vcrl.verify import (
    compose,
    composite_success,
    greedy_optimal_table,
    induced_dtmc,
    optimal_q_values,
    optimal_subsystem_success,
    optimal_subtask_success,
    optimal_upper_bounds,
    simulate_composite,
    simulate_subtask,
    subsystem_success,
    verify_composite,
)
from vcrl.verify.policies import reach_q_values, softmax_policies


@pytest.fixture(scope="module")
def labyrinth():
    from vcrl.envs.layout import load_layout
    from vcrl.envs.tabular import tabular_model

    layout = load_layout("labyrinth")
    return layout, tabular_model(layout), layout.spec()


def goal_policies(mdp, spec, beta):
    """softmax(beta * log Q_c / -log 0.9): beta 0.5 gives subsystems of 0.8 to 0.99, the composite about 0.8."""
    policies = {}
    for c in spec.subsystems:
        g = np.log(np.maximum(reach_q_values(mdp, c.exit, 0.9), 1e-300)) / -np.log(0.9)
        policies[c.name] = softmax_policies(beta * np.maximum(g, -1e3))
    return policies


def random_meta(rng, hlm) -> MetaPolicy:
    probs = np.zeros((hlm.n_states, hlm.n_subsystems))
    for s, acts in enumerate(hlm.actions):
        if acts:
            probs[s, list(acts)] = rng.dirichlet(np.ones(len(acts)))
    return MetaPolicy(probs)


def test_optimal_success_matches_storm(labyrinth):
    """sigma*_c at every state equals Storm's Pmax=? [F<=T_c "exit_c"] on the PRISM export of the tabular model."""
    _, mdp, spec = labyrinth
    storm = storm_bounded_pmax(mdp, {c.name: (c.exit, c.horizon) for c in spec.subsystems})
    caps = optimal_upper_bounds(mdp, spec)
    for c in spec.subsystems:
        np.testing.assert_allclose(
            optimal_subsystem_success(mdp, c).state_values, storm[c.name], rtol=0, atol=1e-9, err_msg=c.name
        )
        assert caps[c.name] == pytest.approx(min(storm[c.name][mdp.index[s]] for s in c.entry), abs=1e-9), c.name
    # cross-check of the numbers quoted elsewhere (Storm on this model, slip 0.1, paper convention, T = 100):
    # c0 0.99732, c4 0.98769, c5 0.99395, every other subsystem 1 to 1e-6
    quoted = {"c0": 0.9973, "c4": 0.9877, "c5": 0.9939}
    for c in spec.subsystems:
        assert caps[c.name] == pytest.approx(quoted.get(c.name, 1.0), abs=5e-5), c.name
    # the optimum dominates every policy, here near-greedy ones for the (different) discounted objective
    pols = goal_policies(mdp, spec, beta=30.0)
    for c in spec.subsystems:
        sigma = subsystem_success(mdp, c, pols[c.name])
        best = optimal_subsystem_success(mdp, c)
        assert np.all(sigma.state_values <= best.state_values + 1e-12)
        assert 0.9 < sigma.infimum <= best.infimum


def test_greedy_optimal_table(labyrinth):
    """The `optimal` trainer's table: greedy in Q_T, ties (within 1e-12) broken by discounted reachability.

    A stationary policy cannot always match sigma*, which may depend on the
    steps left; it never beats it, and a tie-broken table does not dither.
    """
    _, mdp, spec = labyrinth
    storm = storm_bounded_pmax(mdp, {c.name: (c.exit, c.horizon - 1) for c in spec.subsystems})
    for c in spec.subsystems:
        q = optimal_q_values(mdp, c.exit, c.horizon)
        # Q_T(s, a) = sum_k P(s, a, k) sigma*_{T-1}(next), with sigma*_{T-1} from Storm
        np.testing.assert_allclose(q, (mdp.probs * storm[c.name][mdp.next_states]).sum(axis=2), rtol=0, atol=1e-9)
        table = greedy_optimal_table(mdp, c.exit, c.horizon)
        assert np.array_equal(table, np.eye(3)[table.argmax(axis=1)])
        chosen = table.argmax(axis=1)
        tied = q >= q.max(axis=1, keepdims=True) - 1e-12
        assert np.all(tied[np.arange(mdp.n_states), chosen])
        fast = reach_q_values(mdp, c.exit, discount=0.99, iterations=4 * c.horizon)
        assert np.all(fast[np.arange(mdp.n_states), chosen] == np.where(tied, fast, -np.inf).max(axis=1))
        sigma = subsystem_success(mdp, c, table).infimum
        best = optimal_subsystem_success(mdp, c).infimum
        assert sigma <= best + 1e-12
        assert sigma >= best - 0.02, c.name  # c4: 0.9755 against 0.9877, the others equal to 1e-4


def test_sigma_star_without_other_doors_matches_storm(labyrinth):
    """Pmax [ !other doors U<=T_c exit ] per subsystem equals Storm's; only c4's sigma* needs other rooms.

    The numbers quoted in bench_c4.py and the README: c4's sigma* is 0.9877, but
    a policy that passes no door besides c4's own reaches at most 0.9411 (the
    rest of sigma* is a tour through four other rooms that enters the exit door
    from the south), below the 0.965 that issue 14 asks of a learner.
    """
    layout, mdp, spec = labyrinth
    avoid = {c.name: layout.foreign_door_states(c.name) for c in spec.subsystems}
    storm = storm_bounded_pmax(mdp, {c.name: (c.exit, c.horizon, avoid[c.name]) for c in spec.subsystems})
    confined, free = {}, {}
    for c in spec.subsystems:
        res = optimal_subtask_success(mdp, c.entry, c.exit, c.horizon, avoid=avoid[c.name])
        np.testing.assert_allclose(res.state_values, storm[c.name], rtol=0, atol=1e-9, err_msg=c.name)
        confined[c.name], free[c.name] = res.infimum, optimal_subsystem_success(mdp, c).infimum
        assert confined[c.name] <= free[c.name] + 1e-12
    assert confined["c4"] == pytest.approx(0.9411, abs=5e-5)
    assert free["c4"] - confined["c4"] > 0.04
    assert all(free[n] - confined[n] < 1e-4 for n in free if n != "c4")
    # the avoided states are exactly the other door cells, in every direction
    assert {(x, y) for x, y, _ in avoid["c4"]} == set(layout.doors) - {(3, 5), (5, 10)}


def test_subsystem_success_matches_independent_dp(labyrinth):
    """sigma_c at every state, cold and warm successor cache alike, equals a sparse DP on the raw (S, A, K) tables.

    (Its speed, the median time of this call with a warm cache, is reported by benchmarks/bench_verify.py.)
    """
    from vcrl.envs.tabular import tabular_model

    layout, mdp, spec = labyrinth
    pi = np.random.default_rng(0).dirichlet(np.ones(3), size=mdp.n_states)
    cold = tabular_model(layout)  # a fresh MDP: nothing cached for it yet
    for c in spec.subsystems:
        first = subsystem_success(cold, c, pi)
        again = subsystem_success(cold, c, pi)
        np.testing.assert_array_equal(again.state_values, first.state_values)
        np.testing.assert_array_equal(subsystem_success(mdp, c, pi).state_values, first.state_values)
        np.testing.assert_allclose(
            first.state_values, reach_within(mdp, pi, c.exit, c.horizon)[0], rtol=0, atol=1e-12, err_msg=c.name
        )


def test_composite_details(labyrinth):
    _, mdp, spec = labyrinth
    hlm = build_hlm(spec)
    pols = goal_policies(mdp, spec, beta=0.5)
    p = compose(mdp, spec, pols).infima()[0]
    plan = max_reach(hlm, p)
    res = verify_composite(mdp, spec, plan.policy, pols)
    assert res.decisions[0] == spec.task.initial_state
    # along the plan's simple path the composite is the product of the subtask successes
    assert res.value == pytest.approx(np.prod([res.subtasks[n].infimum for n in plan.path]), rel=1e-12)
    assert res.value == pytest.approx(plan.value, rel=1e-12)


@pytest.mark.parametrize("meta_kind", ["plan", "random"])
def test_storm_agrees_on_labyrinth(labyrinth, meta_kind):
    import stormpy  # noqa: F401  (a required test dependency: fail, never skip, without it)

    from vcrl.verify.storm import storm_reach_probability

    _, mdp, spec = labyrinth
    hlm = build_hlm(spec)
    pols = goal_policies(mdp, spec, beta=0.5)
    if meta_kind == "plan":
        meta = max_reach(hlm, compose(mdp, spec, pols).infima()[0]).policy
    else:  # every subsystem used, the c6/c7 cycle included
        meta = random_meta(np.random.default_rng(1), hlm)
    exact = composite_success(mdp, spec, meta, pols)
    dtmc = induced_dtmc(mdp, spec, meta, pols)
    assert dtmc.reach_probability()[dtmc.initial] == pytest.approx(exact, abs=1e-12)
    assert storm_reach_probability(dtmc) == pytest.approx(exact, abs=1e-9)
    assert 0.3 < exact < 0.95


# ---------------------------------------------------------------- Monte Carlo on the tabular model


def reference_subtask_rollouts(mdp, table, starts, exit_states, horizon, per, rng):
    """The rollout loop of the ICRL backend before `simulate_subtask` existed, kept verbatim as the reference.

    Runs are reproducible only if `simulate_subtask` draws the same uniforms in
    the same order: per start state, per step, the active runs' actions, then
    their outcomes, each by inverse CDF.
    """
    exit_mask = np.zeros(mdp.n_states, bool)
    exit_mask[mdp.indices(exit_states)] = True
    exit_mask &= ~mdp.absorbing
    succ = np.zeros(len(starts), np.int64)
    steps = 0
    for i, row in enumerate(starts):
        s = np.full(per, mdp.index[tuple(int(v) for v in row)])
        alive = ~exit_mask[s] & ~mdp.absorbing[s]
        won = exit_mask[s].copy()
        for _ in range(horizon):
            idx = np.flatnonzero(alive)
            if len(idx) == 0:
                break
            a = (rng.random(len(idx))[:, None] >= np.cumsum(table[s[idx]], axis=1)).sum(1).clip(0, mdp.n_actions - 1)
            o = (
                (rng.random(len(idx))[:, None] >= np.cumsum(mdp.probs[s[idx], a], axis=1))
                .sum(1)
                .clip(0, mdp.probs.shape[2] - 1)
            )
            s[idx] = mdp.next_states[s[idx], a, o]
            steps += len(idx)
            hit = exit_mask[s[idx]]
            won[idx[hit]] = True
            alive[idx[hit | mdp.absorbing[s[idx]]]] = False
        succ[i] = int(won.sum())
    return succ, steps


def start_rows(mdp, c):
    """c's entry states, the other headings of its entry cell, one exit state and one lava state, as int rows."""
    x, y, _ = min(c.entry)
    lava = mdp.states[int(np.flatnonzero(mdp.absorbing)[0])]
    states = [(x, y, d) for d in range(4)] + [min(c.exit), lava]
    return np.array(states, dtype=np.int32)


@pytest.mark.parametrize("seed", [0, 1, 2024])
def test_simulate_subtask_reproduces_the_reference_stream(labyrinth, seed):
    _, mdp, spec = labyrinth
    tables = np.random.default_rng(seed).dirichlet(np.ones(3), size=(2, mdp.n_states))
    tables = [tables[0], tables[1].astype(np.float32), goal_policies(mdp, spec, beta=2.0)["c4"]]
    for name, table in zip(("c0", "c4", "c9"), tables, strict=True):
        c = spec.subsystem(name)
        starts = start_rows(mdp, c)
        want = reference_subtask_rollouts(mdp, table, starts, c.exit, c.horizon, 64, np.random.default_rng(seed))
        got = simulate_subtask(mdp, table, starts, c.exit, c.horizon, 64, np.random.default_rng(seed))
        assert got[0].dtype == np.int64
        np.testing.assert_array_equal(got[0], want[0])
        assert got[1] == want[1]
        # tuple states give the same runs as their int rows
        again = simulate_subtask(
            mdp, table, [tuple(map(int, r)) for r in starts], c.exit, c.horizon, 64, np.random.default_rng(seed)
        )
        np.testing.assert_array_equal(again[0], got[0])


def test_simulate_subtask_agrees_with_sigma(labyrinth):
    """Per start state, the success frequency of 3000 runs lies within 4.5 standard errors of sigma_c(s)."""
    _, mdp, spec = labyrinth
    c = spec.subsystem("c4")
    pi = goal_policies(mdp, spec, beta=0.4)["c4"]
    starts = start_rows(mdp, c)
    n = 3000
    succ, steps = simulate_subtask(mdp, pi, starts, c.exit, c.horizon, n, np.random.default_rng(5))
    sigma = subsystem_success(mdp, c, pi).state_values[[mdp.index[tuple(map(int, r))] for r in starts]]
    assert sigma[-2] == 1.0 and sigma[-1] == 0.0 and 0.2 < sigma[0] < 0.98
    assert succ[-2] == n and succ[-1] == 0  # an exit start succeeds at once, a lava start fails at once
    se = np.sqrt(sigma * (1 - sigma) / n)
    assert np.all(np.abs(succ / n - sigma) <= 4.5 * se + 1e-12), (succ / n, sigma)
    assert 0 < steps <= (len(starts) - 2) * n * c.horizon


@pytest.mark.parametrize("meta_kind", ["plan", "random"])
def test_simulate_composite_agrees_with_exact(labyrinth, meta_kind):
    _, mdp, spec = labyrinth
    hlm = build_hlm(spec)
    pols = goal_policies(mdp, spec, beta=0.5)
    if meta_kind == "plan":
        meta = max_reach(hlm, compose(mdp, spec, pols).infima()[0]).policy
    else:  # every subsystem used, the c6/c7 cycle included
        meta = random_meta(np.random.default_rng(2), hlm)
    exact = composite_success(mdp, spec, meta, pols)
    n = 4000
    wins, steps = simulate_composite(mdp, hlm, meta, pols, n, np.random.default_rng(9))
    se = np.sqrt(exact * (1 - exact) / n)
    assert 0.3 < exact < 0.95
    assert abs(wins / n - exact) <= 4 * se, f"MC {wins / n:.4f} vs exact {exact:.4f} (se {se:.4f})"
    assert steps > 0


# ---------------------------------------------------------------- Monte Carlo on MiniGrid


def sample(cdf_row, u):
    """Index drawn from a cumulative row by a uniform u (robust to a last entry just below 1)."""
    return min(int(np.searchsorted(cdf_row, u * cdf_row[-1], side="right")), len(cdf_row) - 1)


def minigrid_rollouts(layout, spec, meta: MetaPolicy, policies, n, seed):
    """Run the composed system n times on the real MiniGrid environment; returns the successes (0/1).

    One LabyrinthEnv per subsystem (subsystem mode: its exit set and horizon,
    lava ends the episode); a decision samples the meta-policy's row of the
    current class, then the chosen subsystem's env is reset to the current state.
    """
    from vcrl.envs.minigrid_env import LabyrinthEnv

    hlm = build_hlm(spec)
    rng = np.random.default_rng(seed)
    envs = {c.name: LabyrinthEnv(layout, subsystem=c.name, observation="index") for c in spec.subsystems}
    for k, env in enumerate(envs.values()):
        env.reset(seed=seed + k)
    cdf = {name: np.cumsum(pi, axis=1) for name, pi in policies.items()}
    target = spec.task.target
    rows: dict = {}
    out = np.zeros(n)
    for i in range(n):
        state = spec.task.initial_state
        while True:
            if state not in rows:
                h = hlm.class_of(state)
                rows[state] = None if h in (hlm.goal, hlm.fail) else meta.rows[h]
            row = rows[state]
            if row is None:  # goal or failure class
                out[i] = state in target
                break
            ks, ws = list(row), np.array(list(row.values()))
            u = rng.random()
            if u >= ws.sum():
                break  # the meta-policy chose nothing: stop
            c = spec.subsystems[ks[int(np.searchsorted(np.cumsum(ws), u, side="right"))]]
            if state not in c.exit:  # (an entry inside its own exit set is done at step 0)
                env = envs[c.name]
                obs, _ = env.reset(options={"state": state})
                while True:
                    obs, reward, terminated, truncated, info = env.step(sample(cdf[c.name][obs], rng.random()))
                    if terminated or truncated:
                        break
                if reward != 1.0:
                    break  # lava or out of time
                state = info["state"]
            if c.exit == target:
                out[i] = 1.0
                break
    return out


@pytest.mark.parametrize("meta_kind,n", [("plan", 500), ("random", 300)])
def test_minigrid_rollouts_agree_with_exact(labyrinth, meta_kind, n):
    pytest.importorskip("minigrid")
    layout, mdp, spec = labyrinth
    hlm = build_hlm(spec)
    pols = goal_policies(mdp, spec, beta=0.5)
    if meta_kind == "plan":
        meta = max_reach(hlm, compose(mdp, spec, pols).infima()[0]).policy
    else:
        meta = random_meta(np.random.default_rng(3), hlm)
    exact = composite_success(mdp, spec, meta, pols)
    wins = minigrid_rollouts(layout, spec, meta, pols, n, seed=11)
    se = np.sqrt(exact * (1 - exact) / n)
    assert abs(wins.mean() - exact) <= 4 * se, f"MC {wins.mean():.4f} vs exact {exact:.4f} (se {se:.4f})"


def test_minigrid_subsystem_rollouts_agree_with_sigma(labyrinth):
    """sigma_c4 at its entry state by rollouts of the subsystem-mode MiniGrid env."""
    pytest.importorskip("minigrid")
    from vcrl.envs.minigrid_env import LabyrinthEnv

    layout, mdp, spec = labyrinth
    c = spec.subsystem("c4")
    pi = goal_policies(mdp, spec, beta=0.4)["c4"]
    sigma = subsystem_success(mdp, c, pi).infimum
    env = LabyrinthEnv(layout, subsystem="c4", observation="index")
    env.reset(seed=5)
    rng = np.random.default_rng(5)
    cdf = np.cumsum(pi, axis=1)
    n, wins = 800, 0
    for _ in range(n):
        obs, _ = env.reset(options={"state": next(iter(c.entry))})
        while True:
            obs, reward, terminated, truncated, _ = env.step(sample(cdf[obs], rng.random()))
            if terminated or truncated:
                wins += reward == 1.0
                break
    se = np.sqrt(sigma * (1 - sigma) / n)
    assert 0.2 < sigma < 0.98
    assert abs(wins / n - sigma) <= 4 * se, f"MC {wins / n:.4f} vs exact {sigma:.4f} (se {se:.4f})"
