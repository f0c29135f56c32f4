"""ICRL with PPO, end to end on a small layout file (tests/data/two-rooms.yaml): real runs in subprocesses.

One uninterrupted run B and one run A killed with SIGKILL after two complete
iterations, then resumed; B is also verified, reported and checked for every
invariant of the loop (summary form, Theorem 1 on every iteration, caps,
steps, budget).  A run C with a smaller N_max ends honestly infeasible after
a refinement.  The monolithic baseline runs on the same layout.
"""

from __future__ import annotations

import json
import signal
import subprocess
import time
from types import SimpleNamespace

import pytest
import yaml
from test_icrl_common import (
    REPO,
    ROUTES,
    TWO_ROOMS,
    assert_same_run,
    check_run,
    cli_env,
    jax_cache,  # noqa: F401  (fixture)
    read_iterations,
    read_summary,
    run_vcrl,
    strip_times,
    vcrl_cmd,
    write_yaml,
)

# Small: 5 PPO rollouts of 512 steps per iteration, capped after 3 iterations, delta 0.03.  Measured on seed 0:
# 5 iterations, 12,800 steps, all on the left route a-b: a capped at exact 0.9976, b 0.9938, guaranteed 0.9914.
LOOP = {"n_train": 2560, "n_max": 7680, "rollouts": 100, "estimate_rollouts": 100}
DELTA = "0.03"
KILL_AFTER = 2
# Capped after 2 iterations.  Measured on seed 0: a caps at 0.9627 < 0.97, so the plan moves to the right
# route c-d; c caps at 0.0016 after 5,120 steps, and the run ends infeasible after 6 iterations.
LOOP_C = {**LOOP, "n_max": 5120}


