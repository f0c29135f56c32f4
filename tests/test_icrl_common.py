"""Shared helpers for the ICRL tests (no tests here): running `vcrl`, reading run directories, invariants.

The invariants below are checked from the run directory's files alone, with
independent arithmetic where the layout allows it: on the two layouts used
here every route is a chain of single-state entry and exit sets, so the HLM's
reach probability of a route is the product of its subsystems' values, and
the exact composite success of a route is the product of their exact sigma.
"""

from __future__ import annotations

import io
import json
import math
import os
import subprocess
import sys
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import pytest
import yaml

REPO = Path(__file__).resolve().parent.parent
DATA = REPO / "tests" / "data"
TWO_ROOMS = DATA / "two-rooms.yaml"
LABYRINTH = REPO / "vcrl" / "envs" / "layouts" / "labyrinth.yaml"

# Routes from the initial state to the goal (the c6/c7 cycle of the labyrinth never reaches it).
ROUTES = {
    "two-rooms": (("a", "b"), ("c", "d")),
    "labyrinth": (("c0", "c4", "c5", "c9"), ("c1", "c3", "c8", "c10", "c11")),
    "labyrinth-left": (("c0", "c4", "c5", "c9"),),
}

TIME_KEYS = {"wall_time_s", "train_steps_per_s", "elapsed_s", "created"}
TOL = 1e-9

#: the CPU model that wrote the committed seed-0 records (benchmarks/results/labyrinth-seed0*, headers of
#: icrl-10-seeds.md and schedule.md)
RECORD_CPU = "AMD EPYC"


def record_tolerance(strict: float) -> float:
    """How closely a guaranteed success reproduces a committed PPO record: `strict` on the CPU model that wrote
    it; 1e-4 on another.  There XLA's CPU code (another vector instruction set) rounds PPO's float32 updates
    differently, so the same trainings, steps and routes end in tables whose exact success differs slightly
    (2.2e-5 at most on seed 0, Intel Xeon @ 2.60GHz against the AMD EPYC records)."""
    if str(REPO / "benchmarks") not in sys.path:
        sys.path.insert(0, str(REPO / "benchmarks"))
    from common import cpu_model  # the name the benchmark headers give the machine

    return strict if cpu_model() == RECORD_CPU else 1e-4


# ---------------------------------------------------------------- running vcrl


def cli_env(extra: dict | None = None) -> dict:
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["COLUMNS"] = "200"  # rich wraps progress lines at 80 columns otherwise
    env.update(extra or {})
    return env


def vcrl_cmd(*args) -> list[str]:
    return [sys.executable, "-m", "vcrl.cli", *map(str, args)]


