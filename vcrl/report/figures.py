"""The report's figures, drawn from iteration records (iterations.jsonl): success over training, schedule, route.

Values only change at iterations, so every curve is a step curve from 0
training steps with a marker at each iteration; route changes (replans) and
caps are marked where they happen; each subsystem keeps one colour in every
figure (`vcrl.report.colours`); legends lie outside the data.  Each
`*_figure` returns a matplotlib Figure, each `plot_*` writes it as PNG and
SVG and returns the PNG path.

Artists carry SVG ids (`gid`): `success-<name>`, `schedule-<name>-<iteration>`,
`route-<name>`, `event-<k>-<panel>`, `task-<curve>`, so a figure can be checked from its SVG.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from vcrl import yamlio
from vcrl.envs.layout import Layout, layout_from_dict
from vcrl.icrl.state import trained_in
from vcrl.report.colours import subsystem_colours
from vcrl.report.maps import cell_handles, cells, draw_cells
from vcrl.report.mpl import pyplot, save

EVENT_COLOUR = "0.35"
LEGEND = {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0), "borderaxespad": 0.0, "fontsize": 8}


def _title(text: str, status: str | None) -> str:
    return f"{text} ({status})" if status else text


def _names(history: Sequence[Mapping], names: Sequence[str] | None) -> list[str]:
    """The subsystem list colours are drawn from: as given (the layout's), else the records' order."""
    return list(names) if names is not None else list(history[-1]["subsystems"]) if history else []


def events(history: Sequence[Mapping]) -> list[dict[str, Any]]:
    """Replans and caps, in order: {"steps", "iteration", "kind", "label", "subsystem", "value"}.

    A replan happens before the training of the first iteration whose
    `planned_route` differs from the one before (at that record's
    total_steps - steps_trained); a cap after the training of the first
    iteration that records the subsystem as capped (at its total_steps).
    """
    out: list[dict[str, Any]] = []
    seen: set[str] = set()
    for k, h in enumerate(history):
        if k and h["planned_route"] != history[k - 1]["planned_route"]:
            before, after = "-".join(history[k - 1]["planned_route"]) or "none", "-".join(h["planned_route"]) or "none"
            out.append(
                {
                    "steps": h["total_steps"] - h["steps_trained"],
                    "iteration": h["iteration"],
                    "kind": "replan",
                    "label": f"replan: {before} → {after}",
                    "subsystem": None,
                    "value": None,
                }
            )
        for name, s in h["subsystems"].items():
            if s.get("capped") and name not in seen:
                seen.add(name)
                out.append(
                    {
                        "steps": h["total_steps"],
                        "iteration": h["iteration"],
                        "kind": "cap",
                        "label": f"{name} capped",
                        "subsystem": name,
                        "value": s["lower_bound"],
                    }
                )
    return sorted(out, key=lambda e: (e["steps"], e["kind"] != "cap"))


def _grouped(evs: list[dict[str, Any]]) -> list[tuple[float, str]]:
    """Events at the same number of steps as one label (a cap and the replan it causes)."""
    out: list[tuple[float, str]] = []
    for e in evs:
        if out and out[-1][0] == e["steps"]:
            out[-1] = (out[-1][0], f"{out[-1][1]}; {e['label']}")
        else:
            out.append((e["steps"], e["label"]))
    return out


def _axis_steps(ax: Any, xmax: float) -> None:
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    ax.set_xlim(0, xmax * 1.02 if xmax > 0 else 1)
    ax.xaxis.set_major_locator(MaxNLocator(nbins=6, integer=True))  # steps are whole numbers
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:,.0f}"))


def _event_strip(ax: Any, groups: list[tuple[float, str]], xmax: float) -> None:
    """Event labels in a strip above the data, one row each, beside their vertical line."""
    ax.set_ylim(0, len(groups))
    ax.axis("off")
    for k, (x, label) in enumerate(groups):
        y = len(groups) - k - 0.5
        right = x <= 0.55 * (xmax or 1)
        ax.plot([x, x], [0, y], color=EVENT_COLOUR, ls=(0, (2, 2)), lw=1, gid=f"event-{k}-strip")
        ax.text(
            x,
            y,
            f" {label}" if right else f"{label} ",
            ha="left" if right else "right",
            va="center",
            fontsize=8,
            gid=f"event-{k}-label",
        )


def success_figure(
    history: Sequence[Mapping],
    delta: float,
    *,
    names: Sequence[str] | None = None,
    status: str | None = None,
    statistical: bool | None = None,
) -> Any:
    """Figure 4 left: task success (top) and each subsystem's certified value (bottom) over training steps.

    `statistical` (rollout certificates) is inferred from the records when
    None: planned and guaranteed success differ only then.
    """
    plt = pyplot()
    colours = subsystem_colours(_names(history, names))
    if statistical is None:
        statistical = any(h["planned_success"] != h["guaranteed_success"] for h in history)
    groups = _grouped(events(history))
    strip = 0.35 + 0.24 * len(groups) if groups else 0.0
    fig = plt.figure(figsize=(9, 7.2 + strip))
    grid = fig.add_gridspec(3, 1, height_ratios=[strip or 1e-6, 3.4, 3.0], hspace=0.08)
    ax = fig.add_subplot(grid[1])
    bx = fig.add_subplot(grid[2], sharex=ax)
    top = fig.add_subplot(grid[0], sharex=ax)

    # the state before any training (0 steps) certifies nothing: every certified value is 0 there
    pre = bool(history) and history[0]["total_steps"] > 0
    xs = ([0] if pre else []) + [h["total_steps"] for h in history]
    xmax = max(xs, default=0)

    def series(values: list) -> list:
        return ([0.0] if pre else []) + values

    step = {"drawstyle": "steps-post", "ms": 4}
    ax.axhline(1 - delta, color="tab:red", ls="--", lw=1.2, label=f"required: 1 − δ = {1 - delta:.2f}", zorder=1)
    ax.lines[-1].set_gid("task-required")
    if history:
        # iterations without a composite check (exact estimator, rollout_checks: changes) carry the last one
        emp: list[dict] = []
        ex: list[int] = []
        checked: list[int] = []
        for h in history:
            e = h["empirical_success"] or (emp[-1] if emp else None)
            if e is not None:
                checked += [len(emp)] if h["empirical_success"] else []
                emp.append(e)
                ex.append(h["total_steps"])
        ax.fill_between(ex, [e["lower"] for e in emp], [e["upper"] for e in emp], step="post", color="0.6", alpha=0.25)
        ax.plot(
            ex,
            [e["mean"] for e in emp],
            color="black",
            marker="o",
            markevery=checked,
            lw=1.2,
            label="empirical: rollouts, 95% CI",
            **step,
        )
        ax.lines[-1].set_gid("task-empirical")
        if any(h.get("exact_success") is not None for h in history):
            ax.plot(
                ex,
                [h.get("exact_success") for h in history],
                color="tab:purple",
                ls="-.",
                marker="d",
                lw=1.2,
                label="exact composite success",
                **step,
            )
            ax.lines[-1].set_gid("task-exact")
        guaranteed = (
            "guaranteed: passed certification attempts"
            if statistical
            else "guaranteed = planned: best route on exact σ (Theorem 1)"
        )
        ax.plot(
            xs,
            series([h["guaranteed_success"] for h in history]),
            color="tab:green",
            lw=2.6,
            marker="o",
            label=guaranteed,
            zorder=5,
            **step,
        )
        ax.lines[-1].set_gid("task-guaranteed")
        if statistical:
            ax.plot(
                xs,
                series([h["planned_success"] for h in history]),
                color="tab:olive",
                ls="--",
                lw=1.8,
                marker="^",
                label="planned: best route on working values (not certified)",
                zorder=6,
                **step,
            )
            ax.lines[-1].set_gid("task-planned")
        ax.plot(
            xs,
            series([h["predicted_success"] for h in history]),
            color="tab:blue",
            ls=":",
            lw=1.8,
            marker="s",
            mfc="none",
            label="predicted: HLM on point estimates",
            zorder=7,
            **step,
        )
        ax.lines[-1].set_gid("task-predicted")
        # the decomposition's route (what is being trained for), on point estimates: following a fixed HLM path
        # succeeds with the product of its p_c, since every subsystem's failure ends the episode (Section 4.1)
        ax.plot(
            xs,
            series([math.prod(h["subsystems"][n]["estimate"] for n in h["planned_route"]) for h in history]),
            color="tab:orange",
            ls="--",
            lw=1.4,
            marker="v",
            mfc="none",
            label="predicted on the planned route (product of point estimates)",
            zorder=6.5,
            **step,
        )
        ax.lines[-1].set_gid("task-planned-route")
    ax.set_ylabel("task success")
    ax.set_ylim(-0.05, 1.05)  # a curve at 0 stays visible above the axis
    ax.tick_params(labelbottom=False)
    ax.legend(**LEGEND)

    capped = {e["subsystem"]: e for e in events(history) if e["kind"] == "cap"}
    for name, colour in colours.items():
        if not history or name not in history[-1]["subsystems"]:
            continue
        vals = [h["subsystems"][name]["lower_bound"] for h in history]
        if history[-1]["subsystems"][name]["steps"] == 0 and max(vals) <= 0:
            continue  # never trained: a flat 0, drawn by nobody
        trained = [k + pre for k, h in enumerate(history) if name in trained_in(h)]
        bx.plot(xs, series(vals), color=colour, marker="o", markevery=trained, lw=1.6, label=name, **step)
        bx.lines[-1].set_gid(f"success-{name}")
        if name in capped:
            e = capped[name]
            bx.plot(
                [e["steps"]], [e["value"]], ls="none", marker="X", ms=11, mec="white", mew=0.8, color=colour, zorder=8
            )
            bx.lines[-1].set_gid(f"success-{name}-capped")
    bx.set_xlabel("training steps")
    bx.set_ylabel("working value of each subsystem" if statistical else "certified subsystem success (inf σ)")
    bx.set_ylim(-0.05, 1.05)
    handles, labels = bx.get_legend_handles_labels()
    if handles:  # no curve when nothing was trained: a legend would only warn
        from matplotlib.lines import Line2D

        handles.append(Line2D([], [], ls="none", marker="o", color="0.3", ms=4))
        labels.append("trained at this iteration")
        if capped:
            handles.append(Line2D([], [], ls="none", marker="X", color="0.3", ms=9))
            labels.append("capped: not trained again")
        bx.legend(handles, labels, **LEGEND)
    for a, panel in ((ax, "task"), (bx, "subsystems")):
        a.grid(axis="y", color="0.9", lw=0.6)
        for k, (x, _) in enumerate(groups):
            a.axvline(x, color=EVENT_COLOUR, ls=(0, (2, 2)), lw=1, zorder=0.5, gid=f"event-{k}-{panel}")
    _axis_steps(bx, xmax)
    if groups:
        _event_strip(top, groups, xmax)
    else:
        top.axis("off")
    (top if groups else ax).set_title(_title("task success over training", status))
    return fig


def plot_success(
    history: Sequence[Mapping],
    delta: float,
    plots: str | Path,
    *,
    name: str = "success",
    names: Sequence[str] | None = None,
    status: str | None = None,
    statistical: bool | None = None,
) -> Path:
    """Write `success_figure` as plots/<name>.png and .svg; returns the PNG path."""
    fig = success_figure(history, delta, names=names, status=status, statistical=statistical)
    plots = Path(plots)
    return save(fig, plots / f"{name}.png", plots / f"{name}.svg")


def schedule_figure(
    history: Sequence[Mapping], *, names: Sequence[str] | None = None, status: str | None = None
) -> Any:
    """Figure 4 right: which subsystem was trained when, in its colour; × where it was capped."""
    plt = pyplot()
    from matplotlib.lines import Line2D

    names = _names(history, names)
    colours = subsystem_colours(names)
    fig, ax = plt.subplots(figsize=(9, 0.8 + 0.28 * max(len(names), 3)))
    for h in history:
        left = h["total_steps"] - h["steps_trained"]
        for name, steps in trained_in(h).items():  # a batch's trainings side by side on the step axis
            ax.barh(
                names.index(name),
                steps,
                left=left,
                height=0.7,
                color=colours[name],
                edgecolor="white",
                linewidth=0.6,
                gid=f"schedule-{name}-{h['iteration']}",
            )
            left += steps
    evs = events(history)
    handles = []
    for e in evs:
        if e["kind"] == "cap" and e["subsystem"] in names:
            ax.plot(
                [e["steps"]],
                [names.index(e["subsystem"])],
                ls="none",
                marker="X",
                ms=11,
                mec="white",
                mew=0.8,
                color=colours[e["subsystem"]],
                zorder=5,
                gid=f"schedule-{e['subsystem']}-capped",
            )
    for x, _ in _grouped([e for e in evs if e["kind"] == "replan"]):
        ax.axvline(x, color=EVENT_COLOUR, ls=(0, (2, 2)), lw=1, zorder=0.5)
    if any(e["kind"] == "cap" for e in evs):
        handles.append(Line2D([], [], ls="none", marker="X", color="0.3", ms=9, label="capped: not trained again"))
    if any(e["kind"] == "replan" for e in evs):
        handles.append(Line2D([], [], color=EVENT_COLOUR, ls=(0, (2, 2)), lw=1, label="replan (route changed)"))
    capped_names = {e["subsystem"] for e in evs if e["kind"] == "cap"}
    ax.set_yticks(range(len(names)), [f"{n} (capped)" if n in capped_names else n for n in names])
    for tick, n in zip(ax.get_yticklabels(), names):
        tick.set_color(colours[n])
    ax.set_ylim(len(names) - 0.5, -0.5)  # the first subsystem on top
    ax.set_xlabel("training steps")
    _axis_steps(ax, max((h["total_steps"] for h in history), default=0))
    ax.set_title(_title("training schedule", status))
    if handles:
        ax.legend(handles=handles, **LEGEND)
    return fig


def plot_schedule(
    history: Sequence[Mapping],
    plots: str | Path,
    *,
    name: str = "schedule",
    names: Sequence[str] | None = None,
    status: str | None = None,
) -> Path:
    """Write `schedule_figure` as plots/<name>.png and .svg; returns the PNG path."""
    plots = Path(plots)
    return save(schedule_figure(history, names=names, status=status), plots / f"{name}.png", plots / f"{name}.svg")


def config_layout(config: Mapping | Layout) -> Layout:
    """The layout of a run's config.yaml (its recorded layout text; a ball file's discrete layout), or a `Layout`
    as is."""
    if isinstance(config, Layout):
        return config
    if config["layout"].get("kind") == "ball":  # the continuous labyrinth: the layout it is built on
        from vcrl.envs.ball import ball_from_text

        return ball_from_text(config["layout"]["text"], config["layout"]["source"]).layout
    return layout_from_dict(yamlio.load(config["layout"]["text"]), source=config["layout"]["source"])


def abandoned_routes(history: Sequence[Mapping] | None, route: Sequence[str]) -> list[list[str]]:
    """The planned routes of the records that differ from `route`, each once, in order of first planning."""
    out: list[list[str]] = []
    for h in history or []:
        r = list(h["planned_route"])
        if r and r != list(route) and r not in out:
            out.append(r)
    return out


def _centre(states) -> tuple[float, float]:
    cs = list(cells(states))
    return sum(c[0] for c in cs) / len(cs), sum(c[1] for c in cs) / len(cs)


def route_figure(
    config: Mapping | Layout,
    route: Sequence[str],
    history: Sequence[Mapping] | None = None,
    *,
    status: str | None = None,
    title: str | None = None,
) -> Any:
    """The route on the map: each subsystem an arrow from its entry to its exit in its colour; abandoned
    routes (earlier plans, from `history`) dashed and faded."""
    from matplotlib.lines import Line2D

    lay = config_layout(config)
    plt = pyplot()
    colours = subsystem_colours(lay.names)
    route = [n for n in route if n in lay.names]
    old = [[n for n in r if n in lay.names] for r in abandoned_routes(history, route)]
    fig, ax = plt.subplots(figsize=(6.5, 6.5 * lay.height / lay.width))
    draw_cells(ax, lay)
    handles: list[Any] = []
    drawn: set[str] = set()

    def arrow(name: str, final: bool) -> None:
        c = lay.subsystem(name)
        (x0, y0), (x1, y1) = _centre(c.entry), _centre(c.exit)
        style = {"lw": 2.6, "alpha": 1.0} if final else {"lw": 1.8, "alpha": 0.6, "ls": (0, (4, 2))}
        a = ax.annotate(
            "",
            (x1, y1),
            (x0, y0),
            arrowprops={"arrowstyle": "-|>", "color": colours[name], "shrinkA": 2, "shrinkB": 2, **style},
        )
        a.arrow_patch.set_gid(f"route-{name}")
        ax.text(
            (x0 + x1) / 2,
            (y0 + y1) / 2,
            name,
            color=colours[name],
            fontsize=10 if final else 8,
            weight="bold" if final else "normal",
            style="normal" if final else "italic",
            bbox={"boxstyle": "round,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.8},
            gid=f"route-{name}-label",
        )
        handles.append(Line2D([], [], color=colours[name], label=name if final else f"{name} (abandoned)", **style))
        drawn.add(name)

    for r in old:
        for n in r:
            if n not in route and n not in drawn:
                arrow(n, final=False)
    for n in route:
        arrow(n, final=True)
    for r in old:
        handles.append(Line2D([], [], color="0.5", ls=(0, (4, 2)), lw=1.8, label=f"abandoned: {'-'.join(r)}"))
    handles += cell_handles(lay)
    ax.legend(handles=handles, **LEGEND)
    head = f"route: {' → '.join(route)}" if route else "no route"
    ax.set_title(title or _title(head, status), fontsize=11)
    return fig


def plot_route(
    config: Mapping | Layout,
    route: Sequence[str],
    plots: str | Path,
    history: Sequence[Mapping] | None = None,
    name: str = "route",
    *,
    status: str | None = None,
) -> Path | None:
    """Write `route_figure` as plots/<name>.png and .svg (None when the layout cannot be read)."""
    try:
        lay = config_layout(config)
    except Exception:  # a report should not fail on a layout it cannot read
        return None
    fig = route_figure(lay, route, history, status=status)
    plots = Path(plots)
    return save(fig, plots / f"{name}.png", plots / f"{name}.svg")
