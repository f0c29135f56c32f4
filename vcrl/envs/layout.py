"""Gridworld layouts as data: an ASCII map, slip dynamics and a subsystem table.

A layout file (YAML) is the single source of truth for an environment: the
tabular model, the MiniGrid environment and the JAX environment are all built
from a `Layout`.  The built-in `labyrinth` is the paper's discrete labyrinth
(Section 6.1); a user writes another labyrinth as another file.

File format (see vcrl/envs/layouts/labyrinth.yaml)::

    name: my-rooms                  # optional, defaults to the file name
    map: |                          # '#' wall, '.' floor, 'D' open door, 'L' lava,
      #####                         # 'S' start cell, 'G' goal cell; the border is wall
      #S.G#
      #####
    slip: {probability: 0.1, convention: paper}   # or just `slip: 0.1`
    start_direction: east           # or 0..3; used when initial_state is absent
    initial_state: [1, 1, 0]        # optional, defaults to the S cell + start_direction
    target: goal                    # or a list of states; `goal` = every direction at G cells
    delta: 0.05                     # allowed failure probability of the task
    horizon: 100                    # default T_c for subsystems that set none
    task_horizon: 400               # episode length in task mode, default 4 * width * height
    subsystems:
      - {name: c0, entry: start, exit: target, horizon: 50}

A subsystem may name the room it navigates (`room: {name, entry, exit,
origin: [x, y], size: [w, h], doors: {n: [x, y], ...}}`, door cells local to
the room): a rooms labyrinth (`vcrl.envs.rooms`) writes these, and the
`local` observation and task transfer need them.  A file with `place`
instead of `map` is a rooms labyrinth, built into a layout by
`vcrl.envs.rooms`.

A state is [x, y, d] (x east, y south, d 0 east / 1 south / 2 west / 3 north);
in entry, exit and target lists a cell [x, y] stands for its four directions,
and the keywords `start` and `target` stand for the initial state and the
target set.  Every problem raises `LayoutError` with a one-line message.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from vcrl import yamlio
from vcrl.fields import check_keys
from vcrl.spec import Spec, SpecError, Subsystem, Task, restrict_entries, validate

State = tuple[int, int, int]

# Cell kinds, as stored in `Layout.cells` and in the JAX environment's grid.
FLOOR, WALL, LAVA = 0, 1, 2

MAP_CHARS = {"#": "wall", ".": "floor", "D": "door", "L": "lava", "S": "start", "G": "goal"}
DIRECTIONS = {"east": 0, "south": 1, "west": 2, "north": 3}
SLIP_CONVENTIONS = ("paper", "uniform")
BUILTIN_LAYOUTS = {"labyrinth": "labyrinth.yaml", "labyrinth-continuous": "labyrinth-continuous.yaml"}
LAYOUT_DIR = Path(__file__).parent / "layouts"

_TOP_FIELDS = {
    "name",
    "description",
    "map",
    "slip",
    "start_direction",
    "initial_state",
    "target",
    "delta",
    "horizon",
    "task_horizon",
    "subsystems",
}
_SUB_FIELDS = {"name", "entry", "exit", "horizon", "room"}
_ROOM_FIELDS = {"name", "entry", "exit", "origin", "size", "doors"}


class LayoutError(SpecError):
    """A layout file or `Layout` is malformed; the message is one line."""


@dataclass(frozen=True)
class RoomRef:
    """The room a subsystem navigates: its identity (room, entry, exit) and where the room lies.

    `origin` is the global cell of the room's local (0, 0) and `size` its
    (width, height), walls included; `doors` are every door of the room file,
    as (name, (x, y)) in local cells, whether or not this labyrinth opens them.
    The identity (room, entry, exit) is what a subsystem library keys on.
    """

    room: str
    entry: str
    exit: str
    origin: tuple[int, int]
    size: tuple[int, int]
    doors: tuple[tuple[str, tuple[int, int]], ...]

    @property
    def key(self) -> str:
        """The subsystem's identity across labyrinths: 'room/entry-exit'."""
        return f"{self.room}/{self.entry}-{self.exit}"

    def contains(self, x: int, y: int) -> bool:
        """Whether global cell (x, y) lies in the room (walls and doors included)."""
        (ox, oy), (w, h) = self.origin, self.size
        return ox <= x < ox + w and oy <= y < oy + h

    def to_dict(self) -> dict:
        return {
            "name": self.room,
            "entry": self.entry,
            "exit": self.exit,
            "origin": list(self.origin),
            "size": list(self.size),
            "doors": {n: list(c) for n, c in self.doors},
        }


