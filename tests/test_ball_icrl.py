"""The continuous labyrinth in the ICRL loop: the MuJoCo backend, its statistics, a real run, the CLI.

Independent oracles: MuJoCo itself (stepped here with mj_step, one ball at a time), binomial coverage by
simulation for the stratified bound, and the real run directory a real `vcrl run` writes."""

from __future__ import annotations

import json
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from vcrl.backends.ball import BallBackend
from vcrl.envs.ball import load_ball, mjcf
from vcrl.envs.ball_sim import BallSim, Strata, features, judge, sample_entries
from vcrl.hlm import build_hlm
from vcrl.hlm.planning import MetaPolicy
from vcrl.verify.estimate import clopper_pearson_lower


def cp_lower(k: int, n: int, confidence: float) -> float:
    """The one-sided Clopper-Pearson lower bound, straight from the beta quantile (the oracle)."""
    from scipy.stats import beta

    return 0.0 if k == 0 else float(beta.ppf(1.0 - confidence, k, n - k + 1))


LAB = load_ball("labyrinth-continuous")


def test_batched_rollout_equals_mj_step_one_ball_at_a_time():
    sim = BallSim(LAB)
    rng = np.random.default_rng(0)
    pos, vel = sample_entries(rng, 16, LAB.points["p5_2"], 0.5, 0.5)
    act = rng.uniform(-1.5, 1.5, (16, 2))
    pos_k, vel_k = sim.advance(pos, vel, act)
    m = mujoco.MjModel.from_xml_string(mjcf(LAB))
    for i in range(16):
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:] = pos[i], vel[i]
        a = np.clip(act[i], -1, 1)
        d.ctrl[:] = a / max(1.0, float(np.linalg.norm(a)))  # the paper's action: the unit disc, times 1 N
        for k in range(LAB.physics.decision_steps):
            mujoco.mj_step(m, d)
            np.testing.assert_allclose(pos_k[i, k], d.qpos, atol=1e-12)
            np.testing.assert_allclose(vel_k[i, k], d.qvel, atol=1e-12)


def test_functional_env_agrees_with_the_numpy_semantics():
    import jax
    import jax.numpy as jnp

    from vcrl.envs.ball_jax import BallParams, BallState, functional_env

    reset, step, feats = functional_env(LAB)
    params = BallParams.of(LAB, "c0")
    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    state, obs = jax.vmap(reset, in_axes=(0, None))(keys, params)
    centre = np.asarray(LAB.points["start"])
    assert np.all(np.linalg.norm(np.asarray(state.pos) - centre, axis=1) <= LAB.entry.radius + 1e-5)
    action = jnp.asarray(np.random.default_rng(1).uniform(-1, 1, (8, 2)), jnp.float32)
    out = jax.vmap(step, in_axes=(0, 0, 0, None))(keys, state, action, params)
    pos_k, vel_k = BallSim(LAB).advance(np.asarray(state.pos), np.asarray(state.vel), np.asarray(action))
    np.testing.assert_allclose(np.asarray(out.state.pos), pos_k[:, -1], atol=1e-5)
    target = np.asarray(LAB.points["p3_5"])
    _, reward = judge(LAB, np.asarray(state.pos), np.asarray(state.vel), pos_k, vel_k, target)
    np.testing.assert_allclose(np.asarray(out.reward), reward, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out.obs), features(LAB, pos_k[:, -1], vel_k[:, -1], target), atol=1e-5)
    assert isinstance(out.state, BallState) and np.all(np.asarray(out.state.t) == 1)


def test_stratified_clopper_pearson_covers_the_mean_and_a_negative_control_fails():
    """Equal allocation over strata with different success probabilities: the pooled count is a sum of
    binomials; the CP bound at 0.9 must exceed the mean success at most 10% of the time (Hoeffding 1956).
    The negative control (a bound at confidence 0.5 claimed as 0.9) must fail coverage."""
    rng = np.random.default_rng(7)
    p = np.array([0.99, 0.95, 0.9, 0.999, 0.97, 0.93, 0.985, 0.96])  # per-stratum success
    per, runs = 40, 4000
    counts = rng.binomial(per, p, size=(runs, len(p))).sum(axis=1)
    n, truth = per * len(p), float(p.mean())
    miss = np.mean(clopper_pearson_lower(counts, np.full(runs, n), 0.9) > truth)
    miss_bad = np.mean(clopper_pearson_lower(counts, np.full(runs, n), 0.5) > truth)
    limit = 0.1 + 3 * np.sqrt(0.1 * 0.9 / runs)
    assert miss <= limit, miss
    assert miss_bad > limit, miss_bad  # the negative control: a bound without the claimed confidence


