"""The continuous labyrinth (Section 6.3): a ball rolled by a horizontal force, built from a layout file.

A ball file names a discrete layout and the physics; the map, lava, doors
and subsystem table are the layout's own, so one file describes both
experiments:

    name: labyrinth-continuous
    layout: labyrinth          # a built-in layout name, or a path relative to this file
    physics:
      cell: 2.0                # metres per map cell
      mass: 1.0                # kg
      radius: 0.25             # the ball's radius, m
      timestep: 0.02           # s per physics step (Unity's fixed step)
      decision_steps: 5        # physics steps per decision (the authors' Unity code)
      damping: 0.5             # rolling friction: a viscous force -damping * velocity, N s/m
      force: 1.0               # the force's bound, N (the paper: magnitude <= 1 N)
      action: disc             # disc: force * a / max(1, |a|) (the paper); box: force * a per component (Unity, force 3)
      walls: merged            # merged: runs of wall cells as rectangles; cells: one box per wall cell (rooms)
    entry: {radius: 0.5, speed: 0.5}   # entry states: uniform within 0.5 m of the entry point, speed <= 0.5 m/s
    exit: {radius: 0.5, speed: 0.5}    # success: within 0.5 m of the exit point at a speed <= 0.5 m/s
    reward: {progress: 0.3, brake: 1.0}   # the training reward (`Reward`; the default is the paper's)
    horizon: 250               # T_c of every subsystem, in decisions
    task_horizon: 2000         # decisions per episode of the whole task (the monolithic baseline)

Geometry: map cell (i, j) (column i, row j) is the square [i s, (i+1) s] x
[-(j+1) s, -j s] of the floor plane, s = `cell`, so the map reads the same
from above with y pointing north.  Walls become boxes (`walls: merged`: runs
of wall cells merged into rectangles; `walls: cells`: one box per wall cell,
so that the boxes near a room are the same wherever the room is placed,
which task transfer needs, `vcrl.envs.ball_local`), lava cells become regions that end an episode as a
failure once the ball's centre is in one at any physics step, and each
subsystem's entry and exit are the centres of its layout entry and exit
cells (the goal: the G cell).  Entry and exit conditions are discs of the
ball's centre with a speed condition; a subsystem's entry set must contain
every state its predecessors exit in (entry radius >= exit radius, entry
speed >= exit speed), so that the HLM's composition is sound.  The paper
starts subsystems at rest; that is not composable with its own exit
condition (speed <= 0.5 m/s), so the default entry speed is the exit's.

Every problem raises `BallError` (a `LayoutError`) with one line: regions
that overlap a wall or lava, a ball wider than a corridor, radii, forces,
masses or times that are not positive.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from vcrl import yamlio
from vcrl.envs.layout import Layout, LayoutError, load_layout

ACTIONS = ("disc", "box")
WALLS = ("merged", "cells")
_TOP = {"name", "description", "layout", "physics", "entry", "exit", "reward", "horizon", "task_horizon"}


class BallError(LayoutError):
    """A ball file is malformed or physically impossible; the message is one line."""


@dataclass(frozen=True)
class Physics:
    """The ball and the floor (defaults documented in the module docstring)."""

    cell: float = 2.0
    mass: float = 1.0
    radius: float = 0.25
    timestep: float = 0.02
    decision_steps: int = 5
    damping: float = 0.5
    force: float = 1.0
    action: str = "disc"
    wall_height: float = 0.5
    walls: str = "merged"

    @property
    def decision_time(self) -> float:
        """Seconds per decision."""
        return self.timestep * self.decision_steps

    @property
    def top_speed(self) -> float:
        """The speed at which the largest force balances the rolling friction (m/s)."""
        scale = math.sqrt(2.0) if self.action == "box" else 1.0
        return self.force * scale / self.damping if self.damping > 0 else math.inf


@dataclass(frozen=True)
class Condition:
    """A disc of the ball's centre, of `radius` around a point, at a speed <= `speed`."""

    radius: float = 0.5
    speed: float = 0.5


@dataclass(frozen=True)
class Reward:
    """A subsystem episode's reward: `success` on reaching the exit, `lava` (ending it) on lava, and per decision
    otherwise -distance * d (d the straight distance to the exit point, m) plus the potential-based shaping
    progress * (phi(after) - phi(before)), phi = -(path length to the exit around walls and lava)
    - brake * speed * max(0, 1 - path length / cell) (`vcrl.envs.ball_sim.judge`).  The paper's reward:
    success 1, lava -1, distance 1e-4, progress 0.  Only training sees the reward: certificates count exits."""

    success: float = 1.0
    lava: float = -1.0
    distance: float = 1.0e-4
    progress: float = 0.0
    brake: float = 0.0