@dataclass(frozen=True)
class Layout:
    """A validated gridworld: map rows (y) of characters (x), slip, task and subsystems.

    Constructing one checks everything (map, states, composability, target), so
    a `Layout` in hand is always usable by every environment.
    """

    name: str
    rows: tuple[str, ...]
    slip: float
    convention: str
    initial_state: State
    target: frozenset
    subsystems: tuple[Subsystem, ...]
    delta: float = 0.05
    task_horizon: int | None = None  # None: 4 * width * height
    source: str = field(default="", compare=False)
    rooms: tuple[tuple[str, RoomRef], ...] = ()  # (subsystem name, the room it navigates), rooms labyrinths only

    def __post_init__(self):
        for name, kind in (("rows", tuple), ("target", frozenset), ("subsystems", tuple), ("rooms", tuple)):
            object.__setattr__(self, name, kind(getattr(self, name)))
        object.__setattr__(self, "initial_state", tuple(self.initial_state))
        _check_rows(self.rows, self._where)
        if self.task_horizon is None:
            object.__setattr__(self, "task_horizon", 4 * self.width * self.height)
        _check_dynamics(self)
        _check_states(self)
        _check_rooms(self)
        try:
            spec = restrict_entries(self._raw_spec(self.delta))
        except LayoutError:
            raise
        except SpecError as exc:
            raise LayoutError(f"{self._where}{exc}") from exc
        # entry sets hold only the states a subsystem can be entered in (vcrl.spec.restrict_entries): a cell written as an
        # entry keeps the facings in which a predecessor exits there (or the initial state)
        object.__setattr__(self, "subsystems", spec.subsystems)

    # -- geometry ---------------------------------------------------------------

    @property
    def width(self) -> int:
        return len(self.rows[0])

    @property
    def height(self) -> int:
        return len(self.rows)

    @property
    def shape(self) -> tuple[int, int]:
        """(width, height): arrays over cells are indexed [x, y]."""
        return self.width, self.height

    def char(self, x: int, y: int) -> str:
        return self.rows[y][x]

    @cached_property
    def cells(self) -> np.ndarray:
        """(width, height) int8 array of FLOOR, WALL or LAVA (doors, S and G are floor)."""
        kind = {"#": WALL, "L": LAVA}
        out = np.array([[kind.get(c, FLOOR) for c in row] for row in self.rows], dtype=np.int8).T
        out.setflags(write=False)
        return out

    def cells_of(self, char: str) -> tuple[tuple[int, int], ...]:
        """Every (x, y) holding map character `char`, sorted by (x, y)."""
        return _cells(self.rows, char)

    @property
    def doors(self) -> tuple[tuple[int, int], ...]:
        return self.cells_of("D")

    def foreign_door_states(self, name: str) -> frozenset:
        """The states on every door cell except subsystem `name`'s entry and exit cells.

        As `vcrl.verify.optimal_subtask_success(..., avoid=...)` they give the
        best success of policies that pass no other door: on the paper's
        labyrinth, how much of c4's sigma* needs a tour through other rooms.
        """
        c = self.subsystem(name)
        own = {(x, y) for x, y, _ in (*c.entry, *c.exit)}
        return frozenset((x, y, d) for x, y in self.doors if (x, y) not in own for d in range(4))

    @property
    def lava(self) -> tuple[tuple[int, int], ...]:
        return self.cells_of("L")

    @property
    def goals(self) -> tuple[tuple[int, int], ...]:
        return self.cells_of("G")

    @cached_property
    def states(self) -> tuple[State, ...]:
        """Every non-wall state (x, y, d), lava included, sorted lexicographically."""
        return tuple(
            (x, y, d) for x in range(self.width) for y in range(self.height) if self.rows[y][x] != "#" for d in range(4)
        )

    # -- task -------------------------------------------------------------------

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.subsystems)

    def subsystem(self, name: str) -> Subsystem:
        for c in self.subsystems:
            if c.name == name:
                return c
        raise KeyError(f"layout '{self.name}' has no subsystem '{name}' (it has {', '.join(self.names)})")

    def room(self, name: str) -> RoomRef | None:
        """The room subsystem `name` navigates (None when the layout does not say)."""
        return dict(self.rooms).get(name)

    def spec(self, delta: float | None = None) -> Spec:
        """The task specification (vcrl.spec.Spec) of this layout, validated."""
        d = self.delta if delta is None else delta
        try:
            return validate(self._raw_spec(d))
        except SpecError as exc:
            raise LayoutError(f"{self._where}{exc}") from exc

    def _raw_spec(self, delta: float) -> Spec:
        task = Task(initial_state=self.initial_state, target=self.target, delta=delta)
        meta = {"name": self.name, "layout": self.source or self.name}
        return Spec(task=task, subsystems=self.subsystems, metadata=meta)

    @property
    def _where(self) -> str:
        return f"{self.source or self.name}: "


