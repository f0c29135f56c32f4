"""Task transfer in the continuous labyrinth: room-local models, their coupling with the labyrinth in MuJoCo,
fingerprints, and a real transfer (no mocks) of labyrinth 1 to a copy placed elsewhere on the grid.

Independent oracles: the labyrinth's own MuJoCo model (a `BallSim` of the full labyrinth, not of the local
model) stepped with the same forces, the room files read by hand, and Clopper-Pearson bounds and intervals
straight from the beta quantile."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.stats import beta
from test_cli_run import assert_one_line_error
from test_icrl_common import main_inprocess

from vcrl.envs.ball import BallError, load_ball
from vcrl.envs.ball_local import ball_local_model, ball_local_models
from vcrl.envs.ball_sim import BallSim, outcome, sample_entries
from vcrl.transfer import Library, load_sequence, run_transfer
from vcrl.transfer.sequence import reusable

REPO = Path(__file__).resolve().parent.parent
TRANSFER = REPO / "examples" / "transfer"
CONTINUOUS = TRANSFER / "continuous"
ROOMS = TRANSFER / "rooms"


def ball(k: int):
    return load_ball(CONTINUOUS / f"ball-{k}.yaml")


def room_rows(name: str) -> list[str]:
    return yaml.safe_load((ROOMS / f"{name}.yaml").read_text())["map"].strip("\n").split("\n")


# ---------------------------------------------------------------- 1. the local model


def test_the_local_model_is_the_room_in_a_ring_with_its_other_doors_closed():
    lab = ball(1)
    m = ball_local_model(lab, "hall.w-s")
    hall = room_rows("hall")  # doors n (3, 0), e (6, 3), s (3, 6), w (0, 3); w and s are this subsystem's
    closed = {(3, 0), (6, 3)}
    want = ["#" * 9]
    for y, row in enumerate(hall):
        want.append("#" + "".join("#" if (x, y) in closed or c == "#" else "." for x, c in enumerate(row)) + "#")
    want.append("#" * 9)
    assert list(m.lab.layout.rows) == want
    # labyrinth-1.yaml places hall at grid (1, 0): its local (0, 0) is global cell (6, 0); the ring adds one cell
    assert m.offset == (10.0, 2.0)
    s = lab.physics.cell
    assert m.lab.points["entry"] == ((1 + 0.5) * s, -(4 + 0.5) * s)  # door w, room cell (0, 3)
    assert m.lab.points["exit"] == ((4 + 0.5) * s, -(7 + 0.5) * s)  # door s, room cell (3, 6)
    sub = lab.subsystem("hall.w-s")
    for k, p in (("entry", sub.entry), ("exit", sub.exit)):
        assert np.allclose(np.asarray(m.lab.points[k]) + m.offset, lab.points[p])


def test_the_guard_fails_within_one_radius_of_the_outside_and_of_the_other_doors():
    m = ball_local_model(ball(1), "hall.w-s")
    r, s = m.lab.physics.radius, m.lab.physics.cell
    x_edge = s  # the room's west edge (the entry door's outer side) in local metres
    y_door = -(4 + 0.5) * s
    probe = np.array([[x_edge + r - 1e-6, y_door], [x_edge + r + 1e-6, y_door]])
    assert m.lab.in_lava(probe).tolist() == [True, False]
    # the closed east door e, room cell (6, 3) = local cell (7, 4): its west face is at x = 7 s
    probe = np.array([[7 * s - r + 1e-6, y_door], [7 * s - r - 1e-6, y_door]])
    assert m.lab.in_lava(probe).tolist() == [True, False]


def test_local_models_need_rooms_and_one_box_per_wall_cell(tmp_path):
    with pytest.raises(BallError, match="names no room"):
        ball_local_model(load_ball("labyrinth-continuous"), "c0")
    data = yaml.safe_load((CONTINUOUS / "ball-1.yaml").read_text())
    data["physics"]["walls"] = "merged"
    data["layout"] = str(TRANSFER / "labyrinth-1.yaml")
    f = tmp_path / "merged.yaml"
    f.write_text(yaml.safe_dump(data))
    with pytest.raises(BallError, match="walls: cells"):
        ball_local_models(load_ball(f))
    cfg = tmp_path / "local.yaml"
    cfg.write_text("env: {observation: local}\n")
    out = tmp_path / "run"
    rc, stdout, stderr = main_inprocess("run", f, "--config", cfg, "--out", out)
    assert_one_line_error(rc, stdout, stderr, "walls: cells")
    assert not out.exists()
    rc, stdout, stderr = main_inprocess("run", "labyrinth-continuous", "--config", cfg, "--out", out)
    assert_one_line_error(rc, stdout, stderr, "rooms labyrinth")
    assert not out.exists()


def test_walls_cells_is_one_box_per_wall_cell():
    lab = ball(1)
    n_walls = sum(row.count("#") for row in lab.layout.rows)
    assert len(lab.wall_rects()) == n_walls
    s = lab.physics.cell
    assert all(abs(x1 - x0 - s) < 1e-12 and abs(y1 - y0 - s) < 1e-12 for x0, y0, x1, y1 in lab.wall_rects())


# ---------------------------------------------------------------- 2. the coupling, in MuJoCo


def _pair_episodes(lab, m, n: int, aim_global, seed: int, steps: int = 250, brake: bool = False):
    """Episodes of the full labyrinth and of the local model `m` from the same room-relative entry states with
    the same forces (a push towards `aim_global` plus noise; with `brake`, a PD controller that stops there):
    per episode, the decision at which the local
    one ended, how (+1, -1), and the largest position difference (m) while it ran; and the full outcome at
    that decision."""
    full, local = BallSim(lab), BallSim(m.lab)
    rng = np.random.default_rng(seed)
    pos_l, vel = sample_entries(rng, n, m.lab.points["entry"], lab.entry.radius, lab.entry.speed)
    pos_f = pos_l + np.asarray(m.offset)
    vel_l, vel_f = vel.copy(), vel.copy()
    exit_l = np.asarray(m.lab.points["exit"])
    exit_f = exit_l + np.asarray(m.offset)
    ended = np.full(n, -1)
    how = np.zeros(n, int)
    full_how = np.zeros(n, int)
    gap = np.zeros(n)
    for t in range(steps):
        live = np.flatnonzero(ended < 0)
        if not len(live):
            break
        d = np.asarray(aim_global) - pos_f[live]
        if brake:
            act = 0.8 * d - 1.5 * vel_f[live] + rng.normal(0, 0.3, (len(live), 2))
        else:
            act = d / np.linalg.norm(d, axis=1, keepdims=True) + rng.normal(0, 0.6, (len(live), 2))
        pl, vl = local.advance(pos_l[live], vel_l[live], act)
        pf, vf = full.advance(pos_f[live], vel_f[live], act)
        ol = outcome(m.lab, pl, vl, exit_l)
        of = outcome(lab, pf, vf, exit_f)
        running = ol == 0
        gap[live[running]] = np.maximum(
            gap[live[running]], np.abs(pf[running] - pl[running] - m.offset).max(axis=(1, 2))
        )
        for j in np.flatnonzero(~running):
            ended[live[j]], how[live[j]], full_how[live[j]] = t, ol[j], of[j]
        pos_l[live], vel_l[live] = pl[:, -1], vl[:, -1]
        pos_f[live], vel_f[live] = pf[:, -1], vf[:, -1]
    return ended, how, full_how, gap


def test_the_labyrinth_agrees_with_the_local_model_until_the_local_episode_ends():
    """pillars.w-e in labyrinth 3, whose south door is open (it leads to the lava room): balls pushed at that
    door roll through it in the labyrinth; the local model's guard ends them first."""
    lab = ball(3)
    m = ball_local_model(lab, "pillars.w-e")
    s = lab.physics.cell
    ox, oy = lab.layout.room("pillars.w-e").origin
    south_door = ((ox + 3 + 0.5) * s, -(oy + 6 + 0.5) * s)
    exit_point = lab.points[lab.subsystem("pillars.w-e").exit]
    runs = [
        _pair_episodes(lab, m, 96, (south_door[0], south_door[1] - 2 * s), 0),  # through the open door
        _pair_episodes(lab, m, 96, exit_point, 1, brake=True),  # to the exit, and stop there
    ]
    ended, how, full_how, gap = (np.concatenate(x) for x in zip(*runs, strict=True))
    assert (ended >= 0).all()
    assert gap.max() < 1e-9, gap.max()  # the same trajectory, up to floating-point rounding
    assert (full_how[how == 1] == 1).all()  # a local success is a success in the labyrinth, at the same decision
    assert (how == 1).sum() >= 20 and (how == -1).sum() >= 20
    # the guard is what ends some of them: the labyrinth's episode is still running there
    assert ((how == -1) & (full_how == 0)).sum() >= 10


