"""The run directory: crash-safe, versioned records of an ICRL run, and resuming from them.

    config.yaml        the fully resolved configuration (seed, versions, layout), what it depends on
                       (`dependencies`: the sha256 of the layout text and of every module a system file
                       imports) and its `seal` (a digest of every setting, by key)
    state.json         the checkpoint: loop state after the last complete iteration
    iterations.jsonl   one JSON line per iteration
    train.csv          the learner's diagnostics, one row per update (PPO: losses, approx_kl, ...)
    policies/          policy checkpoints, <subsystem>-<steps>.npz (sb3 trainers: .json, the sidecar of a .zip)
    summary.json       the outcome
    plots/, report.html
    run.lock           while a command writes the directory: the pid of the process that holds its lock

config.yaml, state.json, every line of iterations.jsonl and summary.json
carry `schema_version` (RUN_SCHEMA_VERSION; their JSON Schemas are in
docs/schemas/).  A record of another version, or one written before records
were versioned, is refused with one line (RunDirError), never misread; so is
a truncated or corrupted one: every reader checks its record's fields (the
schemas' shapes, in plain Python) and its agreement with the others (steps
that add up, the layout's subsystems, the summary against the iterations),
and a policy file is checked against its sha256 in state.json.  config.yaml is
checked against its seal, so a setting edited by hand is refused naming its key
(`--resume` would otherwise go on with the new value), and `check_dependencies`
refuses a run whose system file's modules have changed since it was built.

One process at a time writes a run directory: `vcrl run`, `--resume`, `vcrl
report` and `vcrl verify` hold an exclusive lock (`RunLock`, fcntl.flock on
run.lock), and a second process is refused with one line naming the pid that
holds it.

Every write goes to a temporary file that is then renamed, so a crash at any
moment (SIGKILL included) leaves the previous complete iteration intact.
Policy files are named by step count and written before the checkpoint that
refers to them, so a checkpoint never points at a half-written policy;
train.csv rows of an iteration whose checkpoint was never committed are
dropped on resume.
"""

from __future__ import annotations

import csv
import hashlib
import importlib.util
import io
import json
import math
import os
from collections.abc import Callable, Collection, Mapping
from pathlib import Path
from typing import Any

import yaml

from vcrl import __version__, jsonio, yamlio
from vcrl.atomic import write_atomic
from vcrl.icrl.loop import STATUSES
from vcrl.icrl.schedule import SCHEDULES
from vcrl.trainer_names import BUILTIN_TRAINERS

#: The version of the run records' layout; bumped on any change a reader must know about.
RUN_SCHEMA_VERSION = 2


class RunDirError(ValueError):
    """The directory is not a run, cannot hold a new one, or holds records this vcrl cannot read."""


def stamp(record: dict) -> dict:
    """`record` with the run schema version as its first key."""
    return {"schema_version": RUN_SCHEMA_VERSION, **{k: v for k, v in record.items() if k != "schema_version"}}


def check_version(record: Any, where: Path | str) -> dict:
    """Return `record` without its schema_version, or raise RunDirError if it is not of this version."""
    if not isinstance(record, dict):
        raise RunDirError(f"{where} is not a vcrl run record")
    version = record.get("schema_version", 1)  # records before versioning had no field: version 1
    if version != RUN_SCHEMA_VERSION:
        raise RunDirError(
            f"{where} has run schema version {version}"
            + (" (written before run records were versioned)" if "schema_version" not in record else "")
            + f"; this vcrl {__version__} reads version {RUN_SCHEMA_VERSION}: rerun it, or use the vcrl that wrote it"
        )
    return {k: v for k, v in record.items() if k != "schema_version"}


# ---------------------------------------------------------------- the records' shapes
#
# What docs/schemas/*.schema.json document, checked in plain Python when a record is read (jsonschema is a test
# dependency only), and a little stricter where a reader depends on it: numbers are finite, probabilities lie in
# [0, 1], confidences in (0, 1), a file name is a plain name.  The tests validate real records against the JSON
# Schemas, and the fuzz test (tests/test_robustness.py) checks that whatever they refuse is refused here too.


class _Invalid(Exception):
    """A field of a record is missing, unknown, or not of its documented type (reported as RunDirError)."""


Check = Callable[[Any, str], None]


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _at(where: str, key: Any) -> str:
    return f"{where}.{key}" if where else str(key)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _int(low: int = 0) -> Check:
    def check(v: Any, where: str) -> None:
        if not _is_int(v) or v < low:
            raise _Invalid(f"{where} must be an integer >= {low}, got {_show(v)}")

    return check


def _number(low: float = -math.inf, high: float = math.inf, open_ends: bool = False) -> Check:
    """A finite number in [low, high] ((low, high) with `open_ends`)."""

    def check(v: Any, where: str) -> None:
        inside = _is_number(v) and ((low < v < high) if open_ends else (low <= v <= high))
        if not inside:
            span = "" if (low, high) == (-math.inf, math.inf) else f" in {'(' if open_ends else '['}{low:g}, {high:g}"
            span += (")" if open_ends else "]") if span else ""
            raise _Invalid(f"{where} must be a finite number{span}, got {_show(v)}")

    return check


def _string(v: Any, where: str) -> None:
    if not isinstance(v, str):
        raise _Invalid(f"{where} must be a string, got {_show(v)}")


def _text(v: Any, where: str) -> None:
    if not isinstance(v, str) or not v:
        raise _Invalid(f"{where} must be a non-empty string, got {_show(v)}")


def _boolean(v: Any, where: str) -> None:
    if not isinstance(v, bool):
        raise _Invalid(f"{where} must be true or false, got {_show(v)}")


def _one_of(*values: Any) -> Check:
    def check(v: Any, where: str) -> None:
        if not any(v == x and type(v) is type(x) for x in values):
            raise _Invalid(f"{where} must be one of {', '.join(map(json.dumps, values))}, got {_show(v)}")

    return check


class _OrNull:
    """null, or what `inner` accepts."""

    def __init__(self, inner: Check):
        self.inner = inner

    def __call__(self, v: Any, where: str) -> None:
        if v is not None:
            self.inner(v, where)


class _List:
    """A list, each item checked by `inner`."""

    def __init__(self, inner: Check):
        self.inner = inner

    def __call__(self, v: Any, where: str) -> None:
        if not isinstance(v, list):
            raise _Invalid(f"{where} must be a list, got {_show(v)}")
        for i, x in enumerate(v):
            self.inner(x, f"{where}[{i}]")


class _Mapping:
    """An object with any (string) keys, each value checked by `inner` (None: any value)."""

    def __init__(self, inner: Check | None = None):
        self.inner = inner

    def __call__(self, v: Any, where: str) -> None:
        if not isinstance(v, dict) or not all(isinstance(k, str) for k in v):
            raise _Invalid(f"{where or 'the record'} must be a mapping with string keys, got {_show(v)}")
        if self.inner is not None:
            for k, x in v.items():
                self.inner(x, _at(where, k))


