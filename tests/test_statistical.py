"""Statistical systems: regions on any Gymnasium environment, SB3 in the real env, end-to-end certificates.

Oracles independent of the code under test:
- region geometry against brute-force membership of sampled points (hypothesis);
- the subsystem wrapper against MiniGrid's and FrozenLake's own `step`;
- rollout frequencies against the uniform policy's success computed here by
  backward induction on FrozenLake's `env.unwrapped.P` (not vcrl's verifier);
- coverage of the end-to-end Clopper-Pearson bound where the truth is known,
  with a negative control (the point estimate as a "bound") that must fail.
"""

from __future__ import annotations

import json

import gymnasium
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from reach_oracle import toy_text_reach
from test_icrl_common import REPO, main_inprocess, write_yaml

from vcrl.envs import regions as rg
from vcrl.envs.system import SystemFileError, load_system

DYNAMIC = REPO / "examples" / "dynamic-obstacles.yaml"
DYNAMIC_CONFIG = REPO / "examples" / "dynamic-obstacles-config.yaml"

# -- regions -------------------------------------------------------------------------------------------

coord = st.floats(-5, 5, allow_nan=False)


@st.composite
def boxes(draw):
    a, b = draw(coord), draw(coord)
    c, d = draw(coord), draw(coord)
    return rg.box([min(a, b), min(c, d)], [max(a, b), max(c, d)])


@st.composite
def discs(draw):
    return rg.disc([draw(coord), draw(coord)], draw(st.floats(0.01, 3)))


@settings(max_examples=150, deadline=None)
@given(a=st.one_of(boxes(), discs()), b=st.one_of(boxes(), discs()), seed=st.integers(0, 2**16))
def test_overlaps_agrees_with_sampled_membership(a, b, seed):
    """Disjoint by geometry: no sampled point of either region lies in the other.  Overlapping: a witness
    point built here from the two shapes lies in both (distances checked directly, to 1e-9)."""
    rng = np.random.default_rng(seed)
    pts_a = [a.sample(rng) for _ in range(300)]
    assert all(a.contains(p) for p in pts_a)  # samples lie in their region
    if not rg.overlaps(a, b):
        assert not any(b.contains(p) for p in pts_a)
    else:
        w = _witness(a, b)
        assert _distance(a, w) <= 1e-9 and _distance(b, w) <= 1e-9, (a, b, w)
    assert rg.overlaps(a, b) == rg.overlaps(b, a)


def _distance(r, p) -> float:
    """How far p lies outside region r (0 inside)."""
    p = np.asarray(p, float)
    if isinstance(r, rg.BoxRegion):
        return float(np.linalg.norm(p - np.clip(p, r.low, r.high)))
    return max(0.0, float(np.linalg.norm(p - np.asarray(r.center))) - r.radius)


def _witness(a, b) -> np.ndarray:
    """A point in both regions when they meet: boxes, the corner max(lows); a disc and a box, the box's point
    nearest the centre; two discs, the point at distance r_a from a's centre towards b's."""
    if isinstance(a, rg.BoxRegion) and isinstance(b, rg.BoxRegion):
        return np.maximum(a.low, b.low)
    if isinstance(a, rg.DiscRegion) and isinstance(b, rg.DiscRegion):
        ca, cb = np.asarray(a.center), np.asarray(b.center)
        d = np.linalg.norm(cb - ca)
        return ca if d == 0 else ca + (cb - ca) * min(1.0, a.radius / d)
    box, disc = (a, b) if isinstance(a, rg.BoxRegion) else (b, a)
    return np.clip(disc.center, box.low, box.high)


def test_disc_sampling_is_uniform():
    """Uniform in the disc: the fraction within half the radius is 1/4."""
    d = rg.disc([1.0, -2.0], 2.0)
    rng = np.random.default_rng(0)
    r = np.array([np.linalg.norm(d.sample(rng) - np.array(d.center)) for _ in range(20_000)])
    assert r.max() <= 2.0
    assert abs((r <= 1.0).mean() - 0.25) < 0.015


