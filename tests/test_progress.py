"""`vcrl run`'s progress: a rich live display on a terminal, plain unwrapped lines elsewhere.

Both are fed the events of a real run (the labyrinth with the oracle trainer,
which caps nothing, and a synthetic cap and replan for the lines that run
does not produce).
"""

from __future__ import annotations

import io
import re

from rich.console import Console

from vcrl import experiment
from vcrl.progress import LiveDisplay, event_line, plain, progress

ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


def _events(tmp_path) -> list[dict]:
    config = experiment.resolve("labyrinth", {}, 0, None, "optimal")
    events: list[dict] = []
    experiment.run(config, tmp_path / "run", events.append)
    return events


def test_live_display_on_a_terminal(tmp_path):
    events = _events(tmp_path)
    buf = io.StringIO()
    console = Console(file=buf, force_terminal=True, width=160, color_system=None)
    with progress(console) as on_event:
        assert isinstance(on_event, LiveDisplay)
        for ev in events:
            on_event(ev)
            if ev["event"] == "iteration":  # the panel, as drawn after this event
                panel = Console(file=io.StringIO(), width=160, color_system=None)
                panel.print(on_event._render())
                drawn = panel.file.getvalue()
                record = ev["record"]
                assert f"iteration {record['iteration']}: planned route" in drawn
                for name in record["planned_route"]:
                    assert re.search(rf"^\s*{name}\s+{record['requirements'][name]:.4f}\s", drawn, re.M), name
                assert f"{record['total_steps']}/{events[0]['config']['loop']['budget']}" in drawn
                assert re.search(rf"training {record['trained']} \(requirement", drawn)
    text = ANSI.sub("", buf.getvalue())
    iterations = [ev["record"] for ev in events if ev["event"] == "iteration"]
    for r in iterations:  # the lasting lines stay above the panel
        assert re.search(rf"iteration\s+{r['iteration']}\s+{r['trained']}\s", text)
    end = events[-1]
    assert end["event"] == "end" and f"ended {end['status']} after {end['iteration']} iterations" in text


def test_plain_lines_off_a_terminal(tmp_path):
    events = _events(tmp_path) + [
        {"event": "capped", "subsystem": "c4", "steps": 501760, "value": 0.93, "requirement": 0.9873},
        {"event": "replan", "before": ["c0", "c4", "c5", "c9"], "after": ["c1", "c3", "c8", "c10", "c11"]},
    ]
    buf = io.StringIO()
    console = Console(file=buf, width=240, soft_wrap=True, highlight=False)
    with progress(console) as on_event:
        assert not isinstance(on_event, LiveDisplay)
        for ev in events:
            on_event(ev)
    lines = buf.getvalue().splitlines()
    assert "\x1b" not in buf.getvalue()
    kinds = [ev["event"] for ev in events]
    assert len(lines) == len(kinds)  # one line per event, none wrapped (the longest are > 80 columns)
    assert max(map(len, lines)) > 80
    assert lines[kinds.index("capped")] == (
        "capped: c4 after 501,760 steps at 0.9300 (requirement 0.9873); it is not trained again"
    )
    assert lines[kinds.index("replan")] == "replanned: route c0-c4-c5-c9 -> c1-c3-c8-c10-c11"
    assert lines[-3].startswith("ended satisfied after")


def test_no_route_while_the_system_is_worth_nothing():
    record = {
        "iteration": 1,
        "trained": "c1",
        "subsystems": {"c1": {"exact": 0.0, "lower_bound": 0.0}},
        "train_steps_per_s": 1000.0,
        "total_steps": 50176,
        "route": ["c0", "c4", "c5", "c9"],
        "planned_success": 0.0,
        "guaranteed_success": 0.0,
        "predicted_success": 0.0,
        "empirical_success": {"mean": 0.0},
    }
    line = event_line({"event": "iteration", "record": record})
    assert line is not None and "route -" in line and "c0-c4" not in line
    buf = io.StringIO()
    plain(Console(file=buf, width=240, soft_wrap=True))({"event": "unknown"})
    assert buf.getvalue() == ""
