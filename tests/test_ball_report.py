"""The continuous labyrinth's figures (vcrl.report.ball): trajectories and the MuJoCo rollout GIF."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

pytest.importorskip("matplotlib")
if importlib.util.find_spec("mujoco") is None:  # not imported here: rendering happens in child processes
    pytest.skip("mujoco is not installed", allow_module_level=True)
Image = pytest.importorskip("PIL.Image")

from vcrl.envs.ball import load_ball  # noqa: E402
from vcrl.report import ball as report  # noqa: E402
from vcrl.report.colours import subsystem_colours  # noqa: E402

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def lab():
    return load_ball("labyrinth-continuous")


def segment(lab, name: str, n: int = 30) -> dict:
    """A wiggly line from the subsystem's entry point to its exit point, as plain (JSON) data."""
    c = lab.subsystem(name)
    a, b = np.array(lab.points[c.entry]), np.array(lab.points[c.exit])
    t = np.linspace(0.0, 1.0, n)[:, None]
    return {"subsystem": name, "xy": (a + t * (b - a) + 0.3 * np.sin(6 * t)).tolist()}


@pytest.fixture(scope="module")
def episodes(lab):
    return [
        {"outcome": "success", "segments": [segment(lab, n) for n in ("c0", "c4", "c5", "c9")]},
        {"outcome": "lava", "segments": [segment(lab, "c1"), segment(lab, "c3", 12)]},
        {"outcome": "timeout", "segments": [segment(lab, "c1")]},
    ]


def history(lab) -> list[dict]:
    out, steps, est = [], dict.fromkeys(lab.names, 0), dict.fromkeys(lab.names, 0.0)
    for it, name in enumerate(["c0", "c1", "c0", "c4", "c5", "c9", "c4"]):
        steps, est = dict(steps), dict(est)
        steps[name] += 1000 * (it + 1)
        est[name] = min(1.0, est[name] + 0.4)
        out.append({"iteration": it, "trained": name, "steps": steps, "estimates": est})
    return out


def png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        return im.size


def test_trajectory_figure_is_a_png_of_the_map(lab, episodes, tmp_path):
    out = report.trajectory_figure(lab, episodes, tmp_path / "traj.png", title="three episodes", svg=tmp_path / "t.svg")
    assert out == tmp_path / "traj.png"
    w, h = png_size(out)
    assert 400 < h < w < 3000  # a square map with the legend beside it
    assert "three episodes" in (tmp_path / "t.svg").read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.svg", "traj.png"]  # no temporary files left


def test_trajectories_have_one_colour_per_subsystem(lab, episodes):
    fig = report.draw_trajectories(lab, episodes)
    ax = fig.axes[0]
    seen: dict[str, set] = {}
    for line in ax.lines:
        gid = line.get_gid() or ""
        if gid.startswith("trajectory-"):
            seen.setdefault(gid.rsplit("-", 1)[1], set()).add(line.get_color())
    assert set(seen) == {"c0", "c1", "c3", "c4", "c5", "c9"}
    assert all(len(c) == 1 for c in seen.values())
    colours = {name: next(iter(c)) for name, c in seen.items()}
    assert len(set(colours.values())) == len(colours)  # distinct subsystems, distinct colours
    expected = subsystem_colours(lab.names)
    assert colours == {n: expected[n] for n in colours}  # the report's colours, shared by every figure

    ends = {line.get_gid(): line for line in ax.lines if (line.get_gid() or "").startswith("end-")}
    assert set(ends) == {"end-0-success", "end-1-lava", "end-2-timeout"}
    assert ends["end-0-success"].get_marker() == "o"
    assert ends["end-1-lava"].get_marker() == ends["end-2-timeout"].get_marker() == "x"
    assert ends["end-1-lava"].get_color() == "red"
    last = episodes[1]["segments"][-1]["xy"][-1]
    assert list(ends["end-1-lava"].get_xydata()[0]) == pytest.approx(last)

    gids = [p.get_gid() or "" for p in ax.patches]
    assert sum(g.startswith("wall-") for g in gids) == len(lab.wall_rects())
    assert sum(g.startswith("lava-") for g in gids) == len(lab.lava_rects())
    assert {f"point-{n}" for n in lab.points} <= set(gids)
    assert {t.get_text() for t in ax.texts} >= set(lab.points)
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend[:6] == ["c0", "c1", "c3", "c4", "c5", "c9"]
    w, h = lab.size
    assert ax.get_xlim() == (0, w) and ax.get_ylim() == (-h, 0)
    report.pyplot().close(fig)


@pytest.mark.parametrize(
    "bad, words",
    [
        ({"outcome": "won", "segments": []}, "outcome"),
        ({"outcome": "lava", "segments": [{"xy": [[0, 0]]}]}, "subsystem"),
        ({"outcome": "lava", "segments": [{"subsystem": "c0", "xy": [[0, 0, 1]]}]}, "xy"),
    ],
)
def test_malformed_episodes_give_one_line(lab, bad, words):
    with pytest.raises(ValueError, match=words) as err:
        report.draw_trajectories(lab, [bad])
    assert "\n" not in str(err.value) and "episode 0" in str(err.value)


def gif_or_reason(lab, episode, path, **kw) -> tuple[int | None, str | None]:
    try:
        backend = report.rollout_animation(lab, episode, path, **kw)
    except report.RenderUnavailable as exc:
        return None, exc.reason
    assert backend
    return report.frame_count(path), None


def test_rollout_animation_writes_a_gif_or_says_why(lab, episodes, tmp_path):
    frames, reason = gif_or_reason(lab, episodes[1], tmp_path / "roll.gif", fps=10, size=48, max_frames=4)
    if reason is not None:  # no GL on this machine
        assert "\n" not in reason and reason.startswith("no GL backend")
        assert not (tmp_path / "roll.gif").exists()
        return
    assert frames == 4  # 42 positions, subsampled
    with Image.open(tmp_path / "roll.gif") as im:
        assert im.format == "GIF" and im.size == (48, 48)
        im.seek(0)
        first = np.asarray(im.convert("RGB")).copy()
        im.seek(3)
        assert not np.array_equal(first, np.asarray(im.convert("RGB")))  # the ball moves
    assert sorted(p.name for p in tmp_path.iterdir()) == ["roll.gif"]


def test_rollout_animation_without_gl_says_why_in_one_line(lab, episodes, tmp_path):
    with pytest.raises(report.RenderUnavailable) as err:
        report.rollout_animation(lab, episodes[2], tmp_path / "roll.gif", backends=["bogus-gl"])
    reason = err.value.reason
    assert reason == str(err.value) and "\n" not in reason
    assert reason.startswith("no GL backend") and "bogus-gl" in reason
    assert not (tmp_path / "roll.gif").exists()


def test_rollout_animation_checks_its_input_before_rendering(lab, tmp_path):
    with pytest.raises(ValueError, match="no positions"):
        report.rollout_animation(lab, {"outcome": "lava", "segments": []}, tmp_path / "a.gif")
    with pytest.raises(OSError, match="does not exist"):
        report.rollout_animation(lab, {"outcome": "lava", "segments": []}, tmp_path / "no" / "a.gif")
