"""Large rooms labyrinths, generated: an R x R grid of rooms with doors, walls and lava (benchmarks, tests, scale).

`grid_labyrinth(size, seed)` places `size`**2 rooms of 7 x 7 cells on a
grid, each room with a door in the middle of every side; neighbouring rooms
are connected door to door, and a door on the grid's rim stays wall.  The
start room (north-west corner) and the goal room (south-east corner) are
plain halls; every other room gets, from `seed`, interior walls (each free
interior cell with probability `walls`) and lava (probability `lava`),
redrawn until the four door cells inside the room are connected by floor.
A room with d open doors has d (d - 1) door-to-door subsystems, the start
room one per open door from its start point and the goal room one per open
door to its goal cell, so the count grows as about 12 R**2:

    R           3    5    10     11     20     30
    subsystems  44  188  968  1,196  4,328  10,088

(`subsystem_count`, checked by tests/test_grid.py against the built layout).
Routes may cycle (a room can be crossed east to west and back), which the
HLM and the decomposition handle.  The rooms are data (`room_dicts`, in the
room-file format of `vcrl.envs.rooms`) and `write_grid` writes them and the
labyrinth file to a directory, for `vcrl run` or `vcrl plan`
(`examples/grid/`: R = 3 and 5, seed 0, written by `vcrl env grid`).
"""

from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np

from vcrl import yamlio
from vcrl.envs.layout import Layout
from vcrl.envs.rooms import labyrinth_from_dict, room_from_dict

ROOM = 7  # cells per side, walls included
DOORS = {"n": (3, 0), "e": (6, 3), "s": (3, 6), "w": (0, 3)}
INSIDE = {"n": (3, 1), "e": (5, 3), "s": (3, 5), "w": (1, 3)}  # the floor cell inside each door
START, GOAL = (1, 1), (5, 5)
HORIZON = 40  # T_c of every subsystem, as the suite's halls
MAX_DRAWS = 1000


def room_name(i: int, j: int) -> str:
    return f"r{i}_{j}"


def _open_doors(i: int, j: int, size: int) -> list[str]:
    return [d for d, ok in (("n", j > 0), ("e", i < size - 1), ("s", j < size - 1), ("w", i > 0)) if ok]


def _connected(grid: list[list[str]], cells: list[tuple[int, int]]) -> bool:
    """Whether every cell of `cells` is reachable from the first over floor ('.'), 4-neighbours."""
    seen, todo = {cells[0]}, deque([cells[0]])
    while todo:
        x, y = todo.popleft()
        for nx, ny in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if (nx, ny) not in seen and grid[ny][nx] == ".":
                seen.add((nx, ny))
                todo.append((nx, ny))
    return all(c in seen for c in cells)


def _room_map(rng: np.random.Generator, walls: float, lava: float) -> list[str]:
    keep = set(INSIDE.values()) | {(3, 3)}
    for _ in range(MAX_DRAWS):
        grid = [["#"] * ROOM for _ in range(ROOM)]
        for y in range(1, ROOM - 1):
            for x in range(1, ROOM - 1):
                u = rng.random()
                grid[y][x] = "." if (x, y) in keep else "#" if u < walls else "L" if u < walls + lava else "."
        if _connected(grid, list(INSIDE.values())):
            break
    else:  # pragma: no cover -- with walls + lava < 0.6 a draw connects within a few tries
        raise ValueError(f"no connected room in {MAX_DRAWS} draws with walls {walls} and lava {lava}")
    for d, (x, y) in DOORS.items():
        grid[y][x] = "D"
    return ["".join(r) for r in grid]


