"""The MDP's dynamics compressed to distinct successors per state, and the chain a policy induces.

`_successors(mdp)` is computed once per MDP (cached weakly); every exact
computation of a policy's behaviour goes through `_chain`.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from vcrl.mdp import TabularMDP


@dataclass(frozen=True, eq=False)
class _Successors:
    """Distinct successors per state: succ[s, j] and R[s, a, j] = P(s -a-> succ[s, j]).

    The (S, A, K) table can list one successor under several outcomes (the
    slip model does); merging them gives the narrowest fixed-width form, and
    P_pi[s, j] = sum_a pi(s, a) R[s, a, j] is then one small product.
    """

    succ: np.ndarray  # (S, J) int64, padded with s itself at zero probability
    weight: np.ndarray  # (S, A, J) float64


_SUCCESSORS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _successors(mdp: TabularMDP) -> _Successors:
    cached = _SUCCESSORS.get(mdp)
    if cached is not None:
        return cached
    n, a, k = mdp.next_states.shape
    s_idx = np.broadcast_to(np.arange(n)[:, None, None], (n, a, k)).ravel()
    a_idx = np.broadcast_to(np.arange(a)[None, :, None], (n, a, k)).ravel()
    nxt, prob = mdp.next_states.ravel().astype(np.int64), mdp.probs.ravel()
    keep = prob > 0
    s_idx, a_idx, nxt, prob = s_idx[keep], a_idx[keep], nxt[keep], prob[keep]
    pairs, inverse = np.unique(s_idx * n + nxt, return_inverse=True)
    pair_state = pairs // n
    first = np.searchsorted(pair_state, np.arange(n))  # every state has >= 1 successor
    slot = np.arange(len(pairs)) - first[pair_state]
    width = int(slot.max()) + 1
    succ = np.repeat(np.arange(n, dtype=np.int64)[:, None], width, axis=1)
    succ[pair_state, slot] = pairs % n
    weight = np.zeros((n, a, width))
    np.add.at(weight, (s_idx, a_idx, slot[inverse]), prob)
    out = _Successors(succ, weight)
    _SUCCESSORS[mdp] = out
    return out


def _chain(succ: _Successors, pi: np.ndarray) -> np.ndarray:
    """P_pi[b, s, j]: the Markov chain induced by each policy of a (B, S, A) batch."""
    return np.einsum("bsa,saj->bsj", pi, succ.weight, optimize=True)
