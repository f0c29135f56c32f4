"""Layouts as data: the built-in labyrinth reproduces the paper's, and every malformed layout fails clearly."""

from __future__ import annotations

import copy
from dataclasses import replace
from pathlib import Path

import pytest
import yaml

from vcrl.envs.layout import FLOOR, LAVA, WALL, LayoutError, layout_from_dict, load_layout, start_distribution
from vcrl.envs.tabular import tabular_model
from vcrl.spec import CompositionError, Spec, SpecError, Task, load_spec, validate

# The shared description of the discrete labyrinth (paper, Figures 2 and 3; Section 6.1).
DOORS = {(5, 2), (3, 5), (10, 5), (14, 5), (5, 10), (3, 15), (16, 15)}
LAVA_CELLS = {(2, 7), (3, 7), (4, 7), (6, 8), (7, 8), (3, 12), (4, 12), (6, 14), (7, 14)}
TABLE = {
    "c0": ((1, 1, 0), (3, 5, 0)),
    "c1": ((1, 1, 0), (5, 2, 1)),
    "c2": ((5, 2, 1), (10, 5, 1)),
    "c3": ((5, 2, 1), (14, 5, 1)),
    "c4": ((3, 5, 0), (5, 10, 1)),
    "c5": ((5, 10, 1), (3, 15, 1)),
    "c6": ((10, 5, 1), (10, 13, 1)),
    "c7": ((10, 13, 1), (10, 5, 1)),
    "c8": ((14, 5, 1), (16, 15, 1)),
    "c9": ((3, 15, 1), "target"),
    "c10": ((16, 15, 1), (10, 17, 2)),
    "c11": ((10, 17, 2), "target"),
}

LABYRINTH_FILE = Path(__file__).resolve().parent.parent / "vcrl" / "envs" / "layouts" / "labyrinth.yaml"


def raw_non_wall_cells(path: Path) -> set[tuple[int, int]]:
    """(x, y) of every non-'#' character of a layout file's map, read with PyYAML (not vcrl)."""
    rows = yaml.safe_load(path.read_text())["map"].splitlines()
    return {(x, y) for y, row in enumerate(rows) for x, ch in enumerate(row) if ch != "#"}


SMALL = {
    "name": "small",
    "map": "#######\n#S.#..#\n#..D.G#\n#L.#..#\n#######\n",
    "slip": {"probability": 0.1, "convention": "paper"},
    "start_direction": "east",
    "horizon": 20,
    "subsystems": [
        {"name": "a", "entry": "start", "exit": [[3, 2, 0]]},
        {"name": "b", "entry": [[3, 2, 0]], "exit": "target"},
    ],
}


def small(**changes) -> dict:
    data = copy.deepcopy(SMALL)
    for k, v in changes.items():
        if v is None:
            data.pop(k, None)
        else:
            data[k] = v
    return data


def test_builtin_labyrinth_matches_the_paper():
    lay = load_layout("labyrinth")
    assert lay.shape == (20, 20)
    assert set(lay.doors) == DOORS
    assert set(lay.lava) == LAVA_CELLS
    assert lay.goals == ((1, 18),)
    assert lay.initial_state == (1, 1, 0)
    assert lay.target == {(1, 18, d) for d in range(4)}
    assert (lay.slip, lay.convention) == (0.1, "paper")
    # the states are every non-wall cell of the map file in each direction (266 cells, 1064 states)
    cells = raw_non_wall_cells(LABYRINTH_FILE)
    assert set(lay.states) == {(x, y, d) for x, y in cells for d in range(4)}
    assert len(lay.states) == len(set(lay.states)) == 4 * len(cells) == 1064
    assert {(x, y) for x in range(20) for y in range(20) if lay.cells[x, y] != WALL} == cells
    assert all(lay.cells[x, y] == LAVA for x, y in LAVA_CELLS)
    assert all(lay.cells[x, y] == FLOOR for x, y in DOORS)
    assert lay.names == tuple(TABLE)
    for c in lay.subsystems:
        entry, exit_ = TABLE[c.name]
        assert c.entry == {entry}
        assert c.exit == (lay.target if exit_ == "target" else {exit_})
        assert c.horizon == 100
    # c7 returns to c6's entry: the cycle of Figure 2.
    assert lay.subsystem("c7").exit == lay.subsystem("c6").entry == {(10, 5, 1)}