def test_negative_control_without_the_guard_the_trajectories_part():
    lab = ball(3)
    m = ball_local_model(lab, "pillars.w-e")
    unguarded = replace(m, lab=replace(m.lab, guards=()))
    s = lab.physics.cell
    ox, oy = lab.layout.room("pillars.w-e").origin
    aim = ((ox + 3 + 0.5) * s, -(oy + 6 + 0.5) * s - 2 * s)  # through the open south door
    _, _, _, gap = _pair_episodes(lab, unguarded, 96, aim, 0)
    assert gap.max() > 0.1  # closed in the local model, open in the labyrinth: the balls part


# ---------------------------------------------------------------- 3. fingerprints


def test_a_room_has_one_fingerprint_wherever_it_is_placed():
    fp = {k: {n: m.fingerprint for n, m in ball_local_models(ball(k)).items()} for k in range(1, 5)}
    assert fp[1]["start.start-e"] == fp[2]["start.start-e"] == fp[3]["start.start-e"] == fp[4]["start.start-e"]
    assert fp[3]["pillars.w-e"] == fp[4]["pillars.w-e"]  # its south door is open in 3, closed in 4
    assert fp[2]["lava.w-s"] == fp[4]["lava.w-s"]
    assert fp[1]["goal.n-goal"] == fp[2]["goal.n-goal"] == fp[4]["goal.n-goal"]
    assert fp[1]["hall.w-s"] != fp[2]["hall.n-e"]  # another entry and exit


