"""The ICRL loop end to end with the `optimal` trainer (value iteration, no compile): real runs, no mocks.

Covers the loop's logic on the labyrinth and on small layout files: every
invariant of iterations.jsonl (selection rule, caps, steps, budget, Theorem 1),
same seed same run, budget_exhausted, infeasible with its reason (from the
start under capability bounds, and after capping without them), and resuming
after SIGKILL at random moments.
"""

from __future__ import annotations

import json
import math
import random
import signal
import subprocess
import time

import pytest
from test_icrl_common import (
    DATA,
    LABYRINTH,
    REPO,
    ROUTES,
    TWO_ROOMS,
    assert_same_run,
    check_run,
    cli_env,
    layout_variant,
    main_inprocess,
    read_iterations,
    read_summary,
    run_vcrl,
    strip_times,
    vcrl_cmd,
    write_yaml,
)

LEFT, RIGHT = ROUTES["labyrinth"]


def run_optimal(tmp_path, layout, name, *extra, config: dict | None = None) -> tuple[dict, object]:
    """`vcrl run LAYOUT --trainer optimal --json --no-report` in this process; (summary, run dir)."""
    out = tmp_path / name
    args = ["run", layout, "--trainer", "optimal", "--out", out, "--json", "--no-report", *extra]
    if config is not None:
        args += ["--config", write_yaml(tmp_path / f"{name}-config.yaml", config)]
    rc, stdout, stderr = main_inprocess(*args)
    assert rc == 0, stderr
    summary = json.loads(stdout)
    assert summary == read_summary(out)
    return summary, out


PAPER = {"loop": {"schedule": "paper", "rollout_checks": "every"}}  # Algorithm 1 with the paper's rollouts


@pytest.fixture(scope="module")
def labyrinth_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("lab-optimal")
    return run_optimal(tmp, "labyrinth", "seed0", config=PAPER)


# ---------------------------------------------------------------- the labyrinth, paper settings (Algorithm 1)


def test_labyrinth_optimal_invariants(labyrinth_run):
    s, run = labyrinth_run
    s, lines = check_run(run, routes=ROUTES["labyrinth"], n_train=50_000, n_max=500_000, rollouts=300)
    assert s["status"] == "satisfied" and s["seed"] == 0 and s["delta"] == 0.05
    assert s["confidence"] is None  # exact estimator: the guarantee is exact
    # the first plan is the left route (as in the paper)
    assert lines[0]["planned_route"] == list(LEFT)
    c4 = s["subsystems"]["c4"]
    # The oracle is deterministic, so the run has one story.  Its c4 policy is stationary (greedy with T_c
    # steps to go) and cannot match sigma*_c4 = 0.9877, which needs the steps left: it gets 0.9755, below the
    # first requirement 0.95 ** (1/4) = 0.98726.  But the left route's other subsystems are near 1, so the
    # product of the four exact values clears 0.95 and the left route is satisfied without a refinement.
    assert lines[0]["requirements"]["c4"] == pytest.approx(0.95**0.25, abs=1e-9)
    assert c4["exact"] < 0.95**0.25 < c4["optimal"] and not c4["capped"]
    left_exact = [s["subsystems"][n]["exact"] for n in LEFT]
    assert math.prod(left_exact) >= 0.95
    assert s["path"] == list(LEFT) and all(r["planned_route"] == list(LEFT) for r in lines)
    assert [r["trained"] for r in lines] == list(LEFT)  # one N_train each, in order of the largest gap
    assert s["guaranteed_success"] >= 0.95 and s["exact_success"] >= s["guaranteed_success"] - 1e-9
    # capability bounds are inf over I_c of sigma*_c: Storm computes them independently, Pmax=? [F<=T_c "exit_c"]
    # on the PRISM export of the layout's tabular model (c0 0.9973, c4 0.9877, c5 0.9939, the others 1 to 1e-6)
    from conftest import storm_caps

    opt = {n: v["optimal"] for n, v in s["subsystems"].items()}
    storm = storm_caps("labyrinth")
    assert set(opt) == set(storm)
    for n, cap in storm.items():
        assert opt[n] == pytest.approx(cap, abs=1e-9), n
    assert (round(storm["c0"], 4), round(storm["c4"], 4), round(storm["c5"], 4)) == (0.9973, 0.9877, 0.9939)
    for n, v in s["subsystems"].items():
        if v["exact"] is not None:
            assert v["exact"] <= v["optimal"] + 1e-9, n  # no policy beats sigma*
            assert v["optimality_ratio"] == pytest.approx(v["exact"] / v["optimal"])
    # the dead-end room (c2 leads to the c6/c7 cycle) is never trained: it cannot reach the goal
    assert all(s["subsystems"][n]["steps"] == 0 for n in ("c2", "c6", "c7"))


