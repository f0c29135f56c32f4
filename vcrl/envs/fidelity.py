"""The fidelity check: a system's tabular model tested against the real environment, before any training.

A system with a model (`model: toy-text`, `model: minigrid`) is trained and
verified exactly on that model, so its guarantee is only as good as the
model.  Gymnasium's Taxi with `fickle_passenger=True`, for one, changes the
destination inside `step`, outside `P`.  `check_fidelity` holds the model
against the environment the system file names, when the file loads (so
`vcrl run`, `vcrl verify` and `--resume` all get it), in two parts:

1. Single steps.  Every state-action pair the subsystems can reach is
   sampled: the states reachable in the model's graph (any action, positive
   probability) from each subsystem's entry states within its horizon T_c,
   not expanding its exit states nor terminal states, with every action.
   Each draw starts a fresh episode (`StateAccess.fresh`), puts the
   environment in the state (`StateAccess.place`: toy-text `unwrapped.s`,
   MiniGrid `agent_pos`, `agent_dir`) and calls `env.step(a)` once: `draws`
   draws for a pair whose model row has several outcomes,
   `deterministic_draws` for one with a single outcome.
2. Trajectories.  Single steps from a set state cannot see dynamics that
   depend on history, so `episodes` episodes of up to `steps` uniformly random
   actions follow the environment itself, starting in turn (round robin) from
   its own reset, the initial state and each entry state.

Every observed transition (s, a) -> (s', terminated) is held against the
model: s' must be a model state of positive probability from (s, a), and
`terminated` must be the model's verdict on s' (it ends the episode exactly
at terminal states).  An outcome of model probability 0 is refused at once;
a correct model never produces one, so this part never refuses a correct
model, and deterministic entries must agree exactly.  The draws of a pair
with several outcomes are also counted: each outcome's count is tested
against Binomial(n, p) by an exact two-sided test at level alpha / m, m the
number of (pair, outcome) tests (Bonferroni), so that a correct model is
refused with probability at most `alpha` (1e-6 by default: a false refusal is
a false statement too).  The report's `resolution` says what that detects: at
any tested pair, an outcome whose real probability differs from the model's
by at least `resolution` is refused with probability at least 1/2 (for a
binomial median lies within one of n q).  A pair whose real step departs
with probability q is missed by its single steps with probability (1 - q)^n.

The environment's own time limit (Gymnasium's TimeLimit, MiniGrid's
`max_steps`) is not part of the model: `truncated` is ignored, and vcrl's
horizons T_c bound every subsystem, in the check and in the real-environment
rollouts (`vcrl.backends.system`).

MiniGrid has no slip of its own: the real environment of a MiniGrid system
is MiniGrid with vcrl's slip applied to the chosen action (`SlipWrapper`, or
the same draw in `vcrl.backends.system`).  The slip is vcrl's code, one matrix
in the model and in the environment, so the check tests MiniGrid's `step` per
executed action, where the model is deterministic (outcome k of (s, a) is
MiniGrid's step of action k from s).  A fresh MiniGrid episode for a single
step is the agent placed with `step_count` 0, as the model was built (a
reset would regenerate the grid at the cost of a model build).

A disagreement raises `FidelityError`, one line naming the first pair that
disagrees: the state, the action, what `env.step` did and what the model says.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from vcrl.fields import check_keys
from vcrl.mdp import TabularMDP
from vcrl.spec import Spec


class FidelityError(ValueError):
    """The model disagrees with the environment (or the check cannot run); the message is one line."""


@dataclass(frozen=True)
class FidelitySettings:
    """How hard the model is checked (the system file's `fidelity:` mapping; these are the defaults)."""

    draws: int = 100  # single steps per reachable pair whose model row has several outcomes
    deterministic_draws: int = 1  # single steps per reachable pair with one outcome
    episodes: int = 20  # random-action trajectories, from reset, the initial state and each entry state in turn
    steps: int = 100  # steps per trajectory (fewer where the episode ends)
    alpha: float = 1e-6  # a correct model is refused with probability at most alpha

    def __post_init__(self):
        for name, low in (("draws", 1), ("deterministic_draws", 1), ("episodes", 0), ("steps", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"fidelity {name} must be an integer >= {low}, got {v!r}")
        a = self.alpha
        if isinstance(a, bool) or not isinstance(a, int | float) or not 0.0 < a < 1.0:
            raise ValueError(f"fidelity alpha must lie in (0, 1), got {a!r}")

    @classmethod
    def from_dict(cls, data: Any) -> FidelitySettings:
        if data is None:
            return cls()
        if not isinstance(data, Mapping):
            raise ValueError(f"fidelity must be a mapping of {', '.join(f.name for f in dataclasses.fields(cls))}")
        check_keys(data, [f.name for f in dataclasses.fields(cls)], "fidelity keys")
        return cls(**data)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# ---------------------------------------------------------------- families: how a state is set and read


class StateAccess:
    """How vcrl starts an episode of a model system's environment, puts it in a model state and reads its state."""

    family = ""

    def __init__(self, seed: int):
        self.seed = seed  # the system file's reset seed

    def new_episode(self, env: Any, seed: int | None) -> None:
        """Begin a fresh episode (its randomness from `seed`; None continues the environment's generator)."""
        raise NotImplementedError

    def fresh(self, env: Any) -> None:
        """Begin a fresh episode for one single-step draw (cheap)."""
        raise NotImplementedError

    def place(self, env: Any, state: Any) -> None:
        raise NotImplementedError

    def read(self, env: Any) -> Any:
        raise NotImplementedError

    def action_name(self, action: int) -> str:
        return str(action)


class ToyTextAccess(StateAccess):
    """Gymnasium toy-text: `reset`, then the state index in `env.unwrapped.s`."""

    family = "toy-text"

    def new_episode(self, env: Any, seed: int | None) -> None:
        env.reset(seed=seed)

    def fresh(self, env: Any) -> None:
        env.reset()

    def place(self, env: Any, state: Any) -> None:
        env.unwrapped.s = int(state)

    def read(self, env: Any) -> Any:
        return int(env.unwrapped.s)


class MiniGridAccess(StateAccess):
    """MiniGrid: the grid of `reset(seed)`, the agent's `agent_pos` and `agent_dir`, `step_count` 0."""

    family = "minigrid"
    names = ("left", "right", "forward")

    def new_episode(self, env: Any, seed: int | None) -> None:
        env.reset(seed=self.seed)  # the seed fixes the grid: every episode is on the model's grid
        if seed is not None:
            env.unwrapped.np_random = np.random.default_rng(seed)

    def fresh(self, env: Any) -> None:
        pass  # `place` zeroes step_count: a reset would regenerate the grid

    def place(self, env: Any, state: Any) -> None:
        inner = env.unwrapped
        x, y, d = state
        inner.agent_pos, inner.agent_dir, inner.step_count = (int(x), int(y)), int(d), 0

    def read(self, env: Any) -> Any:
        inner = env.unwrapped
        return (int(inner.agent_pos[0]), int(inner.agent_pos[1]), int(inner.agent_dir))

    def action_name(self, action: int) -> str:
        return f"{action} ({self.names[action]})" if 0 <= action < len(self.names) else str(action)


def state_access(model: str, seed: int) -> StateAccess:
    return {"toy-text": ToyTextAccess, "minigrid": MiniGridAccess}[model](seed)


def executed_model(model: str, mdp: TabularMDP) -> tuple[np.ndarray, np.ndarray]:
    """The distribution of one `env.step(a)` per model state and environment action: (next, probs), (S, A, K).

    toy-text: the model itself.  MiniGrid: outcome k of (s, a) is the executed action k, whatever a (see
    `vcrl.envs.minigrid_model`), so `env.step(k)` goes to next_states[s, 0, k] with probability 1."""
    if model == "minigrid":
        return mdp.next_states[:, 0, :, None].copy(), np.ones((mdp.n_states, mdp.next_states.shape[2], 1))
    return mdp.next_states, mdp.probs


# ---------------------------------------------------------------- what the subsystems can reach


def reachable_states(mdp: TabularMDP, spec: Spec, stop: np.ndarray) -> np.ndarray:
    """Model states (indices, sorted) some subsystem can act in: reachable from its entry states in fewer than
    T_c steps, any action, without passing through its exit states or `stop` (terminal) states."""
    expand = np.zeros(mdp.n_states, dtype=bool)
    support = mdp.probs > 0
    for c in spec.subsystems:
        halt = stop.copy()
        halt[mdp.indices(c.exit)] = True
        seen = np.zeros(mdp.n_states, dtype=bool)
        frontier = np.unique(mdp.indices(c.entry))
        seen[frontier] = True
        for _ in range(c.horizon):
            frontier = frontier[~halt[frontier]]
            expand[frontier] = True
            if not len(frontier):
                break
            nxt = np.unique(mdp.next_states[frontier][support[frontier]])
            frontier = nxt[~seen[nxt]]
            seen[frontier] = True
    return np.flatnonzero(expand)


# ---------------------------------------------------------------- the check


def _describe(state: Any) -> str:
    return f"({', '.join(map(str, state))})" if isinstance(state, tuple) else str(state)


class _Model:
    """One `env.step`'s distribution per (model state, environment action), and the terminal verdict."""

    def __init__(self, mdp: TabularMDP, nxt: np.ndarray, probs: np.ndarray, terminal: np.ndarray, access):
        self.mdp, self.nxt, self.probs, self.access = mdp, nxt, probs, access
        self.terminal: list[bool] = [bool(t) for t in terminal]
        self._outcomes: dict[tuple[int, int], dict[int, float]] = {}

    def outcomes(self, i: int, a: int) -> dict[int, float]:
        """Next-state index -> probability (outcomes of one state summed)."""
        out = self._outcomes.get((i, a))
        if out is None:
            out = {}
            for t, p in zip(self.nxt[i, a].tolist(), self.probs[i, a].tolist(), strict=True):
                if p > 0:
                    out[t] = out.get(t, 0.0) + p
            self._outcomes[(i, a)] = out
        return out

    def says(self, i: int, a: int) -> str:
        parts = [
            f"state {_describe(self.mdp.states[t])}"
            + (" (episode ends)" if self.terminal[t] else "")
            + f" w.p. {p:.6g}"
            for t, p in sorted(self.outcomes(i, a).items(), key=lambda kv: -kv[1])
        ]
        more = f" and {len(parts) - 4} more" if len(parts) > 4 else ""
        return ", ".join(parts[:4]) + more

    def pair(self, i: int, a: int) -> str:
        return f"state {_describe(self.mdp.states[i])}, action {self.access.action_name(a)}"

    def check(self, i: int, a: int, reached: Any, terminated: bool, how: str) -> int:
        """The index of `reached`, or FidelityError when the model gives the transition probability 0."""
        j = self.mdp.index.get(reached)
        did = f"env.step {how}from {self.pair(i, a)} led to "
        if j is None:
            raise FidelityError(
                f"{did}{reached!r}, which is not a state of the model; the model says: {self.says(i, a)}"
            )
        if j not in self.outcomes(i, a):
            ends = " (episode ends)" if terminated else ""
            raise FidelityError(
                f"{did}state {_describe(reached)}{ends}, which the model gives probability 0; "
                f"the model says: {self.says(i, a)}"
            )
        if terminated != self.terminal[j]:
            what = "ended the episode" if terminated else "did not end the episode"
            model = "ends it there" if self.terminal[j] else "does not end it there"
            raise FidelityError(
                f"env.step {how}from {self.pair(i, a)} led to state {_describe(reached)} and {what}; the model {model}"
            )
        return j


def _step(env: Any, m: _Model, i: int, a: int) -> bool:
    """`env.step(a)` from model state i; whether the episode terminated (truncation is ignored: see the module
    docstring)."""
    try:
        _, _, terminated, _, _ = env.step(a)
    except Exception as exc:
        raise FidelityError(f"env.step from {m.pair(i, a)} raised {type(exc).__name__}: {exc}") from None
    return bool(terminated)


def _place(access: StateAccess, env: Any, state: Any) -> None:
    try:
        access.place(env, state)
    except Exception as exc:
        raise FidelityError(
            f"the environment cannot be put in state {_describe(state)} ({access.family}: {type(exc).__name__}: {exc})"
        ) from None


def _read(access: StateAccess, env: Any) -> Any:
    try:
        return access.read(env)
    except Exception as exc:
        raise FidelityError(
            f"the environment's state cannot be read ({access.family}: {type(exc).__name__}: {exc})"
        ) from None


def binomial_tests(n: np.ndarray, p: np.ndarray, counts: np.ndarray, alpha: float) -> tuple[np.ndarray, float]:
    """Exact two-sided binomial p-values, min(1, 2 min(P(C <= c), P(C >= c))) for C ~ Binomial(n, p), and the
    resolution of the tests at level alpha / m (m = len(p)): the largest, over tests, distance from p beyond
    which a real probability is refused with probability at least 1/2 (on a side the test cannot refuse, the
    largest deviation possible there: p below, 1 - p above)."""
    from scipy import stats

    pv = np.minimum(1.0, 2.0 * np.minimum(stats.binom.cdf(counts, n, p), stats.binom.sf(counts - 1, n, p)))
    tail = alpha / max(1, len(p)) / 2.0
    resolution = 0.0
    for nn, pp in set(zip(n.tolist(), p.tolist(), strict=True)):
        ks = np.arange(nn + 1)
        high = ks[stats.binom.sf(ks - 1, nn, pp) <= tail]  # a count >= high[0] is refused
        low = ks[stats.binom.cdf(ks, nn, pp) <= tail]  # ... and so is one <= low[-1]
        up = high[0] / nn - pp if len(high) else 1.0 - pp
        down = pp - low[-1] / nn if len(low) else pp
        resolution = max(resolution, up, down)
    return pv, float(resolution)


def check_fidelity(
    env: Any,
    model: str,
    mdp: TabularMDP,
    terminal: np.ndarray,
    spec: Spec,
    settings: FidelitySettings,
    seed: int,
) -> dict:
    """Check `mdp` against `env` (see the module docstring); the report, or FidelityError (one line).

    `terminal` marks the model states where the real episode ends; `seed` is the system file's reset seed,
    which also seeds the check (the same file is checked the same way every time)."""
    access = state_access(model, seed)
    nxt, probs = executed_model(model, mdp)
    m = _Model(mdp, nxt, probs, terminal, access)
    n_actions = nxt.shape[1]
    states = reachable_states(mdp, spec, terminal | mdp.absorbing)
    access.new_episode(env, seed)
    tests, single, stochastic_pairs = _single_steps(env, m, access, states, settings)
    arr = np.array([t[3:] for t in tests], dtype=float).reshape(-1, 3)
    pv, resolution = binomial_tests(arr[:, 2].astype(np.int64), arr[:, 0], arr[:, 1], settings.alpha)
    level = settings.alpha / max(1, len(tests))
    bad = np.flatnonzero(pv <= level)
    if len(bad):
        i, a, t, p, c, n = tests[int(bad[0])]
        raise FidelityError(
            f"env.step from {m.pair(i, a)} led to state {_describe(mdp.states[t])} in {c} of {n} draws; "
            f"the model gives it probability {p:.6g} (exact binomial test: p-value {pv[bad[0]]:.3g} <= "
            f"alpha / {len(tests)} = {level:.3g}); the model says: {m.says(i, a)}"
        )
    transitions = _trajectories(env, m, access, spec, settings, seed)
    return {
        "pairs": int(len(states) * n_actions),
        "states": int(len(states)),
        "stochastic_pairs": stochastic_pairs,
        "single_steps": single,
        "tests": len(tests),
        "resolution": resolution,
        "transitions": transitions,
        "seed": seed,
        **settings.to_dict(),
    }


def _single_steps(env: Any, m: _Model, access: StateAccess, states: np.ndarray, settings: FidelitySettings):
    """Draw `env.step` from every pair; (binomial tests (state, action, outcome, p, count, draws), draws made,
    pairs with several outcomes)."""
    tests: list[tuple[int, int, int, float, int, int]] = []
    single = stochastic_pairs = 0
    for i in map(int, states):
        for a in range(m.nxt.shape[1]):
            support = m.outcomes(i, a)
            n = settings.draws if len(support) > 1 else settings.deterministic_draws
            counts: dict[int, int] = {}
            for _ in range(n):
                access.fresh(env)
                _place(access, env, m.mdp.states[i])
                terminated = _step(env, m, i, a)
                j = m.check(i, a, _read(access, env), terminated, "")
                counts[j] = counts.get(j, 0) + 1
            single += n
            if len(support) > 1:
                stochastic_pairs += 1
                tests += [(i, a, t, p, counts.get(t, 0), n) for t, p in sorted(support.items())]
    return tests, single, stochastic_pairs


def _trajectories(env: Any, m: _Model, access: StateAccess, spec: Spec, settings: FidelitySettings, seed: int) -> int:
    """Follow random actions in the environment and check every transition; the number of steps taken."""
    mdp = m.mdp
    starts: list[Any] = [None, spec.task.initial_state]  # None: the environment's own reset
    for c in spec.subsystems:
        starts += sorted(c.entry, key=mdp.index.__getitem__)
    starts = list(dict.fromkeys(starts))
    rng = np.random.default_rng([seed, 0xF1DE])
    n_actions = m.nxt.shape[1]
    total = 0
    for e in range(settings.episodes):
        start = starts[e % len(starts)]
        where = "the environment's reset" if start is None else f"state {_describe(start)}"
        access.new_episode(env, int(rng.integers(2**31)))
        if start is not None:
            _place(access, env, start)
        here = _read(access, env)
        i = mdp.index.get(here)
        if i is None:
            raise FidelityError(f"the environment's reset put it in {here!r}, which is not a state of the model")
        for k in range(settings.steps):
            if m.terminal[i]:
                break
            a = int(rng.integers(n_actions))
            terminated = _step(env, m, i, a)
            total += 1
            i = m.check(i, a, _read(access, env), terminated, f"(step {k + 1} of a random trajectory from {where}) ")
            if terminated:
                break
    return total


def describe(report: Mapping[str, Any]) -> str:
    """The fidelity check in words, for the guarantee statement."""
    stochastic = (
        f", {report['draws']} draws each for the {report['stochastic_pairs']} with several outcomes (exact "
        f"binomial tests, alpha {report['alpha']:g}, resolution {report['resolution']:.3g})"
        if report["stochastic_pairs"]
        else ""
    )
    return (
        f"checked against the environment before training: {report['pairs']} state-action pairs, "
        f"{report['deterministic_draws']} draw(s) each for those with one outcome{stochastic}, and "
        f"{report['episodes']} random trajectories ({report['transitions']} steps)"
    )
