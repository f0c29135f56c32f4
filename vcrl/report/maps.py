"""A layout's map with every subsystem's entry and exit states, as a picture and as text (`vcrl env show`).

Both show cell indices (x east, y south, (0, 0) top left), so a layout file
with x and y swapped is seen at once.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from vcrl.envs.layout import Layout, load_layout
from vcrl.report.colours import subsystem_colours
from vcrl.report.mpl import pyplot, render, save

# map character -> (what it is, RGB)
CELLS: dict[str, tuple[str, tuple[float, float, float]]] = {
    "#": ("wall", (0.25, 0.25, 0.25)),
    "L": ("lava", (1.0, 0.55, 0.1)),
    "G": ("goal", (0.3, 0.8, 0.3)),
    "S": ("start", (0.6, 0.8, 1.0)),
    "D": ("door", (0.85, 0.75, 0.55)),
    ".": ("floor", (1.0, 1.0, 1.0)),
}
ARROWS = "→↓←↑"  # d = 0 east, 1 south, 2 west, 3 north (y grows south)
LETTERS = "ESWN"
MAX_LABELLED = 6  # cells labelled per entry or exit set; larger sets are marked, and labelled once


def cells(states: Iterable[tuple[int, int, int]]) -> dict[tuple[int, int], list[int]]:
    """(x, y) -> sorted directions of the states on that cell, cells sorted by (x, y)."""
    out: dict[tuple[int, int], list[int]] = defaultdict(list)
    for x, y, d in sorted(states):
        out[(x, y)].append(d)
    return dict(sorted(out.items()))


def _dirs(ds: list[int], chars: str) -> str:
    """The directions of a cell's states, or '' when all four are in the set (the direction does not matter)."""
    return "" if len(ds) == 4 else "".join(chars[d] for d in ds)


def draw_cells(ax: Any, lay: Layout) -> None:
    """The map on `ax` (cell (x, y) at data coordinates (x, y)), with every cell index on the axes."""
    import numpy as np

    img = np.ones((lay.height, lay.width, 3))
    for y, row in enumerate(lay.rows):
        for x, ch in enumerate(row):
            img[y, x] = CELLS.get(ch, CELLS["."])[1]
    ax.imshow(img, interpolation="nearest")
    small = 6 if max(lay.width, lay.height) > 25 else 7
    ax.set_xticks(range(lay.width), [str(x) for x in range(lay.width)], fontsize=small)
    ax.set_yticks(range(lay.height), [str(y) for y in range(lay.height)], fontsize=small)
    ax.tick_params(length=2, pad=1)
    ax.set_xlabel("x (east)")
    ax.set_ylabel("y (south)")


def cell_handles(lay: Layout) -> list[Any]:
    """Legend patches for the kinds of cell this map has (floor aside)."""
    from matplotlib.patches import Patch

    present = {ch for row in lay.rows for ch in row}
    return [
        Patch(facecolor=rgb, edgecolor="0.5", label=what)
        for ch, (what, rgb) in CELLS.items()
        if ch != "." and ch in present
    ]


def layout_figure(layout: str | Path | Layout, title: str | None = None) -> Any:
    """The map with each subsystem's entry ("c4 in") and exit ("c4 out") cells labelled in its colour."""
    from matplotlib.lines import Line2D

    lay = load_layout(layout)
    plt = pyplot()
    colours = subsystem_colours(lay.names)
    side = max(4.0, min(12.0, 0.42 * max(lay.width, lay.height)))
    fig, ax = plt.subplots(figsize=(side, side * lay.height / lay.width))
    draw_cells(ax, lay)
    labels: dict[tuple[int, int], list[tuple[str, str]]] = defaultdict(list)
    for name in lay.names:
        c = lay.subsystem(name)
        for what, marker, group in (("in", "o", c.entry), ("out", "s", c.exit)):
            groups = cells(group)
            xs, ys = zip(*groups)
            ax.plot(xs, ys, ls="none", marker=marker, ms=5, mfc="none", mec=colours[name], mew=1.5)
            ax.lines[-1].set_gid(f"map-{name}-{what}")
            for k, ((x, y), ds) in enumerate(list(groups.items())[:MAX_LABELLED]):
                more = len(groups) - MAX_LABELLED if k == MAX_LABELLED - 1 else 0
                text = f"{name} {what} {_dirs(ds, ARROWS)}".rstrip() + (f" (+{more} cells)" if more > 0 else "")
                labels[(x, y)].append((text, colours[name]))
    for (x, y), lines in labels.items():
        right = x < 0.7 * lay.width
        for k, (text, colour) in enumerate(lines):
            ax.annotate(
                text,
                (x, y),
                xytext=(7 if right else -7, 8 * ((len(lines) - 1) / 2 - k) - 3),
                textcoords="offset points",
                ha="left" if right else "right",
                fontsize=7,
                color=colour,
                weight="bold",
                bbox={"boxstyle": "square,pad=0.05", "fc": "white", "ec": "none", "alpha": 0.9},
            )
    handles = [
        Line2D([], [], ls="none", marker="o", mfc="none", mec="0.2", label="entry cell ('in')"),
        Line2D([], [], ls="none", marker="s", mfc="none", mec="0.2", label="exit cell ('out')"),
        *cell_handles(lay),
        *(Line2D([], [], color=colours[n], lw=4, label=n) for n in lay.names),
    ]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=8, borderaxespad=0)
    ax.set_title(title or f"{lay.name}: {lay.width} x {lay.height}, entry and exit cells of each subsystem")
    return fig


