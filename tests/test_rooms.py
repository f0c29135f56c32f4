"""Rooms labyrinths (vcrl.envs.rooms): building, bad input, the local model's soundness and its fingerprint.

The oracles here do not go through the code under test: the room and
labyrinth files are read with PyYAML and their geometry derived by hand (a
room of size 7 x 7 at grid cell [i, j] has its local (0, 0) at global
(6 i, 6 j)); the local model of a room subsystem is rebuilt as a plain
layout from the room file's own map (`oracle_local_layout`: the room, its
other doors lava, a lava ring and a wall border), whose reach probabilities
come from the brute-force dynamic programme of tests/reach_oracle.py; the
full labyrinth's exact success comes from that oracle and from
vcrl.verify on `tabular_model`, with the policy mapped to the full states by
a hand-written coordinate shift.
"""

from __future__ import annotations

import shutil
from functools import cache
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reach_oracle import reach_probabilities, subsystem_infimum
from test_icrl_common import main_inprocess, run_vcrl

from vcrl import yamlio
from vcrl.envs.layout import LAVA, LayoutError, layout_from_dict, layout_text, load_layout
from vcrl.envs.rooms import fingerprint_difference, local_model
from vcrl.envs.tabular import move, slip_matrix, tabular_model
from vcrl.spec import Subsystem
from vcrl.verify import subsystem_success

REPO = Path(__file__).resolve().parent.parent
TRANSFER = REPO / "examples" / "transfer"
LABYRINTHS = [TRANSFER / f"labyrinth-{k}.yaml" for k in range(1, 5)]
ROOM = 7  # every example room is 7 x 7: neighbours share a wall, so grid cell [i, j] starts at 6 i, 6 j
STEP = ROOM - 1
INWARD = {"n": 1, "s": 3, "w": 0, "e": 2}  # the direction from a door on the north/south/west/east wall inwards


# ---------------------------------------------------------------- reading the files by hand


def raw(path: Path) -> dict:
    return yaml.safe_load(path.read_text())


def raw_room(rooms: Path, name: str) -> dict:
    return raw(rooms / f"{name}.yaml")


def door_side(cell, size=(ROOM, ROOM)) -> str:
    x, y = cell
    return "n" if y == 0 else "s" if y == size[1] - 1 else "w" if x == 0 else "e"


def origin_of(lab: dict, room: str) -> tuple[int, int]:
    (at,) = [p["at"] for p in lab["place"] if p["room"] == room]
    return at[0] * STEP, at[1] * STEP


def oracle_local_layout(lab_path: Path, name: str, rooms: Path | None = None):
    """The local model of subsystem `name` (ROOM.ENTRY-EXIT), rebuilt as a plain layout from the room file.

    The room's map with every door other than the entry and the exit as lava, surrounded by a lava ring (leaving
    the room fails) and a wall border, so the room's local (x, y) is (x + 2, y + 2) here.  Returns the layout and
    a function from its states to the LocalModel's padded local states ((x + 1, y + 1) for room cell (x, y)).
    """
    lab = raw(lab_path)
    rooms = rooms or lab_path.parent / lab.get("rooms", "rooms")
    room_name, ends = name.split(".")
    entry, exit_ = ends.split("-")
    room = raw_room(rooms, room_name)
    rows = room["map"].strip("\n").split("\n")
    w, h = len(rows[0]), len(rows)
    doors = {n: tuple(c) for n, c in room["doors"].items()}
    grid = [["#"] * (w + 4) for _ in range(h + 4)]
    for y in range(h + 2):
        for x in range(w + 2):
            grid[y + 1][x + 1] = "L"
    for y, row in enumerate(rows):
        for x, c in enumerate(row):
            if c == "D":
                (dn,) = [n for n, cell in doors.items() if cell == (x, y)]
                c = "." if dn in (entry, exit_) else "L"
            grid[y + 2][x + 2] = c
    points = room.get("points") or {}

    def shifted(x, y):
        return x + 2, y + 2

    if entry in doors:
        entry_states = [[*shifted(*doors[entry]), INWARD[door_side(doors[entry], (w, h))]]]
    else:
        p = points[entry]
        direction = {"east": 0, "south": 1, "west": 2, "north": 3}[p["direction"]]
        entry_states = [[*shifted(*p["cell"]), direction]]
    if exit_ in doors:
        exit_states = [[*shifted(*doors[exit_]), (INWARD[door_side(doors[exit_], (w, h))] + 2) % 4]]
    else:
        exit_states = [list(shifted(*points[exit_]))]
    data = {
        "name": f"oracle-{name}",
        "map": "\n".join("".join(r) for r in grid),
        "slip": lab["slip"],
        "initial_state": entry_states[0],
        "target": exit_states,
        "subsystems": [{"name": name, "entry": entry_states, "exit": exit_states, "horizon": room["horizon"]}],
    }
    return layout_from_dict(data), lambda s: (s[0] - 1, s[1] - 1, s[2])


