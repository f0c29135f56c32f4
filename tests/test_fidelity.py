"""The model is not the environment: the fidelity check, rollouts in the real environment, `contradicted`.

Oracles independent of vcrl: Gymnasium's own Taxi (`P`, `decode`) and
FrozenLake `P`; MiniGrid's own `step` from a fresh environment; dynamic
programs written here (by hand, on those); binomial tails by `math.comb`;
Clopper-Pearson bounds from `scipy.stats.beta` directly.  Environments that
depart from `P` are factories in a module written under tmp_path.
"""

from __future__ import annotations

import json
import math
import os
import re

import gymnasium
import numpy as np
import pytest
import yaml
from reach_oracle import toy_text_reach
from test_icrl_common import REPO, main_inprocess, read_summary, run_vcrl, write_yaml

FROZENLAKE = REPO / "examples" / "frozenlake.yaml"
HOLES_8X8 = [19, 29, 35, 41, 42, 46, 49, 52, 54, 59]

# A module of environment factories (on PYTHONPATH through monkeypatch.syspath_prepend)
FACTORIES = '''
import gymnasium
import numpy as np


def frozen(map_name="4x4", is_slippery=True):
    return gymnasium.make("FrozenLake-v1", map_name=map_name, is_slippery=is_slippery)


class Teleport(gymnasium.Wrapper):
    """After `after` steps of an episode, each step sends the agent to state 0 with probability q (outside P)."""

    def __init__(self, env, q, after=0):
        super().__init__(env)
        self.q, self.after, self.t = q, after, 0

    def reset(self, **kw):
        self.t = 0
        return self.env.reset(**kw)

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        self.t += 1
        if self.t > self.after and self.np_random.random() < self.q:
            self.env.unwrapped.s = 0
            return 0, 0.0, False, trunc, info
        return obs, r, term, trunc, info


def teleporting(q=0.1, after=0, map_name="4x4", is_slippery=False):
    return Teleport(frozen(map_name, is_slippery), q, after)


class Sure(gymnasium.Wrapper):
    """Slippery FrozenLake whose intended move happens with probability `p` (P says 1/3), each side (1 - p) / 2."""

    def __init__(self, env, p):
        super().__init__(env)
        self.p = p

    def step(self, action):
        inner = self.env.unwrapped
        outcomes = inner.P[inner.s][action]  # slippery: [(a - 1) % 4, a, (a + 1) % 4], 1/3 each
        k = int(self.np_random.choice(3, p=[(1 - self.p) / 2, self.p, (1 - self.p) / 2]))
        _, s, r, term = outcomes[k]
        inner.s = s
        return int(s), r, term, False, {}


def sure(p=0.8):
    return Sure(frozen("4x4", True), p)


class Ends(gymnasium.Wrapper):
    """Deterministic FrozenLake whose episode also ends on entering state 6 (P does not end it there)."""

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        return obs, r, term or obs == 6, trunc, info


def ending():
    return Ends(frozen("4x4", False))
'''


@pytest.fixture
def factories(tmp_path, monkeypatch):
    """A fresh module name per test (importlib caches modules by name)."""
    name = f"fid_envs_{tmp_path.name.replace('-', '_')}"
    (tmp_path / f"{name}.py").write_text(FACTORIES)
    monkeypatch.syspath_prepend(str(tmp_path))
    return name


def frozen_file(tmp_path, factory: str, kwargs: dict | None = None, name: str = "frozen", **extra):
    """A FrozenLake system file whose env is `factory` (4x4 unless kwargs say 8x8): start 0 to the goal."""
    big = (kwargs or {}).get("map_name") == "8x8"
    data = {
        "name": name,
        "env": {"factory": factory, "kwargs": kwargs or {}},
        "model": "toy-text",
        "delta": 0.05,
        "initial": "start",
        "target": "goal",
        "failure": "holes",
        "regions": {
            "start": {"states": [0]},
            "goal": {"states": [63 if big else 15]},
            "holes": {"states": HOLES_8X8 if big else [5, 7, 11, 12]},
        },
        "subsystems": [{"name": "walk", "entry": "start", "exit": "goal", "horizon": 100}],
        **extra,
    }
    return write_yaml(tmp_path / f"{name}.yaml", data)


