"""The ball labyrinth in MuJoCo, batched: one decision of many balls at once, and what it means.

`BallSim` holds the MuJoCo model of a `BallLabyrinth` (`vcrl.envs.ball.mjcf`)
and advances a batch of balls by one decision: the action becomes a force
(`force`), held for `decision_steps` physics steps by `mujoco.rollout` (one C
call for the whole batch).  A ball's state is (x, y, vx, vy): the model has no
other state (MuJoCo's FULLPHYSICS state is time, qpos, qvel), and every
decision starts MuJoCo's contact solver cold, so the same state and action
give the same next state in any batch.

`judge` is the one definition of a subsystem step's outcome, used by the
Gymnasium env, the JAX training env and vcrl's rollouts alike:
- failure (-1) when the ball's centre is on a lava cell after any physics step;
- success (+1) when, after the decision, the centre is within the exit radius
  of the exit point and the speed is at most the exit speed;
- otherwise the reward is -distance/10000 (the paper's), distance from the
  centre to the exit point.

`sample_entries` draws entry states: the position uniform in the entry disc,
the speed uniform in [0, entry speed] with a uniform direction; with strata,
the draws are split evenly over equal-probability cells (rings x sectors x
speed bins), so a count of successes over them is a sum of binomials whose
mean is the success under the entry distribution.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from vcrl.envs.ball import BallLabyrinth

N_OBS = 8  # (x, y, target x, target y, vx, vy, dx, dy), scaled (see `features`)


@dataclass(frozen=True)
class Strata:
    """Equal-probability cells of an entry condition: `rings` x `sectors` of the disc, `speeds` bins."""

    rings: int = 2
    sectors: int = 4
    speeds: int = 2

    @property
    def n(self) -> int:
        return self.rings * self.sectors * self.speeds


def sample_entries(
    rng: np.random.Generator, n: int, center: Sequence[float], radius: float, speed: float, strata: Strata | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """`n` entry states (positions (n, 2), velocities (n, 2)) around `center` (see the module docstring).

    With `strata`, draw k goes to cell k mod strata.n, so every cell gets n // strata.n or one more draws."""
    if strata is None:
        u_r, u_a, u_v = rng.random(n), rng.random(n), rng.random(n)
    else:
        cell = np.arange(n) % strata.n
        ring, rest = cell // (strata.sectors * strata.speeds), cell % (strata.sectors * strata.speeds)
        sector, vbin = rest // strata.speeds, rest % strata.speeds
        u_r = (ring + rng.random(n)) / strata.rings
        u_a = (sector + rng.random(n)) / strata.sectors
        u_v = (vbin + rng.random(n)) / strata.speeds
    r = radius * np.sqrt(u_r)  # uniform in area
    a = 2 * np.pi * u_a
    pos = np.asarray(center, dtype=np.float64) + np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
    v = speed * u_v
    b = 2 * np.pi * rng.random(n)
    vel = np.stack([v * np.cos(b), v * np.sin(b)], axis=1)
    return pos, vel


class BallSim:
    """Batched MuJoCo simulation of one ball labyrinth (see the module docstring)."""

    def __init__(self, lab: BallLabyrinth):
        self.lab = lab

    @cached_property
    def model(self):
        import mujoco

        from vcrl.envs.ball import mjcf

        m = mujoco.MjModel.from_xml_string(mjcf(self.lab))
        if mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS) != 1 + m.nq + m.nv:
            raise RuntimeError("the ball model must have no state beyond time, qpos and qvel")
        return m

    @cached_property
    def _data(self):
        import mujoco

        return [mujoco.MjData(self.model)]

    def force(self, action) -> np.ndarray:
        """The force (N) of actions in [-1, 1]^2: `disc` scales to the unit disc, `box` clips each component."""
        p = self.lab.physics
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1, 2), -1.0, 1.0)
        if p.action == "disc":
            a = a / np.maximum(1.0, np.linalg.norm(a, axis=1, keepdims=True))
        return p.force * a

    def advance(self, pos, vel, action) -> tuple[np.ndarray, np.ndarray]:
        """One decision of every ball: positions and velocities after each physics step, (n, k, 2) each."""
        import mujoco.rollout

        pos = np.asarray(pos, dtype=np.float64).reshape(-1, 2)
        n = pos.shape[0]
        state = np.zeros((n, 5))
        state[:, 1:3] = pos
        state[:, 3:5] = np.asarray(vel, dtype=np.float64).reshape(-1, 2)
        ctrl = self.force(action)[:, None, :]
        out, _ = mujoco.rollout.rollout(self.model, self._data, state, ctrl, nstep=self.lab.physics.decision_steps)
        return out[:, :, 1:3], out[:, :, 3:5]


