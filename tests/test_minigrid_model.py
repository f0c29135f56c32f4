"""The exact model of a static MiniGrid grid (`vcrl.envs.minigrid_model`) against the real MiniGrid.

Expected values come from the real environment, never from the builder: a
fresh `gymnasium.make` env, reset with the system file's seed, the agent
placed, one public `env.step` per (state, action); the system file's cells
are read back with PyYAML and checked against `grid.encode()`; sigma* is
recomputed by a value iteration written here over those real steps, with the
slip written out by hand; the trained policies of end-to-end runs are
replayed in the real env behind `SlipWrapper`.
"""

from __future__ import annotations

import math
from pathlib import Path

import gymnasium
import minigrid  # noqa: F401  (registers the MiniGrid ids)
import numpy as np
import pytest
import yaml
from minigrid.core.constants import OBJECT_TO_IDX
from minigrid.core.grid import Grid
from minigrid.core.mission import MissionSpace
from minigrid.core.world_object import Ball, Box, Door, Key, Lava
from minigrid.minigrid_env import MiniGridEnv
from scipy.stats import chi2
from test_icrl_common import main_inprocess, read_summary, write_yaml

from vcrl.envs.minigrid_model import SlipWrapper, minigrid_model

REPO = Path(__file__).resolve().parent.parent
FOURROOMS = REPO / "examples" / "fourrooms.yaml"
FILE = yaml.safe_load(FOURROOMS.read_text())
ENV_ID, SEED = FILE["env"]["id"], FILE["env"]["seed"]
SLIP_P, SLIP_CONV = FILE["slip"]["probability"], FILE["slip"]["convention"]
WALL, GOAL, LAVA = OBJECT_TO_IDX["wall"], OBJECT_TO_IDX["goal"], OBJECT_TO_IDX["lava"]


# ---------------------------------------------------------------- the real environment


def fresh(env_id: str = ENV_ID, seed: int = SEED):
    env = gymnasium.make(env_id)
    env.reset(seed=seed)
    return env


def place(env, state) -> None:
    u = env.unwrapped
    u.agent_pos, u.agent_dir, u.step_count = (int(state[0]), int(state[1])), int(state[2]), 0


def here(env) -> tuple[int, int, int]:
    u = env.unwrapped
    return int(u.agent_pos[0]), int(u.agent_pos[1]), int(u.agent_dir)


def real_table(env_id: str = ENV_ID, seed: int = SEED) -> dict:
    """(state, action) -> (next state, terminated, reward) by the public env.step of a freshly reset env."""
    env = gymnasium.make(env_id)
    out = {}
    env.reset(seed=seed)
    kinds = env.unwrapped.grid.encode()[:, :, 0]
    non_wall = [(x, y) for x in range(kinds.shape[0]) for y in range(kinds.shape[1]) if kinds[x, y] != WALL]
    for x, y in non_wall:
        for d in range(4):
            for a in range(3):
                env.reset(seed=seed)  # the same grid again, nothing left over from the last step
                place(env, (x, y, d))
                _, reward, terminated, _, _ = env.step(a)
                out[(x, y, d), a] = (here(env), bool(terminated), float(reward))
    return out


def distribution(mdp, state, action) -> dict:
    """The model's outcome distribution of (state, action), duplicate successors merged."""
    i = mdp.index[state]
    out: dict = {}
    for j, p in zip(mdp.next_states[i, action], mdp.probs[i, action]):
        if p > 0:
            out[mdp.states[j]] = out.get(mdp.states[j], 0.0) + float(p)
    return out


@pytest.fixture(scope="module")
def real():
    return real_table()


@pytest.fixture(scope="module")
def model():
    return minigrid_model(fresh(), SLIP_P, SLIP_CONV)


@pytest.fixture(scope="module")
def system():
    from vcrl.envs.system import load_system

    return load_system(FOURROOMS)


# ---------------------------------------------------------------- the system file