def oracle_optimum(layout, name: str) -> float:
    """inf over the entry states of sigma*: the best T-step reach probability, by backward induction with a max
    over the actions at every step (tests/reach_oracle.py's recursion, maximised)."""
    c = layout.subsystem(name)
    states = list(layout.states)
    index = {s: i for i, s in enumerate(states)}
    nxt = np.array([[index[move(layout, s, b)] for b in range(3)] for s in states])
    exits = np.array([s in c.exit for s in states])
    lava = np.array([layout.cells[x, y] == LAVA for x, y, _ in states])
    slip = slip_matrix(layout.slip, layout.convention)  # slip[a, b] = P(b happens | a chosen)
    v = exits.astype(float)
    for _ in range(c.horizon):
        v = np.where(exits, 1.0, np.where(lava, 0.0, (v[nxt] @ slip.T).max(axis=1)))
    return float(min(v[index[s]] for s in c.entry))


def oracle_features(lab_path: Path, name: str, states) -> list:
    """Each full-labyrinth state's padded local state in the room of `name` (None outside the room), by hand."""
    ox, oy = origin_of(raw(lab_path), name.split(".")[0])
    return [(x - ox + 1, y - oy + 1, d) if ox <= x < ox + ROOM and oy <= y < oy + ROOM else None for x, y, d in states]


@cache
def labyrinth(k: int):
    """(layout, full tabular model, {name: LocalModel}) of example labyrinth k (1..4)."""
    lay = load_layout(LABYRINTHS[k - 1])
    return lay, tabular_model(lay), {n: local_model(lay, n) for n in lay.names}


def subsystems_of_examples() -> list[tuple[int, str]]:
    return [(k, n) for k in range(1, 5) for n in labyrinth(k)[0].names]


def local_value(m, table) -> float:
    return float(subsystem_success(m.mdp, Subsystem("local", m.entry, m.exit, m.horizon), table).infimum)


def greedy_local(m) -> np.ndarray:
    """A good deterministic policy on a local model: greedy for T_c-step reach by backward induction (own DP)."""
    exit_mask = np.zeros(m.mdp.n_states, bool)
    exit_mask[[m.mdp.index[s] for s in m.exit]] = True
    v = exit_mask.astype(float)
    for _ in range(m.horizon - 1):
        q = (m.mdp.probs * v[m.mdp.next_states]).sum(axis=2)
        v = np.where(exit_mask, 1.0, np.where(m.mdp.absorbing, 0.0, q.max(axis=1)))
    q = (m.mdp.probs * v[m.mdp.next_states]).sum(axis=2)
    return np.eye(3)[q.argmax(axis=1)]


def copy_example(tmp: Path) -> Path:
    dst = tmp / "transfer"
    shutil.copytree(TRANSFER, dst)
    return dst


def set_cell(room_file: Path, cell, char: str, horizon: int | None = None) -> None:
    """Rewrite one map character of a room file (and optionally its horizon), through PyYAML."""
    data = raw(room_file)
    rows = data["map"].strip("\n").split("\n")
    x, y = cell
    rows[y] = rows[y][:x] + char + rows[y][x + 1 :]
    data["map"] = "\n".join(rows) + "\n"
    if horizon is not None:
        data["horizon"] = horizon
    room_file.write_text(yaml.safe_dump(data, sort_keys=False))


# ---------------------------------------------------------------- 1. the example labyrinths build and round-trip


