"""Exact verification on the built-in labyrinth: optimal caps, speed, Storm, and MiniGrid rollouts."""

from __future__ import annotations

import time

import numpy as np
import pytest

from vcrl.hlm import MetaPolicy, build_hlm, max_reach
from vcrl.verify import (
    compose,
    composite_success,
    induced_dtmc,
    optimal_subsystem_success,
    optimal_upper_bounds,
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


def test_optimal_success_matches_independent_value_iteration(labyrinth):
    """Independent value iteration (slip 0.1, paper convention, T = 100) measured these caps."""
    _, mdp, spec = labyrinth
    measured = {"c0": 0.9973, "c4": 0.9877, "c5": 0.9939}
    caps = optimal_upper_bounds(mdp, spec)
    for c in spec.subsystems:
        assert caps[c.name] == pytest.approx(measured.get(c.name, 1.0), abs=5e-5), c.name
    # the optimum dominates every policy, here near-greedy ones for the (different) discounted objective
    pols = goal_policies(mdp, spec, beta=30.0)
    for c in spec.subsystems:
        sigma = subsystem_success(mdp, c, pols[c.name])
        best = optimal_subsystem_success(mdp, c)
        assert np.all(sigma.state_values <= best.state_values + 1e-12)
        assert 0.9 < sigma.infimum <= best.infimum


def test_one_subsystem_under_50_ms(labyrinth):
    _, mdp, spec = labyrinth
    pi = np.random.default_rng(0).dirichlet(np.ones(3), size=mdp.n_states)
    c = spec.subsystem("c4")
    subsystem_success(mdp, c, pi)  # warm the successor cache
    times = []
    for _ in range(7):
        t = time.perf_counter()
        subsystem_success(mdp, c, pi)
        times.append(time.perf_counter() - t)
    assert np.median(times) < 0.050, f"median {np.median(times) * 1e3:.1f} ms"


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
    pytest.importorskip("stormpy")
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
