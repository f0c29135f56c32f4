"""Task specifications: subsystems, tasks and their validation (paper, Section 3).

A `Spec` bundles a `Task` (initial state, target set F_targ, allowed failure
probability delta) with a tuple of partially instantiated `Subsystem`s.  States
are any hashable values; lists read from JSON or YAML become tuples.

Every validation failure raises a subclass of `SpecError` whose message names
the offending subsystems, so the CLI can print it as one line.
"""

from __future__ import annotations

import json
import math
from collections.abc import Hashable, Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import yaml

from vcrl import yamlio
from vcrl.fields import check_keys

State = Hashable


class SpecError(ValueError):
    """Base class of every problem with a task specification."""


class SpecFormatError(SpecError):
    """The file cannot be read, or its fields have the wrong form."""


class SubsystemError(SpecError):
    """A single subsystem is malformed: empty set, bad horizon or estimate, duplicate name."""


class CompositionError(SpecError):
    """Two subsystems violate composability: F_i must be a subset of, or disjoint from, I_j."""


class TargetError(SpecError):
    """F_targ is not an exit set, or an exit set overlaps F_targ without equalling it."""


class InitialStateError(SpecError):
    """The initial state lies in no subsystem's entry set."""


class DeltaError(SpecError):
    """delta is not a probability."""


def as_state(value: Any) -> State:
    """Turn a JSON/YAML value into a hashable state: lists become tuples, recursively."""
    if isinstance(value, list | tuple):
        return tuple(as_state(v) for v in value)
    if isinstance(value, dict):
        raise SpecFormatError(f"a state must be a scalar or a list, not a mapping: {value!r}")
    try:
        hash(value)
    except TypeError as exc:  # pragma: no cover - yaml only yields hashable scalars
        raise SpecFormatError(f"state {value!r} is not hashable") from exc
    return value


def _state_set(values: Any, what: str) -> frozenset:
    if not isinstance(values, list | tuple | set | frozenset):
        raise SpecFormatError(f"{what} must be a list of states, got {type(values).__name__}")
    return frozenset(as_state(v) for v in values)


def _json_state(state: State) -> Any:
    return list(map(_json_state, state)) if isinstance(state, tuple) else state


def _sorted_states(states: Iterable[State]) -> list:
    return sorted(states, key=lambda s: json.dumps(_json_state(s)))


@dataclass(frozen=True)
class Subsystem:
    """A partially instantiated RL subsystem c = (I_c, F_c, T_c) (Section 3.2).

    `estimate` is the point estimate p-hat_c of its success probability and is
    used as a hard lower bound on p_c (LBConst, eq. 16); `converged` adds the
    hard upper bound p_c <= estimate (UBConst, eq. 17).  `upper_bound`, when
    set, is an additional hard cap on p_c (for example the best success any
    policy can reach, computed exactly in tabular environments).
    """

    name: str
    entry: frozenset
    exit: frozenset
    horizon: int
    estimate: float = 0.0
    converged: bool = False
    upper_bound: float | None = None

    @property
    def lower(self) -> float:
        """Hard lower bound on p_c (eq. 16)."""
        return float(self.estimate)

    @property
    def upper(self) -> float:
        """Hard upper bound on p_c: the estimate when converged (eq. 17), else 1, capped by upper_bound."""
        cap = float(self.estimate) if self.converged else 1.0
        if self.upper_bound is not None:
            cap = min(cap, float(self.upper_bound))
        return cap


@dataclass(frozen=True)
class Task:
    """Reach `target` from `initial_state` with probability at least 1 - delta."""

    initial_state: State
    target: frozenset
    delta: float = 0.05