class _Fields:
    """An object with exactly these fields (`optional` ones may be absent); `then(v, where)` checks across fields.
    `required` and `optional` are kept so that a test can hold them against docs/schemas."""

    def __init__(self, required: dict[str, Check], optional: dict[str, Check] | None = None, then=None):
        self.required, self.optional, self.then = required, optional or {}, then
        self.known = {**self.required, **self.optional}

    def __call__(self, v: Any, where: str) -> None:
        if not isinstance(v, dict):
            raise _Invalid(f"{where or 'the record'} must be a mapping, got {_show(v)}")
        for k in v:
            if k not in self.known:
                raise _Invalid(f"{where or 'the record'} has an unknown field {_show(k)}")
        for k in self.required:
            if k not in v:
                raise _Invalid(f"{where or 'the record'} lacks the field '{k}'")
        for k, x in v.items():
            self.known[k](x, _at(where, k))
        if self.then is not None:
            self.then(v, where)


def _file_name(v: Any, where: str) -> None:
    if not isinstance(v, str) or not v or "/" in v or "\\" in v or v.startswith(".") or "\x00" in v:
        raise _Invalid(f"{where} must be a plain file name, got {_show(v)}")


def _sha256(v: Any, where: str) -> None:
    if not isinstance(v, str) or len(v) != 64 or any(c not in "0123456789abcdef" for c in v):
        raise _Invalid(f"{where} must be a sha256 digest (64 hexadecimal digits), got {_show(v)}")


def _counts_fit(successes: str, trials: str):
    def then(v: dict, where: str) -> None:
        k, n = v[successes], v[trials]
        if isinstance(k, list):
            if len(k) != len(n) or any(a > b for a, b in zip(k, n)):
                raise _Invalid(f"{_at(where, successes)} must be no more than {_at(where, trials)}, entry by entry")
        elif k > n:
            raise _Invalid(f"{_at(where, successes)} ({k}) exceeds {_at(where, trials)} ({n})")

    return then


_COUNT = _int(0)
_POSITIVE = _int(1)
_NUMBER = _number()
_UNIT = _number(0.0, 1.0)
_PROB = _number(0.0, 1.000000001)  # a probability computed in float64 may round just above 1
_PROB_OR_NULL = _OrNull(_PROB)
_CONFIDENCE = _number(0.0, 1.0, open_ends=True)
_ROUTE = _List(_text)
_SELF_CHECK = _Fields({"bounds": _COUNT, "violations": _COUNT})
_EMPIRICAL = _Fields({"mean": _PROB, "lower": _PROB, "upper": _PROB, "rollouts": _POSITIVE}, {"successes": _COUNT})
#: The loop's last look before `satisfied`: the guarantee against the empirical check's upper bound
_CONTRADICTION = _Fields(
    {
        "guaranteed": _PROB,
        "successes": _COUNT,
        "rollouts": _POSITIVE,
        "upper": _PROB,
        "confidence": _CONFIDENCE,
        "contradicted": _boolean,
        "fresh": _boolean,
    },
    then=_counts_fit("successes", "rollouts"),
)
_SUBSYSTEM: dict[str, Check] = {
    "steps": _COUNT,
    "capped": _boolean,
    "lower_bound": _PROB,
    "estimate": _UNIT,
    "exact": _PROB_OR_NULL,
    "exact_mean": _PROB_OR_NULL,
    "optimal": _PROB_OR_NULL,
    "policy_file": _OrNull(_file_name),
    "policy_sha256": _OrNull(_sha256),
}
_CERTIFICATE = _Fields(
    {
        "successes": _List(_COUNT),
        "trials": _List(_POSITIVE),
        "confidence": _CONFIDENCE,
        "requirement": _NUMBER,
        "bound": _UNIT,
        "rollouts_per_state": _POSITIVE,
        "steps": _COUNT,
    },
    {"exact": _OrNull(_NUMBER), "violated": _boolean, "inherited": _text, "alpha": _UNIT},
    then=_counts_fit("successes", "trials"),
)
_INHERITED = _Fields(
    {
        "key": _text,
        "steps": _COUNT,
        "trained_in": _text,
        "basis": _one_of("exact", "rollouts"),
        "bound": _UNIT,
        "alpha": _UNIT,
    },
    {"certificate": _OrNull(_CERTIFICATE)},
)
_ATTEMPT = _Fields(
    {
        "attempt": _POSITIVE,
        "alpha": _UNIT,
        "route": _ROUTE,
        "subsystems": _Mapping(_CERTIFICATE),
        "steps": _COUNT,
        "alpha_spent": _UNIT,
        "value": _PROB,
        "passed": _boolean,
        "margin": _NUMBER,
        "requirements": _Mapping(_NUMBER),
    },
    {
        "end_to_end": _Fields(
            {
                "successes": _COUNT,
                "rollouts": _POSITIVE,
                "confidence": _CONFIDENCE,
                "route": _ROUTE,
                "steps": _COUNT,
            },
            then=_counts_fit("successes", "rollouts"),
        ),
        "hlm_value_conditional": _NUMBER,
    },
)
_ITERATION = _Fields(
    {
        "iteration": _COUNT,
        "trained": _OrNull(_text),
        "steps_trained": _COUNT,
        "train_steps_per_s": _OrNull(_number(0.0)),
        "total_steps": _COUNT,
        "estimation_steps": _COUNT,
        "requirements": _Mapping(_PROB_OR_NULL),
        "objective": _OrNull(_NUMBER),
        "decomposition_proven": _boolean,
        "planned_route": _ROUTE,
        "subsystems": _Mapping(_Fields({**_SUBSYSTEM, "requirement": _PROB_OR_NULL})),
        "route": _ROUTE,
        "predicted_success": _PROB,
        "predicted_route": _ROUTE,
        "guaranteed_success": _PROB,
        "empirical_success": _OrNull(_EMPIRICAL),
        "exact_success": _PROB_OR_NULL,
        "wall_time_s": _number(0.0),
        "planned_success": _PROB,
        "certifications": _List(_ATTEMPT),
    },
    {
        "guaranteed_route": _ROUTE,
        "caps": _one_of("soft", "hard"),
        "batch": _Mapping(_COUNT),
        "contradiction_check": _CONTRADICTION,
    },
)
_STATE = _Fields(
    {
        "iteration": _COUNT,
        "total_steps": _COUNT,
        "estimation_steps": _COUNT,
        "subsystems": _Mapping(_Fields(_SUBSYSTEM, {"curve": _List(_PROB)})),
        "history": _List(_ITERATION),
        "status": _OrNull(_one_of(*STATUSES)),
        "reason": _OrNull(_string),
        "elapsed_s": _number(0.0),
        "attempts": _COUNT,
        "alpha_spent": _UNIT,
        "certification_steps": _COUNT,
        "certified": _PROB,
        "pending": _List(_text),
        "self_check": _SELF_CHECK,
    },
    {"inherited": _Mapping(_INHERITED)},
)
_SUMMARY = _Fields(
    {
        "status": _one_of(*STATUSES),
        "reason": _text,
        "seed": _COUNT,
        "iterations": _COUNT,
        "total_steps": _COUNT,
        "estimation_steps": _COUNT,
        "wall_time_s": _number(0.0),
        "delta": _UNIT,
        "path": _ROUTE,
        "predicted_success": _PROB,
        "guaranteed_success": _PROB,
        "confidence": _OrNull(_CONFIDENCE),
        "empirical_success": _OrNull(_EMPIRICAL),
        "exact_success": _PROB_OR_NULL,
        "subsystems": _Mapping(
            _Fields(
                {
                    "requirement": _PROB_OR_NULL,
                    "estimate": _UNIT,
                    "lower_bound": _PROB,
                    "exact": _PROB_OR_NULL,
                    "optimal": _PROB_OR_NULL,
                    "optimality_ratio": _OrNull(_number(0.0)),
                    "steps": _COUNT,
                    "capped": _boolean,
                }
            )
        ),
        "certification_steps": _COUNT,
        "planned_success": _PROB,
        "guarantee": _text,
        "certification": _OrNull(
            _Fields(
                {"attempts": _COUNT, "alpha": _CONFIDENCE, "alpha_spent": _UNIT, "steps": _COUNT, "margin": _NUMBER},
                {"alpha_inherited": _UNIT},
            )
        ),
        "self_check": _OrNull(_SELF_CHECK),
    },
    {
        "policy": _OrNull(_Fields({"trainer": _text, "kind": _one_of("sampling", "greedy")}, {"executed": _text})),
        "contradiction_check": _OrNull(_CONTRADICTION),
        "fidelity": _Mapping(),  # a model system's fidelity report (vcrl.envs.fidelity)
    },
)


