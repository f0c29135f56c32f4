"""The ball labyrinth as a functional JAX environment whose physics is MuJoCo on the host.

JAX PPO (`vcrl.learn.ppo`) runs its rollouts inside `jit` and `vmap`; here
each `reset` and `step` is a `jax.pure_callback` into `vcrl.envs.ball_sim`,
which samples entry states, steps the whole batch of balls in one
`mujoco.rollout` call and judges the outcome.  So training runs on the very
dynamics, outcome and reward that vcrl's rollouts certify; JAX carries the
state in float32 between decisions (MuJoCo computes in float64), so a
training trajectory differs from a float64 one by rounding.

    reset, step, features = functional_env(lab)
    params = BallParams.of(lab, "c4")
    state, obs = reset(key, params)
    out = step(key, state, action, params)   # Step(state, obs, reward, terminated, truncated)

The parameters are array data (entry and exit point, T_c, and the world:
which of the labyrinths given to `functional_env` the ball rolls in), so one
compiled PPO update serves every subsystem, also when each trains in its
room's local model (`vcrl.envs.ball_local`).
"""

from __future__ import annotations

import os

from vcrl.jaxsetup import jax_defaults

os.environ.update(jax_defaults())  # before JAX is imported: the CPU, and the compilation cache

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vcrl.envs.ball import BallLabyrinth
from vcrl.envs.ball_sim import N_OBS, BallSim, features, judge, sample_entries


class BallParams(NamedTuple):
    entry: jax.Array  # (2,) the entry point, m
    exit: jax.Array  # (2,) the exit point, m
    horizon: jax.Array  # T_c, decisions
    world: jax.Array  # the index of the labyrinth (of those given to `functional_env`) the ball rolls in

    @classmethod
    def of(cls, lab: BallLabyrinth, name: str, world: int = 0) -> BallParams:
        c = lab.subsystem(name)
        return cls(
            jnp.asarray(lab.points[c.entry], jnp.float32),
            jnp.asarray(lab.points[c.exit], jnp.float32),
            jnp.asarray(c.horizon, jnp.int32),
            jnp.asarray(world, jnp.int32),
        )


class BallState(NamedTuple):
    pos: jax.Array  # (2,)
    vel: jax.Array  # (2,)
    t: jax.Array  # decisions taken
    obs: jax.Array  # (N_OBS,) the policy's input at this state


class Step(NamedTuple):
    state: BallState
    obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array


def functional_env(lab: BallLabyrinth | Sequence[BallLabyrinth], sim: BallSim | Sequence[BallSim] | None = None):
    """(reset, step, features) of `lab`, or of several labyrinths told apart by `BallParams.world`, for
    `vcrl.learn.ppo.FunctionalEnv` (module docstring).  The labyrinths share one entry condition."""
    labs = [lab] if isinstance(lab, BallLabyrinth) else list(lab)
    sims = [sim] if isinstance(sim, BallSim) else list(sim) if sim is not None else [BallSim(x) for x in labs]
    f32 = jnp.float32
    cond = labs[0].entry

    def host_reset(seed, entry, exit_, world):
        shape = seed.shape
        rng = np.random.default_rng(np.asarray(seed, dtype=np.uint32).reshape(-1).tolist())
        pos, vel = sample_entries(rng, int(np.prod(shape)), [0.0, 0.0], cond.radius, cond.speed)
        pos = pos + np.asarray(entry, np.float64).reshape(-1, 2)
        target = np.asarray(exit_, np.float64).reshape(-1, 2)
        worlds = np.asarray(world).reshape(-1)
        obs = np.empty((len(pos), N_OBS), np.float32)
        for w in np.unique(worlds):
            sel = worlds == w
            obs[sel] = features(labs[w], pos[sel], vel[sel], target[sel])
        return (
            pos.reshape(shape + (2,)).astype(np.float32),
            vel.reshape(shape + (2,)).astype(np.float32),
            obs.reshape(shape + (N_OBS,)),
        )

    def host_step(pos, vel, action, exit_, world):
        shape = pos.shape[:-1]
        pos = np.asarray(pos, np.float64).reshape(-1, 2)
        vel = np.asarray(vel, np.float64).reshape(-1, 2)
        action = np.asarray(action).reshape(-1, 2)
        target = np.asarray(exit_, np.float64).reshape(-1, 2)
        worlds = np.asarray(world).reshape(-1)
        n = len(pos)
        end_p, end_v = np.empty((n, 2)), np.empty((n, 2))
        outcome, reward = np.empty(n, np.int32), np.empty(n, np.float32)
        obs = np.empty((n, N_OBS), np.float32)
        for w in np.unique(worlds):
            sel = worlds == w
            pos_k, vel_k = sims[w].advance(pos[sel], vel[sel], action[sel])
            outcome[sel], reward[sel] = judge(labs[w], pos[sel], vel[sel], pos_k, vel_k, target[sel])
            end_p[sel], end_v[sel] = pos_k[:, -1], vel_k[:, -1]
            obs[sel] = features(labs[w], end_p[sel], end_v[sel], target[sel])
        return (
            end_p.reshape(shape + (2,)).astype(np.float32),
            end_v.reshape(shape + (2,)).astype(np.float32),
            outcome.reshape(shape),
            reward.reshape(shape),
            obs.reshape(shape + (N_OBS,)),
        )

    def reset(key, params: BallParams):
        seed = jax.random.bits(key, (), jnp.uint32)
        shapes = (jax.ShapeDtypeStruct((2,), f32), jax.ShapeDtypeStruct((2,), f32), jax.ShapeDtypeStruct((N_OBS,), f32))
        pos, vel, obs = jax.pure_callback(
            host_reset, shapes, seed, params.entry, params.exit, params.world, vmap_method="broadcast_all"
        )
        return BallState(pos, vel, jnp.zeros((), jnp.int32), obs), obs

    def step(key, state: BallState, action, params: BallParams):
        shapes = (
            jax.ShapeDtypeStruct((2,), f32),
            jax.ShapeDtypeStruct((2,), f32),
            jax.ShapeDtypeStruct((), jnp.int32),
            jax.ShapeDtypeStruct((), f32),
            jax.ShapeDtypeStruct((N_OBS,), f32),
        )
        pos, vel, outcome, reward, obs = jax.pure_callback(
            host_step,
            shapes,
            state.pos,
            state.vel,
            action.astype(f32),
            params.exit,
            params.world,
            vmap_method="broadcast_all",
        )
        t = state.t + 1
        terminated = outcome != 0
        truncated = ~terminated & (t >= params.horizon)
        return Step(BallState(pos, vel, t, obs), obs, reward, terminated, truncated)

    def feats(state: BallState, params: BallParams):
        return state.obs

    return reset, step, feats
