"""Training schedules (vcrl.icrl.schedule): soft caps by hand, the fallback to the hard caps, configuration errors,
and `schedule: paper` reproducing Algorithm 1's committed seed-0 run step for step.

Oracles: sigma* by value iteration (vcrl.verify, itself checked against stormpy elsewhere) and arithmetic for the
soft caps; the committed record `benchmarks/results/labyrinth-seed0/iterations.jsonl` (written by
`benchmarks/bench_icrl.py --seeds 0 --keep`, before schedules existed) for the paper schedule."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

import pytest
from test_cli_run import assert_one_line_error
from test_icrl_common import main_inprocess

from vcrl.backends import LabyrinthBackend
from vcrl.icrl import ICRL, ICRLConfig, planning_spec
from vcrl.icrl.schedule import soft_spec, stalled
from vcrl.icrl.state import SubsystemRecord
from vcrl.properties import Reach

REPO = Path(__file__).resolve().parent.parent
SEED0 = REPO / "benchmarks" / "results" / "labyrinth-seed0"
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
        ({"schedule": "fastest"}, "schedule must be one of paper, headroom, stall, adaptive"),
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
    cfg.write_text("loop: {schedule: paper}\n")
    out = tmp_path / "run"
    rc, _, stderr = main_inprocess("run", "labyrinth", "--seed", 0, "--config", cfg, "--out", out, "--no-report")
    assert rc == 0, stderr
    want = [json.loads(x) for x in (SEED0 / "iterations.jsonl").read_text().splitlines()]
    got = [json.loads(x) for x in (out / "iterations.jsonl").read_text().splitlines()]
    keys = ("iteration", "trained", "total_steps", "planned_route", "route")
    assert [{k: r[k] for k in keys} for r in got] == [{k: r[k] for k in keys} for r in want]
    assert all(r["caps"] == "hard" for r in got)
    for a, b in zip(got, want, strict=True):
        assert a["guaranteed_success"] == pytest.approx(b["guaranteed_success"], abs=1e-12)
    assert json.loads((out / "summary.json").read_text())["status"] == "satisfied"