def test_same_seed_same_run_and_other_seed(labyrinth_run, tmp_path):
    s0, run0 = labyrinth_run
    again, run_again = run_optimal(tmp_path, "labyrinth", "seed0-again", config=PAPER)
    assert strip_times(again) == strip_times(s0)
    assert_same_run(run0, run_again)
    s1, _ = run_optimal(tmp_path, "labyrinth", "seed1", "--seed", "1", config=PAPER)
    assert s1["seed"] == 1
    # the oracle's training ignores the seed; the rollouts of the estimates do not
    assert [v["estimate"] for v in s1["subsystems"].values()] != [v["estimate"] for v in s0["subsystems"].values()]


def test_rollout_estimator_certifies_with_confidence(tmp_path):
    """estimator: rollouts plans with working values and ends satisfied only by a certification attempt on fresh
    rollouts; the summary states its confidence, and the certified bounds sit below the exact values."""
    s, run = run_optimal(tmp_path, TWO_ROOMS, "cp", config={"loop": {"estimator": "rollouts", "n_train": 10_000}})
    s, lines = check_run(
        run, routes=ROUTES["two-rooms"], n_train=10_000, n_max=500_000, rollouts=300, estimator="rollouts"
    )
    assert s["status"] == "satisfied" and s["confidence"] == 0.95
    assert s["reason"].startswith("certified on fresh rollouts at attempt ")
    attempt = lines[-1]["certifications"][-1]
    assert attempt["passed"] and s["guaranteed_success"] == attempt["value"] and s["path"] == attempt["route"]
    for n in s["path"]:
        v = s["subsystems"][n]
        # the working value is the rollout mean less the margin, never above the mean
        assert v["lower_bound"] <= v["estimate"] - 0.005 + 1e-12
        # the certified bound of a near-deterministic policy lies below its exact value (the self-check)
        c = attempt["subsystems"][n]
        assert c["bound"] <= c["exact"] and not c["violated"]
    assert s["guaranteed_success"] < s["exact_success"]
    assert s["self_check"] == {
        "bounds": sum(len(a["route"]) for r in lines for a in r["certifications"]),
        "violations": 0,
    }


# ---------------------------------------------------------------- budget


@pytest.mark.parametrize(("budget", "last_chunk", "iterations"), [(120_000, 20_000, 3), (30_000, 30_000, 1)])
def test_budget_exhausted(tmp_path, budget, last_chunk, iterations):
    s, run = run_optimal(tmp_path, "labyrinth", "budget", config={"loop": {"budget": budget}})
    s, lines = check_run(run, routes=ROUTES["labyrinth"], n_train=50_000, n_max=500_000, budget=budget, rollouts=300)
    assert s["status"] == "budget_exhausted"
    assert str(budget) in s["reason"]
    assert s["total_steps"] == budget and s["iterations"] == iterations
    assert lines[-1]["steps_trained"] == last_chunk  # the last chunk is cut to what the budget leaves


# ---------------------------------------------------------------- infeasible


def test_infeasible_from_the_start_tight_horizons(tmp_path):
    """Horizons too short for the slip: sigma* caps forbid 1 - delta on both routes, nothing is trained."""
    s, run = run_optimal(tmp_path, DATA / "two-rooms-tight.yaml", "tight")
    s, lines = check_run(run, routes=ROUTES["two-rooms"], n_train=50_000, n_max=500_000, rollouts=300)
    assert s["status"] == "infeasible" and s["iterations"] == 0 and s["total_steps"] == 0
    reason = s["reason"]
    # each route's cap is the product of its sigma* caps, here from Storm on the layout's PRISM export
    # (a-b 0.53464, c-d 0.48163, as quoted in two-rooms-tight.yaml)
    import re

    from conftest import storm_caps

    storm = storm_caps(DATA / "two-rooms-tight.yaml")
    ab, cd = storm["a"] * storm["b"], storm["c"] * storm["d"]
    assert (round(ab, 5), round(cd, 5)) == (0.53464, 0.48163)
    # only sigma* caps block: the verdict may claim impossibility within the horizons
    assert reason.startswith("infeasible: no policy can reach 1 - delta within the horizons on the tabular model: ")
    best = re.search(r": at most ([0-9.e+-]+) < ", reason)
    assert best and float(best.group(1)) == pytest.approx(max(ab, cd), abs=1e-9), reason
    # the blocking subsystems of each route are named
    routes = dict(re.findall(r"(a-b|c-d) at most ([0-9.e+-]+)", reason))
    assert float(routes["a-b"]) == pytest.approx(ab, abs=1e-9) and float(routes["c-d"]) == pytest.approx(cd, abs=1e-9)
    for n in "abcd":
        assert f"{n} (sigma* cap: no policy does better than {storm[n]:.6g} within T_c from any entry state)" in reason
    assert "capped by a (" in reason and "capped by c (" in reason and "budget cap" not in reason
    opt = {n: v["optimal"] for n, v in s["subsystems"].items()}
    assert opt["a"] * opt["b"] == pytest.approx(ab, abs=1e-9) and opt["c"] * opt["d"] == pytest.approx(cd, abs=1e-9)
    assert all(v["requirement"] is None for v in s["subsystems"].values())
    assert not list((run / "policies").glob("*.npz"))


