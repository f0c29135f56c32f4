"""Failure wins: a failure state in an exit set or the target fails, reached or started on, in every backend.

The case of the issue: FrozenLake 4x4 (slippery), a target box [11, 15] that
holds two holes (11 and 12), and the holes as the failure region.  The
oracle is a finite-horizon backward induction written here on FrozenLake's
own `env.unwrapped.P` (not vcrl's verifier), with the rule under test: a
transition into a failure state is worth 0, else into an exit state 1, else
0 if it ends the environment's episode (the holes outside the box), else the
value with one step less; a start on a failure state is worth 0, a start in
the exit set 1.  The same recursion with exit before failure is what the
old statistical wrapper computed (0.18 for the uniform policy where the
truth is 0.05): each Monte Carlo check below states an interval that holds
the truth and leaves that value out, so it fails on the old behaviour.
Layouts are checked against the layout's own moves and slip
(`vcrl.envs.tabular.move`), the ball against hand-made trajectories.
"""

from __future__ import annotations

from dataclasses import replace

import gymnasium
import numpy as np
import pytest
from scipy import stats
from test_icrl_common import REPO, main_inprocess, write_yaml

from vcrl.envs.system import SystemFileError, load_system
from vcrl.hlm.model import build_hlm
from vcrl.hlm.planning import MetaPolicy
from vcrl.spec import Spec, Subsystem, Task

HORIZON = 100
GOAL_BOX = (11, 15)  # row 3 from state 11 on: holds the holes 11 and 12, and the goal 15
CONFIDENCE = 0.999  # two-sided Clopper-Pearson intervals of the Monte Carlo checks


def frozen_lake():
    return gymnasium.make("FrozenLake-v1", map_name="4x4", is_slippery=True)


def _holes() -> frozenset[int]:
    desc = frozen_lake().unwrapped.desc.reshape(-1)
    return frozenset(int(i) for i in np.flatnonzero(desc == b"H"))


HOLES = _holes()  # 5, 7, 11, 12 on the 4x4 map
EXIT = frozenset(range(GOAL_BOX[0], GOAL_BOX[1] + 1))
BOX_HOLES = HOLES & EXIT


def success_values(exit_states, failure, horizon: int, policy: str = "uniform", failure_wins: bool = True):
    """V_horizon(s) for every state: P(success within `horizon` steps from s) under the uniform policy (or the
    best one, `policy="max"`), by backward induction on `env.unwrapped.P` (see the module docstring)."""
    P = frozen_lake().unwrapped.P
    n = len(P)

    def decided(t: int) -> float | None:
        if failure_wins and t in failure:
            return 0.0
        if t in exit_states:
            return 1.0
        if t in failure:
            return 0.0
        return None

    v = np.zeros(n)
    for _ in range(horizon):
        new = np.zeros(n)
        for s in range(n):
            q = []
            for a in P[s]:
                total = 0.0
                for p, t, _, done in P[s][a]:
                    d = decided(t)
                    total += p * (d if d is not None else 0.0 if done else v[t])
                q.append(total)
            new[s] = max(q) if policy == "max" else float(np.mean(q))
        v = new
    return np.array([decided(s) if decided(s) is not None else v[s] for s in range(n)])


TRUTH = success_values(EXIT, HOLES, HORIZON)[0]
OLD = success_values(EXIT, HOLES, HORIZON, failure_wins=False)[0]  # exit tested before failure


def test_the_oracle_gives_the_numbers_of_the_issue():
    """The scenario is the issue's: the values derived above round to the ones it reports (0.05 true, 0.18 with
    exit first; independent measurements there), and lie far apart."""
    assert HOLES == {5, 7, 11, 12} and BOX_HOLES == {11, 12}
    assert round(TRUTH, 2) == 0.05 and round(OLD, 2) == 0.18


