"""vcrl's JAX PPO: it learns, it continues, it does not recompile per subsystem, and its files are checked.

Compiling the update takes ~10 s here, so one trainer (`ALGO`, paper settings)
is shared by every test of this module; the step counts are small.  Success
is measured exactly (`subtask_success` on the policy's action table over all
1600 labyrinth states), not by rollouts.
"""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import dataclasses
import io
import json
import zipfile
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vcrl import __version__
from vcrl.envs import jax_env as je
from vcrl.envs.layout import load_layout
from vcrl.envs.tabular import tabular_model
from vcrl.learn import io as policy_io
from vcrl.learn.io import PolicyFileError, load_policy, read_metadata, save_policy
from vcrl.learn.ppo import PPO, FunctionalEnv, PPOConfig, _init_fn, _update_fn
from vcrl.verify import subtask_success

LAYOUT = load_layout("labyrinth")
MDP = tabular_model(LAYOUT)


def _start(row, params):
    return je.EnvState(row[0], row[1], row[2], jnp.zeros((), jnp.int32))


# The labyrinth backend's trainer: the network input is the tabular state's index, one-hot encoded by
# the first layer (what SB3 does for a Discrete observation space).
ENV = FunctionalEnv(je.reset, je.step, je.state_index, _start, n_actions=3, n_categories=MDP.n_states)
ALGO = PPO(ENV, PPOConfig())
STATES = np.array(MDP.states, dtype=np.int32)


def exact_success(algo: PPO, params, name: str) -> float:
    c = LAYOUT.subsystem(name)
    table = algo.action_probs(params, jnp.arange(MDP.n_states, dtype=jnp.int32))
    return subtask_success(MDP, table, c.entry, c.exit, c.horizon).infimum


def uniform_success(name: str) -> float:
    c = LAYOUT.subsystem(name)
    return subtask_success(MDP, np.full((MDP.n_states, 3), 1 / 3), c.entry, c.exit, c.horizon).infimum


def tree_equal(a, b) -> bool:
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    return ta == tb and all(
        np.asarray(x).dtype == np.asarray(y).dtype and np.array_equal(np.asarray(x), np.asarray(y))
        for x, y in zip(la, lb)
    )


def subsystem_meta(name: str) -> dict:
    c = LAYOUT.subsystem(name)
    return {"name": name, "entry": sorted(map(list, c.entry)), "exit": sorted(map(list, c.exit)), "horizon": c.horizon}


# ---------------------------------------------------------------- learning


def test_ppo_learns_c0_well_above_the_uniform_policy():
    """30 rollouts (15,360 steps) raise c0's exact success from 0.114 (uniform) to above 0.99."""
    params = je.make_params(LAYOUT, "c0")
    baseline = uniform_success("c0")
    assert 0.10 < baseline < 0.13
    state = ALGO.init(params, seed=0)
    assert abs(exact_success(ALGO, state.params, "c0") - baseline) < 0.05  # the initial policy is near uniform
    seen, metrics = [], []

    def callback(i, n, s, m):
        seen.append((i, n, int(s.steps)))
        metrics.append({k: float(v) for k, v in jax.device_get(m).items()})

    state = ALGO.train(state, params, 30 * 512, callback=callback)
    assert seen[-1] == (30, 30, 30 * 512) and len(seen) == 30
    learned = exact_success(ALGO, state.params, "c0")
    assert learned >= 0.9 and learned >= baseline + 0.4, (baseline, learned)  # 0.994-0.997 over seeds 0-4
    check_metrics(metrics, ALGO.config)
    # the first rollout's values are V = 0 (zero value head) and it succeeded once (seed 0): returns vary and
    # Var[returns - 0] = Var[returns], so explained_variance is exactly 0
    assert metrics[0]["successes"] == 1.0 and metrics[0]["explained_variance"] == 0.0
    assert sum(m["successes"] for m in metrics[-5:]) > 100  # 30-41 per rollout of 512 steps at the end
    # the value function learns: measured 0.39-0.71 over the last five updates (seed 0), <= 0.09 over the first ten
    assert np.mean([m["explained_variance"] for m in metrics[-5:]]) > 0.3
    # the policy moves and clipping acts (clip fraction up to 0.19, approx_kl up to 0.014), less so at the end
    assert max(m["clip_fraction"] for m in metrics) > 0.05 and max(m["approx_kl"] for m in metrics) > 1e-3
    assert metrics[-1]["entropy"] < metrics[0]["entropy"] <= np.log(3)


