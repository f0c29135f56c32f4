"""The transfer figure (the paper's Figure 6): each labyrinth's final route, coloured by where its policies trained.

One panel per labyrinth of a transfer directory (transfer.json): the map,
each route subsystem's room shaded and an arrow from its entry to its exit,
both in the colour of the labyrinth its policy was trained in.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from vcrl.report.colours import PALETTE
from vcrl.report.figures import _centre, config_layout
from vcrl.report.maps import draw_cells
from vcrl.report.mpl import pyplot, save


def transfer_figure(record: dict, layouts: dict[str, Any]) -> Any:
    """The figure of a transfer record, with each labyrinth's `Layout` under its name."""
    from matplotlib.patches import Patch, Rectangle

    rows = [r for r in record["labyrinths"] if r.get("status") is not None]
    names = [r["labyrinth"] for r in record["labyrinths"]]
    hues = [c for k, c in enumerate(PALETTE) if k != 1]  # not orange: it is the lava's colour
    colour = {n: hues[k % len(hues)] for k, n in enumerate(names)}
    plt = pyplot()
    fig, axes = plt.subplots(1, max(1, len(rows)), figsize=(4.2 * max(1, len(rows)), 4.2), squeeze=False)
    for ax, row in zip(axes[0], rows, strict=False):
        lay = layouts[row["labyrinth"]]
        draw_cells(ax, lay)
        ax.set_xlabel("")
        ax.set_ylabel("")
        for name in row.get("route", []):
            c, ref = lay.subsystem(name), lay.room(name)
            col = colour.get(row["trained_in"].get(name, row["labyrinth"]), "0.5")
            if ref is not None:
                (ox, oy), (w, h) = ref.origin, ref.size
                ax.add_patch(Rectangle((ox + 0.5, oy + 0.5), w - 2, h - 2, color=col, alpha=0.22, lw=0))
            (x0, y0), (x1, y1) = _centre(c.entry), _centre(c.exit)
            ax.annotate(
                "",
                (x1, y1),
                (x0, y0),
                arrowprops={"arrowstyle": "-|>", "color": col, "lw": 2.4, "shrinkA": 1, "shrinkB": 1},
            )
        trained, reused = len(row.get("trained", [])), len(row.get("reused", []))
        ax.set_title(
            f"{row['labyrinth']}: {trained} trained, {reused} reused\n"
            f"{row.get('training_steps', 0):,} steps; guaranteed {row.get('guaranteed_success', 0.0):.4f}",
            fontsize=9,
            color=colour[row["labyrinth"]],
        )
    handles = [Patch(color=colour[n], alpha=0.6, label=f"trained in {n}") for n in names]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)
    fig.suptitle(f"task transfer: {record['sequence']} (seed {record['seed']})", fontsize=11)
    return fig


def plot_transfer(out: str | Path) -> Path:
    """Write OUT/transfer.png and .svg from a transfer directory."""
    from vcrl.rundir import RunDir
    from vcrl.transfer import open_record

    out = Path(out)
    record = open_record(out)
    layouts = {
        r["labyrinth"]: config_layout(RunDir.open(out / r["run"]).config())
        for r in record["labyrinths"]
        if r.get("status") is not None
    }
    return save(transfer_figure(record, layouts), out / "transfer.png", out / "transfer.svg")
