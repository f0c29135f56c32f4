"""Progress of `vcrl run` on stderr: a rich live display on a terminal, plain log lines elsewhere.

Both turn the loop's events (see `vcrl.icrl.ICRL`) into text; `progress(console)`
picks one.  The live display keeps the lasting events (iterations, caps,
replans, certification attempts, the end) as lines above a panel that shows
the iteration, the subsystem in training with its steps towards N_max, the
run's steps towards the budget with steps/s and ETA, and the planned route
with each subsystem's requirement and value.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

from rich.console import Console, Group
from rich.live import Live
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    SpinnerColumn,
    TaskID,
    TextColumn,
)
from rich.table import Table

OnEvent = Callable[[dict], None]


def _route(route: list[str], planned_success: float) -> str:
    # a route only once it is worth something: an all-zero system has no route to speak of
    return "-".join(route) if route and planned_success > 0 else "-"


def event_line(ev: dict) -> str | None:
    """The lasting line of an event (None for events that only update the live panel)."""
    kind = ev["event"]
    if kind == "start":  # the run directory exists: from here on, progress lines
        c = ev["config"]
        return f"vcrl run: {c['layout']['name']}, seed {c['loop']['seed']}, trainer {c['trainer']}, output {ev['out']}"
    if kind == "train":
        return (
            f"[dim]iteration {ev['iteration']}: training {ev['subsystem']} for {ev['steps']:,} steps "
            f"(requirement {ev['requirement']:.4f})[/]"
        )
    if kind == "iteration":
        r = ev["record"]
        sps = r.get("train_steps_per_s") or 0.0
        what = []
        for name in r.get("batch") or [r["trained"]]:
            sub = r["subsystems"][name]
            value = sub["exact"] if sub["exact"] is not None else sub["lower_bound"]
            what.append(f"{name:<5} {'exact' if sub['exact'] is not None else 'value'} {value:.4f}")
        return (
            f"iteration {r['iteration']:>3}  {', '.join(what)}  steps {r['total_steps']:>9,}  {sps:>8,.0f} steps/s"
            f"  route {_route(r['route'], r['planned_success'])}"
            f"  guaranteed {r['guaranteed_success']:.4f}  planned {r['planned_success']:.4f}"
            f"  predicted {r['predicted_success']:.4f}"
            + (f"  empirical {r['empirical_success']['mean']:.3f}" if r["empirical_success"] else "")
        )
    if kind == "capped":
        return (
            f"[bold yellow]capped[/]: {ev['subsystem']} after {ev['steps']:,} steps at {ev['value']:.4f} "
            f"(requirement {ev['requirement']:.4f}); it is not trained again"
        )
    if kind == "replan":
        return f"[bold cyan]replanned[/]: route {'-'.join(ev['before'])} -> {'-'.join(ev['after'])}"
    if kind == "certification":
        a = ev["attempt"]
        return (
            f"certification attempt {a['attempt']} on {'-'.join(a['route'])}: "
            f"{'passed' if a['passed'] else 'failed'}, certified {a['value']:.4f} from "
            f"{a['steps']:,} fresh rollout steps (alpha {a['alpha']:.3g}, {a['alpha_spent']:.3g} spent)"
        )
    if kind == "contradicted":
        return (
            f"[bold red]warning[/]: the empirical check contradicts the guarantee: {ev['successes']} of "
            f"{ev['rollouts']} composite rollouts succeeded, at most {ev['upper']:.4f} with confidence "
            f"{ev['confidence']:.10g}, below the guaranteed {ev['guaranteed']:.4f}"
        )
    if kind == "end":
        return f"[bold]ended {ev['status']}[/] after {ev['iteration']} iterations: {ev['reason']}"
    return None


def plain(console: Console) -> OnEvent:
    """One line per lasting event (off a terminal: logs, CI, pipes)."""

    def on_event(ev: dict) -> None:
        line = event_line(ev)
        if line is not None:
            console.print(line)

    return on_event


def _eta(what: str, steps: int, rate: float) -> str:
    """Time to train `steps` more at `rate` steps/s (training time only: estimation comes on top)."""
    if rate <= 0 or steps <= 0:
        return ""
    seconds = int(steps / rate)
    return f"{what} {seconds // 60}:{seconds % 60:02d}"


class LiveDisplay:
    """The panel under the event lines on a terminal (rich `Live`), fed by the loop's events."""

    def __init__(self, console: Console):
        self.console = console
        self.bars = Progress(
            SpinnerColumn(),
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[rate]}"),
            TextColumn("{task.fields[eta]}"),
            console=console,
        )
        self.total = self.bars.add_task("starting (building the model, compiling)", total=None, rate="", eta="")
        self.budget = 0
        self.sps = 0.0  # the last training's steps/s: the rate behind both ETAs
        self.current: TaskID | None = None
        self.training: str | None = None  # the subsystem the current bar trains
        self.n_max = 0
        self.plan: dict = {}
        self.values: dict[str, float] = {}  # each subsystem's planning value (exact, or working)
        self.steps: dict[str, int] = {}  # each subsystem's training steps so far
        self.iteration = 0
        self.live = Live(self._render(), console=console, refresh_per_second=8, transient=True)

    def _render(self) -> Group:
        parts: list = [self.bars]
        if self.plan:
            table = Table(title=f"iteration {self.iteration}: planned route", title_justify="left", box=None)
            for col in ("subsystem", "requirement", "value", "gap"):
                table.add_column(col, justify="left" if col == "subsystem" else "right")
            for name in self.plan["route"]:
                req, val = self.plan["requirements"].get(name), self.values.get(name, 0.0)
                table.add_row(
                    name,
                    "-" if req is None else f"{req:.4f}",
                    f"{val:.4f}",
                    "-" if req is None else f"{max(0.0, req - val):.4f}",
                )
            parts.append(table)
        return Group(*parts)

    def __call__(self, ev: dict) -> None:
        kind = ev["event"]
        line = event_line(ev)
        if kind == "start":
            loop = ev["config"]["loop"]
            self.n_max, self.budget = int(loop["n_max"]), int(loop["budget"])
            self.bars.update(self.total, description="steps of the budget", total=self.budget, completed=0)
        elif kind == "train":
            self.iteration = ev["iteration"]
            if self.current is not None:
                self.bars.remove_task(self.current)
            self.training = ev["subsystem"]
            self.current = self.bars.add_task(
                f"training {ev['subsystem']} (requirement {ev['requirement']:.4f})",
                total=self.n_max or None,
                completed=self.steps.get(ev["subsystem"], 0),
                rate="",
                eta=_eta("N_max in", self.n_max - self.steps.get(ev["subsystem"], 0), self.sps),
            )
            line = None  # the panel shows it; the iteration line follows
        elif kind == "iteration":
            r = ev["record"]
            name = self.training  # the subsystem of the panel's bar: the batch's last
            self.sps = r.get("train_steps_per_s") or 0.0
            self.bars.update(
                self.total,
                completed=r["total_steps"],
                rate=f"{self.sps:,.0f} steps/s",
                eta=_eta("budget spent in at most", self.budget - r["total_steps"], self.sps),
            )
            if self.current is not None and name is not None:
                self.bars.update(self.current, completed=r["subsystems"][name]["steps"])
            self.values = {n: float(s["lower_bound"]) for n, s in r["subsystems"].items()}
            self.steps = {n: int(s["steps"]) for n, s in r["subsystems"].items()}
            self.plan = {"route": r["planned_route"], "requirements": r["requirements"]}
        elif kind == "end" and self.current is not None:
            self.bars.remove_task(self.current)
            self.current = None
        if line is not None:
            self.console.print(line)
        self.live.update(self._render())


@contextmanager
def progress(console: Console) -> Iterator[OnEvent]:
    """The event handler for `vcrl run`: the live display on a terminal (stopped on exit), else plain lines."""
    if not console.is_terminal:
        yield plain(console)
        return
    display = LiveDisplay(console)
    with display.live:
        yield display