def test_region_bad_input():
    with pytest.raises(rg.RegionError, match="radius"):
        rg.disc([0, 0], 0)
    with pytest.raises(rg.RegionError, match="low must not exceed high"):
        rg.box([1, 0], [0, 1])
    with pytest.raises(rg.RegionError, match="cell"):
        rg.cells([[1, 2, 3]])
    assert rg.overlaps(rg.cells([[1, 1]]), rg.PredicateRegion("m:f", lambda s: True)) is None


# -- FrozenLake as a statistical system: the truth is computed here from env.unwrapped.P ----------------


def frozen_system(tmp_path, **extra):
    data = {
        "name": "frozen-stat",
        "env": {"id": "FrozenLake-v1", "kwargs": {"map_name": "4x4", "is_slippery": True}, "seed": 0},
        "delta": 0.5,
        "initial": "start",
        "target": "goal",
        "set_state": "unwrapped.s",
        "regions": {
            "start": {"box": {"low": [0], "high": [0]}, "reset": "env"},
            "mid": {"box": {"low": [9], "high": [9]}},
            "goal": {"box": {"low": [15], "high": [15]}},
        },
        "subsystems": [
            {"name": "to-mid", "entry": "start", "exit": "mid", "horizon": 30},
            {"name": "to-goal", "entry": "mid", "exit": "goal", "horizon": 10},
        ],
        **extra,
    }
    return write_yaml(tmp_path / "frozen.yaml", data)


def uniform_reach(start: int, goal: int, horizon: int) -> float:
    """P(the uniform policy reaches `goal` from `start` within `horizon` steps), backward induction on P."""
    return toy_text_reach(
        gymnasium.make("FrozenLake-v1", map_name="4x4", is_slippery=True), start, goal, horizon, "uniform"
    )


@pytest.fixture(scope="module")
def frozen_backend(tmp_path_factory):
    from vcrl.backends.gymenv import GymBackend

    system = load_system(frozen_system(tmp_path_factory.mktemp("frozen")))
    return GymBackend(system, "PPO", {"n_envs": 2, "n_steps": 32})


def test_estimate_matches_the_uniform_policy_truth(frozen_backend):
    """An untrained policy acts uniformly: the rollout frequency lies in a 99.9% interval of the truth."""
    for name, start, goal, horizon in (("to-mid", 0, 9, 30), ("to-goal", 9, 15, 10)):
        truth = uniform_reach(start, goal, horizon)
        est = frozen_backend.estimate(name, None, 2000, 0.95, seed=1)
        sd = np.sqrt(truth * (1 - truth) / est.rollouts)
        assert abs(est.mean - truth) < 3.3 * sd + 1e-9, (name, est.mean, truth)
        assert est == frozen_backend.estimate(name, None, 2000, 0.95, seed=1)  # seeded


def composite_truth() -> float:
    """The composition to-mid then to-goal under uniform policies: reach 9 within 30, then 15 within 10
    (a run of to-mid ends on first entering 9, so the two stages multiply)."""
    return uniform_reach(0, 9, 30) * uniform_reach(9, 15, 10)


def test_composite_end_to_end_bound_covers_the_truth(frozen_backend):
    """Coverage: 60 independent end-to-end certificates at confidence 0.9 on the composed system; the
    number above the truth is within the binomial(60, 0.1) 99.9% quantile.  Negative control: the point
    estimate used as a bound exceeds the truth about half the time, and must fail the same check."""
    from scipy.stats import binom

    from vcrl.hlm.model import build_hlm
    from vcrl.hlm.planning import MetaPolicy
    from vcrl.verify.estimate import clopper_pearson_lower

    spec = frozen_backend.spec
    hlm = build_hlm(spec)
    meta = MetaPolicy.deterministic(hlm, {hlm.initial: "to-mid", hlm.class_of("mid"): "to-goal"})
    truth = composite_truth()
    runs, n = 60, 80
    above, naive_above = 0, 0
    for r in range(runs):
        comp = frozen_backend.composite_rollouts(hlm, meta, {}, n, seed=1000 + r)
        assert comp.rollouts == n and comp.steps > 0
        above += clopper_pearson_lower(comp.successes, n, 0.9) > truth
        naive_above += comp.successes / n > truth
    limit = binom.ppf(0.999, runs, 0.1)
    assert above <= limit, (above, limit)
    assert naive_above > limit, "the negative control must fail: a point estimate is not a bound"