def cells_of(region: str) -> set[tuple[int, int]]:
    spec = FILE["regions"][region]
    return {tuple(c) for c in spec["cells"]} if "cells" in spec else {tuple(s[:2]) for s in spec["states"]}


def states_of(region: str, states) -> list[tuple[int, int, int]]:
    """A region of the file as (x, y, d) states: its listed states, or its cells in every direction."""
    spec = FILE["regions"][region]
    if "states" in spec:
        return sorted(tuple(s) for s in spec["states"])
    return sorted(s for s in states if s[:2] in cells_of(region))


def test_fourrooms_file_cells_match_the_generated_grid():
    """Start, hallways and goal of examples/fourrooms.yaml, checked on grid.encode() of the seed's grid."""
    env = fresh()
    kinds = env.unwrapped.grid.encode()[:, :, 0]
    assert kinds.shape == (19, 19)
    assert FILE["model"] == "minigrid" and FILE["env"] == {"id": "MiniGrid-FourRooms-v0", "seed": SEED}
    assert FILE["regions"]["start"] == {"states": [list(here(env))]}
    (goal,) = [(x, y) for x in range(19) for y in range(19) if kinds[x, y] == GOAL]
    assert cells_of("goal") == {goal}
    halls = {"north", "south", "east", "west"}
    for name in halls:
        ((x, y),) = cells_of(name)
        assert kinds[x, y] == OBJECT_TO_IDX["empty"], name
        if name in ("north", "south"):  # a gap in the wall x = 9, joining the rooms left and right of it
            assert x == 9 and kinds[8, y] != WALL and kinds[10, y] != WALL and (y < 9) == (name == "north")
        else:  # a gap in the wall y = 9
            assert y == 9 and kinds[x, 8] != WALL and kinds[x, 10] != WALL and (x < 9) == (name == "west")
    gaps = {(9, y) for y in range(1, 18) if kinds[9, y] != WALL} | {(x, 9) for x in range(1, 18) if kinds[x, 9] != WALL}
    assert gaps == set().union(*(cells_of(n) for n in halls))  # every hallway is named, none invented
    # two routes start -> goal, chained through the file's subsystems
    subs = {(c["entry"], c["exit"]) for c in FILE["subsystems"]}
    short = [("start", "south"), ("south", "goal")]
    long = [("start", "west"), ("west", "north"), ("north", "east"), ("east", "goal")]
    assert set(short) <= subs and set(long) <= subs


def test_fourrooms_file_is_what_its_script_derives():
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_fourrooms", REPO / "examples" / "make_fourrooms.py")
    assert spec is not None and spec.loader is not None
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    assert script.system_text(SEED) == FOURROOMS.read_text()


def test_system_file_loads(system):
    assert system.model == "minigrid"
    assert system.spec.task.initial_state == tuple(FILE["regions"]["start"]["states"][0])
    assert system.spec.task.target == {(*cells_of("goal").pop(), d) for d in range(4)}
    assert [c.horizon for c in system.spec.subsystems] == [FILE.get("horizon")] * len(FILE["subsystems"])
    np.testing.assert_array_equal(system.mdp.probs, minigrid_model(fresh(), SLIP_P, SLIP_CONV).probs)


# ---------------------------------------------------------------- dynamics


def test_states_are_every_non_wall_cell_in_sorted_order(model):
    kinds = fresh().unwrapped.grid.encode()[:, :, 0]
    expected = sorted((x, y, d) for x in range(19) for y in range(19) if kinds[x, y] != WALL for d in range(4))
    assert list(model.states) == expected
    assert model.actions == ("left", "right", "forward")
    assert not model.absorbing.any()  # no lava in FourRooms