# -- start distributions ---------------------------------------------------------


def start_distribution(
    layout: Layout, subsystem: str | None = None, weights: Mapping[Any, float] | None = None
) -> tuple[tuple[tuple[int, int, int], ...], np.ndarray]:
    """(states, probabilities) an episode starts from: uniform on the entry set, or `weights` normalised.

    `subsystem=None` is task mode: the initial state.  States in `weights` may
    be any floor states, so a caller can start from one particular state.
    """
    if weights is None:
        states = tuple(sorted(layout.subsystem(subsystem).entry)) if subsystem else (layout.initial_state,)
        return states, np.full(len(states), 1.0 / len(states))
    states = tuple(tuple(int(v) for v in s) for s in weights)
    w = np.array([float(weights[s]) for s in weights], dtype=np.float64)
    valid = set(layout.states)
    for s in states:
        if s not in valid or layout.cells[s[0], s[1]] == LAVA:
            raise LayoutError(f"start state {list(s)} is not a floor state of layout '{layout.name}'")
    if not len(w) or np.any(w < 0) or w.sum() <= 0 or not np.all(np.isfinite(w)):
        raise LayoutError("start weights must be finite, non-negative and not all zero")
    return states, w / w.sum()


# -- checks ----------------------------------------------------------------------


def _cells(rows: tuple[str, ...], char: str) -> tuple[tuple[int, int], ...]:
    return tuple(sorted((x, y) for y, row in enumerate(rows) for x, c in enumerate(row) if c == char))


def _check_rows(rows: tuple[str, ...], w: str) -> None:
    """The map is a non-empty rectangle of known characters with a wall border and at most one S."""
    if not rows or not rows[0]:
        raise LayoutError(f"{w}the map is empty")
    for y, row in enumerate(rows):
        if len(row) != len(rows[0]):
            raise LayoutError(f"{w}the map is ragged: row y={y} has {len(row)} characters, row y=0 has {len(rows[0])}")
        for x, c in enumerate(row):
            if c not in MAP_CHARS:
                raise LayoutError(f"{w}unknown map character {c!r} at (x={x}, y={y}); use one of {' '.join(MAP_CHARS)}")
    width, height = len(rows[0]), len(rows)
    if width < 3 or height < 3:
        raise LayoutError(f"{w}the map must be at least 3 x 3, got {width} x {height}")
    for y, row in enumerate(rows):
        for x, c in enumerate(row):
            if c != "#" and (x in (0, width - 1) or y in (0, height - 1)):
                raise LayoutError(f"{w}the map border must be wall: (x={x}, y={y}) is {c!r}")
    n_start = len(_cells(rows, "S"))
    if n_start > 1:
        raise LayoutError(f"{w}the map has {n_start} start cells 'S'; at most one is allowed")