def test_dead_end_room_has_one_door():
    lay = load_layout("labyrinth")
    inside = {(x, y) for x in range(9, 13) for y in range(6, 15)}
    assert all(lay.cells[x, y] == FLOOR for x, y in inside)
    ring = {(x, y) for x in range(8, 14) for y in range(5, 16)} - inside
    assert {(x, y) for x, y in ring if lay.cells[x, y] != WALL} == {(10, 5)}


def test_builtin_spec_equals_the_hlm_spec():
    spec = load_layout("labyrinth").spec()
    ref = load_spec("labyrinth")
    assert spec.task == ref.task
    assert spec.subsystems == ref.subsystems
    assert load_layout("labyrinth").spec(delta=0.2).task.delta == 0.2


def test_user_layout_file_and_shorthands(tmp_path):
    path = tmp_path / "rooms.yaml"
    data = small()
    data["subsystems"][1]["entry"] = [[3, 2]]  # a cell: all four directions, of which b can only be entered in
    data["subsystems"][1]["horizon"] = 7  # the one a exits in (vcrl.spec.restrict_entries)
    path.write_text(yaml.safe_dump(data))
    lay = load_layout(path)
    assert lay.source == str(path)
    assert lay.shape == (7, 5)
    assert lay.initial_state == (1, 1, 0)
    assert lay.target == {(5, 2, d) for d in range(4)}
    assert lay.subsystem("b").entry == {(3, 2, 0)}
    assert [c.horizon for c in lay.subsystems] == [20, 7]
    assert lay.task_horizon == 4 * 7 * 5
    spec = lay.spec()
    assert spec.task.initial_state == (1, 1, 0) and spec.task.target == lay.target
    assert spec.names == ("a", "b")
    assert spec.subsystem("b").entry == {(3, 2, 0)} and spec.subsystem("b").horizon == 7
    assert spec.subsystem("a").exit == {(3, 2, 0)}
    assert load_layout(lay) is lay


def test_list_map_slip_shorthand_and_explicit_fields():
    lay = layout_from_dict(
        small(
            map=["#####", "#S.G#", "#####"],
            slip=0.2,
            initial_state=[1, 1, 2],
            start_direction=None,
            target=[[3, 1, 0], [3, 1, 1]],
            task_horizon=9,
            subsystems=[{"name": "a", "entry": "start", "exit": "target"}],
        )
    )
    assert (lay.slip, lay.convention, lay.initial_state, lay.task_horizon) == (0.2, "paper", (1, 1, 2), 9)
    assert lay.target == {(3, 1, 0), (3, 1, 1)}


def test_start_distribution():
    lay = layout_from_dict(small())
    assert start_distribution(lay, "a")[0] == ((1, 1, 0),)
    assert start_distribution(lay, None)[0] == ((1, 1, 0),)
    states, p = start_distribution(lay, "a", {(1, 1, 0): 1.0, (2, 2, 3): 3.0})
    assert states == ((1, 1, 0), (2, 2, 3)) and list(p) == [0.25, 0.75]
    with pytest.raises(LayoutError, match="not a floor state"):
        start_distribution(lay, "a", {(1, 3, 0): 1.0})  # lava
    with pytest.raises(LayoutError, match="non-negative"):
        start_distribution(lay, "a", {(1, 1, 0): 0.0})