def test_deterministic_successors_equal_a_fresh_minigrid(real):
    mdp = minigrid_model(fresh(), 0.0)
    terminal_cells = {nxt[:2] for nxt, term, _ in real.values() if term}
    assert terminal_cells == cells_of("goal")
    checked = 0
    for s in mdp.states:
        for a in range(3):
            dist = distribution(mdp, s, a)
            if s[:2] in terminal_cells:  # MiniGrid's episode is over: a self-loop
                assert dist == {s: 1.0}
            else:
                assert dist == {real[s, a][0]: 1.0}, (s, a)
                checked += 1
    assert checked == 3 * (len(mdp.states) - 4)
    # hand-checked moves on the seed-0 grid (x right, y down; d 0 E, 1 S, 2 W, 3 N)
    cases = {
        ((3, 15, 2), 2): (2, 15, 2),  # the start, one step west
        ((3, 15, 2), 0): (3, 15, 1),  # left of west is south
        ((3, 15, 2), 1): (3, 15, 3),
        ((1, 15, 2), 2): (1, 15, 2),  # into the outer wall: no move
        ((8, 12, 0), 2): (9, 12, 0),  # into the south hallway
        ((9, 12, 0), 2): (10, 12, 0),
        ((8, 11, 0), 2): (8, 11, 0),  # into the inner wall beside it
        ((12, 12, 0), 2): (13, 12, 0),  # onto the goal
    }
    for (s, a), nxt in cases.items():
        assert distribution(mdp, s, a) == {nxt: 1.0}, (s, a)
    assert real[(12, 12, 0), 2][1] is True  # MiniGrid terminates there


def test_slip_composes_with_minigrids_moves(model, real):
    """(s, a) -> sum_b slip[a, b] [succ(s, b)], with the paper's slip written out: p/2 to each other action."""
    assert SLIP_CONV == "paper"
    for s in model.states[::7]:
        if s[:2] in cells_of("goal"):
            continue
        for a in range(3):
            expected: dict = {}
            for b in range(3):
                w = 1.0 - SLIP_P if a == b else SLIP_P / 2
                expected[real[s, b][0]] = expected.get(real[s, b][0], 0.0) + w
            got = distribution(model, s, a)
            assert got.keys() == expected.keys() and all(math.isclose(got[k], expected[k]) for k in got), (s, a)


def test_max_steps_cannot_truncate_and_the_env_is_left_as_found():
    env = gymnasium.make(ENV_ID, max_steps=1)
    env.reset(seed=SEED)
    u = env.unwrapped
    u.step_count = 7  # past max_steps already
    before = (here(env), u.step_count)
    m1 = minigrid_model(env, SLIP_P)
    assert (here(env), u.step_count) == before
    m2 = minigrid_model(fresh(), SLIP_P)
    np.testing.assert_array_equal(m1.next_states, m2.next_states)
    np.testing.assert_array_equal(m1.probs, m2.probs)


def test_lava_is_absorbing_and_goal_a_plain_self_loop():
    env_id = "MiniGrid-LavaGapS5-v0"
    real = real_table(env_id, 0)
    mdp = minigrid_model(fresh(env_id, 0), 0.2)
    kinds = fresh(env_id, 0).unwrapped.grid.encode()[:, :, 0]
    lava = {(x, y) for x in range(kinds.shape[0]) for y in range(kinds.shape[1]) if kinds[x, y] == LAVA}
    goal = {(x, y) for x in range(kinds.shape[0]) for y in range(kinds.shape[1]) if kinds[x, y] == GOAL}
    assert lava and goal
    assert {s for s, a in zip(mdp.states, mdp.absorbing) if a} == {s for s in mdp.states if s[:2] in lava}
    entered_lava = 0
    for s in mdp.states:
        for a in range(3):
            if s[:2] in lava | goal:
                assert distribution(mdp, s, a) == {s: 1.0}
                continue
            nxt, term, reward = real[s, a]
            if nxt[:2] in lava:
                assert term and reward == 0.0  # MiniGrid: lava ends the episode, no reward
                entered_lava += 1
            expected = {real[s, b][0]: 0.8 if b == a else 0.1 for b in range(3)}  # paper slip 0.2
            assert distribution(mdp, s, a) == pytest.approx(expected), (s, a)
    assert entered_lava > 0


# ---------------------------------------------------------------- SlipWrapper