def _check_dynamics(lay: Layout) -> None:
    w = lay._where
    p = lay.slip
    if isinstance(p, bool) or not isinstance(p, int | float) or not 0.0 <= p <= 1.0:
        raise LayoutError(f"{w}the slip probability must be a number in [0, 1], got {p!r}")
    if lay.convention not in SLIP_CONVENTIONS:
        raise LayoutError(f"{w}unknown slip convention {lay.convention!r}; use one of {', '.join(SLIP_CONVENTIONS)}")
    th = lay.task_horizon
    if isinstance(th, bool) or not isinstance(th, int) or th <= 0:
        raise LayoutError(f"{w}task_horizon must be a positive integer, got {th!r}")


def _check_state(lay: Layout, s: Any, what: str) -> None:
    w = lay._where
    ok = isinstance(s, tuple) and len(s) == 3 and all(isinstance(v, int) and not isinstance(v, bool) for v in s)
    if not ok:
        raise LayoutError(f"{w}{what} {s!r} is not a state [x, y, d] of integers")
    x, y, d = s
    if not (0 <= x < lay.width and 0 <= y < lay.height):
        raise LayoutError(f"{w}{what} {list(s)} lies outside the {lay.width} x {lay.height} map")
    if not 0 <= d < 4:
        raise LayoutError(f"{w}{what} {list(s)} has direction {d}; directions are 0..3 (east, south, west, north)")
    c = lay.rows[y][x]
    if c == "#":
        raise LayoutError(f"{w}{what} {list(s)} is on a wall")
    if c == "L":
        raise LayoutError(f"{w}{what} {list(s)} is on lava")


def _check_states(lay: Layout) -> None:
    _check_state(lay, lay.initial_state, "the initial state")
    start = lay.cells_of("S")
    if start and start[0] != lay.initial_state[:2]:
        raise LayoutError(
            f"{lay._where}the initial state {list(lay.initial_state)} is not on the start cell 'S' at {list(start[0])}"
        )
    for s in sorted(lay.target):
        _check_state(lay, s, "the target state")
    for c in lay.subsystems:
        for s in sorted(c.entry):
            _check_state(lay, s, f"subsystem '{c.name}': entry state")
        for s in sorted(c.exit):
            _check_state(lay, s, f"subsystem '{c.name}': exit state")


def _check_rooms(lay: Layout) -> None:
    """Room references name subsystems of the layout, lie on the map and hold their subsystem's states."""
    w = lay._where
    for name, ref in lay.rooms:
        if name not in lay.names:
            raise LayoutError(f"{w}a room is given for subsystem '{name}', which the layout does not have")
        (ox, oy), (rw, rh) = ref.origin, ref.size
        if rw < 3 or rh < 3 or ox < 0 or oy < 0 or ox + rw > lay.width or oy + rh > lay.height:
            raise LayoutError(f"{w}subsystem '{name}': its room {ref.room} does not fit on the map")
        c = lay.subsystem(name)
        outside = [list(s) for s in sorted(c.entry) if not ref.contains(s[0], s[1])]
        if outside:
            raise LayoutError(f"{w}subsystem '{name}': entry state {outside[0]} lies outside its room {ref.room}")
        for dname, (dx, dy) in ref.doors:
            if not (0 <= dx < rw and 0 <= dy < rh):
                raise LayoutError(f"{w}subsystem '{name}': door {dname} of room {ref.room} lies outside the room")


