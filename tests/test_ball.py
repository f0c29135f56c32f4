"""The continuous labyrinth on MuJoCo: the Gymnasium env, the model's geometry and physics against oracles written
here (the map's characters, the analytic and discrete solutions of m dv/dt = F - b v, cell arithmetic), the ball
file's errors, the entry sampler, and the benchmark-only MJX env against BallSim.  Real MuJoCo throughout."""

from __future__ import annotations

import dataclasses
import math

import gymnasium
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import stats

import vcrl  # noqa: F401  (registers the Gymnasium ids)
from vcrl.envs.ball import BallError, Reward, ball_from_text, load_ball, mjcf
from vcrl.envs.ball_gym import BallLabyrinthEnv
from vcrl.envs.ball_sim import N_OBS, BallSim, Strata, judge, sample_entries


@pytest.fixture(scope="module")
def lab():
    return load_ball("labyrinth-continuous")


@pytest.fixture(scope="module")
def sim(lab):
    return BallSim(lab)


def map_cells(lab, char: str) -> np.ndarray:
    """(height, width) booleans read from the layout's map characters."""
    return np.array([[c == char for c in row] for row in lab.layout.rows])


def cell_squares(lab, char: str) -> np.ndarray:
    """(n, 4) squares (x0, y0, x1, y1) of the map cells showing `char`: cell (i, j) is [i s, (i+1) s] x
    [-(j+1) s, -j s]."""
    s = lab.physics.cell
    j, i = np.nonzero(map_cells(lab, char))
    return np.stack([i * s, -(j + 1) * s, (i + 1) * s, -j * s], axis=1).astype(np.float64)


def distance_to_squares(xy: np.ndarray, sq: np.ndarray) -> np.ndarray:
    """Distance from each point (..., 2) to the nearest of the squares (n, 4) (0 inside one)."""
    x, y = xy[..., 0, None], xy[..., 1, None]
    dx = np.maximum.reduce([sq[:, 0] - x, np.zeros_like(x - sq[:, 0]), x - sq[:, 2]])
    dy = np.maximum.reduce([sq[:, 1] - y, np.zeros_like(y - sq[:, 1]), y - sq[:, 3]])
    return np.hypot(dx, dy).min(axis=-1)


def in_char_cell(lab, xy: np.ndarray, char: str) -> np.ndarray:
    s = lab.physics.cell
    i, j = np.floor(xy[..., 0] / s).astype(int), np.floor(-xy[..., 1] / s).astype(int)
    return map_cells(lab, char)[j, i]


# ---------------------------------------------------------------- the Gymnasium env


@pytest.mark.parametrize("subsystem", ["c0", None])
def test_check_env(lab, subsystem):
    env = gymnasium.make("vcrl/BallLabyrinth-v0", lab_or_name=lab, subsystem=subsystem, render_mode="rgb_array")
    env = env.unwrapped
    check_env(env, skip_render_check=False)
    obs, info = env.reset(seed=3)
    centre = lab.points[lab.subsystem(subsystem).entry if subsystem else lab.start]
    assert np.hypot(*(info["pos"] - centre)) <= lab.entry.radius and np.hypot(*info["vel"]) <= lab.entry.speed
    assert env.horizon == (lab.subsystem(subsystem).horizon if subsystem else lab.task_horizon)
    assert env.render().shape == (20 * 16, 20 * 16, 3)


def test_registered_id():
    env = gymnasium.make("vcrl/BallLabyrinth-v0", subsystem="c0")
    assert isinstance(env.unwrapped, BallLabyrinthEnv) and env.unwrapped.subsystem == "c0"
    obs, _ = env.reset(seed=0)
    assert obs.shape == (N_OBS,) and obs.dtype == np.float32