METRICS = {
    "loss",
    "policy_loss",
    "value_loss",
    "entropy",
    "approx_kl",
    "clip_fraction",
    "explained_variance",
    "episodes",
    "successes",
}


def check_metrics(metrics: list[dict], c: PPOConfig):
    """Per-update invariants of the training diagnostics that hold whatever the run."""
    for m in metrics:
        assert set(m) == METRICS
        # loss is linear in its terms, so their averages over the minibatches decompose it too
        assert m["loss"] == pytest.approx(
            m["policy_loss"] + c.vf_coef * m["value_loss"] - c.ent_coef * m["entropy"], rel=1e-5, abs=1e-7
        )
        assert m["approx_kl"] >= 0.0 and 0.0 <= m["clip_fraction"] <= 1.0 and m["value_loss"] >= 0.0
        assert np.isnan(m["explained_variance"]) or m["explained_variance"] <= 1.0
        assert m["episodes"] == int(m["episodes"]) and 0 <= m["successes"] <= m["episodes"]


def test_index_input_is_a_dense_layer_on_the_one_hot():
    """The lookup first layer (n_categories > 0) computes nn.Dense on one_hot(index), with the same parameters."""
    from vcrl.learn.ppo import ActorCritic

    n = 50
    lookup = ActorCritic(3, (64, 64), n_categories=n)
    dense = ActorCritic(3, (64, 64))
    idx = jnp.array([0, 5, 17, n - 1], jnp.int32)
    params = lookup.init(jax.random.PRNGKey(0), idx)
    logits_a, value_a = lookup.apply(params, idx)
    p = params["params"]  # the same parameters under the dense network's layer names (pi layers, then vf layers)
    order = ["OneHotDense_0", "Dense_0", "OneHotDense_1", "Dense_1", "Dense_2", "Dense_3"]
    assert sorted(p) == sorted(order)
    renamed = {"params": {f"Dense_{i}": p[name] for i, name in enumerate(order)}}
    logits_b, value_b = dense.apply(renamed, jax.nn.one_hot(idx, n))
    assert np.allclose(logits_a, logits_b, atol=1e-6) and np.allclose(value_a, value_b, atol=1e-6)


# ---------------------------------------------------------------- continuing, determinism


@pytest.fixture(scope="module")
def c2_runs():
    params = je.make_params(LAYOUT, "c2")
    s0 = ALGO.init(params, seed=1)
    s1 = ALGO.train(s0, params, 1024)
    s2 = ALGO.train(s1, params, 1024)
    one_go = ALGO.train(s0, params, 2048)
    return params, s0, s1, s2, one_go


def test_training_continues_and_counts_steps(c2_runs):
    _, s0, s1, s2, _ = c2_runs
    assert int(s0.steps) == 0 and int(s1.steps) == 1024 and int(s2.steps) == 2048
    assert not tree_equal(s0.params, s1.params) and not tree_equal(s1.params, s2.params)
    assert not tree_equal(s1.opt_state, s2.opt_state)
    assert not np.array_equal(np.asarray(s1.key), np.asarray(s2.key))


def test_two_calls_equal_one_call(c2_runs):
    _, _, _, s2, one_go = c2_runs
    assert tree_equal(s2, one_go)  # params, optimiser, environments in progress, key, steps


def test_whole_rollouts_and_at_least_one():
    s = ALGO.init(je.make_params(LAYOUT, "c0"), seed=3)
    params = je.make_params(LAYOUT, "c0")
    assert int(ALGO.train(s, params, 1).steps) == 512
    assert ALGO.train(s, params, 0) is s  # nothing asked, nothing trained
    assert int(ALGO.train(s, params, 513).steps) == 1024


def test_saved_and_loaded_state_continues_exactly(tmp_path, c2_runs):
    params, s0, s1, s2, _ = c2_runs
    path = tmp_path / "c2.npz"
    save_policy(
        path,
        s1,
        subsystem=subsystem_meta("c2"),
        steps=int(s1.steps),
        algorithm="ppo",
        config=dataclasses.asdict(ALGO.config),
        extra={"seed": 1},
    )
    loaded, meta = load_policy(path, s0)
    assert tree_equal(loaded, s1)
    assert tree_equal(ALGO.train(loaded, params, 1024), s2)
    assert meta["steps"] == 1024 and meta["subsystem"]["name"] == "c2" and meta["extra"] == {"seed": 1}


