"""`vcrl report DIR`: a self-contained report.html (PNG data URIs), plots/*.png and *.svg, Table 1, the numbers."""

from __future__ import annotations

import base64
import html as htmllib
import math
import re

import pytest
from test_icrl_common import DATA, LABYRINTH, TWO_ROOMS, main_inprocess, read_iterations, read_summary

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PLOTS = ("success", "schedule", "route")


@pytest.fixture(scope="module")
def labyrinth_run(tmp_path_factory):
    """The labyrinth with the optimal trainer (value-iteration policies) under Algorithm 1's schedule, which
    refines from the left route to the right one: it ends `satisfied`."""
    tmp = tmp_path_factory.mktemp("report")
    cfg = tmp / "paper.yaml"
    cfg.write_text("loop: {schedule: paper}\n")
    out = tmp / "lab"
    rc, _, err = main_inprocess(
        "run", "labyrinth", "--trainer", "optimal", "--out", out, "--json", "--no-report", "--config", cfg
    )
    assert rc == 0, err
    return out


def table_rows(html: str) -> list[list[str]]:
    """The cells of each body row (<td>) of an HTML fragment."""
    return [re.findall(r"<td>(.*?)</td>", r) for r in re.findall(r"<tr>(.*?)</tr>", html) if "<td>" in r]


def images(html: str) -> list[str]:
    return re.findall(r"<img\b[^>]*\bsrc=\"([^\"]*)\"", html)


def check_self_contained(html: str) -> None:
    srcs = images(html)
    assert srcs
    for src in srcs:
        assert src.startswith("data:image/png;base64,"), src[:60]
        assert base64.b64decode(src.split(",", 1)[1], validate=True).startswith(PNG_MAGIC)
    # nothing fetched from elsewhere: no external scripts, styles, images or links
    assert not re.search(r"<(script|link|iframe)\b", html, re.I)
    assert not re.search(r"\b(src|href)=\"(?!data:)", html, re.I)
    assert "url(" not in html


def test_report_command(labyrinth_run):
    run = labyrinth_run
    assert not (run / "report.html").exists()
    rc, out, err = main_inprocess("report", run)
    assert rc == 0, err
    assert out.strip() == str(run / "report.html")
    html = (run / "report.html").read_text()
    assert html.lstrip().lower().startswith("<!doctype html>") and html.rstrip().endswith("</html>")
    check_self_contained(html)
    assert len(images(html)) == 3  # Figure 4 left and right, the route
    for name in PLOTS:
        png, svg = run / "plots" / f"{name}.png", run / "plots" / f"{name}.svg"
        assert png.read_bytes().startswith(PNG_MAGIC)
        assert "<svg" in svg.read_text()[:2000]
    s = read_summary(run)
    # the numbers: the status in the heading and the status row, not just somewhere in the text
    assert s["status"] == "satisfied"
    assert "<h1>ICRL on labyrinth: satisfied</h1>" in html
    assert f"<td>status</td><td>satisfied ({htmllib.escape(s['reason'])})</td>" in html
    assert f"<td>guaranteed success (Theorem 1)</td><td>{s['guaranteed_success']:.4f}</td>" in html
    assert f"<td>predicted success (point estimates)</td><td>{s['predicted_success']:.4f}</td>" in html
    assert f"<td>required</td><td>{1 - 0.05:.4f}</td>" in html  # delta = 0.05
    # independent arithmetic on the summary's subsystem records: every route here is a chain of single
    # states, so the guarantee shown is the product of the route's certified values (certified =
    # min(lower bound, sigma*)), and it must reach 1 - delta for `satisfied`
    subs = s["subsystems"]
    product = math.prod(min(subs[n]["lower_bound"], subs[n]["optimal"]) for n in s["path"])
    assert product >= 0.95
    assert f"{product:.4f}" == f"{s['guaranteed_success']:.4f}"
    assert f"{s['total_steps']:,}" in html and " → ".join(s["path"]) in html
    # Table 1: requirements at each refinement (measured: the first plan on the left route, the last on the right)
    planned = []
    for r in read_iterations(run):
        if not planned or planned[-1][1] != r["planned_route"]:
            planned.append((r["iteration"], r["planned_route"]))
    assert planned[0][1] == ["c0", "c4", "c5", "c9"] and planned[-1][1] == s["path"]
    for it, route in planned:
        assert f"iteration {it}: {'-'.join(route)}" in html
    table1 = html.split("(Table 1)", 1)[1].split("</table>", 1)[0]
    assert table1.count("<tr>") == 1 + len(s["subsystems"])  # a header and one row per subsystem
    # the first plan by hand: all estimates 0, every sigma* above 0.95 ** (1/4) (c4's, the smallest on the
    # route, is 0.9877), so the program min sum p s.t. prod p >= 0.95 over the 4-route gives each
    # p = 0.95 ** (1/4) = 0.9873 (AM-GM) and 0 off the route
    assert min(subs[n]["optimal"] for n in planned[0][1]) > 0.95**0.25  # the premise of the derivation
    first = {row[0]: row[1] for row in table_rows(table1)}
    assert first == {n: (f"{0.95**0.25:.4f}" if n in planned[0][1] else "0.0000") for n in s["subsystems"]}
    # the optimality ratio sigma / sigma*, recomputed from the summary's exact sigma and sigma*
    c4 = subs["c4"]
    assert "σ / σ*" in html and f"{c4['exact'] / c4['optimal']:.4f}" in html
    c4_row = next(
        r for r in table_rows(html.split("<h2>Subsystems</h2>", 1)[1].split("</table>", 1)[0]) if r[0] == "c4"
    )
    assert c4_row[5] == f"{c4['exact'] / c4['optimal']:.4f}"