@pytest.fixture(scope="module")
def runs(tmp_path_factory, jax_cache):  # noqa: F811
    tmp = tmp_path_factory.mktemp("ppo")
    cfg = write_yaml(tmp / "config.yaml", {"loop": LOOP})
    b = tmp / "B"
    rb = run_vcrl("run", TWO_ROOMS, "--config", cfg, "--delta", DELTA, "--out", b, "--json", env=jax_cache)
    assert rb.returncode == 0, rb.stderr

    a = tmp / "A"
    proc = subprocess.Popen(
        vcrl_cmd("run", TWO_ROOMS, "--config", cfg, "--delta", DELTA, "--out", a, "--json", "--no-report"),
        cwd=REPO,
        env=cli_env(jax_cache),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 240
    killed_at = None
    while proc.poll() is None and time.monotonic() < deadline:
        p = a / "iterations.jsonl"
        if p.exists() and len(p.read_text().splitlines()) >= KILL_AFTER:
            proc.send_signal(signal.SIGKILL)
            killed_at = len(read_iterations(a))
            break
        time.sleep(0.005)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, f"run A was not killed mid-run (exit {proc.returncode})"
    assert not (a / "summary.json").exists()
    ra = run_vcrl("run", "--resume", a, "--json", "--no-report", env=jax_cache)
    assert ra.returncode == 0, ra.stderr
    return SimpleNamespace(tmp=tmp, config=cfg, a=a, b=b, ra=ra, rb=rb, killed_at=killed_at)


def test_end_to_end_satisfied(runs):
    s, lines = check_run(
        runs.b, routes=ROUTES["two-rooms"], rollouts=LOOP["rollouts"], n_train=LOOP["n_train"], n_max=LOOP["n_max"]
    )
    assert s["status"] == "satisfied", s["reason"]
    assert s["seed"] == 0 and s["delta"] == 0.03 and s["confidence"] is None
    assert tuple(s["path"]) in ROUTES["two-rooms"]
    assert s["guaranteed_success"] >= 0.97 and s["exact_success"] >= s["guaranteed_success"] - 1e-9
    assert s["iterations"] >= 3 and s["total_steps"] == sum(r["steps_trained"] for r in lines)
    assert s["estimation_steps"] > 0 and s["wall_time_s"] > 0
    # PPO trains whole rollouts of 8 x 64 = 512 steps
    assert all(r["steps_trained"] % 512 == 0 for r in lines)
    # the optimality ratio sigma / sigma* of every trained subsystem; none for the untrained ones
    trained = [n for n, v in s["subsystems"].items() if v["steps"]]
    assert set(trained) >= set(s["path"])
    for n, v in s["subsystems"].items():
        if n in trained:
            assert v["exact"] <= v["optimal"] + 1e-9
            assert v["optimality_ratio"] == pytest.approx(v["exact"] / v["optimal"], rel=1e-12)
        else:
            assert v["exact"] is None and v["optimality_ratio"] is None
    config = yaml.safe_load((runs.b / "config.yaml").read_text())
    assert config["trainer"] == "ppo" and config["loop"]["n_train"] == LOOP["n_train"] and config["loop"]["seed"] == 0
    assert config["layout"]["text"] == TWO_ROOMS.read_text() and config["versions"]["jax"]


def test_json_stdout_is_the_summary_and_progress_goes_to_stderr(runs):
    out = json.loads(runs.rb.stdout)  # the whole of stdout is one JSON object
    assert isinstance(out, dict) and out == read_summary(runs.b)
    assert runs.rb.stdout.lstrip().startswith("{") and runs.rb.stdout.rstrip().endswith("}")
    assert "iteration" not in runs.rb.stdout.replace('"iterations"', "")
    err = runs.rb.stderr
    assert "vcrl run: two-rooms, seed 0, trainer ppo" in err
    assert "iteration   1" in err and "guaranteed" in err and "steps/s" in err


def test_resume_after_sigkill_equals_uninterrupted(runs):
    b_lines = read_iterations(runs.b)
    assert KILL_AFTER <= runs.killed_at < len(b_lines)  # killed mid-run, the resume did the rest
    assert_same_run(runs.a, runs.b)
    assert strip_times(json.loads(runs.ra.stdout)) == strip_times(json.loads(runs.rb.stdout))


def test_verify_finished_run(runs, jax_cache):  # noqa: F811
    r = run_vcrl("verify", runs.b, "--json", env=jax_cache)
    assert r.returncode == 0, r.stderr
    v = json.loads(r.stdout)
    s = read_summary(runs.b)
    assert v["theorem1_holds"] is True
    assert v["route"] == s["path"]
    assert v["guaranteed_success"] == pytest.approx(s["guaranteed_success"], abs=1e-9)
    assert v["exact_success"] == pytest.approx(s["exact_success"], abs=1e-9)
    assert v["exact_success"] >= v["guaranteed_success"] - 1e-9
    for n, sub in v["subsystems"].items():
        assert sub["trained"] == (s["subsystems"][n]["steps"] > 0)
        assert sub["steps"] == s["subsystems"][n]["steps"]
        if sub["trained"]:  # the saved policy is the one the loop verified
            assert sub["exact"] == pytest.approx(sub["recorded_exact"], abs=1e-9)
        else:  # never trained, never estimated: nothing recorded to compare with
            assert sub["recorded_exact"] is None and sub["steps"] == 0
        assert sub["rollouts"] == LOOP["estimate_rollouts"]
    # verification trains nothing and changes nothing
    assert read_summary(runs.b) == s


def test_main_job_writes_the_report(runs):
    html = (runs.b / "report.html").read_text()
    assert "data:image/png;base64," in html
    for name in ("success", "schedule", "route"):
        assert (runs.b / "plots" / f"{name}.png").stat().st_size > 0
        assert (runs.b / "plots" / f"{name}.svg").stat().st_size > 0
    assert not (runs.a / "report.html").exists()  # --no-report


def test_baseline_monolithic_summary_form(runs, jax_cache):  # noqa: F811
    cfg = write_yaml(runs.tmp / "mono.yaml", {"loop": {"n_train": 1024}})
    r = run_vcrl("baseline", "monolithic", TWO_ROOMS, "--max-steps", "2048", "--config", cfg, "--json", env=jax_cache)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert {
        "status",
        "seed",
        "total_steps",
        "wall_time_s",
        "delta",
        "exact_success",
        "guaranteed_success",
        "confidence",
    } <= set(out)
    assert out["seed"] == 0 and out["delta"] == 0.1 and out["confidence"] is None
    assert out["total_steps"] == 2048  # two chunks of N_train = 1024 (whole PPO rollouts)
    curve = out["curve"]
    assert [c[0] for c in curve] == [1024, 2048]
    # the success at each check, recomputed without the baseline's code: the same PPO trained here in the
    # same chunks, its task policy verified by dynamic programming written in the tests
    expected = monolithic_reference(TWO_ROOMS, (1024, 1024), seed=0)
    assert [c[1] for c in curve] == pytest.approx(expected, abs=1e-9)
    assert out["exact_success"] == curve[-1][1]  # the last check is the reported success
    assert out["guaranteed_success"] == pytest.approx(expected[-1], abs=1e-9)  # exact: its own certificate
    # the stopping rule against the curve: it went on past the first check, so that one was below 1 - delta
    assert expected[0] < 1 - out["delta"]
    assert out["status"] == ("satisfied" if expected[-1] >= 1 - out["delta"] else "budget_exhausted")
    assert "monolithic PPO" in r.stderr


def monolithic_reference(layout_path, chunks, seed: int) -> list[float]:
    """Exact task success after each chunk of PPO training (paper defaults, index input, as the baseline's).

    Built from vcrl.learn.ppo and the JAX environment directly; the task success of each policy
    table is reach_oracle's dynamic programming, not vcrl.verify.
    """
    import jax.numpy as jnp
    from reach_oracle import task_success

    from vcrl.envs import jax_env as je
    from vcrl.envs.layout import load_layout
    from vcrl.learn.ppo import PPO, FunctionalEnv, PPOConfig

    lay = load_layout(layout_path)
    n_states = len(lay.states)
    start = lambda row, p: je.EnvState(row[0], row[1], row[2], jnp.zeros((), jnp.int32))
    algo = PPO(FunctionalEnv(je.reset, je.step, je.state_index, start, n_actions=3, n_categories=n_states), PPOConfig())
    params = je.make_params(lay, None)  # task mode: the initial state to the target, the task horizon
    state, out = algo.init(params, seed), []
    for n in chunks:
        state = algo.train(state, params, n)
        out.append(task_success(lay, algo.action_probs(state.params, jnp.arange(n_states, dtype=jnp.int32))))
    return out


def test_honest_infeasible_after_refinement(runs, jax_cache):  # noqa: F811
    cfg = write_yaml(runs.tmp / "c.yaml", {"loop": LOOP_C})
    c = runs.tmp / "C"
    r = run_vcrl(
        "run", TWO_ROOMS, "--config", cfg, "--delta", DELTA, "--out", c, "--json", "--no-report", env=jax_cache
    )
    assert r.returncode == 0, r.stderr
    s, lines = check_run(
        c, routes=ROUTES["two-rooms"], rollouts=LOOP["rollouts"], n_train=LOOP["n_train"], n_max=LOOP_C["n_max"]
    )
    assert s["status"] == "infeasible", s["reason"]
    reason = s["reason"]
    # budget caps are involved: the verdict is "not certifiable", not a claim of impossibility
    assert reason.startswith("not certifiable under the caps: at most ") and "< 0.97" in reason
    assert "a-b at most" in reason and "c-d at most" in reason and "no policy can reach" not in reason
    capped = [n for n, v in s["subsystems"].items() if v["capped"]]
    for n in capped:
        v = s["subsystems"][n]
        if f"{n} (" in reason:  # a blocking capped subsystem is named as a budget cap, with its steps
            assert f"{n} (budget cap: exact {v['lower_bound']:.6g}, not certifiable after {v['steps']} steps)" in reason
    assert any(f"{n} (budget cap" in reason for n in capped)
    # every route is blocked by a subsystem capped below what the route needs
    for route in ROUTES["two-rooms"]:
        assert any(s["subsystems"][n]["capped"] for n in route), route
    # the plan was refined: it moved from a-b to c-d once a was capped
    planned = [tuple(x["planned_route"]) for x in lines]
    assert planned[0] == ("a", "b") and ("c", "d") in planned
    first_cd = planned.index(("c", "d"))
    assert lines[first_cd - 1]["subsystems"]["a"]["capped"]
