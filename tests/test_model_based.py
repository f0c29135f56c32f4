"""The model-based trainer (`vcrl.backends.model_based`): its empirical model, learning, seeds, files, CLI.

Oracles: the empirical model against the counts by a plain loop; learned
policies against the `optimal` trainer's exact success (value iteration on
the true model) and sigma*; resumed training against uninterrupted training.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st
from test_cli_run import assert_one_line_error
from test_icrl_common import main_inprocess

from vcrl.backends import LabyrinthBackend
from vcrl.backends.model_based import ModelBasedConfig, ModelBasedTrainer, empirical_model
from vcrl.learn.io import read_metadata
from vcrl.mdp import TabularMDP
from vcrl.spec import Spec, Subsystem, Task
from vcrl.verify import subsystem_success

DATA = Path(__file__).parent / "data"
TWO_ROOMS = DATA / "two-rooms.yaml"


@settings(max_examples=80, deadline=None)
@given(
    st.integers(1, 5), st.integers(1, 3), st.integers(1, 4), st.floats(0.0, 2.0), st.booleans(), st.integers(0, 2**32)
)
def test_empirical_model_is_the_counts(n_states, n_actions, known, shift, optimistic, seed):
    """Each row: counts / n scaled by 1 - b, plus b = min(1, shift / sqrt(n)) to the sink; unseen rows: the sink."""
    rng = np.random.default_rng(seed)
    S, A = n_states, n_actions
    sink = S if optimistic else S + 1
    dense = rng.integers(0, 4, size=(S * A, S + 2)) * (rng.random((S * A, S + 2)) < 0.5)
    model = empirical_model(sp.csr_matrix(dense), S, A, known, shift, sink)
    assert model.n_states == S + 2 and model.n_actions == A
    for s in range(S + 2):
        for a in range(A):
            got = np.zeros(S + 2)
            np.add.at(got, model.next_states[s, a], model.probs[s, a])
            want = np.zeros(S + 2)
            if s >= S:  # success and failure stay where they are
                want[s] = 1.0
            else:
                row = dense[s * A + a]
                n = row.sum()
                if n >= known:
                    b = min(1.0, shift / np.sqrt(n))
                    want += (1 - b) * row / n
                    want[sink] += b
                else:
                    want[sink] = 1.0
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert model.absorbing.tolist() == [False] * (S + 1) + [True]


@pytest.fixture(scope="module")
def two_rooms():
    return LabyrinthBackend(TWO_ROOMS)


def _learn(be, trainer, name, steps, seed, chunk=None):
    state = None
    while state is None or trainer.steps(state) < steps:
        state = trainer.train(name, state, chunk or steps, seed)
    return state


def test_learns_what_value_iteration_reaches(two_rooms):
    """After 100k steps every subsystem's certified policy is within 0.01 of the `optimal` trainer's exact
    success (the stationary policy greedy on the true model)."""
    be = two_rooms
    trainer = ModelBasedTrainer(be.mdp, be.spec)
    oracle = LabyrinthBackend(TWO_ROOMS, trainer="optimal")
    for c in be.spec.subsystems:
        state = _learn(be, trainer, c.name, 100_000, seed=3)
        assert trainer.steps(state) == 100_000  # exactly what was asked
        table = trainer.table(c.name, state)
        assert set(np.unique(table)) <= {0.0, 1.0} and np.all(table.sum(axis=1) == 1.0)
        learned = subsystem_success(be.mdp, c, table).infimum
        best = subsystem_success(be.mdp, c, oracle.table(c.name, oracle.train(c.name, None, 0, 0))).infimum
        assert learned >= best - 0.01, (c.name, learned, best)
        successes, steps = trainer.rollouts(c.name, state, np.array([min(c.entry)]), 200, c.horizon, 0)
        assert steps > 0 and abs(successes[0] / 200 - learned) < 0.1


def test_untrained_counts_certify_nothing(two_rooms):
    """Negative control: with a known threshold no pair reaches, the pessimistic model fails everywhere, so the
    certified policy after 20k steps is the one of no data at all, and does worse than the default's."""
    be = two_rooms
    c = be.spec.subsystems[0]
    blind = ModelBasedTrainer(be.mdp, be.spec, {"known": 10**9})
    state = blind.train(c.name, None, 20_000, 0)
    assert state.counts.sum() == 20_000
    nothing = blind.table(c.name, blind.train(c.name, None, 0, 0))
    np.testing.assert_array_equal(blind.table(c.name, state), nothing)
    default = ModelBasedTrainer(be.mdp, be.spec)
    learned = default.table(c.name, default.train(c.name, None, 20_000, 0))
    assert subsystem_success(be.mdp, c, learned).infimum > subsystem_success(be.mdp, c, nothing).infimum + 0.5


def clock_task():
    """s0 -a0-> s1 -a0-> E (sure, two steps); s0 -a1-> E or lava L (1/2 each, one step); s1 -a1-> L.  Horizon 2."""
    S0, S1, E, L = (0,), (1,), (2,), (3,)
    nxt = np.array([[[1, 1], [2, 3]], [[2, 2], [3, 3]], [[2, 2], [2, 2]], [[3, 3], [3, 3]]])
    prob = np.array([[[1, 0], [0.5, 0.5]], [[1, 0], [1, 0]], [[1, 0], [1, 0]], [[1, 0], [1, 0]]])
    mdp = TabularMDP((S0, S1, E, L), ("a0", "a1"), nxt, prob, np.array([False, False, False, True]))
    c = Subsystem("c", frozenset({S0}), frozenset({E}), 2)
    return mdp, Spec(Task(S0, frozenset({E})), (c,))


