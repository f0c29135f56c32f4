"""Pictures of egocentric image observations for the report (matplotlib; outside the environment package)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vcrl import yamlio
from vcrl.envs.layout import layout_from_dict
from vcrl.envs.pixels import PixelConfig, pixel_table


def view_grid(
    images: np.ndarray, labels: list[str], path: str | Path, columns: int = 4, title: str | None = None
) -> Path:
    """Save a PNG grid of egocentric views (matplotlib), each captioned; returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(images)
    cols = max(1, min(columns, n))
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.2 * cols, 2.4 * rows), squeeze=False)
    for k, ax in enumerate(axes.flat):
        ax.set_xticks([])
        ax.set_yticks([])
        if k < n:
            ax.imshow(images[k], interpolation="nearest")
            ax.set_title(labels[k], fontsize=8)
        else:
            ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    path = Path(path)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def route_views(config: dict, route: list[str], path: str | Path, limit: int = 12) -> Path:
    """The egocentric views a run's policies see at the entry and exit states of its route, as a PNG grid.

    `config` is a run's config.yaml (its layout text and `env.pixels`); with
    no route, every subsystem's entry and exit states are shown (up to `limit`).
    """
    lay = layout_from_dict(yamlio.load(config["layout"]["text"]), source=config["layout"]["source"])
    cfg = PixelConfig.from_dict((config.get("env") or {}).get("pixels"))
    names = [n for n in route if n in lay.names] or list(lay.names)
    arrows = "ESWN"
    states, labels = [], []
    for n in names:
        c = lay.subsystem(n)
        for what, group in (("entry", c.entry), ("exit", c.exit)):
            s = sorted(group)[0]
            if s not in states:
                states.append(s)
                labels.append(f"{n} {what} ({s[0]}, {s[1]}, {arrows[s[2]]})")
    states, labels = states[:limit], labels[:limit]
    index = {s: i for i, s in enumerate(lay.states)}
    table = pixel_table(lay, cfg)
    images = np.stack([table[index[s]] for s in states])
    title = f"egocentric views: {cfg.view_size} x {cfg.view_size} cells, tile {cfg.tile_size} -> {cfg.side} x {cfg.side} RGB"
    return view_grid(images, labels, path, columns=4, title=title)