def taxi_file(tmp_path, **kwargs):
    """Taxi: from (2, 2) with the passenger at R and destination B, pick up at R, deliver at B."""
    enc = gymnasium.make("Taxi-v4").unwrapped.encode
    data = {
        "name": "taxi",
        "env": {"id": "Taxi-v4", "kwargs": kwargs},
        "model": "toy-text",
        "delta": 0.05,
        "initial": "start",
        "target": "goal",
        "regions": {
            "start": {"states": [enc(2, 2, 0, 3)]},
            "picked": {"states": [enc(0, 0, 4, 3)]},
            "goal": {"states": [enc(4, 3, 3, 3)]},
        },
        "subsystems": [
            {"name": "pickup", "entry": "start", "exit": "picked", "horizon": 50},
            {"name": "deliver", "entry": "picked", "exit": "goal", "horizon": 50},
        ],
    }
    return write_yaml(tmp_path / ("taxi-fickle.yaml" if kwargs else "taxi.yaml"), data)


REFUSED = re.compile(r"env\.step (?:\(.*?\) )?from state (\d+), action (\d+) led to state (\d+)")


def run(path, out, *extra):
    return main_inprocess("run", path, "--trainer", "optimal", "--out", out, "--json", "--no-report", *extra)


# ---------------------------------------------------------------- refusals


def test_fickle_taxi_is_refused_naming_the_pair(tmp_path):
    """Taxi's fickle passenger changes the destination inside `step`, outside P.  Old code: satisfied with
    guaranteed 1.0 and empirical 1.0 (rollouts in the model), where the real environment succeeds about 0.7."""
    out = tmp_path / "run"
    rc, _, err = run(taxi_file(tmp_path, fickle_passenger=True), out)
    assert rc == 2 and err.count("\n") == 1, err
    assert "the model is not the environment" in err and "model: none runs the system statistically" in err
    s, a, t = map(int, REFUSED.search(err).groups())
    taxi = gymnasium.make("Taxi-v4").unwrapped  # the model: Gymnasium's own P, not vcrl's reading of it
    ((p, model_next, _, _),) = taxi.P[s][a]
    assert p == 1.0 and f"the model says: state {model_next} w.p. 1" in err
    # what env.step did: the taxi moved as P says, the passenger is aboard, and the destination changed
    assert taxi.decode(t)[:3] == taxi.decode(model_next)[:3] and taxi.decode(t)[2] == 4
    assert taxi.decode(t)[3] != taxi.decode(model_next)[3]
    assert not out.exists()  # refused before anything is written


def test_a_wrapper_that_departs_from_P_is_refused_and_the_unwrapped_env_passes(tmp_path, factories):
    from vcrl.envs.system import load_system

    rc, _, err = run(frozen_file(tmp_path, f"{factories}:teleporting", name="tele"), tmp_path / "tele")
    assert rc == 2 and err.count("\n") == 1 and "the model is not the environment" in err, err
    s, a, t = map(int, REFUSED.search(err).groups())
    ((_, model_next, _, _),) = gymnasium.make("FrozenLake-v1", map_name="4x4", is_slippery=False).unwrapped.P[s][a]
    assert t == 0 != model_next and "which the model gives probability 0" in err  # the teleport, named
    plain = load_system(frozen_file(tmp_path, f"{factories}:frozen", {"is_slippery": False}, name="plain"))
    assert plain.fidelity is not None and plain.fidelity["pairs"] > 0 and plain.fidelity["stochastic_pairs"] == 0


def test_a_termination_the_model_does_not_have_is_refused(tmp_path, factories):
    rc, _, err = run(frozen_file(tmp_path, f"{factories}:ending", name="ends"), tmp_path / "ends")
    assert rc == 2 and err.count("\n") == 1, err
    assert "led to state 6 and ended the episode; the model does not end it there" in err


