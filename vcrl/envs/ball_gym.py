"""The continuous labyrinth as a Gymnasium environment: one ball in MuJoCo, one decision per `step`.

    env = BallLabyrinthEnv("labyrinth-continuous", subsystem="c0")   # or gymnasium.make("vcrl/BallLabyrinth-v0")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

The dynamics, outcome and reward are those of `vcrl.envs.ball_sim` (`BallSim`
with a batch of one ball, `judge`, `features`), so this env, the JAX training
env and vcrl's rollouts agree step for step:

- subsystem mode (`subsystem='c0'`): `reset` draws the entry state with
  `sample_entries` and the env's `np_random` (uniform in the entry disc
  around the subsystem's entry point, speed uniform up to the entry speed);
  the target is the subsystem's exit point; reaching the exit condition
  (radius and speed) or the centre touching lava at any physics step ends
  the episode; it is truncated after the subsystem's T_c decisions;
- task mode (`subsystem=None`, the monolithic baseline): the same from the
  task's start point to the goal, truncated after `task_horizon` decisions.

Actions are in [-1, 1]^2 (the ball file's `action` maps them to a force);
observations are `ball_sim.features` (position, target, velocity, ...),
clipped to the observation space, whose bounds are the features' over
positions on the floor (a ball inside the map's walls is) and velocities up
to 1.5 times the larger of the top speed and the entry speed per axis (only
a state given to `reset` can be faster).
`info` holds `pos` and `vel` (float64, m and m/s), `t` (decisions taken) and,
on the step that ends the episode by an outcome, `vcrl_outcome` ('exit' or
'lava').  `reset(options={'pos': (x, y), 'vel': (vx, vy)})` starts from a
given state instead of a draw (vel defaults to rest).  `render_mode='rgb_array'`
draws the floor from above with NumPy (no OpenGL needed).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from vcrl.envs.ball import BallLabyrinth, load_ball
from vcrl.envs.ball_sim import BallSim, features, judge, sample_entries

ENV_ID = "vcrl/BallLabyrinth-v0"  # registered with Gymnasium by `import vcrl` (vcrl/registration.py)
OUTCOMES = {1: "exit", -1: "lava"}


class BallLabyrinthEnv(gym.Env):
    """A ball labyrinth subsystem (`subsystem='c0'`) or its whole task (None) as a Gymnasium env (module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        lab_or_name: BallLabyrinth | str | Path = "labyrinth-continuous",
        subsystem: str | None = None,
        render_mode: str | None = None,
    ):
        lab = lab_or_name if isinstance(lab_or_name, BallLabyrinth) else load_ball(lab_or_name)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unknown render_mode {render_mode!r}; use 'rgb_array' or None")
        self.lab = lab
        self.subsystem = subsystem
        self.render_mode = render_mode
        if subsystem is None:
            entry, exit_, self.horizon = lab.start, lab.goal, lab.task_horizon
        else:
            c = lab.subsystem(subsystem)
            entry, exit_, self.horizon = c.entry, c.exit, c.horizon
        self.entry_point = np.asarray(lab.points[entry], dtype=np.float64)
        self.target = np.asarray(lab.points[exit_], dtype=np.float64)
        self.sim = BallSim(lab)  # one simulator, a batch of one ball
        self.metadata = {**self.metadata, "render_fps": round(1.0 / lab.physics.decision_time)}
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        top = lab.physics.top_speed if np.isfinite(lab.physics.top_speed) else 1.0
        v = 1.5 * max(top, lab.entry.speed)  # no force drives the ball faster than the top speed
        low, high = _feature_bounds(lab, v)
        self.observation_space: spaces.Box = spaces.Box(low, high, dtype=np.float32)
        self.pos = self.entry_point.copy()
        self.vel = np.zeros(2)
        self.t = 0

    def _obs(self) -> np.ndarray:
        space = self.observation_space
        return np.clip(features(self.lab, self.pos, self.vel, self.target)[0], space.low, space.high)

    def _info(self) -> dict[str, Any]:
        return {"pos": self.pos.copy(), "vel": self.vel.copy(), "t": self.t}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        if "pos" in options:
            self.pos = np.asarray(options["pos"], dtype=np.float64).reshape(2).copy()
            self.vel = np.asarray(options.get("vel", (0.0, 0.0)), dtype=np.float64).reshape(2).copy()
        else:
            c = self.lab.entry
            pos, vel = sample_entries(self.np_random, 1, tuple(self.entry_point), c.radius, c.speed)
            self.pos, self.vel = pos[0], vel[0]
        self.t = 0
        return self._obs(), self._info()

    def step(self, action):
        pos_k, vel_k = self.sim.advance(self.pos[None], self.vel[None], np.asarray(action, dtype=np.float64)[None])
        outcome, reward = judge(self.lab, self.pos[None], self.vel[None], pos_k, vel_k, self.target)
        self.pos, self.vel = pos_k[0, -1].copy(), vel_k[0, -1].copy()
        self.t += 1
        terminated = bool(outcome[0] != 0)
        truncated = not terminated and self.t >= self.horizon
        info = self._info()
        if terminated:
            info["vcrl_outcome"] = OUTCOMES[int(outcome[0])]
        return self._obs(), float(reward[0]), terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return top_view(self.lab, self.pos, self.target)


def _feature_bounds(lab: BallLabyrinth, speed: float) -> tuple[np.ndarray, np.ndarray]:
    """Componentwise bounds of `features` over balls on the floor at speeds up to `speed` per axis, with any
    named point as the target: the features are affine or clipped in each input, so the extremes are at the
    floor's corners and the extreme velocities."""
    w, h = lab.size
    corners = np.array([(x, y) for x in (0.0, w) for y in (0.0, -h)])
    vels = np.array([(a, b) for a in (-speed, speed) for b in (-speed, speed)])
    pos = np.repeat(corners, len(vels), axis=0)
    vel = np.tile(vels, (len(corners), 1))
    rows = [features(lab, pos, vel, np.asarray(t)) for t in lab.points.values()]
    f = np.concatenate(rows)
    return f.min(axis=0), f.max(axis=0)


def top_view(lab: BallLabyrinth, pos, target, px: int = 16) -> np.ndarray:
    """An (H, W, 3) uint8 picture from above: walls grey, lava orange, the exit disc green, the ball blue."""
    h, w = lab.wall_mask.shape
    img = np.full((h * px, w * px, 3), 215, dtype=np.uint8)
    cells = np.repeat(np.repeat(np.stack([lab.wall_mask, lab.lava_mask]), px, axis=1), px, axis=2)
    img[cells[0]] = (115, 115, 128)
    img[cells[1]] = (230, 77, 26)
    s = lab.physics.cell
    ys, xs = np.mgrid[0 : h * px, 0 : w * px]
    x, y = (xs + 0.5) * s / px, -(ys + 0.5) * s / px  # pixel centres in metres
    tx, ty = np.asarray(target, dtype=np.float64)
    img[np.hypot(x - tx, y - ty) <= lab.exit.radius] = (51, 179, 77)
    bx, by = np.asarray(pos, dtype=np.float64)
    img[np.hypot(x - bx, y - by) <= lab.physics.radius] = (26, 77, 230)
    return img