PROBE_STATES = [(3, 15, 2), (1, 15, 2), (9, 12, 0), (12, 12, 0)]  # start, wall ahead, hallway, goal ahead


def slip_counts(real: dict, n: int) -> dict:
    """Observed next states of the real env behind SlipWrapper: (state, action) -> {next state: count}."""
    env = SlipWrapper(gymnasium.make(ENV_ID), SLIP_P, SLIP_CONV)
    env.reset(seed=SEED)  # the file's grid; the slip draws continue from this seed
    out = {}
    for s in PROBE_STATES:
        for a in range(3):
            counts: dict = {}
            for _ in range(n):
                place(env, s)
                _, _, _, _, info = env.step(a)
                nxt = here(env)
                assert real[s, info["executed_action"]][0] == nxt  # the executed action is the one MiniGrid did
                counts[nxt] = counts.get(nxt, 0) + 1
            out[s, a] = counts
    return out


def chi_square(counts: dict, mdp) -> float:
    """p-value of the pooled chi-square test of the counts against the model's outcome distributions."""
    stat, dof = 0.0, 0
    for (s, a), c in counts.items():
        dist = distribution(mdp, s, a)
        if set(c) - set(dist):
            return 0.0  # an outcome the model calls impossible
        n = sum(c.values())
        stat += sum((c.get(k, 0) - n * p) ** 2 / (n * p) for k, p in dist.items())
        dof += len(dist) - 1
    return float(chi2.sf(stat, dof))


def test_slip_wrapper_matches_the_model_in_distribution(model, real):
    counts = slip_counts(real, 1500)
    assert chi_square(counts, model) > 1e-3
    # negative controls: a wrong slip probability, and the other convention, are both detected
    assert chi_square(counts, minigrid_model(fresh(), 0.2, SLIP_CONV)) < 1e-6
    assert chi_square(counts, minigrid_model(fresh(), SLIP_P, "uniform")) < 1e-6
    assert chi_square(counts, minigrid_model(fresh(), 0.0)) == 0.0


def test_slip_wrapper_is_seeded_by_reset_and_identity_without_slip():
    def executed(seed: int, p: float) -> list[int]:
        env = SlipWrapper(gymnasium.make(ENV_ID), p)
        env.reset(seed=seed)
        return [env.step(2)[4]["executed_action"] for _ in range(40)]

    assert executed(3, 0.5) == executed(3, 0.5)
    assert executed(3, 0.5) != executed(4, 0.5)
    assert executed(3, 0.0) == [2] * 40
    env = SlipWrapper(gymnasium.make(ENV_ID), 0.1)
    assert env.action_space == gymnasium.spaces.Discrete(3)
    env.reset(seed=0)
    with pytest.raises(ValueError):
        env.step(3)  # pickup is not one of the model's actions


# ---------------------------------------------------------------- sigma*


def value_iteration(real: dict, entry, exit_cells, horizon: int) -> dict:
    """max over policies of P(reach exit_cells within horizon), on the real steps and a hand-written slip."""
    assert SLIP_CONV == "paper"  # the slip below is the paper's: p/2 to each other action
    states = sorted({s for s, _ in real})
    terminal = {nxt[:2] for nxt, term, _ in real.values() if term}
    slip = [[1.0 - SLIP_P if a == b else SLIP_P / 2 for b in range(3)] for a in range(3)]
    v = {s: 1.0 if s[:2] in exit_cells else 0.0 for s in states}
    for _ in range(horizon):
        new = {}
        for s in states:
            if s[:2] in exit_cells or s[:2] in terminal:
                new[s] = v[s]
            else:
                new[s] = max(sum(slip[a][b] * v[real[s, b][0]] for b in range(3)) for a in range(3))
        v = new
    return {s: v[s] for s in entry}


