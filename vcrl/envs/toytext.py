"""Gymnasium's toy-text environments (FrozenLake, Taxi, CliffWalking) as exact tabular models.

These environments publish their dynamics in `env.unwrapped.P`:
`P[s][a]` is a list of `(probability, next_state, reward, terminated)`.  The
model keeps every outcome; a state entered with `terminated=True` ends the
real episode, so in the model it becomes a self-loop (nothing happens after
termination) and is reported in `terminal`.  Which terminal states are
failures (FrozenLake's holes) is the system file's `failure` region, not
inferred from rewards (CliffWalking's goal pays -1 like every step).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vcrl.mdp import TabularMDP


class ModelError(ValueError):
    """The environment exposes no model vcrl can read; the message is one line."""


def toy_text_model(env: Any) -> tuple[TabularMDP, np.ndarray]:
    """The tabular model of a toy-text env (`env.unwrapped.P`) and its terminal-state mask.

    States are the env's integers 0..S-1, actions its integers 0..A-1; no
    state is absorbing (the caller marks its failure states).  Rows are
    padded with zero-probability self-loops to one width K.
    """
    inner = env.unwrapped
    P = getattr(inner, "P", None)
    if not isinstance(P, dict) or not P:
        raise ModelError(f"{type(inner).__name__} has no toy-text transition table P")
    n_s, n_a = int(inner.observation_space.n), int(inner.action_space.n)
    width = max(len(P[s][a]) for s in range(n_s) for a in range(n_a))
    nxt = np.tile(np.arange(n_s, dtype=np.int64)[:, None, None], (1, n_a, width))
    prob = np.zeros((n_s, n_a, width))
    terminal = np.zeros(n_s, dtype=bool)
    for s in range(n_s):
        for a in range(n_a):
            for k, (p, t, _, done) in enumerate(P[s][a]):
                nxt[s, a, k], prob[s, a, k] = int(t), float(p)
                terminal[int(t)] |= bool(done) and p > 0
    for end in np.flatnonzero(terminal):  # the episode is over: a self-loop, whatever P says after it
        nxt[end], prob[end] = end, 0.0
        prob[end, :, 0] = 1.0
    mdp = TabularMDP(tuple(range(n_s)), tuple(map(str, range(n_a))), nxt, prob, np.zeros(n_s, dtype=bool))
    return mdp, terminal