def test_subsystem_env_semantics_against_frozenlake(frozen_backend):
    """Exit, failure (a hole ends FrozenLake's episode) and timeout, step by step against the env itself."""
    from vcrl.envs.statistical import policy_env

    env, inner = policy_env(frozen_backend.system, "to-goal")
    obs, info = env.reset(seed=3, options={"vcrl_region": "mid"})
    assert obs == 9 and info == {}
    ref = gymnasium.make("FrozenLake-v1", map_name="4x4", is_slippery=True)
    rng = np.random.default_rng(0)
    outcomes = set()
    for ep in range(200):
        obs, _ = env.reset(seed=ep)
        ref.reset(seed=ep)
        ref.unwrapped.s = 9
        t = 0
        while True:
            a = int(rng.integers(4))
            obs, r, term, trunc, info = env.step(a)
            ref_obs, _, ref_term, _, _ = ref.step(a)
            t += 1
            assert obs == ref_obs  # the same dynamics, the same random stream
            if obs == 15:
                assert (r, term, info["vcrl_outcome"]) == (1.0, True, "exit")
            elif ref_term:
                assert (r, term, info["vcrl_outcome"]) == (0.0, True, "failure")
            elif t >= 10:
                assert (trunc, info["vcrl_outcome"]) == (True, "timeout")
            if term or trunc:
                outcomes.add(info["vcrl_outcome"])
                break
    assert outcomes == {"exit", "failure", "timeout"}


# -- MiniGrid Dynamic Obstacles: the worked example's environment ------------------------------------------


def test_dynamic_obstacles_system_loads_with_region_names():
    system = load_system(DYNAMIC)
    assert not system.exact and system.mdp is None
    assert system.spec.task.initial_state == "start" and system.spec.task.target == {"goal"}
    assert {c.name: (set(c.entry), set(c.exit)) for c in system.spec.subsystems} == {
        "start-ne": ({"start"}, {"north-east"}),
        "ne-goal": ({"north-east"}, {"goal"}),
        "start-sw": ({"start"}, {"south-west"}),
        "sw-goal": ({"south-west"}, {"goal"}),
    }


def test_dynamic_obstacles_entry_and_collision_against_minigrid():
    """Sampled entries put the agent on the region's cell; walking into a wall fails, as MiniGrid says."""
    from vcrl.envs.statistical import policy_env

    system = load_system(DYNAMIC)
    env, inner = policy_env(system, "ne-goal")
    dirs = set()
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        u = inner.unwrapped
        assert tuple(u.agent_pos) == (3, 1) and env.observation_space.contains(obs)
        dirs.add(int(u.agent_dir))
        assert u.grid.get(3, 1) is None  # never on an obstacle
    assert dirs == {0, 1, 2, 3}  # the direction is sampled
    # face the east wall from (3, 1) and walk forward: MiniGrid's Dynamic Obstacles ends the episode
    env.reset(seed=0)
    inner.unwrapped.agent_dir = 0
    _, r, term, _, info = env.step(inner.unwrapped.actions.forward)
    assert (r, term, info["vcrl_outcome"]) == (0.0, True, "failure")


# -- bad input: one line, exit 2 ------------------------------------------------------------------------


def _dynamic(tmp_path, **changes):
    import yaml

    data = yaml.safe_load(DYNAMIC.read_text())
    for k, v in changes.items():
        if k == "regions":
            data["regions"].update(v)
        else:
            data[k] = v
    return write_yaml(tmp_path / "bad.yaml", data)


def raising_predicate(state):
    raise ZeroDivisionError("boom")


def raising_state(env, obs):
    raise ZeroDivisionError("boom")


