"""The functional JAX environment: purity, batching, sampling, auto-reset, and no recompilation."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vcrl.envs import jax_env as je
from vcrl.envs.layout import load_layout
from vcrl.envs.minigrid_env import LabyrinthEnv
from vcrl.envs.tabular import tabular_model

LAB = load_layout("labyrinth")

# slip[a, b] at p = 0.3, by hand: paper keeps the chosen action w.p. 0.7 and gives 0.3 / 2 = 0.15 to each
# other; uniform redraws from all three w.p. 0.3, so 0.7 + 0.3 / 3 = 0.8 and 0.1 each other
SLIP_03 = {
    "paper": np.array([[0.7, 0.15, 0.15], [0.15, 0.7, 0.15], [0.15, 0.15, 0.7]]),
    "uniform": np.array([[0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.1, 0.1, 0.8]]),
}


def frequency_ok(counts, probs, n) -> bool:
    se = np.sqrt(probs * (1 - probs) / n)
    return bool(np.all(np.abs(np.asarray(counts) / n - probs) <= 5 * se + 1e-12))


def test_runs_on_cpu():
    assert jax.devices()[0].platform == "cpu"


def test_params_are_arrays_of_one_shape_for_every_subsystem():
    shapes = {
        name: jax.tree.map(lambda a: (a.shape, a.dtype), je.make_params(LAB, name)) for name in (*LAB.names, None)
    }
    assert len({str(s) for s in shapes.values()}) == 1
    p = je.make_params(LAB, "c9")
    assert p.shape == (20, 20) and int(p.horizon) == 100
    assert set(zip(*np.nonzero(np.asarray(p.exit_mask)), strict=True)) == LAB.target
    with pytest.raises(ValueError, match="max_starts"):
        je.make_params(LAB, "c0", start_weights={(1, 1, 0): 1, (2, 1, 0): 1}, max_starts=1)


def _rollout_counter():
    traces = []

    def rollout(key, params):
        traces.append(1)
        n = 64
        k0, k1 = jax.random.split(key)
        state, _ = jax.vmap(je.reset, in_axes=(0, None))(jax.random.split(k0, n), params)

        def body(carry, key):
            state, total = carry
            ka, ks = jax.random.split(key)
            a = jax.random.randint(ka, (n,), 0, 3)
            out = jax.vmap(je.step_autoreset, in_axes=(0, 0, 0, None))(jax.random.split(ks, n), state, a, params)
            return (out.state, total + out.reward.sum()), None

        (state, total), _ = jax.lax.scan(body, (state, 0.0), jax.random.split(k1, 20))
        return total

    return jax.jit(rollout), traces


def test_switching_subsystem_or_layout_does_not_recompile():
    f, traces = _rollout_counter()
    key = jax.random.key(0)
    for name in (*LAB.names, None):
        f(key, je.make_params(LAB, name)).block_until_ready()
    # Another layout of the same shape: no lava, the other slip convention, another probability.
    rows = tuple(r.replace("L", ".") for r in LAB.rows)
    other = replace(LAB, rows=rows, convention="uniform", slip=0.3)
    f(key, je.make_params(other, "c4", horizon=7)).block_until_ready()
    assert len(traces) == 1
    assert f._cache_size() == 1  # a private JAX helper (present in the pinned range): compiled versions
    # negative control: a layout of another shape does compile again, and the counters see it
    f(key, je.make_params(load_layout(Path(__file__).parent / "data" / "two-rooms.yaml"), "a")).block_until_ready()
    assert len(traces) == 2 and f._cache_size() == 2


def test_jit_vmap_and_plain_calls_agree():
    params = je.make_params(LAB, "c4")
    keys = jax.random.split(jax.random.key(1), 16)
    state, obs = jax.vmap(je.reset, in_axes=(0, None))(keys, params)
    actions = jnp.arange(16) % 3
    batched = jax.jit(jax.vmap(je.step, in_axes=(0, 0, 0, None)))(keys, state, actions, params)
    single = jax.jit(je.step)
    for i in (0, 5, 15):
        one = single(keys[i], jax.tree.map(lambda a, i=i: a[i], state), actions[i], params)
        for a, b in zip(jax.tree.leaves(batched), jax.tree.leaves(one), strict=True):
            assert np.array_equal(np.asarray(a)[i], np.asarray(b))


@pytest.mark.parametrize("convention", ["paper", "uniform"])
def test_slip_sampling_follows_the_slip_matrix(convention):
    params = je.make_params(LAB, convention=convention, slip=0.3)
    p = SLIP_03[convention]
    wrong = SLIP_03["uniform" if convention == "paper" else "paper"]
    n = 50_000
    keys = jax.random.split(jax.random.key(2), n)
    for a in range(3):
        b = jax.vmap(je.sample_action, in_axes=(0, None, None))(keys, jnp.int32(a), params)
        counts = np.bincount(np.asarray(b), minlength=3)
        assert frequency_ok(counts, p[a], n)
        assert not frequency_ok(counts, wrong[a], n)  # negative control: 5 standard errors (~0.01) < 0.1


def test_reset_follows_the_start_distribution():
    weights = {(1, 1, 0): 1.0, (2, 2, 1): 0.0, (3, 3, 2): 3.0}
    params = je.make_params(LAB, "c0", start_weights=weights, max_starts=5)
    n = 20_000
    state, obs = jax.vmap(je.reset, in_axes=(0, None))(jax.random.split(jax.random.key(3), n), params)
    assert np.all(np.asarray(state.t) == 0)
    obs = np.asarray(obs)
    counts = [int(np.all(obs == np.array(s), axis=1).sum()) for s in weights]
    assert counts[1] == 0 and sum(counts) == n
    assert frequency_ok(counts, np.array([0.25, 0.0, 0.75]), n)  # weights 1 : 0 : 3
    assert not frequency_ok(counts, np.array([0.5, 0.0, 0.5]), n)  # negative control: the unweighted draw


def test_step_autoreset():
    params = je.make_params(LAB, "c0", horizon=3)
    step = jax.jit(je.step_autoreset)
    start = je.EnvState(*map(jnp.int32, (3, 5, 1)), jnp.int32(0))
    key = jax.random.key(4)
    # Reaching the exit: the finished step's reward, then a fresh episode.
    no_slip = je.make_params(replace(LAB, slip=0.0), "c0", horizon=3)
    out = step(key, start, jnp.int32(0), no_slip)
    assert (float(out.reward), bool(out.terminated)) == (1.0, True)
    assert tuple(map(int, out.obs)) == (1, 1, 0) and int(out.state.t) == 0
    # Running out of time: truncated at t = 3, then reset.
    s = je.EnvState(*map(jnp.int32, (10, 12, 1)), jnp.int32(2))
    out = step(key, s, jnp.int32(0), params)
    assert bool(out.truncated) and not bool(out.terminated) and int(out.state.t) == 0
    # Otherwise the episode goes on.
    s = je.EnvState(*map(jnp.int32, (10, 12, 1)), jnp.int32(0))
    out = step(key, s, jnp.int32(0), params)
    assert not bool(out.truncated | out.terminated) and int(out.state.t) == 1


def test_observations_match_minigrid():
    params = je.make_params(LAB)
    mdp = tabular_model(LAB)
    xs = jnp.array([s[0] for s in mdp.states])
    ys = jnp.array([s[1] for s in mdp.states])
    ds = jnp.array([s[2] for s in mdp.states])
    state = je.EnvState(xs, ys, ds, jnp.zeros_like(xs))
    assert np.array_equal(np.asarray(je.state_index(state, params)), np.arange(mdp.n_states))
    hot = np.asarray(je.onehot(state, params))
    # by hand: one-hot of x, then y, then d, concatenated (20 + 20 + 4 entries)
    want = np.zeros_like(hot)
    want[np.arange(mdp.n_states), xs] = 1
    want[np.arange(mdp.n_states), 20 + np.asarray(ys)] = 1
    want[np.arange(mdp.n_states), 40 + np.asarray(ds)] = 1
    assert np.array_equal(hot, want)
    env = LabyrinthEnv(LAB, observation="onehot")
    env.reset(seed=0)
    for i in range(0, mdp.n_states, 37):
        env.set_state(mdp.states[i])
        assert np.array_equal(env.gen_obs(), hot[i])
    assert np.array_equal(np.asarray(je.observe(state)), np.array(mdp.states))
