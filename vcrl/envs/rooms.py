"""Rooms and rooms labyrinths as data, and the local model of each room subsystem (task transfer, Section 6.4).

A room file is a local map with named doors, named points and the room's
subsystems (entry -> exit, doors or points)::

    name: hall
    map: |                      # '#' wall, '.' floor, 'L' lava, 'D' door (on the border, not a corner)
      ###D###
      #.....#
      D..L..D
      #.....#
      ###D###
    doors: {n: [3, 0], w: [0, 2], e: [6, 2], s: [3, 4]}   # every D cell, named, local [x, y]
    points: {start: {cell: [1, 1], direction: east}, goal: [5, 3]}   # optional
    horizon: 50                 # default T_c of the room's subsystems
    subsystems:
      - {entry: w, exit: e}
      - {entry: start, exit: s, horizon: 60}

A labyrinth file places rooms on a grid and connects their doors::

    name: transfer-1
    rooms: rooms                # the directory of room files NAME.yaml, relative to this file
    place:
      - {room: start, at: [0, 0]}
      - {room: hall, at: [1, 0]}
    connect:
      - [start.e, hall.w]       # two doors of neighbouring rooms on the same cell
    start: start.start          # room.point: the initial state (a point with a direction)
    goal: hall.goal             # room.point: the target (its cell, every direction)
    slip: {probability: 0.1, convention: paper}
    delta: 0.05

Every room of a labyrinth has one size; neighbours share their wall row or
column, so the room at grid cell [i, j] has its local (0, 0) at global
(i * (width - 1), j * (height - 1)).  A connected door is open floor, every
other door is wall.  The layout built from it holds, for each room and each
of its subsystems whose entry is an open door (or the start point) and
whose exit is an open door (or the goal point), the subsystem
`ROOM.ENTRY-EXIT`: it enters on the door cell facing into the room and
exits on the exit door facing out (the next room's entry state), or on
the goal cell.  Its identity (room, entry, exit) is kept across labyrinths.

The local model of a room subsystem (`local_model`) is the room alone:
its cells as the labyrinth has them, every door other than the entry and
exit made a failure cell, and a failure ring around the room.  Any run of
the full labyrinth agrees with the local model until the local model
fails (it leaves the room, or steps on another door), so a policy that
observes only its room position succeeds in the labyrinth at least as
often as in the local model, from every entry state (the coupling behind
transfer).  Its `fingerprint` hashes what the local model can reach from
the entry within T_c, so two placements with one fingerprint give every
local policy the same local success, exactly.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from vcrl import yamlio
from vcrl.envs.layout import (
    DIRECTIONS,
    FLOOR,
    LAVA,
    Layout,
    LayoutError,
    RoomRef,
    _check_keys,
    _number,
    layout_from_dict,
)
from vcrl.envs.layout import _pair as _cell
from vcrl.envs.tabular import grid_model
from vcrl.mdp import TabularMDP

ROOM_CHARS = "#.LD"
_ROOM_FIELDS = {"name", "description", "map", "doors", "points", "horizon", "subsystems"}
_ROOM_SUB_FIELDS = {"entry", "exit", "horizon"}
_LAB_FIELDS = {"name", "description", "rooms", "place", "connect", "start", "goal", "slip", "delta", "task_horizon"}
_PLACE_FIELDS = {"room", "at"}


@dataclass(frozen=True)
class Room:
    """A room file: map rows, named doors and points (local cells), and its subsystems."""

    name: str
    rows: tuple[str, ...]
    doors: tuple[tuple[str, tuple[int, int]], ...]
    points: tuple[tuple[str, tuple[int, int, int | None]], ...]  # (name, (x, y, direction or None))
    subsystems: tuple[tuple[str, str, int], ...]  # (entry, exit, horizon)
    source: str = ""

    @property
    def size(self) -> tuple[int, int]:
        return len(self.rows[0]), len(self.rows)

    def door(self, name: str) -> tuple[int, int] | None:
        return dict(self.doors).get(name)

    def point(self, name: str) -> tuple[int, int, int | None] | None:
        return dict(self.points).get(name)


def inward(cell: tuple[int, int], size: tuple[int, int]) -> int:
    """The direction from a border door into the room (0 east, 1 south, 2 west, 3 north)."""
    (x, y), h = cell, size[1]
    return 1 if y == 0 else 3 if y == h - 1 else 0 if x == 0 else 2


def _horizon(value: Any, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise LayoutError(f"{what} must be a positive integer, got {value!r}")
    return value


def room_from_dict(data: Any, source: str) -> Room:
    """Build and check a `Room` from parsed YAML; every problem is one LayoutError line naming `source`."""
    w = f"{source}: "
    if not isinstance(data, Mapping):
        raise LayoutError(f"{w}a room must be a mapping with map, doors and subsystems")
    _check_keys(data, _ROOM_FIELDS, "room fields", w)
    for key in ("map", "doors", "subsystems"):
        if key not in data:
            raise LayoutError(f"{w}the room has no '{key}' field")
    name = str(data.get("name") or Path(source).stem)
    raw_map = data["map"]
    if not isinstance(raw_map, str):
        raise LayoutError(f"{w}'map' must be a block string")
    rows = tuple(r.rstrip("\r") for r in raw_map.strip("\n").split("\n"))
    width, height = len(rows[0]), len(rows)
    if width < 3 or height < 3:
        raise LayoutError(f"{w}the room must be at least 3 x 3, got {width} x {height}")
    for y, row in enumerate(rows):
        if len(row) != width:
            raise LayoutError(f"{w}the map is ragged: row y={y} has {len(row)} characters, row y=0 has {width}")
        for x, c in enumerate(row):
            if c not in ROOM_CHARS:
                raise LayoutError(
                    f"{w}unknown room character {c!r} at (x={x}, y={y}); use one of {' '.join(ROOM_CHARS)}"
                )
            border = x in (0, width - 1) or y in (0, height - 1)
            corner = x in (0, width - 1) and y in (0, height - 1)
            if border and c not in "#D":
                raise LayoutError(f"{w}the room's border must be wall or door: (x={x}, y={y}) is {c!r}")
            if c == "D" and (not border or corner):
                raise LayoutError(f"{w}door (x={x}, y={y}) must lie on the border, not inside or on a corner")
    raw_doors = data["doors"]
    if not isinstance(raw_doors, Mapping) or not raw_doors:
        raise LayoutError(f"{w}doors must be a non-empty mapping of names to cells [x, y]")
    doors = {str(n): _cell(c, f"{w}door {n}") for n, c in raw_doors.items()}
    marked = {(x, y) for y, row in enumerate(rows) for x, c in enumerate(row) if c == "D"}
    for n, (x, y) in doors.items():
        if (x, y) not in marked:
            raise LayoutError(f"{w}door {n} at [{x}, {y}] is not a 'D' cell of the map")
    unnamed = sorted(marked - set(doors.values()))
    if unnamed:
        raise LayoutError(f"{w}the 'D' cell {list(unnamed[0])} is not named under doors")
    if len(set(doors.values())) != len(doors):
        raise LayoutError(f"{w}two doors are named on one cell")
    points: dict[str, tuple[int, int, int | None]] = {}
    raw_points = data.get("points") or {}
    if not isinstance(raw_points, Mapping):
        raise LayoutError(f"{w}points must be a mapping of names to cells [x, y] or {{cell, direction}}")
    for n, p in raw_points.items():
        n = str(n)
        if n in doors:
            raise LayoutError(f"{w}point {n} has the name of a door")
        if isinstance(p, Mapping):
            _check_keys(p, {"cell", "direction"}, "point fields", f"{w}point {n}: ")
            x, y = _cell(p.get("cell"), f"{w}point {n}: cell")
            d = p.get("direction")
            if d is not None:
                if isinstance(d, str) and d.lower() in DIRECTIONS:
                    d = DIRECTIONS[d.lower()]
                elif isinstance(d, bool) or not isinstance(d, int) or not 0 <= d < 4:
                    raise LayoutError(f"{w}point {n}: direction must be 0..3 or east/south/west/north, got {d!r}")
        else:
            (x, y), d = _cell(p, f"{w}point {n}"), None
        if not (0 <= x < width and 0 <= y < height) or rows[y][x] != ".":
            raise LayoutError(f"{w}point {n} at [{x}, {y}] is not a floor cell of the room")
        points[n] = (x, y, d)
    default_h = data.get("horizon")
    raw_subs = data["subsystems"]
    if not isinstance(raw_subs, list) or not raw_subs:
        raise LayoutError(f"{w}'subsystems' must be a non-empty list of {{entry, exit}}")
    subs = []
    for k, raw in enumerate(raw_subs):
        if not isinstance(raw, Mapping):
            raise LayoutError(f"{w}subsystem #{k} must be a mapping with entry and exit")
        _check_keys(raw, _ROOM_SUB_FIELDS, "fields", f"{w}subsystem #{k} has ")
        entry, exit_ = str(raw.get("entry")), str(raw.get("exit"))
        for side, v in (("entry", entry), ("exit", exit_)):
            if v not in doors and v not in points:
                raise LayoutError(f"{w}subsystem #{k}: {side} {v!r} is neither a door nor a point of the room")
        if entry == exit_:
            raise LayoutError(f"{w}subsystem #{k} enters and exits at {entry}")
        if entry in points and points[entry][2] is None:
            raise LayoutError(f"{w}subsystem #{k} enters at point {entry}, which needs a direction")
        h = raw.get("horizon", default_h)
        if h is None:
            raise LayoutError(f"{w}subsystem {entry}-{exit_} has no horizon (set it there or at the top level)")
        subs.append((entry, exit_, _horizon(h, f"{w}subsystem {entry}-{exit_}: horizon")))
    if len({(e, x) for e, x, _ in subs}) != len(subs):
        raise LayoutError(f"{w}a subsystem (entry, exit) is listed twice")
    return Room(name, rows, tuple(sorted(doors.items())), tuple(sorted(points.items())), tuple(subs), source)


def load_room(path: str | Path) -> Room:
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise LayoutError(f"room file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise LayoutError(f"cannot read room file {path}: {exc}") from None
    try:
        data = yamlio.load(text)
    except yaml.YAMLError as exc:
        raise LayoutError(f"{path}: not valid YAML at {yamlio.describe(exc)}") from None
    return room_from_dict(data, str(path))


def _room_point(value: Any, placed: Mapping[str, Room], what: str, where: str) -> tuple[str, str]:
    if not isinstance(value, str) or value.count(".") != 1:
        raise LayoutError(f"{where}{what} must be ROOM.POINT, got {value!r}")
    room, point = value.split(".")
    if room not in placed:
        raise LayoutError(f"{where}{what} {value!r}: room {room!r} is not placed")
    if placed[room].point(point) is None:
        raise LayoutError(f"{where}{what} {value!r}: room {room} has no point {point!r}")
    return room, point


def _connect(
    connect: Any, rooms: Mapping[str, Room], origin: Mapping[str, tuple[int, int]], grid: list[list[str]], where: str
) -> dict[str, set[str]]:
    """Open every connected door on `grid` (each pair one cell of a shared wall); the open doors per room."""
    opened: dict[str, set[str]] = {n: set() for n in rooms}
    connections = connect or []
    if not isinstance(connections, list):
        raise LayoutError(f"{where}'connect' must be a list of pairs [ROOM.DOOR, ROOM.DOOR]")
    for k, pair in enumerate(connections):
        if not isinstance(pair, list) or len(pair) != 2 or not all(isinstance(d, str) for d in pair):
            raise LayoutError(f"{where}connect #{k} must be a pair [ROOM.DOOR, ROOM.DOOR], got {pair!r}")
        cells = []
        for d in pair:
            if d.count(".") != 1 or d.split(".")[0] not in rooms:
                raise LayoutError(f"{where}connect #{k}: {d!r} is not ROOM.DOOR of a placed room")
            rn, dn = d.split(".")
            dc = rooms[rn].door(dn)
            if dc is None:
                raise LayoutError(f"{where}connect #{k}: room {rn} has no door {dn!r}")
            if dn in opened[rn]:
                raise LayoutError(f"{where}connect #{k}: door {d} is connected twice")
            cells.append((origin[rn][0] + dc[0], origin[rn][1] + dc[1]))
        if cells[0] != cells[1]:
            raise LayoutError(
                f"{where}connect #{k}: doors {pair[0]} at {list(cells[0])} and {pair[1]} at {list(cells[1])} "
                "do not meet (they must be one cell of the wall two neighbouring rooms share)"
            )
        if pair[0].split(".")[0] == pair[1].split(".")[0]:
            raise LayoutError(f"{where}connect #{k}: a door must connect two different rooms")
        for d in pair:
            rn, dn = d.split(".")
            opened[rn].add(dn)
        x, y = cells[0]
        grid[y][x] = "D"
    return opened


def _subsystems(
    rooms: Mapping[str, Room],
    origin: Mapping[str, tuple[int, int]],
    opened: Mapping[str, set[str]],
    start: tuple[str, str, tuple[int, int, int]],
    goal_at: tuple[str, str, tuple[int, int]],
) -> list[dict]:
    """The layout's subsystems: each room subsystem whose entry is an open door or the start point and whose
    exit is an open door or the goal point, as layout-file rows with their room references."""
    s_room, s_point, initial = start
    g_room, g_point, goal = goal_at
    subs: list[dict] = []
    for n, room in rooms.items():
        ox, oy = origin[n]
        ends = {d: "door" for d in opened[n]}
        if n == s_room:
            ends[s_point] = "start"
        if n == g_room:
            ends[g_point] = "goal"
        for entry, exit_, horizon in room.subsystems:
            if ends.get(entry) not in ("door", "start") or ends.get(exit_) not in ("door", "goal"):
                continue
            if ends[entry] == "door":
                ex, ey = room.door(entry)  # type: ignore[misc]
                entry_states = [[ox + ex, oy + ey, inward((ex, ey), room.size)]]
            else:
                entry_states = [list(initial)]
            if ends[exit_] == "door":
                xx, xy = room.door(exit_)  # type: ignore[misc]
                exit_states = [[ox + xx, oy + xy, (inward((xx, xy), room.size) + 2) % 4]]
            else:
                exit_states = [[goal[0], goal[1]]]
            ref = RoomRef(n, entry, exit_, (ox, oy), room.size, room.doors)
            subs.append(
                {
                    "name": f"{n}.{entry}-{exit_}",
                    "entry": entry_states,
                    "exit": exit_states,
                    "horizon": horizon,
                    "room": ref.to_dict(),
                }
            )
    return subs


def labyrinth_from_dict(
    data: Any, source: str = "", base: str | Path = ".", rooms_given: Mapping[str, Room] | None = None
) -> Layout:
    """Build the full layout of a rooms labyrinth (room files are read from `rooms`, relative to `base`, or taken
    from `rooms_given`, room name -> Room, when a generator made them: `vcrl.envs.grid`)."""
    where = f"{source}: " if source else ""
    if not isinstance(data, Mapping):
        raise LayoutError(f"{where}a labyrinth must be a mapping with place, connect, start and goal")
    _check_keys(data, _LAB_FIELDS, "labyrinth fields", where)
    for key in ("place", "start", "goal", "slip"):
        if key not in data:
            raise LayoutError(f"{where}the labyrinth has no '{key}' field")
    name = str(data.get("name") or (Path(source).stem if source else "labyrinth"))
    if not isinstance(data.get("rooms", "rooms"), str):
        raise LayoutError(f"{where}'rooms' must be the directory of the room files, got {data['rooms']!r}")
    room_dir = Path(base) / str(data.get("rooms", "rooms"))
    places = data["place"]
    if not isinstance(places, list) or not places:
        raise LayoutError(f"{where}'place' must be a non-empty list of {{room, at}}")
    rooms: dict[str, Room] = {}
    at: dict[str, tuple[int, int]] = {}
    taken: dict[tuple[int, int], str] = {}
    for k, p in enumerate(places):
        if not isinstance(p, Mapping):
            raise LayoutError(f"{where}place #{k} must be a mapping {{room, at}}")
        _check_keys(p, _PLACE_FIELDS, "fields", f"{where}place #{k} has ")
        rname = p.get("room")
        if not isinstance(rname, str) or not rname or "/" in rname or rname.startswith("."):
            raise LayoutError(f"{where}place #{k}: room must be a room file name, got {rname!r}")
        if rname in rooms:
            raise LayoutError(f"{where}room {rname} is placed twice (a room's subsystems keep one identity)")
        cell = _cell(p.get("at"), f"{where}place #{k} ({rname}): at")
        if min(cell) < 0:
            raise LayoutError(f"{where}place #{k} ({rname}): at must be non-negative, got {list(cell)}")
        if cell in taken:
            raise LayoutError(f"{where}rooms {taken[cell]} and {rname} overlap: both are placed at {list(cell)}")
        if rooms_given is None:
            room = load_room(room_dir / f"{rname}.yaml")
        elif rname in rooms_given:
            room = rooms_given[rname]
        else:
            raise LayoutError(f"{where}place #{k}: no room named {rname!r} was given")
        if room.name != rname:
            raise LayoutError(f"{where}{room.source} names its room {room.name!r}, not {rname!r}")
        rooms[rname], at[rname], taken[cell] = room, cell, rname
    sizes = {r.size for r in rooms.values()}
    if len(sizes) > 1:
        listed = ", ".join(f"{n} {r.size[0]}x{r.size[1]}" for n, r in rooms.items())
        raise LayoutError(f"{where}every room of a labyrinth must have one size, got {listed}")
    (rw, rh) = sizes.pop()
    origin = {n: (i * (rw - 1), j * (rh - 1)) for n, (i, j) in at.items()}
    width = max(i for i, _ in at.values()) * (rw - 1) + rw
    height = max(j for _, j in at.values()) * (rh - 1) + rh
    grid = [["#"] * width for _ in range(height)]
    for n, room in rooms.items():
        ox, oy = origin[n]
        for y, row in enumerate(room.rows):
            for x, c in enumerate(row):
                if c in ".L":
                    grid[oy + y][ox + x] = c
    opened = _connect(data.get("connect"), rooms, origin, grid, where)
    s_room, s_point = _room_point(data["start"], rooms, "start", where)
    g_room, g_point = _room_point(data["goal"], rooms, "goal", where)
    sx, sy, sd = rooms[s_room].point(s_point)  # type: ignore[misc]
    if sd is None:
        raise LayoutError(f"{where}start point {data['start']} needs a direction")
    gx, gy, _ = rooms[g_room].point(g_point)  # type: ignore[misc]
    initial = (origin[s_room][0] + sx, origin[s_room][1] + sy, sd)
    grid[initial[1]][initial[0]] = "S"
    goal = (origin[g_room][0] + gx, origin[g_room][1] + gy)
    if goal == initial[:2]:
        raise LayoutError(f"{where}the start and the goal are one cell")
    grid[goal[1]][goal[0]] = "G"
    subs = _subsystems(rooms, origin, opened, (s_room, s_point, initial), (g_room, g_point, goal))
    if not subs:
        raise LayoutError(f"{where}no room subsystem has both its entry and its exit open")
    flat = {
        "name": name,
        "map": "\n".join("".join(r) for r in grid),
        "slip": data["slip"],
        "initial_state": list(initial),
        "target": "goal",
        "delta": _number(data.get("delta", 0.05)),
        "subsystems": subs,
    }
    if "task_horizon" in data:
        flat["task_horizon"] = data["task_horizon"]
    return layout_from_dict(flat, source=source)


# -- the local model of a room subsystem -------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LocalModel:
    """A room subsystem's room alone, as a grid padded by a failure ring (local cell (x, y) is grid (x+1, y+1)).

    `mdp` has one state per (x, y, d) of the padded grid (walls included, as
    unreachable absorbing states), so the state index is the same function of
    the local position wherever the room is placed: the `local` observation.
    """

    ref: RoomRef
    cells: np.ndarray  # (w + 2, h + 2) FLOOR, WALL, LAVA
    mdp: TabularMDP
    entry: frozenset  # padded local states
    exit: frozenset
    horizon: int
    slip: float
    convention: str

    def to_local(self, state: tuple[int, int, int]) -> tuple[int, int, int] | None:
        """The padded local state of a global state, or None outside the room."""
        return _to_local(self.ref, state)

    def local_starts(self, starts) -> list[tuple[int, int, int]]:
        """The padded local states of start rows (x, y, d) of the labyrinth; ValueError for one outside the room."""
        out = []
        for r in starts:
            x, y, d = (int(v) for v in r)
            local = self.to_local((x, y, d))
            if local is None:
                raise ValueError(f"start state {[x, y, d]} lies outside the room of {self.ref.key}")
            out.append(local)
        return out

    def features(self, states) -> np.ndarray:
        """The local state index of each global state (the policy's input); outside the room, the index of the
        padded corner (0, 0, 0), a failure state the local model never starts from or steps out of."""
        index = self.mdp.index
        return np.array([index.get(self.to_local(s) or (0, 0, 0), 0) for s in states], dtype=np.int32)

    @cached_property
    def reachable(self) -> dict[Any, int]:
        """Every padded local state reachable from the entry within T_c, with its first step count."""
        exit_idx = {self.mdp.index[s] for s in self.exit}
        depth = {self.mdp.index[s]: 0 for s in self.entry}
        frontier = list(depth)
        for t in range(self.horizon):
            nxt = []
            for i in frontier:
                if self.mdp.absorbing[i] or i in exit_idx:
                    continue
                for j in np.unique(self.mdp.next_states[i][self.mdp.probs[i] > 0]):
                    if int(j) not in depth:
                        depth[int(j)] = t + 1
                        nxt.append(int(j))
            frontier = nxt
        return {self.mdp.states[i]: d for i, d in depth.items()}

    def describe(self) -> dict:
        """The canonical description the fingerprint hashes: sizes, slip, T_c, entry, and every reachable
        state's kind (floor, exit, fail) and transitions, all in local cells (the room's (0, 0) is (1, 1))."""
        exit_idx = {self.mdp.index[s] for s in self.exit}
        rows = []
        for s, depth in sorted(self.reachable.items()):
            i = self.mdp.index[s]
            kind = "fail" if self.mdp.absorbing[i] else "exit" if i in exit_idx else "floor"
            moves = []
            if kind == "floor" and depth < self.horizon:
                for a in range(self.mdp.n_actions):
                    out: dict[tuple, float] = {}
                    for j, p in zip(self.mdp.next_states[i, a], self.mdp.probs[i, a], strict=True):
                        if p > 0:
                            out[self.mdp.states[j]] = out.get(self.mdp.states[j], 0.0) + float(p)
                    moves.append([[*map(int, t), repr(p)] for t, p in sorted(out.items())])
            rows.append([*map(int, s), kind, moves])
        return {
            "size": list(self.ref.size),
            "horizon": self.horizon,
            "slip": [repr(float(self.slip)), self.convention],
            "entry": [list(s) for s in sorted(self.entry)],
            "states": rows,
        }

    @cached_property
    def fingerprint(self) -> str:
        """sha256 of `describe()`: equal fingerprints, equal local success of every local policy."""
        text = json.dumps(self.describe(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    def difference(self, theirs: Mapping) -> str:
        """The first difference between this local model and another's `describe()`, in words."""
        return fingerprint_difference(self.describe(), theirs)