def test_a_stochastic_deviation_the_stated_resolution_detects_is_refused(tmp_path, factories):
    """Negative control of the frequency test: P says 1/3 for the intended move, the env takes it with
    probability 0.8, more than the correct model's stated resolution above 1/3, and is refused; the correct
    stochastic model (plain slippery FrozenLake) passes, so the test does not refuse everything."""
    from vcrl.envs.system import load_system

    good = load_system(frozen_file(tmp_path, f"{factories}:frozen", name="good")).fidelity
    assert good["stochastic_pairs"] > 0 and good["tests"] >= 2 * good["stochastic_pairs"]
    assert 0 < good["resolution"] < 0.8 - 1 / 3
    rc, _, err = run(frozen_file(tmp_path, f"{factories}:sure", name="sure"), tmp_path / "sure")
    assert rc == 2 and err.count("\n") == 1, err
    assert "exact binomial test" in err and f"alpha / {good['tests']}" in err, err


def test_plain_taxi_and_slippery_frozenlake_pass_on_every_reachable_pair(tmp_path):
    """The pairs checked are those an independent search on Gymnasium's P finds: states reachable from the
    entry states within T_c, through neither exit nor terminal states, times every action."""
    from vcrl.envs.system import load_system

    def reachable(P, entries, exits, horizon, n_actions):
        terminal = {t for x in P for a in P[x] for p, t, _, done in P[x][a] if done and p > 0}
        seen, frontier, acting = set(entries), set(entries), set()
        for _ in range(horizon):
            frontier = {s for s in frontier if s not in exits and s not in terminal}
            acting |= frontier
            nxt = {t for s in frontier for a in range(n_actions) for p, t, _, _ in P[s][a] if p > 0}
            frontier = nxt - seen
            seen |= nxt
        return acting

    taxi = load_system(taxi_file(tmp_path))
    P = gymnasium.make("Taxi-v4").unwrapped.P
    enc = gymnasium.make("Taxi-v4").unwrapped.encode
    acting = reachable(P, {enc(2, 2, 0, 3)}, {enc(0, 0, 4, 3)}, 50, 6)
    acting |= reachable(P, {enc(0, 0, 4, 3)}, {enc(4, 3, 3, 3)}, 50, 6)
    assert taxi.fidelity["pairs"] == 6 * len(acting) and taxi.fidelity["tests"] == 0
    lake = load_system(FROZENLAKE)
    P = gymnasium.make("FrozenLake-v1", map_name="8x8").unwrapped.P
    acting = reachable(P, {0}, {63}, 500, 4)
    fid = lake.fidelity
    assert fid["pairs"] == 4 * len(acting) and fid["stochastic_pairs"] > 0
    assert fid["tests"] == 630 and round(fid["resolution"], 2) == 0.31  # the README's figures
    assert fid["single_steps"] == 100 * fid["stochastic_pairs"] + (fid["pairs"] - fid["stochastic_pairs"])


def test_binomial_tests_are_valid_and_resolution_is_what_it_says():
    """The p-values are valid (a correct model's p-values fall below t with frequency at most t), and at the
    stated resolution the test refuses with probability at least 1/2 (binomial tails by math.comb)."""
    from vcrl.envs.fidelity import binomial_tests

    rng = np.random.default_rng(0)
    n, p = 100, 1 / 3
    counts = rng.binomial(n, p, size=20_000)
    pv, _ = binomial_tests(np.full(len(counts), n), np.full(len(counts), p), counts, 1e-6)
    for t in (0.01, 0.05, 0.2):
        assert (pv <= t).mean() <= t + 3 * math.sqrt(t / len(counts)), t
    m, alpha = 630, 1e-6
    _, res = binomial_tests(np.full(m, n), np.full(m, p), np.zeros(m, dtype=np.int64), alpha)
    level = alpha / m

    def refused(q: float) -> float:  # P_q(the test at level alpha / m refuses), by hand
        pmf = [math.comb(n, k) * q**k * (1 - q) ** (n - k) for k in range(n + 1)]
        cdf_p = np.cumsum([math.comb(n, k) * p**k * (1 - p) ** (n - k) for k in range(n + 1)])
        sf_p = 1 - np.concatenate([[0.0], cdf_p[:-1]])  # P_p(C >= k)
        return sum(w for k, w in enumerate(pmf) if min(1.0, 2 * min(cdf_p[k], sf_p[k])) <= level)

    pmf_p = [math.comb(n, k) * p**k * (1 - p) ** (n - k) for k in range(n + 1)]
    k_high = min(k for k in range(n + 1) if sum(pmf_p[k:]) <= level / 2)  # by hand: the refused counts
    k_low = max(k for k in range(n + 1) if sum(pmf_p[: k + 1]) <= level / 2)
    assert res == pytest.approx(max(k_high / n - p, p - k_low / n), abs=1e-12)
    assert round(res, 2) == 0.31  # the README's figure for FrozenLake 8x8 (100 draws, 630 tests)
    assert refused(min(1.0, p + res + 1e-9)) >= 0.5 and refused(max(0.0, p - res - 1e-9)) >= 0.5
    assert refused(p) <= level  # a correct model: refused with probability at most alpha / m per test


