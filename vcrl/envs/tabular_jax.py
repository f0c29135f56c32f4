"""A functional JAX environment over any `TabularMDP`: pure `reset` and `step`, vmappable and jittable.

It trains subsystems of any environment whose model vcrl has (Gymnasium's
toy-text `P`, static MiniGrid grids), so that training runs at JAX speed on
the very dynamics that exact verification checks.  A step draws the
outcome of (state, action) from the model's successor table by inverse CDF;
a run succeeds on entering the exit set (absorbing states excluded), fails
on entering an absorbing state, and is cut at the horizon: the semantics of
`vcrl.verify.subtask_success` and `vcrl.verify.montecarlo.simulate_subtask`.
Observations are the state's index in `mdp.states`.

    params = make_params(mdp, entry=[3], exit=[7], horizon=50)
    state, obs = reset(key, params)
    out = step(key, state, action, params)       # Step(state, obs, reward, terminated, truncated)

Sampling is float32, as in the labyrinth's JAX environment: each outcome's
probability is off by at most about 2^-22 from the model's.
"""

from __future__ import annotations

import os

from vcrl.jaxsetup import jax_defaults

os.environ.update(jax_defaults())  # before JAX is imported: the CPU, and the compilation cache

from collections.abc import Collection
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vcrl.mdp import TabularMDP
from vcrl.spec import State


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class TabularParams:
    """One subsystem of a tabular model as arrays (S states, A actions, K outcomes, E padded entry states).

    next_states  (S, A, K) int32    successor of outcome k
    outcome_cdf  (S, A, K) float32  cumulative outcome probabilities, exactly 1 from the last positive one on
    exit_mask    (S,) bool          the exit set, absorbing states excluded
    absorbing    (S,) bool          failure states (lava, holes)
    start_states (E,) int32         entry state indices, padded by repeating the last one
    start_cdf    (E,) float32       cumulative start probabilities (uniform on the entry set)
    horizon      () int32           T_c
    """

    next_states: jax.Array
    outcome_cdf: jax.Array
    exit_mask: jax.Array
    absorbing: jax.Array
    start_states: jax.Array
    start_cdf: jax.Array
    horizon: jax.Array


class TabularState(NamedTuple):
    """The state index s and steps taken t (int32 scalars, or batched)."""

    s: jax.Array
    t: jax.Array


class Step(NamedTuple):
    state: TabularState
    obs: jax.Array  # () int32: the state index
    reward: jax.Array  # float32, 1 on entering the exit set
    terminated: jax.Array  # bool: exit or absorbing state
    truncated: jax.Array  # bool: horizon reached without terminating


def _cdf(p: np.ndarray) -> np.ndarray:
    """Cumulative sums in float32, set to exactly 1 from the last positive entry on (no draw can fall off)."""
    p = np.asarray(p, dtype=np.float64)
    c = np.cumsum(p, axis=-1)
    last = p.shape[-1] - 1 - np.argmax((p > 0)[..., ::-1], axis=-1)
    c = np.where(np.arange(p.shape[-1]) >= np.expand_dims(last, -1), 1.0, c)
    return c.astype(np.float32)


def make_params(
    mdp: TabularMDP,
    entry: Collection[State],
    exit: Collection[State],
    horizon: int,
    max_starts: int | None = None,
) -> TabularParams:
    """The arrays of one subsystem: uniform start on `entry`, success on `exit`, episodes of `horizon` steps.

    `max_starts` pads the start states (default: the entry set's size), so that
    every subsystem of a system can share one shape and one compilation.
    """
    if horizon <= 0:
        raise ValueError(f"horizon must be positive, got {horizon!r}")
    starts = mdp.indices(entry)
    e = len(starts) if max_starts is None else int(max_starts)
    if e < len(starts) or len(starts) == 0:
        raise ValueError(f"max_starts={e} cannot hold the {len(starts)} entry states")
    exit_mask = np.zeros(mdp.n_states, dtype=bool)
    exit_mask[mdp.indices(exit)] = True
    exit_mask &= ~mdp.absorbing
    padded = np.concatenate([starts, np.full(e - len(starts), starts[-1])]).astype(np.int32)
    probs = np.concatenate([np.full(len(starts), 1.0 / len(starts)), np.zeros(e - len(starts))])
    return TabularParams(
        next_states=jnp.asarray(mdp.next_states, dtype=jnp.int32),
        outcome_cdf=jnp.asarray(_cdf(mdp.probs)),
        exit_mask=jnp.asarray(exit_mask),
        absorbing=jnp.asarray(mdp.absorbing),
        start_states=jnp.asarray(padded),
        start_cdf=jnp.asarray(_cdf(probs)),
        horizon=jnp.asarray(horizon, dtype=jnp.int32),
    )


def state_index(state: TabularState, params: TabularParams) -> jax.Array:
    """The network input: the state's index (int32)."""
    return state.s


def start(row: jax.Array, params: TabularParams) -> TabularState:
    """The state that starts at entry state index `row` (for success estimates state by state)."""
    return TabularState(jnp.asarray(row, jnp.int32).reshape(()), jnp.zeros((), jnp.int32))


def reset(key: jax.Array, params: TabularParams) -> tuple[TabularState, jax.Array]:
    """An entry state drawn uniformly, with t = 0; returns (state, obs)."""
    u = jax.random.uniform(key)
    s = params.start_states[jnp.sum(u >= params.start_cdf[:-1])]
    return TabularState(s, jnp.zeros((), jnp.int32)), s


def step(key: jax.Array, state: TabularState, action: jax.Array, params: TabularParams) -> Step:
    """One step: the outcome of (s, action) by inverse CDF; exit or absorbing states end the episode."""
    cdf = params.outcome_cdf[state.s, action]
    k = jnp.sum(jax.random.uniform(key) >= cdf[:-1])
    s = params.next_states[state.s, action, k]
    success = params.exit_mask[s]
    terminated = success | params.absorbing[s]
    t = state.t + 1
    return Step(TabularState(s, t), s, success.astype(jnp.float32), terminated, (t >= params.horizon) & ~terminated)