@pytest.mark.parametrize("k", [1, 2, 3, 4])
def test_example_labyrinths_build_round_trip_and_open_exactly_the_connected_doors(k):
    path = LABYRINTHS[k - 1]
    lay = load_layout(path)
    lab = raw(path)
    back = layout_from_dict(yamlio.load(layout_text(lay)))
    assert back == lay
    assert back.rooms == lay.rooms and len(lay.rooms) == len(lay.subsystems) > 0
    assert back.names == lay.names
    # the grid: n x m rooms of 7 x 7 sharing walls
    cols = 1 + max(p["at"][0] for p in lab["place"])
    rws = 1 + max(p["at"][1] for p in lab["place"])
    assert lay.shape == (cols * STEP + 1, rws * STEP + 1)
    # every door cell of every placed room: 'D' where the file connects it, '#' otherwise
    connected = {d for pair in lab["connect"] for d in pair}
    seen = 0
    for p in lab["place"]:
        room = raw_room(path.parent / lab["rooms"], p["room"])
        ox, oy = p["at"][0] * STEP, p["at"][1] * STEP
        for dn, (dx, dy) in room["doors"].items():
            expected = "D" if f"{p['room']}.{dn}" in connected else "#"
            assert lay.char(ox + dx, oy + dy) == expected, (p["room"], dn)
            seen += 1
    assert seen == 4 * len(lab["place"])
    assert set(lay.doors) == {
        (origin_of(lab, d.split(".")[0])[0] + dx, origin_of(lab, d.split(".")[0])[1] + dy)
        for d in connected
        for dx, dy in [raw_room(path.parent / lab["rooms"], d.split(".")[0])["doors"][d.split(".")[1]]]
    }
    # by hand: every labyrinth starts at start's (1, 1) facing east, and the start room's east door is open
    assert lay.initial_state == (1, 1, 0) and lay.char(6, 3) == "D"


def test_specific_door_cells_by_hand():
    one, two = load_layout(LABYRINTHS[0]), load_layout(LABYRINTHS[1])
    # labyrinth 1: start.e (6, 3) meets hall.w; hall.s (6 + 3, 6) meets goal.n; start.s (3, 6) is not connected
    assert one.char(6, 3) == "D" and one.char(9, 6) == "D" and one.char(3, 6) == "#"
    # hall.e (12, 3) lies on the map border, goal.w (6, 9) is closed in labyrinth 1 ...
    assert one.char(12, 3) == "#" and one.char(6, 9) == "#"
    # ... while labyrinth 2 connects start.s with hall.n at (3, 6) and hall.e with goal.w at (6, 9)
    assert two.char(3, 6) == "D" and two.char(6, 9) == "D"
    # the goal point (4, 4) of the goal room at grid [1, 1] is global (10, 10), in every direction
    assert one.target == {(10, 10, d) for d in range(4)} and one.char(10, 10) == "G"
    # lava of the lava room at grid [1, 0] of labyrinth 2: local (3, 2), (4, 4), (1, 5)
    assert set(two.lava) == {(9, 2), (10, 4), (7, 5)}
    # the subsystems whose ends are open: labyrinth 1 has exactly the one route
    assert set(one.names) == {"start.start-e", "hall.w-s", "goal.n-goal"}
    assert one.subsystem("hall.w-s").entry == {(6, 3, 0)} and one.subsystem("hall.w-s").exit == {(9, 6, 1)}
    ref = one.room("hall.w-s")
    assert (ref.room, ref.entry, ref.exit, ref.origin, ref.size, ref.key) == (
        "hall",
        "w",
        "s",
        (6, 0),
        (7, 7),
        "hall/w-s",
    )


# ---------------------------------------------------------------- 2. bad input


LAB1 = raw(LABYRINTHS[0])


def write_lab(tmp: Path, changes: dict | None = None, rooms: dict | None = None) -> Path:
    """Labyrinth 1 with top-level fields replaced, next to a copy of the rooms with some room files replaced."""
    shutil.copytree(TRANSFER / "rooms", tmp / "rooms", dirs_exist_ok=True)
    for name, text in (rooms or {}).items():
        (tmp / "rooms" / f"{name}.yaml").write_text(text)
    data = {**LAB1, **(changes or {})}
    path = tmp / "bad.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


SMALL_HALL = """name: hall
map: |
  ##D##
  #...#
  D...D
  #...#
  ##D##
doors: {n: [2, 0], w: [0, 2], e: [4, 2], s: [2, 4]}
horizon: 20
subsystems:
  - {entry: w, exit: s}
"""

INNER_DOOR = """name: hall
map: |
  ###D###
  #.....#
  #..D..#
  D.....D
  #.....#
  #.....#
  ###D###
doors: {n: [3, 0], e: [6, 3], s: [3, 6], w: [0, 3], x: [3, 2]}
horizon: 40
subsystems:
  - {entry: w, exit: s}
"""

START_ON_WALL = (TRANSFER / "rooms" / "start.yaml").read_text().replace("cell: [1, 1]", "cell: [0, 1]")

