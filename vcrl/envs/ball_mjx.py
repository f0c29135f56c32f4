"""The ball labyrinth on MJX (MuJoCo in JAX): a functional env for throughput benchmarks only.

BENCHMARK-ONLY.  vcrl trains and certifies on `vcrl.envs.ball_sim` (MuJoCo's
C engine, float64) through `vcrl.envs.ball_jax`; this module exists to
measure what stepping the same model inside the jitted PPO update costs
(`benchmarks/bench_ball_paths.py`).  Its physics is the same MJCF model
(`vcrl.envs.ball.mjcf`) put on the device with `mujoco.mjx.put_model`, one
decision being `decision_steps` calls of `mjx.step` under `vmap`, in float32
(JAX's default).  `tests/test_ball.py` checks it against `BallSim` over 50
decisions with wall contacts: in float32 each decision from BallSim's state
agrees to 1e-4 (chained float32 trajectories drift further where the ball is
pressed into a wall: the contact is stiff), and in float64 (`jax.enable_x64`)
whole trajectories agree to 1e-9.  Its judge and features re-express
`ball_sim.judge` and `ball_sim.features` in jax.numpy (the same rules: lava
at any physics step, outside the map counting as lava; exit within the exit
radius at at most the exit speed; the ball file's reward, its `progress`
shaping read from `ball_sim.geodesic`'s path lengths tabulated per exit
point), and its entry states are drawn from the same distribution as
`sample_entries` but from JAX's random stream, so its episodes are not
BallSim's draw for draw.

    reset, step, features = functional_env(lab)
    params = BallParams.of(lab, "c0")       # vcrl.envs.ball_jax's parameters
"""

from __future__ import annotations

import os

from vcrl.jaxsetup import jax_defaults

os.environ.update(jax_defaults())  # before JAX is imported: the CPU, and the compilation cache

import jax
import jax.numpy as jnp
import numpy as np

from vcrl.envs.ball import BallLabyrinth
from vcrl.envs.ball_jax import BallParams, BallState, Step
from vcrl.envs.ball_sim import BallSim

__all__ = ["BallParams", "functional_env", "jnp_rules", "mjx_advance"]


def _model(lab: BallLabyrinth, sim: BallSim | None = None):
    from mujoco import mjx

    return mjx.put_model((sim or BallSim(lab)).model)


def mjx_advance(lab: BallLabyrinth, sim: BallSim | None = None):
    """`advance(pos, vel, action) -> (pos_k, vel_k)` for one ball (vmap it for a batch): positions and
    velocities after each of the decision's physics steps, (k, 2) each, as `BallSim.advance` per ball."""
    from mujoco import mjx

    p = lab.physics
    model = _model(lab, sim)
    data0 = mjx.make_data(model)

    def force(action):
        a = jnp.clip(action, -1.0, 1.0)
        if p.action == "disc":
            a = a / jnp.maximum(1.0, jnp.linalg.norm(a))
        return p.force * a

    def advance(pos, vel, action):
        d = data0.replace(qpos=pos.astype(data0.qpos.dtype), qvel=vel.astype(data0.qvel.dtype))
        d = d.replace(ctrl=force(action).astype(data0.ctrl.dtype))

        def physics_step(d, _):
            d = mjx.step(model, d)
            return d, (d.qpos, d.qvel)

        _, (pos_k, vel_k) = jax.lax.scan(physics_step, d, None, p.decision_steps)
        return pos_k, vel_k

    return advance


