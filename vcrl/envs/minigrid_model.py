"""The exact tabular model of a static MiniGrid grid, read off MiniGrid's own `step`, with vcrl's slip.

Verification needs the environment's dynamics as a `TabularMDP`.  Rather than
re-implement MiniGrid's movement rules, `minigrid_model` places the agent at
every (x, y, d) it can occupy and calls `MiniGridEnv.step` once per action, so
the model is MiniGrid's dynamics by construction.  MiniGrid itself is
deterministic; the stochasticity is vcrl's slip (`vcrl.envs.tabular.slip_matrix`):
the executed action is drawn from row `chosen` of the slip matrix.
`SlipWrapper` adds the same slip to the real environment, so that a policy
trained or verified on the model meets the same distribution in MiniGrid.

States are (x, y, d) with MiniGrid's agent_dir d (0 east, 1 south, 2 west,
3 north); actions are MiniGrid's left, right, forward (0, 1, 2).  MiniGrid ends
the episode on lava (reward 0) and on the goal, so lava states are absorbing
failures and goal states are self-loops that are not absorbing.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from vcrl.envs.tabular import slip_matrix
from vcrl.mdp import TabularMDP

ACTIONS = ("left", "right", "forward")  # MiniGrid's actions 0, 1, 2
#: Objects that left, right and forward neither move nor change (with `Door` only when open).
STATIC = ("wall", "floor", "goal", "lava", "door")


def _slip(probability: float, convention: str) -> np.ndarray:
    p = float(probability)
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"slip probability must lie in [0, 1], got {probability!r}")
    return slip_matrix(p, convention)


def _grid_of(env: Any):
    """The reset MiniGrid env under `env`, or a one-line ValueError."""
    from minigrid.minigrid_env import MiniGridEnv

    inner = getattr(env, "unwrapped", env)
    if not isinstance(inner, MiniGridEnv):
        raise ValueError(f"minigrid model: {type(inner).__name__} is not a MiniGrid environment")
    if getattr(inner, "grid", None) is None or inner.agent_pos is None:
        raise ValueError("minigrid model: the environment has no grid yet; call reset(seed=...) first")
    return inner


def _cells(inner: Any) -> tuple[list[tuple[int, int]], set[tuple[int, int]], set[tuple[int, int]]]:
    """Cells the agent can occupy, lava cells and goal cells; refuses objects the unused actions would change."""
    free, lava, goal, bad = [], set(), set(), []
    for y in range(inner.grid.height):
        for x in range(inner.grid.width):
            obj = inner.grid.get(x, y)
            if obj is not None and (obj.type not in STATIC or (obj.type == "door" and not obj.is_open)):
                what = (("locked " if obj.is_locked else "closed ") + "door") if obj.type == "door" else obj.type
                bad.append(f"{what} at ({x}, {y})")
            elif obj is None or obj.can_overlap():
                free.append((x, y))
                if obj is not None and obj.type == "lava":
                    lava.add((x, y))
                elif obj is not None and obj.type == "goal":
                    goal.add((x, y))
    if bad:
        more = f" and {len(bad) - 3} more" if len(bad) > 3 else ""
        raise ValueError(
            f"minigrid model: the grid is not static: {', '.join(bad[:3])}{more} "
            "(supported: walls, floor, goal, lava, open doors)"
        )
    if getattr(inner, "carrying", None) is not None:
        raise ValueError("minigrid model: the agent carries an object; only static grids are supported")
    return free, lava, goal


def successors(env: Any) -> tuple[tuple[tuple[int, int, int], ...], np.ndarray, np.ndarray, np.ndarray]:
    """Every occupiable state (sorted), MiniGrid's successor index per (state, action), lava and goal masks.

    Each successor comes from one call of `MiniGridEnv.step`, the agent placed
    at the state with step_count 0 (so `max_steps` cannot truncate); the env's
    agent position, direction and step count are restored afterwards.  Rows of
    goal and lava states are MiniGrid's raw step too: the caller decides what
    happens after termination.
    """
    inner = _grid_of(env)
    free, lava, goal = _cells(inner)
    states = tuple(sorted((x, y, d) for x, y in free for d in range(4)))
    index = {s: i for i, s in enumerate(states)}
    saved = (inner.agent_pos, inner.agent_dir, inner.step_count, inner.render_mode)
    succ = np.empty((len(states), len(ACTIONS)), dtype=np.int64)
    try:
        inner.render_mode = None  # no window per probe step
        for i, (x, y, d) in enumerate(states):
            for a in range(len(ACTIONS)):
                inner.agent_pos, inner.agent_dir, inner.step_count = (x, y), d, 0
                inner.step(a)
                nxt = (int(inner.agent_pos[0]), int(inner.agent_pos[1]), int(inner.agent_dir))
                if nxt not in index:
                    raise ValueError(f"minigrid model: step {a} from {(x, y, d)} led to {nxt}, not a free cell")
                succ[i, a] = index[nxt]
    finally:
        inner.agent_pos, inner.agent_dir, inner.step_count, inner.render_mode = saved
    on_lava = np.array([(x, y) in lava for x, y, _ in states], dtype=bool)
    on_goal = np.array([(x, y) in goal for x, y, _ in states], dtype=bool)
    return states, succ, on_lava, on_goal


def minigrid_model(env: Any, probability: float = 0.0, convention: str = "paper") -> TabularMDP:
    """The exact model of `env`'s current (static) grid under vcrl's slip.

    `env` is a MiniGrid environment (wrapped or not) after `reset(seed=...)`.
    Outcome k of (s, a) is "action k was executed": successor MiniGrid's step
    of k from s, probability slip[a, k]; so next_states[s, :, k] does not
    depend on a.  Goal and lava states, where MiniGrid terminates, are
    self-loops of probability 1; lava states are `absorbing` (failures).
    Raises a one-line ValueError for a grid with keys, balls, boxes or
    closed doors, or a bad slip.
    """
    slip = _slip(probability, convention)
    states, succ, absorbing, on_goal = successors(env)
    n = len(states)
    next_states = np.broadcast_to(succ[:, None, :], (n, 3, 3)).copy()
    probs = np.broadcast_to(slip, (n, 3, 3)).copy()
    terminal = absorbing | on_goal
    next_states[terminal] = np.flatnonzero(terminal)[:, None, None]
    probs[terminal] = [1.0, 0.0, 0.0]  # the episode is over: a self-loop of probability exactly 1
    return TabularMDP(states=states, actions=ACTIONS, next_states=next_states, probs=probs, absorbing=absorbing)


class SlipWrapper(gymnasium.Wrapper):
    """vcrl's slip in a real MiniGrid env: the chosen action (0, 1, 2) is replaced by a draw from slip[chosen].

    The draw uses the wrapped env's `np_random`, so `reset(seed=...)` seeds it;
    `info["executed_action"]` records the action MiniGrid executed.  The
    action space is the model's: Discrete(3).  In distribution this is
    `minigrid_model(env, probability, convention)`.  A seeded reset also
    regenerates the grid (FourRooms draws its hallways from the same
    generator), so to run many episodes on one seed's grid, reset once and
    then place the agent (`env.unwrapped.agent_pos`, `agent_dir`).
    """

    def __init__(self, env: gymnasium.Env, probability: float = 0.0, convention: str = "paper"):
        super().__init__(env)
        self.slip = _slip(probability, convention)
        self._cdf = np.cumsum(self.slip, axis=1)
        self.action_space = spaces.Discrete(len(ACTIONS))

    def executed_action(self, action: int) -> int:
        """Draw the action that happens when `action` is chosen."""
        k = int(np.searchsorted(self._cdf[action], self.np_random.random(), side="right"))
        return min(k, len(ACTIONS) - 1)  # a cumulative sum that rounds below 1 must not run past the last action

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be 0 (left), 1 (right) or 2 (forward), got {action!r}")
        executed = self.executed_action(int(action))
        obs, reward, terminated, truncated, info = self.env.step(executed)
        return obs, reward, terminated, truncated, {**info, "executed_action": executed}


def terminal_mask(env: Any, states: tuple) -> np.ndarray:
    """Which of `states` ((x, y, d), as `minigrid_model` lists them) end MiniGrid's episode: lava and goal cells."""
    _, lava, goal = _cells(_grid_of(env))
    return np.array([(x, y) in lava or (x, y) in goal for x, y, _ in states], dtype=bool)
