"""Learning subsystem policies (Section 5.1): an algorithm-independent trainer interface.

A trainer turns (subsystem, policy state or None, environment steps, seed)
into a new policy state that knows its step count; training again continues
from where it stopped.  The default trainer is PPO in JAX (`vcrl.learn.ppo`);
`vcrl.learn.sb3` adapts any Stable-Baselines3 algorithm (extra `vcrl[sb3]`).
"""

from __future__ import annotations

from typing import Any, Protocol


class Trainer(Protocol):
    """What the ICRL loop needs from a learning algorithm."""

    def train(self, subsystem: str, state: Any | None, n_steps: int, seed: int) -> Any:
        """Train `subsystem` for at least `n_steps` environment steps, from `state` (None: a fresh policy)."""

    def steps(self, state: Any) -> int:
        """Environment steps the policy state has been trained for."""
