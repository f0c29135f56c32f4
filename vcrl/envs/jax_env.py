"""A functional JAX environment for a layout: pure `reset` and `step`, vmappable and jittable.

Everything that varies between subsystems and layouts (the cell grid, the exit
mask, the start distribution, the horizon, the slip) is array data in
`EnvParams`, so one compiled function serves every subsystem, and every layout
of the same shape, without recompiling.  The dynamics and reward semantics are
those of `LabyrinthEnv` (MiniGrid) and of `tabular_model`; tests check that the
three agree exactly.

    params = make_params(load_layout("labyrinth"), "c4")
    state, obs = reset(key, params)
    out = step(key, state, action, params)       # Step(state, obs, reward, terminated, truncated)

Batch with `jax.vmap(step, in_axes=(0, 0, 0, None))`.  `step` does not reset;
`step_autoreset` does, returning the finished step's reward and flags.
"""

from __future__ import annotations

import os

from vcrl.jaxsetup import jax_defaults

os.environ.update(jax_defaults())  # before JAX is imported: the CPU, and the compilation cache

from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vcrl.envs.layout import LAVA, WALL, Layout, load_layout, start_distribution
from vcrl.envs.tabular import slip_matrix

_DX = np.array([1, 0, -1, 0], dtype=np.int32)
_DY = np.array([0, 1, 0, -1], dtype=np.int32)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class EnvParams:
    """The whole environment as arrays (W = width, H = height, E = padded number of start states).

    cells        (W, H) int32   FLOOR 0, WALL 1, LAVA 2
    exit_mask    (W, H, 4) bool the exit set (the target in task mode)
    start_states (E, 3) int32   start states, padded by repeating the last one
    start_cdf    (E,) float32   cumulative start probabilities, exactly 1 from the last real state on
    horizon      () int32       episode length T_c
    slip_cdf     (3, 3) float32 row a: cumulative probabilities of the action that happens
    state_index  (W, H, 4) int32 position in tabular_model(layout).states, -1 on walls
    """

    cells: jax.Array
    exit_mask: jax.Array
    start_states: jax.Array
    start_cdf: jax.Array
    horizon: jax.Array
    slip_cdf: jax.Array
    state_index: jax.Array

    @property
    def shape(self) -> tuple[int, int]:
        return self.cells.shape[0], self.cells.shape[1]

    @property
    def slip(self) -> np.ndarray:
        """The (3, 3) slip matrix the sampler uses (float32 precision)."""
        cdf = np.asarray(self.slip_cdf, dtype=np.float64)
        return np.diff(cdf, axis=1, prepend=0.0)


class EnvState(NamedTuple):
    """Agent position x, y, direction d and steps taken t (int32 scalars, or batched)."""

    x: jax.Array
    y: jax.Array
    d: jax.Array
    t: jax.Array


class Step(NamedTuple):
    state: EnvState
    obs: jax.Array  # (3,) int32: x, y, d
    reward: jax.Array  # float32, 1 on reaching the exit set
    terminated: jax.Array  # bool: exit or lava
    truncated: jax.Array  # bool: horizon reached without terminating


def _cdf(p: np.ndarray) -> np.ndarray:
    """Cumulative sums in float32 with every entry from the last positive one on set to exactly 1."""
    c = np.cumsum(np.asarray(p, dtype=np.float64), axis=-1)
    last = p.shape[-1] - 1 - np.argmax((np.asarray(p) > 0)[..., ::-1], axis=-1)
    cols = np.arange(p.shape[-1])
    c = np.where(cols >= np.expand_dims(last, -1), 1.0, c)
    return c.astype(np.float32)


def make_params(
    layout: Layout | str | Path,
    subsystem: str | None = None,
    start_weights: Mapping[Any, float] | None = None,
    horizon: int | None = None,
    max_starts: int | None = None,
    slip: float | None = None,
    convention: str | None = None,
) -> EnvParams:
    """The arrays of one subsystem of a layout (`subsystem=None`: task mode).

    The arguments mean what they mean for `LabyrinthEnv`.  `max_starts` pads
    the start states; by default it is the largest entry set of the layout, so
    every subsystem of a layout gives params of one shape.
    """
    lay = load_layout(layout)
    if slip is not None or convention is not None:
        lay = replace(
            lay,
            slip=lay.slip if slip is None else float(slip),
            convention=lay.convention if convention is None else convention,
        )
    states, probs = start_distribution(lay, subsystem, start_weights)
    if subsystem is None:
        assert lay.task_horizon is not None  # set in Layout.__post_init__
        exit_set, h = lay.target, lay.task_horizon
    else:
        c = lay.subsystem(subsystem)
        assert c.horizon is not None  # a layout's subsystems always have one (its default)
        exit_set, h = c.exit, c.horizon
    h = int(h if horizon is None else horizon)
    if h <= 0:
        raise ValueError(f"horizon must be positive, got {horizon!r}")
    e = max([1, *(len(c.entry) for c in lay.subsystems)]) if max_starts is None else int(max_starts)
    if e < len(states):
        raise ValueError(f"max_starts={e} is smaller than the {len(states)} start states")
    w, hgt = lay.shape
    exit_mask = np.zeros((w, hgt, 4), dtype=bool)
    for x, y, d in exit_set:
        exit_mask[x, y, d] = True
    starts = np.array(list(states) + [states[-1]] * (e - len(states)), dtype=np.int32)
    start_p = np.concatenate([probs, np.zeros(e - len(states))])
    index = np.full((w, hgt, 4), -1, dtype=np.int32)
    for i, (x, y, d) in enumerate(lay.states):
        index[x, y, d] = i
    return EnvParams(
        cells=jnp.asarray(lay.cells, dtype=jnp.int32),
        exit_mask=jnp.asarray(exit_mask),
        start_states=jnp.asarray(starts),
        start_cdf=jnp.asarray(_cdf(start_p)),
        horizon=jnp.asarray(h, dtype=jnp.int32),
        slip_cdf=jnp.asarray(_cdf(slip_matrix(lay.slip, lay.convention))),
        state_index=jnp.asarray(index),
    )