def layout_png(layout: str | Path | Layout) -> bytes:
    """The labelled map as PNG bytes (for a caller that writes them itself)."""
    fig = layout_figure(layout)
    try:
        return render(fig, "png")
    finally:
        pyplot().close(fig)


def plot_layout(layout: str | Path | Layout, png: str | Path, svg: str | Path | None = None) -> Path:
    """Write the labelled map as a PNG (and an SVG); returns the PNG path. OSError if a path is unwritable."""
    return save(layout_figure(layout), png, svg)


def render_layout(layout: str | Path | Layout) -> str:
    """The map as text with cell indices; each entry/exit cell is a letter, keyed below with its (x, y).

    Then one line per subsystem: its entry and exit cells as (x, y) with the
    directions in the set (E S W N; none shown when all four are).
    """
    lay = load_layout(layout)
    marks: dict[tuple[int, int], list[str]] = defaultdict(list)
    for name in lay.names:
        c = lay.subsystem(name)
        for what, group in (("in", c.entry), ("out", c.exit)):
            for cell, ds in cells(group).items():
                marks[cell].append(f"{name} {what} {_dirs(ds, LETTERS)}".rstrip())
    keys = "123456789abcdefghijklmnopqrstuvwxyz"  # not '0': it reads as a letter O
    key = {cell: keys[k] if k < len(keys) else "*" for k, cell in enumerate(sorted(marks, key=lambda c: (c[1], c[0])))}
    wy, wx = len(str(lay.height - 1)), len(str(lay.width - 1))
    pad = " " * (wy + 1)
    out = [
        f"{lay.name}: {lay.width} x {lay.height}; x is the column (east), y the row (south), (0, 0) top left",
        *(pad + "".join(str(x).rjust(wx)[i] for x in range(lay.width)) for i in range(wx)),
    ]
    for y, row in enumerate(lay.rows):
        out.append(f"{y:>{wy}} " + "".join(key.get((x, y), ch) for x, ch in enumerate(row)))
    out.append("map: " + "  ".join(f"'{ch}' {what}" for ch, (what, _) in CELLS.items()))
    out.append("entry and exit cells (key, (x, y), the map's cell, subsystems):")
    coords = {cell: f"({cell[0]}, {cell[1]})" for cell in key}
    cw = max(map(len, coords.values()))
    for cell, k in sorted(key.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        what = CELLS[lay.char(*cell)][0]
        out.append(f"  {k}  {coords[cell]:<{cw}}  {what:<5}  {', '.join(marks[cell])}")
    out.append(
        "subsystems (entry -> exit cells as (x, y), with their directions; an entry keeps only the states where the"
        " subsystem can be entered: the start, or where a predecessor exits):"
    )
    width = max(len(n) for n in lay.names)
    for name in lay.names:
        c = lay.subsystem(name)
        sides = []
        for group in (c.entry, c.exit):
            cs = cells(group)
            shown = [f"({x}, {y}){' ' + _dirs(ds, LETTERS) if len(ds) < 4 else ''}" for (x, y), ds in cs.items()]
            more = f" and {len(shown) - MAX_LABELLED} more" if len(shown) > MAX_LABELLED else ""
            sides.append(" ".join(shown[:MAX_LABELLED]) + more)
        out.append(f"  {name:<{width}}  {sides[0]} -> {sides[1]}")
    return "\n".join(out) + "\n"