def test_model_none_is_statistical_and_fidelity_needs_a_model(tmp_path):
    from vcrl.envs.system import SystemFileError, load_system

    data = {
        "env": {"id": "FrozenLake-v1", "kwargs": {"map_name": "4x4"}, "seed": 0},
        "model": "none",
        "initial": "start",
        "target": "goal",
        "set_state": "unwrapped.s",
        "regions": {
            "start": {"box": {"low": [0], "high": [0]}, "reset": "env"},
            "goal": {"box": {"low": [15], "high": [15]}},
        },
        "subsystems": [{"name": "walk", "entry": "start", "exit": "goal", "horizon": 30}],
    }
    system = load_system(write_yaml(tmp_path / "none.yaml", data))
    assert system.model is None and not system.exact and system.task is not None
    with pytest.raises(SystemFileError, match="`fidelity` checks a model against the environment"):
        load_system(write_yaml(tmp_path / "none-fid.yaml", {**data, "fidelity": {"draws": 5}}))


@pytest.mark.parametrize(
    ("fidelity", "message"),
    [
        ({"draws": 0}, "fidelity draws must be an integer >= 1, got 0"),
        ({"alpha": 2}, "fidelity alpha must lie in (0, 1), got 2"),
        ({"draw": 3}, "draw (did you mean draws?)"),
        ([1], "fidelity must be a mapping"),
    ],
)
def test_bad_fidelity_settings_give_one_line(tmp_path, fidelity, message):
    data = yaml.safe_load(taxi_file(tmp_path).read_text()) | {"fidelity": fidelity}
    out = tmp_path / "run"
    rc, _, err = run(write_yaml(tmp_path / "bad.yaml", data), out)
    assert rc == 2 and err.count("\n") == 1 and message in err, err
    assert not out.exists()


def test_fidelity_settings_and_report_are_recorded(tmp_path):
    data = yaml.safe_load(taxi_file(tmp_path).read_text()) | {"fidelity": {"deterministic_draws": 3, "episodes": 4}}
    out = tmp_path / "run"
    rc, text, err = run(write_yaml(tmp_path / "taxi3.yaml", data), out)
    assert rc == 0, err
    summary = json.loads(text)
    config = yaml.safe_load((out / "config.yaml").read_text())
    assert config["fidelity"] == {"draws": 100, "deterministic_draws": 3, "episodes": 4, "steps": 100, "alpha": 1e-6}
    fid = summary["fidelity"]
    assert fid["single_steps"] == 3 * fid["pairs"] and fid["episodes"] == 4 and fid["alpha"] == 1e-6
    assert "checked against the environment before training" in summary["guarantee"]
    assert f"{fid['pairs']} state-action pairs" in summary["guarantee"]
    assert summary["status"] == "satisfied" and summary["contradiction_check"]["contradicted"] is False


# ---------------------------------------------------------------- rollouts in the real environment