# -- observations ------------------------------------------------------------------


def observe(state: EnvState) -> jax.Array:
    """(x, y, d) as int32, shape (..., 3)."""
    return jnp.stack([state.x, state.y, state.d], axis=-1)


def onehot(state: EnvState, params: EnvParams) -> jax.Array:
    """One-hot x, y and d concatenated: float32 of shape (..., W + H + 4), as in LabyrinthEnv."""
    w, h = params.shape
    return jnp.concatenate(
        [jax.nn.one_hot(state.x, w), jax.nn.one_hot(state.y, h), jax.nn.one_hot(state.d, 4)], axis=-1
    )


def state_index(state: EnvState, params: EnvParams) -> jax.Array:
    """Position of the state in tabular_model(layout).states (int32)."""
    return params.state_index[state.x, state.y, state.d]


# -- dynamics ----------------------------------------------------------------------


def reset(key: jax.Array, params: EnvParams) -> tuple[EnvState, jax.Array]:
    """A start state drawn from the start distribution, with t = 0; returns (state, obs)."""
    state = _start(jax.random.uniform(key), params)
    return state, observe(state)


def _start(u: jax.Array, params: EnvParams) -> EnvState:
    """The start state at uniform draw u (inverse CDF)."""
    s = params.start_states[jnp.sum(u >= params.start_cdf[:-1])]
    return EnvState(s[0], s[1], s[2], jnp.zeros((), jnp.int32))


def sample_action(key: jax.Array, action: jax.Array, params: EnvParams) -> jax.Array:
    """The action that actually happens when `action` is chosen (the slip), int32."""
    return _slipped(jax.random.uniform(key), action, params)


def _slipped(u: jax.Array, action: jax.Array, params: EnvParams) -> jax.Array:
    """The action that happens at uniform draw u (inverse CDF of row `action`)."""
    row = params.slip_cdf[action]
    return (u >= row[0]).astype(jnp.int32) + (u >= row[1]).astype(jnp.int32)


def step_executed(state: EnvState, executed: jax.Array, params: EnvParams) -> Step:
    """One step in which action `executed` happens (0 left, 1 right, 2 forward); lava absorbs."""
    x, y, d = state.x, state.y, state.d
    w, h = params.shape
    on_lava = params.cells[x, y] == LAVA
    fx = jnp.clip(x + jnp.asarray(_DX)[d], 0, w - 1)
    fy = jnp.clip(y + jnp.asarray(_DY)[d], 0, h - 1)
    ahead = params.cells[fx, fy]
    moves = (executed == 2) & (ahead != WALL) & ~on_lava
    turn = jnp.where(executed == 0, 3, jnp.where(executed == 1, 1, 0))
    nd = jnp.where(on_lava, d, (d + turn) % 4)
    nx, ny = jnp.where(moves, fx, x), jnp.where(moves, fy, y)
    lava = on_lava | (moves & (ahead == LAVA))
    success = params.exit_mask[nx, ny, nd] & ~lava
    terminated = success | lava
    t = state.t + 1
    nxt = EnvState(nx, ny, nd.astype(jnp.int32), t)
    return Step(nxt, observe(nxt), success.astype(jnp.float32), terminated, (t >= params.horizon) & ~terminated)


def step(key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams) -> Step:
    """One step of the slippery environment: draw the action that happens, then move."""
    return step_executed(state, sample_action(key, action, params), params)


def step_autoreset(key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams) -> Step:
    """`step`, then a fresh `reset` where the episode ended; reward and flags are the finished step's.

    One draw of two uniforms serves the slip and the start state.
    """
    u = jax.random.uniform(key, (2,))
    out = step_executed(state, _slipped(u[0], action, params), params)
    done = out.terminated | out.truncated
    nxt = jax.tree.map(lambda a, b: jnp.where(done, a, b), _start(u[1], params), out.state)
    return out._replace(state=nxt, obs=observe(nxt))