PLACE = LAB1["place"]
BAD_LABYRINTHS = [
    ({"connect": [["start.e", "hall.w"], ["start.s", "goal.n"]]}, {}, "do not meet"),
    ({"place": [*PLACE, {"room": "lava", "at": [0, 0]}]}, {}, "overlap"),
    ({"place": [*PLACE, {"room": "nosuchroom", "at": [0, 1]}]}, {}, "room file not found"),
    ({"place": [*PLACE, {"room": "hall", "at": [0, 1]}]}, {}, "placed twice"),
    ({"connect": [["start.e", "hall.west"], ["hall.s", "goal.n"]]}, {}, "has no door 'west'"),
    ({}, {"hall": SMALL_HALL}, "one size"),
    ({}, {"hall": INNER_DOOR}, "must lie on the border"),
    ({}, {"start": START_ON_WALL}, "not a floor cell"),
]


@pytest.mark.parametrize(("changes", "rooms", "needle"), BAD_LABYRINTHS, ids=[b[2] for b in BAD_LABYRINTHS])
def test_bad_labyrinths_name_the_problem(tmp_path, changes, rooms, needle):
    path = write_lab(tmp_path, changes, rooms)
    with pytest.raises(LayoutError) as info:
        load_layout(path)
    message = str(info.value)
    assert needle in message and "\n" not in message, message
    # and at the command line: exit 2, one line on stderr, nothing on stdout
    for args in (("env", "show", path), ("run", path, "--observation", "local", "--out", tmp_path / "run")):
        rc, out, err = main_inprocess(*args)
        assert rc == 2, (args, out, err)
        assert out == "" and len(err.splitlines()) == 1 and "Traceback" not in err, err
        assert err.startswith("vcrl: error: ") and needle in err, err
    assert not (tmp_path / "run").exists()


def test_bad_input_names_the_room_and_door(tmp_path):
    path = write_lab(tmp_path, {"connect": [["start.e", "hall.w"], ["start.s", "goal.n"]]})
    with pytest.raises(LayoutError, match=r"start\.s at \[3, 6\] and goal\.n at \[9, 6\] do not meet"):
        load_layout(path)
    path = write_lab(tmp_path, {"place": [*PLACE, {"room": "lava", "at": [0, 0]}]})
    with pytest.raises(LayoutError, match=r"rooms start and lava overlap: both are placed at \[0, 0\]"):
        load_layout(path)


def test_bad_labyrinth_in_a_real_process(tmp_path):
    path = write_lab(tmp_path, {"connect": [["start.e", "hall.w"], ["hall.s", "goal.s"]]})
    proc = run_vcrl("env", "show", path)
    assert proc.returncode == 2, proc
    assert proc.stdout == "" and len(proc.stderr.splitlines()) == 1 and "Traceback" not in proc.stderr
    assert "do not meet" in proc.stderr


# ---------------------------------------------------------------- 3. soundness of the local model


def test_oracle_local_layout_and_features_agree_with_the_local_model():
    """The hand-built local layout has the local model's dynamics (values agree for a good and the uniform policy),
    and the features are the hand-written coordinate shift."""
    for k, name in subsystems_of_examples():
        lay, full, models = labyrinth(k)
        m = models[name]
        oracle, to_local = oracle_local_layout(LABYRINTHS[k - 1], name)
        for table in (greedy_local(m), np.full((m.mdp.n_states, 3), 1 / 3)):
            rows = table[[m.mdp.index[to_local(s)] for s in oracle.states]]
            assert local_value(m, table) == pytest.approx(subsystem_infimum(oracle, rows, name), abs=1e-12)
        by_hand = [
            m.mdp.index[s] if s is not None else m.mdp.index[(0, 0, 0)]
            for s in oracle_features(LABYRINTHS[k - 1], name, full.states)
        ]
        assert list(m.features(full.states)) == by_hand
        # the greedy policy is a good one: the example rooms are passable with high probability (lava.n-e, whose
        # entry faces a lava cell, is the hardest)
        assert local_value(m, greedy_local(m)) > 0.9, (k, name)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    mix=st.sampled_from([0.0, 0.05, 0.3, 1.0]),
    concentration=st.sampled_from([0.1, 1.0, 10.0]),
)
def test_local_success_is_a_lower_bound_on_the_full_labyrinth(seed, mix, concentration):
    """Soundness (the module's coupling claim): for a local policy table, the exact local success from the entry
    is at most the exact success in the full labyrinth of the same policy, for every room subsystem."""
    rng = np.random.default_rng(seed)
    for k, name in subsystems_of_examples():
        lay, full, models = labyrinth(k)
        m = models[name]
        noise = rng.dirichlet(np.full(3, concentration), size=m.mdp.n_states)
        table = (1 - mix) * greedy_local(m) + mix * noise
        local = local_value(m, table)
        # the policy on the full model: each state's row is that of its local state (outside the room, the
        # padded corner's row: arbitrary, the local model has failed there)
        rows = [m.mdp.index[s] if s is not None else 0 for s in oracle_features(LABYRINTHS[k - 1], name, full.states)]
        full_table = table[rows]
        exact_full = subsystem_success(full, lay.subsystem(name), full_table).infimum
        assert local <= exact_full + 1e-12, (k, name, local, exact_full)
        # the brute-force oracle agrees on the full model
        assert subsystem_infimum(lay, full_table, name) == pytest.approx(exact_full, abs=1e-12)