@pytest.mark.parametrize("name", ["start_to_south", "east_to_goal", "north_to_east"])
def test_optimal_success_equals_value_iteration_on_minigrid(name, real, system):
    from vcrl.backends.tabular import TabularBackend
    from vcrl.verify import optimal_subsystem_success

    raw = next(c for c in FILE["subsystems"] if c["name"] == name)
    horizon = raw.get("horizon", FILE["horizon"])
    entry = states_of(raw["entry"], {s for s, _ in real})
    expected = value_iteration(real, entry, cells_of(raw["exit"]), horizon)
    got = optimal_subsystem_success(system.mdp, system.spec.subsystem(name)).as_dict()
    assert got.keys() == expected.keys()
    for s in expected:
        assert got[s] == pytest.approx(expected[s], abs=1e-12), s
    assert 0.99 < min(expected.values()) < 1.0  # the slip makes it stochastic; T_c leaves room
    bound = TabularBackend(system.mdp, system.spec, trainer="optimal").capability_bounds()[name]
    assert bound == pytest.approx(min(expected.values()), abs=1e-12)


# ---------------------------------------------------------------- bad input


class _OneObject(MiniGridEnv):
    """A 5 x 5 room with one object at (2, 2)."""

    def __init__(self, obj=None):
        self.obj = obj
        super().__init__(mission_space=MissionSpace(mission_func=lambda: "test"), width=5, height=5, max_steps=10)

    def _gen_grid(self, width, height):
        self.grid = Grid(width, height)
        self.grid.wall_rect(0, 0, width, height)
        if self.obj is not None:
            self.grid.set(2, 2, self.obj)
        self.agent_pos, self.agent_dir = (1, 1), 0


@pytest.mark.parametrize(
    "obj, needle",
    [
        (Key("yellow"), "key"),
        (Door("yellow"), "closed door"),
        (Door("yellow", is_locked=True), "locked door"),
        (Ball("red"), "ball"),
        (Box("red"), "box"),
    ],
)
def test_objects_that_other_actions_change_are_refused(obj, needle):
    env = _OneObject(obj)
    env.reset(seed=0)
    with pytest.raises(ValueError) as err:
        minigrid_model(env)
    msg = str(err.value)
    assert len(msg.splitlines()) == 1 and f"{needle} at (2, 2)" in msg


def test_open_doors_and_lava_are_accepted():
    env = _OneObject(Door("yellow", is_open=True))
    env.reset(seed=0)
    mdp = minigrid_model(env)
    assert distribution(mdp, (1, 2, 0), 2) == {(2, 2, 0): 1.0}  # through the open door
    env = _OneObject(Lava())
    env.reset(seed=0)
    mdp = minigrid_model(env)
    assert mdp.absorbing[mdp.index[(2, 2, 0)]] and mdp.absorbing.sum() == 4


def test_other_bad_input_gives_one_line():
    cases = [
        (lambda: minigrid_model(gymnasium.make(ENV_ID)), "reset"),  # never reset: no grid
        (lambda: minigrid_model(gymnasium.make("FrozenLake-v1")), "not a MiniGrid"),
        (lambda: minigrid_model(fresh(), 1.5), "slip probability"),
        (lambda: minigrid_model(fresh(), 0.1, "sideways"), "convention"),
        (lambda: minigrid_model(fresh("MiniGrid-DoorKey-5x5-v0", 0)), "key at"),
    ]
    for call, needle in cases:
        with pytest.raises(ValueError) as err:
            call()
        assert len(str(err.value).splitlines()) == 1 and needle in str(err.value), str(err.value)


def test_a_system_file_on_a_grid_with_a_key_gives_one_line(tmp_path):
    from vcrl.envs.system import SystemFileError, load_system

    data = {
        "env": {"id": "MiniGrid-DoorKey-5x5-v0", "seed": 0},
        "model": "minigrid",
        "target": "goal",
        "regions": {"goal": {"cells": [[3, 3]]}},
        "subsystems": [{"name": "c", "entry": "goal", "exit": "goal"}],
    }
    with pytest.raises(SystemFileError) as err:
        load_system(write_yaml(tmp_path / "doorkey.yaml", data))
    msg = str(err.value)
    assert len(msg.splitlines()) == 1 and "key at" in msg and "doorkey.yaml" in msg


