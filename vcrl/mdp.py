"""Tabular MDPs: the exchange format between environments and exact verification.

An environment that is tabular (the discrete labyrinth) exports its dynamics as
a `TabularMDP`; the verification stage works on it without importing any
environment code.  Each (state, action) has K outcomes given as successor
indices and probabilities (zero-probability padding is allowed), which keeps
the model dense, small and fast to vectorise.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from vcrl.spec import State


@dataclass(frozen=True, eq=False)
class TabularMDP:
    """States, actions, and a successor table next_states[s, a, k] with probabilities probs[s, a, k].

    `absorbing` marks states that end every episode as a failure (lava): their
    rows are self-loops and no subtask may succeed through them.
    """

    states: tuple[State, ...]
    actions: tuple[str, ...]
    next_states: np.ndarray  # (S, A, K) int64
    probs: np.ndarray  # (S, A, K) float64, rows sum to 1
    absorbing: np.ndarray  # (S,) bool

    def __post_init__(self):
        n, a = len(self.states), len(self.actions)
        if self.next_states.shape[:2] != (n, a) or self.probs.shape != self.next_states.shape:
            raise ValueError("next_states and probs must both have shape (S, A, K)")
        if not np.allclose(self.probs.sum(axis=2), 1.0, atol=1e-12):
            raise ValueError("transition probabilities must sum to 1 for every state and action")

    @property
    def n_states(self) -> int:
        return len(self.states)

    @property
    def n_actions(self) -> int:
        return len(self.actions)

    @cached_property
    def index(self) -> dict[State, int]:
        """State -> position in `states`."""
        return {s: i for i, s in enumerate(self.states)}

    def indices(self, states) -> np.ndarray:
        """Positions of a collection of states (sorted), raising KeyError for unknown ones."""
        return np.array(sorted(self.index[s] for s in states), dtype=np.int64)

    def matrix(self, action: int) -> sp.csr_matrix:
        """The (S, S) transition matrix of one action, duplicates summed."""
        n = self.n_states
        rows = np.repeat(np.arange(n), self.next_states.shape[2])
        return sp.csr_matrix((self.probs[:, action].ravel(), (rows, self.next_states[:, action].ravel())), shape=(n, n))

    def transitions(self) -> list[tuple[int, int, int, float]]:
        """Every (i, a, j, probability) with probability > 0, duplicates merged, sorted."""
        out = []
        for a in range(self.n_actions):
            m = self.matrix(a).tocoo()
            out += [(int(i), a, int(j), float(p)) for i, j, p in zip(m.row, m.col, m.data, strict=True) if p > 0]
        return sorted(out)
