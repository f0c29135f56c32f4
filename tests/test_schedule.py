"""Training schedules (vcrl.icrl.schedule): soft caps by hand, the fallback to the hard caps, configuration errors,
and `schedule: paper` reproducing Algorithm 1's committed seed-0 run step for step.

Oracles: sigma* by value iteration (vcrl.verify, itself checked against stormpy elsewhere) and arithmetic for the
soft caps; the committed record `benchmarks/results/labyrinth-seed0-paper/iterations.jsonl` (written by
`benchmarks/bench_icrl.py --seeds 0 --keep`, before schedules existed) for the paper schedule."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from test_cli_run import assert_one_line_error
from test_icrl_common import main_inprocess, record_tolerance

from vcrl.backends import LabyrinthBackend
from vcrl.icrl import ICRL, ICRLConfig, planning_spec
from vcrl.icrl.schedule import cheapest_route, soft_spec, stalled, trainings_to_close
from vcrl.icrl.state import SubsystemRecord
from vcrl.properties import Reach

REPO = Path(__file__).resolve().parent.parent
SEED0 = REPO / "benchmarks" / "results" / "labyrinth-seed0-paper"
LEFT = ["c0", "c4", "c5", "c9"]
RIGHT = ["c1", "c3", "c8", "c10", "c11"]


@cache
def backend() -> LabyrinthBackend:
    return LabyrinthBackend("labyrinth", trainer="optimal")


def loop(schedule: str, **extra) -> ICRL:
    return ICRL(backend(), ICRLConfig(schedule=schedule, **extra), None)


def test_stalled_compares_the_last_trainings():
    assert not stalled(SubsystemRecord(curve=[0.0, 0.0]), 2, 0.01)  # one training only
    assert stalled(SubsystemRecord(curve=[0.0, 0.0, 0.005]), 2, 0.01)
    assert not stalled(SubsystemRecord(curve=[0.0, 0.0, 0.02]), 2, 0.01)
    assert not stalled(SubsystemRecord(curve=[0.5, 1.0, 1.0]), 1, 0.01)  # at 1 nothing is left to gain
    assert not stalled(SubsystemRecord(curve=[0.0, 0.0, 0.0], capped=True), 2, 0.01)  # capped: a hard cap already


def test_headroom_caps_by_hand_and_the_first_plan_avoids_c4():
    lp = loop("headroom", headroom=2.0)
    state = lp.initial_state()
    spec = planning_spec(lp.spec, state)
    soft = soft_spec(spec, state, "headroom", 2.0, 2, 0.01, Reach.from_delta(0.05))
    for c in soft.subsystems:
        sigma = state.subsystems[c.name].optimal
        assert sigma is not None
        assert c.upper_bound == pytest.approx(max(0.0, 1.0 - 3.0 * (1.0 - sigma)), abs=1e-15)
    assert state.subsystems["c4"].optimal < 0.99 and soft.subsystem("c4").upper_bound < 0.97
    paper, soft_used = loop("paper")._decompose(spec, state)
    assert not soft_used and list(paper.path) == LEFT  # Algorithm 1's first plan
    dec, soft_used = lp._decompose(spec, state)
    assert soft_used and list(dec.path) == RIGHT


def test_a_stalled_subsystem_is_planned_around_and_resumed_when_every_route_needs_it():
    lp = loop("stall")
    state = lp.initial_state()
    state.subsystems["c4"].curve = [0.0, 0.0, 0.0]  # two trainings, no gain
    spec = planning_spec(lp.spec, state)
    dec, soft_used = lp._decompose(spec, state)
    assert soft_used and "c4" not in dec.path
    # cap the right route's c1 (a hard cap): only routes through c4 remain, so c4 is resumed (the fallback)
    state.subsystems["c1"].capped = True
    dec, soft_used = lp._decompose(planning_spec(lp.spec, state), state)
    assert dec.feasible and not soft_used and "c4" in dec.path


def test_soft_caps_never_make_a_run_infeasible():
    lp = loop("adaptive")
    state = lp.initial_state()
    for rec in state.subsystems.values():  # every subsystem stalled at 0: no route meets the soft caps
        rec.curve = [0.0, 0.0, 0.0]
    dec, soft_used = lp._decompose(planning_spec(lp.spec, state), state)
    assert dec.feasible and not soft_used  # Algorithm 1's decomposition: only hard caps decide feasibility


@pytest.mark.parametrize(
    ("loop_cfg", "needle"),
    [
        ({"schedule": "fastest"}, "schedule must be one of paper, headroom, stall, adaptive, optimism"),
        ({"rollout_checks": "never"}, "rollout_checks must be one of every, changes"),
        ({"headroom": -1}, "headroom must be a number >= 0"),
        ({"stall_trainings": 0}, "stall_trainings must be a positive integer"),
        ({"stall_epsilon": 1.5}, "stall_epsilon must lie in (0, 1)"),
    ],
)
def test_bad_schedule_settings_are_one_line(tmp_path, loop_cfg, needle):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(json.dumps({"loop": loop_cfg}))
    out = tmp_path / "run"
    rc, stdout, stderr = main_inprocess("run", "labyrinth", "--config", cfg, "--out", out)
    assert_one_line_error(rc, stdout, stderr, needle)
    assert not out.exists()


def test_schedule_paper_reproduces_the_committed_algorithm_1_run(tmp_path):
    """Seed 0 with schedule paper: the same trainings, step counts and planned routes as the committed record."""
    cfg = tmp_path / "paper.yaml"
    cfg.write_text("loop: {schedule: paper, rollout_checks: every}\n")
    out = tmp_path / "run"
    rc, _, stderr = main_inprocess("run", "labyrinth", "--seed", 0, "--config", cfg, "--out", out, "--no-report")
    assert rc == 0, stderr
    want = [json.loads(x) for x in (SEED0 / "iterations.jsonl").read_text().splitlines()]
    got = [json.loads(x) for x in (out / "iterations.jsonl").read_text().splitlines()]
    keys = ("iteration", "trained", "total_steps", "planned_route", "route")
    assert [{k: r[k] for k in keys} for r in got] == [{k: r[k] for k in keys} for r in want]
    assert all(r["caps"] == "hard" for r in got)
    for a, b in zip(got, want, strict=True):
        assert a["guaranteed_success"] == pytest.approx(b["guaranteed_success"], abs=record_tolerance(1e-12))
    assert json.loads((out / "summary.json").read_text())["status"] == "satisfied"


def test_trainings_to_close_by_hand():
    assert trainings_to_close(SubsystemRecord(curve=[]), 0.5, 2) == 1.0  # untrained: optimism, one training
    assert trainings_to_close(SubsystemRecord(curve=[0.0, 0.4]), 0.2, 2) == pytest.approx(0.5)  # gain 0.4 a training
    assert trainings_to_close(SubsystemRecord(curve=[0.0, 0.4, 0.5]), 0.25, 2) == pytest.approx(1.0)  # 0.25 a training
    assert trainings_to_close(SubsystemRecord(curve=[0.3, 0.3]), 0.1, 2) == float("inf")  # no gain
    assert trainings_to_close(SubsystemRecord(curve=[0.0, 0.9], capped=True), 0.05, 2) == float("inf")
    assert trainings_to_close(SubsystemRecord(curve=[0.0, 0.1]), 0.0, 2) == 0.0  # nothing to close


def _at_sigma(state, names):
    """Put `names` at their sigma* (trained once, from 0), as if PPO had found the optimum."""
    for n in names:
        rec = state.subsystems[n]
        rec.lower_bound = rec.optimal
        rec.curve = [0.0, rec.optimal]
        rec.steps = 50_176


def test_optimism_takes_the_route_with_the_fewest_expected_trainings():
    lp = loop("optimism")
    task = Reach.from_delta(0.05)
    state = lp.initial_state()
    # nothing trained: each route costs one training per subsystem, so the four-subsystem left route wins
    assert cheapest_route(planning_spec(lp.spec, state), state, task, 2) == set(LEFT)
    # c0, c5, c9 and the right route's c1, c3, c10, c11 at sigma*; c8 untrained (one training by optimism);
    # c4 at 0.90 after gaining 0.30 a training: its gap to 0.95 / (sigma*(c0) sigma*(c5) sigma*(c9)) costs
    # less than one training, so the left route still wins ...
    _at_sigma(state, ["c0", "c5", "c9", "c1", "c3", "c10", "c11"])
    c4 = state.subsystems["c4"]
    c4.lower_bound, c4.curve, c4.steps = 0.90, [0.30, 0.60, 0.90], 100_352  # the last two trainings: 0.30 each
    others = [state.subsystems[n].optimal for n in ("c0", "c5", "c9")]
    need = 0.95 / (others[0] * others[1] * others[2])
    assert 0.90 < need < 0.90 + 0.30  # by hand: (need - 0.90) / 0.30 < 1 training
    assert cheapest_route(planning_spec(lp.spec, state), state, task, 2) == set(LEFT)
    dec, soft_used = lp._decompose(planning_spec(lp.spec, state), state)
    assert soft_used and list(dec.path) == LEFT
    # ... and once c4 stops gaining, the right route (one training of c8) is cheaper
    c4.curve = [0.0, 0.8995, 0.8998, 0.90]  # 0.00025 a training over the last two
    assert (need - 0.90) / 0.00025 > 1.0
    assert cheapest_route(planning_spec(lp.spec, state), state, task, 2) == set(RIGHT)
    dec, soft_used = lp._decompose(planning_spec(lp.spec, state), state)
    assert soft_used and list(dec.path) == RIGHT and dec.requirements["c4"] <= 0.90 + 1e-12


def _run(checks: str):
    be = LabyrinthBackend("labyrinth", trainer="optimal")
    return ICRL(be, ICRLConfig(schedule="paper", rollout_checks=checks, seed=3), None).run()


def test_rollout_checks_changes_draws_fewer_rollouts_and_trains_the_same():
    every, changes = _run("every"), _run("changes")
    keys = ("iteration", "trained", "total_steps", "planned_route", "route", "guaranteed_success", "exact_success")
    assert [{k: r[k] for k in keys} for r in changes.history] == [{k: r[k] for k in keys} for r in every.history]
    assert changes.status == every.status == "satisfied"
    assert all(r["empirical_success"] is not None for r in every.history)
    # a composite check on the first iteration, wherever the route changes, and on the last
    checked = [r["empirical_success"] is not None for r in changes.history]
    routes = [r["route"] for r in changes.history]
    capped = [r["subsystems"][r["trained"]]["capped"] for r in changes.history]
    want = [k in (0, len(routes) - 1) or routes[k] != routes[k - 1] or capped[k] for k in range(len(routes))]
    assert checked == want and not all(checked)
    # no per-training rollout estimate: the point estimate is the exact mean over entry states
    for rec in changes.subsystems.values():
        assert rec.exact_mean is None or rec.estimate == rec.exact_mean
    drawn_every = sum(r["empirical_success"]["rollouts"] for r in every.history)
    assert changes.estimation_steps < every.estimation_steps and drawn_every > 0


SUITE = REPO / "examples" / "suite"


@pytest.mark.parametrize(
    ("layout", "hard", "short", "long"),
    [
        ("shortcut", {"gauntlet.w-e": (0.98, 0.99)}, 5, 7),
        ("late", {"switchback.n-s": (0.999, 1.0)}, 5, 7),
        ("parallel", {"gauntlet.w-s": (0.98, 0.99), "switchback.n-s": (0.999, 1.0)}, 5, None),
    ],
)
def test_the_suite_layouts_are_as_their_comments_say(layout, hard, short, long):
    """sigma* of the hard rooms (value iteration, checked against stormpy in test_minigrid_model) and the
    lengths of the routes the comments describe, from the HLM's simple paths."""
    from vcrl.hlm import build_hlm
    from vcrl.synthesis.exact import simple_paths

    be = LabyrinthBackend(SUITE / f"{layout}.yaml", trainer="optimal")
    sigma = be.capability_bounds()
    for name, (lo, hi) in hard.items():
        assert lo <= sigma[name] <= hi, (name, sigma[name])
    hlm = build_hlm(be.spec)
    lengths = sorted(len(p) for p in simple_paths(hlm, np.ones(hlm.n_subsystems)))
    assert lengths[0] == short
    if long is not None:
        assert lengths == [short, long]
    else:
        assert len(lengths) >= 6  # many parallel routes


def test_the_config_schema_lists_every_schedule_and_rollout_check():
    """docs/schemas/config.schema.json is written by hand: it must name what ICRLConfig accepts."""
    from vcrl.icrl.config import ROLLOUT_CHECKS
    from vcrl.icrl.schedule import SCHEDULES

    loop = json.loads((REPO / "docs" / "schemas" / "config.schema.json").read_text())["properties"]["loop"]
    assert loop["properties"]["schedule"]["enum"] == list(SCHEDULES)
    assert loop["properties"]["rollout_checks"]["enum"] == list(ROLLOUT_CHECKS)