def test_report_is_rewritten_in_place(labyrinth_run):
    run = labyrinth_run
    assert main_inprocess("report", run)[0] == 0
    first = (run / "report.html").read_text()
    (run / "report.html").write_text("stale")  # a rewrite must replace this, not keep or append to it
    assert main_inprocess("report", run)[0] == 0
    assert (run / "report.html").read_text() == first  # a function of the run directory alone
    assert not list(run.glob(".*.tmp")) and not list((run / "plots").glob(".*.tmp"))


def test_report_of_a_run_that_ended_before_training(tmp_path):
    """Infeasible from the start (sigma* caps): one iteration-0 record, still a complete report."""
    out = tmp_path / "tight"
    rc, _, err = main_inprocess("run", DATA / "two-rooms-tight.yaml", "--trainer", "optimal", "--out", out)
    assert rc == 0, err
    html = (out / "report.html").read_text()
    check_self_contained(html)
    s = read_summary(out)
    assert s["status"] == "infeasible" and "capped by" in s["reason"]
    assert "<h1>ICRL on two-rooms-tight: infeasible</h1>" in html
    assert f"<td>status</td><td>infeasible ({htmllib.escape(s['reason'])})</td>" in html
    assert ": satisfied</h1>" not in html  # negative control for the heading check of the satisfied run


def test_report_of_a_run_killed_before_its_first_iteration(tmp_path):
    from vcrl import experiment
    from vcrl.rundir import RunDir

    out = tmp_path / "fresh"
    RunDir.create(out, experiment.resolve(str(TWO_ROOMS), {}, 0, None, "optimal"))
    rc, stdout, err = main_inprocess("report", out)
    assert rc == 0, err
    assert stdout.strip() == str(out / "report.html")
    html = (out / "report.html").read_text()
    check_self_contained(html)
    assert len(images(html)) == 1  # the layout (no route yet); no Figure 4 without iterations
    assert not (out / "plots" / "success.png").exists() and not (out / "plots" / "schedule.png").exists()
    table1 = html.split("(Table 1)", 1)[1].split("</table>", 1)[0]
    assert table1.count("<tr>") == 1  # the header only: no refinement yet
    assert "<td>guaranteed success (Theorem 1)</td><td>-</td>" in html  # no number is made up
    # it says what state the run is in, rather than "None"
    assert ": running or interrupted after 0 iterations</h1>" in html and "None" not in html.split("</h1>")[0]


