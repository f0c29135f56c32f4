"""`vcrl report DIR`: a self-contained report.html (PNG data URIs), plots/*.png and *.svg, Table 1, the numbers."""

from __future__ import annotations

import base64
import re

import pytest
from test_icrl_common import DATA, TWO_ROOMS, main_inprocess, read_iterations, read_summary

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PLOTS = ("success", "schedule", "route")


@pytest.fixture(scope="module")
def labyrinth_run(tmp_path_factory):
    """The labyrinth with the optimal trainer: a refinement from the left to the right route."""
    out = tmp_path_factory.mktemp("report") / "lab"
    rc, _, err = main_inprocess("run", "labyrinth", "--trainer", "optimal", "--out", out, "--json", "--no-report")
    assert rc == 0, err
    return out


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
    # the numbers
    assert "satisfied" in html and f"{s['guaranteed_success']:.4f}" in html and f"{s['predicted_success']:.4f}" in html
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
    # the optimality ratio sigma / sigma* per subsystem
    assert "σ / σ*" in html and f"{s['subsystems']['c4']['optimality_ratio']:.4f}" in html


def test_report_is_rewritten_in_place(labyrinth_run):
    run = labyrinth_run
    assert main_inprocess("report", run)[0] == 0
    first = (run / "report.html").read_text()
    assert main_inprocess("report", run)[0] == 0
    assert len((run / "report.html").read_text()) == pytest.approx(len(first), rel=0.05)
    assert not list(run.glob(".*.tmp")) and not list((run / "plots").glob(".*.tmp"))


def test_report_of_a_run_that_ended_before_training(tmp_path):
    """Infeasible from the start (sigma* caps): one iteration-0 record, still a complete report."""
    out = tmp_path / "tight"
    rc, _, err = main_inprocess("run", DATA / "two-rooms-tight.yaml", "--trainer", "optimal", "--out", out)
    assert rc == 0, err
    html = (out / "report.html").read_text()
    check_self_contained(html)
    assert "infeasible" in html and "capped by" in html


def test_report_of_a_run_killed_before_its_first_iteration(tmp_path):
    from vcrl import experiment
    from vcrl.rundir import RunDir

    out = tmp_path / "fresh"
    RunDir.create(out, experiment.resolve(str(TWO_ROOMS), {}, 0, None, "optimal"))
    rc, stdout, err = main_inprocess("report", out)
    assert rc == 0, err
    assert (out / "report.html").exists()
