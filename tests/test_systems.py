"""System files of third-party environments (Gymnasium toy-text): exact models, verdicts, bad input.

Oracles independent of vcrl: value iteration written here directly on
`env.unwrapped.P`; the real Gymnasium environment's own `step` (Monte Carlo);
the issue's stated values for FrozenLake 8x8 (0.913 within 200 steps, 0.9989
within 500).
"""

from __future__ import annotations

import json

import gymnasium
import numpy as np
import pytest
from reach_oracle import toy_text_reach
from test_icrl_common import REPO, main_inprocess, write_yaml

FROZENLAKE = REPO / "examples" / "frozenlake.yaml"
FROZENLAKE_200 = REPO / "examples" / "frozenlake-200.yaml"


def independent_sigma_star(env, start: int, goal: int, horizon: int) -> float:
    """max over policies of P(reach goal within `horizon` steps), by backward induction on env.unwrapped.P."""
    return toy_text_reach(env, start, goal, horizon, "max")


def frozenlake():
    return gymnasium.make("FrozenLake-v1", map_name="8x8", is_slippery=True)


@pytest.mark.parametrize(("horizon", "stated"), [(200, 0.913), (500, 0.9989)])
def test_frozenlake_sigma_star_matches_independent_value_iteration(horizon, stated):
    from vcrl.envs.system import load_system
    from vcrl.verify import optimal_subsystem_success

    system = load_system(FROZENLAKE if horizon == 500 else FROZENLAKE_200)
    (walk,) = system.spec.subsystems
    assert walk.horizon == horizon
    vcrl_value = optimal_subsystem_success(system.mdp, walk).infimum
    oracle = independent_sigma_star(frozenlake(), 0, 63, horizon)
    assert vcrl_value == pytest.approx(oracle, abs=1e-12)
    assert round(oracle, 4 if stated > 0.99 else 3) == stated


def test_frozenlake_within_200_steps_is_infeasible_by_sigma_star(tmp_path):
    rc, out, err = main_inprocess("run", FROZENLAKE_200, "--out", tmp_path / "run", "--json", "--no-report")
    assert rc == 0, err
    summary = json.loads(out)
    assert summary["status"] == "infeasible" and summary["total_steps"] == 0  # known before any training
    assert "no policy can reach 1 - delta" in summary["reason"] and "sigma* cap" in summary["reason"]
    assert summary["subsystems"]["walk"]["optimal"] == pytest.approx(
        independent_sigma_star(frozenlake(), 0, 63, 200), abs=1e-12
    )


def test_frozenlake_within_500_steps_is_satisfied_and_verified(tmp_path):
    """sigma* = 0.9989 within 500 steps admits 1 - delta = 0.95: the value-iteration oracle's run is satisfied,
    and its certificate is checked by Monte Carlo in the real Gymnasium env.  (JAX PPO's run was satisfied
    after 250,880 steps on an AMD EPYC and capped at exact 0.894 after 501,760 on a 2.0 GHz Intel Xeon:
    XLA's float32 training path differs between CPU models, so a test of PPO's verdict would test the CPU.)"""
    import vcrl

    out = tmp_path / "run"
    rc, text, err = main_inprocess("run", FROZENLAKE, "--out", out, "--json", "--no-report", "--trainer", "optimal")
    assert rc == 0, err
    summary = json.loads(text)
    assert summary["status"] == "satisfied"
    assert summary["exact_success"] >= summary["guaranteed_success"] - 1e-12 >= 0.95 - 1e-12
    policy = vcrl.load_run(out).policies["walk"]
    env = frozenlake()
    rng = np.random.default_rng(3)
    n, wins = 2000, 0
    for episode in range(n):
        obs, _ = env.reset(seed=episode)
        for _ in range(500):  # T_c; FrozenLake-v1's own 200-step TimeLimit is removed below
            obs, reward, terminated, _, _ = env.unwrapped.step(policy(obs, rng))
            if terminated:
                break
        wins += reward > 0
    p = summary["exact_success"]
    assert abs(wins / n - p) <= 4.5 * np.sqrt(p * (1 - p) / n) + 1e-3, (wins / n, p)