# ---------------------------------------------------------------- the figures (issue 13)

SVG = "{http://www.w3.org/2000/svg}"
LAB_NAMES = [f"c{k}" for k in range(12)]
LEFT, RIGHT = ["c0", "c4", "c5", "c9"], ["c1", "c3", "c8", "c10", "c11"]


def synthetic_history() -> list[dict]:
    """Iteration records of a labyrinth run that trains c0, gets stuck on c4 (capped after iteration 3),
    replans to the right route at iteration 4 and reaches 1 - delta there; 100 steps per iteration."""
    trained = ["c0", "c4", "c4", "c1", "c3", "c8", "c10", "c11"]
    reached = {"c0": 0.99, "c4": 0.02, "c1": 0.999, "c3": 0.998, "c8": 0.997, "c10": 0.996, "c11": 0.995}
    steps, value, capped, out = dict.fromkeys(LAB_NAMES, 0), dict.fromkeys(LAB_NAMES, 0.0), set(), []
    for i, name in enumerate(trained, 1):
        steps[name] += 100
        value[name] = reached[name]
        if i == 3:
            capped.add("c4")
        route = LEFT if i <= 3 else RIGHT
        g = max(math.prod(value[n] for n in LEFT), math.prod(value[n] for n in RIGHT))
        out.append(
            {
                "iteration": i,
                "trained": name,
                "steps_trained": 100,
                "total_steps": 100 * i,
                "planned_route": route,
                "route": route,
                "requirements": {n: 0.99 if n in route else 0.0 for n in LAB_NAMES},
                "subsystems": {
                    n: {
                        "steps": steps[n],
                        "capped": n in capped,
                        "lower_bound": value[n],
                        "estimate": min(1.0, value[n] + 0.001) if steps[n] else 0.0,  # rollouts, above the bound
                    }
                    for n in LAB_NAMES
                },
                "guaranteed_success": g,
                "planned_success": g,
                "predicted_success": g,
                "exact_success": g,
                "empirical_success": {"mean": g, "lower": max(0.0, g - 0.05), "upper": min(1.0, g + 0.02)},
            }
        )
    return out


def svg_root(path):
    import xml.etree.ElementTree as ET

    return ET.fromstring(path.read_text())


def svg_groups(root) -> dict:
    return {g.get("id"): g for g in root.iter(f"{SVG}g") if g.get("id")}


def svg_texts(root) -> list[str]:
    return ["".join(t.itertext()) for t in root.iter(f"{SVG}text")]


def style(element, prop: str) -> str | None:
    """A CSS property of an SVG element's style attribute."""
    m = re.search(rf"(?:^|;)\s*{prop}:\s*([^;]+)", element.get("style", ""))
    return m.group(1).strip() if m else None


def vertices(path_element) -> list[tuple[float, float]]:
    """The (x, y) vertices of an SVG path made of M and L commands."""
    d = path_element.get("d")
    assert re.fullmatch(r"[\sML\d.\-e]+", d), d  # a polyline: no curves
    nums = [float(v) for v in re.findall(r"-?\d+(?:\.\d+)?(?:e-?\d+)?", d)]
    return list(zip(nums[::2], nums[1::2]))


def test_success_curves_are_steps_from_zero_steps(labyrinth_run):
    """Values change only at iterations: each curve is axis-parallel segments, jumps included."""
    from vcrl.report.figures import success_figure

    assert main_inprocess("report", labyrinth_run)[0] == 0
    groups = svg_groups(svg_root(labyrinth_run / "plots" / "success.svg"))
    records = read_iterations(labyrinth_run)
    curves = ["task-guaranteed", "task-predicted"] + [f"success-{n}" for n in read_summary(labyrinth_run)["path"]]
    for gid in curves:
        pts = vertices(groups[gid].find(f"{SVG}path"))
        segments = list(zip(pts, pts[1:]))
        assert all(abs(a[0] - b[0]) < 1e-6 or abs(a[1] - b[1]) < 1e-6 for a, b in segments), gid
        assert any(abs(a[0] - b[0]) < 1e-6 and abs(a[1] - b[1]) > 1 for a, b in segments), gid  # a jump
        assert any(abs(a[1] - b[1]) < 1e-6 and abs(a[0] - b[0]) > 1 for a, b in segments), gid  # a level
    # the curves start at 0 training steps (nothing certified yet) and have a point at every iteration
    fig = success_figure(records, 0.05)
    lines = {line.get_gid(): line for a in fig.axes for line in a.get_lines()}
    g = lines["task-guaranteed"]
    assert list(g.get_xdata()) == [0] + [r["total_steps"] for r in records]
    assert list(g.get_ydata()) == [0.0] + [r["guaranteed_success"] for r in records]
    assert g.get_marker() not in (None, "None", "", " ")


