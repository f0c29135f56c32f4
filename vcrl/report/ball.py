"""Figures of the continuous labyrinth (`vcrl.envs.ball`): trajectories on the map and a rollout rendered by
MuJoCo as a GIF (the success curves and training schedule are the report's own, `vcrl.report.figures`).

Episodes are plain data (as read from JSON), positions in metres:

    {"outcome": "success" | "lava" | "timeout" | "stopped",   # stopped: the meta-policy chose nothing
     "segments": [{"subsystem": "c0", "xy": [[x, y], ...]}, ...]}

Each subsystem keeps the colour it has in every other figure of the report
(`vcrl.report.colours`, by its index in the ball file's subsystem list).
`draw_trajectories` returns the matplotlib Figure (for inspection),
`trajectory_figure` writes it as a PNG (and optionally SVG) atomically and
returns the PNG path.

`rollout_animation` renders one episode with MuJoCo's offscreen renderer in a
child process, trying the GL backends `MUJOCO_GL` (if set), then `egl`, then
`osmesa`: a missing GL library cannot crash the caller, and when no backend
works it raises `RenderUnavailable`, whose message (and `.reason`) is one line.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vcrl.atomic import write_atomic
from vcrl.envs.ball import BallLabyrinth
from vcrl.report.colours import subsystem_colours
from vcrl.report.figures import LEGEND
from vcrl.report.mpl import pyplot, save

OUTCOMES = ("success", "lava", "timeout", "stopped")
FLOOR = "#f2f0e9"
WALL = "0.55"
LAVA = "#ff8c1a"
DISC = "#3a9d4a"
SUCCESS = "#19a319"
FAILURE = "red"
BACKENDS = ("egl", "osmesa")
MAX_FRAMES = 150


class RenderUnavailable(RuntimeError):
    """No GL backend could render offscreen with MuJoCo; `reason` (also the message) is one line."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


# ---------------------------------------------------------------- episodes


