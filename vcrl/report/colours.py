"""One fixed colour per subsystem, shared by every figure (success curves, schedule, route map, layout map).

A subsystem's colour follows from its index in the layout's subsystem list, so
c4 is drawn in the same colour everywhere, whatever subset a figure shows.
"""

from __future__ import annotations

from collections.abc import Iterable

# 20 distinct colours: matplotlib's tab10 without its grey (grey is the walls' colour), then darker and paler
# hues that differ from those; the first 13 are all clearly apart on white, so the labyrinth's 12 never clash.
PALETTE: tuple[str, ...] = (
    "#1f77b4",  # blue
    "#ff7f0e",  # orange
    "#2ca02c",  # green
    "#d62728",  # red
    "#9467bd",  # purple
    "#8c564b",  # brown
    "#e377c2",  # pink
    "#bcbd22",  # olive
    "#17becf",  # cyan
    "#000075",  # navy
    "#800000",  # maroon
    "#469990",  # teal
    "#f032e6",  # magenta
    "#a6761d",  # mustard
    "#6a3d9a",  # violet
    "#fb9a99",  # salmon
    "#b2df8a",  # pale green
    "#cab2d6",  # lavender
    "#fdbf6f",  # apricot
    "#a6cee3",  # pale blue
)


def subsystem_colours(names: Iterable[str]) -> dict[str, str]:
    """Subsystem name -> hex colour, by position in `names` (the layout's order); repeats only after 20."""
    return {name: PALETTE[k % len(PALETTE)] for k, name in enumerate(names)}