# ---------------------------------------------------------------- end to end


def replay(run: Path, n: int, seed: int) -> tuple[float, float]:
    """The run's planned route replayed in the real MiniGrid behind SlipWrapper: (success rate, exact success).

    Each subsystem's policy table (from the run's policy files) acts until its
    exit cells are entered within its T_c, then the next one takes over; the
    episode fails on MiniGrid's termination elsewhere, or on a horizon spent.
    """
    from vcrl.experiment import loop_state, rebuild
    from vcrl.rundir import RunDir

    summ = read_summary(run)
    rundir = RunDir.open(run)
    backend, _ = rebuild(rundir)
    policies = rundir.load_policies(loop_state(rundir), backend)
    kinds = fresh().unwrapped.grid.encode()[:, :, 0]
    states = sorted((x, y, d) for x in range(19) for y in range(19) if kinds[x, y] != WALL for d in range(4))
    index = {s: i for i, s in enumerate(states)}
    assert tuple(states) == backend.mdp.states
    subs = {c["name"]: c for c in FILE["subsystems"]}
    env = SlipWrapper(gymnasium.make(ENV_ID), SLIP_P, SLIP_CONV)
    env.reset(seed=SEED)
    start = here(env)
    rng = np.random.default_rng(seed)
    wins = 0
    for _ in range(n):
        place(env, start)  # a seeded reset would also redraw the slip; a reset without seed, the grid
        ok = True
        for name in summ["path"]:
            table, exit_cells = backend.table(name, policies[name]), cells_of(subs[name]["exit"])
            for _ in range(subs[name].get("horizon", FILE["horizon"])):
                _, _, terminated, truncated, _ = env.step(int(rng.choice(3, p=table[index[here(env)]])))
                if here(env)[:2] in exit_cells:
                    break
                if terminated or truncated:
                    ok = False
                    break
            else:
                ok = False
            if not ok:
                break
        wins += ok
    return wins / n, summ["exact_success"]


def check_summary(summ: dict) -> None:
    routes = [["start_to_south", "south_to_goal"], ["start_to_west", "west_to_north", "north_to_east", "east_to_goal"]]
    assert summ["status"] in ("satisfied", "budget_exhausted")
    if summ["status"] == "satisfied":
        assert summ["path"] in routes
        assert summ["guaranteed_success"] >= 1 - FILE["delta"]
        assert summ["exact_success"] >= summ["guaranteed_success"] - 1e-12  # Theorem 1


def test_vcrl_run_optimal_on_fourrooms(tmp_path):
    out = tmp_path / "run"
    rc, stdout, stderr = main_inprocess("run", FOURROOMS, "--trainer", "optimal", "--out", out, "--no-report")
    assert rc == 0, stderr
    summ = read_summary(out)
    check_summary(summ)
    assert summ["status"] == "satisfied" and summ["path"] == ["start_to_south", "south_to_goal"]
    rate, exact = replay(out, 600, seed=5)
    assert rate == pytest.approx(exact, abs=4.5 * math.sqrt(exact * (1 - exact) / 600) + 2 / 600)


def test_vcrl_run_ppo_small_budget_on_fourrooms(tmp_path):
    config = write_yaml(tmp_path / "small.yaml", {"loop": {"n_train": 20_000, "budget": 60_000}})
    out = tmp_path / "run"
    rc, stdout, stderr = main_inprocess("run", FOURROOMS, "--config", config, "--out", out, "--no-report")
    assert rc == 0, stderr
    summ = read_summary(out)
    check_summary(summ)
    assert summ["total_steps"] <= 60_000 + 512  # PPO trains in whole rollouts of 8 x 64 steps
    if summ["path"]:
        rate, exact = replay(out, 1000, seed=6)
        assert rate == pytest.approx(exact, abs=4.5 * math.sqrt(exact * (1 - exact) / 1000) + 2 / 1000)