# -- reading ---------------------------------------------------------------------


def _direction(value: Any, where: str) -> int:
    if isinstance(value, str) and value.lower() in DIRECTIONS:
        return DIRECTIONS[value.lower()]
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value < 4:
        return value
    raise LayoutError(f"{where}start_direction must be 0..3 or one of {', '.join(DIRECTIONS)}, got {value!r}")


def _state(value: Any, what: str, where: str) -> tuple:
    if not isinstance(value, list | tuple) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise LayoutError(f"{where}{what} must be [x, y, d] or a cell [x, y] of integers, got {value!r}")
    if len(value) not in (2, 3):
        raise LayoutError(f"{where}{what} must be [x, y, d] or a cell [x, y], got {value!r}")
    return tuple(value)


def _state_set(value: Any, what: str, where: str, keywords: Mapping[str, frozenset]) -> frozenset:
    """A list of states or cells, or a keyword; cells [x, y] become their four directions."""
    if isinstance(value, str):
        if value in keywords:
            return keywords[value]
        raise LayoutError(f"{where}{what} must be a list of states or one of {', '.join(keywords)}, got {value!r}")
    if not isinstance(value, list) or not value:
        raise LayoutError(f"{where}{what} must be a non-empty list of states [x, y, d] or cells [x, y]")
    out: set = set()
    for v in value:
        if isinstance(v, str) and v in keywords:
            out |= keywords[v]
            continue
        s = _state(v, f"every element of {what}", where)
        out |= {(*s, d) for d in range(4)} if len(s) == 2 else {s}
    return frozenset(out)