def test_each_subsystem_has_one_colour_in_every_figure(tmp_path):
    from vcrl.envs import load_layout
    from vcrl.report.page import plot_route, plot_schedule, plot_success

    hist = synthetic_history()
    plot_success(hist, 0.05, tmp_path)
    plot_schedule(hist, tmp_path)
    plot_route(load_layout(LABYRINTH), RIGHT, tmp_path, hist)
    colours: dict[str, set] = {}
    found = {"success": set(), "schedule": set(), "route": set()}
    for fig in found:
        for gid, g in svg_groups(svg_root(tmp_path / f"{fig}.svg")).items():
            m = re.fullmatch(rf"{fig}-(c\d+)(?:-\d+)?", gid)
            if m:
                p = g.find(f"{SVG}path")
                colours.setdefault(m.group(1), set()).add(style(p, "fill" if fig == "schedule" else "stroke"))
                found[fig].add(m.group(1))
    trained = {"c0", "c4", "c1", "c3", "c8", "c10", "c11"}
    assert found["success"] == found["schedule"] == trained
    assert found["route"] == set(RIGHT) | set(LEFT)  # the final route and the abandoned one
    assert all(len(c) == 1 for c in colours.values()), colours
    one = {n: next(iter(c)) for n, c in colours.items()}
    assert one["c0"] != one["c10"] and one["c1"] != one["c11"]
    assert len(set(one.values())) == len(one)  # every subsystem drawn has a colour of its own


def test_replans_and_caps_are_annotated(tmp_path):
    from vcrl.envs import load_layout
    from vcrl.report.figures import success_figure
    from vcrl.report.page import plot_route, plot_schedule, plot_success

    hist = synthetic_history()
    plot_success(hist, 0.05, tmp_path)
    texts = " ".join(svg_texts(svg_root(tmp_path / "success.svg")))
    assert "replan: c0-c4-c5-c9 → c1-c3-c8-c10-c11" in texts and "c4 capped" in texts
    # where: c4 is capped after iteration 3 (300 steps), the replan comes before iteration 4 trains (also 300)
    fig = success_figure(hist, 0.05)
    lines = {line.get_gid(): line for a in fig.axes for line in a.get_lines()}
    assert list(lines["event-0-task"].get_xdata()) == [300, 300]
    assert "event-1-task" not in lines  # the cap and the replan at the same point share one line
    cap = lines["success-c4-capped"]
    assert (list(cap.get_xdata()), list(cap.get_ydata())) == ([300], [0.02])
    # the planned route's prediction: the product of its point estimates (hand-computed from the records' inputs)
    planned = list(lines["task-planned-route"].get_ydata())
    assert planned[:4] == [0.0, 0.0, 0.0, 0.0]  # c5 and c9 of the left route, then c3.. of the right, untrained
    assert planned[-1] == pytest.approx(1.0 * 0.999 * 0.998 * 0.997 * 0.996, abs=1e-12)  # c1 .. c11, + 0.001
    assert planned[-1] != pytest.approx(hist[-1]["predicted_success"], abs=1e-6)
    plot_schedule(hist, tmp_path)
    assert "schedule-c4-capped" in svg_groups(svg_root(tmp_path / "schedule.svg"))
    # the route map: the abandoned route dashed, with a legend entry
    plot_route(load_layout(LABYRINTH), RIGHT, tmp_path, hist)
    root = svg_root(tmp_path / "route.svg")
    assert "abandoned: c0-c4-c5-c9" in svg_texts(root)
    groups = svg_groups(root)
    assert style(groups["route-c4"].find(f"{SVG}path"), "stroke-dasharray") is not None
    assert style(groups["route-c10"].find(f"{SVG}path"), "stroke-dasharray") is None
    # negative control: before the cap and the replan, neither is drawn
    plot_success(hist[:2], 0.05, tmp_path, name="early")
    early = " ".join(svg_texts(svg_root(tmp_path / "early.svg")))
    assert "replan" not in early and "capped" not in early