def test_switching_subsystems_does_not_recompile():
    update, init = _update_fn(ALGO), _init_fn(ALGO)
    ALGO.train(ALGO.init(je.make_params(LAYOUT, "c0"), 0), je.make_params(LAYOUT, "c0"), 512)  # compiled once
    before = (update._cache_size(), init._cache_size())
    assert before == (1, 1)
    for name in ("c1", "c4", "c5", "c9", "c11"):
        params = je.make_params(LAYOUT, name)
        ALGO.train(ALGO.init(params, 7), params, 512)
    other_horizon = je.make_params(LAYOUT, "c3", horizon=37)
    ALGO.train(ALGO.init(other_horizon, 7), other_horizon, 512)
    assert (update._cache_size(), init._cache_size()) == before
    assert _update_fn(PPO(ENV, PPOConfig())) is update  # an equal trainer shares the compiled update


# ---------------------------------------------------------------- configuration


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_envs": 3, "n_steps": 10}, "multiple of minibatch_size"),
        ({"minibatch_size": 0}, "minibatch_size"),
        ({"minibatch_size": -64}, "minibatch_size must be positive"),
        ({"n_envs": 0}, "n_envs"),
        ({"n_steps": -64, "n_envs": -8}, "positive"),
        ({"n_epochs": 0}, "n_epochs must be positive"),
        ({"gamma": 1.5}, "gamma"),
        ({"gae_lambda": -0.1}, "gae_lambda"),
        ({"clip": 0.0}, "clip"),
        ({"learning_rate": 0.0}, "learning_rate"),
        ({"vf_coef": -1.0}, "vf_coef"),
        ({"max_grad_norm": 0.0}, "max_grad_norm"),
        ({"network": "transformer"}, "network"),
        ({"hidden": (64, 0)}, "hidden"),
    ],
)
def test_config_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PPOConfig(**kwargs)


def test_config_defaults_are_the_papers():
    c = PPOConfig()
    assert (c.gamma, c.gae_lambda, c.clip, c.ent_coef, c.vf_coef, c.learning_rate) == (
        0.99,
        0.95,
        0.2,
        0.0,
        0.5,
        2.5e-4,
    )
    assert (c.minibatch_size, c.n_epochs, c.n_envs * c.n_steps, c.hidden) == (64, 10, 512, (64, 64))
    assert PPOConfig(hidden=[32, 32]).hidden == (32, 32)


def test_zero_value_head_leaves_the_policy_alone_until_the_first_reward():
    """Default value_head_gain 0: V = 0 at init, so a rollout without reward changes nothing; SB3's gain 1 does.

    This is why the default differs from SB3's: with gain 1 the random initial V acts as a random
    shaping potential, and PPO (entropy 0) turns deterministic before it ever sees the exit.
    """
    c4 = je.make_params(LAYOUT, "c4")
    no_exit = dataclasses.replace(c4, exit_mask=jnp.zeros_like(c4.exit_mask))
    feats = jnp.arange(MDP.n_states, dtype=jnp.int32)
    changed, metrics = {}, {}
    for gain in (0.0, 1.0):
        algo = PPO(ENV, PPOConfig(value_head_gain=gain, n_epochs=2))
        state = algo.init(no_exit, 3)
        values = algo.network.apply(state.params, feats)[1]
        assert (np.abs(np.asarray(values)).max() == 0.0) == (gain == 0.0)
        seen = []
        after = algo.train(state, no_exit, 1024, callback=lambda i, n, s, m, seen=seen: seen.append(jax.device_get(m)))
        metrics[gain] = [{k: float(v) for k, v in m.items()} for m in seen]
        check_metrics(metrics[gain], algo.config)
        diff = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), state.params, after.params)
        changed[gain] = max(jax.tree.leaves(diff))
    assert changed[0.0] == 0.0
    assert changed[1.0] > 1e-6
    # gain 0, no reward: V = 0 and returns = 0, so the losses are 0, the policy never moves (no KL, no
    # clipping) and explained_variance is NaN (constant returns, SB3's convention)
    for m in metrics[0.0]:
        assert m["successes"] == 0.0 and m["episodes"] > 0
        assert m["loss"] == m["policy_loss"] == m["value_loss"] == m["approx_kl"] == m["clip_fraction"] == 0.0
        assert np.isnan(m["explained_variance"])
        assert m["entropy"] == pytest.approx(np.log(3), abs=1e-4)  # the output layer's gain 0.01: near uniform
    # gain 1: the random V is a target to fit and a shaping to follow, so every statistic moves
    for m in metrics[1.0]:
        assert m["successes"] == 0.0 and m["value_loss"] > 0.0 and m["approx_kl"] > 0.0
        assert np.isfinite(m["explained_variance"])
    with pytest.raises(ValueError, match="value_head_gain"):
        PPOConfig(value_head_gain=-1.0)


