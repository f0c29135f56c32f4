"""The run report: Figure 4 (success over training, training schedule), Table 1, the route, the numbers.

`write_report(run_dir)` reads a run directory and writes plots/*.png and
plots/*.svg with matplotlib (the figures are `vcrl.report.figures`, re-exported
here), then a self-contained report.html (the PNGs are embedded as data URIs).
Plotting lives in vcrl.report, outside the core stages.
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

import yaml

from vcrl.atomic import write_atomic
from vcrl.report.figures import config_layout, plot_route, plot_schedule, plot_success
from vcrl.rundir import RunDir, RunDirError
from vcrl.spec import SpecError

__all__ = ["plot_route", "plot_schedule", "plot_success", "plot_views", "write_report"]


def _load(run: Path) -> tuple[dict, list[dict], dict]:
    """The run's records, each checked for its schema version (RunDirError otherwise)."""
    rundir = RunDir.open(run)
    return rundir.config(), rundir.iterations(), rundir.summary() or {}


def plot_views(config: dict, route: list[str], plots: Path) -> Path | None:
    """The egocentric image observations at the route's entry and exit states (runs with observation: pixels)."""
    if (config.get("env") or {}).get("observation") != "pixels":
        return None
    try:
        from vcrl.report.views import route_views

        return route_views(config, route, plots / "views.png")
    except Exception:  # a report should not fail on views it cannot render
        return None


def _img(png: Path | None) -> str:
    if png is None:
        return ""
    data = base64.b64encode(png.read_bytes()).decode()
    return f'<img alt="{html.escape(png.stem)}" src="data:image/png;base64,{data}">'


def _table(rows: list[list], header: list[str]) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.4f}" if isinstance(x, float) else str(x)


def _explain(statistical: bool, confidence: float, inherited: bool = False) -> str:
    """What the guaranteed success of this run is, honestly (exact, or with a stated confidence)."""
    if not statistical:
        return (
            "Guaranteed success is the HLM's reach probability with the exact infimum over entry states of each "
            "subsystem's success, computed on the tabular model; by Theorem 1 it lower-bounds the composed system's "
            "success, exactly for that model and the executed policies."
        )
    return (
        "Guaranteed success comes only from a certification attempt on fresh rollouts (one-sided Clopper-Pearson "
        f"bounds, alpha spent across attempts): it holds with confidence {confidence:g}. Working values "
        "(rollout means minus the certification margin) decide what to train and are not certificates; the "
        "guaranteed curve is 0 until an attempt passes."
        + (
            " Subsystems an attempt marks inherited stand on their final certification in an earlier run of a "
            "transfer sequence (a bound on the room's local success, which the labyrinth's success is at least); "
            "their alpha is charged to this run's confidence, and the attempts share the rest."
            if inherited
            else ""
        )
    )