def late_reach(table: np.ndarray, horizon: int, after: int, q: float) -> float:
    """P(reach 63 within `horizon` steps from 0) in non-slippery FrozenLake 8x8 where, from step after + 1 on,
    each step sends the agent to 0 with probability q: a DP over (state, step) on Gymnasium's P, by hand."""
    P = gymnasium.make("FrozenLake-v1", map_name="8x8", is_slippery=False).unwrapped.P
    v = np.zeros(64)
    v[63] = 1.0
    for t in reversed(range(horizon)):  # v: success probability with the step t + 1 still to take
        new = np.zeros(64)
        for s in range(64):
            if s == 63:
                new[s] = 1.0
                continue
            if s in HOLES_8X8:
                continue
            for a in range(4):
                ((_, nxt, _, _),) = P[s][a]
                jump = q if t + 1 > after else 0.0
                new[s] += table[s, a] * ((1 - jump) * v[nxt] + jump * v[0])
        v = new
    return float(v[0])


def test_the_empirical_check_runs_in_the_real_environment_and_a_contradiction_ends_the_run(tmp_path, factories):
    """A departure from P the fidelity check cannot see (after 8 steps of an episode; its trajectories take 5
    and its single steps one): the model's exact success is 1, the real environment's (a DP here) about
    1/64, and the run ends `contradicted`, loudly, not `satisfied`.  Old code: satisfied, empirical 1.000
    (its rollouts ran in the model)."""
    import vcrl
    from vcrl import experiment

    path = frozen_file(
        tmp_path,
        f"{factories}:teleporting",
        {"q": 0.5, "after": 8, "map_name": "8x8"},
        name="late",
        fidelity={"steps": 5},
    )
    out = tmp_path / "run"
    rc, text, err = run(path, out)
    assert rc == 0, err
    summary = json.loads(text)
    assert summary == read_summary(out)
    assert summary["status"] == "contradicted" and summary["fidelity"]["transitions"] > 0
    assert summary["exact_success"] == summary["guaranteed_success"] == 1.0  # deterministic: 14 steps suffice
    policy = vcrl.load_run(out).policies["walk"]
    truth = late_reach(policy.table, 100, 8, 0.5)
    assert truth < 0.05
    check = summary["contradiction_check"]
    k, n = check["successes"], check["rollouts"]
    assert abs(k / n - truth) <= 4.5 * math.sqrt(truth * (1 - truth) / n) + 1e-3, (k / n, truth)
    assert summary["empirical_success"]["mean"] == k / n and check["contradicted"] and not check["fresh"]
    from scipy.stats import beta

    assert check["upper"] == pytest.approx(beta.ppf(1 - 1e-6, k + 1, n - k))  # one-sided Clopper-Pearson
    assert f"{k} of {n} composite rollouts succeeded" in summary["reason"]
    assert "the tabular model does not stand for the environment" in summary["reason"]
    assert "warning: the empirical check contradicts the guarantee" in err
    assert "contradicted by the empirical check" in summary["guarantee"]
    # vcrl verify's fresh check goes through the same rollouts: in the real environment too
    fresh = experiment.verify(out)
    assert abs(fresh["empirical_success"] - truth) <= 4.5 * math.sqrt(truth * (1 - truth) / fresh["rollouts"]) + 1e-3
    # the records verify (the run's contradiction check recomputed from its counts agrees), and say contradicted
    assert fresh["verified"] and fresh["status"] == "contradicted", fresh["mismatches"]