BAD = [
    (small(map="#######\n#S.#..#\n#..x.G#\n#L.#..#\n#######"), r"unknown map character 'x' at \(x=3, y=2\)"),
    (small(map="#######\n#S.#..#\n#..D.G##\n#L.#..#\n#######"), r"ragged: row y=2 has 8 characters, row y=0 has 7"),
    (small(map="#######\n#S.#..#\n...D.G#\n#L.#..#\n#######"), r"border must be wall: \(x=0, y=2\)"),
    (small(map="#######\n#S.#.S#\n#..D.G#\n#L.#..#\n#######"), r"2 start cells"),
    (
        small(map="#######\n#..#..#\n#..D.G#\n#L.#..#\n#######"),
        r"no 'initial_state' field and the map has no single 'S'",
    ),
    (small(map="#######\n#S.#..#\n#..D..#\n#L.#..#\n#######"), r"target is 'goal' but the map has no goal cell"),
    (small(map=""), r"the map is empty"),
    (small(map="##\n##"), r"at least 3 x 3"),
    (small(map=5), r"'map' must be a block string"),
    (small(initial_state=[3, 1, 0], start_direction=None), r"the initial state \[3, 1, 0\] is on a wall"),
    (small(initial_state=[2, 1, 0]), r"not on the start cell 'S' at \[1, 1\]"),
    (small(initial_state=[2, 1]), r"initial_state must be a state \[x, y, d\]"),
    (small(start_direction="up"), r"start_direction must be 0..3"),
    (
        small(subsystems=[{"name": "a", "entry": [[3, 1, 0]], "exit": "target"}]),
        r"'a': entry state \[3, 1, 0\] is on a wall",
    ),
    (
        small(
            subsystems=[
                {"name": "a", "entry": "start", "exit": [[0, 0, 0]]},
                {"name": "b", "entry": [[3, 2, 0]], "exit": "target"},
            ]
        ),
        r"'a': exit state \[0, 0, 0\] is on a wall",
    ),
    (
        small(
            subsystems=[
                {"name": "a", "entry": "start", "exit": [[1, 3, 0]]},
                {"name": "b", "entry": [[3, 2, 0]], "exit": "target"},
            ]
        ),
        r"'a': exit state \[1, 3, 0\] is on lava",
    ),
    (
        small(subsystems=[{"name": "a", "entry": "start", "exit": [[9, 2, 0]]}]),
        r"\[9, 2, 0\] lies outside the 7 x 5 map",
    ),
    (small(subsystems=[{"name": "a", "entry": "start", "exit": [[2, 2, 4]]}]), r"\[2, 2, 4\] has direction 4"),
    (small(target=[[0, 2, 0]]), r"the target state \[0, 2, 0\] is on a wall"),
    (
        small(target=[[4, 1, 0]], subsystems=[{"name": "a", "entry": "start", "exit": [[5, 2, 0]]}]),
        r"target set is not the exit set of any subsystem",
    ),
    (
        small(
            subsystems=[
                {"name": "a", "entry": "start", "exit": [[3, 2, 0], [3, 2, 1]]},
                {"name": "b", "entry": [[3, 2, 0]], "exit": "target"},
            ]
        ),
        r"'a' and 'b' are not composable",
    ),
    (
        small(subsystems=[{"name": "a", "entry": [[2, 2, 0]], "exit": "target"}]),
        r"the initial state \(1, 1, 0\) lies in no subsystem's entry set",
    ),
    (small(map=None), r"has no 'map' field"),
    (small(slip=None), r"has no 'slip' field"),
    (small(subsystems=None), r"has no 'subsystems' field"),
    (small(subsystems=[]), r"'subsystems' must be a non-empty list"),
    (small(subsystems=[{"name": "a", "entry": "start"}]), r"subsystem 'a' has no 'exit' field"),
    (small(subsystems=[{"entry": "start", "exit": "target"}]), r"subsystem '#0' has no 'name' field"),
    (
        small(subsystems=[{"name": "a", "entry": "start", "exit": "targte"}]),
        r"exit set of subsystem 'a' must be a list of states or one of",
    ),
    (
        small(subsystems=[{"name": "a", "entry": [], "exit": "target"}]),
        r"entry set of subsystem 'a' must be a non-empty list",
    ),
    (small(subsystems=[{"name": "a", "entry": [[1, 1, "e"]], "exit": "target"}]), r"must be \[x, y, d\] or a cell"),
    (
        small(subsystems=[{"name": "a", "entry": "start", "exit": "target", "horizn": 3}]),
        r"'a' has unknown fields: horizn",
    ),
    (small(subsystems=["a"]), r"subsystem #0 must be a mapping"),
    (
        small(subsystems=[{"name": None, "entry": "start", "exit": "target"}]),
        r"subsystem #0: 'name' must be a non-empty string",
    ),
    (small(horizon=None), r"subsystem 'a' has no 'horizon'"),
    (small(horizon=0), r"'a' needs a positive integer horizon, got 0"),
    (
        small(
            subsystems=[
                {"name": "a", "entry": "start", "exit": "target"},
                {"name": "a", "entry": "start", "exit": "target"},
            ]
        ),
        r"'a' is used twice",
    ),
    (small(slip={"probability": 1.5}), r"slip probability must be a number in \[0, 1\]"),
    (small(slip={"convention": "paper"}), r"the slip has no 'probability' field"),
    (small(slip={"probability": 0.1, "convention": "gaussian"}), r"unknown slip convention 'gaussian'"),
    (small(slip={"probability": 0.1, "kind": "x"}), r"unknown slip fields: kind"),
    (small(delta=2), r"delta must be a number in \[0, 1\]"),
    (small(task_horizon=-1), r"task_horizon must be a positive integer"),
    (small(task_horizon=None) | {"task_horizon": None}, r"task_horizon must be a positive integer, got null"),
    (small(slipp=0.1), r"unknown layout fields: slipp"),
    ([1, 2], r"a layout must be a mapping"),
]