def room_dicts(size: int, seed: int = 0, walls: float = 0.15, lava: float = 0.1) -> dict[str, dict]:
    """Every room of the grid as a room file's contents (name -> dict), drawn from `seed`."""
    if isinstance(size, bool) or not isinstance(size, int) or size < 2:
        raise ValueError(f"size must be an integer >= 2, got {size!r}")
    if not (0.0 <= walls and 0.0 <= lava and walls + lava < 0.6):
        raise ValueError(f"walls and lava must be >= 0 with walls + lava < 0.6, got {walls} and {lava}")
    rng = np.random.default_rng(seed)
    plain = ["#" * ROOM] + ["#" + "." * (ROOM - 2) + "#"] * (ROOM - 2) + ["#" * ROOM]
    plain = ["".join("D" if (x, y) in DOORS.values() else c for x, c in enumerate(row)) for y, row in enumerate(plain)]
    rooms = {}
    for j in range(size):
        for i in range(size):
            name, doors = room_name(i, j), _open_doors(i, j, size)
            room: dict = {"name": name, "doors": {d: list(c) for d, c in DOORS.items()}, "horizon": HORIZON}
            if (i, j) == (0, 0):
                room |= {"map": plain, "points": {"start": {"cell": list(START), "direction": "east"}}}
                room["subsystems"] = [{"entry": "start", "exit": d} for d in doors]
            elif (i, j) == (size - 1, size - 1):
                room |= {"map": plain, "points": {"goal": list(GOAL)}}
                room["subsystems"] = [{"entry": d, "exit": "goal"} for d in doors]
            else:
                room["map"] = _room_map(rng, walls, lava)
                room["subsystems"] = [{"entry": a, "exit": b} for a in doors for b in doors if a != b]
            room["map"] = "\n".join(room["map"]) + "\n"
            rooms[name] = room
    return rooms


def labyrinth_dict(size: int, slip: float = 0.1, delta: float = 0.05) -> dict:
    """The labyrinth file's contents: the grid's places and door connections, start and goal."""
    connect = []
    for j in range(size):
        for i in range(size):
            if i < size - 1:
                connect.append([f"{room_name(i, j)}.e", f"{room_name(i + 1, j)}.w"])
            if j < size - 1:
                connect.append([f"{room_name(i, j)}.s", f"{room_name(i, j + 1)}.n"])
    return {
        "name": f"grid-{size}",
        "rooms": f"grid-{size}-rooms",
        "place": [{"room": room_name(i, j), "at": [i, j]} for j in range(size) for i in range(size)],
        "connect": connect,
        "start": f"{room_name(0, 0)}.start",
        "goal": f"{room_name(size - 1, size - 1)}.goal",
        "slip": {"probability": slip, "convention": "paper"},
        "delta": delta,
    }


def grid_labyrinth(size: int, seed: int = 0, walls: float = 0.15, lava: float = 0.1) -> Layout:
    """The R x R grid labyrinth as a layout (see the module docstring)."""
    rooms = {n: room_from_dict(d, f"grid room {n}") for n, d in room_dicts(size, seed, walls, lava).items()}
    return labyrinth_from_dict(labyrinth_dict(size), f"grid-{size} (seed {seed})", rooms_given=rooms)


def subsystem_count(size: int) -> int:
    """Subsystems of the R x R grid: d (d - 1) per inner room with d open doors, plus the start's and goal's."""
    total = 0
    for j in range(size):
        for i in range(size):
            d = len(_open_doors(i, j, size))
            total += d if (i, j) in ((0, 0), (size - 1, size - 1)) else d * (d - 1)
    return total


def write_grid(out: str | Path, size: int, seed: int = 0, walls: float = 0.15, lava: float = 0.1) -> Path:
    """Write the grid as files: OUT/grid-R.yaml and its rooms in OUT/grid-R-rooms/; returns the labyrinth file."""
    out = Path(out)
    rooms_dir = out / f"grid-{size}-rooms"
    rooms_dir.mkdir(parents=True, exist_ok=True)
    note = f"# generated by vcrl.envs.grid: size {size}, seed {seed}, walls {walls}, lava {lava}\n"
    dump = lambda data: yamlio.dump(data, sort_keys=False, default_flow_style=None, width=120)
    for name, room in room_dicts(size, seed, walls, lava).items():
        room = dict(room)
        rows = room.pop("map").splitlines()
        text = note + f"name: {room.pop('name')}\nmap: |\n" + "".join(f"  {r}\n" for r in rows) + dump(room)
        (rooms_dir / f"{name}.yaml").write_text(text)
    path = out / f"grid-{size}.yaml"
    path.write_text(note + dump(labyrinth_dict(size)))
    return path