def test_strata_split_evenly_and_stay_in_the_entry_condition():
    rng = np.random.default_rng(0)
    strata = Strata(2, 4, 2)
    pos, vel = sample_entries(rng, 161, [3.0, -3.0], 0.5, 0.5, strata)
    assert np.all(np.linalg.norm(pos - [3.0, -3.0], axis=1) <= 0.5 + 1e-12)
    assert np.all(np.linalg.norm(vel, axis=1) <= 0.5 + 1e-12)
    ring = (np.linalg.norm(pos - [3.0, -3.0], axis=1) ** 2 / 0.25 >= 0.5).astype(int)
    sector = (np.mod(np.arctan2(pos[:, 1] + 3.0, pos[:, 0] - 3.0), 2 * np.pi) // (np.pi / 2)).astype(int)
    fast = (np.linalg.norm(vel, axis=1) >= 0.25).astype(int)
    cell = ring * 8 + sector * 2 + fast
    counts = np.bincount(cell, minlength=16)
    assert counts.min() == 161 // 16 and counts.max() == 161 // 16 + 1


def _route_policy(hlm, route):
    """The meta-policy that runs the route's subsystem wherever the HLM offers it (edges state, subsystem, next)."""
    rows: list[dict] = [{} for _ in range(hlm.n_states)]
    for s, k, _ in hlm.edges():
        if hlm.names[k] in route:
            rows[s] = {k: 1.0}
    return MetaPolicy(rows)


def test_untrained_composite_fails_and_estimates_are_seeded():
    be = BallBackend(LAB)
    est = be.estimate("c0", None, 32, 0.9, seed=5)
    again = be.estimate("c0", None, 32, 0.9, seed=5)
    assert est == again  # the same seed, the same rollouts
    assert est.rollouts == 32 and est.lower_bound <= est.mean  # 32: two draws in each of the 16 strata
    hlm = build_hlm(LAB.spec())
    comp = be.composite_rollouts(hlm, _route_policy(hlm, ["c0", "c4", "c5", "c9"]), {}, 16, seed=1)
    assert comp.rollouts == 16 and comp.successes == 0 and comp.steps > 0
    # the bound is Clopper-Pearson on the pooled count of the stratified draws
    assert est.lower_bound == pytest.approx(cp_lower(sum(est.successes), est.rollouts, 0.9))


def _vcrl(*args: str, timeout: float = 600):
    return subprocess.run([sys.executable, "-m", "vcrl", *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize(
    "edit, needle",
    [
        ("physics: {radius: -0.1}", "radius must be a positive number"),
        ("physics: {force: 0}", "force must be a positive number"),
        ("physics: {cell: 0.5}", "as wide as a corridor"),
        ("entry: {radius: 1.2}", "overlaps a wall"),
        ("entry: {radius: 0.3}", "not composable"),
        ("physics: {mass: 1, colour: red}", "unknown physics key"),
    ],
)
def test_bad_ball_files_exit_2_with_one_line_and_no_run_directory(tmp_path, edit, needle):
    f = tmp_path / "ball.yaml"
    f.write_text(f"name: bad\nlayout: labyrinth\n{edit}\n")
    out = tmp_path / "run"
    r = _vcrl("run", str(f), "--out", str(out), timeout=120)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert "Traceback" not in r.stderr and not out.exists()


def test_a_trainer_other_than_ppo_is_refused(tmp_path):
    r = _vcrl("run", "labyrinth-continuous", "--trainer", "sb3:PPO", "--out", str(tmp_path / "r"), timeout=120)
    assert r.returncode == 2 and "JAX PPO on MuJoCo" in r.stderr and not (tmp_path / "r").exists()


def test_a_real_short_run_reports_and_resumes_after_sigkill_to_the_same_summary(tmp_path):
    """A real run (no mocks): train a little, certify nothing, record trajectories and a report.  The same run
    killed (SIGKILL) after its first iteration and resumed ends with the same summary (JAX PPO, MuJoCo and
    the rollouts are all seeded)."""
    import os
    import signal
    import time

    cfg = tmp_path / "config.yaml"
    cfg.write_text("loop: {n_train: 4096, budget: 12288, estimate_rollouts: 16, rollouts: 16}\n")
    out = tmp_path / "run"
    args = ["run", "labyrinth-continuous", "--config", str(cfg), "--seed", "2", "--json"]
    r = _vcrl(*args, "--out", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads(r.stdout)
    assert summary["status"] == "budget_exhausted" and summary["total_steps"] == 12288
    assert summary["guaranteed_success"] < 0.95  # nothing is certified from 12k steps
    traj = json.loads((out / "trajectories.json").read_text())
    assert len(traj["episodes"]) > 0 and all(ep["segments"] for ep in traj["episodes"])
    page = (out / "report.html").read_text()
    assert "What is certified" in page and "no Lipschitz argument" in page and "Trajectories" in page

    killed = tmp_path / "killed"
    cmd = [sys.executable, "-m", "vcrl", *args, "--out", str(killed), "--no-report"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=os.environ)
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline:
            p = killed / "iterations.jsonl"
            if p.exists() and p.read_text().strip():
                break
            assert proc.poll() is None, "the run ended before it could be killed"
            time.sleep(0.05)
        else:
            raise AssertionError("the run did not finish its first iteration in time")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    r = _vcrl("run", "--resume", str(killed), "--json", "--no-report")
    assert r.returncode == 0, r.stderr[-2000:]
    resumed = json.loads(r.stdout)
    for key in ("status", "total_steps", "guaranteed_success", "predicted_success", "path", "subsystems"):
        assert resumed[key] == summary[key], key


def test_monolithic_baseline_on_the_continuous_labyrinth(tmp_path):
    """A real monolithic run (a few thousand steps): its bound is Clopper-Pearson on fresh rollouts of the final
    policy, at the loop's confidence, and it is not satisfied."""
    cfg = tmp_path / "config.yaml"
    cfg.write_text("loop: {rollouts: 8, estimate_rollouts: 16}\n")
    r = _vcrl("baseline", "monolithic", "labyrinth-continuous", "--max-steps", "4096", "--config", str(cfg), "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    assert out["status"] == "budget_exhausted" and out["total_steps"] == 4096 and out["exact_success"] is None
    assert out["rollouts"] == 16 and out["confidence"] == 0.95
    k = round(out["estimate"] * 16)
    assert out["guaranteed_success"] == pytest.approx(cp_lower(k, 16, 0.95))
    assert len(out["curve"]) == 1


def test_a_certify_margin_that_leaves_no_route_plannable_is_refused(tmp_path):
    """0.985^4 = 0.941 < 0.95 on the shortest route (four subsystems): such a run would train until its budget."""
    cfg = tmp_path / "config.yaml"
    cfg.write_text("loop: {certify_margin: 0.015}\n")
    r = _vcrl("run", "labyrinth-continuous", "--config", str(cfg), "--out", str(tmp_path / "r"), timeout=120)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "4 subsystems (0.9413 < 0.95)" in lines[0], r.stderr
    assert "below 0.01274" in lines[0] and not (tmp_path / "r").exists()


def test_a_meta_policy_that_stops_gives_failed_episodes_the_report_draws(tmp_path):
    from vcrl.report.ball import trajectory_figure

    be = BallBackend(LAB)
    hlm = build_hlm(LAB.spec())
    stop = MetaPolicy([{} for _ in range(hlm.n_states)])
    assert be.composite_rollouts(hlm, stop, {}, 4, seed=0).successes == 0
    episodes = be.trajectories(hlm, stop, {}, 3, seed=0)
    assert [ep["outcome"] for ep in episodes] == ["stopped"] * 3
    partial = be.trajectories(hlm, _route_policy(hlm, ["c0"]), {}, 2, seed=0)  # c0 runs, then nothing is chosen
    assert all(ep["segments"][0]["subsystem"] == "c0" for ep in partial)
    assert trajectory_figure(LAB, episodes + partial, tmp_path / "t.png").stat().st_size > 0
