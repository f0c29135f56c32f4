"""The local model of a room subsystem in the continuous labyrinth: what task transfer trains, certifies and reuses.

A ball file whose layout is a rooms labyrinth (`vcrl.envs.rooms`) has one
subsystem per (room, entry door, exit door).  Its local model
(`ball_local_model`) is a `BallLabyrinth` of that room alone:

- the room's cells as the labyrinth has them (one wall box per wall cell,
  `physics walls: cells`), with the entry and exit doors open and every other
  door closed, in a ring of wall (local cell (x, y) is room cell (x-1, y-1));
- a *guard*: the episode fails as soon as the ball's centre comes within the
  ball's radius of any cell outside the room or of another door;
- the subsystem's entry and exit points, T_c, physics and conditions, with
  positions relative to the room (`offset`: global = local + offset).

The coupling behind transfer: run the full labyrinth and the local model
from the same room-relative state with the same policy, which sees only
room-relative features (`vcrl.envs.ball_sim.features` of the local model).
While the local episode has not failed, at the start of every physics step
the ball is farther than its radius from everything outside the room and
from the other doors, and MuJoCo's contacts (margin 0) need penetration, so
every box it touches is one of the room's own, the same box in both models;
lava, the exit condition and T_c are the same.  So the two episodes agree
(up to floating-point rounding: the coordinates differ by the offset) until
the local one ends, and a local success is a success in the labyrinth: the
local success is at most the labyrinth's, from every entry state, wherever
the room is placed.  Its estimate and bound carry over under the same entry
distribution (the entry condition is part of the fingerprint); the
labyrinth's own guarantee still comes from fresh end-to-end rollouts.

`describe()` is what determines the local model (the room's cells with its
doors open or closed as above, which cells are closed doors (guarded), the
local entry and exit points, T_c, the physics and the conditions; not the
training reward, which only shapes learning), and `fingerprint` is its
sha256: equal fingerprints, equal local models, in every labyrinth.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from functools import cached_property
from typing import Any

import numpy as np

from vcrl.envs.ball import BallError, BallLabyrinth, BallSubsystem, _check_regions
from vcrl.envs.layout import RoomRef, layout_from_dict

_FAR = 1.0e6  # metres: the guards outside the room reach this far


@dataclass(frozen=True, eq=False)
class BallLocalModel:
    """A room subsystem's local model (module docstring)."""

    name: str
    ref: RoomRef
    lab: BallLabyrinth  # the room alone: one subsystem, `name`, from point "entry" to point "exit"
    offset: tuple[float, float]  # metres: a global position is the local one plus this
    closed: tuple[tuple[int, int], ...]  # room cells of the other doors: closed, and guarded

    def describe(self) -> dict:
        """The canonical description the fingerprint hashes (module docstring), in local cells and metres."""
        return {
            "size": list(self.ref.size),
            "map": list(self.lab.layout.rows),
            "closed_doors": [list(c) for c in self.closed],  # drawn as wall in `map`, but guarded
            "entry": list(self.lab.points["entry"]),
            "exit": list(self.lab.points["exit"]),
            "horizon": self.lab.subsystems[0].horizon,
            "physics": asdict(self.lab.physics),
            "entry_condition": asdict(self.lab.entry),
            "exit_condition": asdict(self.lab.exit),
        }

    @cached_property
    def fingerprint(self) -> str:
        """sha256 of `describe()`: equal fingerprints, equal local models (so equal local success)."""
        text = json.dumps(self.describe(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    def difference(self, theirs: Mapping[str, Any]) -> str:
        """The first difference between this local model and another's `describe()`, in words."""
        ours = self.describe()
        for key in ("size", "horizon", "physics", "entry_condition", "exit_condition", "entry", "exit", "closed_doors"):
            if ours.get(key) != theirs.get(key):
                verb = "are" if key == "closed_doors" else "is"
                return f"its {key.replace('_', ' ')} {verb} {ours.get(key)} here, {theirs.get(key)} there"
        a, b = ours["map"], list(theirs.get("map") or [])
        for y, (ra, rb) in enumerate(zip(a, b, strict=False)):
            for x, (ca, cb) in enumerate(zip(ra, rb, strict=False)):
                if ca != cb:  # in room cells (the ring is local cell 0)
                    return f"room cell ({x - 1}, {y - 1}) is {ca!r} here, {cb!r} there"
        return "no difference" if a == b else "its map differs in size"


def ball_local_model(lab: BallLabyrinth, name: str) -> BallLocalModel:
    """The local model of subsystem `name` of a ball labyrinth built from rooms (BallError if it has none)."""
    ref = lab.layout.room(name)
    where = lab.source or lab.name
    if ref is None:
        raise BallError(f"{where}: subsystem {name} names no room (only a rooms labyrinth's subsystems do)")
    if lab.physics.walls != "cells":
        raise BallError(
            f"{where}: room-local policies need physics walls: cells (one box per wall cell), so that a room's "
            "walls are the same boxes wherever it is placed"
        )
    (ox, oy), (w, h) = ref.origin, ref.size
    s = lab.physics.cell
    ends = {ref.entry, ref.exit}
    closed = {(dx, dy) for d, (dx, dy) in ref.doors if d not in ends}
    rows = ["#" * (w + 2)]  # a ring of wall around the room (a layout needs one; the guard keeps the ball off it)
    for y in range(h):
        row = []
        for x in range(w):
            ch = lab.layout.rows[oy + y][ox + x]
            row.append("#" if ch == "#" or (x, y) in closed else "L" if ch == "L" else ".")
        rows.append("#" + "".join(row) + "#")
    rows.append("#" * (w + 2))
    c = lab.subsystem(name)
    offset = ((ox - 1) * s, -(oy - 1) * s)
    local_xy = {
        k: (lab.points[p][0] - offset[0], lab.points[p][1] - offset[1])
        for k, p in (("entry", c.entry), ("exit", c.exit))
    }
    i, j = lab.cell_of(np.array([local_xy["entry"], local_xy["exit"]]))  # the same cell size as the local model
    cells = {"entry": (int(i[0]), int(j[0])), "exit": (int(i[1]), int(j[1]))}
    layout = layout_from_dict(
        {
            "name": f"{ref.room}.{ref.entry}-{ref.exit} (local)",
            "map": rows,
            "slip": 0.0,
            "initial_state": [*cells["entry"], 0],
            "target": [[*cells["exit"], d] for d in range(4)],
            "delta": lab.layout.delta,
            "subsystems": [
                {
                    "name": name,
                    "entry": [[*cells["entry"], 0]],
                    "exit": [[*cells["exit"], d] for d in range(4)],
                    "horizon": 1,
                }
            ],
        },
        source=f"{where} (local model of {name})",
    )
    x0, x1, y0, y1 = s, (w + 1) * s, -(h + 1) * s, -s  # the room, in local metres
    guards = [
        (-_FAR, -_FAR, x0, _FAR),  # everything outside the room, on each side
        (x1, -_FAR, _FAR, _FAR),
        (-_FAR, y1, _FAR, _FAR),
        (-_FAR, -_FAR, _FAR, y0),
        *(lab._rect((x + 1, y + 1, x + 1, y + 1)) for x, y in sorted(closed)),  # the other doors, local cells
    ]
    local = replace(
        lab,
        name=f"{lab.name}/{ref.key}",
        layout=layout,
        points=local_xy,
        subsystems=(BallSubsystem(name, "entry", "exit", c.horizon),),
        start="entry",
        goal="exit",
        source=f"{where} (local model of {name})",
        text="",
        guards=tuple(guards),
    )
    _check_regions(local, local.source)
    return BallLocalModel(name, ref, local, offset, tuple(sorted(closed)))


def ball_local_models(lab: BallLabyrinth) -> dict[str, BallLocalModel]:
    """Every subsystem's local model (BallError when one of them names no room)."""
    return {c.name: ball_local_model(lab, c.name) for c in lab.subsystems}
