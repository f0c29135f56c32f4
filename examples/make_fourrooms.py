"""Derive examples/fourrooms.yaml from the grid MiniGrid-FourRooms-v0 generates for one reset seed.

    .venv/bin/python examples/make_fourrooms.py [--seed 0] [--out examples/fourrooms.yaml]

FourRooms is a 19 x 19 grid: walls on the border and along x = 9 and y = 9,
each inner wall with one gap (a hallway) per room side, placed by the seed,
which also places the agent and the goal.  This script reads the generated
grid through `grid.encode()` (MiniGrid's own cell encoding), finds the four
hallways, the agent's start (x, y, d) and the goal, and writes the system
file: one subsystem per room crossed on every simple route of rooms from the
start room to the goal room (start -> hallway, hallway -> hallway,
hallway -> goal).  It prints the grid so that the cells can be checked by eye.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium
import minigrid  # noqa: F401  (registers the MiniGrid ids)
from minigrid.core.constants import OBJECT_TO_IDX

ENV_ID = "MiniGrid-FourRooms-v0"
MID = 9  # the inner walls: x = MID and y = MID
SLIP = {"probability": 0.1, "convention": "paper"}
HORIZON = 30
DELTA = 0.05
# rooms by (column, row) of the 2 x 2 layout; a hallway joins two rooms
ROOMS = {(0, 0): "nw", (1, 0): "ne", (0, 1): "sw", (1, 1): "se"}
DIRS = ">v<^"  # agent_dir 0 east, 1 south, 2 west, 3 north


def room(x: int, y: int) -> str:
    return ROOMS[(int(x > MID), int(y > MID))]


def read_grid(seed: int) -> dict:
    """Hallways {name: (x, y)}, their rooms, the start (x, y, d), the goal (x, y) and the grid as text."""
    env = gymnasium.make(ENV_ID)
    env.reset(seed=seed)
    inner = env.unwrapped
    kinds = inner.grid.encode()[:, :, 0]  # (width, height) object indices
    wall, empty, goal = OBJECT_TO_IDX["wall"], OBJECT_TO_IDX["empty"], OBJECT_TO_IDX["goal"]
    w, h = kinds.shape
    assert (w, h) == (19, 19), (w, h)
    halls: dict[str, tuple[int, int]] = {}
    joins: dict[str, tuple[str, str]] = {}
    for y in range(1, h - 1):  # gaps in the vertical wall x = MID
        if kinds[MID, y] != wall:
            assert kinds[MID, y] == empty and kinds[MID - 1, y] != wall and kinds[MID + 1, y] != wall
            name = "north" if y < MID else "south"
            halls[name], joins[name] = (MID, y), (room(MID - 1, y), room(MID + 1, y))
    for x in range(1, w - 1):  # gaps in the horizontal wall y = MID
        if kinds[x, MID] != wall:
            assert kinds[x, MID] == empty and kinds[x, MID - 1] != wall and kinds[x, MID + 1] != wall
            name = "west" if x < MID else "east"
            halls[name], joins[name] = (x, MID), (room(x, MID - 1), room(x, MID + 1))
    assert sorted(halls) == ["east", "north", "south", "west"], halls
    goals = [(int(x), int(y)) for x in range(w) for y in range(h) if kinds[x, y] == goal]
    assert len(goals) == 1, goals
    start = (int(inner.agent_pos[0]), int(inner.agent_pos[1]), int(inner.agent_dir))
    rows = []
    for y in range(h):
        row = ""
        for x in range(w):
            tag = next((n[0].upper() for n, c in halls.items() if c == (x, y)), None)
            if (x, y) == start[:2]:
                row += DIRS[start[2]]
            elif tag:
                row += tag
            else:
                row += {wall: "#", empty: ".", goal: "G"}[int(kinds[x, y])]
        rows.append(row)
    return {"halls": halls, "joins": joins, "start": start, "goal": goals[0], "map": rows}


def routes(joins: dict[str, tuple[str, str]], start_room: str, goal_room: str) -> list[list[tuple[str, str]]]:
    """Every simple route of rooms from start_room to goal_room, as [(hallway, room entered), ...]."""
    out = []

    def walk(here: str, seen: list[str], path: list[tuple[str, str]]) -> None:
        if here == goal_room:
            out.append(path)
            return
        for hall, (a, b) in sorted(joins.items()):
            there = b if a == here else a if b == here else None
            if there is not None and there not in seen:
                walk(there, [*seen, there], [*path, (hall, there)])

    walk(start_room, [start_room], [])
    return out


def _pad(text: str, comment: str) -> str:
    return f"{text:<34}# {comment}"


def system_text(seed: int) -> str:
    g = read_grid(seed)
    start, goal, halls = g["start"], g["goal"], g["halls"]
    subs: list[tuple[str, str, str]] = []
    for route in routes(g["joins"], room(*start[:2]), room(*goal)):
        stops = ["start", *(hall for hall, _ in route), "goal"]
        for a, b in zip(stops, stops[1:]):
            if (f"{a}_to_{b}", a, b) not in subs:
                subs.append((f"{a}_to_{b}", a, b))
    if room(*start[:2]) == room(*goal):
        raise SystemExit(f"seed {seed}: start and goal share a room; pick another seed")
    lines = [
        f"# MiniGrid-FourRooms-v0 with reset seed {seed}, room to room through its hallways.",
        "# Written by examples/make_fourrooms.py from the generated grid (grid.encode()). Legend: # wall,",
        "# . empty, G goal, N/S/W/E the hallways, the arrow the agent at its start (x right, y down, from 0):",
        "#",
        *(f"#   {row}" for row in g["map"]),
        "#",
        "# T_c (horizon) is vcrl's subsystem horizon, independent of MiniGrid's max_steps (100 here).",
        "name: fourrooms",
        f"env: {{id: {ENV_ID}, seed: {seed}}}",
        "model: minigrid                 # exact: MiniGrid's own step from every (x, y, d), with the slip below",
        f"slip: {{probability: {SLIP['probability']}, convention: {SLIP['convention']}}}   # paper: p/2 to each other action",
        f"delta: {DELTA}",
        f"horizon: {HORIZON}                     # default T_c",
        "initial: start",
        "target: goal",
        "regions:",
        _pad(f"  start: {{states: [[{start[0]}, {start[1]}, {start[2]}]]}}", "the agent's (x, y, d) after reset"),
        *(
            _pad(f"  {n}: {{cells: [[{x}, {y}]]}}", f"hallway between rooms {g['joins'][n][0]} and {g['joins'][n][1]}")
            for n, (x, y) in sorted(halls.items())
        ),
        _pad(f"  goal: {{cells: [[{goal[0]}, {goal[1]}]]}}", f"in room {room(*goal)}; every direction"),
        "subsystems:",
        *(f"  - {{name: {n}, entry: {a}, exit: {b}}}" for n, a, b in subs),
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("fourrooms.yaml"))
    args = ap.parse_args()
    text = system_text(args.seed)
    args.out.write_text(text)
    print(text, end="")


if __name__ == "__main__":
    main()