def _copy_with(tmp_path: Path, room: str, cell, char: str, physics: dict | None = None) -> Path:
    """Labyrinth 1 and its ball file in tmp_path, with one room cell changed (the other rooms copied as are)."""
    rooms = tmp_path / "rooms"
    shutil.copytree(ROOMS, rooms)
    data = yaml.safe_load((rooms / f"{room}.yaml").read_text())
    rows = data["map"].strip("\n").split("\n")
    x, y = cell
    rows[y] = rows[y][:x] + char + rows[y][x + 1 :]
    data["map"] = "\n".join(rows) + "\n"
    (rooms / f"{room}.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    shutil.copy(TRANSFER / "labyrinth-1.yaml", tmp_path / "labyrinth-1.yaml")
    b = yaml.safe_load((CONTINUOUS / "ball-1.yaml").read_text())
    b["layout"] = "labyrinth-1.yaml"
    b["physics"] |= physics or {}
    (tmp_path / "ball-1.yaml").write_text(yaml.safe_dump(b, sort_keys=False))
    return tmp_path / "ball-1.yaml"


def test_one_lava_cell_or_another_damping_changes_the_fingerprint_and_says_where(tmp_path):
    base = ball_local_model(ball(1), "hall.w-s")
    lava = ball_local_model(load_ball(_copy_with(tmp_path / "a", "hall", (2, 4), "L")), "hall.w-s")
    assert lava.fingerprint != base.fingerprint
    assert lava.difference(base.describe()) == "room cell (2, 4) is 'L' here, '.' there"
    damp = ball_local_model(load_ball(_copy_with(tmp_path / "b", "hall", (1, 1), ".", {"damping": 0.6})), "hall.w-s")
    assert damp.fingerprint != base.fingerprint and damp.difference(base.describe()).startswith("its physics")


def test_a_door_less_changes_the_fingerprint(tmp_path):
    """hall without its (unconnected) east door: the door cell is wall either way, but only a door is guarded."""
    base = ball_local_model(ball(1), "hall.w-s")
    f = _copy_with(tmp_path, "hall", (6, 3), "#")
    data = yaml.safe_load((tmp_path / "rooms" / "hall.yaml").read_text())
    del data["doors"]["e"]
    data["subsystems"] = [x for x in data["subsystems"] if "e" not in (x["entry"], x["exit"])]
    (tmp_path / "rooms" / "hall.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    doorless = ball_local_model(load_ball(f), "hall.w-s")
    assert list(doorless.lab.layout.rows) == list(base.lab.layout.rows)  # the same map ...
    assert len(doorless.lab.guards) == len(base.lab.guards) - 1  # ... one guard less
    assert doorless.fingerprint != base.fingerprint
    assert doorless.difference(base.describe()) == "its closed doors are [[3, 0]] here, [[3, 0], [6, 3]] there"


# ---------------------------------------------------------------- 4. a real transfer


def _shifted(tmp_path: Path) -> Path:
    """Labyrinth 1's three rooms one grid cell right and down (the fourth corner left out): every room subsystem
    the same, at other coordinates."""
    lab = yaml.safe_load((TRANSFER / "labyrinth-1.yaml").read_text())
    lab["name"] = "transfer-1-shifted"
    lab["rooms"] = str(ROOMS)
    lab["place"] = [
        {"room": "start", "at": [1, 1]},
        {"room": "hall", "at": [2, 1]},
        {"room": "goal", "at": [2, 2]},
    ]
    (tmp_path / "shifted.yaml").write_text(yaml.safe_dump(lab, sort_keys=False))
    b = yaml.safe_load((CONTINUOUS / "ball-1.yaml").read_text())
    b["name"], b["layout"] = "ball-transfer-1-shifted", "shifted.yaml"
    (tmp_path / "ball-shifted.yaml").write_text(yaml.safe_dump(b, sort_keys=False))
    return tmp_path / "ball-shifted.yaml"


@pytest.fixture(scope="module")
def shifted(tmp_path_factory):
    """ball-1 then the shifted copy, one real `run_transfer` (seed 0): (directory, record, sequence dir)."""
    d = tmp_path_factory.mktemp("ball-transfer")
    shutil.copy(CONTINUOUS / "ball-1.yaml", d / "ball-1.yaml")
    text = (d / "ball-1.yaml").read_text().replace("../labyrinth-1.yaml", str(TRANSFER / "labyrinth-1.yaml"))
    (d / "ball-1.yaml").write_text(text)
    _shifted(d)
    (d / "config.yaml").write_text("env: {observation: local}\n")
    seq = {"name": "ball-shift", "labyrinths": ["ball-1.yaml", "ball-shifted.yaml"], "config": "config.yaml"}
    (d / "sequence.yaml").write_text(yaml.safe_dump(seq))
    out = d / "out"
    record = run_transfer(load_sequence(d / "sequence.yaml"), out, seed=0)
    return out, record, d


def _cp_lower(k: int, n: int, confidence: float) -> float:
    return 0.0 if k == 0 else float(beta.ppf(1.0 - confidence, k, n - k + 1))


def test_the_shifted_labyrinth_is_planned_and_certified_without_training(shifted):
    out, record, _ = shifted
    first, second = record["labyrinths"]
    assert first["status"] == "satisfied" and first["training_steps"] > 0
    assert sorted(first["trained"]) == ["goal.n-goal", "hall.w-s", "start.start-e"]
    assert second["status"] == "satisfied"
    assert second["training_steps"] == 0 and second["trained"] == []
    assert sorted(second["reused"]) == ["goal.n-goal", "hall.w-s", "start.start-e"]
    assert second["refused"] == {}
    before = second["planned_before_steps"]
    assert before["environment_steps"] == 0 and before["value"] >= 0.95
    lib = Library.open(out / "library")
    bounds = [lib.get(k).bound for k in ("start/start-e", "hall/w-s", "goal/n-goal")]
    assert before["value"] == pytest.approx(float(np.prod(bounds)), abs=1e-12)  # one chain: the product
    # the guarantee: the end-to-end Clopper-Pearson bound on the fresh composite rollouts, by the beta oracle
    e2e = second["end_to_end"]
    assert second["guaranteed_success"] == pytest.approx(
        _cp_lower(e2e["successes"], e2e["rollouts"], e2e["confidence"]), abs=1e-9
    )
    # the prediction made before any step lies in the two-sided 95% interval of those rollouts
    k, n = e2e["successes"], e2e["rollouts"]
    lo = 0.0 if k == 0 else beta.ppf(0.025, k, n - k + 1)
    hi = 1.0 if k == n else beta.ppf(0.975, k + 1, n - k)
    assert lo <= before["predicted"] <= hi, (before["predicted"], lo, hi)


def test_library_entries_are_final_certifications_with_their_alpha(shifted):
    out, record, _ = shifted
    lib = Library.open(out / "library")
    assert set(lib.entries) == {"start/start-e", "hall/w-s", "goal/n-goal"}
    runs = out / record["labyrinths"][0]["run"]
    state = json.loads((runs / "state.json").read_text())
    attempts = [a for r in state["history"] for a in r.get("certifications", [])]
    passing = [a for a in attempts if a["passed"]][-1]
    for key, e in lib.entries.items():
        assert e.basis == "rollouts" and e.capability is None
        cert = passing["subsystems"][key.replace("/", ".")]
        (k,), (n,) = cert["successes"], cert["trials"]  # one pooled count over the stratified entry distribution
        assert e.bound == pytest.approx(_cp_lower(k, n, cert["confidence"]), abs=1e-12)
        shares = [1 - a["subsystems"][key.replace("/", ".")]["confidence"] for a in attempts]
        assert e.alpha == pytest.approx(sum(shares), abs=1e-12)
        assert e.fingerprint == ball_local_model(ball(1), key.replace("/", ".")).fingerprint
    # the second run is charged every library bound it could use
    summary = json.loads((out / record["labyrinths"][1]["run"] / "summary.json").read_text())
    assert summary["certification"]["alpha_inherited"] == pytest.approx(
        sum(e.alpha for e in lib.entries.values()), abs=1e-12
    )


def test_library_check_refuses_a_room_changed_by_one_lava_cell(shifted, tmp_path):
    out, _, _ = shifted
    changed = load_ball(_copy_with(tmp_path, "hall", (4, 4), "L"))
    rows = reusable(Library.open(out / "library"), changed)
    assert rows["start.start-e"]["reusable"] and rows["goal.n-goal"]["reusable"]
    assert not rows["hall.w-s"]["reusable"]
    assert "room cell (4, 4) is 'L' here, '.' there" in rows["hall.w-s"]["reason"]
    rc, stdout, stderr = main_inprocess("library", "check", out / "library", tmp_path / "ball-1.yaml", "--json")
    assert rc == 0 and stderr == ""
    assert json.loads(stdout)["hall.w-s"]["reusable"] is False
    rc, stdout, _ = main_inprocess("library", "list", out / "library")
    assert rc == 0 and "hall/w-s" in stdout


def test_adopt_refuses_the_changed_room_loads_the_rest_and_charges_their_alpha(shifted, tmp_path):
    from vcrl import experiment
    from vcrl.icrl import ICRL
    from vcrl.transfer.sequence import adopt

    out, _, d = shifted
    before = {p: p.read_bytes() for p in sorted((out / "library").rglob("*")) if p.is_file()}
    changed = _copy_with(tmp_path, "hall", (4, 4), "L")
    config = experiment.resolve(str(changed), experiment.load_config(d / "config.yaml"), 0, None)
    be, icrl_cfg = experiment.build(config)
    loop = ICRL(be, icrl_cfg, None)
    state = loop.initial_state()
    lib = Library.open(out / "library")
    reused, refused, policies = adopt(lib, be, loop, state)
    assert set(refused) == {"hall.w-s"} and "room cell (4, 4)" in refused["hall.w-s"]
    assert set(reused) == set(policies) == {"start.start-e", "goal.n-goal"}
    assert "hall.w-s" not in loop.policies and state.subsystems["hall.w-s"].steps == 0
    for n in reused:
        entry = lib.get(n.replace(".", "/"))
        assert state.subsystems[n].lower_bound == entry.bound  # the planning value: the library's bound
        assert state.subsystems[n].exact is None  # nothing is exact without a tabular model
    assert state.alpha_inherited == pytest.approx(sum(lib.get(n.replace(".", "/")).alpha for n in reused))
    assert {p: p.read_bytes() for p in sorted((out / "library").rglob("*")) if p.is_file()} == before