def local_model(layout: Layout, name: str) -> LocalModel:
    """The local model of subsystem `name` of a rooms labyrinth (LayoutError if it names no room)."""
    ref = layout.room(name)
    if ref is None:
        raise LayoutError(f"{layout._where}subsystem '{name}' names no room (only a rooms labyrinth's do)")
    (ox, oy), (w, h) = ref.origin, ref.size
    cells = np.full((w + 2, h + 2), LAVA, dtype=np.int8)
    cells[1:-1, 1:-1] = layout.cells[ox : ox + w, oy : oy + h]
    for dname, (dx, dy) in ref.doors:
        if dname not in (ref.entry, ref.exit):
            cells[dx + 1, dy + 1] = LAVA  # another door leads out of the room: a failure here
    states = [(x, y, d) for x in range(w + 2) for y in range(h + 2) for d in range(4)]
    mdp = grid_model(cells, layout.slip, layout.convention, states)
    c = layout.subsystem(name)
    entry = [_to_local(ref, s) for s in c.entry]
    exit_ = [t for t in (_to_local(ref, s) for s in c.exit) if t is not None]
    if any(s is None for s in entry) or not exit_:
        raise LayoutError(f"{layout._where}subsystem '{name}': its entry or exit lies outside its room")
    ends = frozenset(t for t in entry if t is not None), frozenset(exit_)
    if any(cells[x, y] != FLOOR for x, y, _ in ends[0] | ends[1]):
        raise LayoutError(f"{layout._where}subsystem '{name}': its entry or exit is not a floor cell of its room")
    return LocalModel(ref, cells, mdp, *ends, int(c.horizon or 0), layout.slip, layout.convention)