@dataclass(frozen=True)
class Spec:
    """A task together with the subsystems that serve it."""

    task: Task
    subsystems: tuple[Subsystem, ...]
    metadata: Mapping[str, Any] = field(default_factory=dict, compare=False)

    def subsystem(self, name: str) -> Subsystem:
        for c in self.subsystems:
            if c.name == name:
                return c
        raise KeyError(name)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.subsystems)

    def with_delta(self, delta: float) -> Spec:
        return replace(self, task=replace(self.task, delta=float(delta)))

    def with_estimates(
        self,
        estimates: Mapping[str, float] | None = None,
        converged: Mapping[str, bool] | None = None,
        upper_bounds: Mapping[str, float | None] | None = None,
    ) -> Spec:
        """A copy with some subsystems' estimates, converged flags or caps replaced."""
        estimates, converged, upper_bounds = estimates or {}, converged or {}, upper_bounds or {}
        unknown = (set(estimates) | set(converged) | set(upper_bounds)) - set(self.names)
        if unknown:
            raise SubsystemError(f"unknown subsystems: {', '.join(sorted(unknown))}")
        subs = tuple(
            replace(
                c,
                estimate=float(estimates.get(c.name, c.estimate)),
                converged=bool(converged.get(c.name, c.converged)),
                upper_bound=upper_bounds.get(c.name, c.upper_bound),
            )
            for c in self.subsystems
        )
        return replace(self, subsystems=subs)

    def to_dict(self) -> dict:
        """The spec as plain JSON/YAML data, the inverse of `spec_from_dict`."""

        def sub(c: Subsystem) -> dict:
            d = {
                "name": c.name,
                "entry": [_json_state(s) for s in _sorted_states(c.entry)],
                "exit": [_json_state(s) for s in _sorted_states(c.exit)],
                "horizon": c.horizon,
                "estimate": c.estimate,
                "converged": c.converged,
            }
            if c.upper_bound is not None:
                d["upper_bound"] = c.upper_bound
            return d

        return {
            "delta": self.task.delta,
            "initial_state": _json_state(self.task.initial_state),
            "target": [_json_state(s) for s in _sorted_states(self.task.target)],
            "subsystems": [sub(c) for c in self.subsystems],
        }


def _check_probability(x: float, what: str, exc: type[SpecError]) -> None:
    if not (isinstance(x, int | float) and not isinstance(x, bool)) or math.isnan(x) or not 0.0 <= x <= 1.0:
        raise exc(f"{what} must be a number in [0, 1], got {x!r}")


def entry_index(subsystems) -> dict[State, tuple[int, ...]]:
    """State -> positions of the subsystems whose entry set holds it, in order."""
    out: dict[State, list[int]] = {}
    for k, c in enumerate(subsystems):
        for s in c.entry:
            out.setdefault(s, []).append(k)
    return {s: tuple(v) for s, v in out.items()}


def validate(spec: Spec) -> Spec:
    """Check every assumption of Sections 3.2-3.3 and return the spec unchanged.

    Raises the specific `SpecError` subclass for the first failure found.
    """
    subs = spec.subsystems
    if not subs:
        raise SubsystemError("the spec has no subsystems")
    seen: set[str] = set()
    for c in subs:
        if not isinstance(c.name, str) or not c.name:
            raise SubsystemError(f"subsystem names must be non-empty strings, got {c.name!r}")
        if c.name in seen:
            raise SubsystemError(f"subsystem name '{c.name}' is used twice")
        seen.add(c.name)
        if not c.entry:
            raise SubsystemError(f"subsystem '{c.name}' has an empty entry set")
        if not c.exit:
            raise SubsystemError(f"subsystem '{c.name}' has an empty exit set")
        if isinstance(c.horizon, bool) or not isinstance(c.horizon, int) or c.horizon <= 0:
            raise SubsystemError(f"subsystem '{c.name}' needs a positive integer horizon, got {c.horizon!r}")
        _check_probability(c.estimate, f"the estimate of subsystem '{c.name}'", SubsystemError)
        if c.upper_bound is not None:
            _check_probability(c.upper_bound, f"the upper bound of subsystem '{c.name}'", SubsystemError)
            if c.upper_bound < c.estimate:
                raise SubsystemError(
                    f"subsystem '{c.name}' has estimate {c.estimate} above its upper bound {c.upper_bound}"
                )
    _check_probability(spec.task.delta, "delta", DeltaError)

    # Composability (Section 3.2): F_i is a subset of I_j, or disjoint from it.
    # Count, for each exit set, how many of its states each entry set holds.
    holders = entry_index(subs)
    for ci in subs:
        hits: dict[int, int] = {}
        for s in ci.exit:
            for j in holders.get(s, ()):
                hits[j] = hits.get(j, 0) + 1
        for j in sorted(hits):
            if hits[j] != len(ci.exit):
                cj = subs[j]
                raise CompositionError(
                    f"subsystems '{ci.name}' and '{cj.name}' are not composable: "
                    f"the exit set of '{ci.name}' meets the entry set of '{cj.name}' without lying inside it"
                )

    # Target (Section 3.3): F_targ = F_c for some c; every F_c equals F_targ or misses it.
    target = spec.task.target
    if not target:
        raise TargetError("the target set is empty")
    if not any(c.exit == target for c in subs):
        raise TargetError("the target set is not the exit set of any subsystem")
    for c in subs:
        if c.exit != target and c.exit & target:
            raise TargetError(f"the exit set of subsystem '{c.name}' overlaps the target set without equalling it")

    if not any(spec.task.initial_state in c.entry for c in subs):
        raise InitialStateError(f"the initial state {spec.task.initial_state!r} lies in no subsystem's entry set")
    return spec