def run_vcrl(*args, env: dict | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    """`vcrl ARGS` in a subprocess (real stdout, stderr and exit status)."""
    return subprocess.run(vcrl_cmd(*args), capture_output=True, text=True, cwd=REPO, env=cli_env(env), timeout=timeout)


def main_inprocess(*args) -> tuple[int, str, str]:
    """`vcrl ARGS` in this process through `vcrl.cli.main`: (exit status, stdout, stderr).

    An exception escaping `main` (a traceback in a real run) propagates and fails the test.
    """
    from vcrl.cli import main

    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        rc = main([str(a) for a in args])
    return rc, out.getvalue(), err.getvalue()


def write_yaml(path: Path, data) -> Path:
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def layout_variant(tmp: Path, base: Path, name: str, **changes) -> Path:
    """A copy of a layout file with top-level fields replaced; `keep` filters the subsystems by name."""
    data = yaml.safe_load(base.read_text())
    keep = changes.pop("keep", None)
    if keep is not None:
        data["subsystems"] = [s for s in data["subsystems"] if s["name"] in keep]
    data.update(changes)
    data["name"] = name
    return write_yaml(tmp / f"{name}.yaml", data)


# ---------------------------------------------------------------- reading a run


def read_summary(run: Path) -> dict:
    return json.loads((run / "summary.json").read_text())


def read_iterations(run: Path) -> list[dict]:
    """iterations.jsonl, each line validated against its JSON Schema; returned without schema_version."""
    text = (run / "iterations.jsonl").read_text()
    assert text == "" or text.endswith("\n"), "iterations.jsonl ends in the middle of a line"
    lines = [json.loads(line) for line in text.splitlines()]
    for line in lines:
        validate(line, "iteration")
        assert line.pop("schema_version") == 2
    return lines


def read_state(run: Path) -> dict:
    state = json.loads((run / "state.json").read_text())
    validate(state, "state")
    return state


# ---------------------------------------------------------------- the records' JSON Schemas (docs/schemas)

SCHEMAS = REPO / "docs" / "schemas"


def _registry():
    from referencing import Registry, Resource

    resources = []
    for f in sorted(SCHEMAS.glob("*.schema.json")):
        schema = json.loads(f.read_text())
        resources.append((schema["$id"], Resource.from_contents(schema)))
    return Registry().with_resources(resources)


def validate(obj, name: str) -> None:
    """Validate a record against docs/schemas/<name>.schema.json (raises jsonschema.ValidationError)."""
    import jsonschema

    schema = json.loads((SCHEMAS / f"{name}.schema.json").read_text())
    jsonschema.Draft202012Validator(schema, registry=_registry()).validate(obj)


def strip_times(obj):
    """The object without wall-clock fields (wall times, steps/s, creation stamps)."""
    if isinstance(obj, dict):
        return {k: strip_times(v) for k, v in obj.items() if k not in TIME_KEYS}
    if isinstance(obj, list):
        return [strip_times(v) for v in obj]
    return obj


def policy_arrays(run: Path) -> dict[str, dict[str, np.ndarray]]:
    """Every policy file of a run: name -> {leaf name -> array} (metadata left out)."""
    out = {}
    for f in sorted((run / "policies").glob("*.npz")):
        with np.load(f) as z:
            out[f.name] = {k: z[k] for k in z.files if k != "__meta__"}
    return out


def assert_same_policies(a: Path, b: Path) -> None:
    pa, pb = policy_arrays(a), policy_arrays(b)
    assert sorted(pa) == sorted(pb)
    for name in pa:
        assert sorted(pa[name]) == sorted(pb[name]), name
        for leaf in pa[name]:
            np.testing.assert_array_equal(pa[name][leaf], pb[name][leaf], err_msg=f"{name}:{leaf}")


def assert_same_run(a: Path, b: Path) -> None:
    """Two run directories ended identically: summary, every iteration line, checkpoint, policies (times aside)."""
    sa, sb = read_summary(a), read_summary(b)
    assert strip_times(sa) == strip_times(sb)
    ia, ib = read_iterations(a), read_iterations(b)
    assert len(ia) == len(ib)
    for la, lb in zip(ia, ib):
        assert strip_times(la) == strip_times(lb), f"iteration {la['iteration']} differs"
    state_a = json.loads((a / "state.json").read_text())
    state_b = json.loads((b / "state.json").read_text())
    assert strip_times(state_a) == strip_times(state_b)
    assert_same_policies(a, b)


# ---------------------------------------------------------------- invariants


def check_attempt(a: dict, j: int, alpha: float, required: float, routes) -> None:
    """One certification attempt, recomputed from its recorded counts with SciPy alone (not vcrl's code)."""
    from scipy.stats import beta

    assert a["attempt"] == j
    assert a["alpha"] == _approx(alpha * 6 / (math.pi**2 * j**2))  # sum over j <= alpha
    share = a["alpha"] / len(a["route"])
    bounds = {}
    for n, c in a["subsystems"].items():
        assert n in a["route"] and c["confidence"] == _approx(1 - share)
        assert c["trials"] == [c["rollouts_per_state"]] * len(c["trials"])
        k, m = np.asarray(c["successes"]), np.asarray(c["trials"])
        per_state = np.where(k > 0, beta.ppf(share, np.maximum(k, 1), m - k + 1), 0.0)
        bounds[n] = float(per_state.min())
        assert c["bound"] == _approx(bounds[n])
        if "exact" in c:
            assert c["violated"] == (c["bound"] > c["exact"] + 1e-12)
    value = max(route_value(rt, {n: bounds.get(n, 0.0) for n in rt}) for rt in routes)
    assert a["value"] == _approx(value)
    assert a["passed"] == (value >= required)


def route_value(route, values: dict) -> float:
    return math.prod(values[n] for n in route)


def certified(sub: dict, capability_bounds: bool) -> float:
    """The value the loop plans with: the certified lower bound, clipped by the capability bound sigma*."""
    cap = sub.get("optimal")
    return min(sub["lower_bound"], cap) if capability_bounds and cap is not None else sub["lower_bound"]


def check_summary_form(s: dict, names: list[str]) -> None:
    """The summary's form is its JSON Schema; beyond it, its names are the layout's."""
    validate(s, "summary")
    assert all(n in names for n in s["path"])
    assert list(s["subsystems"]) == names
    emp = s["empirical_success"]
    assert emp["lower"] <= emp["mean"] <= emp["upper"]


def check_run(
    run: Path,
    *,
    routes,
    n_train: int,
    n_max: int,
    budget: int | None = None,
    rollouts: int,
    capability_bounds: bool = True,
    exact: bool = True,
    estimator: str = "exact",
) -> tuple[dict, list[dict]]:
    """Every invariant of a finished run directory; returns (summary, iteration lines)."""
    s = read_summary(run)
    config = yaml.safe_load((run / "config.yaml").read_text())
    validate(config, "config")
    names = [c["name"] for c in yaml.safe_load(config["layout"]["text"])["subsystems"]]
    check_summary_form(s, names)
    lines = read_iterations(run)
    state = read_state(run)
    assert state["status"] == s["status"] and state["iteration"] == s["iterations"]
    assert strip_times(state["history"]) == strip_times(lines)
    budget = budget if budget is not None else 12 * n_max
    delta = s["delta"]

    if s["iterations"] == 0:  # ended before any training: one record of the plan, iteration 0
        assert len(lines) == 1 and lines[0]["iteration"] == 0 and lines[0]["trained"] is None
        assert s["total_steps"] == 0
    else:
        assert [r["iteration"] for r in lines] == list(range(1, s["iterations"] + 1))
    assert config["loop"]["estimator"] == estimator
    if exact and estimator == "exact":
        assert s["confidence"] is None
    else:
        assert s["confidence"] == config["loop"]["confidence"]

    statistical = estimator == "rollouts"
    margin = config["loop"]["certify_margin"]
    prev = {
        n: {"lower_bound": 0.0, "capped": False, "steps": 0, "optimal": s["subsystems"][n].get("optimal")}
        for n in names
    }
    total, pending, attempts = 0, [], 0
    for r in lines:
        subs = r["subsystems"]
        assert list(subs) == names
        # Theorem 1: the exact composite success is at least the guaranteed success, on every line
        if exact:
            assert r["exact_success"] is not None
            assert r["exact_success"] >= r["guaranteed_success"] - TOL, r["iteration"]
        # the planned success is the HLM value of the planning values, the prediction that of point estimates
        cert = {n: certified(subs[n], capability_bounds) for n in names}
        assert r["planned_success"] == _approx(max(route_value(rt, cert) for rt in routes)), r["iteration"]
        passed = [a for a in r["certifications"] if a["passed"]]
        if not statistical:  # exact planning values: the planned success is the guarantee
            assert r["certifications"] == [] and r["guaranteed_success"] == r["planned_success"]
        else:  # only a passing certification attempt grants a guarantee: its value, recomputed from its counts
            for a in r["certifications"]:
                attempts += 1
                check_attempt(a, attempts, 1 - config["loop"]["confidence"], 1 - delta, routes)
            assert len(passed) <= 1 and (not passed or r["certifications"][-1] is passed[0])  # stops at a pass
            assert r["guaranteed_success"] == (passed[0]["value"] if passed else 0.0)
        point = {n: subs[n]["estimate"] for n in names}
        assert r["predicted_success"] == _approx(max(route_value(rt, point) for rt in routes)), r["iteration"]
        assert tuple(r["route"]) in routes or r["guaranteed_success"] == 0.0
        if exact and all(subs[n]["exact"] is not None for n in r["route"]) and r["route"]:
            assert r["exact_success"] == _approx(route_value(r["route"], {n: subs[n]["exact"] for n in r["route"]}))
        emp = r["empirical_success"]
        sparse = not statistical and config["loop"]["rollout_checks"] == "changes"
        k = lines.index(r)
        if sparse and emp is None:  # composite checks on the first and last line, where the route changes, at caps
            assert 0 < k < len(lines) - 1 and r["route"] == lines[k - 1]["route"], r["iteration"]
            assert not subs[r["trained"]]["capped"], r["iteration"]
        else:
            assert emp is not None, r["iteration"]
            assert emp["rollouts"] == rollouts and 0.0 <= emp["lower"] <= emp["mean"] <= emp["upper"] <= 1.0
        if sparse:  # no rollout estimate: the point estimate is the exact mean over entry states
            assert all(subs[n]["estimate"] == (subs[n]["exact_mean"] or 0.0) for n in names), r["iteration"]
        if r["trained"] is None:
            continue
        # requirements respect the bounds: p_c >= certified value, p_c <= value of capped ones, p_c <= sigma*
        req = r["requirements"]
        for n in names:
            lo = certified(prev[n], capability_bounds)
            assert req[n] >= lo - TOL, (r["iteration"], n)
            if prev[n]["capped"]:
                assert req[n] <= lo + TOL, (r["iteration"], n)
            if capability_bounds and prev[n]["optimal"] is not None:
                assert req[n] <= prev[n]["optimal"] + TOL, (r["iteration"], n)
        # the subsystem trained is an uncapped one with the largest gap (ties: the first in layout order)
        t = r["trained"]
        assert not prev[t]["capped"], f"capped subsystem {t} trained again at iteration {r['iteration']}"
        gaps = {n: req[n] - certified(prev[n], capability_bounds) for n in names if not prev[n]["capped"]}
        top = max(gaps, key=lambda n: (gaps[n], -names.index(n)))
        if gaps[top] <= 1e-12:  # every requirement met: only a failed attempt's short subsystem is trained
            assert statistical and pending and t == pending[0], (r["iteration"], gaps, pending)
        else:
            assert t == top, (r["iteration"], gaps)
        if t in pending:
            pending.remove(t)
        # steps: the trained subsystem gained exactly steps_trained, nobody else changed
        assert 0 < r["steps_trained"] <= n_train
        assert subs[t]["steps"] == prev[t]["steps"] + r["steps_trained"]
        for n in names:
            if n != t:
                assert subs[n]["steps"] == prev[n]["steps"] and subs[n]["lower_bound"] == prev[n]["lower_bound"]
            assert subs[n]["steps"] <= n_max + n_train, n
            assert subs[n]["capped"] == (subs[n]["steps"] >= n_max), n
        total += r["steps_trained"]
        assert r["total_steps"] == total <= budget
        if exact and estimator == "exact":
            assert subs[t]["lower_bound"] == subs[t]["exact"]
        else:  # the working value: the worst entry state's mean (<= the mean) minus the margin
            assert subs[t]["lower_bound"] <= max(0.0, subs[t]["estimate"] - margin) + TOL
        prev = subs
        for a in r["certifications"]:  # a failed attempt lowers its short subsystems' working values to their bounds
            if a["passed"]:
                continue
            gap = {n: a["subsystems"][n]["bound"] - a["requirements"][n] for n in a["route"]}
            short = sorted((n for n in a["route"] if gap[n] < 0), key=lambda n: gap[n])
            # an HLM verdict fails only with a subsystem below its requirement; an end-to-end one may not
            assert short or "end_to_end" in a, "a failed attempt has a subsystem below its requirement"
            short = short or [min(a["route"], key=lambda n: gap[n])]
            prev = {
                n: {**v, "lower_bound": min(v["lower_bound"], a["subsystems"][n]["bound"])} if n in short else v
                for n, v in prev.items()
            }
            pending = [n for n in short if not prev[n]["capped"]]
    assert s["total_steps"] == total <= budget
    # the summary repeats the last line
    last = lines[-1]
    for k in ("guaranteed_success", "planned_success", "predicted_success", "empirical_success", "exact_success"):
        assert s[k] == last[k], k
    assert s["path"] == last.get("guaranteed_route", last["route"])
    if statistical:
        assert s["certification"]["attempts"] == attempts
        all_attempts = [a for r in lines for a in r["certifications"]]
        assert s["certification"]["alpha_spent"] == _approx(sum(a["alpha"] for a in all_attempts))
        assert s["certification"]["alpha_spent"] <= 1 - config["loop"]["confidence"] + TOL
        assert s["certification"]["steps"] == sum(a["steps"] for a in all_attempts)
    else:
        assert s["certification"] is None and s["self_check"] is None
    for n in names:
        for k in ("estimate", "lower_bound", "steps", "capped"):
            assert s["subsystems"][n][k] == last["subsystems"][n][k], (n, k)
        assert s["subsystems"][n]["requirement"] == last["requirements"][n]
    if s["status"] in ("satisfied", "contradicted"):  # contradicted: reached 1 - delta, refuted by the rollouts
        assert s["guaranteed_success"] >= 1 - delta - TOL
        assert s["exact_success"] is None or s["exact_success"] >= 1 - delta - TOL
    else:
        assert s["guaranteed_success"] < 1 - delta + TOL
    if s["status"] == "budget_exhausted":
        assert s["total_steps"] == budget  # spent to the last step, not beyond
    # checkpoints: one policy file per trained subsystem, named by its steps
    files = sorted(f.name for f in (run / "policies").glob("*.npz"))
    assert files == sorted(
        f"{n}-{s['subsystems'][n]['steps']:010d}.npz" for n in names if s["subsystems"][n]["steps"] > 0
    )
    return s, lines


def _approx(x: float):
    """Equal within TOL: the same products, multiplied in another order."""
    return pytest.approx(x, abs=TOL)


# ---------------------------------------------------------------- PPO runs in subprocesses


@pytest.fixture(scope="session")
def jax_cache(request) -> dict:
    """Environment for `vcrl` subprocesses sharing one JAX compilation cache (kept in .pytest_cache).

    PPO compiles for 10-30 s per process on two cores; with the cache only the
    first process pays (the cache changes no result: the same executables are
    loaded instead of rebuilt; entries are keyed by the computation, so a change
    of the code only adds entries).
    """
    return {
        "JAX_COMPILATION_CACHE_DIR": str(
            request.config.cache.mkdir("jax-compilation-cache")
            if getattr(request.config, "cache", None) is not None  # absent under -p no:cacheprovider
            else request.getfixturevalue("tmp_path_factory").mktemp("jax-compilation-cache")
        ),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
        "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
    }