def test_soundness_is_strict_where_an_open_door_lets_a_run_come_back():
    """Labyrinth 2 opens the start room's south door: a uniform walker that steps out and back in succeeds in the
    labyrinth but fails in the local model, so the labyrinth's value is strictly higher; in labyrinth 1 that door
    is a wall, which is still better than the local model's failure cell."""
    values = {}
    for k in (1, 2):
        lay, full, models = labyrinth(k)
        m = models["start.start-e"]
        table = np.full((m.mdp.n_states, 3), 1 / 3)
        values[k] = subsystem_infimum(lay, table[m.features(full.states)], "start.start-e")
        assert values[k] > local_value(m, table) + 1e-6
    # the uniform walker's brute-force local value, from the room file alone
    oracle, to_local = oracle_local_layout(LABYRINTHS[0], "start.start-e")
    v = reach_probabilities(oracle, np.full((len(oracle.states), 3), 1 / 3), oracle.target, 40)
    m = labyrinth(1)[2]["start.start-e"]
    assert v[oracle.initial_state] == pytest.approx(local_value(m, np.full((m.mdp.n_states, 3), 1 / 3)), abs=1e-12)
    assert 0 < v[oracle.initial_state] < min(values.values())


# ---------------------------------------------------------------- 4. fingerprints


SHARED = {
    "start.start-e": (1, 2, 3, 4),
    "goal.n-goal": (1, 2, 3, 4),
    "goal.w-goal": (2, 3, 4),
    "lava.w-s": (2, 4),
    "pillars.w-e": (3, 4),
}


@pytest.mark.parametrize("name", sorted(SHARED))
def test_one_room_subsystem_has_one_fingerprint_and_one_local_success(name):
    models = [labyrinth(k)[2][name] for k in SHARED[name]]
    assert len({m.fingerprint for m in models}) == 1
    assert len({str(m.describe()) for m in models}) == 1
    rng = np.random.default_rng(7)
    table = 0.7 * greedy_local(models[0]) + 0.3 * rng.dirichlet(np.ones(3), size=models[0].mdp.n_states)
    values = [local_value(m, table) for m in models]
    assert len(set(values)) == 1, values  # exactly equal
    # and by the oracle from the room file (the same for every placement)
    oracle, to_local = oracle_local_layout(LABYRINTHS[SHARED[name][-1] - 1], name)
    rows = table[[models[0].mdp.index[to_local(s)] for s in oracle.states]]
    assert values[0] == pytest.approx(subsystem_infimum(oracle, rows, name), abs=1e-12)


def test_different_subsystems_have_different_fingerprints():
    prints = {}
    for k, name in subsystems_of_examples():
        prints.setdefault(name, set()).add(labyrinth(k)[2][name].fingerprint)
    assert all(len(v) == 1 for v in prints.values())
    everything = [next(iter(v)) for v in prints.values()]
    assert len(set(everything)) == len(everything) == 13


def lava_model(tmp: Path, cell=None, horizon: int | None = None, lab: int = 2):
    """lava.w-s's local model in labyrinth `lab`, from a copy of the examples with the lava room edited."""
    root = copy_example(tmp)
    if cell is not None or horizon is not None:
        set_cell(root / "rooms" / "lava.yaml", cell or (1, 1), "L" if cell else ".", horizon)
    lay = load_layout(root / f"labyrinth-{lab}.yaml")
    return local_model(lay, "lava.w-s"), root