def test_legends_lie_outside_the_axes():
    from vcrl.envs import load_layout
    from vcrl.report.figures import route_figure, schedule_figure, success_figure

    hist = synthetic_history()
    figs = {
        "success": success_figure(hist, 0.05),
        "schedule": schedule_figure(hist),
        "route": route_figure(load_layout(LABYRINTH), RIGHT, hist),
    }
    for name, fig in figs.items():
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        legends = [(a, a.get_legend()) for a in fig.axes if a.get_legend() is not None]
        assert len(legends) == (2 if name == "success" else 1), name
        for ax, legend in legends:
            assert legend.get_window_extent(renderer).x0 >= ax.get_window_extent(renderer).x1, name


def test_report_of_an_interrupted_run_says_so_in_its_figures(labyrinth_run, tmp_path):
    import shutil

    run = tmp_path / "interrupted"
    shutil.copytree(labyrinth_run, run)
    (run / "summary.json").unlink()
    n = len(read_iterations(run))
    assert main_inprocess("report", run)[0] == 0
    assert f"running or interrupted after {n} iterations</h1>" in (run / "report.html").read_text()
    for name in PLOTS:
        texts = svg_texts(svg_root(run / "plots" / f"{name}.svg"))
        assert any(f"(running or interrupted after {n} iterations)" in t for t in texts), name
    # negative control: the finished run's figures do not say it
    assert main_inprocess("report", labyrinth_run)[0] == 0
    for name in PLOTS:
        assert not any("running" in t for t in svg_texts(svg_root(labyrinth_run / "plots" / f"{name}.svg")))


# ---------------------------------------------------------------- vcrl env show


def yaml_cells(layout_file) -> tuple[list[str], dict[str, dict[str, set]]]:
    """The map rows and each subsystem's entry and exit cells (x, y), read with PyYAML alone."""
    import yaml

    data = yaml.safe_load(layout_file.read_text())
    rows = data["map"].strip("\n").split("\n")
    where = lambda ch: {(x, y) for y, row in enumerate(rows) for x, c in enumerate(row) if c == ch}
    keyword = {"target": where("G"), "goal": where("G"), "start": where("S")}
    assert data.get("target", "goal") == "goal"  # so 'target' is the G cells
    subs = {}
    for s in data["subsystems"]:
        subs[s["name"]] = {
            side: keyword[s[side]] if isinstance(s[side], str) else {(v[0], v[1]) for v in s[side]}
            for side in ("entry", "exit")
        }
    return rows, subs