def test_real_rollouts_match_frozenlake_and_minigrid_with_slip(tmp_path):
    """Uniform (untrained) policies, in the real environments: FrozenLake's estimate against backward
    induction on P, and MiniGrid with vcrl's slip against a DP on MiniGrid's own step (a fresh env)."""
    import minigrid  # noqa: F401

    from vcrl.backends.system import SystemBackend
    from vcrl.backends.trainers import OracleTrainer
    from vcrl.envs.system import load_system
    from vcrl.envs.tabular import slip_matrix
    from vcrl.hlm import build_hlm
    from vcrl.hlm.planning import MetaPolicy

    lake_file = {
        "env": {"id": "FrozenLake-v1", "kwargs": {"map_name": "4x4"}},
        "model": "toy-text",
        "initial": "start",
        "target": "goal",
        "failure": "holes",
        "regions": {"start": {"states": [10]}, "goal": {"states": [15]}, "holes": {"states": [5, 7, 11, 12]}},
        "subsystems": [{"name": "walk", "entry": "start", "exit": "goal", "horizon": 10}],
    }
    lake = load_system(write_yaml(tmp_path / "lake.yaml", lake_file))
    be = SystemBackend(lake, OracleTrainer(lake.mdp, lake.spec))
    truth = toy_text_reach(gymnasium.make("FrozenLake-v1", map_name="4x4"), 10, 15, 10, "uniform")
    assert 0.05 < truth < 0.95
    est = be.estimate("walk", None, 2000, 0.95, seed=1)
    assert abs(est.mean - truth) <= 4.5 * math.sqrt(truth * (1 - truth) / 2000) + 1e-3, (est.mean, truth)

    data = {
        "env": {"id": "MiniGrid-Empty-5x5-v0", "seed": 0},
        "model": "minigrid",
        "slip": {"probability": 0.3, "convention": "paper"},
        "target": "goal",
        "regions": {"goal": {"cells": [[3, 3]]}, "start": {"states": [[1, 1, 0]]}},
        "initial": "start",
        "subsystems": [{"name": "walk", "entry": "start", "exit": "goal", "horizon": 12}],
    }
    grid = load_system(write_yaml(tmp_path / "empty.yaml", data))
    be = SystemBackend(grid, OracleTrainer(grid.mdp, grid.spec))
    hlm = build_hlm(grid.spec)
    meta = MetaPolicy.deterministic(hlm, {hlm.initial: "walk"})
    comp = be.composite_rollouts(hlm, meta, {}, 600, seed=2)
    # the oracle: MiniGrid's own step from every free (x, y, d) of a fresh env, vcrl's slip matrix written out
    env = gymnasium.make("MiniGrid-Empty-5x5-v0")
    env.reset(seed=0)
    inner = env.unwrapped
    cells = [(x, y, d) for x in (1, 2, 3) for y in (1, 2, 3) for d in range(4)]
    succ = {}
    for x, y, d in cells:
        for b in range(3):
            inner.agent_pos, inner.agent_dir, inner.step_count = (x, y), d, 0
            env.step(b)
            succ[(x, y, d), b] = (int(inner.agent_pos[0]), int(inner.agent_pos[1]), int(inner.agent_dir))
    slip = (1 - 0.3) * np.eye(3) + 0.15 * (1 - np.eye(3))
    assert np.allclose(slip, slip_matrix(0.3, "paper"))
    v = {s: float(s[:2] == (3, 3)) for s in cells}
    for _ in range(12):
        v = {
            s: 1.0 if s[:2] == (3, 3) else sum(slip[a, b] / 3 * v[succ[s, b]] for a in range(3) for b in range(3))
            for s in cells
        }
    truth = v[(1, 1, 0)]
    assert 0.05 < truth < 0.95
    got = comp.successes / comp.rollouts
    assert abs(got - truth) <= 4.5 * math.sqrt(truth * (1 - truth) / comp.rollouts) + 1e-3, (got, truth)
    assert be.composite_rollouts(hlm, meta, {}, 50, seed=3) == be.composite_rollouts(hlm, meta, {}, 50, seed=3)


# ---------------------------------------------------------------- the loop's last look


