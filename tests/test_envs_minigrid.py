"""The MiniGrid environment: Gymnasium API, MiniGrid objects, subsystem and task semantics, slip sampling."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from minigrid.core.world_object import Door, Goal, Lava, Wall

from vcrl.envs.layout import load_layout
from vcrl.envs.minigrid_env import ENV_ID, OBSERVATIONS, LabyrinthEnv
from vcrl.envs.tabular import tabular_model

# slip[a, b] at p = 0.3, by hand: paper keeps the chosen action w.p. 0.7 and gives 0.3 / 2 = 0.15 to each
# other; uniform redraws from all three w.p. 0.3, so 0.7 + 0.3 / 3 = 0.8 and 0.1 each other
SLIP_03 = {
    "paper": np.array([[0.7, 0.15, 0.15], [0.15, 0.7, 0.15], [0.15, 0.15, 0.7]]),
    "uniform": np.array([[0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.1, 0.1, 0.8]]),
}


def frequency_ok(counts: np.ndarray, probs: np.ndarray, n: int) -> bool:
    """Every empirical frequency within 5 standard errors of its probability."""
    se = np.sqrt(probs * (1 - probs) / n)
    return bool(np.all(np.abs(counts / n - probs) <= 5 * se + 1e-12))


@pytest.mark.parametrize("observation", OBSERVATIONS)
def test_check_env(observation):
    env = LabyrinthEnv(subsystem="c4", observation=observation, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message=".*alternative render modes.*")
        check_env(env)


def test_check_env_registered():
    env = gymnasium.make(ENV_ID, subsystem="c9", observation="onehot", render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message=".*different from the unwrapped.*")
        check_env(env)
    check_env(env.unwrapped)
    assert env.render().shape == (160, 160, 3)


def test_grid_is_made_of_minigrid_objects():
    lay = load_layout("labyrinth")
    env = LabyrinthEnv(lay)
    env.reset(seed=0)
    for y, row in enumerate(lay.rows):
        for x, c in enumerate(row):
            cell = env.grid.get(x, y)
            expected = {"#": Wall, "L": Lava, "D": Door, "G": Goal}.get(c)
            if expected is None:
                assert cell is None
            else:
                assert type(cell) is expected
            if c == "D":
                assert cell.is_open and not cell.is_locked


def test_modes_start_states_and_exits():
    lay = load_layout("labyrinth")
    env = LabyrinthEnv(lay, subsystem="c6")
    for seed in range(5):
        obs, info = env.reset(seed=seed)
        assert info["state"] == (10, 5, 1) and list(obs) == [10, 5, 1]
    assert env.exit_set == {(10, 13, 1)} and env.horizon == 100
    task = LabyrinthEnv(lay)
    assert task.reset(seed=0)[1]["state"] == lay.initial_state
    assert task.exit_set == lay.target and task.horizon == lay.task_horizon
    obs, info = env.reset(options={"state": (3, 3, 2)})
    assert info["state"] == (3, 3, 2) and env.step_count == 0


def test_start_weights():
    states = {(1, 1, 0): 1.0, (2, 2, 1): 3.0}
    env = LabyrinthEnv(subsystem="c0", start_weights=states)
    env.reset(seed=1)
    n = 4000
    starts = [env.reset()[1]["state"] for _ in range(n)]
    assert set(starts) == set(states)
    hits = sum(s == (2, 2, 1) for s in starts)
    assert frequency_ok(np.array([hits]), np.array([0.75]), n)  # weights 1 : 3
    assert not frequency_ok(np.array([hits]), np.array([0.5]), n)  # negative control: the unweighted draw


def test_exit_gives_reward_and_ends():
    env = LabyrinthEnv(subsystem="c0")
    env.reset(seed=0, options={"state": (3, 4, 0)})
    env.set_state((3, 4, 1))  # facing the door (3, 5) from the north
    obs, r, term, trunc, info = env.step_executed(2)
    assert info["state"] == (3, 5, 1) and (r, term, trunc) == (0.0, False, False)  # exit is facing east
    obs, r, term, trunc, info = env.step_executed(1)  # turn right: south -> west
    assert info["state"] == (3, 5, 2) and not term
    env.set_state((3, 5, 1))
    obs, r, term, trunc, info = env.step_executed(0)  # turn left: south -> east
    assert info["state"] == (3, 5, 0) and (r, term, trunc) == (1.0, True, False)


def test_lava_ends_without_reward_and_absorbs():
    env = LabyrinthEnv(subsystem="c4")
    env.reset(seed=0, options={"state": (1, 7, 0)})
    obs, r, term, trunc, info = env.step_executed(2)
    assert info["state"] == (2, 7, 0) and info["lava"] and (r, term, trunc) == (0.0, True, False)
    for b in range(3):
        assert env.step_executed(b)[4]["state"] == (2, 7, 0)


def test_goal_cell_outside_the_exit_set_does_not_end_the_episode():
    """MiniGrid ends episodes on Goal cells; here only the exit set counts."""
    env = LabyrinthEnv(subsystem="c10")
    env.reset(seed=0, options={"state": (2, 18, 2)})
    obs, r, term, trunc, info = env.step_executed(2)
    assert info["state"] == (1, 18, 2) and (r, term, trunc) == (0.0, False, False)
    env = LabyrinthEnv(subsystem="c11")
    env.reset(seed=0, options={"state": (2, 18, 2)})
    assert env.step_executed(2)[1:4] == (1.0, True, False)


def test_truncation_at_the_horizon():
    env = LabyrinthEnv(subsystem="c6", horizon=5, slip=0.0)
    env.reset(seed=0)
    flags = [env.step(0)[2:4] for _ in range(5)]  # spin on the spot
    assert flags == [(False, False)] * 4 + [(False, True)]


def test_observations_agree():
    lay = load_layout("labyrinth")
    mdp = tabular_model(lay)
    envs = {o: LabyrinthEnv(lay, observation=o) for o in ("state", "index", "onehot", "rgb")}
    for e in envs.values():
        e.reset(seed=0)
    w, h = lay.shape
    images = set()
    for s in [(1, 1, 0), (1, 1, 1), (18, 18, 3), (10, 5, 1)]:
        out = {}
        for o, e in envs.items():
            e.set_state(s)
            out[o] = e.gen_obs()
            assert out[o] in e.observation_space
        assert tuple(out["state"]) == s
        assert mdp.states[out["index"]] == s
        assert np.flatnonzero(out["onehot"]).tolist() == [s[0], w + s[1], w + h + s[2]]
        assert out["rgb"].shape == (h * 8, w * 8, 3)
        images.add(out["rgb"].tobytes())
    assert len(images) == 4


@pytest.mark.parametrize("convention", ["paper", "uniform"])
def test_slip_sampling_follows_the_slip_matrix(convention):
    env = LabyrinthEnv(slip=0.3, convention=convention)
    env.reset(seed=3)
    p = SLIP_03[convention]
    wrong = SLIP_03["uniform" if convention == "paper" else "paper"]
    n = 6000
    for a in range(3):
        counts = np.bincount([env.sample_action(a) for _ in range(n)], minlength=3)
        assert frequency_ok(counts, p[a], n), (a, counts)
        assert not frequency_ok(counts, wrong[a], n), (a, counts)  # negative control: 5 se (~0.026) < 0.1


def test_seeded_trajectories_repeat():
    def run(seed):
        env = LabyrinthEnv(subsystem="c4")
        env.reset(seed=seed)
        return [env.step(2)[4]["state"] for _ in range(30)]

    assert run(7) == run(7)
    assert run(7) != run(8)


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown observation"):
        LabyrinthEnv(observation="pixels")
    with pytest.raises(ValueError, match="render_mode"):
        LabyrinthEnv(render_mode="human")
    with pytest.raises(KeyError, match="no subsystem 'c99'"):
        LabyrinthEnv(subsystem="c99")
    env = LabyrinthEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="not a non-wall state"):
        env.set_state((0, 0, 0))
    with pytest.raises(ValueError, match="action must be"):
        env.step(3)