def _potential(lab: BallLabyrinth, target: np.ndarray, pos, vel) -> np.ndarray:
    """phi = -(geodesic distance to the exit) - brake * speed * closeness, closeness = max(0, 1 - d / cell):
    the speed term asks for slowing down within one cell of the exit (vcrl.envs.ball.Reward)."""
    pos = np.asarray(pos, dtype=np.float64).reshape(-1, 2)
    d = geodesic(lab, target, pos)
    phi = -d
    if lab.reward.brake:
        near = np.maximum(0.0, 1.0 - d / lab.physics.cell)
        phi = phi - lab.reward.brake * np.linalg.norm(np.asarray(vel, dtype=np.float64).reshape(-1, 2), axis=1) * near
    return phi


def judge(
    lab: BallLabyrinth, pos0: np.ndarray, vel0: np.ndarray, pos_k: np.ndarray, vel_k: np.ndarray, exit_point
) -> tuple[np.ndarray, np.ndarray]:
    """(outcome, reward) of one decision from (pos0, vel0): outcome -1 lava, +1 exit reached, 0 running
    (module docstring); the reward is the ball file's (`vcrl.envs.ball.Reward`)."""
    rw = lab.reward
    target = np.asarray(exit_point, dtype=np.float64).reshape(-1, 2)
    result = outcome(lab, pos_k, vel_k, target)
    lava, ok = result == -1, result == 1
    end_p, end_v = pos_k[:, -1], vel_k[:, -1]
    dist = np.linalg.norm(end_p - target, axis=1)
    step = -rw.distance * dist
    if rw.progress:  # potential-based shaping (Ng et al. 1999): progress * (phi(after) - phi(before))
        step = step + rw.progress * (_potential(lab, target, end_p, end_v) - _potential(lab, target, pos0, vel0))
    reward = np.where(lava, rw.lava, np.where(ok, rw.success, step))
    return result, reward


def outcome(lab: BallLabyrinth, pos_k: np.ndarray, vel_k: np.ndarray, exit_point) -> np.ndarray:
    """A decision's outcome alone (-1 lava, +1 exit reached, 0 running), without the training reward: what
    rollouts that count successes need."""
    target = np.asarray(exit_point, dtype=np.float64).reshape(-1, 2)
    lava = lab.in_lava(pos_k).any(axis=1)
    dist = np.linalg.norm(pos_k[:, -1] - target, axis=1)
    ok = (dist <= lab.exit.radius) & (np.linalg.norm(vel_k[:, -1], axis=1) <= lab.exit.speed) & ~lava
    return np.where(lava, -1, np.where(ok, 1, 0)).astype(np.int8)


GEODESIC_RESOLUTION = 8  # grid nodes per map cell and axis for `geodesic`
GEODESIC_CLEARANCE = 0.125  # walls (beyond the ball's radius) and lava grow by this many cells for `geodesic`