@dataclass(frozen=True)
class BallSubsystem:
    """A subsystem of the continuous labyrinth: from the entry point's disc to the exit point's, within T_c."""

    name: str
    entry: str  # point names (the HLM's states)
    exit: str
    horizon: int  # T_c, in decisions


@dataclass(frozen=True)
class BallLabyrinth:
    """The continuous labyrinth: layout, physics, named points and subsystems."""

    name: str
    layout: Layout = field(repr=False)
    physics: Physics
    entry: Condition
    exit: Condition
    points: Mapping[str, tuple[float, float]]  # point name -> (x, y) in metres
    subsystems: tuple[BallSubsystem, ...]
    start: str  # the point the task starts at
    goal: str  # the target point
    task_horizon: int
    reward: Reward = Reward()
    source: str = ""
    text: str = field(default="", repr=False)  # the ball file as read (recorded by runs)
    # rectangles (x0, y0, x1, y1), m: an episode also fails once the ball's centre is within its radius of one
    # (a room's local model, `vcrl.envs.ball_local`; a ball file has none)
    guards: tuple[tuple[float, float, float, float], ...] = ()

    @property
    def size(self) -> tuple[float, float]:
        """(width, height) of the floor in metres."""
        return self.layout.width * self.physics.cell, self.layout.height * self.physics.cell

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.subsystems)

    def subsystem(self, name: str) -> BallSubsystem:
        for c in self.subsystems:
            if c.name == name:
                return c
        raise KeyError(f"no subsystem {name!r} (subsystems: {', '.join(self.names)})")

    @cached_property
    def lava_mask(self) -> np.ndarray:
        """(height, width) booleans: the map's lava cells."""
        return np.array([[c == "L" for c in row] for row in self.layout.rows])

    @cached_property
    def wall_mask(self) -> np.ndarray:
        return np.array([[c == "#" for c in row] for row in self.layout.rows])

    def cell_of(self, xy) -> tuple[np.ndarray, np.ndarray]:
        """Map (column, row) of positions (..., 2), as integer arrays (may fall outside the map)."""
        p = np.asarray(xy, dtype=np.float64)
        s = self.physics.cell
        return np.floor(p[..., 0] / s).astype(np.int64), np.floor(-p[..., 1] / s).astype(np.int64)

    def in_lava(self, xy) -> np.ndarray:
        """Whether each position's ball centre lies on a lava cell (outside the map counts as lava) or within the
        ball's radius of a guard."""
        i, j = self.cell_of(xy)
        h, w = self.lava_mask.shape
        inside = (i >= 0) & (i < w) & (j >= 0) & (j < h)
        out = ~inside | self.lava_mask[np.clip(j, 0, h - 1), np.clip(i, 0, w - 1)]
        if self.guards:
            p = np.asarray(xy, dtype=np.float64)
            r2 = self.physics.radius**2
            for x0, y0, x1, y1 in self.guards:
                dx = np.maximum(np.maximum(x0 - p[..., 0], 0.0), p[..., 0] - x1)
                dy = np.maximum(np.maximum(y0 - p[..., 1], 0.0), p[..., 1] - y1)
                out = out | (dx * dx + dy * dy <= r2)
        return out

    def wall_rects(self) -> list[tuple[float, float, float, float]]:
        """Walls as (x0, y0, x1, y1) rectangles in metres: row runs merged with identical runs below them
        (`walls: merged`), or one per wall cell (`walls: cells`)."""
        if self.physics.walls == "cells":
            return [self._rect((i, j, i, j)) for j, i in zip(*np.nonzero(self.wall_mask), strict=True)]
        return [self._rect(r) for r in _merge_runs(self.wall_mask)]

    def lava_rects(self) -> list[tuple[float, float, float, float]]:
        return [self._rect(r) for r in _merge_runs(self.lava_mask)]

    def _rect(self, cells: tuple[int, int, int, int]) -> tuple[float, float, float, float]:
        i0, j0, i1, j1 = cells  # inclusive cell ranges
        s = self.physics.cell
        return (i0 * s, -(j1 + 1) * s, (i1 + 1) * s, -j0 * s)

    def spec(self, delta: float | None = None):
        """The task as a `vcrl.spec.Spec` over point names (the HLM's states, Section 4.1)."""
        from vcrl.spec import Spec, Subsystem, Task

        subs = tuple(Subsystem(c.name, frozenset({c.entry}), frozenset({c.exit}), c.horizon) for c in self.subsystems)
        task = Task(self.start, frozenset({self.goal}), float(self.layout.delta if delta is None else delta))
        return Spec(task, subs, {"name": self.name, "ball": self.source})