def test_exploration_reads_the_clock():
    """With two steps to go a0 is sure and a1 a coin; with one step to go at s0 only a1 can succeed.  Planning
    with the steps actually left, the learner tries a1 only while its estimate is perfect, so it steps into lava
    exactly once; a plan read with the clock reversed would play a1 from s0 in every episode."""
    mdp, spec = clock_task()
    trainer = ModelBasedTrainer(mdp, spec, {"known": 1, "bonus": 0.0, "n_envs": 1, "batch": 1})
    state = trainer.train("c", None, 400, 7)
    counts = {(int(p), int(o)): int(n) for p, o, n in zip(state.pairs, state.outcomes, state.counts, strict=True)}
    fail = mdp.n_states + 1
    assert sum(n for (p, o), n in counts.items() if o == fail) == 1
    assert counts[(0 * 2 + 0, 1)] > 150  # s0, a0 -> s1: nearly every episode
    np.testing.assert_array_equal(trainer.table("c", state).argmax(axis=1)[:2], [0, 0])


def test_seeded_and_resumable(two_rooms, tmp_path):
    """Same seed, same counts; another seed, other counts; save, load and continue = never interrupted."""
    be = two_rooms
    trainer = ModelBasedTrainer(be.mdp, be.spec)
    c = be.spec.subsystems[0].name
    a = _learn(be, trainer, c, 20_000, seed=5, chunk=10_000)
    b = _learn(be, trainer, c, 20_000, seed=5, chunk=10_000)
    other = _learn(be, trainer, c, 20_000, seed=6, chunk=10_000)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not (len(a.counts) == len(other.counts) and np.array_equal(a.counts, other.counts))
    half = trainer.train(c, None, 10_000, 5)
    path = tmp_path / "c.npz"
    trainer.save(c, half, path, {"name": c}, {"seed": 5})
    meta = read_metadata(path)
    assert meta["algorithm"] == "model-based" and meta["steps"] == 10_000 and meta["extra"]["seed"] == 5
    assert meta["config"] == {"known": 3, "bonus": 0.1, "penalty": 0.03, "n_envs": 16, "batch": 256}
    resumed = trainer.train(c, trainer.load(c, path), 10_000, 5)
    for x, y in zip(a, resumed, strict=True):
        np.testing.assert_array_equal(x, y)
    odd = trainer.train(c, None, 1_001, 5)  # at least what was asked, in whole steps of the 16 episodes
    assert 1_001 <= trainer.steps(odd) < 1_001 + 16 and trainer.steps(odd) % 16 == 0


@pytest.mark.parametrize(
    ("settings", "match"),
    [
        ({"known": 0}, "known must be an integer >= 1"),
        ({"bonus": -1}, "bonus must be a number >= 0"),
        ({"n_envs": 2.5}, "n_envs must be an integer"),
        ({"speed": 1}, "unknown model_based setting"),
    ],
)
def test_settings_are_checked(settings, match):
    with pytest.raises(ValueError, match=match):
        ModelBasedConfig.from_dict(settings)


def test_cli_run_certifies_and_records(tmp_path):
    """`vcrl run --trainer model-based`: satisfied with exact verification; config.yaml records every setting,
    summary.json the trainer and its greedy policy, and the settings of a config file are used."""
    cfg = tmp_path / "c.yaml"
    cfg.write_text("model_based: {batch: 128}\n")
    out = tmp_path / "run"
    rc, stdout, err = main_inprocess(
        "run", TWO_ROOMS, "--trainer", "model-based", "--config", cfg, "--out", out, "--json", "--no-report"
    )
    assert rc == 0, err
    summary = json.loads(stdout)
    assert summary["status"] == "satisfied"
    assert {k: summary["policy"][k] for k in ("trainer", "kind")} == {"trainer": "model-based", "kind": "greedy"}
    config = (out / "config.yaml").read_text()
    assert "model_based:" in config and "batch: 128" in config and "penalty: 0.03" in config


def test_cli_run_on_a_system_with_a_model(tmp_path):
    """On a third-party environment with a model (Gymnasium's FrozenLake): the same trainer, certified exactly."""
    out = tmp_path / "run"
    lake = Path(__file__).resolve().parent.parent / "examples" / "frozenlake.yaml"
    rc, stdout, err = main_inprocess("run", lake, "--trainer", "model-based", "--out", out, "--json", "--no-report")
    assert rc == 0, err
    summary = json.loads(stdout)
    assert summary["status"] == "satisfied" and summary["policy"]["trainer"] == "model-based"
    assert summary["exact_success"] >= summary["guaranteed_success"] >= 0.95


@pytest.mark.parametrize(
    ("config", "args", "match"),
    [
        ("model_based: {known: 0}\n", ["--trainer", "model-based"], "invalid model_based setting"),
        ("model_based: {batch: 8}\n", ["--trainer", "optimal"], "needs trainer model-based"),
        ("env: {observation: xyd}\n", ["--trainer", "model-based"], "env observation must be index"),
    ],
)
def test_cli_rejects_bad_settings(tmp_path, config, args, match):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(config)
    out = tmp_path / "run"
    rc, stdout, err = main_inprocess("run", TWO_ROOMS, *args, "--config", cfg, "--out", out, "--no-report")
    assert_one_line_error(rc, stdout, err, match)
    assert not out.exists()