def write_report(run_dir: str | Path) -> Path:
    """Write plots/ and a self-contained report.html for a run directory; return the HTML path."""
    run = Path(run_dir)
    config, history, summary = _load(run)
    # no summary.json yet: the run is still going, or was interrupted before it ended (resume it with --resume)
    status = (
        str(summary["status"]) if summary.get("status") else f"running or interrupted after {len(history)} iterations"
    )
    statistical = config["loop"]["estimator"] == "rollouts"  # from the configuration: a summary may not exist yet
    plots = run / "plots"
    plots.mkdir(exist_ok=True)
    delta = summary.get("delta", config["loop"].get("delta") or 0.05)
    # the figures of an unfinished run say so; its route is the one planned last
    running = None if summary.get("status") else status
    route = summary.get("path", []) if summary else (history[-1]["planned_route"] if history else [])
    ball = config["layout"].get("kind") == "ball"
    if config["layout"].get("kind") == "system":  # a system file has no map: colours by the records' order
        names = list(history[-1]["subsystems"]) if history else []
    elif ball:  # the continuous labyrinth: colours by its layout's subsystem order
        from vcrl.envs.ball import ball_from_text

        try:
            lab = ball_from_text(config["layout"]["text"], config["layout"]["source"])
        except SpecError as exc:  # BallError is a SpecError
            raise RunDirError(
                f"{run / 'config.yaml'}: its ball file does not load: {' '.join(str(exc).split())}"
            ) from None
        names = list(lab.names)
    else:  # colours by the layout's subsystem order, the same in every figure
        try:
            names = list(config_layout(config).names)
        except (SpecError, yaml.YAMLError) as exc:  # LayoutError is a SpecError
            raise RunDirError(
                f"{run / 'config.yaml'}: its layout does not load: {' '.join(str(exc).split())}"
            ) from None
    inherited = any("inherited" in d for h in history for a in h["certifications"] for d in a["subsystems"].values())
    figs = []
    if history:
        figs += [
            plot_success(history, delta, plots, names=names, status=running, statistical=statistical),
            plot_schedule(history, plots, names=names, status=running),
        ]
    if ball:
        from vcrl.report.ball import ball_section

        route_png, views_png = None, None
        ball_html = ball_section(lab, run, plots, config["loop"]["confidence"])
    else:
        route_png = plot_route(config, route, plots, history, status=running)
        views_png = plot_views(config, route, plots)
        ball_html = ""

    # Table 1: requirements before and after each refinement (each change of the planned route)
    refinements, last = [], None
    for h in history:
        if h["planned_route"] != last:
            refinements.append(h)
            last = h["planned_route"]
    names = list(history[-1]["subsystems"]) if history else []
    t1 = _table(
        [[n] + [_fmt(h["requirements"].get(n)) for h in refinements] for n in names],
        ["subsystem"] + [f"iteration {h['iteration']}: {'-'.join(h['planned_route'])}" for h in refinements],
    )
    subs = summary.get("subsystems", {})
    t_sub = _table(
        [
            [
                n,
                _fmt(s.get("requirement")),
                _fmt(s.get("lower_bound")),
                _fmt(s.get("estimate")),
                _fmt(s.get("optimal")),
                _fmt(s.get("optimality_ratio")),
                f"{s.get('steps', 0):,}",
                "yes" if s.get("capped") else "",
            ]
            for n, s in subs.items()
        ],
        [
            "subsystem",
            "requirement",
            "working value" if statistical else "exact inf σ",
            "point estimate",
            "best possible σ*",
            "σ / σ*",
            "steps",
            "capped",
        ],
    )
    emp = summary.get("empirical_success") or {}
    numbers = _table(
        [
            ["status", f"{status} ({summary.get('reason')})" if summary.get("status") else status],
            ["route", " → ".join(summary.get("path", [])) or "-"],
            [
                "guaranteed success (end to end)"
                if "end to end" in str(summary.get("guarantee", ""))
                else "guaranteed success (Theorem 1)",
                _fmt(summary.get("guaranteed_success")),
            ],
            ["what is guaranteed", summary.get("guarantee", "-")],
            ["predicted success (point estimates)", _fmt(summary.get("predicted_success"))],
            ["exact composite success", _fmt(summary.get("exact_success"))],
            [
                "empirical success",
                f"{_fmt(emp.get('mean'))} [{_fmt(emp.get('lower'))}, {_fmt(emp.get('upper'))}], {emp.get('rollouts', 0)} rollouts",
            ],
            ["required", _fmt(1 - delta)],
            ["iterations", summary.get("iterations")],
            ["training steps", f"{summary.get('total_steps', 0):,}"],
            ["estimation steps", f"{summary.get('estimation_steps', 0):,}"],
            ["wall time (s)", _fmt(summary.get("wall_time_s"))],
            ["seed", summary.get("seed")],
            ["trainer", config.get("trainer")],
            ["layout", config["layout"]["name"]],
            ["vcrl", config.get("vcrl_version")],
        ],
        ["quantity", "value"],
    )
    page = f"""<!doctype html>
<html><head><meta charset="utf-8"><title>vcrl run: {html.escape(config["layout"]["name"])}</title>
<style>body{{font-family:sans-serif;max-width:1000px;margin:2em auto;color:#222}}
table{{border-collapse:collapse;margin:1em 0}}td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}}
th{{background:#f3f3f3}}td:first-child{{text-align:left}}img{{max-width:100%}}</style></head><body>
<h1>ICRL on {html.escape(config["layout"]["name"])}: {html.escape(status)}</h1>
<p>{html.escape(_explain(statistical, config["loop"]["confidence"], inherited))} The predicted success uses point estimates, as the paper does.</p>
<h2>The run</h2>{numbers}
<h2>Task success over training (Figure {5 if ball else 4}, left)</h2>{_img(figs[0] if figs else None)}
<h2>Training schedule (Figure {5 if ball else 4}, right)</h2>{_img(figs[1] if len(figs) > 1 else None)}
<h2>Subtask requirements at each refinement (Table 1)</h2>{t1}
<h2>Subsystems</h2>{t_sub}
{ball_html or f"<h2>{'Route planned so far' if running else 'Final route'}</h2>{_img(route_png)}"}
{f"<h2>Egocentric image observations (the policies' input)</h2>{_img(views_png)}" if views_png else ""}
</body></html>
"""
    out = run / "report.html"
    write_atomic(out, page)
    return out
