"""The reference tabular model of a layout: exact slip dynamics over every non-wall state.

This is the model that exact verification uses, and the one the MiniGrid and
JAX environments are tested against.  It is written independently of both.

Actions: 0 turn left (d -> d - 1 mod 4), 1 turn right (d -> d + 1 mod 4),
2 forward (into a wall: no change).  Directions: 0 east (+x), 1 south (+y),
2 west (-x), 3 north (-y).  Lava states are absorbing.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from vcrl.envs.layout import LAVA, WALL, Layout, State, load_layout
from vcrl.mdp import TabularMDP

ACTIONS = ("left", "right", "forward")
LEFT, RIGHT, FORWARD = 0, 1, 2
DX = (1, 0, -1, 0)
DY = (0, 1, 0, -1)


def slip_matrix(p: float, convention: str = "paper") -> np.ndarray:
    """P[a, b]: the probability that action b happens when action a is chosen.

    `paper`: w.p. p one of the other two actions happens, p/2 each.
    `uniform` (the authors' code): w.p. p the action is redrawn from all three.
    """
    eye = np.eye(3)
    if convention == "paper":
        return (1.0 - p) * eye + (p / 2.0) * (1.0 - eye)
    if convention == "uniform":
        return (1.0 - p) * eye + (p / 3.0) * np.ones((3, 3))
    raise ValueError(f"unknown slip convention {convention!r}; use 'paper' or 'uniform'")


def move(layout: Layout, state: State, action: int) -> State:
    """The deterministic result of `action` actually happening in `state` (lava absorbs)."""
    return _move(layout.cells, state, action)


def _move(cells: np.ndarray, state: State, action: int) -> State:
    x, y, d = state
    if cells[x, y] == LAVA:
        return state
    if action == LEFT:
        return (x, y, (d - 1) % 4)
    if action == RIGHT:
        return (x, y, (d + 1) % 4)
    if action == FORWARD:
        fx, fy = x + DX[d], y + DY[d]
        return state if cells[fx, fy] == WALL else (fx, fy, d)
    raise ValueError(f"unknown action {action!r}")


def tabular_model(layout: Layout | str | Path) -> TabularMDP:
    """The layout's MDP over every non-wall (x, y, d), lava included and absorbing.

    Outcome k of (s, a) is "action k happened", with probability slip[a, k]; so
    next_states[s, :, k] does not depend on a.  Lava rows are one self-loop.
    """
    layout = load_layout(layout)
    return grid_model(layout.cells, layout.slip, layout.convention, layout.states)


def grid_model(
    cells: np.ndarray, slip: float, convention: str = "paper", states: Sequence[State] | None = None
) -> TabularMDP:
    """The MDP of a (W, H) grid of FLOOR, WALL and LAVA cells (`tabular_model`'s dynamics).

    `states` defaults to every non-wall (x, y, d) in lexicographic order.  Wall
    states may be listed too (a room's local model keeps one index per cell);
    they are absorbing self-loops, unreachable from any other state.  Moves
    must stay on the grid: a non-wall cell on the grid's edge needs a wall or
    lava beyond it.
    """
    cells = np.asarray(cells)
    if states is None:
        w, h = cells.shape
        states = [(x, y, d) for x in range(w) for y in range(h) if cells[x, y] != WALL for d in range(4)]
    states = tuple(states)
    index = {s: i for i, s in enumerate(states)}
    n = len(states)
    wall = np.array([cells[x, y] == WALL for x, y, _ in states], dtype=bool)
    outcome = np.array(
        [[i] * 3 if wall[i] else [index[_move(cells, s, b)] for b in range(3)] for i, s in enumerate(states)],
        dtype=np.int64,
    ).reshape(n, 3)
    next_states = np.broadcast_to(outcome[:, None, :], (n, 3, 3)).copy()
    probs = np.broadcast_to(slip_matrix(slip, convention), (n, 3, 3)).copy()
    absorbing = np.array([cells[x, y] == LAVA for x, y, _ in states], dtype=bool) | wall
    probs[absorbing] = [1.0, 0.0, 0.0]  # a self-loop of probability exactly 1
    return TabularMDP(states=states, actions=ACTIONS, next_states=next_states, probs=probs, absorbing=absorbing)