def test_infeasible_tiny_delta_names_blocking_subsystems(tmp_path):
    """delta = 1e-6 on the small layout: both routes' sigma* products fall short."""
    s, run = run_optimal(tmp_path, TWO_ROOMS, "tiny-delta", "--delta", "1e-6")
    check_run(run, routes=ROUTES["two-rooms"], n_train=50_000, n_max=500_000, rollouts=300)
    assert s["status"] == "infeasible" and s["total_steps"] == 0 and s["delta"] == 1e-6
    assert "< 0.999999" in s["reason"] and "capped by " in s["reason"] and "sigma* cap" in s["reason"]


@pytest.mark.parametrize("bounds", [True, False])
def test_infeasible_left_route_with_and_without_capability_bounds(tmp_path, bounds):
    """The labyrinth's left route alone with delta = 0.01: sigma* allows at most about 0.979 < 0.99.

    With capability bounds ICRL knows it at once and trains nothing; without them it
    asks for the impossible, trains the route's subsystems until they are capped
    (N_max), and only then ends infeasible, naming the capped subsystems.
    """
    lay = layout_variant(tmp_path, LABYRINTH, "labyrinth-left", keep=LEFT)
    loop = {"n_train": 50_000, "n_max": 100_000, "capability_bounds": bounds, "rollouts": 100, "estimate_rollouts": 100}
    s, run = run_optimal(tmp_path, lay, "left", "--delta", "0.01", config={"loop": loop})
    s, lines = check_run(
        run, routes=ROUTES["labyrinth-left"], n_train=50_000, n_max=100_000, rollouts=100, capability_bounds=bounds
    )
    assert s["status"] == "infeasible"
    assert "c0-c4-c5-c9 at most" in s["reason"]
    if bounds:  # sigma* alone forbids 1 - delta: impossible within the horizons, and said so
        assert s["iterations"] == 0 and s["total_steps"] == 0
        assert s["reason"].startswith("infeasible: no policy can reach")
        assert "capped by c0 (sigma* cap" in s["reason"] and "c9 (" not in s["reason"]  # c9's sigma* is 1
    else:  # budget caps from N_max: not certifiable, which claims no impossibility
        assert s["iterations"] > 0
        capped = [n for n, v in s["subsystems"].items() if v["capped"]]
        assert capped and all(s["subsystems"][n]["steps"] == 100_000 for n in capped)
        assert s["reason"].startswith("not certifiable under the caps: ")
        assert "no policy" not in s["reason"] and "sigma*" not in s["reason"]
        for n in capped:
            assert (
                f"{n} (budget cap: exact {s['subsystems'][n]['lower_bound']:.6g}, not certifiable after 100000 steps)"
                in s["reason"]
            )
        assert all(v["optimal"] is None for v in s["subsystems"].values())


# ---------------------------------------------------------------- resume after SIGKILL at random moments


def test_resume_after_random_sigkills_equals_uninterrupted(labyrinth_run, tmp_path):
    _, reference = labyrinth_run
    out = tmp_path / "killed"
    rng = random.Random(20240605)
    env = cli_env()
    kills = 0
    config = write_yaml(tmp_path / "paper.yaml", PAPER)  # the reference's configuration
    args = ["run", "labyrinth", "--trainer", "optimal", "--out", out, "--no-report", "--config", config]
    for attempt in range(3):
        proc = subprocess.Popen(vcrl_cmd(*args), cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        # wait until the run directory exists (after imports), then kill at a random moment of the loop
        deadline = time.monotonic() + 60
        while not (out / "config.yaml").exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(rng.uniform(0.0, 0.5))  # the oracle's whole loop takes about a second
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            kills += 1
        proc.wait(timeout=60)
        err = proc.stderr.read().decode()
        proc.stderr.close()
        assert proc.returncode in (0, -signal.SIGKILL), err
        # whatever the moment, the directory holds a consistent last complete iteration
        if (out / "state.json").exists():
            state = json.loads((out / "state.json").read_text())
            # iterations.jsonl is derived from state.json and written after it: a kill between the two writes of
            # the first checkpoint leaves none yet (a resume rewrites it)
            lines = read_iterations(out) if (out / "iterations.jsonl").exists() else []
            assert len(lines) in (state["iteration"], state["iteration"] - 1)
            assert [r["iteration"] for r in lines] == list(range(1, len(lines) + 1))
        args = ["run", "--resume", out, "--no-report"]
        if proc.returncode == 0:
            break
    r = run_vcrl(*args)
    assert r.returncode == 0, r.stderr
    assert kills >= 1
    assert_same_run(reference, out)
