"""The R x R grid labyrinths (vcrl.envs.grid): as many subsystems as the count by hand, every one of them
achievable (Storm's sigma* > 0, an oracle independent of the generator's own connectivity check), seeded, the
same from files as in memory, and `vcrl env grid` never overwrites."""

from __future__ import annotations

import pytest
from conftest import storm_caps
from test_cli_run import assert_one_line_error
from test_icrl_common import main_inprocess

from vcrl.envs.grid import DOORS, INSIDE, grid_labyrinth, room_dicts, subsystem_count, write_grid
from vcrl.envs.layout import load_layout


def by_hand(r: int) -> int:
    """Inner rooms 4 open doors (12 ordered pairs), rim rooms 3 (6), corners 2 (2); the start room has one
    subsystem per open door from its start point (2), the goal room one per open door to its goal (2)."""
    return 12 * (r - 2) ** 2 + 6 * 4 * (r - 2) + 2 * 2 + 2 + 2


@pytest.mark.parametrize("r", [2, 3, 4, 6])
def test_the_grid_has_the_subsystems_counted_by_hand(r):
    spec = grid_labyrinth(r).spec()
    assert len(spec.subsystems) == by_hand(r) == subsystem_count(r)
    assert len(set(spec.names)) == len(spec.names)


def test_the_counts_the_docstring_states():
    assert [subsystem_count(r) for r in (3, 5, 10, 11, 20, 30)] == [44, 188, 968, 1196, 4328, 10088]
    assert [by_hand(r) for r in (10, 30)] == [968, 10088]


def test_every_subsystem_of_a_grid_is_achievable_by_storm(tmp_path):
    """Storm's optimal bounded reach from every entry state within T_c: positive for each of the 44 subsystems
    (walls and lava never cut a door from another), and below 1 for some (lava under slip)."""
    path = write_grid(tmp_path, 3, seed=0)
    caps = storm_caps(path)
    assert len(caps) == 44
    assert min(caps.values()) > 0.5
    assert any(v < 1 - 1e-9 for v in caps.values())


def test_rooms_have_walls_and_lava_but_never_on_a_door_path():
    rooms = room_dicts(6, seed=1)
    inner = [r for n, r in rooms.items() if n not in ("r0_0", "r5_5")]
    maps = [r["map"].splitlines() for r in inner]
    inside = [row[1:-1] for rows in maps for row in rows[1:-1]]
    assert sum(r.count("L") for r in inside) > 0 and sum(r.count("#") for r in inside) > 0
    for rows in maps:
        for (x, y), (dx, dy) in zip(DOORS.values(), INSIDE.values()):
            assert rows[y][x] == "D" and rows[dy][dx] == "."


def test_the_same_seed_gives_the_same_grid_and_another_seed_another():
    assert grid_labyrinth(4, seed=2).rows == grid_labyrinth(4, seed=2).rows
    assert grid_labyrinth(4, seed=2).rows != grid_labyrinth(4, seed=3).rows


def test_the_written_files_are_the_layout_in_memory(tmp_path):
    path = write_grid(tmp_path, 4, seed=5)
    from_files, in_memory = load_layout(path), grid_labyrinth(4, seed=5)
    assert from_files.rows == in_memory.rows
    assert from_files.spec().names == in_memory.spec().names
    assert from_files.initial_state == in_memory.initial_state and from_files.target == in_memory.target


@pytest.mark.parametrize(
    "args, needle",
    [
        (["1"], "must be at least 2"),
        (["3", "--walls", "0.4", "--lava", "0.3"], "walls + lava < 0.6"),
    ],
)
def test_bad_grid_arguments_are_one_line(tmp_path, args, needle):
    rc, out, err = main_inprocess("env", "grid", *args, "--out", tmp_path / "g")
    assert_one_line_error(rc, out, err, needle)
    assert not (tmp_path / "g").exists()


def test_env_grid_never_overwrites(tmp_path):
    rc, out, err = main_inprocess("env", "grid", "3", "--out", tmp_path)
    assert rc == 0 and "44 subsystems" in out, err
    before = (tmp_path / "grid-3.yaml").read_text()
    rc, out, err = main_inprocess("env", "grid", "3", "--seed", "9", "--out", tmp_path)
    assert_one_line_error(rc, out, err, "already exists")
    assert (tmp_path / "grid-3.yaml").read_text() == before