def test_a_reachable_change_changes_the_fingerprint_and_is_named(tmp_path):
    original = labyrinth(2)[2]["lava.w-s"]
    # (5, 1) is floor in the lava room, 8 steps from the west door (5 forward, a turn, 2 forward): within T_c = 40
    changed, root = lava_model(tmp_path / "a", cell=(5, 1))
    assert raw_room(root / "rooms", "lava")["map"].split("\n")[1] == "#....L#"
    assert changed.fingerprint != original.fingerprint
    why = fingerprint_difference(changed.describe(), original.describe())
    assert "local state (5, 1, " in why, why
    assert "fail here, floor there" in why, why
    assert fingerprint_difference(original.describe(), original.describe()) == "no difference"
    # the change is real: the greedy policy of the original room loses by the lava
    table = greedy_local(original)
    assert local_value(changed, table) < local_value(original, table)
    # labyrinth 4 places the edited room too: the same new fingerprint there
    four, _ = lava_model(tmp_path / "b", cell=(5, 1), lab=4)
    assert four.fingerprint == changed.fingerprint


def test_a_change_beyond_reach_within_the_horizon_keeps_the_fingerprint(tmp_path):
    """With T_c = 7 the west door's run reaches (4, 1) at step 7 at the earliest (4 forward, a turn, 2 forward),
    and (5, 1) only at step 8: lava at (5, 1) is invisible to every local policy, lava at (4, 1) is not."""
    base, _ = lava_model(tmp_path / "base", horizon=7)
    far, _ = lava_model(tmp_path / "far", cell=(5, 1), horizon=7)
    near, _ = lava_model(tmp_path / "near", cell=(4, 1), horizon=7)
    assert base.horizon == 7
    assert far.fingerprint == base.fingerprint
    assert near.fingerprint != base.fingerprint
    assert "local state (4, 1, 3)" in fingerprint_difference(near.describe(), base.describe())
    # equal fingerprints, equal local success, exactly, for any policy; a 7-step route exists (3 east, turn,
    # 3 south), so the values are not all zero
    rng = np.random.default_rng(3)
    for table in (greedy_local(base), rng.dirichlet(np.ones(3), size=base.mdp.n_states)):
        assert local_value(far, table) == local_value(base, table)
    assert local_value(base, greedy_local(base)) > 0.3
    # the far cell is really in the room: with the default horizon it does change the fingerprint
    assert lava_model(tmp_path / "far40", cell=(5, 1))[0].fingerprint != labyrinth(2)[2]["lava.w-s"].fingerprint


# ---------------------------------------------------------------- fuzz: bad input is one LayoutError, never a crash

_JSONISH = st.recursive(
    st.none() | st.booleans() | st.integers(-3, 9) | st.floats(allow_nan=True) | st.text("#.LDSGnsew0123 ", max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.sampled_from(["n", "s", "e", "w", "x"]), inner, max_size=3)
    ),
    max_leaves=12,
)
_ROOM_KEYS = ["name", "map", "doors", "points", "horizon", "subsystems", "bogus"]
_LAB_KEYS = ["name", "rooms", "place", "connect", "start", "goal", "slip", "delta", "task_horizon", "bogus"]


def _mutated(base: dict, keys: list[str], data) -> dict:
    """`base` with some keys dropped and some replaced by arbitrary JSON-like values."""
    out = dict(base)
    for k in data.draw(st.lists(st.sampled_from(keys), max_size=3, unique=True), label="replace"):
        out[k] = data.draw(_JSONISH, label=k)
    for k in data.draw(st.lists(st.sampled_from(keys), max_size=2, unique=True), label="drop"):
        out.pop(k, None)
    return out


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_a_mangled_room_file_is_a_layout_error_or_a_room(data):
    from vcrl.envs.rooms import Room, room_from_dict

    base = yaml.safe_load((TRANSFER / "rooms" / "lava.yaml").read_text())
    mangled = _mutated(base, _ROOM_KEYS, data)
    try:
        room = room_from_dict(mangled, "fuzz.yaml")
    except LayoutError as exc:
        assert "\n" not in str(exc) and str(exc).startswith("fuzz.yaml: ")
    else:
        assert isinstance(room, Room) and room.subsystems


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_a_mangled_labyrinth_file_is_a_layout_error_or_a_layout(data):
    from vcrl.envs.rooms import labyrinth_from_dict

    base = yaml.safe_load((TRANSFER / "labyrinth-3.yaml").read_text())
    mangled = _mutated(base, _LAB_KEYS, data)
    try:
        lay = labyrinth_from_dict(mangled, "fuzz.yaml", base=TRANSFER)
    except LayoutError as exc:
        assert "\n" not in str(exc)
    else:
        assert lay.rooms and all(lay.room(c.name) is not None for c in lay.subsystems)