@pytest.mark.parametrize(("env_id", "kwargs"), [("FrozenLake-v1", {"map_name": "4x4"}), ("CliffWalking-v1", {})])
def test_toy_text_model_matches_the_real_step(env_id, kwargs):
    """Each (state, action)'s outcome frequencies in the real env's `step` agree with the model."""
    from vcrl.envs.toytext import toy_text_model

    env = gymnasium.make(env_id, **kwargs)
    mdp, terminal = toy_text_model(env)
    env.reset(seed=0)
    inner = env.unwrapped
    n = 400
    worst = 0.0
    for s in range(mdp.n_states):
        if terminal[s]:
            continue
        for a in range(mdp.n_actions):
            counts = np.zeros(mdp.n_states)
            for _ in range(n):
                inner.s = s
                t, *_ = inner.step(a)
                counts[int(t)] += 1
            model = np.zeros(mdp.n_states)
            np.add.at(model, mdp.next_states[s, a], mdp.probs[s, a])
            worst = max(worst, float(np.abs(counts / n - model).max()))
    assert worst < 0.1  # 4.5 sigma of a frequency near 1/3 from 400 draws is 0.106; deterministic envs give 0


def test_bad_system_files_give_one_line(tmp_path):
    base = {
        "env": {"id": "FrozenLake-v1", "kwargs": {"map_name": "4x4"}},
        "model": "toy-text",
        "initial": "start",
        "target": "goal",
        "regions": {"start": {"states": [0]}, "goal": {"states": [15]}},
        "subsystems": [{"name": "walk", "entry": "start", "exit": "goal", "horizon": 50}],
    }
    cases = {
        "unknown env id": (
            {"env": {"id": "FrozenLak-v1"}},
            "not registered with Gymnasium (did you mean FrozenLake-v1?)",
        ),
        "predicate raises": (
            {"regions": {**base["regions"], "odd": {"predicate": "math:log"}}, "failure": "odd"},
            "the predicate of region 'odd' raised ValueError at state 0",
        ),
        "failure not terminal": (
            {"regions": {**base["regions"], "bad": {"states": [1]}}, "failure": "bad"},
            "failure states [1] are not terminal",
        ),
        "state outside the model": (
            {"regions": {**base["regions"], "goal": {"states": [99]}}},
            "region 'goal': 99 are not states",
        ),
        "unknown region": ({"target": "gaol"}, "target names region 'gaol'"),
        "unknown key": ({"horizn": 10}, "horizn (did you mean horizon?)"),
        "no model": ({"model": None}, "`states` lists model states, but the file has no `model`"),
        "unknown model": ({"model": "mujoco"}, "model must be one of toy-text, minigrid"),
        "delta not a number": ({"delta": "small"}, "delta must be a number in [0, 1], got 'small'"),
        "kwargs not a mapping": ({"env": {"id": "FrozenLake-v1", "kwargs": [1]}}, "env kwargs must be a mapping"),
        "regions not a mapping": ({"regions": [1, 2]}, "regions must be a mapping"),
    }
    for what, (change, message) in cases.items():
        path = write_yaml(tmp_path / f"{what.replace(' ', '-')}.yaml", {**base, **change})
        out = tmp_path / f"run-{what.replace(' ', '-')}"
        rc, _, err = main_inprocess("run", path, "--out", out)
        assert rc == 2, what
        assert err.count("\n") == 1 and message in err, (what, err)
        assert not out.exists(), what  # refused before anything is written
    good = write_yaml(tmp_path / "good.yaml", base)
    rc, _, err = main_inprocess("run", good, "--observation", "xyd", "--out", tmp_path / "xyd")
    assert rc == 2 and "env observation must be index" in err and err.count("\n") == 1
