"""A Gymnasium environment for a layout, built on the real `minigrid` package.

The grid is made of MiniGrid's own `Wall`, open `Door`, `Lava` and `Goal`
objects, and every move is done by `MiniGridEnv.step` on the action that
actually happens after the slip.  So this environment checks the layout's
tabular model against MiniGrid's dynamics rather than re-implementing them.

What this class adds to MiniGrid:
- slip: the chosen action is replaced by a draw from row `action` of
  `slip_matrix(p, convention)`, using the seeded `np_random`;
- lava is absorbing (a step on lava changes nothing) and ends the episode;
- reward and termination come from the subsystem (or task), not from MiniGrid:
  reward 1 when the agent reaches the exit set, ending the episode; the
  episode also ends on lava (reward 0) and is truncated after the horizon;
  stepping onto a `Goal` cell means nothing unless it is in the exit set;
- a settable state (x, y, d) and fully observable observations.

MiniGrid's conventions are the layout's: agent_dir 0 east (+x), 1 south (+y),
2 west, 3 north; actions left = 0, right = 1, forward = 2.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from minigrid.core.grid import Grid
from minigrid.core.mission import MissionSpace
from minigrid.core.world_object import Door, Goal, Lava, Wall
from minigrid.minigrid_env import MiniGridEnv

from vcrl.envs.layout import Layout, load_layout, start_distribution
from vcrl.envs.tabular import slip_matrix

OBSERVATIONS = ("state", "index", "onehot", "rgb")
ENV_ID = "vcrl/Labyrinth-v0"  # registered with Gymnasium by `import vcrl` (vcrl/registration.py)


class LabyrinthEnv(MiniGridEnv):
    """A layout as a MiniGrid environment, in subsystem mode (`subsystem='c4'`) or task mode (None).

    Observations (`observation=`): 'state' (x, y, d) as MultiDiscrete, 'index'
    (position in `tabular_model(layout).states`), 'onehot' (one-hot x, y and d
    concatenated: width + height + 4 floats) or 'rgb' (MiniGrid's full render).
    `reset(options={'state': (x, y, d)})` starts from a given state; `set_state`
    moves the agent at any time.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        layout: Layout | str | Path = "labyrinth",
        subsystem: str | None = None,
        observation: str = "state",
        start_weights: Mapping[Any, float] | None = None,
        horizon: int | None = None,
        slip: float | None = None,
        convention: str | None = None,
        render_mode: str | None = None,
        tile_size: int = 8,
    ):
        lay = load_layout(layout)
        if slip is not None or convention is not None:
            lay = replace(
                lay,
                slip=lay.slip if slip is None else float(slip),
                convention=lay.convention if convention is None else convention,
            )
        if observation not in OBSERVATIONS:
            raise ValueError(f"unknown observation {observation!r}; use one of {', '.join(OBSERVATIONS)}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unknown render_mode {render_mode!r}; use 'rgb_array' or None")
        self.layout = lay
        self.subsystem = subsystem
        self.observation = observation
        if subsystem is None:
            assert lay.task_horizon is not None  # set in Layout.__post_init__
            self.exit_set, default_h = lay.target, lay.task_horizon
        else:
            c = lay.subsystem(subsystem)
            assert c.horizon is not None  # a layout's subsystems always have one (its default)
            self.exit_set, default_h = c.exit, c.horizon
        self.horizon = int(default_h if horizon is None else horizon)
        if self.horizon <= 0:
            raise ValueError(f"horizon must be positive, got {horizon!r}")
        self.start_states, self.start_probs = start_distribution(lay, subsystem, start_weights)
        self.slip = slip_matrix(lay.slip, lay.convention)
        self._slip_cdf = np.cumsum(self.slip, axis=1)
        self._index = {s: i for i, s in enumerate(lay.states)}
        self._grid: Grid | None = None
        self._options: dict = {}
        what = f"subsystem {subsystem}" if subsystem else "the task"
        super().__init__(
            mission_space=MissionSpace(mission_func=lambda: f"reach the exit of {what}"),
            width=lay.width,
            height=lay.height,
            max_steps=self.horizon,
            see_through_walls=True,
            render_mode=render_mode,
            highlight=False,
            tile_size=tile_size,
        )
        self.action_space = spaces.Discrete(3)
        w, h = lay.shape
        self.observation_space = {
            "state": spaces.MultiDiscrete([w, h, 4]),
            "index": spaces.Discrete(len(lay.states)),
            "onehot": spaces.Box(0.0, 1.0, (w + h + 4,), np.float32),
            "rgb": spaces.Box(0, 255, (h * tile_size, w * tile_size, 3), np.uint8),
        }[observation]

    # -- MiniGrid hooks ------------------------------------------------------------

    def _gen_grid(self, width: int, height: int) -> None:
        if self._grid is None:
            grid = Grid(width, height)
            for y, row in enumerate(self.layout.rows):
                for x, c in enumerate(row):
                    obj = {"#": Wall, "L": Lava, "G": Goal}.get(c)
                    if c == "D":
                        grid.set(x, y, Door("yellow", is_open=True))
                    elif obj is not None:
                        grid.set(x, y, obj())
            self._grid = grid
        self.grid = self._grid
        state = self._options.get("state")
        if state is None:
            k = int(self.np_random.choice(len(self.start_states), p=self.start_probs))
            state = self.start_states[k]
        self._place(state)

    def gen_obs(self) -> Any:
        """The observation of the current state (MiniGrid calls this in reset and step)."""
        x, y, d = self.state
        if self.observation == "state":
            return np.array([x, y, d], dtype=np.int64)
        if self.observation == "index":
            return self._index[(x, y, d)]
        if self.observation == "onehot":
            w, h = self.layout.shape
            v = np.zeros(w + h + 4, dtype=np.float32)
            v[[x, w + y, w + h + d]] = 1.0
            return v
        pos = (int(self.agent_pos[0]), int(self.agent_pos[1]))
        return self.grid.render(self.tile_size, pos, self.agent_dir, highlight_mask=None)

    # -- state -------------------------------------------------------------------

    @property
    def state(self) -> tuple[int, int, int]:
        """The agent's (x, y, d)."""
        return int(self.agent_pos[0]), int(self.agent_pos[1]), int(self.agent_dir)

    def _place(self, state) -> None:
        x, y, d = (int(v) for v in state)
        if (x, y, d) not in self._index:
            raise ValueError(f"state {[x, y, d]} is not a non-wall state of layout '{self.layout.name}'")
        self.agent_pos = (x, y)
        self.agent_dir = d

    def set_state(self, state) -> None:
        """Move the agent to (x, y, d); the step count is kept."""
        self._place(state)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._options = dict(options or {})
        obs, _ = super().reset(seed=seed)
        return obs, {"state": self.state}

    # -- dynamics ----------------------------------------------------------------

    def sample_action(self, action: int) -> int:
        """The action that actually happens when `action` is chosen (the slip)."""
        u = self.np_random.random()
        cdf = self._slip_cdf[int(action)]
        return 0 if u < cdf[0] else 1 if u < cdf[1] else 2

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be 0 (left), 1 (right) or 2 (forward), got {action!r}")
        return self.step_executed(self.sample_action(action))

    def step_executed(self, executed: int):
        """One step in which action `executed` happens (no slip): MiniGrid's move, our reward.

        Lava is absorbing: the step is counted and nothing moves.
        """
        cell = self.grid.get(*self.agent_pos)
        if cell is not None and cell.type == "lava":
            self.step_count += 1
            obs = self.gen_obs()
        else:
            obs, _, _, _, _ = MiniGridEnv.step(self, int(executed))
        here = self.grid.get(*self.agent_pos)
        on_lava = here is not None and here.type == "lava"
        state = self.state
        success = state in self.exit_set and not on_lava
        terminated = bool(success or on_lava)
        truncated = bool(not terminated and self.step_count >= self.horizon)
        info = {"state": state, "executed_action": int(executed), "lava": on_lava}
        return obs, 1.0 if success else 0.0, terminated, truncated, info