def local_models(layout: Layout) -> dict[str, LocalModel]:
    """Every subsystem's local model (LayoutError, a ValueError, when one of them names no room)."""
    missing = [c.name for c in layout.subsystems if layout.room(c.name) is None]
    if missing:
        raise LayoutError(
            f"observation local needs a rooms labyrinth (vcrl.envs.rooms): subsystem {missing[0]} names no room"
        )
    return {c.name: local_model(layout, c.name) for c in layout.subsystems}


def _to_local(ref: RoomRef, state: tuple[int, int, int]) -> tuple[int, int, int] | None:
    x, y, d = state
    if not ref.contains(x, y):
        return None
    return (x - ref.origin[0] + 1, y - ref.origin[1] + 1, d)


def fingerprint_difference(ours: Mapping, theirs: Mapping) -> str:
    """The first difference between two `LocalModel.describe()` records, in words (local cells)."""
    for key in ("size", "horizon", "slip", "entry"):
        if ours.get(key) != theirs.get(key):
            return f"its {key} is {ours.get(key)} here, {theirs.get(key)} there"
    a: dict[tuple, Any] = {tuple(r[:3]): r for r in ours["states"]}
    b: dict[tuple, Any] = {tuple(r[:3]): r for r in theirs["states"]}
    for s in sorted(set(a) | set(b)):
        where = f"local state ({s[0] - 1}, {s[1] - 1}, {s[2]})"
        if s not in b:
            return f"{where} is reachable here, not there"
        if s not in a:
            return f"{where} is reachable there, not here"
        if a[s][3] != b[s][3]:
            return f"{where} is {a[s][3]} here, {b[s][3]} there"
        if a[s][4] != b[s][4]:
            return f"{where} moves differently here"
    return "no difference"