def test_sparse_adam_equals_optax_dense_adam_when_every_step_sees_the_same_states():
    """Lazy Adam on the lookup layer (the default) against optax's dense Adam as the oracle.

    With one minibatch of the whole rollout, every Adam step sees the same states, so rows outside it
    have zero gradient and zero moments in both; three steps (bias correction, moment decay, clipping
    and repeated states summed) must then agree.  With smaller minibatches they differ only in rows
    that coast on momentum under dense Adam.
    """
    params = je.make_params(LAYOUT, "c0")
    full_batch = {"n_epochs": 3, "minibatch_size": 512, "max_grad_norm": 0.05}  # clipping active
    after = {}
    for sparse in (True, False):
        algo = PPO(ENV, PPOConfig(sparse_updates=sparse, **full_batch))
        assert algo.sparse == sparse
        after[sparse] = algo.train(algo.init(params, 5), params, 1024).params
    for a, b in zip(jax.tree.leaves(after[True]), jax.tree.leaves(after[False]), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-5, atol=2e-7)
    with pytest.raises(ValueError, match="sparse_updates"):
        PPOConfig(sparse_updates="yes")


# ---------------------------------------------------------------- continuous actions


class PointState(NamedTuple):
    x: jax.Array
    t: jax.Array


class PointStep(NamedTuple):
    state: PointState
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array


def _point_start(row, horizon):
    return PointState(jnp.asarray(row[0], jnp.float32), jnp.zeros((), jnp.int32))


def _point_reset(key, horizon):
    s = PointState(jax.random.uniform(key, (), jnp.float32, -0.5, 0.5), jnp.zeros((), jnp.int32))
    return s, s.x[None]


def _point_step(key, s, action, horizon):
    """x moves by 0.1 a (a clipped to [-1, 1] by the trainer); success when x > 1, within `horizon` steps."""
    x = s.x + 0.1 * action[0]
    t = s.t + 1
    success = x > 1.0
    return PointStep(PointState(x, t), success.astype(jnp.float32), success, (t >= horizon) & ~success)


def _point_features(s, horizon):
    return s.x[None]


def test_continuous_actions_gaussian_head_trains():
    env = FunctionalEnv(_point_reset, _point_step, _point_features, _point_start, action_dim=1)
    algo = PPO(env, PPOConfig(n_envs=4, n_steps=32, minibatch_size=64, n_epochs=2))
    assert algo.continuous
    horizon = jnp.asarray(30, jnp.int32)
    state = algo.init(horizon, seed=0)
    assert any("log_std" in jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(state.params)[0])
    metrics = []
    state = algo.train(state, horizon, 256, callback=lambda i, n, s, m: metrics.append(jax.device_get(m)))
    assert int(state.steps) == 256 and len(metrics) == 2
    check_metrics([{k: float(v) for k, v in m.items()} for m in metrics], algo.config)
    for m in metrics:
        assert abs(float(m["entropy"]) - 0.5 * np.log(2 * np.pi * np.e)) < 0.05  # log_std starts at 0
        # seed 0 reaches x > 1 in neither rollout: with V = 0 (zero value head) the returns are all 0,
        # so explained_variance is NaN and every other statistic finite
        assert float(m["successes"]) == 0.0 and np.isnan(m["explained_variance"])
        assert all(np.isfinite(v) for k, v in m.items() if k != "explained_variance")

    def mean_action_at_origin(state):
        (mean, log_std), _ = algo.network.apply(state.params, jnp.zeros((1, 1), jnp.float32))
        return float(mean[0, 0])

    assert abs(mean_action_at_origin(state)) < 0.1
    state = algo.train(state, horizon, 6400)
    assert int(state.steps) == 256 + 6400
    assert mean_action_at_origin(state) > 0.3  # it learns to push right (~0.8 after 6.5k steps)


# ---------------------------------------------------------------- the policy file


@pytest.fixture
def saved(tmp_path, c2_runs):
    _, s0, s1, _, _ = c2_runs
    path = tmp_path / "policy.npz"
    save_policy(
        path,
        s1,
        subsystem=subsystem_meta("c2"),
        steps=int(s1.steps),
        algorithm="ppo",
        config=dataclasses.asdict(ALGO.config),
    )
    return path, s0, s1