def _episode(ep: Any, where: str) -> tuple[str, list[tuple[str, np.ndarray]]]:
    """(outcome, [(subsystem, xy (n, 2))]) of one episode; ValueError (one line) when malformed."""
    if not isinstance(ep, Mapping):
        raise ValueError(f"{where}: an episode is a mapping with outcome and segments, got {type(ep).__name__}")
    outcome = ep.get("outcome")
    if outcome not in OUTCOMES:
        raise ValueError(f"{where}: outcome must be one of {', '.join(OUTCOMES)}, got {outcome!r}")
    segments = ep.get("segments")
    if not isinstance(segments, Sequence) or isinstance(segments, str):
        raise ValueError(f"{where}: segments must be a list, got {type(segments).__name__}")
    out = []
    for m, seg in enumerate(segments):
        if not isinstance(seg, Mapping) or not isinstance(seg.get("subsystem"), str):
            raise ValueError(f"{where} segment {m}: a segment is a mapping with a subsystem name and xy")
        try:
            xy = np.asarray(seg.get("xy"), dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{where} segment {m}: xy must be a list of [x, y] pairs") from None
        if xy.size == 0:
            continue
        if xy.ndim != 2 or xy.shape[1] != 2 or not np.isfinite(xy).all():
            raise ValueError(f"{where} segment {m}: xy must be a list of finite [x, y] pairs, got shape {xy.shape}")
        out.append((seg["subsystem"], xy))
    return outcome, out


def _colours(known: Sequence[str], used: Sequence[str]) -> dict[str, str]:
    """The report's colours for `known` (the ball file's order), then names not in it, in order of use."""
    names = list(known) + [n for n in dict.fromkeys(used) if n not in known]
    return subsystem_colours(names)


# ---------------------------------------------------------------- trajectories


def _draw_map(ax: Any, lab: BallLabyrinth) -> None:
    from matplotlib.patches import Circle, Rectangle

    w, h = lab.size
    ax.add_patch(Rectangle((0, -h), w, h, fc=FLOOR, ec="none", zorder=0, gid="floor"))
    for k, (x0, y0, x1, y1) in enumerate(lab.wall_rects()):
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fc=WALL, ec="none", zorder=1, gid=f"wall-{k}"))
    for k, (x0, y0, x1, y1) in enumerate(lab.lava_rects()):
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fc=LAVA, ec="none", zorder=1, gid=f"lava-{k}"))
    r_in, r_out = lab.entry.radius, lab.exit.radius
    for name, (x, y) in lab.points.items():
        ax.add_patch(Circle((x, y), r_in, fc=DISC, alpha=0.25, ec="none", zorder=2, gid=f"point-{name}"))
        ax.add_patch(Circle((x, y), r_out, fc="none", ec=DISC, lw=1.0, zorder=2, gid=f"point-{name}-exit"))
        ax.text(
            x,
            y + r_in + 0.15,
            name,
            ha="center",
            va="bottom",
            fontsize=7,
            weight="bold" if name in (lab.start, lab.goal) else "normal",
            bbox={"boxstyle": "round,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.7},
            zorder=6,
            gid=f"point-{name}-label",
        )


def draw_trajectories(lab: BallLabyrinth, episodes: Sequence[Mapping], *, title: str | None = None) -> Any:
    """The map in metres (walls grey, lava orange, floor light), every point's entry disc (filled) and exit
    disc (outlined) with its name, and each episode as polylines coloured by subsystem: a red x at the end of a
    failure (lava, timeout, stopped), a green dot at the end of a success (the exit it reached).

    Artists carry gids: `trajectory-<episode>-<segment>-<subsystem>`, `end-<episode>-<outcome>`,
    `wall-<k>`, `lava-<k>`, `point-<name>`."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    parsed = [_episode(ep, f"episode {k}") for k, ep in enumerate(episodes)]
    used = [name for _, segs in parsed for name, _ in segs]
    colours = _colours(lab.names, used)
    plt = pyplot()
    w, h = lab.size
    fig, ax = plt.subplots(figsize=(7.0, 7.0 * h / w))
    _draw_map(ax, lab)
    for k, (outcome, segs) in enumerate(parsed):
        last: np.ndarray | None = None
        for m, (name, xy) in enumerate(segs):
            line = xy if last is None else np.vstack([last[None], xy])  # joined to the previous segment's end
            ax.plot(line[:, 0], line[:, 1], color=colours[name], lw=1.3, alpha=0.85, zorder=3)
            ax.lines[-1].set_gid(f"trajectory-{k}-{m}-{name}")
            last = xy[-1]
        if last is None:
            continue
        if outcome == "success":
            ax.plot([last[0]], [last[1]], ls="none", marker="o", ms=6, color=SUCCESS, mec="black", mew=0.6, zorder=5)
        else:
            ax.plot([last[0]], [last[1]], ls="none", marker="x", ms=8, mew=2.0, color=FAILURE, zorder=5)
        ax.lines[-1].set_gid(f"end-{k}-{outcome}")
    handles: list[Any] = [Line2D([], [], color=colours[n], lw=2, label=n) for n in colours if n in set(used)]
    handles += [
        Line2D([], [], ls="none", marker="o", ms=6, color=SUCCESS, mec="black", mew=0.6, label="success"),
        Line2D([], [], ls="none", marker="x", ms=8, mew=2.0, color=FAILURE, label="failure: lava, timeout or stop"),
        Patch(fc=DISC, alpha=0.4, label=f"entry disc ({lab.entry.radius:g} m), exit ring ({lab.exit.radius:g} m)"),
        Patch(fc=WALL, label="wall"),
        Patch(fc=LAVA, label="lava"),
    ]
    ax.legend(handles=handles, **LEGEND)
    ax.set_xlim(0, w)
    ax.set_ylim(-h, 0)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    if title is None:
        wins = sum(o == "success" for o, _ in parsed)
        title = f"{lab.name}: {len(parsed)} episode{'s' * (len(parsed) != 1)}, {wins} successful"
    ax.set_title(title, fontsize=11)
    return fig


def trajectory_figure(
    lab: BallLabyrinth,
    episodes: Sequence[Mapping],
    path: str | Path,
    *,
    title: str | None = None,
    svg: str | Path | None = None,
) -> Path:
    """Write `draw_trajectories` as a PNG at `path` (and SVG at `svg`) atomically; returns the PNG path."""
    return save(draw_trajectories(lab, episodes, title=title), path, svg)


# ---------------------------------------------------------------- schedule


# The renderer, run in a child process with MUJOCO_GL set (a missing GL library cannot crash the caller): reads
# the job (MJCF, ball positions and colours, size, output, frame duration), draws the ball, its trail and a
# translucent disc around it (at report sizes the ball is a few pixels), writes the GIF with Pillow, and
# prints one JSON line: {"frames": n} or {"error": "..."}.
_CHILD = r"""
import json, sys
job = json.load(open(sys.argv[1]))
try:
    import mujoco
    import numpy as np
    from PIL import Image

    m = mujoco.MjModel.from_xml_string(job["mjcf"])
    d = mujoco.MjData(m)
    size = int(job["size"])
    renderer = mujoco.Renderer(m, size, size)
    ball = m.geom("ball").id
    radius = float(m.geom_size[ball][0])
    frames, trail = [], []

    def add(scene, kind, size3, pos, rgba):
        if scene.ngeom >= scene.maxgeom:
            return
        mujoco.mjv_initGeom(
            scene.geoms[scene.ngeom], kind, np.asarray(size3, float), np.asarray(pos, float),
            np.eye(3).flatten(), np.asarray(rgba, np.float32),
        )
        scene.ngeom += 1

    for (x, y), rgba in zip(job["xy"], job["rgba"]):
        d.qpos[:] = (x, y)
        mujoco.mj_forward(m, d)
        m.geom_rgba[ball] = rgba
        renderer.update_scene(d, camera="top")
        trail.append((x, y, rgba))
        for tx, ty, c in trail[-60:]:
            add(renderer.scene, mujoco.mjtGeom.mjGEOM_SPHERE, [radius * 0.5, 0, 0], [tx, ty, radius], c[:3] + [0.7])
        add(renderer.scene, mujoco.mjtGeom.mjGEOM_CYLINDER, [radius * 4, 0.01, 0], [x, y, 0.01], rgba[:3] + [0.35])
        frames.append(Image.fromarray(renderer.render()))
    renderer.close()
    frames[0].save(job["out"], save_all=True, append_images=frames[1:], duration=job["duration"], loop=0)
    print(json.dumps({"frames": len(frames)}))
except Exception as exc:
    print(json.dumps({"error": f"{type(exc).__name__}: {exc}"}))
    sys.exit(1)
"""


def _rgba(hex_colour: str) -> list[float]:
    h = hex_colour.lstrip("#")
    return [int(h[i : i + 2], 16) / 255 for i in (0, 2, 4)] + [1.0]


def _frames(lab: BallLabyrinth, episode: Mapping, max_frames: int) -> tuple[list[list[float]], list[list[float]]]:
    """The episode's positions, subsampled evenly to at most `max_frames` (the last kept), with the RGBA
    colour of each one's subsystem."""
    _, segs = _episode(episode, "episode")
    if not segs:
        raise ValueError("episode: no positions to render")
    colours = _colours(lab.names, [n for n, _ in segs])
    xy = np.vstack([s for _, s in segs])
    rgba = [_rgba(colours[n]) for n, s in segs for _ in range(len(s))]
    keep = np.unique(np.linspace(0, len(xy) - 1, min(len(xy), max(2, max_frames))).round().astype(int))
    return xy[keep].tolist(), [rgba[k] for k in keep]


def _one_line(text: str, limit: int = 200) -> str:
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _default_backends() -> list[str]:
    env = os.environ.get("MUJOCO_GL")
    return list(dict.fromkeys(([env.lower()] if env else []) + list(BACKENDS)))


def rollout_animation(
    lab: BallLabyrinth,
    episode: Mapping,
    path: str | Path,
    fps: int = 20,
    size: int = 320,
    *,
    max_frames: int = MAX_FRAMES,
    backends: Sequence[str] | None = None,
    timeout: float = 300.0,
) -> str:
    """Render one episode from the camera "top" as a `size` x `size` GIF at `fps` frames per second (at most
    `max_frames` frames, subsampled evenly), the ball in the colour of its subsystem with its trail; write it
    atomically at `path` and return the GL backend that rendered it.

    Each backend of `backends` (default: `MUJOCO_GL` if set, then egl, osmesa) is tried in a child process
    with MUJOCO_GL set to it.  Raises `RenderUnavailable` (one line, every backend's reason) when none works,
    ValueError on a malformed episode, OSError when `path`'s directory does not exist."""
    if not (isinstance(fps, int) and fps > 0 and isinstance(size, int) and size > 0):
        raise ValueError(f"fps and size must be positive integers, got fps={fps!r}, size={size!r}")
    path = Path(path)
    if not path.parent.is_dir():
        raise OSError(f"directory {path.parent} does not exist")
    from vcrl.envs.ball import mjcf

    xy, rgba = _frames(lab, episode, max_frames)
    reasons = []
    with tempfile.TemporaryDirectory(prefix="vcrl-render-") as tmp:
        out = Path(tmp) / "rollout.gif"
        job = Path(tmp) / "job.json"
        duration = max(1, round(1000 / fps))
        job.write_text(
            json.dumps({"mjcf": mjcf(lab), "xy": xy, "rgba": rgba, "size": size, "out": str(out), "duration": duration})
        )
        for backend in backends if backends is not None else _default_backends():
            env = {**os.environ, "MUJOCO_GL": backend}
            if backend in BACKENDS:  # PyOpenGL's platform must match (mujoco sets it only when unset)
                env["PYOPENGL_PLATFORM"] = backend
            try:
                proc = subprocess.run(
                    [sys.executable, "-c", _CHILD, str(job)], env=env, capture_output=True, text=True, timeout=timeout
                )
            except subprocess.TimeoutExpired:
                reasons.append(f"{backend}: timed out after {timeout:g} s")
                continue
            lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
            result = json.loads(lines[-1]) if lines else {}
            if proc.returncode == 0 and "frames" in result and out.is_file():
                write_atomic(path, out.read_bytes())
                return backend
            why = result.get("error") or (proc.stderr.strip().splitlines() or [f"exit status {proc.returncode}"])[-1]
            reasons.append(f"{backend}: {_one_line(why)}")
    raise RenderUnavailable(
        "no GL backend for MuJoCo offscreen rendering: " + ("; ".join(reasons) if reasons else "none tried")
    )


def frame_count(path: str | Path) -> int:
    """The number of frames of an image file (a GIF's), by Pillow."""
    from PIL import Image

    with Image.open(path) as im:
        return int(getattr(im, "n_frames", 1))


# ---------------------------------------------------------------- the report's section

GIF_FRAMES, GIF_SIZE = 100, 280  # the report's rollout animation (about 10 s of EGL rendering on 2 cores)


def certified_statement(lab: BallLabyrinth, confidence: float) -> str:
    """What a continuous-labyrinth run certifies, in words (the README says the same)."""
    e = lab.entry
    return (
        "The end-to-end certificate is a Clopper-Pearson lower bound on the success of the composed system (the "
        "final meta-policy running each subsystem's mean-action policy in MuJoCo) from the initial distribution: "
        f"the ball uniform within {e.radius:g} m of the start point, its speed uniform in [0, {e.speed:g}] m/s in a "
        f"uniform direction. It holds with confidence {confidence:g} over every certification attempt of the run. "
        "Each subsystem's bound covers its own sampled entry distribution (the same disc and speed range around "
        "its entry point, stratified), so the HLM bound built from them is conditional on those distributions: "
        "the states the composed system actually enters a subsystem in are not drawn from them, and no Lipschitz "
        "argument covers entry states that were not tried."
    )


def ball_section(lab: BallLabyrinth, run: Path, plots: Path, confidence: float) -> str:
    """The report's HTML for a continuous-labyrinth run: what is certified, the final composite's recorded
    trajectories on the map (trajectories.json), and one rollout rendered by MuJoCo (or why it is not)."""
    import base64
    import html

    parts = [f"<h2>What is certified</h2><p>{html.escape(certified_statement(lab, confidence))}</p>"]
    src = Path(run) / "trajectories.json"
    if not src.is_file():
        parts.append("<p>No trajectories recorded yet (the run has not finished).</p>")
        return "\n".join(parts)
    data = json.loads(src.read_text())
    episodes = data.get("episodes") or []
    route = " → ".join(data.get("route") or []) or "no route"
    png = trajectory_figure(lab, episodes, Path(plots) / "trajectories.png", title=f"final composite: {route}")
    ok = sum(ep.get("outcome") == "success" for ep in episodes)
    parts.append(
        f"<h2>Trajectories of the final composite</h2><p>{len(episodes)} episodes from the initial distribution, "
        f"{ok} reached the goal; coloured by subsystem, failures marked ×.</p>"
        f'<img alt="trajectories" src="data:image/png;base64,{base64.b64encode(png.read_bytes()).decode()}">'
    )
    if episodes:
        shown = next((ep for ep in episodes if ep.get("outcome") == "success"), episodes[0])
        gif = Path(plots) / "rollout.gif"
        try:
            backend = rollout_animation(lab, shown, gif, size=GIF_SIZE, max_frames=GIF_FRAMES)
        except RenderUnavailable as exc:
            parts.append(f"<p>No rollout animation: {html.escape(exc.reason)}.</p>")
        else:
            data64 = base64.b64encode(gif.read_bytes()).decode()
            parts.append(
                f"<h2>One rollout, rendered by MuJoCo ({html.escape(backend)})</h2>"
                f'<img alt="rollout" src="data:image/gif;base64,{data64}">'
            )
    return "\n".join(parts)