def decision_states(spec: Spec, failure: Iterable[State] = ()) -> frozenset:
    """D: every state at which the composed system can start a subsystem (docs/theorem1.md).

    vcrl runs a subsystem until it first reaches its own exit set, fails (a
    failure state, which wins over every exit), or uses up T_c (Section
    3.3), and the task is done at a target state.  So a subsystem is only
    ever started at the initial state, or where a subsystem that itself can
    be started completed: D is the least set holding s_0 and, for every c
    with I_c ∩ D non-empty, F_c minus target and `failure` states.
    """
    failure, target = frozenset(failure), spec.task.target
    out, runs = {spec.task.initial_state}, set()
    grew = True
    while grew:
        grew = False
        for c in spec.subsystems:
            if c.name not in runs and c.entry & out:
                runs.add(c.name)
                out |= c.exit - target - failure
                grew = True
    return frozenset(out)


def entered_sets(spec: Spec, failure: Iterable[State] = ()) -> dict[str, frozenset]:
    """I_c ∩ D per subsystem: where c can be entered (the initial state if c may start there, and where a
    subsystem that can precede it completes).  Empty for a subsystem that can never run."""
    d = decision_states(spec, failure)
    return {c.name: c.entry & d for c in spec.subsystems}


def restrict_entries(spec: Spec, failure: Iterable[State] = ()) -> Spec:
    """The validated spec with every entry set cut down to `entered_sets`, the states it can be entered in.

    Theorem 1 holds with p_c lower-bounding sigma_c on I_c ∩ D alone (docs/theorem1.md, Corollary 1), so this
    is the entry set that certification, sigma* and training need: a cell written as an entry keeps the
    facings in which a predecessor exits there.  `failure` states (lava, holes) are never exits or targets
    (failure wins), so they leave every exit set and the target too, where other states remain.  A subsystem
    that can never run keeps its entry set (its HLM class is unreachable), and its exit set is cut to D where
    it meets D, so that every exit set stays inside or outside every entry set: the result is composable, its
    HLM is the original on every class holding a state of D, and restricting twice changes nothing.  Returns
    `spec` itself when nothing changes, and when s_0 is a target state (nothing ever runs).
    """
    validate(spec)
    if spec.task.initial_state in spec.task.target:  # the task is done before anything runs: nothing to cut
        return spec
    failure = frozenset(failure)

    def cut(states: frozenset, away: frozenset) -> frozenset:
        return states - away if states - away else states

    target = cut(spec.task.target, failure)
    subs = [replace(c, exit=target if c.exit == spec.task.target else cut(c.exit, failure)) for c in spec.subsystems]
    cleaned = replace(spec, task=replace(spec.task, target=target), subsystems=tuple(subs))
    d = decision_states(cleaned)
    out = []
    for c in cleaned.subsystems:
        if c.entry & d:
            out.append(replace(c, entry=c.entry & d))
        elif c.exit != target and c.exit & d:  # can never run: keep its entry, its exit only where it meets D
            out.append(replace(c, exit=c.exit & d))
        else:
            out.append(c)
    restricted = replace(cleaned, subsystems=tuple(out))
    if restricted.task == spec.task and restricted.subsystems == spec.subsystems:
        return spec
    return validate(restricted)


