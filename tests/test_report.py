"""`vcrl report DIR`: a self-contained report.html (PNG data URIs), plots/*.png and *.svg, Table 1, the numbers."""

from __future__ import annotations

import base64
import html as htmllib
import math
import re

import pytest
from test_icrl_common import DATA, TWO_ROOMS, main_inprocess, read_iterations, read_summary

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PLOTS = ("success", "schedule", "route")


@pytest.fixture(scope="module")
def labyrinth_run(tmp_path_factory):
    """The labyrinth with the optimal trainer (value-iteration policies): it ends `satisfied`."""
    out = tmp_path_factory.mktemp("report") / "lab"
    rc, _, err = main_inprocess("run", "labyrinth", "--trainer", "optimal", "--out", out, "--json", "--no-report")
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