def _trainer_name(v: Any, where: str) -> None:
    """ppo, optimal, model-based, or sb3:ALGORITHM (an SB3 class name)."""
    name = v[4:] if isinstance(v, str) and v.startswith("sb3:") else None
    if v not in BUILTIN_TRAINERS and not (name and name.isascii() and name.isidentifier()):
        raise _Invalid(f'{where} must be "ppo", "optimal", "model-based" or "sb3:ALGORITHM", got {_show(v)}')


def _short_digest(v: Any, where: str) -> None:
    if not isinstance(v, str) or len(v) != SEAL_DIGITS or any(c not in "0123456789abcdef" for c in v):
        raise _Invalid(f"{where} must be {SEAL_DIGITS} hexadecimal digits (a sha256 prefix), got {_show(v)}")


#: The hexadecimal digits of sha256 kept per setting in config.yaml's seal (64 bits: enough to tell an edit)
SEAL_DIGITS = 16

_DEPENDENCIES = _Fields(
    {
        "layout_sha256": _sha256,
        "modules": _List(_Fields({"module": _text, "file": _OrNull(_text), "sha256": _OrNull(_sha256)})),
    }
)

_CONFIG = _Fields(
    {
        "vcrl_version": _string,
        "python": _string,
        "versions": _Mapping(_OrNull(_string)),
        "created": _string,
        "preset": _OrNull(_string),
        "layout": _Fields(
            {"name": _string, "source": _string, "text": _text}, {"kind": _one_of("layout", "system", "ball")}
        ),
        "trainer": _trainer_name,
        "env": _Fields(
            {"observation": _one_of("index", "xyd", "pixels", "local", "state")},
            {"pixels": _Fields({}, {"tile_size": _POSITIVE, "view_size": _POSITIVE, "see_through_walls": _boolean})},
        ),
        "ppo": _Mapping(),  # every PPOConfig field: checked where the run is rebuilt (vcrl.experiment.build)
        "loop": _Fields(
            {
                "n_train": _POSITIVE,
                "n_max": _POSITIVE,
                "budget": _OrNull(_POSITIVE),
                "delta": _OrNull(_UNIT),
                "rollouts": _POSITIVE,
                "estimate_rollouts": _POSITIVE,
                "confidence": _CONFIDENCE,
                "estimator": _one_of("exact", "rollouts"),
                "capability_bounds": _boolean,
                "solver": _one_of("exact", "scip", "gurobi"),
                "seed": _COUNT,
                "certify_margin": _CONFIDENCE,
                "max_certifications": _POSITIVE,
            },
            {
                "schedule": _one_of(*SCHEDULES),
                "headroom": _number(0.0),
                "stall_trainings": _POSITIVE,
                "stall_epsilon": _CONFIDENCE,
                "rollout_checks": _one_of("every", "changes"),
                "batch": _POSITIVE,
            },
        ),
    },
    {
        "sb3": _Mapping(),  # an sb3:ALGORITHM trainer's hyperparameters: checked where the run is rebuilt
        "model_based": _Mapping(),  # the model-based trainer's settings: checked where the run is rebuilt
        "fidelity": _Mapping(),  # a model system's fidelity check settings: checked where the run is rebuilt
        # what the run was built from (absent in records written before vcrl recorded it; see check_dependencies)
        "dependencies": _DEPENDENCIES,
        "seal": _Mapping(_short_digest),  # every setting's digest, by key (see `seal`)
    },
)


def _valid(shape: Check, record: Any, where: Path | str, what: str) -> None:
    """Raise RunDirError (naming `where`) unless `record` has `shape`."""
    try:
        shape(record, "")
    except _Invalid as exc:
        raise RunDirError(f"{where} is not a valid {what}: {exc}") from None


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict:
    out: dict = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"the key {k!r} appears twice")
        out[k] = v
    return out


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")  # vcrl writes non-finite numbers as null


def _json_problem(exc: Exception) -> str:
    if isinstance(exc, json.JSONDecodeError):
        return f"{exc.msg} at line {exc.lineno}, column {exc.colno}"
    return str(exc) if isinstance(exc, ValueError) else type(exc).__name__


def _layout_names(config: dict, where: Path) -> list[str]:
    """The subsystem names of the layout text in a (checked) config: read as YAML only, without the layout's own
    checks (vcrl.envs, where the run is rebuilt), so that every record can be checked against them."""
    layout = config["layout"]
    try:
        data = yamlio.load(layout["text"])
    except (yaml.YAMLError, ValueError, TypeError, RecursionError):
        data = None
    if layout.get("kind") == "ball" and isinstance(data, dict) and isinstance(data.get("layout"), dict):
        data = {**data["layout"], "name": data.get("name")}  # a ball file's subsystems are its layout's
    subs = data.get("subsystems") if isinstance(data, dict) else None
    system = layout.get("kind") == "system"  # unnamed subsystems of a system file are c0, c1, ...
    if not isinstance(subs, list) or not subs or not all(isinstance(s, dict) and (system or "name" in s) for s in subs):
        raise RunDirError(f"{where} is not a valid run configuration: layout.text is not a layout with subsystems")
    names = [str(s.get("name", f"c{k}")) for k, s in enumerate(subs)]
    if len(set(names)) != len(names):
        raise RunDirError(f"{where} is not a valid run configuration: the layout names a subsystem twice")
    if data.get("name") and str(data["name"]) != layout["name"]:
        raise RunDirError(f"{where} is not a valid run configuration: layout.name is not the layout text's name")
    return names


# ---------------------------------------------------------------- what the run was built from


def _leaves(value: Any, key: str = "") -> dict[str, Any]:
    """A configuration's settings by dotted key ("loop.n_train"); a list, or an empty mapping, is one setting."""
    if isinstance(value, dict) and value:
        out: dict[str, Any] = {}
        for k, v in value.items():
            out.update(_leaves(v, _at(key, k)))
        return out
    return {key: value}