def jnp_rules(lab: BallLabyrinth):
    """(features, judge) in jax.numpy for one ball: `features(pos, vel, target) -> (N_OBS,)` as `ball_sim.features`,
    and `judge(pos0, vel0, pos_k, vel_k, exit_point) -> (outcome, reward)` as `ball_sim.judge` (pos_k, vel_k:
    (k, 2), the decision's physics steps).  The `progress` shaping's path lengths are `ball_sim.geodesic`'s,
    tabulated on its grid for every exit point of the labyrinth (the goal included)."""
    from vcrl.envs.ball_sim import GEODESIC_RESOLUTION, geodesic

    f32 = jnp.float32
    rw, ph = lab.reward, lab.physics
    lava = jnp.asarray(lab.lava_mask)
    h, w = lab.lava_mask.shape
    width, height = lab.size
    half = max(width, height) / 2
    centre = jnp.asarray([width / 2, -height / 2], f32)
    vscale = ph.top_speed if np.isfinite(ph.top_speed) else 1.0
    if rw.progress:  # geodesic's field per exit point, read at its grid nodes' centres
        res = ph.cell / GEODESIC_RESOLUTION
        gw, gh = w * GEODESIC_RESOLUTION, h * GEODESIC_RESOLUTION
        gx, gy = np.meshgrid((np.arange(gw) + 0.5) * res, -(np.arange(gh) + 0.5) * res)
        nodes = np.stack([gx, gy], axis=-1).reshape(-1, 2)
        exits = sorted({lab.points[c.exit] for c in lab.subsystems} | {lab.points[lab.goal]})
        table = np.stack([geodesic(lab, np.asarray(t), nodes).reshape(gh, gw) for t in exits])
        exit_xy, fields = jnp.asarray(exits, f32), jnp.asarray(table, f32)

    def features(pos, vel, target):
        rel = jnp.clip((target - pos) / ph.cell, -3.0, 3.0)
        return jnp.concatenate([(pos - centre) / half, (target - centre) / half, vel / vscale, rel]).astype(f32)

    def in_lava(xy):  # (..., 2) -> (...,): centre on a lava cell or off the map
        i = jnp.floor(xy[..., 0] / ph.cell).astype(jnp.int32)
        j = jnp.floor(-xy[..., 1] / ph.cell).astype(jnp.int32)
        inside = (i >= 0) & (i < w) & (j >= 0) & (j < h)
        return ~inside | lava[jnp.clip(j, 0, h - 1), jnp.clip(i, 0, w - 1)]

    def potential(exit_point, pos, vel):  # ball_sim._potential
        field = fields[jnp.argmin(jnp.linalg.norm(exit_xy - exit_point, axis=1))]
        i = jnp.clip(jnp.floor(pos[0] / res).astype(jnp.int32), 0, gw - 1)
        j = jnp.clip(jnp.floor(-pos[1] / res).astype(jnp.int32), 0, gh - 1)
        d = field[j, i]
        return -d - rw.brake * jnp.linalg.norm(vel) * jnp.maximum(0.0, 1.0 - d / ph.cell)

    def judge(pos0, vel0, pos_k, vel_k, exit_point):
        failed = in_lava(pos_k).any()
        dist = jnp.linalg.norm(pos_k[-1] - exit_point)
        ok = (dist <= lab.exit.radius) & (jnp.linalg.norm(vel_k[-1]) <= lab.exit.speed) & ~failed
        reward = -rw.distance * dist
        if rw.progress:
            reward = reward + rw.progress * (
                potential(exit_point, pos_k[-1], vel_k[-1]) - potential(exit_point, pos0, vel0)
            )
        outcome = jnp.where(failed, -1, jnp.where(ok, 1, 0)).astype(jnp.int32)
        return outcome, jnp.where(failed, rw.lava, jnp.where(ok, rw.success, reward)).astype(f32)

    return features, judge


def functional_env(lab: BallLabyrinth, sim: BallSim | None = None):
    """(reset, step, features) of `lab` on MJX for `vcrl.learn.ppo.FunctionalEnv` (module docstring)."""
    advance = mjx_advance(lab, sim)
    features, judge = jnp_rules(lab)
    f32 = jnp.float32

    def reset(key, params: BallParams):
        k_r, k_a, k_v, k_b = jax.random.split(key, 4)
        r = lab.entry.radius * jnp.sqrt(jax.random.uniform(k_r))
        a = 2 * jnp.pi * jax.random.uniform(k_a)
        pos = params.entry + r * jnp.stack([jnp.cos(a), jnp.sin(a)])
        v = lab.entry.speed * jax.random.uniform(k_v)
        b = 2 * jnp.pi * jax.random.uniform(k_b)
        vel = v * jnp.stack([jnp.cos(b), jnp.sin(b)])
        obs = features(pos, vel, params.exit)
        return BallState(pos.astype(f32), vel.astype(f32), jnp.zeros((), jnp.int32), obs), obs

    def step(key, state: BallState, action, params: BallParams):
        pos_k, vel_k = advance(state.pos, state.vel, action)
        pos_k, vel_k = pos_k.astype(f32), vel_k.astype(f32)
        outcome, reward = judge(state.pos, state.vel, pos_k, vel_k, params.exit)
        t = state.t + 1
        terminated = outcome != 0
        truncated = ~terminated & (t >= params.horizon)
        obs = features(pos_k[-1], vel_k[-1], params.exit)
        return Step(BallState(pos_k[-1], vel_k[-1], t, obs), obs, reward, terminated, truncated)

    def feats(state: BallState, params: BallParams):
        return state.obs

    return reset, step, feats