@pytest.mark.parametrize("shift", [0, -1])
def test_contradicted_exactly_when_the_upper_bound_is_below_the_guarantee(shift):
    """The boundary: with k* the fewest successes whose one-sided Clopper-Pearson bound at 1 - 1e-6 (scipy's
    beta, here) reaches the guarantee, k* successes end satisfied and k* - 1 end contradicted."""
    from scipy.stats import beta

    from vcrl import experiment
    from vcrl.icrl import ICRL
    from vcrl.icrl.backend import CompositeRollouts

    config = experiment.resolve(str(FROZENLAKE), {}, 0, None, "optimal")
    backend, loop_config = experiment.build(config)
    g = None

    def rollouts(hlm, meta, states, n, seed):
        return CompositeRollouts(k, n, 0)

    from vcrl.verify import subsystem_success

    table = backend.trainer.table("walk", backend.trainer.train("walk", None, 1, 0))
    g = subsystem_success(backend.mdp, backend.spec.subsystem("walk"), table).infimum
    n = loop_config.rollouts
    upper = lambda k: 1.0 if k == n else beta.ppf(1 - 1e-6, k + 1, n - k)
    k_star = next(k for k in range(n + 1) if upper(k) >= g)
    k = k_star + shift
    backend.composite_rollouts = rollouts
    state = ICRL(backend, loop_config).run()
    assert state.history[-1]["guaranteed_success"] == pytest.approx(g, abs=1e-12)
    assert state.status == ("satisfied" if shift == 0 else "contradicted"), (k, upper(k), g)
    assert state.history[-1]["contradiction_check"]["upper"] == pytest.approx(upper(k))


def test_a_final_record_without_an_empirical_check_gets_a_fresh_one():
    """Where the last record has no empirical check (or one of another plan), `satisfied` draws one first
    and records it: the final iteration always has an empirical check."""
    from vcrl import experiment
    from vcrl.icrl import ICRL
    from vcrl.icrl.backend import CompositeRollouts

    config = experiment.resolve(str(FROZENLAKE), {}, 0, None, "optimal")
    backend, loop_config = experiment.build(config)
    loop = ICRL(backend, loop_config)
    state = loop.run()
    assert state.status == "satisfied"
    drawn = []

    def rollouts(hlm, meta, states, n, seed):
        drawn.append(seed)
        return CompositeRollouts(n - 1, n, 7)

    backend.composite_rollouts = rollouts
    state.history[-1]["empirical_success"] = None
    steps = state.estimation_steps
    loop._satisfied(state, "every requirement is met")
    record = state.history[-1]
    n = loop_config.rollouts
    assert len(drawn) == 1 and state.estimation_steps == steps + 7
    assert record["empirical_success"]["successes"] == n - 1 and record["empirical_success"]["rollouts"] == n
    assert record["contradiction_check"]["fresh"] and state.status == "satisfied"  # 299/300 is no contradiction


def test_verify_does_not_verify_a_satisfied_run_its_fresh_check_contradicts(tmp_path, factories):
    """The environment changes after a satisfied run, in a module the system file does not name (so no recorded
    hash covers it) and beyond what the fidelity check sees (after 8 steps): `vcrl verify`'s fresh check runs in
    the real environment, contradicts the guarantee at the loop's stringent level, and verify exits 1 naming it.
    Before, verify compared nothing with its fresh check and exited 0."""
    params = f"fid_params_{tmp_path.name.replace('-', '_')}"
    (tmp_path / f"{params}.py").write_text("Q = 0.0\n")
    (tmp_path / f"{factories}_late.py").write_text(
        f"import {params} as params\nfrom {factories} import teleporting\n\n\n"
        "def late(map_name):\n    return teleporting(q=params.Q, after=8, map_name=map_name)\n"
    )
    path = frozen_file(tmp_path, f"{factories}_late:late", {"map_name": "8x8"}, name="late", fidelity={"steps": 5})
    out = tmp_path / "run"
    env = {"PYTHONPATH": f"{REPO}{os.pathsep}{tmp_path}"}
    r = run_vcrl("run", path, "--trainer", "optimal", "--out", out, "--json", "--no-report", env=env)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["status"] == "satisfied"
    assert run_vcrl("verify", out, env=env).returncode == 0  # the environment as it was: the run verifies
    (tmp_path / f"{params}.py").write_text("Q = 0.5\n")  # now the agent is sent back to the start, late
    r = run_vcrl("verify", out, "--json", env=env)
    assert r.returncode == 1, r.stderr
    report = json.loads(r.stdout)
    assert not report["verified"] and report["empirical_success"] < 0.1
    assert any("contradicted by vcrl verify's fresh check" in str(m["recomputed"]) for m in report["mismatches"])