def seal(config: Mapping[str, Any]) -> dict[str, str]:
    """The digest of every setting of a configuration, by key: the first SEAL_DIGITS hexadecimal digits of the
    sha256 of the value's canonical JSON (sorted keys).  schema_version (checked on its own) and the seal itself
    are left out.  A reader recomputes it and names the keys whose digest differs: an edit of config.yaml by hand
    is refused, never silently used by --resume."""
    body = {k: v for k, v in config.items() if k not in ("schema_version", "seal")}
    return {
        k: hashlib.sha256(json.dumps(v, sort_keys=True, separators=(",", ":"), default=repr).encode()).hexdigest()[
            :SEAL_DIGITS
        ]
        for k, v in _leaves(body).items()
    }


def config_text(config: Mapping[str, Any]) -> str:
    """config.yaml's text: the versioned configuration, then its seal, computed on the configuration as every reader
    will load it back (YAML turns tuples into lists, and so on)."""
    text = yamlio.dump(stamp({k: v for k, v in config.items() if k != "seal"}), sort_keys=False)
    return text + yamlio.dump({"seal": seal(yamlio.load(text))}, sort_keys=False)


def _unsealed(config: Mapping[str, Any]) -> list[str]:
    """The keys of a configuration whose value is not the one it was sealed with (added and removed ones too)."""
    sealed = config.get("seal")
    if sealed is None:  # written before vcrl sealed its configurations
        return []
    now = seal(config)
    return sorted(k for k in now.keys() | sealed.keys() if now.get(k) != sealed.get(k))


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def module_file(name: str) -> str | None:
    """The file module `name` is loaded from now (without running it, except its parent packages), or None for
    built-in and frozen modules; ImportError if it cannot be found."""
    try:
        spec = importlib.util.find_spec(name)
    except Exception as exc:  # a parent package that fails to import, a malformed name
        raise ImportError(f"{type(exc).__name__}: {exc}") from None
    if spec is None:
        raise ImportError("no such module")
    return spec.origin if spec.has_location else None


def dependency_record(text: str, modules: Mapping[str, Any]) -> dict:
    """config.yaml's `dependencies`: the sha256 of the layout text the run is built from, and the module name,
    file and sha256 of every module of `modules` (name -> module: what a system file imports)."""
    out = []
    for name in sorted(modules):
        file = getattr(modules[name], "__file__", None)
        out.append({"module": name, "file": file, "sha256": file_sha256(file) if file else None})
    return {"layout_sha256": hashlib.sha256(text.encode()).hexdigest(), "modules": out}


def _dependency_problem(config: Mapping[str, Any]) -> str | None:
    """Why the run cannot be rebuilt as it was built, or None: its layout text, or a module its system file imports,
    is not what it was (by sha256).  A module that moved but reads the same is accepted."""
    deps = config.get("dependencies")
    if deps is None:  # written before vcrl recorded them
        return None
    if hashlib.sha256(config["layout"]["text"].encode()).hexdigest() != deps["layout_sha256"]:
        return (
            "config.yaml's layout.text is not the text the run was built from (its sha256 is not "
            "dependencies.layout_sha256)"
        )
    for m in deps["modules"]:
        name, recorded = m["module"], m["sha256"]
        try:
            file = module_file(name)
        except ImportError as exc:
            return f"the module {name} that the run's system file imports cannot be found now ({exc}); the run was built with {m['file']}"
        if recorded is None:  # built in: nothing to hash
            continue
        if file is None:
            return f"the module {name} is built in now; the run was built with {m['file']} (sha256 {recorded[:16]}...)"
        try:
            now = file_sha256(file)
        except OSError as exc:
            return f"cannot read {file}, the module {name} that the run's system file imports: {exc.strerror or exc}"
        if now != recorded:
            moved = "" if file == m["file"] else f" (the run was built with {m['file']})"
            return (
                f"{file}, the module {name} that the run's system file imports, has changed since the run was built"
                f"{moved}: its sha256 is {now[:16]}..., the run recorded {recorded[:16]}...; restore it, or start a "
                "new run"
            )
    return None


def _summary_problem(summary: dict, history: list[dict], loop: dict) -> str | None:
    """Where a summary disagrees with the iteration records it is made from (`vcrl.icrl.summary`: the last record's
    values, the certification ledger of every record), or None; so that no edited number reaches a report."""
    if not history:
        return "iterations.jsonl holds no iteration (a run writes its summary after its first iteration record)"
    last = history[-1]
    attempts = [a for r in history for a in r["certifications"]]
    expect: list[tuple[tuple[str, ...], Any]] = [
        (("guaranteed_success",), last["guaranteed_success"]),
        (("exact_success",), last["exact_success"]),
        (("predicted_success",), last["predicted_success"]),
        (("planned_success",), last["planned_success"]),
        (("empirical_success",), last["empirical_success"]),
        (("path",), last.get("guaranteed_route") or last["route"]),
        (("certification_steps",), sum(a["steps"] for a in attempts)),
        (("confidence",), loop["confidence"] if loop["estimator"] == "rollouts" else None),
    ]
    for n in summary["subsystems"]:
        rec = last["subsystems"][n]
        expect += [(("subsystems", n, k), rec[k]) for k in ("exact", "estimate", "optimal", "steps", "capped")]
        expect.append((("subsystems", n, "requirement"), last["requirements"].get(n)))
        ratio = rec["exact"] / rec["optimal"] if rec["exact"] is not None and rec["optimal"] else None
        expect.append((("subsystems", n, "optimality_ratio"), ratio))
    if summary["certification"] is not None:
        expect += [
            (("certification", "attempts"), len(attempts)),
            (("certification", "steps"), sum(a["steps"] for a in attempts)),
            (("certification", "alpha_spent"), attempts[-1]["alpha_spent"] if attempts else 0.0),
        ]
    for key, want in expect:
        have: Any = summary
        for part in key:
            have = have[part]
        if _difference(have, want) is not None:
            return f"its {'.'.join(key)} is {_show(have)}, the last line of iterations.jsonl gives {_show(want)}"
    return None


# ---------------------------------------------------------------- one process at a time

LOCK_FILE = "run.lock"


def _holder(fd: int) -> str:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        text = os.read(fd, 64).decode("ascii", "replace").strip()
    except OSError:
        text = ""
    return f"pid {text}" if text.isdecimal() else "another process (its pid not yet written)"