def geodesic(lab: BallLabyrinth, target: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """The length (m) of the shortest path from each position to `target[i]` around walls (grown by the ball's
    radius and `GEODESIC_CLEARANCE` cells) and lava (grown by `GEODESIC_CLEARANCE` cells), on an 8-connected
    grid of `GEODESIC_RESOLUTION` nodes per cell, so that the path keeps clear of both and passes doors in
    their middle; a position off the free nodes takes its nearest free node's value.  Shapes the training
    reward only."""
    target = np.broadcast_to(np.asarray(target, dtype=np.float64).reshape(-1, 2), pos.shape)
    out = np.empty(len(pos))
    for t in np.unique(target, axis=0):
        sel = np.all(target == t, axis=1)
        field, res = _geodesic_field(lab, (float(t[0]), float(t[1])))
        i = np.clip(np.floor(pos[sel, 0] / res).astype(np.int64), 0, field.shape[1] - 1)
        j = np.clip(np.floor(-pos[sel, 1] / res).astype(np.int64), 0, field.shape[0] - 1)
        out[sel] = field[j, i]
    return out


def _geodesic_field(lab: BallLabyrinth, target: tuple[float, float]) -> tuple[np.ndarray, float]:
    cache = lab.__dict__.setdefault("_geodesic", {})  # per labyrinth (a frozen dataclass), per exit point
    if target in cache:
        return cache[target]
    from scipy.ndimage import distance_transform_edt
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    res = lab.physics.cell / GEODESIC_RESOLUTION
    w, h = lab.layout.width * GEODESIC_RESOLUTION, lab.layout.height * GEODESIC_RESOLUTION
    xs, ys = (np.arange(w) + 0.5) * res, -(np.arange(h) + 0.5) * res
    gx, gy = np.meshgrid(xs, ys)
    free = np.ones(gx.shape, dtype=bool)
    r = lab.physics.radius + GEODESIC_CLEARANCE * lab.physics.cell  # the ball, and a margin to steer by
    clear = GEODESIC_CLEARANCE * lab.physics.cell
    for rects, grow in ((lab.wall_rects(), r), (lab.lava_rects(), clear), (lab.guards, r + clear)):
        for x0, y0, x1, y1 in rects:
            free &= ~((gx > x0 - grow) & (gx < x1 + grow) & (gy > y0 - grow) & (gy < y1 + grow))
    ti, tj = min(int(target[0] / res), w - 1), min(int(-target[1] / res), h - 1)
    free[tj, ti] = True
    node = np.arange(w * h).reshape(h, w)
    jj, ii = np.nonzero(free)
    rows, cols, lens = [], [], []
    for dj, di in ((0, 1), (1, 0), (1, 1), (1, -1)):
        j2, i2 = jj + dj, ii + di
        ok = (j2 < h) & (i2 >= 0) & (i2 < w)
        ok[ok] = free[j2[ok], i2[ok]]
        rows.append(node[jj[ok], ii[ok]])
        cols.append(node[j2[ok], i2[ok]])
        lens.append(np.full(int(ok.sum()), res * np.hypot(di, dj)))
    n = w * h
    graph = coo_matrix((np.concatenate(lens), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    dist = dijkstra(graph, directed=False, indices=int(node[tj, ti])).reshape(h, w)
    bad = ~np.isfinite(dist)
    if bad.any():  # off the free nodes (inside a grown wall, on lava): the nearest free node's value
        _, (jj, ii) = distance_transform_edt(bad, return_indices=True)
        dist = dist[jj, ii]
    cache[target] = (dist, res)
    return cache[target]


def features(lab: BallLabyrinth, pos, vel, target) -> np.ndarray:
    """The policy's input (n, 8): what the paper's policy observes (own position, the target's position, the
    velocity) and the target's offset from the ball.  Positions are in units of half the floor's larger side,
    centred on the floor; the velocity in units of the top speed; the offset in cells, clipped to +-3, so
    that the last half metre is resolved as finely as the first (a plain network reads 0.5 m in floor units
    as 0.025)."""
    w, h = lab.size
    half = max(w, h) / 2
    centre = np.array([w / 2, -h / 2])
    scale = lab.physics.top_speed if np.isfinite(lab.physics.top_speed) else 1.0
    pos = np.asarray(pos, dtype=np.float64).reshape(-1, 2)
    target = np.broadcast_to(np.asarray(target, dtype=np.float64).reshape(-1, 2), pos.shape)
    p = (pos - centre) / half
    t = (target - centre) / half
    v = np.asarray(vel, dtype=np.float64).reshape(-1, 2) / scale
    rel = np.clip((target - pos) / lab.physics.cell, -3.0, 3.0)
    return np.concatenate([p, t, v, rel], axis=1).astype(np.float32)
