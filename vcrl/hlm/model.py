"""The high-level model (HLM), a parametric MDP whose actions are subsystems (Section 4.1).

Environment states are grouped by the equivalence relation of Section 4.1: two
states are equivalent when they lie in the entry sets of exactly the same
subsystems and agree on membership of F_targ.  The target set forms the goal
class; every state in no entry set (and not in F_targ) forms the failure class.
Only states that the spec mentions matter, so the quotient is built from them.

Subsystem c, available at every class inside I_c, moves to succ(c) (the class
of its exit set, unique by composability) with probability p_c and to the
failure class with probability 1 - p_c.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from vcrl.spec import Spec, State, entry_index, validate

GOAL = "goal"
FAIL = "fail"


@dataclass(frozen=True)
class HLMState:
    """One equivalence class: its index, the subsystems available there, and its states."""

    index: int
    available: tuple[str, ...]
    states: frozenset
    kind: str = "class"  # "class", "goal" or "fail"

    @property
    def label(self) -> str:
        if self.kind != "class":
            return self.kind
        return "{" + ",".join(self.available) + "}"


@dataclass(frozen=True)
class HLM:
    """The parametric MDP (S~, s~0, s~goal, s~fail, C, P~) built from a spec.

    Arrays are indexed by subsystem position in `names` and by HLM state index:
    `succ[k]` is succ(c_k), `sources[k]` the classes where c_k is available.
    """

    spec: Spec
    states: tuple[HLMState, ...]
    initial: int
    goal: int
    fail: int
    names: tuple[str, ...]
    succ: np.ndarray  # (n_subsystems,) int
    actions: tuple[tuple[int, ...], ...]  # per HLM state: indices of available subsystems
    sources: tuple[tuple[int, ...], ...]  # per subsystem: HLM states where it is available

    @property
    def n_states(self) -> int:
        return len(self.states)

    @property
    def n_subsystems(self) -> int:
        return len(self.names)

    @cached_property
    def index(self) -> dict[str, int]:
        return {n: k for k, n in enumerate(self.names)}

    @property
    def lower(self) -> np.ndarray:
        """Hard lower bounds on p (the estimates, eq. 16)."""
        return np.array([c.lower for c in self.spec.subsystems], dtype=float)

    @property
    def upper(self) -> np.ndarray:
        """Hard upper bounds on p (eq. 17 for converged subsystems, 1 otherwise, or a given cap)."""
        return np.array([c.upper for c in self.spec.subsystems], dtype=float)

    @property
    def estimates(self) -> np.ndarray:
        return np.array([c.estimate for c in self.spec.subsystems], dtype=float)

    def class_of(self, state: State) -> int:
        """The HLM state (equivalence class) of an environment state."""
        if state in self.spec.task.target:
            return self.goal
        return self._class_index.get(state, self.fail)

    @cached_property
    def _class_index(self) -> dict[State, int]:
        return {x: s.index for s in self.states if s.kind == "class" for x in s.states}

    def params(self, p) -> np.ndarray:
        """Parameters as an array in subsystem order, from an array or a name -> value mapping."""
        if isinstance(p, dict):
            missing = set(self.names) - set(p)
            if missing:
                raise KeyError(f"no parameter for subsystems: {', '.join(sorted(missing))}")
            return np.array([float(p[n]) for n in self.names])
        arr = np.asarray(p, dtype=float)
        if arr.shape != (self.n_subsystems,):
            raise ValueError(f"expected {self.n_subsystems} parameters, got shape {arr.shape}")
        return arr

    def edges(self) -> list[tuple[int, int, int]]:
        """All (state, subsystem, successor) triples with the subsystem available at the state."""
        return [(s, k, int(self.succ[k])) for s, acts in enumerate(self.actions) for k in acts]

    def cycles(self) -> list[list[str]]:
        """Elementary cycles of the HLM's action graph, as lists of subsystem names."""
        import networkx as nx

        g = nx.DiGraph()
        for s, k, t in self.edges():
            g.add_edge(("s", s), ("c", s, k))
            g.add_edge(("c", s, k), ("s", t))
        return [[self.names[n[2]] for n in cyc if n[0] == "c"] for cyc in nx.simple_cycles(g)]


def build_hlm(spec: Spec) -> HLM:
    """Construct the HLM of Section 4.1 from a validated spec."""
    validate(spec)
    subs = spec.subsystems
    target = spec.task.target
    mentioned: set = set(target) | {spec.task.initial_state}
    for c in subs:
        mentioned |= c.entry | c.exit

    # Group every mentioned non-target state by the set of entry sets holding it.
    holders = entry_index(subs)
    names = tuple(c.name for c in subs)
    groups: dict[tuple[int, ...], set] = {}
    for s in mentioned:
        if s not in target and s in holders:
            groups.setdefault(holders[s], set()).add(s)

    # Deterministic order: the initial class first, then by subsystem position.
    init_key = holders[spec.task.initial_state]
    keys = sorted(groups, key=lambda key: (key != init_key, key))
    states = [HLMState(i, tuple(names[k] for k in key), frozenset(groups[key])) for i, key in enumerate(keys)]
    key_index = {key: i for i, key in enumerate(keys)}
    goal = len(states)
    states.append(HLMState(goal, (), frozenset(target), kind=GOAL))
    fail = len(states)
    fail_states = frozenset(s for s in mentioned if s not in target and s not in holders)
    states.append(HLMState(fail, (), fail_states, kind=FAIL))

    succ = np.empty(len(subs), dtype=np.int64)
    for k, c in enumerate(subs):
        rep = next(iter(c.exit))  # composability makes the class independent of the representative
        succ[k] = goal if rep in target else key_index.get(holders.get(rep, ()), fail)

    actions = list(keys) + [(), ()]
    sources: list[list[int]] = [[] for _ in subs]
    for s, acts in enumerate(actions):
        for k in acts:
            sources[k].append(s)
    return HLM(
        spec=spec,
        states=tuple(states),
        initial=key_index[init_key] if spec.task.initial_state not in target else goal,
        goal=goal,
        fail=fail,
        names=tuple(c.name for c in subs),
        succ=succ,
        actions=tuple(actions),
        sources=tuple(tuple(s) for s in sources),
    )
