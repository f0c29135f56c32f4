"""An independent oracle for the exact success of a policy table: P(reach F within T steps) by plain dynamic programming.

Written here from the definitions, not through vcrl.verify: the layout's
deterministic moves (`vcrl.envs.tabular.move`) and its slip matrix, with the
exit set absorbing as success and lava absorbing as failure,

    V_0(s) = [s in F],   V_{k+1}(s) = 1 if s in F, 0 on lava, else
             sum_a pi(a | s) sum_b slip[a, b] V_k(move(s, b)),

so that V_T(s) is the probability of reaching F within T steps from s.  Rows
of `table` are the layout's states in `layout.states` order (that of
`tabular_model`).
"""

from __future__ import annotations

from collections.abc import Collection

import numpy as np

from vcrl.envs.layout import LAVA, Layout
from vcrl.envs.tabular import move, slip_matrix


def reach_probabilities(layout: Layout, table: np.ndarray, exit: Collection, horizon: int) -> dict:
    """{state: P(reach `exit` within `horizon` steps from state | table)} for every state of the layout."""
    states = list(layout.states)
    index = {s: i for i, s in enumerate(states)}
    table = np.asarray(table, np.float64)
    assert table.shape == (len(states), 3), table.shape
    nxt = np.array([[index[move(layout, s, b)] for b in range(3)] for s in states])
    exits = np.array([s in set(exit) for s in states])
    lava = np.array([layout.cells[x, y] == LAVA for x, y, _ in states])
    executed = table @ slip_matrix(layout.slip, layout.convention)  # P(action b happens | s)
    v = exits.astype(np.float64)
    for _ in range(int(horizon)):
        v = np.where(exits, 1.0, np.where(lava, 0.0, (executed * v[nxt]).sum(axis=1)))
    return {s: float(v[i]) for i, s in enumerate(states)}


def subsystem_infimum(layout: Layout, table: np.ndarray, name: str) -> float:
    """inf over the subsystem's entry states of its reach probability within its horizon."""
    c = layout.subsystem(name)
    v = reach_probabilities(layout, table, c.exit, c.horizon)
    return min(v[s] for s in c.entry)


def task_success(layout: Layout, table: np.ndarray) -> float:
    """P(reach the target within the task horizon from the initial state)."""
    return reach_probabilities(layout, table, layout.target, layout.task_horizon)[tuple(layout.initial_state)]


def toy_text_reach(env, start: int, goal: int, horizon: int, policy: str = "max") -> float:
    """P(reach `goal` within `horizon` steps from `start`) by backward induction on a toy-text env's
    `env.unwrapped.P`, under the best policy (`policy="max"`: sigma*) or the uniform one (`"uniform"`); a
    terminated transition ends the episode (the goal: success; a hole: failure)."""
    P = env.unwrapped.P
    n = env.observation_space.n
    v = np.zeros(n)
    v[goal] = 1.0
    for _ in range(horizon):
        new = np.zeros(n)
        for s in range(n):
            if s == goal:
                new[s] = 1.0
                continue
            q = [sum(p * (1.0 if t == goal else 0.0 if done else v[t]) for p, t, _, done in P[s][a]) for a in P[s]]
            new[s] = max(q) if policy == "max" else float(np.mean(q))
        v = new
    return float(v[start])