def _one_line_error(path, template) -> str:
    with pytest.raises(PolicyFileError) as info:
        load_policy(path, template)
    msg = str(info.value)
    assert "\n" not in msg and msg
    return msg


def test_round_trip_and_metadata(saved):
    path, s0, s1 = saved
    loaded, meta = load_policy(path, s0)
    assert tree_equal(loaded, s1)
    assert meta["format"] == "vcrl-policy" and meta["schema_version"] == policy_io.SCHEMA_VERSION
    assert meta["vcrl_version"] == __version__ and meta["algorithm"] == "ppo" and meta["steps"] == 1024
    assert meta["subsystem"] == subsystem_meta("c2") and meta["config"]["hidden"] == [64, 64]
    assert read_metadata(path) == meta
    assert not list(path.parent.glob("*.tmp"))  # the atomic write left nothing behind
    with zipfile.ZipFile(path) as z:  # documented layout: __meta__ plus leaf_NNNNN, no pickles
        names = sorted(z.namelist())
    assert names[0] == "__meta__.npy" and all(n.startswith("leaf_") for n in names[1:])
    assert len(names) - 1 == len(jax.tree_util.tree_leaves(s1))


def test_missing_file(tmp_path, c2_runs):
    assert "not found" in _one_line_error(tmp_path / "nothing.npz", c2_runs[1])


@pytest.mark.parametrize("content", [b"", b"garbage" * 100, b"PK\x03\x04" + bytes(300), json.dumps({"a": 1}).encode()])
def test_corrupt_file(tmp_path, c2_runs, content):
    path = tmp_path / "bad.npz"
    path.write_bytes(content)
    assert "bad.npz" in _one_line_error(path, c2_runs[1])


def test_truncated_file(saved):
    path, s0, _ = saved
    data = path.read_bytes()
    for cut in (10, len(data) // 2, len(data) - 1):
        path.write_bytes(data[:cut])
        assert "policy.npz" in _one_line_error(path, s0)


def test_flipped_byte_in_a_leaf(saved):
    path, s0, _ = saved
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(io.BytesIO(bytes(data))) as z:
        info = z.getinfo("leaf_00003.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    data[start + info.compress_size - 2] ^= 0xFF  # inside the array bytes, past the .npy header
    path.write_bytes(bytes(data))
    assert "corrupt" in _one_line_error(path, s0)


def _rewrite_meta(path, drop=(), **changes):
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(bytes(arrays["__meta__"]).decode())
    meta.update(changes)
    for k in drop:
        del meta[k]
    arrays["__meta__"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    np.savez(path, **arrays)


def test_other_schema_version(saved):
    path, s0, _ = saved
    _rewrite_meta(path, schema_version=99, vcrl_version="9.9.9")
    msg = _one_line_error(path, s0)
    assert "version 99" in msg and "9.9.9" in msg and f"reads version {policy_io.SCHEMA_VERSION}" in msg
    # a version 1 file named the field format_version: refused as version 1, not as unversioned
    _rewrite_meta(path, drop=("schema_version",), format_version=1)
    assert "version 1 " in _one_line_error(path, s0)


def test_not_a_vcrl_policy(saved):
    path, s0, _ = saved
    _rewrite_meta(path, format="something-else")
    assert "not a vcrl policy file" in _one_line_error(path, s0)


def test_file_of_another_trainer_structure(saved):
    """Templates of other trainers, built from this one without compiling: a layer fewer, other shapes."""
    path, s0, _ = saved
    layers = dict(s0.params["params"])
    layers.pop(sorted(layers)[1])  # a network with one layer fewer
    assert "parameter structure differs" in _one_line_error(path, s0._replace(params={"params": layers}))
    narrow = jax.tree.map(lambda x: jnp.zeros(tuple(32 if d == 64 else d for d in x.shape), x.dtype), s0.params)
    msg = _one_line_error(path, s0._replace(params=narrow))  # hidden (32, 32) instead of (64, 64)
    assert "does not fit" in msg and "shape" in msg
    sixteen_envs = jax.tree.map(lambda x: jnp.concatenate([x, x]), (s0.env_state, s0.features))
    msg = _one_line_error(path, s0._replace(env_state=sixteen_envs[0], features=sixteen_envs[1]))
    assert "does not fit" in msg and "(16" in msg