class RunLock:
    """An exclusive lock on a run directory: fcntl.flock on DIR/run.lock, which holds the holder's pid while it is
    held and is removed on release (also on an exception or Ctrl-C, as the `with` block unwinds; if the process is
    killed, the kernel releases the lock and the next holder takes the file over).  `acquire` never waits: a
    directory in use raises RunDirError naming the pid.  `required=False` (a reader such as verify) goes on unlocked
    where the lock file cannot be made (a read-only directory)."""

    def __init__(self, directory: str | Path, required: bool = True):
        self.path = Path(directory) / LOCK_FILE
        self.required = required
        self._fd: int | None = None

    def __enter__(self) -> RunLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def _cannot(self, exc: OSError) -> RunDirError | None:
        if not self.required:
            return None
        return RunDirError(f"cannot lock the run directory {self.path.parent}: {exc.strerror or exc}")

    def acquire(self) -> None:
        try:
            import fcntl
        except ImportError:  # no flock on this platform: the directory is not locked
            return
        for _ in range(100):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as exc:
                error = self._cannot(exc)
                if error is None:
                    return
                raise error from None
            try:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    raise RunDirError(
                        f"{self.path.parent}: run directory in use by {_holder(fd)} (another vcrl command holds its "
                        "lock); try again once it has ended"
                    ) from None
                except OSError as exc:  # a file system without locks
                    error = self._cannot(exc)
                    if error is None:
                        os.close(fd)
                        return
                    raise error from None
                try:
                    same = os.path.samestat(os.fstat(fd), os.stat(self.path))
                except FileNotFoundError:
                    same = False
                if same:
                    os.ftruncate(fd, 0)
                    os.write(fd, f"{os.getpid()}\n".encode())
                    self._fd = fd
                    return
            except BaseException:
                os.close(fd)
                raise
            os.close(fd)  # its holder released and removed the file after we opened it: lock the one there now
        raise RunDirError(f"cannot lock the run directory {self.path.parent}: {self.path} keeps being replaced")

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:  # removed while still held, so that no one locks a file that is no longer there
            if os.path.samestat(os.fstat(fd), os.stat(self.path)):
                self.path.unlink()
        except OSError:
            pass
        finally:
            os.close(fd)


# ---------------------------------------------------------------- the records' agreement


def _difference(a: Any, b: Any, where: str = "") -> tuple[str, Any, Any] | None:
    """The first place where two JSON values differ (its dotted path and both values), or None."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in [*a, *(k for k in b if k not in a)]:
            if k not in a or k not in b:
                return _at(where, k), a.get(k, "(absent)"), b.get(k, "(absent)")
            d = _difference(a[k], b[k], _at(where, k))
            if d is not None:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            d = _difference(x, y, f"{where}[{i}]")
            if d is not None:
                return d
        return None
    same = a == b and type(a) is type(b)
    return None if same else (where or "the record", a, b)


def _records_problem(state: dict, records: list[dict]) -> str | None:
    """Where iterations.jsonl and state.json, which the loop writes from the same checkpoint, disagree (or None):
    iterations.jsonl is state.json's history line by line, and state.json's subsystems are its last record's."""
    history = state["history"]
    if len(records) != len(history):
        return (
            f"iterations.jsonl holds {len(records)} iterations, state.json's history {len(history)} (a file cut short "
            "or edited; `vcrl run --resume` rewrites iterations.jsonl from state.json)"
        )
    for r, h in zip(records, history):
        d = _difference(r, h)
        if d is not None:
            return (
                f"iteration {h['iteration']} of iterations.jsonl is not state.json's: {d[0]} is {_show(d[1])} in "
                f"iterations.jsonl, {_show(d[2])} in state.json"
            )
    if history:
        last = history[-1]["subsystems"]
        for n, rec in state["subsystems"].items():
            for k in ("exact", "exact_mean", "estimate", "optimal"):
                if _difference(rec[k], last[n][k]) is not None:
                    return (
                        f"state.json's subsystems.{n}.{k} is {_show(rec[k])}, its last iteration record's "
                        f"{_show(last[n][k])}"
                    )
    passed = [a for r in history for a in r["certifications"] if a["passed"]]
    certified = passed[-1]["value"] if passed else 0.0
    if _difference(state["certified"], certified) is not None:
        return f"state.json's certified is {_show(state['certified'])}, its passing certification attempt's {_show(certified)}"
    return None


def _check_names(what: str, found: Collection[str], names: Collection[str], exact: bool = True) -> None:
    if (set(found) != set(names)) if exact else not set(found) <= set(names):
        raise _Invalid(f"{what} ({', '.join(found) or 'none'}) are not the layout's subsystems ({', '.join(names)})")


def _check_history(records: list[dict], names: list[str], start: Mapping[str, int] | None = None) -> None:
    """Iteration records as the loop writes them: numbered 1, 2, ... (or one plan-only record 0, which a run
    whose route is all inherited from a library certifies on before it trains: 0, 1, 2, ...), each with every
    subsystem of the layout, steps that add up from `start` (the steps of inherited library policies), and
    certification attempts numbered in order."""
    numbers = [r["iteration"] for r in records]
    planned_first = bool(records) and numbers[0] == 0 and bool(records[0]["certifications"])
    if (
        numbers != list(range(1, len(records) + 1))
        and numbers != [0]
        and not (planned_first and numbers[1:] == list(range(1, len(records))))
    ):
        raise _Invalid(f"the iterations are numbered {numbers[:12]}, not 1, 2, ...")
    total, steps = 0, {n: int((start or {}).get(n, 0)) for n in names}
    attempts = 0
    for r in records:
        at = f"iteration {r['iteration']}"
        _check_names(f"{at}: the subsystems", list(r["subsystems"]), names)
        _check_names(f"{at}: the requirements", list(r["requirements"]), names)
        routes = [r["planned_route"], r["route"], r["predicted_route"], r.get("guaranteed_route", [])]
        routes += [a["route"] for a in r["certifications"]] + [list(a["subsystems"]) for a in r["certifications"]]
        routes += [a["end_to_end"]["route"] for a in r["certifications"] if "end_to_end" in a]
        _check_names(f"{at}: the routes' subsystems", {n for route in routes for n in route}, names, exact=False)
        trained = r["trained"]
        if (trained is None) != (r["iteration"] == 0) or (trained is None and r["steps_trained"]):
            raise _Invalid(f"{at}: 'trained' is {trained!r}, with {r['steps_trained']} steps")
        if trained is not None and trained not in names:
            raise _Invalid(f"{at} trained {trained!r}, which is not a subsystem of the layout")
        total += r["steps_trained"]
        if r["total_steps"] != total:
            raise _Invalid(f"{at}: total_steps {r['total_steps']} is not the sum of steps_trained ({total})")
        batch = r.get("batch", {trained: r["steps_trained"]} if trained is not None else {})
        if list(batch)[:1] != ([trained] if trained is not None else []) or sum(batch.values()) != r["steps_trained"]:
            raise _Invalid(f"{at}: the batch {batch} does not start with {trained!r} and sum to {r['steps_trained']}")
        _check_names(f"{at}: the batch", list(batch), names, exact=False)
        for n, k in batch.items():
            steps[n] += k
        for n in names:
            if r["subsystems"][n]["steps"] != steps[n]:
                raise _Invalid(
                    f"{at}: {n} has {r['subsystems'][n]['steps']} steps, the iterations trained it {steps[n]}"
                )
        for a in r["certifications"]:
            attempts += 1
            if a["attempt"] != attempts:
                raise _Invalid(f"{at}: certification attempt {a['attempt']} should be attempt {attempts}")