@pytest.mark.parametrize("data,message", BAD, ids=[m for _, m in BAD])
def test_layout_errors_are_one_line(data, message):
    with pytest.raises(LayoutError, match=message) as info:
        layout_from_dict(data, source="bad.yaml")
    text = str(info.value)
    assert "\n" not in text
    assert text.startswith("bad.yaml: ")  # every message names its file, the non-mapping one too


def test_layout_errors_reach_the_cli_as_spec_errors(tmp_path, capsys):
    """The CLI turns SpecError into exit 2 and one line, so a layout error must be one (LayoutError < SpecError)."""
    from vcrl.cli import main

    assert issubclass(LayoutError, SpecError)
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(small(subsystems=None)))
    capsys.readouterr()
    assert main(["env", "export-mdp", str(bad)]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.splitlines() == [f"vcrl: error: {bad}: the layout has no 'subsystems' field"]
    # control: the good layout exports (rc 0) through the same path
    good = tmp_path / "good.yaml"
    good.write_text(yaml.safe_dump(small()))
    assert main(["env", "export-mdp", str(good), "--json"]) == 0


def test_composition_error_reuses_validate_message():
    data = next(d for d, m in BAD if "not composable" in m)
    with pytest.raises(LayoutError) as info:
        layout_from_dict(data, source="bad.yaml")
    a, b = layout_from_dict(small()).subsystems
    bad_a = replace(a, exit=frozenset({(3, 2, 0), (3, 2, 1)}))
    spec = Spec(Task((1, 1, 0), frozenset({(5, 2, d) for d in range(4)})), (bad_a, b))
    with pytest.raises(CompositionError) as ref:
        validate(spec)
    assert str(info.value) == f"bad.yaml: {ref.value}"
    assert isinstance(info.value.__cause__, CompositionError)


def test_direct_construction_is_validated():
    lay = layout_from_dict(small())
    with pytest.raises(LayoutError, match="ragged"):
        replace(lay, rows=(*lay.rows[:-1], "###"))
    with pytest.raises(LayoutError, match="unknown slip convention"):
        replace(lay, convention="gauss")
    # a valid replacement is accepted and changes the dynamics: at slip 0.1 the chosen action happens
    # w.p. 1 - 0.1 = 0.9 under `paper` and 1 - 0.1 + 0.1 / 3 = 0.9333... under `uniform` (redraw from all 3)
    i = lay.states.index((1, 1, 0))
    assert tabular_model(lay).probs[i, 2, 2] == pytest.approx(0.9, abs=1e-15)
    assert tabular_model(replace(lay, convention="uniform")).probs[i, 2, 2] == pytest.approx(0.9 + 0.1 / 3, abs=1e-15)


def test_file_errors(tmp_path):
    with pytest.raises(LayoutError, match="layout not found: nowhere.yaml"):
        load_layout("nowhere.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("map: [unclosed\n")
    with pytest.raises(LayoutError, match=r"not valid YAML at line"):
        load_layout(bad)
    ok = tmp_path / "ok.yaml"
    ok.write_text(yaml.safe_dump(small(name=None)))
    assert load_layout(ok).name == "ok"
