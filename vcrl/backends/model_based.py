"""Model-based RL on a tabular environment (`--trainer model-based`): learn the dynamics from episodes, plan on them.

A subsystem's episodes start at its entry states and end at its exit
(success), in lava (failure) or after T_c steps, as PPO's do.  The learner
sees only what an episode shows: the successor index of every step, and
whether it succeeded or failed.  From those counts it builds an empirical
model P^(s' | s, a) = n(s, a, s') / n(s, a), with success and failure as two
extra states, and plans on it with vcrl's finite-horizon value iteration
(`vcrl.verify.optimal`), every `batch` steps of its `n_envs` episodes:

- exploring (the behaviour policy, which reads the clock): with k steps to go,
  the action greedy in Q_k of an *optimistic* model.  A pair seen fewer than
  `known` times leads to success (R-MAX; Brafman and Tennenholtz, JMLR 2002),
  and a known pair moves bonus / sqrt(n(s, a)) of its mass to success (a
  count-based bonus in the spirit of MBIE-EB; Strehl and Littman, JCSS 2008);
- certified (`table`): the stationary policy greedy with T_c steps to go
  (`greedy_optimal_table`) in a *pessimistic* model, where unknown pairs fail
  and a known pair moves penalty / sqrt(n(s, a)) to failure, so that a route
  seen less often is trusted less.

Why it matters on the labyrinth: its objective is the reach probability
within T_c itself, not a discounted return, so once it has seen the tour
through other rooms that c4's sigma* needs (`benchmarks/bench_c4.py`), it
plans it.  The learner reads the environment's probabilities only through
`TabularEpisodes`, the simulator it samples; `rollouts` (estimation) runs the
certified table in the model, as every tabular trainer's do.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from functools import cached_property, lru_cache
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import scipy.sparse as sp

from vcrl.learn import OnUpdate
from vcrl.learn.io import load_policy, read_metadata, save_policy
from vcrl.mdp import TabularMDP
from vcrl.spec import Spec
from vcrl.verify import greedy_optimal_table, greedy_stage_actions, simulate_subtask
from vcrl.verify.sampling import sample_categorical

_U64 = 2**64 - 1  # a negative seed seeds the stream by its two's complement, as NumPy takes no negative entropy


@dataclass(frozen=True)
class ModelBasedConfig:
    """The model-based learner's settings (chosen on labyrinth c4, seeds 0-4: `benchmarks/bench_c4.py`)."""

    known: int = 3  # visits before a pair's estimate is used
    bonus: float = 0.1  # exploring: bonus / sqrt(n) of a known pair's mass goes to success
    penalty: float = 0.03  # certified policy: penalty / sqrt(n) of a known pair's mass goes to failure
    n_envs: int = 16  # episodes run side by side
    batch: int = 256  # steps of each episode between two plans

    def __post_init__(self):
        for name in ("known", "n_envs", "batch"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"model-based setting {name} must be an integer >= 1, got {v!r}")
        for name in ("bonus", "penalty"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not v >= 0:
                raise ValueError(f"model-based setting {name} must be a number >= 0, got {v!r}")

    @classmethod
    def from_dict(cls, raw: Any) -> ModelBasedConfig:
        """From a config file's `model_based` section (None: the defaults); ValueError names an unknown key."""
        raw = dict(raw or {})
        unknown = sorted(set(raw) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"unknown model_based setting(s): {', '.join(unknown)}")
        return cls(**raw)


class TabularEpisodes:
    """A subsystem's episodes in a tabular model, by sampling: the learner's environment.

    `reset` draws entry states uniformly (as `vcrl.envs.tabular_jax.reset`
    does); `step` draws each successor from P(s, a, .) with
    `sample_categorical` and says whether it is an exit (success) or an
    absorbing lava state (failure)."""

    def __init__(self, mdp: TabularMDP, entry, exit):
        self._entry = mdp.indices(entry)
        self._exit = np.zeros(mdp.n_states, bool)
        self._exit[mdp.indices(exit)] = True
        self._exit &= ~mdp.absorbing
        self._absorbing = mdp.absorbing
        self._next, self._cdf = mdp.next_states, np.cumsum(mdp.probs, axis=2)

    def reset(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return self._entry[rng.integers(len(self._entry), size=n)]

    def step(
        self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(successors, success, failure) of one step of every episode."""
        nxt = self._next[states, actions, sample_categorical(rng, self._cdf[states, actions])]
        return nxt, self._exit[nxt], self._absorbing[nxt]


class ModelState(NamedTuple):
    """A model-based policy: the counts it learned from, its episodes in flight, its seed and step count.

    The counts are sparse: n(pair, outcome) for pair = s * A + a and outcome a
    successor index, S (success) or S + 1 (failure)."""

    pairs: np.ndarray  # (m,) int64
    outcomes: np.ndarray  # (m,) int64
    counts: np.ndarray  # (m,) int64
    state: np.ndarray  # (n_envs,) int64: each episode's current state
    clock: np.ndarray  # (n_envs,) int64: steps each episode has taken
    seed: np.ndarray  # () int64: with `steps`, seeds each training call's random stream
    steps: np.ndarray  # () int64


def empirical_model(counts: sp.csr_matrix, n_states: int, n_actions: int, known: int, shift: float, sink: int):
    """The empirical model of `counts` ((S * A, S + 2) visits), as a `TabularMDP` over S + 2 states.

    Row (s, a) with n >= `known` visits: P^(s, a, .) scaled by 1 - b and b to
    `sink` (S: success, S + 1: failure), b = min(1, shift / sqrt(n)); a row
    seen fewer times goes to `sink`.  Success and failure are self-loops;
    failure is absorbing."""
    S, A = n_states, n_actions
    counts = counts.tocsr()
    counts.sum_duplicates()
    n = np.asarray(counts.sum(axis=1)).ravel()
    width = np.diff(counts.indptr)
    k = int(width.max(initial=0)) + 1
    nxt = np.full(((S + 2) * A, k), sink, np.int64)
    prob = np.zeros(((S + 2) * A, k))
    ok = n >= known
    b = np.where(ok, np.minimum(1.0, shift / np.sqrt(np.maximum(n, 1))), 1.0)
    row = np.repeat(np.arange(S * A), width)
    col = np.arange(counts.nnz) - np.repeat(counts.indptr[:-1], width)
    m = ok[row]
    nxt[row[m], col[m]] = counts.indices[m]
    prob[row[m], col[m]] = (1.0 - b[row[m]]) * counts.data[m] / n[row[m]]
    prob[np.arange(S * A), k - 1] += b  # the last column is free in every row and points at the sink
    nxt[S * A : (S + 1) * A] = S
    nxt[(S + 1) * A :] = S + 1
    prob[S * A :, 0] = 1.0
    prob[S * A :, 1:] = 0.0
    absorbing = np.zeros(S + 2, bool)
    absorbing[S + 1] = True
    return TabularMDP(_states(S + 2), ("",) * A, nxt.reshape(S + 2, A, k), prob.reshape(S + 2, A, k), absorbing)


@lru_cache(maxsize=8)
def _states(n: int) -> tuple:
    """The empirical model's states: (i,) for every index."""
    return tuple((i,) for i in range(n))


class ModelBasedTrainer:
    """The model-based learner for every subsystem of a tabular model (`vcrl.learn.TabularTrainer`)."""

    name = "model-based"
    kind = "greedy"
    policy_suffix = ".npz"

    def __init__(self, mdp: TabularMDP, spec: Spec, settings: Any = None):
        self.mdp, self.spec = mdp, spec
        self.settings = settings if isinstance(settings, ModelBasedConfig) else ModelBasedConfig.from_dict(settings)
        self._tables: dict[str, tuple[ModelState, np.ndarray]] = {}  # the last certified table per subsystem

    @cached_property
    def _episodes(self) -> dict[str, TabularEpisodes]:
        return {c.name: TabularEpisodes(self.mdp, c.entry, c.exit) for c in self.spec.subsystems}

    def config(self) -> dict:
        return asdict(self.settings)

    def _counts(self, state: ModelState) -> sp.csr_matrix:
        S, A = self.mdp.n_states, self.mdp.n_actions
        return sp.csr_matrix((state.counts, (state.pairs, state.outcomes)), shape=(S * A, S + 2), dtype=np.int64)

    def model(self, state: ModelState, optimistic: bool) -> TabularMDP:
        """The empirical model the learner plans on: optimistic (exploring) or pessimistic (certified)."""
        return self._model(self._counts(state), optimistic)

    def _model(self, counts: sp.csr_matrix, optimistic: bool) -> TabularMDP:
        S, A, cfg = self.mdp.n_states, self.mdp.n_actions, self.settings
        shift, sink = (cfg.bonus, S) if optimistic else (cfg.penalty, S + 1)
        return empirical_model(counts, S, A, cfg.known, shift, sink)

    def train(
        self, subsystem: str, state: ModelState | None, n_steps: int, seed: int, on_update: OnUpdate | None = None
    ) -> ModelState:
        env, cfg = self._episodes[subsystem], self.settings
        horizon = self.spec.subsystem(subsystem).horizon
        S, A = self.mdp.n_states, self.mdp.n_actions
        if state is None:
            empty = np.zeros(0, np.int64)
            rng = np.random.default_rng([int(seed) & _U64, 0])
            start = env.reset(rng, cfg.n_envs).astype(np.int64)
            zero = np.zeros(cfg.n_envs, np.int64)
            state = ModelState(empty, empty, empty, start, zero, np.array(seed, np.int64), np.array(0, np.int64))
        rng = np.random.default_rng([int(state.seed) & _U64, int(state.steps) + 1])
        counts = self._counts(state)
        s, clock, steps = state.state.copy(), state.clock.copy(), int(state.steps)
        target = steps + int(n_steps)
        while steps < target:
            plan = greedy_stage_actions(self._model(counts, True), [(S,)], horizon)
            pairs, outcomes = [], []
            n = min(cfg.batch, -(-(target - steps) // cfg.n_envs))  # the last plan runs only what is left
            for _ in range(n):
                a = plan[horizon - 1 - clock, s]
                nxt, won, lost = env.step(s, a, rng)
                pairs.append(s * A + a)
                outcomes.append(np.where(won, S, np.where(lost, S + 1, nxt)))
                clock += 1
                done = won | lost | (clock >= horizon)
                s = np.where(done, 0, nxt)
                if done.any():
                    s[done] = env.reset(rng, int(done.sum()))
                    clock[done] = 0
            steps += n * cfg.n_envs
            p, o = np.concatenate(pairs), np.concatenate(outcomes)
            counts = counts + sp.csr_matrix((np.ones(len(p), np.int64), (p, o)), shape=counts.shape)
            if on_update is not None:
                visits = np.asarray(counts.sum(axis=1)).ravel()
                on_update({"known_pairs": float((visits >= cfg.known).sum()), "successes": float(counts[:, S].sum())})
        return ModelState(**_arrays(counts), state=s, clock=clock, seed=state.seed, steps=np.array(steps, np.int64))

    def steps(self, state: ModelState) -> int:
        return int(state.steps)

    def table(self, subsystem: str, state: ModelState) -> np.ndarray:
        """The certified policy: greedy with T_c steps to go in the pessimistic model, over the model's states."""
        cached = self._tables.get(subsystem)
        if cached is None or cached[0] is not state:  # states are never changed in place: identity will do
            horizon = self.spec.subsystem(subsystem).horizon
            table = greedy_optimal_table(self.model(state, False), [(self.mdp.n_states,)], horizon)
            cached = self._tables[subsystem] = (state, table[: self.mdp.n_states])
        return cached[1]

    def rollouts(
        self, subsystem: str, state: ModelState, starts: np.ndarray, n_per_start: int, horizon: int, seed: int
    ) -> tuple[np.ndarray, int]:
        exit_states = self.spec.subsystem(subsystem).exit
        table = self.table(subsystem, state)
        return simulate_subtask(self.mdp, table, starts, exit_states, horizon, n_per_start, np.random.default_rng(seed))

    def save(self, subsystem: str, state: ModelState, path: Path, header: dict, extra: dict) -> None:
        extra = {**extra, "model_entries": len(state.counts)}
        save_policy(
            path,
            state,
            subsystem=header,
            steps=self.steps(state),
            algorithm=self.name,
            config=self.config(),
            extra=extra,
        )

    def load(self, subsystem: str, path: Path) -> ModelState:
        m = read_metadata(path).get("extra", {}).get("model_entries")
        m = m if isinstance(m, int) and m >= 0 else 0
        e, n = np.zeros(m, np.int64), np.zeros(self.settings.n_envs, np.int64)
        zero = np.array(0, np.int64)
        state, _ = load_policy(path, ModelState(e, e, e, n, n, zero, zero))
        return state


def _arrays(counts: sp.csr_matrix) -> dict[str, np.ndarray]:
    """The sparse counts as ModelState's pairs, outcomes and counts (row-major order)."""
    coo = counts.tocoo()
    return {
        "pairs": coo.row.astype(np.int64),
        "outcomes": coo.col.astype(np.int64),
        "counts": coo.data.astype(np.int64),
    }
