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
    success (the stationary policy greedy on the true model), and never above sigma*."""
    be = two_rooms
    trainer = ModelBasedTrainer(be.mdp, be.spec)
    oracle = LabyrinthBackend(TWO_ROOMS, trainer="optimal")
    bounds = be.capability_bounds()
    for c in be.spec.subsystems:
        state = _learn(be, trainer, c.name, 100_000, seed=3)
        assert trainer.steps(state) == 100_000  # exactly what was asked
        table = trainer.table(c.name, state)
        assert set(np.unique(table)) <= {0.0, 1.0} and np.all(table.sum(axis=1) == 1.0)
        learned = subsystem_success(be.mdp, c, table).infimum
        best = subsystem_success(be.mdp, c, oracle.table(c.name, oracle.train(c.name, None, 0, 0))).infimum
        assert learned >= best - 0.01, (c.name, learned, best)
        assert learned <= bounds[c.name] + 1e-12
        successes, steps = trainer.rollouts(c.name, state, np.array([min(c.entry)]), 200, c.horizon, 0)
        assert steps > 0 and abs(successes[0] / 200 - learned) < 0.1


def test_untrained_counts_certify_nothing(two_rooms):
    """Negative control: with a known threshold no pair reaches, the pessimistic model fails everywhere, so the
    certified policy is the fallback (action 0 everywhere) whatever was seen."""
    be = two_rooms
    c = be.spec.subsystems[0]
    trainer = ModelBasedTrainer(be.mdp, be.spec, {"known": 10**9})
    state = trainer.train(c.name, None, 20_000, 0)
    assert state.counts.sum() == 20_000
    assert np.all(trainer.table(c.name, state).argmax(axis=1) == 0)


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
    assert summary["policy"] == {"trainer": "model-based", "kind": "greedy"}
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