def interval(successes: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The two-sided Clopper-Pearson interval, from scipy's beta quantiles."""
    a = (1 - confidence) / 2
    lo = 0.0 if successes == 0 else stats.beta.ppf(a, successes, n - successes + 1)
    hi = 1.0 if successes == n else stats.beta.ppf(1 - a, successes + 1, n - successes)
    return float(lo), float(hi)


def assert_covers(successes: int, n: int, truth: float, old: float) -> None:
    lo, hi = interval(successes, n)
    assert lo <= truth <= hi, (successes, n, truth)
    assert not lo <= old <= hi, f"the negative control: the exit-first value {old} must fall outside [{lo}, {hi}]"


# -- statistical systems (SubsystemEnv, GymBackend) ------------------------------------------------------


def is_hole(state) -> bool:
    """A predicate failure region: vcrl cannot compare it with the box regions, the rule decides at run time."""
    return int(np.asarray(state).reshape(-1)[0]) in HOLES


def put_on_hole(env, rng):
    """The reset of entry region `on-hole`: FrozenLake on hole 11, inside the target box."""
    env.unwrapped.s = 11
    return 11


def statistical_file(tmp_path, failure: dict) -> object:
    data = {
        "name": "frozen-overlap",
        "env": {"id": "FrozenLake-v1", "kwargs": {"map_name": "4x4", "is_slippery": True}, "seed": 0},
        "delta": 0.5,
        "horizon": HORIZON,
        "initial": "start",
        "target": "goal",
        "failure": "holes",
        "set_state": "unwrapped.s",
        "regions": {
            "start": {"box": {"low": [0], "high": [0]}, "reset": "env"},
            "goal": {"box": {"low": [GOAL_BOX[0]], "high": [GOAL_BOX[1]]}},
            "holes": failure,
            "on-hole": {"predicate": "test_overlap:is_hole", "reset": "test_overlap:put_on_hole"},
        },
        "subsystems": [
            {"name": "walk", "entry": "start", "exit": "goal"},
            {"name": "from-hole", "entry": "on-hole", "exit": "goal"},
        ],
    }
    return load_system(write_yaml(tmp_path / "frozen-overlap.yaml", data))


FAILURES = {
    "box": {"box": {"low": [11], "high": [12]}},  # the two holes of the target box; 5 and 7 end the episode
    "predicate": {"predicate": "test_overlap:is_hole"},  # every hole
}


@pytest.fixture(scope="module", params=sorted(FAILURES))
def gym_backend(request, tmp_path_factory):
    from vcrl.backends.gymenv import GymBackend

    system = statistical_file(tmp_path_factory.mktemp("overlap"), FAILURES[request.param])
    return GymBackend(system, "PPO", {"n_envs": 2, "n_steps": 32})


def test_statistical_estimate_fails_on_holes_inside_the_target(gym_backend):
    """The untrained (uniform) policy's estimate: an interval around the truth, not the old 0.18; a subsystem
    started on a hole inside its exit box fails at once (the old wrapper counted it a success at once: 1.0)."""
    n = 2000
    est = gym_backend.estimate("walk", None, n, 0.95, seed=1)
    assert est.rollouts == n
    assert_covers(est.successes[0], n, TRUTH, OLD)
    start_on_hole = gym_backend.estimate("from-hole", None, 200, 0.95, seed=2)
    assert start_on_hole.successes == (0,) and start_on_hole.steps == 0  # failed at once: no step taken


def test_statistical_composite_fails_on_holes_inside_the_target(gym_backend):
    hlm = build_hlm(gym_backend.spec)
    meta = MetaPolicy.deterministic(hlm, {hlm.initial: "walk"})
    n = 2000
    comp = gym_backend.composite_rollouts(hlm, meta, {}, n, seed=3)
    assert comp.rollouts == n
    assert_covers(comp.successes, n, TRUTH, OLD)


def test_subsystem_env_steps_against_frozenlake(gym_backend):
    """Step by step against FrozenLake itself: a hole inside the target box fails, the rest of the box exits,
    the holes outside it fail (FrozenLake terminates there).  That an exit state where FrozenLake terminates
    (its goal) is a success is checked in tests/test_statistical.py (here 15 is only reached through 14)."""
    from vcrl.envs.statistical import policy_env

    env, _ = policy_env(gym_backend.system, "walk")
    ref = frozen_lake()
    rng = np.random.default_rng(0)
    seen: dict[str, set] = {"failure": set(), "exit": set(), "timeout": set()}
    for ep in range(300):
        env.reset(seed=ep)
        ref.reset(seed=ep)
        while True:
            a = int(rng.integers(4))
            obs, r, term, trunc, info = env.step(a)
            ref_obs, _, ref_term, _, _ = ref.step(a)
            assert obs == ref_obs
            if ref_obs in HOLES:
                assert (r, term, info["vcrl_outcome"]) == (0.0, True, "failure"), ref_obs
            elif ref_obs in EXIT:
                assert (r, term, info["vcrl_outcome"], info["vcrl_region"]) == (1.0, True, "exit", "goal")
            else:
                assert not ref_term and r == 0.0
            if term or trunc:
                seen[info["vcrl_outcome"]].add(int(obs))
                break
    assert seen["failure"] == HOLES and seen["exit"] == {13, 14}


def test_a_reset_onto_a_failure_state_ends_the_episode_without_a_step(gym_backend):
    from vcrl.envs.statistical import policy_env

    env, inner = policy_env(gym_backend.system, "from-hole")
    obs, info = env.reset(seed=0)
    assert obs == 11 and info == {"vcrl_outcome": "failure"}  # old: {"vcrl_outcome": "exit", ...}
    obs, r, term, trunc, info = env.step(2)
    assert (obs, r, term, trunc, info["vcrl_outcome"]) == (11, 0.0, True, False, "failure")
    assert inner.unwrapped.lastaction is None  # FrozenLake was not stepped


# -- tabular models (toy-text): exact, sigma*, Monte Carlo, JAX env, model-based learner ---------------------


REGIONS = {"start": {"states": [0]}, "goal": {"states": sorted(EXIT)}, "holes": {"states": sorted(HOLES)}}


def toy_text_file(tmp_path, **changes):
    data = {
        "name": "frozen-model-overlap",
        "env": {"id": "FrozenLake-v1", "kwargs": {"map_name": "4x4", "is_slippery": True}},
        "model": "toy-text",
        "delta": 0.5,
        "horizon": HORIZON,
        "initial": "start",
        "target": "goal",
        "failure": "holes",
        "regions": REGIONS,
        "subsystems": [{"name": "walk", "entry": "start", "exit": "goal"}],
    }
    data.update(changes)
    return write_yaml(tmp_path / "frozen-model.yaml", data)


@pytest.fixture(scope="module")
def toy_text(tmp_path_factory):
    return load_system(toy_text_file(tmp_path_factory.mktemp("toy")))


def uniform_table(mdp) -> np.ndarray:
    return np.full((mdp.n_states, mdp.n_actions), 1.0 / mdp.n_actions)


def test_exact_verification_of_a_toy_text_exit_that_overlaps_the_failure_region(toy_text):
    from vcrl.verify import (
        composite_success,
        optimal_subsystem_success,
        optimal_subtask_success,
        subsystem_success,
        subtask_success,
    )

    mdp, spec = toy_text.mdp, toy_text.spec
    truth = success_values(EXIT, HOLES, HORIZON)
    best = success_values(EXIT, HOLES, HORIZON, policy="max")
    walk = spec.subsystem("walk")
    assert subsystem_success(mdp, walk, uniform_table(mdp)).infimum == pytest.approx(truth[0], abs=1e-12)
    sigma = subtask_success(mdp, uniform_table(mdp), range(16), EXIT, HORIZON).as_dict()
    np.testing.assert_allclose([sigma[s] for s in range(16)], truth, rtol=0, atol=1e-12)
    assert sigma[11] == 0.0 and sigma[13] == 1.0  # a hole in the exit set fails at once; 13 exits at once
    assert abs(sigma[0] - OLD) > 0.1  # the exit-first value is far off
    star = optimal_subtask_success(mdp, range(16), EXIT, HORIZON).as_dict()
    np.testing.assert_allclose([star[s] for s in range(16)], best, rtol=0, atol=1e-12)
    assert optimal_subsystem_success(mdp, walk).infimum == pytest.approx(best[0], abs=1e-12)
    assert star[0] < success_values(EXIT, HOLES, HORIZON, policy="max", failure_wins=False)[0] - 0.1
    hlm = build_hlm(spec)
    meta = MetaPolicy.deterministic(hlm, {hlm.initial: "walk"})
    assert composite_success(mdp, spec, meta, {"walk": uniform_table(mdp)}) == pytest.approx(truth[0], abs=1e-12)


def test_tabular_monte_carlo_fails_on_holes_inside_the_exit_set(toy_text):
    from vcrl.verify import simulate_composite, simulate_subtask

    mdp, spec = toy_text.mdp, toy_text.spec
    n = 2000
    succ, _ = simulate_subtask(mdp, uniform_table(mdp), [0, 11, 13], EXIT, HORIZON, n, np.random.default_rng(0))
    assert_covers(int(succ[0]), n, TRUTH, OLD)
    assert succ[1] == 0 and succ[2] == n  # started on a hole of the exit set: fails; on 13: exits at once
    hlm = build_hlm(spec)
    meta = MetaPolicy.deterministic(hlm, {hlm.initial: "walk"})
    wins, _ = simulate_composite(mdp, hlm, meta, {"walk": uniform_table(mdp)}, n, np.random.default_rng(1))
    assert_covers(wins, n, TRUTH, OLD)


def test_an_initial_failure_state_in_the_target_fails_exact_and_simulated(toy_text):
    """A spec written in Python (system files refuse it) whose initial state is hole 11, inside the target:
    the old composite gave 1.0 (an initial target state succeeded at once), exactly and by simulation."""
    from vcrl.verify import composite_success, simulate_composite
    from vcrl.verify.dtmc import induced_dtmc

    mdp = toy_text.mdp
    spec = Spec(Task(11, EXIT, 0.5), (Subsystem("walk", EXIT | {0}, EXIT, HORIZON),))
    hlm = build_hlm(spec)
    meta = MetaPolicy.deterministic(hlm, {})
    assert hlm.initial == hlm.goal  # the HLM alone cannot tell: the model's lava decides
    assert composite_success(mdp, spec, meta, {"walk": uniform_table(mdp)}) == 0.0
    assert simulate_composite(mdp, hlm, meta, {"walk": uniform_table(mdp)}, 50, np.random.default_rng(0))[0] == 0
    chain = induced_dtmc(mdp, spec, meta, {"walk": uniform_table(mdp)})  # the chain Storm is given
    assert chain.initial != chain.goal and chain.reach_probability()[chain.initial] == 0.0
    # the control: the same initial state off lava succeeds at once
    spec13 = Spec(Task(13, EXIT, 0.5), (Subsystem("walk", EXIT | {0}, EXIT, HORIZON),))
    assert composite_success(mdp, spec13, MetaPolicy.deterministic(build_hlm(spec13), {}), {}) == 1.0


def test_tabular_jax_rollouts_fail_on_holes_inside_the_exit_set(toy_text):
    """vcrl's JAX PPO rollouts (`rollout_counts` on `vcrl.envs.tabular_jax`) with all-zero network parameters:
    logits 0, the uniform policy."""
    import jax
    import jax.numpy as jnp

    from vcrl.backends.tabular import TabularPPOTrainer
    from vcrl.envs import tabular_jax as tj

    mdp, spec = toy_text.mdp, toy_text.spec
    trainer = TabularPPOTrainer(mdp, spec, {})
    state = trainer.algo.init(trainer.env_params["walk"], 0)
    state = state._replace(params=jax.tree.map(jnp.zeros_like, state.params))
    np.testing.assert_allclose(trainer.table("walk", state), 0.25, rtol=0, atol=1e-7)  # uniform indeed
    n = 2000
    succ, _ = trainer.rollouts("walk", state, np.array([0, 11]), n, HORIZON, seed=0)
    assert_covers(int(succ[0]), n, TRUTH, OLD)
    assert succ[1] == 0  # started on a hole of the exit set
    # every step into the box: reward 1 and termination off the holes, termination without reward on them
    params = trainer.env_params["walk"]
    keys = jax.random.split(jax.random.PRNGKey(1), 64)
    step = jax.jit(jax.vmap(lambda k, s, a: tj.step(k, tj.start(s, params), a, params), in_axes=(0, None, None)))
    for s in range(mdp.n_states):
        for a in range(mdp.n_actions):
            out = step(keys, s, a)
            nxt, reward, term = (np.asarray(x) for x in (out.obs, out.reward, out.terminated))
            want = np.isin(nxt, sorted(EXIT - HOLES))
            assert np.array_equal(reward == 1.0, want), (s, a)
            assert np.array_equal(term, want | np.isin(nxt, sorted(HOLES))), (s, a)


def test_model_based_episodes_count_holes_inside_the_exit_set_as_failures(toy_text):
    from vcrl.backends.model_based import ModelBasedTrainer, TabularEpisodes

    mdp, spec = toy_text.mdp, toy_text.spec
    S = mdp.n_states
    episodes = TabularEpisodes(mdp, [0], EXIT)
    rng = np.random.default_rng(0)
    states = np.repeat(np.arange(S), 4 * 50)
    actions = np.tile(np.repeat(np.arange(4), 50), S)
    nxt, won, lost = episodes.step(states, actions, rng)
    assert np.array_equal(won, np.isin(nxt, sorted(EXIT - HOLES)))
    assert np.array_equal(lost, np.isin(nxt, sorted(HOLES)))
    assert np.isin(nxt, sorted(BOX_HOLES)).any()  # the overlap is really stepped into
    # what the learner records: a hole of the box is a failure outcome (S + 1), never a success (S)
    trainer = ModelBasedTrainer(mdp, spec, {"batch": 8})  # replanning often: it explores the whole lake
    learned = trainer.train("walk", None, 8192, seed=0)
    P = frozen_lake().unwrapped.P
    reached = {}
    for pair, outcome in zip(learned.pairs, learned.outcomes):
        s, a = divmod(int(pair), mdp.n_actions)
        reached.setdefault(int(outcome), set()).update(t for p, t, *_ in P[s][a] if p > 0)
    assert set(reached) >= {S, S + 1}
    assert not set(reached) & EXIT and not set(reached) & HOLES  # exits and holes are recorded as outcomes
    assert all(ts & (EXIT - HOLES) for o, ts in reached.items() if o == S)
    assert all(ts & HOLES for o, ts in reached.items() if o == S + 1)
    box_hole_pairs = {int(p) for p, o in zip(learned.pairs, learned.outcomes) if o == S + 1}
    assert any({t for p, t, *_ in P[q // 4][q % 4] if p > 0} & BOX_HOLES for q in box_hole_pairs)


@pytest.mark.parametrize(
    "changes, message",
    [
        (
            {
                "initial": "on-hole",
                "regions": {"on-hole": {"states": [11]}, "starts": {"states": [0, *sorted(EXIT)]}},
                "subsystems": [{"name": "walk", "entry": "starts", "exit": "goal"}],
            },
            "the initial state 11 is a failure state",
        ),
        (
            {
                "regions": {"bad": {"states": [5, 7]}},
                "subsystems": [
                    {"name": "walk", "entry": "start", "exit": "goal"},
                    {"name": "die", "entry": "start", "exit": "bad"},
                ],
            },
            "subsystem 'die': every exit state is a failure state",
        ),
    ],
)
def test_system_files_refuse_overlaps_that_cannot_succeed(tmp_path, changes, message):
    changes = dict(changes)
    regions = {**REGIONS, **changes.pop("regions")}
    path = toy_text_file(tmp_path, regions=regions, **changes)
    with pytest.raises(SystemFileError, match=message) as err:
        load_system(path)
    assert "\n" not in str(err.value)
    rc, _, err_text = main_inprocess("run", path, "--out", tmp_path / "run")
    assert rc == 2 and message in err_text and len(err_text.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()


def test_a_statistical_system_refuses_an_initial_state_in_the_failure_region(tmp_path):
    """The initial region both the target and the failure region: failure wins, so the task can never succeed.
    Before, the run ended `satisfied` ("every requirement is met") with a guarantee of 0 and 0 of 300 empirical
    successes, and verify passed it."""
    data = {
        "name": "start-fails",
        "env": {"id": "FrozenLake-v1", "kwargs": {"map_name": "4x4"}, "seed": 0},
        "initial": "start",
        "target": "start",
        "failure": "bad",
        "set_state": "unwrapped.s",
        "regions": {
            "start": {"box": {"low": [0], "high": [0]}, "reset": "env"},
            "bad": {"box": {"low": [0], "high": [0]}},
        },
        "subsystems": [{"name": "stay", "entry": "start", "exit": "start"}],
    }
    path = write_yaml(tmp_path / "start-fails.yaml", data)
    with pytest.raises(SystemFileError, match="the initial state lies in the failure region 'bad'") as err:
        load_system(path)
    assert "\n" not in str(err.value)


# -- layouts: the tabular model, the JAX env and the MiniGrid env with lava in the exit set -----------------

ONE_ROOM = REPO / "tests" / "data" / "one-room.yaml"  # a start row above a row of lava, the goal at its end


@pytest.fixture(scope="module")
def room():
    """The layout, and an exit set holding its goal and every lava state (a layout file refuses lava in an
    exit set at load; these checks are on the run-time rule)."""
    from vcrl.envs.layout import LAVA, load_layout

    lay = load_layout(ONE_ROOM)
    lava = frozenset(s for s in lay.states if lay.cells[s[0], s[1]] == LAVA)
    assert lava
    return lay, lava, lay.target | lava


def layout_values(lay, exit_states, lava, horizon: int, failure_wins: bool = True) -> dict:
    """V_horizon(s) under the uniform policy: the layout's own moves and slip, written here."""
    from vcrl.envs.tabular import move, slip_matrix

    states = list(lay.states)
    executed = np.full(3, 1 / 3) @ slip_matrix(lay.slip, lay.convention)  # P(action b happens)
    first, second = ((lava, 0.0), (exit_states, 1.0)) if failure_wins else ((exit_states, 1.0), (lava, 0.0))

    def fixed(s):
        return first[1] if s in first[0] else second[1] if s in second[0] else None

    v = {s: fixed(s) or 0.0 for s in states}
    for _ in range(horizon):
        v = {
            s: fixed(s) if fixed(s) is not None else sum(executed[b] * v[move(lay, s, b)] for b in range(3))
            for s in states
        }
    return {s: fixed(s) if fixed(s) is not None else v[s] for s in states}


def test_layout_tabular_model_with_lava_in_the_exit_set(room):
    from vcrl.envs.tabular import tabular_model
    from vcrl.verify import simulate_subtask, subtask_success

    lay, lava, exit_states = room
    mdp = tabular_model(lay)
    horizon = 8
    truth = layout_values(lay, exit_states, lava, horizon)
    old = layout_values(lay, exit_states, lava, horizon, failure_wins=False)
    got = subtask_success(mdp, uniform_table(mdp), mdp.states, exit_states, horizon).as_dict()
    s0 = tuple(lay.initial_state)
    assert all(abs(got[s] - truth[s]) < 1e-12 for s in mdp.states)
    assert all(got[s] == 0.0 for s in lava)
    assert old[s0] - truth[s0] > 0.1  # the negative control: lava counted as an exit would be far above
    n = 2000
    succ, _ = simulate_subtask(
        mdp, uniform_table(mdp), [s0, min(lava)], exit_states, horizon, n, np.random.default_rng(0)
    )
    assert_covers(int(succ[0]), n, truth[s0], old[s0])
    assert succ[1] == 0


def test_layout_jax_and_minigrid_steps_with_lava_in_the_exit_set(room):
    """Every state and executed action: success exactly on stepping into the exit set off lava, termination on
    the exit set or lava, in the JAX env (`vcrl.envs.jax_env`) and the MiniGrid env (`LabyrinthEnv`)."""
    import jax.numpy as jnp

    from vcrl.envs import jax_env as je
    from vcrl.envs.minigrid_env import LabyrinthEnv
    from vcrl.envs.tabular import move

    lay, lava, exit_states = room
    params = je.make_params(lay, "go")
    mask = np.asarray(params.exit_mask).copy()
    for x, y, d in lava:
        mask[x, y, d] = True
    params = replace(params, exit_mask=jnp.asarray(mask))
    env = LabyrinthEnv(lay, "go")
    env.exit_set = exit_states
    env.reset(seed=0)
    into_lava = 0
    for s in lay.states:
        for b in range(3):
            nxt = move(lay, s, b)
            success, terminated = nxt in exit_states and nxt not in lava, nxt in exit_states or nxt in lava
            into_lava += s not in lava and nxt in lava
            out = je.step_executed(je.EnvState(*map(jnp.int32, s), jnp.int32(0)), jnp.int32(b), params)
            assert tuple(np.asarray(out.obs).tolist()) == nxt
            assert (float(out.reward), bool(out.terminated)) == (float(success), terminated), (s, b)
            env.set_state(s)
            env.step_count = 0
            _, r, term, _, info = env.step_executed(b)
            assert info["state"] == nxt and (r, term) == (float(success), terminated), (s, b)
    assert into_lava > 0


# -- the continuous labyrinth: lava against the exit disc -------------------------------------------------


def test_ball_lava_beats_the_exit_disc():
    """A decision whose last physics step rests inside the exit disc fails if any physics step, the last
    included, puts the centre on lava (NumPy judge and the MJX env's JAX judge); off lava it exits."""
    import jax.numpy as jnp

    from vcrl.envs.ball import Reward, load_ball
    from vcrl.envs.ball_mjx import jnp_rules
    from vcrl.envs.ball_sim import judge, outcome

    lab = replace(load_ball("labyrinth-continuous"), reward=Reward(progress=0.0))  # no path-length tables
    s = lab.physics.cell
    mask = lab.lava_mask
    j, i = next((j, i) for j, i in np.argwhere(mask) if j > 0 and not mask[j - 1, i])
    lava_xy = np.array([(i + 0.5) * s, -(j + 0.5) * s])  # the centre of a lava cell
    above = lava_xy + np.array([0.0, s])  # the centre of the cell north of it (row j - 1), not lava
    assert lab.in_lava(lava_xy[None])[0] and not lab.in_lava(above[None])[0]
    still = np.zeros((1, 3, 2))
    cases = {  # (trajectory of three physics steps, exit point, outcome)
        "clips lava, ends in the disc": (np.stack([above, lava_xy, above])[None], above, -1),
        "ends on lava inside the disc": (np.stack([above, above, lava_xy])[None], lava_xy, -1),
        "off lava, ends in the disc": (np.stack([above, above, above])[None], above, 1),
    }
    _, jjudge = jnp_rules(lab)
    for name, (pos_k, exit_point, want) in cases.items():
        pos0 = pos_k[:, 0]
        assert outcome(lab, pos_k, still, exit_point)[0] == want, name
        assert judge(lab, pos0, still[:, 0], pos_k, still, exit_point)[0][0] == want, name
        o, _ = jjudge(*(jnp.asarray(v, jnp.float32) for v in (pos0[0], still[0, 0], pos_k[0], still[0], exit_point)))
        assert int(o) == want, name
    # a room's local model guards its edge and closed doors: the guard fails like lava, inside the disc too
    x, y = above
    guarded = replace(lab, guards=((x - 0.1, y - 0.1, x + 0.1, y + 0.1),))
    pos_k, exit_point, _ = cases["off lava, ends in the disc"]
    assert outcome(guarded, pos_k, still, exit_point)[0] == -1
