"""Policy tables for exercising verification: softmax policies and goal-directed logits.

Theorem 1 holds for every subsystem policy, so its checks need many
policies, from near-uniform to near-deterministic and from hopeless to near
optimal. Softmax of random logits covers the first axis; adding the Q-values
of discounted reachability covers the second.
"""

from __future__ import annotations

from collections.abc import Collection

import numpy as np

from vcrl.mdp import TabularMDP
from vcrl.spec import State


def softmax_policies(logits: np.ndarray, temperature: float | np.ndarray = 1.0) -> np.ndarray:
    """Row-wise softmax of (..., S, A) logits at `temperature` (a scalar, or one per leading index)."""
    logits = np.asarray(logits, dtype=float)
    temp = np.asarray(temperature, dtype=float)
    if np.any(temp <= 0):
        raise ValueError("temperatures must be positive")
    temp = temp.reshape(temp.shape + (1,) * (logits.ndim - temp.ndim))
    z = logits / temp
    z = np.exp(z - z.max(axis=-1, keepdims=True))
    return z / z.sum(axis=-1, keepdims=True)


def reach_q_values(
    mdp: TabularMDP, exit: Collection[State], discount: float = 0.9, iterations: int = 200
) -> np.ndarray:
    """Q(s, a) of the discounted objective E[discount^(steps to reach exit)], lava worth 0: shape (S, A).

    Unlike undiscounted reach probabilities, which are near 1 almost
    everywhere for long horizons, these Q-values rank actions by how fast
    they lead to the exit, so softmax(Q / temperature) is goal directed.
    """
    goal = np.zeros(mdp.n_states, bool)
    goal[mdp.indices(exit)] = True
    goal &= ~mdp.absorbing
    value = goal.astype(float)
    for _ in range(iterations):
        q = discount * (mdp.probs * value[mdp.next_states]).sum(axis=2)
        value = np.where(goal, 1.0, np.where(mdp.absorbing, 0.0, q.max(axis=1)))
    return discount * (mdp.probs * value[mdp.next_states]).sum(axis=2)
