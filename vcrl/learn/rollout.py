"""Batched rollouts of a trained policy in a functional JAX environment, counting successes per start state."""

from __future__ import annotations

import os

from vcrl.jaxsetup import jax_defaults

os.environ.update(jax_defaults())  # before JAX is imported: the CPU, and the compilation cache

from functools import cache

import jax
import jax.numpy as jnp
import numpy as np

from vcrl.learn.ppo import PPO, sample


def rollout_counts(algo: PPO, params, env_params, starts: np.ndarray, n_per_start: int, max_steps: int, seed: int):
    """Run `n_per_start` episodes of the stochastic policy from each start row; return (successes, steps).

    An episode ends on success (reward > 0), on failure (termination without
    reward) or after `max_steps` steps (the horizon); `successes[i]` counts the
    episodes from `starts[i]` that succeeded and `steps` is the total number
    of environment steps taken.
    """
    starts = np.asarray(starts)
    rows = np.repeat(starts, n_per_start, axis=0)
    succ, steps = _rollout_fn(algo, int(max_steps))(params, env_params, jnp.asarray(rows), jax.random.PRNGKey(seed))
    succ = np.asarray(succ).reshape(len(starts), n_per_start).sum(axis=1)
    return succ.astype(np.int64), int(np.asarray(steps).sum())


@cache
def _rollout_fn(algo: PPO, max_steps: int):
    env, net, cont = algo.env, algo.network, algo.continuous
    if env.start is None:
        raise ValueError("the environment has no `start` function, so it cannot start from given states")

    @jax.jit
    def run(params, env_params, rows, key):
        n = rows.shape[0]
        state = jax.vmap(env.start, in_axes=(0, None))(rows, env_params)

        def body(carry, _):
            state, done, success, steps, key = carry
            key, k_act, k_step = jax.random.split(key, 3)
            feats = jax.vmap(env.features, in_axes=(0, None))(state, env_params)
            dist, _ = net.apply(params, feats)
            action = sample(k_act, dist, cont)
            if cont:
                action = jnp.clip(action, env.action_low, env.action_high)
            out = jax.vmap(env.step, in_axes=(0, 0, 0, None))(jax.random.split(k_step, n), state, action, env_params)
            live = ~done
            success = success | (live & (out.reward > 0))
            steps = steps + live.astype(jnp.int32)
            done = done | out.terminated | out.truncated
            state = jax.tree.map(
                lambda new, old: jnp.where(live.reshape(live.shape + (1,) * (new.ndim - 1)), new, old), out.state, state
            )
            return (state, done, success, steps, key), None

        zeros = jnp.zeros(n, bool)
        init = (state, zeros, zeros, jnp.zeros(n, jnp.int32), key)
        (_, _, success, steps, _), _ = jax.lax.scan(body, init, None, max_steps)
        return success, steps

    return run
