"""The run report: Figure 4 (success over training, training schedule), Table 1, the route, the numbers.

`write_report(run_dir)` reads a run directory and writes plots/*.png and
plots/*.svg with matplotlib, then a self-contained report.html (the PNGs are
embedded as data URIs).  Plotting lives here, outside the core stages.
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

from vcrl import yamlio
from vcrl.atomic import write_atomic
from vcrl.rundir import RunDir


def _load(run: Path) -> tuple[dict, list[dict], dict]:
    """The run's records, each checked for its schema version (RunDirError otherwise)."""
    rundir = RunDir.open(run)
    return rundir.config(), rundir.iterations(), rundir.summary() or {}


def _save(fig, plots: Path, name: str) -> Path:
    png = plots / f"{name}.png"
    fig.savefig(png, dpi=110, bbox_inches="tight")
    fig.savefig(plots / f"{name}.svg", bbox_inches="tight")
    return png


def plot_success(history: list[dict], delta: float, plots: Path) -> Path:
    """Figure 4 left: required, empirical, HLM-predicted and guaranteed task success, and each subsystem's curve."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [h["total_steps"] for h in history]
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    ax.axhline(1 - delta, color="tab:red", ls="--", label=f"required ({1 - delta:.2f})")
    emp = [h["empirical_success"] for h in history]
    ax.plot(steps, [e["mean"] for e in emp], color="black", label="empirical (rollouts)")
    ax.fill_between(steps, [e["lower"] for e in emp], [e["upper"] for e in emp], color="black", alpha=0.15)
    ax.plot(
        steps,
        [h["predicted_success"] for h in history],
        color="tab:blue",
        ls=":",
        label="HLM predicted (point estimates)",
    )
    ax.plot(steps, [h["guaranteed_success"] for h in history], color="tab:green", label="guaranteed (Theorem 1)")
    if any(h.get("planned_success", h["guaranteed_success"]) != h["guaranteed_success"] for h in history):
        # rollouts mode: the loop plans with working values, which are not a guarantee
        ax.plot(
            steps,
            [h["planned_success"] for h in history],
            color="tab:olive",
            ls="--",
            label="planned (working values, not certified)",
        )
    if any(h.get("exact_success") is not None for h in history):
        ax.plot(steps, [h.get("exact_success") for h in history], color="tab:purple", ls="-.", label="exact composite")
    ax.set_ylabel("task success")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(loc="lower right", fontsize=8)
    names = list(history[-1]["subsystems"]) if history else []
    for n in names:
        vals = [h["subsystems"][n]["lower_bound"] for h in history]
        if max(vals) > 0:
            bx.plot(steps, vals, label=n)
    bx.set_xlabel("training steps")
    bx.set_ylabel("certified subsystem success")
    bx.set_ylim(-0.02, 1.02)
    if bx.lines:  # no curve when nothing was trained: a legend would only warn
        bx.legend(ncol=4, fontsize=7, loc="lower right")
    png = _save(fig, plots, "success")
    plt.close(fig)
    return png


def plot_schedule(history: list[dict], plots: Path) -> Path:
    """Figure 4 right: which subsystem was trained at each iteration."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(history[-1]["subsystems"]) if history else []
    fig, ax = plt.subplots(figsize=(8, 3.2))
    for h in history:
        if h["trained"] is None:
            continue
        y = names.index(h["trained"])
        ax.barh(y, h["steps_trained"], left=h["total_steps"] - h["steps_trained"], color=f"C{y % 10}")
    ax.set_yticks(range(len(names)), names)
    ax.set_xlabel("training steps")
    ax.set_title("training schedule")
    png = _save(fig, plots, "schedule")
    plt.close(fig)
    return png


def plot_route(config: dict, route: list[str], plots: Path) -> Path | None:
    """The final route drawn on the labyrinth: each subsystem as an arrow from its entry to its exit."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from vcrl.envs.layout import layout_from_dict

    try:
        lay = layout_from_dict(yamlio.load(config["layout"]["text"]), source=config["layout"]["source"])
    except Exception:  # a report should not fail on a layout it cannot draw
        return None
    colours = {
        "#": (0.25, 0.25, 0.25),
        "L": (1.0, 0.55, 0.1),
        "G": (0.3, 0.8, 0.3),
        "S": (0.6, 0.8, 1.0),
        "D": (0.85, 0.75, 0.55),
    }
    img = np.ones((lay.height, lay.width, 3))
    for y, row in enumerate(lay.rows):
        for x, ch in enumerate(row):
            img[y, x] = colours.get(ch, (1, 1, 1))
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.imshow(img, interpolation="nearest")
    for k, name in enumerate(route):
        c = lay.subsystem(name)
        ((x0, y0, _),) = [next(iter(sorted(c.entry)))]
        xs = [s[0] for s in c.exit]
        ys = [s[1] for s in c.exit]
        x1, y1 = float(np.mean(xs)), float(np.mean(ys))
        ax.annotate("", (x1, y1), (x0, y0), arrowprops={"arrowstyle": "->", "color": f"C{k % 10}", "lw": 2.5})
        ax.text((x0 + x1) / 2, (y0 + y1) / 2, name, color=f"C{k % 10}", fontsize=10, weight="bold")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title("route: " + " → ".join(route) if route else "no route")
    png = _save(fig, plots, "route")
    plt.close(fig)
    return png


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


def _explain(statistical: bool, confidence: float) -> str:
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
    figs = []
    if history:
        figs += [plot_success(history, delta, plots), plot_schedule(history, plots)]
    route_png = plot_route(config, summary.get("path", []), plots)
    views_png = plot_views(config, summary.get("path", []), plots)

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
            ["guaranteed success (Theorem 1)", _fmt(summary.get("guaranteed_success"))],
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
<p>{html.escape(_explain(statistical, config["loop"]["confidence"]))} The predicted success uses point estimates, as the paper does.</p>
<h2>The run</h2>{numbers}
<h2>Task success over training (Figure 4, left)</h2>{_img(figs[0] if figs else None)}
<h2>Training schedule (Figure 4, right)</h2>{_img(figs[1] if len(figs) > 1 else None)}
<h2>Subtask requirements at each refinement (Table 1)</h2>{t1}
<h2>Subsystems</h2>{t_sub}
<h2>Final route</h2>{_img(route_png)}
{f"<h2>Egocentric image observations (the policies' input)</h2>{_img(views_png)}" if views_png else ""}
</body></html>
"""
    out = run / "report.html"
    write_atomic(out, page)
    return out