def _number(value: Any) -> Any:
    """PyYAML reads exponent floats without a dot (1e-3) as strings; read those as numbers."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


def _map_rows(value: Any, where: str) -> tuple[str, ...]:
    if isinstance(value, str):
        rows = value.strip("\n").split("\n")
    elif isinstance(value, list) and all(isinstance(r, str) for r in value):
        rows = list(value)
    else:
        raise LayoutError(f"{where}'map' must be a block string or a list of strings")
    return tuple(r.rstrip("\r") for r in rows)


def _check_keys(data: Mapping, known, what: str, prefix: str) -> None:
    """`vcrl.fields.check_keys` as a LayoutError that starts with `prefix`."""
    try:
        check_keys(data, known, what)
    except ValueError as exc:
        raise LayoutError(f"{prefix}{exc}") from None


def layout_from_dict(data: Any, source: str = "") -> Layout:
    """Build and validate a `Layout` from parsed YAML data; `source` names it in errors."""
    where = f"{source}: " if source else ""
    if not isinstance(data, Mapping):
        raise LayoutError(f"{where}a layout must be a mapping with at least 'map' and 'subsystems'")
    _check_keys(data, _TOP_FIELDS, "layout fields", where)
    for key in ("map", "slip", "subsystems"):
        if key not in data:
            raise LayoutError(f"{where}the layout has no '{key}' field")
    name = str(data.get("name") or (Path(source).stem if source else "layout"))
    where = f"{source or name}: "
    rows = _map_rows(data["map"], where)

    slip = data["slip"]
    if isinstance(slip, Mapping):
        _check_keys(slip, ("probability", "convention"), "slip fields", where)
        if "probability" not in slip:
            raise LayoutError(f"{where}the slip has no 'probability' field")
        p, convention = _number(slip["probability"]), slip.get("convention", "paper")
    else:
        p, convention = _number(slip), "paper"

    _check_rows(rows, where)  # first, so that later messages can rely on the map
    if "initial_state" in data:
        init = _state(data["initial_state"], "initial_state", where)
        if len(init) != 3:
            raise LayoutError(f"{where}initial_state must be a state [x, y, d], got {data['initial_state']!r}")
    else:
        starts = _cells(rows, "S")
        if len(starts) != 1:
            raise LayoutError(f"{where}the layout has no 'initial_state' field and the map has no single 'S' cell")
        init = (*starts[0], _direction(data.get("start_direction", "east"), where))
    goal = frozenset((x, y, d) for x, y in _cells(rows, "G") for d in range(4))
    target_raw = data.get("target", "goal")
    if target_raw == "goal" and not goal:
        raise LayoutError(f"{where}the target is 'goal' but the map has no goal cell 'G'")
    target = _state_set(target_raw, "the target", where, {"goal": goal, "start": frozenset({init})})

    raw_subs = data["subsystems"]
    if not isinstance(raw_subs, list) or not raw_subs:
        raise LayoutError(f"{where}'subsystems' must be a non-empty list")
    default_h = data.get("horizon")
    keywords = {"target": target, "goal": goal, "start": frozenset({init})}
    subs = []
    rooms: list[tuple[str, RoomRef]] = []
    for k, raw in enumerate(raw_subs):
        if not isinstance(raw, Mapping):
            raise LayoutError(f"{where}subsystem #{k} must be a mapping with name, entry and exit")
        sname = raw.get("name", f"#{k}")
        _check_keys(raw, _SUB_FIELDS, "fields", f"{where}subsystem '{sname}' has ")
        for key in ("name", "entry", "exit"):
            if key not in raw:
                raise LayoutError(f"{where}subsystem '{sname}' has no '{key}' field")
        if isinstance(raw["name"], bool) or not isinstance(raw["name"], str | int) or raw["name"] == "":
            raise LayoutError(f"{where}subsystem #{k}: 'name' must be a non-empty string, got {raw['name']!r}")
        h = raw.get("horizon", default_h)
        if h is None:
            raise LayoutError(f"{where}subsystem '{sname}' has no 'horizon' (set it there or at the top level)")
        if isinstance(h, bool) or not isinstance(h, int) or h <= 0:
            raise LayoutError(f"{where}subsystem '{sname}' needs a positive integer horizon, got {h!r}")
        if raw.get("room") is not None:
            rooms.append((str(sname), _room_ref(raw["room"], f"{where}subsystem '{sname}': room")))
        subs.append(
            Subsystem(
                name=str(sname),
                entry=_state_set(raw["entry"], f"the entry set of subsystem '{sname}'", where, keywords),
                exit=_state_set(raw["exit"], f"the exit set of subsystem '{sname}'", where, keywords),
                horizon=h,
            )
        )
    delta = _number(data.get("delta", 0.05))
    if isinstance(delta, bool) or not isinstance(delta, int | float) or not 0.0 <= delta <= 1.0:
        raise LayoutError(f"{where}delta must be a number in [0, 1], got {delta!r}")
    task_h = data.get("task_horizon")
    if task_h is None and "task_horizon" in data:
        raise LayoutError(f"{where}task_horizon must be a positive integer, got null")
    return Layout(
        name=name,
        rows=rows,
        slip=float(p) if isinstance(p, int | float) and not isinstance(p, bool) else p,
        convention=convention,
        initial_state=init,
        target=target,
        subsystems=tuple(subs),
        delta=float(delta),
        task_horizon=task_h,
        source=source,
        rooms=tuple(rooms),
    )


def _pair(value: Any, what: str) -> tuple[int, int]:
    if (
        not isinstance(value, list | tuple)
        or len(value) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)
    ):
        raise LayoutError(f"{what} must be a pair of integers, got {value!r}")
    return int(value[0]), int(value[1])


def _room_ref(data: Any, what: str) -> RoomRef:
    if not isinstance(data, Mapping):
        raise LayoutError(f"{what} must be a mapping with {', '.join(sorted(_ROOM_FIELDS))}")
    _check_keys(data, _ROOM_FIELDS, "fields", f"{what} has ")
    missing = sorted(_ROOM_FIELDS - set(data))
    if missing:
        raise LayoutError(f"{what} has no '{missing[0]}' field")
    doors = data["doors"]
    if not isinstance(doors, Mapping):
        raise LayoutError(f"{what}: doors must be a mapping of names to cells [x, y]")
    return RoomRef(
        room=str(data["name"]),
        entry=str(data["entry"]),
        exit=str(data["exit"]),
        origin=_pair(data["origin"], f"{what}: origin"),
        size=_pair(data["size"], f"{what}: size"),
        doors=tuple(sorted((str(n), _pair(c, f"{what}: door {n}")) for n, c in doors.items())),
    )


def layout_to_dict(layout: Layout) -> dict:
    """The layout as layout-file data (`layout_from_dict` reads it back to an equal layout)."""
    rooms = dict(layout.rooms)

    def listed(states) -> list:
        return [list(s) for s in sorted(states)]

    subs = []
    for c in layout.subsystems:
        row: dict[str, Any] = {"name": c.name, "entry": listed(c.entry), "exit": listed(c.exit), "horizon": c.horizon}
        if c.name in rooms:
            row["room"] = rooms[c.name].to_dict()
        subs.append(row)
    return {
        "name": layout.name,
        "map": list(layout.rows),
        "slip": {"probability": layout.slip, "convention": layout.convention},
        "initial_state": list(layout.initial_state),
        "target": listed(layout.target),
        "delta": layout.delta,
        "task_horizon": layout.task_horizon,
        "subsystems": subs,
    }


def layout_text(layout: Layout, note: str = "") -> str:
    """The layout as a layout file (YAML), `note` as its first comment line: what a run records for a rooms
    labyrinth, so that the run rebuilds without the room files."""
    data = layout_to_dict(layout)
    rows = data.pop("map")
    head = (f"# {note}\n" if note else "") + yamlio.dump({"name": data.pop("name")})
    body = yamlio.dump(data, sort_keys=False, default_flow_style=None, width=120)
    return head + "map: |\n" + "".join(f"  {r}\n" for r in rows) + body


def resolve_layout_path(name_or_path: str | Path) -> Path:
    """A built-in layout name ('labyrinth') or a path to a layout file."""
    p = Path(name_or_path)
    if str(name_or_path) in BUILTIN_LAYOUTS and not p.exists():
        return LAYOUT_DIR / BUILTIN_LAYOUTS[str(name_or_path)]
    return p


def load_layout(name_or_path: str | Path | Layout) -> Layout:
    """Read a layout: a built-in name ('labyrinth'), a YAML file path, or a `Layout` (returned as is)."""
    if isinstance(name_or_path, Layout):
        return name_or_path
    path = resolve_layout_path(name_or_path)
    source = str(name_or_path) if str(name_or_path) in BUILTIN_LAYOUTS else str(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        known = ", ".join(BUILTIN_LAYOUTS)
        raise LayoutError(f"layout not found: {name_or_path} (not a file, nor a built-in layout: {known})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise LayoutError(f"cannot read layout file {path}: {exc}") from None
    try:
        data = yamlio.load(text)
    except yaml.YAMLError as exc:
        raise LayoutError(f"{source}: not valid YAML at {yamlio.describe(exc)}") from None
    if isinstance(data, Mapping) and "layout" in data and "map" not in data:  # a ball file (vcrl.envs.ball)
        raise LayoutError(
            f"{source} is a continuous labyrinth (a ball file): `vcrl run` and `vcrl baseline monolithic` take it; "
            f"commands on grids take its layout ({data['layout'] if isinstance(data['layout'], str) else 'inline'})"
        )
    if isinstance(data, Mapping) and "place" in data:  # a rooms labyrinth: rooms placed on a grid
        from vcrl.envs.rooms import labyrinth_from_dict

        return labyrinth_from_dict(data, source=source, base=path.parent)
    return layout_from_dict(data, source=source)