def inside_east(state):
    return tuple(state[:2]) == (3.0, 1.0)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"env": {"id": "MiniGrid-Dynamic-Obstacles-5x5-v9"}}, "is not registered with Gymnasium"),
        (
            {"regions": {"north-east": {"cells": [[3, 1]], "reset": "env"}}},
            "entry region 'north-east' of subsystem 'ne-goal'",
        ),
        (
            {"regions": {"north-east": {"predicate": "test_statistical:raising_predicate"}}},
            "predicate 'test_statistical:raising_predicate' raised ZeroDivisionError",
        ),
        ({"regions": {"north-east": {"cells": [[3, 1], [3, 3]]}}}, "overlaps the target"),
        ({"regions": {"south-west": {"cells": [[1, 3], [3, 1]]}}}, "not composable"),
        ({"observation": ["minigrid.wrappers:NoSuchWrapper"]}, "observation wrapper 0"),
        ({"regions": {"north-east": {"disc": {"center": [3, 1], "radius": -1}}}}, "radius must be a positive"),
        ({"state": "observation"}, "not a vector"),
        ({"state": "test_statistical:raising_state"}, "the state function raised ZeroDivisionError"),
        (
            {"regions": {"north-east": {"cells": [[3, 1]], "reset": {"options": {"cell": [3, 1]}}}}},
            "entry region 'north-east' of subsystem 'ne-goal': the environment cannot be reset into it",
        ),
    ],
)
def test_bad_statistical_system_files(tmp_path, changes, message):
    path = _dynamic(tmp_path, **changes)
    with pytest.raises(SystemFileError) as err:
        load_system(path)
    text = str(err.value)
    assert message in text and "\n" not in text, text
    rc, out, err_text = main_inprocess("run", path, "--out", tmp_path / "run")
    assert rc == 2 and message in err_text and len(err_text.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()


def test_a_predicate_that_raises_in_an_exit_region_names_the_subsystem(tmp_path):
    path = _dynamic(
        tmp_path,
        regions={"north-east": {"predicate": "test_statistical:inside_east"}},
        subsystems=[
            {"name": "start-ne", "entry": "start", "exit": "north-east"},
            {"name": "ne-goal", "entry": "north-east", "exit": "goal"},
        ],
    )
    with pytest.raises(SystemFileError, match="predicate region"):
        load_system(path)  # a predicate entry region cannot be sampled: it needs a reset function
    path = _dynamic(tmp_path, regions={"goal": {"predicate": "test_statistical:raising_predicate"}})
    with pytest.raises(SystemFileError, match="subsystem '(ne|sw)-goal': predicate") as err:
        load_system(path)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--trainer", "ppo"], "has no model: its subsystems train in the real environment with sb3:ALGORITHM"),
        (["--trainer", "optimal"], "sb3:ALGORITHM"),
        (["--observation", "pixels"], "env observation must be index"),
    ],
)
def test_statistical_systems_refuse_model_trainers(tmp_path, args, message):
    rc, _, err = main_inprocess("run", DYNAMIC, "--out", tmp_path / "run", *args)
    assert rc == 2 and message in err and len(err.strip().splitlines()) == 1


def test_statistical_system_refuses_the_exact_estimator(tmp_path):
    cfg = write_yaml(tmp_path / "c.yaml", {"loop": {"estimator": "exact"}})
    rc, _, err = main_inprocess("run", DYNAMIC, "--config", cfg, "--out", tmp_path / "run")
    assert rc == 2 and "estimator must be rollouts" in err


# -- end to end: vcrl run on the worked example, a small budget, no mocks -----------------------------------