def _merge_runs(mask: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Cover the True cells by rectangles (i0, j0, i1, j1): each row's maximal runs, merged downwards while
    the row below has the same run."""
    open_: dict[tuple[int, int], int] = {}  # (i0, i1) -> first row
    out = []
    h, w = mask.shape
    for j in range(h + 1):
        runs: set[tuple[int, int]] = set()
        if j < h:
            i = 0
            while i < w:
                if mask[j, i]:
                    k = i
                    while k + 1 < w and mask[j, k + 1]:
                        k += 1
                    runs.add((i, k))
                    i = k + 1
                else:
                    i += 1
        for run in list(open_):
            if run not in runs:
                out.append((run[0], open_.pop(run), run[1], j - 1))
        for run in runs:
            open_.setdefault(run, j)
    return sorted(out)


def _positive(value: Any, what: str, source: str, integer: bool = False) -> Any:
    kind = int if integer else (int, float)
    if isinstance(value, bool) or not isinstance(value, kind) or not math.isfinite(value) or value <= 0:
        raise BallError(f"{source}: {what} must be a positive {'integer' if integer else 'number'}, got {value!r}")
    return value


def _section(data: Any, cls, source: str, what: str):
    if data is None:
        return cls()
    if not isinstance(data, Mapping):
        raise BallError(f"{source}: {what} must be a mapping, got {type(data).__name__}")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise BallError(
            f"{source}: unknown {what} key(s) {', '.join(map(str, unknown))} (known: {', '.join(sorted(known))})"
        )
    values = {}
    for f in fields(cls):
        if f.name not in data:
            continue
        v = data[f.name]
        if f.name in ("action", "walls"):
            choices = ACTIONS if f.name == "action" else WALLS
            if v not in choices:
                raise BallError(f"{source}: {what} {f.name} must be one of {', '.join(choices)}, got {v!r}")
        elif f.name == "damping":
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
                raise BallError(f"{source}: {what} damping must be a number >= 0, got {v!r}")
        elif cls is Reward:
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise BallError(f"{source}: {what} {f.name} must be a number, got {v!r}")
        elif f.name == "speed":
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
                raise BallError(f"{source}: {what} speed must be a number >= 0, got {v!r}")
        else:
            v = _positive(v, f"{what} {f.name}", source, integer=f.name == "decision_steps")
        values[f.name] = float(v) if isinstance(v, int) and f.name != "decision_steps" else v
    return cls(**values)


def _point_of(layout: Layout, states: frozenset, what: str, source: str) -> tuple[int, int]:
    cells = sorted({(int(s[0]), int(s[1])) for s in states})
    if len(cells) != 1:
        raise BallError(f"{source}: {what} covers {len(cells)} cells; a continuous subsystem needs one cell")
    return cells[0]


def ball_from_dict(data: Any, source: str = "", base: Path | None = None, text: str = "") -> BallLabyrinth:
    """A `BallLabyrinth` from a ball file's mapping (see the module docstring)."""
    if not isinstance(data, Mapping):
        raise BallError(f"{source}: a ball file is a mapping with layout and physics")
    unknown = sorted(set(data) - _TOP)
    if unknown:
        raise BallError(f"{source}: unknown key(s) {', '.join(map(str, unknown))} (known: {', '.join(sorted(_TOP))})")
    ref = data.get("layout")
    from vcrl.envs.layout import BUILTIN_LAYOUTS, layout_from_dict

    if isinstance(ref, Mapping):  # the layout itself, inline (as runs record it)
        layout = layout_from_dict(ref, source=f"{source} (layout)")
    elif isinstance(ref, str):
        layout = load_layout(ref if ref in BUILTIN_LAYOUTS or base is None else str(base / ref))
    else:
        raise BallError(f"{source}: `layout` must name a layout (built-in name or a path), got {ref!r}")
    physics = _section(data.get("physics"), Physics, source, "physics")
    entry = _section(data.get("entry"), Condition, source, "entry")
    exit_ = _section(data.get("exit"), Condition, source, "exit")
    horizon = _positive(data.get("horizon", 250), "horizon", source, integer=True)
    task_horizon = _positive(data.get("task_horizon", 2000), "task_horizon", source, integer=True)
    s, r = physics.cell, physics.radius
    if 2 * r >= s:
        raise BallError(
            f"{source}: a ball of radius {r:g} m is as wide as a corridor ({s:g} m, one cell): make the cell larger "
            "or the ball smaller"
        )
    if entry.radius < exit_.radius or entry.speed < exit_.speed:
        raise BallError(
            f"{source}: not composable: the entry condition (radius {entry.radius:g}, speed {entry.speed:g}) must "
            f"contain the exit condition (radius {exit_.radius:g}, speed {exit_.speed:g}) that precedes it"
        )
    points: dict[str, tuple[float, float]] = {}
    cell_names: dict[tuple[int, int], str] = {}

    def point(cell: tuple[int, int], name: str | None = None) -> str:
        if cell not in cell_names:
            cell_names[cell] = name or f"p{cell[0]}_{cell[1]}"
            points[cell_names[cell]] = ((cell[0] + 0.5) * s, -(cell[1] + 0.5) * s)
        return cell_names[cell]

    start = point((int(layout.initial_state[0]), int(layout.initial_state[1])), "start")
    goal = point(_point_of(layout, layout.target, "the target", source), "goal")
    subs = []
    for c in layout.subsystems:
        a = point(_point_of(layout, c.entry, f"subsystem {c.name}'s entry", source))
        b = point(_point_of(layout, c.exit, f"subsystem {c.name}'s exit", source))
        subs.append(BallSubsystem(c.name, a, b, int(horizon)))  # the layout's T_c counts grid steps
    lab = BallLabyrinth(
        str(data.get("name") or Path(source).stem or "ball"),
        layout,
        physics,
        entry,
        exit_,
        points,
        tuple(subs),
        start,
        goal,
        int(task_horizon),
        _section(data.get("reward"), Reward, source, "reward"),
        source,
        text,
    )
    _check_regions(lab, source)
    return lab


def _check_regions(lab: BallLabyrinth, source: str) -> None:
    """Every entry and exit disc must keep the ball clear of walls, and its centre off lava."""
    r = lab.physics.radius
    walls, lava = lab.wall_rects(), lab.lava_rects()
    guards = [(x0 - r, y0 - r, x1 + r, y1 + r) for x0, y0, x1, y1 in lab.guards]
    used: dict[str, str] = {}
    for c in lab.subsystems:
        used.setdefault(c.entry, f"{c.name}'s entry")
        used.setdefault(c.exit, f"{c.name}'s exit")
    used.setdefault(lab.start, "the start")
    for name, what in used.items():
        x, y = lab.points[name]
        rad = lab.entry.radius
        for x0, y0, x1, y1 in walls:
            if _distance_to_rect(x, y, x0, y0, x1, y1) < rad + r - 1e-9:
                raise BallError(
                    f"{source}: {what} region (point {name} at ({x:g}, {y:g}) m, radius {rad:g} m) overlaps a wall "
                    f"for a ball of radius {r:g} m: make the cell larger or the radius smaller"
                )
        for rects, kind in ((lava, "lava"), (guards, "the guard of the room's edge or of a closed door")):
            for x0, y0, x1, y1 in rects:
                if _distance_to_rect(x, y, x0, y0, x1, y1) < rad - 1e-9:
                    raise BallError(f"{source}: {what} region (point {name} at ({x:g}, {y:g}) m) overlaps {kind}")


def _distance_to_rect(x: float, y: float, x0: float, y0: float, x1: float, y1: float) -> float:
    dx = max(x0 - x, 0.0, x - x1)
    dy = max(y0 - y, 0.0, y - y1)
    return math.hypot(dx, dy)


def ball_text(lab: BallLabyrinth) -> str:
    """The ball file with its layout inline: it rebuilds `lab` without any other file (runs record it)."""
    from vcrl.envs.layout import layout_to_dict

    data = dict(yamlio.load(lab.text)) if lab.text else {}
    data["name"] = lab.name
    data["layout"] = layout_to_dict(lab.layout)
    return f"# built by vcrl from the ball file {lab.source}\n" + yamlio.dump(data, sort_keys=False)


def is_ball_text(text: str) -> bool:
    """True if a YAML document is a ball file (it names a `layout` and no map)."""
    try:
        data = yamlio.load(text)
    except yaml.YAMLError:
        return False
    return isinstance(data, Mapping) and "layout" in data and "map" not in data and "place" not in data


def load_ball(name_or_path: str | Path) -> BallLabyrinth:
    """A ball file: a built-in name ('labyrinth-continuous') or a path."""
    from vcrl.envs.layout import resolve_layout_path

    path = resolve_layout_path(name_or_path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise BallError(f"ball file not found: {name_or_path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BallError(f"cannot read ball file {path}: {type(exc).__name__}") from None
    from vcrl.envs.layout import BUILTIN_LAYOUTS

    source = str(name_or_path) if str(name_or_path) in BUILTIN_LAYOUTS else str(path)
    return ball_from_text(text, source, path.parent)


def ball_from_text(text: str, source: str, base: Path | None = None) -> BallLabyrinth:
    try:
        data = yamlio.load(text)
    except yaml.YAMLError as exc:
        raise BallError(f"{source}: not valid YAML at {yamlio.describe(exc)}") from None
    return ball_from_dict(data, source, base, text)


def mjcf(lab: BallLabyrinth) -> str:
    """The labyrinth as an MJCF model: a floor, the walls as boxes (positions and sizes at full precision, so that
    a room's boxes are the same numbers wherever it is placed), the ball on two slide joints pushed by two
    motors.  Contacts are frictionless (condim 1): the floor's friction is the joints' viscous damping, and the
    ball slides along walls.  Lava is drawn on the floor but does not collide (it ends episodes, see above)."""
    p = lab.physics
    w, h = lab.size
    bound = p.force  # per component; the disc projection happens before the motors
    geoms = []
    for k, (x0, y0, x1, y1) in enumerate(lab.wall_rects()):
        geoms.append(
            f'    <geom name="wall{k}" type="box" pos="{(x0 + x1) / 2:.17g} {(y0 + y1) / 2:.17g} {p.wall_height / 2:.6g}" '
            f'size="{(x1 - x0) / 2:.17g} {(y1 - y0) / 2:.17g} {p.wall_height / 2:.6g}" rgba="0.45 0.45 0.5 1"/>'
        )
    for k, (x0, y0, x1, y1) in enumerate(lab.lava_rects()):
        geoms.append(
            f'    <geom name="lava{k}" type="box" pos="{(x0 + x1) / 2:.6g} {(y0 + y1) / 2:.6g} 0.001" '
            f'size="{(x1 - x0) / 2:.6g} {(y1 - y0) / 2:.6g} 0.001" contype="0" conaffinity="0" rgba="0.9 0.3 0.1 1"/>'
        )
    for name, (x, y) in lab.points.items():
        geoms.append(
            f'    <site name="{name}" pos="{x:.6g} {y:.6g} 0.002" size="{lab.exit.radius:.6g} 0.001" type="cylinder" '
            'rgba="0.2 0.7 0.3 0.4"/>'
        )
    body = "\n".join(geoms)
    return f"""<mujoco model="{lab.name}">
  <option timestep="{p.timestep:.6g}" integrator="Euler"/>
  <default><geom condim="1"/></default>
  <visual><global offwidth="640" offheight="640"/></visual>
  <worldbody>
    <light pos="{w / 2:.6g} {-h / 2:.6g} {max(w, h):.6g}" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" pos="{w / 2:.6g} {-h / 2:.6g} 0" size="{w / 2:.6g} {h / 2:.6g} 0.1" contype="0"
      conaffinity="0" rgba="0.85 0.85 0.8 1"/>
    <camera name="top" pos="{w / 2:.6g} {-h / 2:.6g} {1.1 * max(w, h):.6g}" xyaxes="1 0 0 0 1 0" fovy="60"/>
{body}
    <body name="ball" pos="0 0 {p.radius:.6g}">
      <joint name="x" type="slide" axis="1 0 0" damping="{p.damping:.6g}"/>
      <joint name="y" type="slide" axis="0 1 0" damping="{p.damping:.6g}"/>
      <geom name="ball" type="sphere" size="{p.radius:.6g}" mass="{p.mass:.6g}" rgba="0.1 0.3 0.9 1"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="fx" joint="x" ctrlrange="{-bound:.6g} {bound:.6g}" ctrllimited="true"/>
    <motor name="fy" joint="y" ctrlrange="{-bound:.6g} {bound:.6g}" ctrllimited="true"/>
  </actuator>
</mujoco>
"""
