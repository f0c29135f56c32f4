"""Learning subsystem policies (Section 5.1): the trainer seam, and the learners behind it.

A trainer is a learner bound to one environment family; it keeps one policy
per subsystem.  Training continues from where it stopped: `train(state=None)`
starts a fresh policy from `seed`, `train(state)` continues it, and the state
knows its step count.  The default learner is PPO in JAX (`vcrl.learn.ppo`);
`vcrl.learn.sb3` adapts any Stable-Baselines3 algorithm (extra `vcrl[sb3]`).
Environment-specific trainers (the labyrinth's) live in `vcrl.backends`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np

#: Called once per learner update with that update's diagnostics (floats, e.g. PPO's approx_kl).
OnUpdate = Callable[[dict[str, float]], None]


class Trainer(Protocol):
    """What a backend needs from a learner: train, count steps, persist."""

    name: str  # recorded in policy files ("ppo", "optimal", "sb3:PPO", ...)
    kind: str  # the policy it certifies: "sampling" (the table actions are drawn from) or "greedy" (one-hot rows)
    policy_suffix: str  # its policy files' suffix (".npz"; SB3: ".json", the sidecar of the model's .zip)

    def train(
        self, subsystem: str, state: Any | None, n_steps: int, seed: int, on_update: OnUpdate | None = None
    ) -> Any:
        """Train `subsystem` for at least `n_steps` environment steps, from `state` (None: fresh, from `seed`)."""
        ...

    def steps(self, state: Any) -> int:
        """Environment steps the policy state has been trained for."""
        ...

    def save(self, subsystem: str, state: Any, path: Path, header: dict, extra: dict) -> None:
        """Write `state` to a policy file (vcrl.learn.io) with the subsystem `header` and `extra`."""
        ...

    def load(self, subsystem: str, path: Path) -> Any:
        """Read a policy file written by `save` for this trainer."""
        ...

    def config(self) -> dict:
        """The trainer's resolved hyperparameters, for the records."""
        ...


class TabularTrainer(Trainer, Protocol):
    """A trainer over a tabular environment: policies as tables, and rollouts from given states."""

    def table(self, subsystem: str, state: Any) -> np.ndarray:
        """The executed policy as an (S, A) table over the tabular model's states."""
        ...

    def rollouts(
        self, subsystem: str, state: Any, starts: np.ndarray, n_per_start: int, horizon: int, seed: int
    ) -> tuple[np.ndarray, int]:
        """Episodes of the policy from each start row: (successes per start, environment steps)."""
        ...
