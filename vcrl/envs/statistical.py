"""Statistical system files: any Gymnasium environment, with regions on its states and no model.

A system file without `model` describes a system that vcrl can only sample.
Subsystems run in the real environment (`vcrl.envs.subsystem_env`) and are
verified from rollouts; the task's states are the *region names*, so the
HLM (Section 4.1) is built on them and composability is declared by name
(F_i is inside I_j when I_j lists F_i's region).  What names cannot say is
checked geometrically for data regions: an exit region must not meet an
entry region or the target that it is not named as (`overlaps`).  The
`failure` region may meet anything: failure wins, so its states fail even
inside an exit region or the target (`vcrl.envs.subsystem_env`).

    name: dynamic-obstacles
    env: {id: MiniGrid-Dynamic-Obstacles-5x5-v0, seed: 0}
    delta: 0.25
    horizon: 24
    initial: start                   # the env's own reset lands in it (checked)
    target: goal
    state: agent                     # MiniGrid (x, y, direction); `observation`, or 'pkg.mod:fn(env, obs)'
    set_state: agent                 # how a sampled entry state is written: `agent`, `unwrapped.ATTR`
                                     # (e.g. unwrapped.state), or 'pkg.mod:fn(env, state, rng) -> observation'
    observation:                     # the policy's observation: Gymnasium wrappers, innermost first
      - minigrid.wrappers:FullyObsWrapper
      - minigrid.wrappers:ImgObsWrapper
      - {wrapper: gymnasium.wrappers:FlattenObservation}
    regions:
      start: {cells: [[1, 1]], reset: env}
      east:  {cells: [[3, 1]]}                        # entry: a sampled cell, written by set_state
      goal:  {cells: [[3, 3]]}
      slow:  {box: {low: [-1.2, -0.07], high: [-0.9, 0.0]}}       # low <= state[dims] <= high
      near:  {disc: {center: [3.0, 4.0], radius: 0.5, dims: [0, 1]}}
      odd:   {predicate: "pkg.mod:fn", reset: "pkg.mod:put_in_odd"}   # fn(state) -> bool; fn(env, rng) -> obs
      left:  {cells: [[1, 4]], reset: {options: {reset_cell: [1, 4]}}}  # env.reset(options=...)
    subsystems:
      - {name: a, entry: start, exit: east}
      - {name: b, entry: east, exit: goal}

Every entry region is reset into once when the file loads, and a step is
taken from it, so a region the environment cannot be put in, or a predicate
that raises, is reported before any training, with the subsystem named.
Entry regions that are not finite sets are *sampled*: a per-subsystem bound
from rollouts covers the sampled entry distribution, not the infimum over
the region that Theorem 1 needs, so a statistical `satisfied` rests on the
end-to-end certificate (`vcrl.icrl.loop`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np

from vcrl.envs import regions as rg
from vcrl.envs.subsystem_env import (
    EntryReset,
    RegionSubsystem,
    RegionTask,
    SubsystemEnv,
    agent_state,
    is_minigrid,
    observation_state,
    set_agent,
    set_attribute,
    wrap_observation,
)
from vcrl.spec import Spec, SpecError, Subsystem, Task, restrict_entries

_REGION_KEYS = {"cells", "box", "disc", "predicate", "reset"}
_KINDS = ("cells", "box", "disc", "predicate")
_SUBSYSTEM = {"name", "entry", "exit", "horizon"}


def _err(source: str, msg: str):
    from vcrl.envs.system import SystemFileError

    return SystemFileError(f"{source}: {msg}")


def _region(name: str, raw: Any, source: str) -> tuple[rg.Region, EntryReset | None]:
    from vcrl.envs.system import _keys, import_path

    if isinstance(raw, Mapping) and "states" in raw:
        raise _err(
            source,
            f"region '{name}': `states` lists model states, but the file has no `model` (a statistical system, "
            "whose regions are cells, box, disc or predicate); add model: toy-text or minigrid for exact verification",
        )
    raw = _keys(raw, _REGION_KEYS, f"region '{name}'", source)
    kinds = [k for k in _KINDS if k in raw]
    if len(kinds) != 1:
        raise _err(source, f"region '{name}' needs exactly one of {', '.join(_KINDS)}")
    kind, value, what = kinds[0], raw[kinds[0]], f"region '{name}'"
    try:
        if kind == "cells":
            region: rg.Region = rg.cells(value, what)
        elif kind in ("box", "disc"):
            keys = {"low", "high", "dims"} if kind == "box" else {"center", "radius", "dims"}
            v = _keys(value, keys, f"{what} {kind}", source)
            missing = sorted(keys - {"dims"} - set(v))
            if missing:
                raise rg.RegionError(f"{what}: {kind} needs {', '.join(missing)}")
            region = (
                rg.box(v["low"], v["high"], v.get("dims"), what)
                if kind == "box"
                else rg.disc(v["center"], v["radius"], v.get("dims"), what)
            )
        else:
            region = rg.PredicateRegion(str(value), import_path(value, f"the predicate of {what}", source))
    except rg.RegionError as exc:
        raise _err(source, str(exc)) from None
    reset = raw.get("reset")
    if reset is None:
        return region, None
    if reset == "env":
        return region, EntryReset("env")
    if isinstance(reset, Mapping):
        opts = _keys(reset, {"options"}, f"{what} reset", source).get("options")
        if not isinstance(opts, Mapping):
            raise _err(source, f"{what}: reset options must be a mapping")
        return region, EntryReset("options", options=dict(opts))
    return region, EntryReset("function", fn=import_path(reset, f"the reset function of {what}", source))


def _accessors(data: Mapping, env: Any, source: str):
    from vcrl.envs.system import import_path

    minigrid = is_minigrid(env)
    state = data.get("state", "agent" if minigrid else "observation")
    setter = data.get("set_state", "agent" if minigrid else "unwrapped.state")
    if state == "agent" or setter == "agent":
        if not minigrid:
            raise _err(source, "state/set_state `agent` is for MiniGrid environments")
    read = {"agent": agent_state, "observation": observation_state}.get(state) or import_path(
        state, "the state function", source
    )
    write: Any
    if setter == "agent":
        write = set_agent
    elif isinstance(setter, str) and setter.startswith("unwrapped.") and setter[10:].isidentifier():
        write = set_attribute(setter[10:])
    else:
        write = import_path(setter, "the set_state function", source)
    return read, write


def _wrappers(raw: Any, source: str) -> tuple:
    from vcrl.envs.system import _keys, import_path

    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise _err(source, "observation must be a list of Gymnasium wrappers (import paths)")
    out = []
    for k, w in enumerate(raw):
        if isinstance(w, Mapping):
            w = _keys(w, {"wrapper", "kwargs"}, f"observation wrapper {k}", source)
            kwargs = w.get("kwargs") or {}
            if not isinstance(kwargs, Mapping):
                raise _err(source, f"observation wrapper {k}: kwargs must be a mapping")
            out.append((import_path(w.get("wrapper"), f"observation wrapper {k}", source), dict(kwargs)))
        else:
            out.append((import_path(w, f"observation wrapper {k}", source), {}))
    return tuple(out)


def _names(value: Any, what: str, regions: Mapping, source: str) -> tuple[str, ...]:
    names = value if isinstance(value, list) else [value]
    for n in names:
        if not isinstance(n, str) or n not in regions:
            raise _err(source, f"{what} {n!r} is not a region")
    if not names:
        raise _err(source, f"{what} names no region")
    return tuple(dict.fromkeys(names))


def check_geometry(task: RegionTask, source: str) -> None:
    """An exit region may meet an entry region (or the target) only by being it; checked where regions are data."""
    entries = {n for c in task.subsystems.values() for n in c.entry}
    for c in task.subsystems.values():
        for x in c.exit:
            for y in sorted(entries | {task.target}):
                if y == x or y in c.exit:
                    continue
                if rg.overlaps(task.regions[x], task.regions[y]):
                    what = "the target" if y == task.target else f"entry region '{y}'"
                    raise _err(
                        source,
                        f"subsystems are not composable: exit region '{x}' of '{c.name}' overlaps {what} "
                        "without being it",
                    )


def probe(task: RegionTask, make: Any, seed: int, source: str) -> None:
    """Reset into every entry region (and the initial one) and take one step: one line naming the subsystem
    when the environment cannot be put there, or a predicate or the state function raises."""
    env = SubsystemEnv(make(), task)
    env.action_space.seed(seed)
    try:
        for c in task.subsystems.values():
            env.subsystem = c.name
            for r in c.entry:
                try:
                    env.reset(seed=seed, options={"vcrl_region": r})
                except rg.RegionError as exc:
                    raise _err(source, str(exc)) from None
                try:
                    env.step(env.action_space.sample())
                except rg.RegionError as exc:
                    raise _err(source, str(exc)) from None
                except Exception as exc:
                    raise _err(
                        source,
                        f"subsystem '{c.name}': a step from entry region '{r}' raised {type(exc).__name__}: {exc}",
                    ) from None
        try:
            _, info = env.reset(seed=seed, options={"vcrl_initial": True})
        except rg.RegionError as exc:
            raise _err(source, str(exc)) from None
        if info.get("vcrl_outcome") == "failure":  # failure wins, even at a target state: nothing can succeed
            raise _err(
                source, f"the initial state lies in the failure region {task.failure!r}: the task can never succeed"
            )
    finally:
        env.close()


def statistical_system(data: Mapping, source: str, name: str, env_spec: Mapping, delta: float | None):
    """The `System` of a statistical system file (see the module docstring)."""
    from vcrl.envs.system import System, _keys, make_env

    if data.get("failure") is not None and data["failure"] not in (data.get("regions") or {}):
        raise _err(source, f"failure names region {data['failure']!r}, which is not defined under regions")
    for key in ("slip",):
        if key in data:
            raise _err(source, f"`{key}` is for model systems (model: minigrid)")
    raw_regions = data.get("regions")
    if not isinstance(raw_regions, Mapping) or not raw_regions:
        raise _err(source, "regions must be a mapping of names to regions")
    parsed = {str(n): _region(str(n), r, source) for n, r in raw_regions.items()}
    regions = {n: r for n, (r, _) in parsed.items()}
    resets = {n: how for n, (_, how) in parsed.items() if how is not None}
    for key in ("initial", "target"):
        if not isinstance(data.get(key), str) or data[key] not in regions:
            raise _err(source, f"{key} must name a region, got {data.get(key)!r}")
    initial, target = data["initial"], data["target"]
    resets.setdefault(initial, EntryReset("env"))  # the task starts where the environment's reset puts it
    horizon = data.get("horizon", 100)
    raw_subs = data.get("subsystems")
    if not isinstance(raw_subs, list) or not raw_subs:
        raise _err(source, "subsystems must be a non-empty list")
    subs: dict[str, RegionSubsystem] = {}
    for k, c in enumerate(raw_subs):
        c = _keys(c, _SUBSYSTEM, f"keys of subsystem {k}", source)
        cname = str(c.get("name", f"c{k}"))
        entry = _names(c.get("entry"), f"subsystem '{cname}': entry", regions, source)
        exit_ = _names(c.get("exit"), f"subsystem '{cname}': exit", regions, source)
        h = c.get("horizon", horizon)
        if isinstance(h, bool) or not isinstance(h, int) or h <= 0:
            raise _err(source, f"subsystem '{cname}' needs a positive integer horizon, got {h!r}")
        if cname in subs:
            raise _err(source, f"subsystem name '{cname}' is used twice")
        subs[cname] = RegionSubsystem(cname, entry, exit_, h)
    env = make_env(env_spec, source)
    seed = env_spec.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise _err(source, f"env seed must be a non-negative integer, got {seed!r}")
    read, write = _accessors(data, env, source)
    env.close()
    task = RegionTask(regions, resets, subs, initial, target, data.get("failure"), read, write)
    task_delta = data.get("delta", 0.05) if delta is None else delta
    if isinstance(task_delta, bool) or not isinstance(task_delta, int | float):
        raise _err(source, f"delta must be a number in [0, 1], got {task_delta!r}")
    spec = Spec(
        Task(initial, frozenset({target}), float(task_delta)),
        tuple(Subsystem(c.name, frozenset(c.entry), frozenset(c.exit), c.horizon) for c in subs.values()),
        {"name": name, "system": source},
    )
    try:
        # entry regions: only those a subsystem can be entered in (docs/theorem1.md); the failure region wins
        spec = restrict_entries(spec, failure=[data["failure"]] if data.get("failure") else ())
    except SpecError as exc:
        raise _err(source, str(exc)) from None
    kept = {c.name: c for c in spec.subsystems}  # the region task follows the restricted spec
    subs = {
        n: replace(
            c, entry=tuple(r for r in c.entry if r in kept[n].entry), exit=tuple(r for r in c.exit if r in kept[n].exit)
        )
        for n, c in subs.items()
    }
    task = replace(task, subsystems=subs)
    check_geometry(task, source)
    wrappers = _wrappers(data.get("observation"), source)
    probe(task, lambda: make_env(env_spec, source), seed, source)
    system = System(name, source, env_spec, None, None, spec, regions, None, task, wrappers)
    _check_observation(system, source)
    return system


def policy_env(system, subsystem: str | None = None):
    """The environment a subsystem's policy trains and runs in: the system's observation wrappers around
    `SubsystemEnv` around a fresh copy of the environment; returns (env, the SubsystemEnv inside)."""
    from vcrl.envs.system import make_env

    assert system.task is not None
    inner = SubsystemEnv(make_env(system.env, system.source), system.task, subsystem)
    return wrap_observation(inner, system.observation), inner


def _check_observation(system, source: str) -> None:
    """The wrapped observation must lie in the wrapped observation space (one line naming the wrapper chain)."""
    try:
        env, _ = policy_env(system)
        obs, _ = env.reset(seed=0)
    except rg.RegionError as exc:
        raise _err(source, str(exc)) from None
    except Exception as exc:
        raise _err(source, f"the observation wrappers failed: {type(exc).__name__}: {exc}") from None
    try:
        ok = env.observation_space.contains(np.asarray(obs) if not isinstance(obs, dict) else obs)
    except Exception:
        ok = False
    env.close()
    if not ok:
        raise _err(source, f"the policy's observation does not lie in its observation space {env.observation_space}")