def _check_state(state: dict, names: list[str]) -> None:
    """A checkpoint as the loop writes it: its history (`_check_history`), and its totals agree with it."""
    history = state["history"]
    _check_names("its subsystems", list(state["subsystems"]), names)
    _check_history(history, names, {n: v["steps"] for n, v in (state.get("inherited") or {}).items()})
    trained = [r for r in history if r["iteration"] > 0]
    if state["iteration"] != len(trained):
        raise _Invalid(f"iteration is {state['iteration']}, the history holds {len(trained)} iterations")
    if history and not trained and state["status"] is None and not any(r["certifications"] for r in history):
        raise _Invalid("a plan-only history (iteration 0) belongs to a finished run, but status is null")
    last = history[-1] if history else None
    if state["total_steps"] != (last["total_steps"] if last else 0):
        raise _Invalid(f"total_steps {state['total_steps']} is not the history's")
    inherited = state.get("inherited") or {}
    _check_names("inherited", list(inherited), names, exact=False)
    for n, rec in state["subsystems"].items():
        # before the first iteration a subsystem has the steps of the library policy it inherited, or none
        steps = last["subsystems"][n]["steps"] if last else inherited.get(n, {}).get("steps", 0)
        if rec["steps"] != steps or (last is not None and rec["capped"] != last["subsystems"][n]["capped"]):
            raise _Invalid(f"subsystems.{n} does not agree with the last iteration of the history")
        if (rec["policy_file"] is None) != (rec["policy_sha256"] is None):
            raise _Invalid(f"subsystems.{n} has a policy file without a checksum, or a checksum without a file")
        names_ok = {policy_file_name(n, rec["steps"], suffix) for suffix in POLICY_SUFFIXES}
        if rec["policy_file"] is not None and rec["policy_file"] not in names_ok:
            raise _Invalid(
                f"subsystems.{n}.policy_file is {rec['policy_file']!r}, not {policy_file_name(n, rec['steps'])!r}"
            )
    attempts = [a for r in history for a in r["certifications"]]
    if state["attempts"] != len(attempts) or state["certification_steps"] != sum(a["steps"] for a in attempts):
        raise _Invalid("attempts and certification_steps do not agree with the history's certification attempts")
    if state["alpha_spent"] != (attempts[-1]["alpha_spent"] if attempts else 0.0):
        raise _Invalid("alpha_spent is not that of the last certification attempt")
    _check_names("pending", state["pending"], names, exact=False)


#: Policy file suffixes: vcrl's .npz, and .json for SB3 (the sidecar of NAME.zip, whose checksum it holds).
POLICY_SUFFIXES = (".npz", ".json")


def policy_file_name(subsystem: str, steps: int, suffix: str = ".npz") -> str:
    """The file under policies/ that holds `subsystem`'s policy after `steps` training steps."""
    return f"{subsystem}-{steps:010d}{suffix}"


TRAIN_COLUMNS = ("iteration", "subsystem", "update")


def _train_rows(
    text: str, where: Path, names: Collection[str] | None = None, committed: int | None = None
) -> tuple[list[str], list[dict]]:
    """train.csv's columns and rows, checked to be what the run wrote: a header starting iteration, subsystem,
    update; every row complete, its iteration counting up and its update counting 1, 2, ... within each training
    of an iteration (one subsystem per iteration, or a batch of them one after the other); and no row past the
    iteration after `committed` (rows of one uncommitted iteration can be there after a crash).  Anything else
    raises RunDirError: a corrupted train.csv is refused, never trimmed."""

    def bad(problem: str) -> RunDirError:
        return RunDirError(f"{where} is not a valid training log: {problem}")

    if not text.endswith("\n"):
        raise bad("it is empty" if not text else "it ends in the middle of a row")
    try:
        table = list(csv.reader(io.StringIO(text, newline="")))
    except csv.Error as exc:
        raise bad(str(exc)) from None
    columns, body = table[0], table[1:]
    if tuple(columns[:3]) != TRAIN_COLUMNS or len(set(columns)) != len(columns) or not all(columns):
        raise bad(f"its header is not {','.join(TRAIN_COLUMNS)},... with distinct column names")
    rows: list[dict] = []
    last: tuple[int, str, int] | None = None
    batch: set[str] = set()  # the subsystems of the iteration so far (loop.batch > 1 trains several)
    for k, row in enumerate(body, 2):
        if len(row) != len(columns):
            raise bad(f"row {k} has {len(row)} fields, the header {len(columns)}")
        rec = dict(zip(columns, row))
        it, sub, up = rec["iteration"], rec["subsystem"], rec["update"]
        if not (it.isdecimal() and up.isdecimal() and it.isascii() and up.isascii()) or int(it) < 1 or int(up) < 1:
            raise bad(f"row {k}: iteration and update must be positive integers, got {it!r} and {up!r}")
        if names is not None and sub not in names:
            raise bad(f"row {k}: {sub!r} is not a subsystem of the run")
        for c in columns[3:]:
            try:
                float(rec[c] or 0)
            except ValueError:
                raise bad(f"row {k}: {c} is {rec[c]!r}, not a number") from None
        here = (int(it), sub, int(up))
        if last is not None and here[0] == last[0]:  # the same training goes on, or the batch's next one starts
            continued = here[1] == last[1] and here[2] == last[2] + 1
            ok = continued or (here[1] not in batch and here[2] == 1)
        else:
            ok = here[2] == 1 and (last is None or here[0] > last[0])
            batch = set()
        batch.add(here[1])
        if not ok:
            raise bad(f"row {k} (iteration {it}, {sub}, update {up}) does not follow the row before it")
        if committed is not None and here[0] > committed + 1:
            raise bad(f"row {k} belongs to iteration {it}, but the checkpoint is at iteration {committed}")
        last = here
        rows.append(rec)
    return columns, rows