def test_truncation_at_the_horizon(lab):
    env = BallLabyrinthEnv(lab, subsystem="c0")
    env.horizon = 3  # the rule, on a short horizon
    env.reset(options={"pos": lab.points["start"]})
    flags = [env.step(np.zeros(2, np.float32))[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]


# ---------------------------------------------------------------- geometry and physics


def test_wall_boxes_cover_exactly_the_wall_cells(lab):
    model = mujoco.MjModel.from_xml_string(mjcf(lab))
    s = lab.physics.cell
    walls = [
        k
        for k in range(model.ngeom)
        if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, k) or "").startswith("wall")
    ]
    assert walls
    pos, size = model.geom_pos[walls, :2], model.geom_size[walls, :2]
    lo, hi = (pos - size) / s, (pos + size) / s
    np.testing.assert_allclose(lo, np.round(lo), atol=1e-9)  # boxes end on cell boundaries
    np.testing.assert_allclose(hi, np.round(hi), atol=1e-9)
    h, w = lab.layout.height, lab.layout.width
    covered = np.zeros((h, w), int)
    for (x0, y0), (x1, y1) in zip(np.round(lo).astype(int), np.round(hi).astype(int)):
        covered[-y1:-y0, x0:x1] += 1  # x in [x0, x1) columns, y in [y0, y1) -> rows -y1 .. -y0 - 1
    np.testing.assert_array_equal(covered, map_cells(lab, "#").astype(int))  # every wall cell once, nothing else
    assert all(model.geom_contype[k] and model.geom_conaffinity[k] for k in walls)


def test_full_force_into_walls_never_passes_them(lab, sim):
    r = lab.physics.radius
    cases = [  # (start, action) next to a wall: west, north, north-west corner, east, south
        ((3.0, -3.0), (-1.0, 0.0)),
        ((3.0, -3.0), (0.0, 1.0)),
        ((3.0, -3.0), (-1.0, 1.0)),
        ((9.0, -3.0), (1.0, 0.0)),
        ((3.0, -9.0), (0.0, -1.0)),
        ((9.0, -9.0), (1.0, -1.0)),
    ]
    pos = np.array([c[0] for c in cases])
    vel = np.zeros_like(pos)
    act = np.array([c[1] for c in cases])
    walls = cell_squares(lab, "#")
    closest = np.full(len(cases), np.inf)
    for _ in range(100):
        pos_k, vel_k = sim.advance(pos, vel, act)
        d = distance_to_squares(pos_k, walls)
        assert (d >= r - 0.05).all(), d.min()
        assert not in_char_cell(lab, pos_k, "#").any()
        closest = np.minimum(closest, d.min(axis=1))
        pos, vel = pos_k[:, -1], vel_k[:, -1]
    assert (closest < r + 0.01).all(), closest  # every ball did reach its wall


@pytest.mark.parametrize("action", [(1.0, 0.0), (0.6, -0.8), (2.0, 0.0), (-0.3, 0.2)])
def test_free_motion_matches_the_damped_solution(lab, sim, action):
    p = lab.physics
    m, b, dt = p.mass, p.damping, p.timestep
    a = np.asarray(action)
    force = p.force * a / max(1.0, np.linalg.norm(a))  # the disc action
    x0 = np.array([10.0, -35.0])  # the open bottom room
    pos, vel = x0[None], np.zeros((1, 2))
    traj_x, traj_v = [], []
    for _ in range(20):
        pos_k, vel_k = sim.advance(pos, vel, a[None])
        traj_x.append(pos_k[0])
        traj_v.append(vel_k[0])
        pos, vel = pos_k[:, -1], vel_k[:, -1]
    xs, vs = np.concatenate(traj_x), np.concatenate(traj_v)
    # the discrete oracle: Euler, implicit in the damping
    x, v, dx, dv = x0.copy(), np.zeros(2), [], []
    for _ in range(len(xs)):
        v = (m * v + dt * force) / (m + dt * b)
        x = x + dt * v
        dx.append(x)
        dv.append(v)
    np.testing.assert_allclose(vs, np.array(dv), atol=1e-9, rtol=0)
    np.testing.assert_allclose(xs, np.array(dx), atol=1e-9, rtol=0)
    # the continuous solution of m dv/dt = F - b v from rest
    t = dt * np.arange(1, len(xs) + 1)[:, None]
    e = np.exp(-b * t / m)
    np.testing.assert_allclose(vs, force / b * (1 - e), atol=1e-2, rtol=0)
    np.testing.assert_allclose(xs, x0 + force / b * (t - m / b * (1 - e)), atol=1e-2, rtol=0)
    assert np.linalg.norm(xs[-1] - x0) > 0.5 * np.linalg.norm(force)  # it did move


