"""Matplotlib plumbing shared by the report's figures: a headless backend and reproducible, atomic saving."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

from vcrl.atomic import write_atomic


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend (imported on first use: matplotlib is an optional extra)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def render(fig: Any, fmt: str, dpi: int = 110) -> bytes:
    """The figure as PNG or SVG bytes, cropped to its artists (legends outside the axes included)."""
    import matplotlib

    buf = io.BytesIO()
    # SVG text stays text (searchable, editable in a vector editor); fixed ids and no date make files reproducible
    with matplotlib.rc_context({"svg.fonttype": "none", "svg.hashsalt": "vcrl"}):
        fig.savefig(buf, format=fmt, dpi=dpi, bbox_inches="tight", metadata={"Date": None} if fmt == "svg" else None)
    return buf.getvalue()


def save(fig: Any, png: str | Path, svg: str | Path | None = None) -> Path:
    """Write the figure as PNG (and SVG) atomically, close it, return the PNG path; OSError if unwritable."""
    try:
        data = [(Path(png), render(fig, "png"))] + ([(Path(svg), render(fig, "svg"))] if svg is not None else [])
    finally:
        pyplot().close(fig)
    for path, blob in data:
        write_atomic(path, blob)
    return Path(png)