class RunDir:
    """A run's directory; `create` a new one or `open` an existing one to resume."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock: RunLock | None = None  # held from `create(..., hold=True)` until `release`

    @property
    def policy_dir(self) -> Path:
        return self.path / "policies"

    @classmethod
    def check_new(cls, path: str | Path) -> None:
        """Raise RunDirError unless `path` can hold a new run (so a caller can check before it prints)."""
        path = Path(path)
        if (path / "state.json").exists() or (path / "config.yaml").exists():
            raise RunDirError(f"{path} already holds a run: resume it with --resume, or choose another --out")
        if path.exists() and not path.is_dir():
            raise RunDirError(f"{path} exists and is not a directory")
        above = next((a for a in path.absolute().parents if a.exists()), None)
        if above is not None and not above.is_dir():
            raise RunDirError(f"cannot create the run directory {path}: {above} is not a directory")

    @classmethod
    def create(cls, path: str | Path, config: dict, hold: bool = False) -> RunDir:
        """Make the directory and write config.yaml (sealed) under the directory's lock; with `hold`, the lock is
        kept until `release` (the run that fills the directory), else released at once."""
        run = cls(path)
        cls.check_new(run.path)
        try:
            run.policy_dir.mkdir(parents=True, exist_ok=True)
            (run.path / "plots").mkdir(exist_ok=True)
        except OSError as exc:
            raise RunDirError(f"cannot create the run directory {run.path}: {exc.strerror or exc}") from None
        lock = run.lock()
        lock.acquire()
        try:
            cls.check_new(run.path)  # another process may have made a run here since the first check
            write_atomic(run.path / "config.yaml", config_text(config))
        except OSError as exc:
            lock.release()
            raise RunDirError(f"cannot create the run directory {run.path}: {exc.strerror or exc}") from None
        except BaseException:
            lock.release()
            raise
        if hold:
            run._lock = lock
        else:
            lock.release()
        return run

    def lock(self, required: bool = True) -> RunLock:
        """The directory's exclusive lock (a context manager; see RunLock)."""
        return RunLock(self.path, required)

    def release(self) -> None:
        """Release the lock `create(..., hold=True)` took (nothing if none is held)."""
        lock, self._lock = self._lock, None
        if lock is not None:
            lock.release()

    @classmethod
    def open(cls, path: str | Path) -> RunDir:
        run = cls(path)
        if not (run.path / "config.yaml").is_file():
            raise RunDirError(f"{run.path} is not a vcrl run directory (no config.yaml)")
        return run

    # -- reading ---------------------------------------------------------------------------
    #
    # Every reader checks its record's shape (above) and its agreement with the records it depends on, and turns
    # whatever does not fit into one RunDirError naming the file: a truncated or corrupted record is refused, never
    # misread, and never changes anything on disk.

    def _text(self, name: str) -> str:
        p = self.path / name
        try:
            return p.read_bytes().decode("utf-8")  # no newline translation: what was written, byte for byte
        except (OSError, UnicodeDecodeError) as exc:
            reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else type(exc).__name__
            raise RunDirError(f"cannot read {p}: {reason}") from None

    def config(self) -> dict:
        """config.yaml, checked: its fields, and its layout text down to the subsystems' names."""
        p = self.path / "config.yaml"
        try:
            data = yamlio.load(self._text("config.yaml"))
        except yaml.YAMLError as exc:
            raise RunDirError(f"cannot read {p}: not valid YAML at {yamlio.describe(exc)}") from None
        except (ValueError, TypeError, RecursionError) as exc:  # e.g. a timestamp with month 13
            raise RunDirError(f"cannot read {p}: not valid YAML ({type(exc).__name__})") from None
        if not isinstance(data, dict):
            raise RunDirError(f"{p} is not a run configuration")
        config = check_version(data, p)
        _valid(_CONFIG, config, p, "run configuration")
        _layout_names(config, p)
        changed = _unsealed(config)
        if changed:
            shown = ", ".join(changed[:4]) + (f" and {len(changed) - 4} more" if len(changed) > 4 else "")
            one = len(changed) == 1
            raise RunDirError(
                f"{p} has been edited since the run was created: {shown} {'is' if one else 'are'} not the "
                f"{'value' if one else 'values'} it was sealed with; restore {'it' if one else 'them'}, or start a new "
                f"run with these settings (vcrl run LAYOUT --config {p})"
            )
        return config

    def check_dependencies(self, config: dict | None = None) -> None:
        """Raise RunDirError unless the layout text and every module the run's system file imports are what the run
        was built from (config.yaml's `dependencies`, by sha256); before anything rebuilds the run from them."""
        problem = _dependency_problem(self.config() if config is None else config)
        if problem:
            raise RunDirError(f"{self.path}: {problem}")

    def subsystem_names(self) -> list[str]:
        """The subsystems of the run's layout, in order (from config.yaml)."""
        return _layout_names(self.config(), self.path / "config.yaml")

    def _json(self, name: str) -> Any:
        try:
            return json.loads(self._text(name), object_pairs_hook=_no_duplicates, parse_constant=_no_constant)
        except (ValueError, RecursionError) as exc:  # json.JSONDecodeError is a ValueError
            raise RunDirError(f"cannot read {self.path / name}: not valid JSON ({_json_problem(exc)})") from None

    def state(self) -> dict | None:
        """The last checkpoint, or None if the run never finished an iteration."""
        p = self.path / "state.json"
        if not p.exists():
            self._no_checkpoint_left()
            return None
        state = check_version(self._json("state.json"), p)
        _valid(_STATE, state, p, "checkpoint")
        names = self.subsystem_names()
        try:
            _check_state(state, names)
        except _Invalid as exc:
            raise RunDirError(f"{p} is not a valid checkpoint: {exc}") from None
        return state

    def _no_checkpoint_left(self) -> None:
        """Raise RunDirError when state.json is missing but files written after a committed checkpoint are there:
        iterations.jsonl or summary.json (written after state.json), or train.csv rows of iteration 2 or later (a
        crash can leave rows of the first, uncommitted iteration only).  Resuming would start the run again."""
        p = self.path / "state.json"
        after = [n for n in ("iterations.jsonl", "summary.json") if (self.path / n).exists()]
        try:
            rows = csv.DictReader(io.StringIO(self._text("train.csv"))) if (self.path / "train.csv").exists() else []
            if any(str(r.get("iteration") or "0").isdecimal() and int(r["iteration"]) > 1 for r in rows):
                after.append("train.csv rows of iterations after the first")
        except (RunDirError, csv.Error):  # an unreadable train.csv is its own reader's to report
            pass
        if after:
            raise RunDirError(
                f"{p} is missing, but {' and '.join(after)} {'is' if len(after) == 1 else 'are'} there: the run's "
                "checkpoint was removed; restore state.json (a resume would start the run again)"
            )

    def records(self) -> tuple[dict, list[dict], dict | None]:
        """state.json, iterations.jsonl and summary.json, each checked (`state`, `iterations`, `summary`) and
        checked against each other: iterations.jsonl is state.json's history, the summary that of the last
        iteration, with the checkpoint's status (a finished run has a summary; an interrupted one has none).
        RunDirError if there is no checkpoint, or if they disagree."""
        state = self.state()
        if state is None:
            raise RunDirError(f"{self.path} has no completed iteration (no state.json)")
        if not (self.path / "iterations.jsonl").exists():
            raise RunDirError(
                f"{self.path / 'iterations.jsonl'} is missing (state.json records {state['iteration']} iterations)"
            )
        records = self.iterations()
        problem = _records_problem(state, records)
        if problem:
            raise RunDirError(f"{self.path}: {problem}")
        summary = self.summary()
        if summary is None and state["status"] is not None:
            raise RunDirError(
                f"{self.path / 'summary.json'} is missing, but state.json records the run as {state['status']} (it "
                "was stopped before it wrote its summary: `vcrl run --resume` writes it)"
            )
        if summary is not None and summary["status"] != state["status"]:
            raise RunDirError(
                f"{self.path / 'summary.json'} does not fit the run: its status is {summary['status']}, state.json's "
                f"{state['status']}"
            )
        return state, records, summary

    def summary(self) -> dict | None:
        """summary.json, or None if the run has not written one; checked against config.yaml and iterations.jsonl."""
        p = self.path / "summary.json"
        if not p.exists():
            return None
        summary = check_version(self._json("summary.json"), p)
        _valid(_SUMMARY, summary, p, "run summary")
        config = self.config()
        names = _layout_names(config, self.path / "config.yaml")
        history = self.iterations()
        records = [r for r in history if r["iteration"] > 0]
        loop = config["loop"]
        problems = [
            set(summary["subsystems"]) != set(names)
            and f"its subsystems {', '.join(summary['subsystems'])} are not the layout's {', '.join(names)} "
            "(config.yaml)",
            not set(summary["path"]) <= set(names) and f"its path {summary['path']} leaves the layout (config.yaml)",
            summary["seed"] != loop["seed"] and f"its seed {summary['seed']} is not config.yaml's {loop['seed']}",
            loop["delta"] is not None
            and summary["delta"] != loop["delta"]
            and f"its delta {summary['delta']} is not config.yaml's {loop['delta']}",
            summary["iterations"] != len(records)
            and f"it counts {summary['iterations']} iterations, iterations.jsonl holds {len(records)}",
            bool(records)
            and summary["total_steps"] != records[-1]["total_steps"]
            and f"its total_steps {summary['total_steps']} are not those of the last line of iterations.jsonl",
        ]
        problem = next((x for x in problems if x), None) or _summary_problem(summary, history, loop)
        if problem:
            raise RunDirError(f"{p} does not fit the run: {problem}")
        return summary

    def iterations(self) -> list[dict]:
        """The records of iterations.jsonl, in order (empty before the first iteration)."""
        p = self.path / "iterations.jsonl"
        if not p.exists():
            return []
        text = self._text("iterations.jsonl")
        names = self.subsystem_names()
        out = []
        for i, line in enumerate(text.split("\n"), 1):
            if not line.strip():
                continue
            where = f"{p}, line {i}"
            try:
                record = json.loads(line, object_pairs_hook=_no_duplicates, parse_constant=_no_constant)
            except (ValueError, RecursionError) as exc:
                raise RunDirError(f"cannot read {where}: not valid JSON ({_json_problem(exc)})") from None
            record = check_version(record, where)
            _valid(_ITERATION, record, where, "iteration record")
            out.append(record)
        try:
            _check_history(out, names, self._inherited_steps())
        except _Invalid as exc:
            raise RunDirError(f"{p} is not a valid iteration log: {exc}") from None
        return out

    def _inherited_steps(self) -> dict[str, int]:
        """The steps of the library policies the run started from (state.json's `inherited`; {} when there is
        none, or when state.json cannot be read, which reading state.json reports itself)."""
        try:
            inherited = json.loads(self._text("state.json")).get("inherited") or {}
            return {str(n): int(v["steps"]) for n, v in inherited.items()}
        except (RunDirError, OSError, ValueError, AttributeError, TypeError, KeyError):
            return {}

    def train_log(self, names: Collection[str] | None = None) -> list[dict]:
        """train.csv as rows of strings (empty when the learner logs nothing), checked (see `_train_rows`)."""
        p = self.path / "train.csv"
        if not p.exists():
            return []
        return _train_rows(self._text("train.csv"), p, names)[1]

    # -- writing ---------------------------------------------------------------------------

    def checkpoint(self, state, policies: dict, backend, train_rows: list[dict] | None = None) -> None:
        """Save changed policies and diagnostics, then the loop state (the commit point), then the derived files."""
        for name, policy in policies.items():
            rec = state.subsystems[name]
            fname = policy_file_name(name, rec.steps, backend.policy_suffix)
            backend.save(name, policy, self.policy_dir / fname, {"iteration": state.iteration})
            rec.policy_file = fname
            rec.policy_sha256 = hashlib.sha256((self.policy_dir / fname).read_bytes()).hexdigest()
        if train_rows:
            self._append_train_rows(train_rows)
        write_atomic(self.path / "state.json", jsonio.dumps(stamp(state.to_dict())))
        write_atomic(self.path / "iterations.jsonl", "".join(jsonio.dumps(stamp(r)) + "\n" for r in state.history))
        keep = {Path(r.policy_file).stem for r in state.subsystems.values() if r.policy_file}
        for f in self.policy_dir.glob("*"):  # older policy files (and the .zip models of SB3 sidecars)
            if f.suffix in (*POLICY_SUFFIXES, ".zip") and f.stem not in keep:
                f.unlink(missing_ok=True)

    def _append_train_rows(self, rows: list[dict]) -> None:
        p = self.path / "train.csv"
        old = self._text("train.csv") if p.exists() else ""
        columns = next(csv.reader(io.StringIO(old)), None) if old else None
        columns = columns or list(rows[0])
        buf = io.StringIO()
        writer = csv.DictWriter(buf, columns, extrasaction="ignore", lineterminator="\n")
        if not old:
            writer.writeheader()
        writer.writerows(rows)
        write_atomic(p, old + buf.getvalue())

    def trim_train_log(self, iteration: int, names: Collection[str] | None = None) -> None:
        """Drop train.csv rows of the iteration after `iteration` (written before a crash, never committed).

        A train.csv that is not what the run wrote (`_train_rows`; `names`: the run's subsystems) is refused
        with RunDirError, not trimmed: only rows of an uncommitted iteration are ever dropped."""
        p = self.path / "train.csv"
        if not p.exists():
            return
        columns, rows = _train_rows(self._text("train.csv"), p, names, committed=iteration)
        keep = [r for r in rows if int(r["iteration"]) <= iteration]
        if len(keep) == len(rows):
            return
        buf = io.StringIO()
        writer = csv.DictWriter(buf, columns, lineterminator="\n")
        writer.writeheader()
        writer.writerows(keep)
        write_atomic(p, buf.getvalue())

    def load_policies(self, state, backend) -> dict:
        """Every checkpointed policy, each checked against its checksum in state.json before it is loaded, and
        against the run (its steps) after; any mismatch raises RunDirError naming the files."""
        out = {}
        for name, rec in state.subsystems.items():
            if rec.policy_file is None:
                continue
            path = self.policy_dir / rec.policy_file
            try:
                digest = hashlib.sha256(path.read_bytes()).hexdigest()
            except OSError as exc:
                reason = exc.strerror or type(exc).__name__
                raise RunDirError(f"cannot read {path}, {name}'s policy in state.json: {reason}") from None
            if rec.policy_sha256 is not None and digest != rec.policy_sha256:
                raise RunDirError(f"{path} does not match its checksum in state.json: the file is corrupt")
            try:
                policy = backend.load(name, path)
            except ValueError as exc:  # PolicyFileError
                if rec.policy_sha256 is None or not getattr(exc, "misfit", False):
                    raise
                # the file is the one the run wrote (its checksum matches): a change is more likely in config.yaml
                raise RunDirError(
                    f"{exc}; the file matches its checksum in state.json, so {self.path / 'config.yaml'} may have "
                    "changed since the run wrote it"
                ) from None
            if backend.steps(policy) != rec.steps:
                raise RunDirError(
                    f"{path} holds a policy of {backend.steps(policy)} steps, {self.path / 'state.json'} "
                    f"records {rec.steps} for {name}"
                )
            out[name] = policy
        return out

    def write_json(self, name: str, obj) -> Path:
        """Write a versioned JSON record (summary.json) atomically."""
        p = self.path / name
        write_atomic(p, jsonio.dumps(stamp(obj), indent=2) + "\n")
        return p