def test_lava_ends_the_episode_on_the_step_the_centre_enters(lab, sim):
    # lava cells (2..4, 7): x in [4, 10], y in [-16, -14]; the ball starts above them at rest, pushed south
    in_lava = lambda xy: (xy[..., 0] > 4) & (xy[..., 0] < 10) & (xy[..., 1] < -14) & (xy[..., 1] > -16)
    start = np.array([7.0, -13.2])
    pos, vel, push = start[None], np.zeros((1, 2)), np.array([[0.0, -1.0]])
    first = None
    for d in range(50):
        pos_k, vel_k = sim.advance(pos, vel, push)
        if in_lava(pos_k[0]).any():
            first = d
            break
        pos, vel = pos_k[:, -1], vel_k[:, -1]
    assert first is not None and first > 0
    env = BallLabyrinthEnv(lab, subsystem="c4")
    env.reset(options={"pos": start})
    for d in range(first):
        _, _, terminated, truncated, info = env.step(push[0])
        assert not terminated and not truncated and "vcrl_outcome" not in info
    _, reward, terminated, _, info = env.step(push[0])
    assert terminated and info["vcrl_outcome"] == "lava" and reward == lab.reward.lava
    # checked at every physics step: a fast ball that clips the lava's corner (10, -14) within one decision
    pos0, vel0 = np.array([[9.95, -13.99]]), np.array([[1.0, -0.5]])
    pos_k, vel_k = sim.advance(pos0, vel0, np.zeros((1, 2)))
    assert in_lava(pos_k[0]).any() and not in_lava(pos_k[0, -1]) and not in_lava(pos0[0])
    outcome, reward = judge(lab, pos0, vel0, pos_k, vel_k, lab.points["p5_10"])
    assert outcome[0] == -1 and reward[0] == lab.reward.lava


def test_exit_needs_radius_and_speed(lab, sim):
    env = BallLabyrinthEnv(lab, subsystem="c0")
    ex = np.asarray(lab.points[lab.subsystem("c0").exit])  # the door (3, 5): walls east and west of it
    # a fast ball through the exit disc, north through the door: inside the disc after several decisions, never a success
    env.reset(options={"pos": ex + (0.0, -0.45), "vel": (0.0, 1.5)})
    inside = 0
    for _ in range(8):
        _, _, terminated, _, info = env.step(np.zeros(2, np.float32))
        assert not terminated and "vcrl_outcome" not in info
        inside += np.hypot(*(info["pos"] - ex)) <= lab.exit.radius
    assert inside >= 3
    # slow and inside: success; at rest just outside: running
    env.reset(options={"pos": ex + (0.0, -0.3), "vel": (0.0, 0.3)})
    _, reward, terminated, _, info = env.step(np.zeros(2, np.float32))
    assert terminated and info["vcrl_outcome"] == "exit" and reward == lab.reward.success
    env.reset(options={"pos": ex + (0.0, -0.6)})
    _, reward, terminated, _, info = env.step(np.zeros(2, np.float32))
    assert not terminated and "vcrl_outcome" not in info and reward != lab.reward.success
    # the whole task's success is the goal's condition
    task = BallLabyrinthEnv(lab, subsystem=None)
    task.reset(options={"pos": lab.points[lab.goal]})
    _, _, terminated, _, info = task.step(np.zeros(2, np.float32))
    assert terminated and info["vcrl_outcome"] == "exit"


# ---------------------------------------------------------------- ball files


GOOD = "layout: labyrinth\nphysics: {cell: 2.0, radius: 0.25, force: 1.0}\n"


@pytest.mark.parametrize(
    "text, words",
    [
        ("layout: labyrinth\nphysics: {radius: 0}\n", "radius"),
        ("layout: labyrinth\nphysics: {radius: -0.1}\n", "radius"),
        ("layout: labyrinth\nphysics: {force: 0}\n", "force"),
        ("layout: labyrinth\nphysics: {force: -1.0}\n", "force"),
        ("layout: labyrinth\nphysics: {cell: 0.5, radius: 0.25}\n", "corridor"),
        ("layout: labyrinth\nphysics: {cell: 2.0}\nentry: {radius: 1.2}\n", "overlaps a wall"),
        ("layout: labyrinth\nentry: {radius: 0.3}\nexit: {radius: 0.5}\n", "not composable"),
        ("layout: labyrinth\nentry: {speed: 0.2}\nexit: {speed: 0.5}\n", "not composable"),
        (GOOD + "colour: red\n", "unknown key(s) colour"),
        ("layout: labyrinth\nphysics: {frction: 1}\n", "unknown physics key(s) frction"),
    ],
)
def test_bad_ball_files(text, words):
    with pytest.raises(BallError) as err:
        ball_from_text(text, "bad.yaml")
    msg = str(err.value)
    assert "\n" not in msg and words in msg and msg.startswith("bad.yaml"), msg