@pytest.mark.parametrize("layout", [LABYRINTH, TWO_ROOMS], ids=["labyrinth", "two-rooms"])
def test_env_show_marks_entry_and_exit_cells(layout):
    rows, subs = yaml_cells(layout)
    rc, out, err = main_inprocess("env", "show", layout)
    assert rc == 0, err
    grid = {}
    for line in out.splitlines():
        m = re.fullmatch(r"\s*(\d+) (\S+)", line)
        if m and len(m.group(2)) == len(rows[0]):
            grid[int(m.group(1))] = m.group(2)
    assert sorted(grid) == list(range(len(rows)))
    keyed = {}
    for line in out.splitlines():
        m = re.fullmatch(r"\s+(\S)\s+\((\d+), (\d+)\)\s+\w+\s+(.*)", line)
        if m:
            keyed[m.group(1)] = ((int(m.group(2)), int(m.group(3))), m.group(4).split(", "))
    marked = set()
    for name, sides in subs.items():
        for side, word in (("entry", "in"), ("exit", "out")):
            for x, y in sides[side]:
                key = grid[y][x]  # row y, column x: a swapped x and y lands elsewhere
                assert key in keyed, (name, side, x, y)
                assert keyed[key][0] == (x, y)
                assert any(label.split()[:2] == [name, word] for label in keyed[key][1]), (name, side, keyed[key])
                marked.add((x, y))
    # every other cell is the map as written
    for y, row in enumerate(rows):
        for x, ch in enumerate(row):
            if (x, y) not in marked:
                assert grid[y][x] == ch, (x, y)
    # one line per subsystem with its entry and exit cells as (x, y)
    for name, sides in subs.items():
        line = next(row for row in out.splitlines() if row.split()[:1] == [name])
        entry, exit_ = line.split("->")
        assert all(f"({x}, {y})" in entry for x, y in sides["entry"]), line
        assert all(f"({x}, {y})" in exit_ for x, y in sides["exit"]), line


def test_env_show_png_labels_each_entry_and_exit_at_its_cell(tmp_path):
    from vcrl.report.maps import layout_figure

    rc, out, err = main_inprocess("env", "show", "labyrinth", "--png", tmp_path / "lab.png")
    assert rc == 0, err
    assert (tmp_path / "lab.png").read_bytes().startswith(PNG_MAGIC) and "(3, 5)" in out
    _, subs = yaml_cells(LABYRINTH)
    fig = layout_figure(LABYRINTH)
    (ax,) = [a for a in fig.axes if a.get_images()]
    at = {}
    for t in ax.texts:
        words = t.get_text().split()
        if len(words) >= 2 and words[1] in ("in", "out"):
            at.setdefault((words[0], words[1]), set()).add(tuple(int(v) for v in t.xy))
    for name, sides in subs.items():
        assert at[(name, "in")] == sides["entry"] and at[(name, "out")] == sides["exit"], name
    assert [t.get_text() for t in ax.get_xticklabels()] == [str(x) for x in range(20)]  # cell indices on the axes
    assert [t.get_text() for t in ax.get_yticklabels()] == [str(y) for y in range(20)]


@pytest.mark.parametrize(
    "args",
    [["no-such-layout"], ["labyrinth", "--png", "{tmp}/missing/dir/map.png"], ["labyrinth", "--png", "{tmp}"]],
    ids=["unknown layout", "missing directory", "a directory"],
)
def test_env_show_bad_input_gives_one_line(tmp_path, args):
    rc, out, err = main_inprocess("env", "show", *[a.format(tmp=tmp_path) for a in args])
    assert rc == 2
    assert out == "" and len(err.splitlines()) == 1 and err.startswith("vcrl: error: ")
    assert not list(tmp_path.rglob("*.png")) and not list(tmp_path.rglob("*.tmp"))


def test_report_refuses_a_config_whose_layout_no_longer_loads(labyrinth_run, tmp_path):
    """An edited config.yaml whose layout text no longer parses: one line naming config.yaml, exit 2, no report."""
    import shutil

    import yaml

    run = tmp_path / "edited"
    shutil.copytree(labyrinth_run, run)
    (run / "report.html").unlink(missing_ok=True)
    config = yaml.safe_load((run / "config.yaml").read_text())
    layout = yaml.safe_load(config["layout"]["text"])
    layout["map"] = layout["map"].replace("S", "X", 1)  # an unknown map character
    config["layout"]["text"] = yaml.safe_dump(layout, sort_keys=False)
    (run / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    rc, out, err = main_inprocess("report", run)  # the seal tells first
    assert rc == 2 and out == "" and err.count("\n") == 1 and "layout.text is not the value it was sealed with" in err
    # without the seal and dependencies (a record written before vcrl sealed them), the layout's own check tells
    del config["seal"], config["dependencies"]
    (run / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    rc, out, err = main_inprocess("report", run)
    assert rc == 2 and out == ""
    assert err.count("\n") == 1 and "config.yaml" in err and "unknown map character 'X'" in err
    assert not (run / "report.html").exists()