def test_dynamic_obstacles_runs_end_to_end(tmp_path):
    """The real MiniGrid env, SB3 PPO, rollout estimates and the record: a small budget ends before a
    certificate, and the summary says what the guarantee is (none) and which policy ran."""
    cfg = write_yaml(
        tmp_path / "c.yaml",
        {
            "loop": {"n_train": 1024, "n_max": 2048, "budget": 3072, "rollouts": 40, "estimate_rollouts": 40},
            "sb3": {"n_envs": 2, "n_steps": 128},
        },
    )
    out = tmp_path / "run"
    rc, stdout, err = main_inprocess("run", DYNAMIC, "--config", cfg, "--out", out, "--json", "--no-report")
    assert rc == 0, err
    summary = json.loads(stdout)
    assert summary["status"] in ("budget_exhausted", "infeasible")
    assert summary["total_steps"] == 3072
    assert {k: summary["policy"][k] for k in ("trainer", "kind")} == {"trainer": "sb3:PPO", "kind": "sampling"}
    assert "real environment" in summary["policy"]["executed"]
    assert summary["exact_success"] is None and summary["confidence"] == 0.95
    assert summary["guarantee"].startswith("no statistical guarantee")
    config = (out / "config.yaml").read_text()
    assert "kind: system" in config and "estimator: rollouts" in config
    policies = sorted(p.name for p in (out / "policies").iterdir())
    assert policies and all(p.endswith((".json", ".zip")) for p in policies)
    rc, verify_out, err = main_inprocess("verify", out, "--rollouts", "20", "--json")
    assert rc == 0, err
    checked = json.loads(verify_out)
    assert set(checked["subsystems"]) == {"start-ne", "ne-goal", "start-sw", "sw-goal"}


# -- continuous states and Box actions: MountainCarContinuous, regions as boxes ---------------------------


def test_box_regions_and_box_actions_on_mountain_car(tmp_path):
    """Classic control: the observation is the state, sampled entries are written to `unwrapped.state`, the
    initial region is the env's own reset distribution (checked), and SB3's Box-action policy acts."""
    from vcrl.backends.gymenv import GymBackend
    from vcrl.envs.statistical import policy_env

    path = write_yaml(
        tmp_path / "car.yaml",
        {
            "env": {"id": "MountainCarContinuous-v0"},
            "delta": 0.5,
            "initial": "valley",
            "target": "top",
            "set_state": "unwrapped.state",
            "regions": {
                "valley": {"box": {"low": [-0.6, 0.0], "high": [-0.4, 0.0]}, "reset": "env"},
                "left": {"box": {"low": [-1.2, -0.07], "high": [-0.9, 0.0]}},
                "top": {"box": {"low": [0.45, -0.07], "high": [0.6, 0.07]}},
            },
            "subsystems": [
                {"name": "swing", "entry": "valley", "exit": "left", "horizon": 200},
                {"name": "climb", "entry": "left", "exit": "top", "horizon": 200},
            ],
        },
    )
    system = load_system(path)
    env, inner = policy_env(system, "climb")
    for seed in range(10):
        obs, _ = env.reset(seed=seed)
        assert system.task.regions["left"].contains(obs)
        assert np.allclose(inner.unwrapped.state, obs, atol=1e-6)
    backend = GymBackend(system, "PPO", {"n_envs": 2, "n_steps": 64})
    backend.check()
    state = backend.train("climb", None, 128, seed=0)
    est = backend.estimate("climb", state, 8, 0.95, seed=0)
    assert est.rollouts == 8 and est.steps > 0
    assert est == backend.estimate("climb", state, 8, 0.95, seed=0)  # Box actions are seeded too
    bad = write_yaml(
        tmp_path / "bad.yaml",
        {
            **__import__("yaml").safe_load(path.read_text()),
            "regions": {
                "valley": {"box": {"low": [-0.3, 0.0], "high": [-0.2, 0.0]}, "reset": "env"},
                "left": {"box": {"low": [-1.2, -0.07], "high": [-0.9, 0.0]}},
                "top": {"box": {"low": [0.45, -0.07], "high": [0.6, 0.07]}},
            },
        },
    )
    with pytest.raises(
        SystemFileError, match="entry region 'valley' of subsystem 'swing': the environment cannot be reset into it"
    ):
        load_system(bad)


def test_env_show_names_a_system_file():
    rc, out, err = main_inprocess("env", "show", DYNAMIC)
    assert rc == 2 and out == "" and "is a system file" in err and len(err.strip().splitlines()) == 1
