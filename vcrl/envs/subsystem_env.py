"""One subsystem of a region-based system as a Gymnasium environment (statistical systems).

`SubsystemEnv` wraps a third-party environment and turns it into the
episodes of one subsystem c = (I_c, F_c, T_c) whose entry and exit sets are
named regions (`vcrl.envs.regions`):

- `reset(seed)` puts the environment into a state of an entry region: the
  region is drawn uniformly among I_c's regions (or named by
  `options={"vcrl_region": name}`), then its `EntryReset` runs: the
  environment's own `reset` (`env`), `reset(options=...)` (`options`), a
  user function `fn(env, rng) -> observation` (`function`), or a state drawn
  uniformly from the data region and written by the system's state setter
  (`sample`).  The state reached is checked against the region; a reset that
  misses it raises `RegionError` naming the subsystem and the region.
- `step` ends the episode with reward 0 on a failure-region state
  (`info["vcrl_outcome"] == "failure"`), else with reward 1 when the state
  enters an exit region (`"exit"`, `info["vcrl_region"]` names it), else with
  reward 0 on any termination of the environment itself (`"failure"`), and
  truncates after T_c steps or at the environment's own truncation
  (`"timeout"`).  The reward is the success indicator, so an optimal policy
  for it maximises the (discounted) success.
- Failure wins, as lava does in every vcrl backend: a state in the failure
  region fails even when it lies in an exit region or the target, whether a
  step reaches it or a subsystem starts on it; an exit state beats the
  environment's plain termination (FrozenLake's goal is a success).  A reset
  whose state already decides the episode (failure, or the exit set) says so
  in its info, and the next `step` ends the episode with that outcome
  without stepping the environment.
- `reset(options={"vcrl_continue": True})` starts the current `subsystem`
  from the state the previous one left (the composed system: no reset of the
  environment).  `options={"vcrl_initial": True}` resets into the task's
  initial region.

The policy's observation is the environment's, transformed by the system's
observation wrappers applied *around* this wrapper, so that continuing
episodes see the same observations as fresh ones.  This module imports no
learner and no verifier.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from vcrl.envs.regions import Region, RegionError

StateReader = Callable[[Any, Any], np.ndarray]  # (env, observation) -> state vector
StateSetter = Callable[[Any, np.ndarray, np.random.Generator], Any]  # (env, state, rng) -> observation


@dataclass(frozen=True)
class EntryReset:
    """How the environment is put into a state of an entry region (see the module docstring)."""

    kind: str  # "env", "options", "function" or "sample"
    options: Mapping[str, Any] | None = None
    fn: Callable | None = None


@dataclass(frozen=True)
class RegionSubsystem:
    """c = (I_c, F_c, T_c) on region names."""

    name: str
    entry: tuple[str, ...]
    exit: tuple[str, ...]
    horizon: int


@dataclass(frozen=True)
class RegionTask:
    """Everything the environment side of a statistical system needs: regions, resets, subsystems."""

    regions: Mapping[str, Region]
    resets: Mapping[str, EntryReset]
    subsystems: Mapping[str, RegionSubsystem]
    initial: str
    target: str
    failure: str | None
    read_state: StateReader = field(repr=False)
    set_state: StateSetter | None = field(default=None, repr=False)


# -- state access -------------------------------------------------------------------------------------


def is_minigrid(env: Any) -> bool:
    try:
        from minigrid.minigrid_env import MiniGridEnv
    except ImportError:  # pragma: no cover - minigrid is in the envs extra
        return False
    return isinstance(env.unwrapped, MiniGridEnv)


def agent_state(env: Any, obs: Any) -> np.ndarray:
    """MiniGrid: the agent's (x, y, direction)."""
    u = env.unwrapped
    return np.array([int(u.agent_pos[0]), int(u.agent_pos[1]), int(u.agent_dir)], dtype=np.float64)