def test_good_ball_file_loads():
    lab = ball_from_text(GOOD, "good.yaml")
    assert lab.physics.radius == 0.25 and len(lab.subsystems) == 12


# ---------------------------------------------------------------- entry sampling


def strata_of(pos, vel, center, radius, speed, strata):
    """Each draw's (ring, sector, speed bin), recovered from the draw itself."""
    d = pos - np.asarray(center)
    u_r = np.clip((d**2).sum(axis=1) / radius**2, 0, 1 - 1e-12)
    u_a = np.mod(np.arctan2(d[:, 1], d[:, 0]), 2 * np.pi) / (2 * np.pi)
    u_v = np.clip(np.hypot(*vel.T) / speed, 0, 1 - 1e-12)
    ring = np.floor(u_r * strata.rings).astype(int)
    sector = np.floor(u_a * strata.sectors).astype(int) % strata.sectors
    vbin = np.floor(u_v * strata.speeds).astype(int)
    return (ring * strata.sectors + sector) * strata.speeds + vbin, u_r, u_a


@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(1, 3000),
    rings=st.integers(1, 4),
    sectors=st.integers(1, 6),
    speeds=st.integers(1, 3),
    cx=st.floats(-50, 50),
    cy=st.floats(-50, 50),
    radius=st.floats(0.05, 3.0),
    speed=st.floats(0.05, 3.0),
)
def test_stratified_entries(n, rings, sectors, speeds, cx, cy, radius, speed):
    strata = Strata(rings, sectors, speeds)
    rng = np.random.default_rng(12345)  # a fixed seed: the KS levels below are then fixed too
    pos, vel = sample_entries(rng, n, (cx, cy), radius, speed, strata)
    assert pos.shape == vel.shape == (n, 2)
    assert (np.hypot(pos[:, 0] - cx, pos[:, 1] - cy) <= radius * (1 + 1e-9)).all()
    assert (np.hypot(*vel.T) <= speed * (1 + 1e-9)).all()
    cell, u_r, u_a = strata_of(pos, vel, (cx, cy), radius, speed, strata)
    counts = np.bincount(cell, minlength=strata.n)
    assert counts.sum() == n and set(counts.tolist()) <= {n // strata.n, n // strata.n + 1}, counts
    if n >= 50:
        assert stats.kstest(u_r, "uniform").pvalue > 1e-4
        assert stats.kstest(u_a, "uniform").pvalue > 1e-4


def test_unstratified_entries_are_uniform():
    rng = np.random.default_rng(7)
    pos, vel = sample_entries(rng, 4000, (3.0, -3.0), 0.5, 0.5)
    d = pos - (3.0, -3.0)
    assert stats.kstest((d**2).sum(axis=1) / 0.25, "uniform").pvalue > 1e-4
    assert stats.kstest(np.mod(np.arctan2(d[:, 1], d[:, 0]), 2 * np.pi) / (2 * np.pi), "uniform").pvalue > 1e-4
    assert stats.kstest(np.hypot(*vel.T) / 0.5, "uniform").pvalue > 1e-4


# ---------------------------------------------------------------- the benchmark-only MJX env


def _decisions(lab, n=8, seed=0):
    rng = np.random.default_rng(seed)
    pos, vel = sample_entries(rng, n, lab.points["start"], lab.entry.radius, lab.entry.speed)
    acts = np.clip(rng.normal(0.0, 1.0, (50, n, 2)) + (-0.5, 0.5), -1, 1)  # drifts into the north-west corner
    return pos, vel, acts


def test_mjx_matches_ballsim_float32(lab, sim):
    """In float32 (the benchmark's precision), from BallSim's state at each of 50 decisions, walls included."""
    from vcrl.envs.ball_mjx import mjx_advance

    advance = jax.jit(jax.vmap(mjx_advance(lab, sim)))
    pos, vel, acts = _decisions(lab)
    pos, vel = pos.astype(np.float32).astype(np.float64), vel.astype(np.float32).astype(np.float64)
    touched = 0
    for a in acts.astype(np.float32):
        pos_k, vel_k = sim.advance(pos, vel, a)
        q, w = advance(jnp.asarray(pos, jnp.float32), jnp.asarray(vel, jnp.float32), jnp.asarray(a))
        np.testing.assert_allclose(np.asarray(q), pos_k, atol=1e-4, rtol=0)
        np.testing.assert_allclose(np.asarray(w), vel_k, atol=1e-4, rtol=0)
        touched += int((distance_to_squares(pos_k, cell_squares(lab, "#")) < lab.physics.radius + 1e-3).sum())
        pos, vel = (
            pos_k[:, -1].astype(np.float32).astype(np.float64),
            vel_k[:, -1].astype(np.float32).astype(np.float64),
        )
    assert touched > 0  # contacts were part of it


def test_mjx_matches_ballsim_float64_trajectories(lab, sim):
    """In float64, MJX's own 50-decision trajectories are BallSim's (the same model and solver)."""
    from vcrl.envs.ball_mjx import mjx_advance

    pos, vel, acts = _decisions(lab, seed=1)
    with jax.enable_x64(True):
        advance = jax.jit(jax.vmap(mjx_advance(lab, sim)))
        q, w = jnp.asarray(pos), jnp.asarray(vel)
        for a in acts:
            pos_k, vel_k = sim.advance(pos, vel, a)
            qk, wk = advance(q, w, jnp.asarray(a))
            np.testing.assert_allclose(np.asarray(qk), pos_k, atol=1e-9, rtol=0)
            np.testing.assert_allclose(np.asarray(wk), vel_k, atol=1e-9, rtol=0)
            pos, vel, q, w = pos_k[:, -1], vel_k[:, -1], qk[:, -1], wk[:, -1]


@pytest.mark.parametrize("reward", [None, Reward(progress=0.0), Reward(progress=0.3, brake=0.5)])
def test_mjx_judge_and_features_match(lab, sim, reward):
    from vcrl.envs.ball_mjx import jnp_rules
    from vcrl.envs.ball_sim import features

    lab = lab if reward is None else dataclasses.replace(lab, reward=reward)
    feats, jjudge = jnp_rules(lab)
    target = np.asarray(lab.points["p5_10"])
    cases = [  # (pos, vel, action): lava clipped mid-decision, lava entered, exit reached, fast through, running
        ((9.95, -13.99), (1.0, -0.5), (0.0, 0.0)),
        ((7.0, -13.95), (0.0, -1.0), (0.0, -1.0)),
        (tuple(target + 0.1), (0.1, 0.0), (0.0, 0.0)),
        (tuple(target), (1.5, 0.0), (0.0, 0.0)),
        ((7.0, -11.0), (0.0, 0.0), (0.3, -0.5)),
    ]
    pos0, vel0, act = (np.array(c, dtype=np.float64) for c in zip(*cases))
    pos_k, vel_k = sim.advance(pos0, vel0, act)
    outcome, reward = judge(lab, pos0, vel0, pos_k, vel_k, target)
    assert sorted(set(outcome.tolist())) == [-1, 0, 1]
    for k in range(len(cases)):
        o, r = jjudge(
            jnp.asarray(pos0[k], jnp.float32),
            jnp.asarray(vel0[k], jnp.float32),
            jnp.asarray(pos_k[k], jnp.float32),
            jnp.asarray(vel_k[k], jnp.float32),
            jnp.asarray(target, jnp.float32),
        )
        assert int(o) == outcome[k] and float(r) == pytest.approx(reward[k], abs=1e-6)
        f = feats(
            jnp.asarray(pos_k[k, -1], jnp.float32),
            jnp.asarray(vel_k[k, -1], jnp.float32),
            jnp.asarray(target, jnp.float32),
        )
        np.testing.assert_allclose(np.asarray(f), features(lab, pos_k[k, -1], vel_k[k, -1], target)[0], atol=1e-6)
    assert math.isfinite(float(reward.sum()))