def spec_from_dict(data: Any, delta: float | None = None) -> Spec:
    """Build and validate a spec from parsed YAML/JSON data; `delta` overrides the file's."""
    if not isinstance(data, Mapping):
        raise SpecFormatError("the spec must be a mapping with initial_state, target and subsystems")
    for key in ("initial_state", "target", "subsystems"):
        if key not in data:
            raise SpecFormatError(f"the spec has no '{key}' field")
    if not isinstance(data["subsystems"], list):
        raise SpecFormatError("'subsystems' must be a list")
    subs = []
    known = {"name", "entry", "exit", "horizon", "estimate", "converged", "upper_bound"}
    for k, raw in enumerate(data["subsystems"]):
        if not isinstance(raw, Mapping):
            raise SpecFormatError(f"subsystem #{k} must be a mapping")
        name = raw.get("name", f"#{k}")
        try:
            check_keys(raw, known, "fields")
        except ValueError as exc:
            raise SpecFormatError(f"subsystem '{name}' has {exc}") from None
        for key in ("name", "entry", "exit", "horizon"):
            if key not in raw:
                raise SpecFormatError(f"subsystem '{name}' has no '{key}' field")
        if isinstance(raw["name"], bool) or not isinstance(raw["name"], str | int):
            raise SpecFormatError(f"subsystem #{k}: 'name' must be a string, got {raw['name']!r}")
        converged = raw.get("converged", False)
        if not isinstance(converged, bool):
            raise SpecFormatError(f"subsystem '{name}': 'converged' must be true or false")
        subs.append(
            Subsystem(
                name=str(name),
                entry=_state_set(raw["entry"], f"the entry set of subsystem '{name}'"),
                exit=_state_set(raw["exit"], f"the exit set of subsystem '{name}'"),
                horizon=raw["horizon"],
                estimate=raw.get("estimate", 0.0),
                converged=converged,
                upper_bound=raw.get("upper_bound"),
            )
        )
    d = data.get("delta", 0.05) if delta is None else delta
    task = Task(
        initial_state=as_state(data["initial_state"]),
        target=_state_set(data["target"], "the target"),
        delta=d,
    )
    meta = {k: v for k, v in data.items() if k not in {"delta", "initial_state", "target", "subsystems"}}
    return validate(Spec(task=task, subsystems=tuple(subs), metadata=meta))


BUILTIN_SPECS = {"labyrinth": "labyrinth-hlm.yaml"}


def resolve_spec_path(name_or_path: str | Path) -> Path:
    """A built-in spec name (e.g. 'labyrinth') or a path to a YAML/JSON file."""
    p = Path(name_or_path)
    if str(name_or_path) in BUILTIN_SPECS and not p.exists():
        return Path(__file__).parent / "data" / BUILTIN_SPECS[str(name_or_path)]
    return p


def load_spec(name_or_path: str | Path, delta: float | None = None) -> Spec:
    """Read a spec from a YAML or JSON file (JSON is YAML) or a built-in name."""
    path = resolve_spec_path(name_or_path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise SpecFormatError(f"spec file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecFormatError(f"cannot read spec file {path}: {exc}") from None
    # JSON is YAML in principle, but PyYAML (YAML 1.1) reads JSON numbers such
    # as 1e-05 as strings and rejects tab indentation, so parse JSON as JSON.
    try:
        data = json.loads(text)
    except ValueError:
        pass
    else:
        return spec_from_dict(data, delta=delta)
    try:
        data = yamlio.load(text)
    except yaml.YAMLError as exc:
        raise SpecFormatError(f"{path} is not valid YAML/JSON at {yamlio.describe(exc)}") from None
    return spec_from_dict(data, delta=delta)