def observation_state(env: Any, obs: Any) -> np.ndarray:
    """The observation itself, as a flat vector."""
    try:
        return np.asarray(obs, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise RegionError(
            f"the observation ({type(obs).__name__}) is not a vector: give the system a `state` function"
        ) from None


def set_agent(env: Any, state: np.ndarray, rng: np.random.Generator, tries: int = 100) -> Any:
    """MiniGrid: put the agent on cell (x, y) facing a random direction (a direction given as a third
    component is kept); while the cell is occupied (a moving obstacle, say), reset again."""
    u = env.unwrapped
    cell = (int(state[0]), int(state[1]))
    for _ in range(tries):
        obj = u.grid.get(*cell)
        if obj is None or obj.can_overlap():
            break
        env.reset(seed=int(rng.integers(2**31)))
    else:
        raise RegionError(f"cell {cell} is occupied after {tries} resets")
    u.agent_pos = np.array(cell)
    u.agent_dir = int(state[2]) if len(state) > 2 else int(rng.integers(4))
    return u.gen_obs()


def set_attribute(attr: str) -> StateSetter:
    """`set_state: unwrapped.ATTR`: write the state to `env.unwrapped.ATTR` (classic control's `state`, toy
    text's `s`) and return it as the observation (an integer where the attribute holds one)."""

    def write(env: Any, state: np.ndarray, rng: np.random.Generator) -> Any:
        u = env.unwrapped
        if not hasattr(u, attr):
            raise RegionError(f"{type(u).__name__} has no attribute {attr!r} to write a sampled state to")
        current = getattr(u, attr)
        if isinstance(current, int | np.integer):
            value: Any = int(np.asarray(state).reshape(-1)[0])
            setattr(u, attr, value)
            return value
        if current is not None and np.shape(current) != np.shape(state):
            raise RegionError(
                f"{type(u).__name__}.{attr} has shape {np.shape(current)}, the region's states {np.shape(state)}"
            )
        setattr(u, attr, np.asarray(state, dtype=np.float64))
        return np.asarray(state, dtype=env.observation_space.dtype)

    return write


# -- the wrapper ----------------------------------------------------------------------------------------


class SubsystemEnv(gym.Wrapper):
    """The episodes of one subsystem of a `RegionTask` (see the module docstring)."""

    def __init__(self, env: gym.Env, task: RegionTask, subsystem: str | None = None):
        super().__init__(env)
        self.task = task
        self.subsystem = subsystem or next(iter(task.subsystems))
        self._rng = np.random.default_rng(0)
        self._obs: Any = None
        self._t = 0
        self._decided: dict[str, Any] | None = None  # the outcome a reset already decided (see `reset`)

    @property
    def current(self) -> RegionSubsystem:
        return self.task.subsystems[self.subsystem]

    def state(self, obs: Any = None) -> np.ndarray:
        """The state vector regions are tested on."""
        try:
            return self.task.read_state(self.env, self._obs if obs is None else obs)
        except RegionError:
            raise
        except Exception as exc:
            raise RegionError(f"the state function raised {type(exc).__name__}: {exc}") from None

    def region_of(self, names: tuple[str, ...], obs: Any = None) -> str | None:
        """The first of the named regions holding the current state (None if none does)."""
        s = self.state(obs)
        return next((n for n in names if self.task.regions[n].contains(s)), None)

    def outcome(self, obs: Any = None) -> dict[str, Any] | None:
        """What the state decides for the current subsystem: failure (the failure region, which wins over every
        exit), exit (`vcrl_region` names the exit region) or nothing (None)."""
        c = self.current
        try:
            if self.task.failure is not None and self.task.regions[self.task.failure].contains(self.state(obs)):
                return {"vcrl_outcome": "failure"}
            reached = self.region_of(c.exit, obs)
        except RegionError as exc:
            raise RegionError(f"subsystem {c.name!r}: {exc}") from None
        return None if reached is None else {"vcrl_outcome": "exit", "vcrl_region": reached}

    def enter(self, region: str, seed: int | None = None) -> Any:
        """Reset the environment into a state of `region`; raise RegionError if it lands outside."""
        how = self.task.resets.get(region, EntryReset("sample"))
        try:
            if how.kind == "options":
                obs, _ = self.env.reset(seed=seed, options=dict(how.options or {}))
            else:
                obs, _ = self.env.reset(seed=seed)
            if how.kind == "function":
                assert how.fn is not None
                obs = how.fn(self.env, self._rng)
            elif how.kind == "sample":
                if self.task.set_state is None:
                    raise RegionError("the system has no set_state to write a sampled state")
                obs = self.task.set_state(self.env, self.task.regions[region].sample(self._rng), self._rng)
        except RegionError:
            raise
        except Exception as exc:
            raise RegionError(f"resetting into it raised {type(exc).__name__}: {exc}") from None
        s = self.state(obs)
        if not self.task.regions[region].contains(s):
            raise RegionError(
                f"the environment cannot be reset into it: its state after reset, {np.round(s, 4).tolist()}, "
                "lies outside"
            )
        return obs

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        options = options or {}
        info: dict[str, Any] = {}
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        if options.get("vcrl_continue"):
            obs = self._obs
        else:
            c = self.current
            if options.get("vcrl_initial"):
                region, what = self.task.initial, "the initial region"
            else:
                region = options.get("vcrl_region") or c.entry[int(self._rng.integers(len(c.entry)))]
                what = f"entry region {region!r} of subsystem {c.name!r}"
            try:
                obs = self.enter(region, seed)
            except RegionError as exc:
                raise RegionError(f"{what}: {exc}") from None
        self._obs, self._t = obs, 0
        # started on a failure state: failed at once; inside the exit set (and not failed): succeeded at once
        self._decided = self.outcome(obs)
        return obs, info | (self._decided or {})

    def step(self, action):
        if self._decided is not None:  # the reset decided the episode: end it so, the environment untouched
            decided, self._decided = self._decided, None
            return self._obs, float(decided["vcrl_outcome"] == "exit"), True, False, dict(decided)
        obs, _, terminated, truncated, info = self.env.step(action)
        self._obs, self._t = obs, self._t + 1
        c = self.current
        decided = self.outcome(obs)
        info = dict(info)
        if decided is not None:
            info |= decided
            return obs, float(decided["vcrl_outcome"] == "exit"), True, False, info
        if terminated:  # the environment's own termination outside every exit region
            info["vcrl_outcome"] = "failure"
            return obs, 0.0, True, False, info
        if truncated or self._t >= c.horizon:
            info["vcrl_outcome"] = "timeout"
            return obs, 0.0, False, True, info
        return obs, 0.0, False, False, info


def wrap_observation(env: gym.Env, wrappers: tuple[tuple[Callable, Mapping[str, Any]], ...]) -> gym.Env:
    """Apply the system's observation wrappers (callables with keyword arguments), innermost first."""
    for w, kwargs in wrappers:
        env = w(env, **kwargs)
    return env
