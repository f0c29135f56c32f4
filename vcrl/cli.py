"""The `vcrl` command line: a thin shell over the library.

Bad input exits with status 2 and one line on stderr, never a traceback.
With `--json`, stdout carries only the JSON object; everything else goes to stderr.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vcrl import __version__


class UsageError(Exception):
    """Bad input from the user: reported as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2, like every other bad input
        raise UsageError(f"{message} (see '{self.prog} --help')")


def write_atomic(path: str | Path, text: str) -> None:
    """Atomic write (see vcrl.rundir.write_atomic); any failure becomes one line and exit status 2."""
    from vcrl.atomic import write_atomic as _write

    path = Path(path)
    if path.is_dir():
        raise UsageError(f"cannot write {path}: it is a directory")
    try:
        _write(path, text)
    except OSError as exc:
        raise UsageError(f"cannot write {path}: {exc.strerror or exc}") from None


def _console(stderr: bool = False):
    """A rich console; off a terminal, plain lines that never wrap (rich would wrap and truncate at 80 columns)."""
    from rich.console import Console

    stream = sys.stderr if stderr else sys.stdout
    if stream.isatty():
        return Console(stderr=stderr)
    return Console(stderr=stderr, width=240, soft_wrap=True, highlight=False)


def _integer(low: int):
    """An argparse type: an integer >= `low` (so 0 or -5 rollouts are refused, not silently replaced)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be at least {low}, got {value}")
        return value

    return parse


def _probability(text: str) -> float:
    """An argparse type: a probability in [0, 1]."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 <= value <= 1.0:  # also refuses nan
        raise argparse.ArgumentTypeError(f"must lie in [0, 1], got {text}")
    return value


def _trainer(text: str) -> str:
    """An argparse type: ppo, optimal, model-based or sb3:ALGO (the algorithm itself is checked with the configuration)."""
    from vcrl.trainer_names import BUILTIN_TRAINERS

    if text in BUILTIN_TRAINERS or (text.startswith("sb3:") and len(text) > 4):
        return text
    raise argparse.ArgumentTypeError(
        f"invalid choice: {text!r} (choose {', '.join(BUILTIN_TRAINERS)} or sb3:ALGO, e.g. sb3:PPO)"
    )


def print_json(obj, indent: int | None = 2) -> None:
    from vcrl import jsonio

    sys.stdout.write(jsonio.dumps(obj, indent=indent) + "\n")


# ---------------------------------------------------------------- plan


def cmd_plan(args) -> int:
    from rich.table import Table

    from vcrl.hlm import build_hlm
    from vcrl.hlm.prism import to_prism
    from vcrl.properties import Reach
    from vcrl.spec import load_spec
    from vcrl.synthesis import decompose
    from vcrl.synthesis.gurobi import available as gurobi_available

    _check_prism_flags(args)
    if args.solver == "gurobi" and not gurobi_available():
        raise UsageError("the gurobi solver needs gurobipy, which is not installed (pip install 'vcrl[gurobi]')")
    spec = load_spec(args.spec, delta=args.delta)
    hlm = build_hlm(spec)
    result = decompose(hlm, Reach.from_delta(spec.task.delta), solver=args.solver)
    if args.prism:
        p = result.requirements if result.feasible else {c.name: c.estimate for c in spec.subsystems}
        write_atomic(args.prism, to_prism(hlm, p, parametric=args.parametric))

    out = result.to_dict()
    out["delta"] = spec.task.delta
    out["estimates"] = {c.name: c.estimate for c in spec.subsystems}
    out["converged"] = [c.name for c in spec.subsystems if c.converged]
    if args.json:
        print_json(out)
        return 0

    console = _console()
    table = Table(title=f"Subtask requirements ({result.solver} solver, delta = {spec.task.delta:g})")
    for col in ("subsystem", "estimate", "requirement", "gap", ""):
        table.add_column(col, justify="right" if col in ("estimate", "requirement", "gap") else "left")
    on_path = set(result.path)
    for c in spec.subsystems:
        req = result.requirements[c.name] if result.requirements is not None else None
        flags = ("on route " if c.name in on_path else "") + ("converged" if c.converged else "")
        table.add_row(
            c.name,
            f"{c.estimate:.4f}",
            "-" if req is None else f"{req:.4f}",
            "-" if req is None else f"{req - c.estimate:.4f}",
            flags.strip(),
        )
    console.print(table)
    console.print(f"route: {' -> '.join(result.path) if result.path else '(none)'}")
    if result.feasible:
        console.print(
            f"objective: {result.objective:.6f}   route success under requirements: {result.plan_success:.6f}"
        )
    else:
        console.print(f"[bold red]infeasible[/]: {result.reason}")
    console.print(
        f"predicted success (estimates): {result.predicted_success:.6f}   required: {result.required_success:.6f}"
    )
    return 0


# ---------------------------------------------------------------- run


def _print_summary(console, out: dict, rundir, report: bool = True) -> None:
    from rich.table import Table

    table = Table(
        title=f"ICRL: {out['status']} after {out['iterations']} iterations, {out['total_steps']:,} training steps"
    )
    planned = "exact" if out["confidence"] is None else "working"
    for col in ("subsystem", "requirement", planned, "estimate", "optimal", "ratio", "steps", "capped"):
        table.add_column(col, justify="left" if col == "subsystem" else "right")
    route = set(out["path"])
    fmt = lambda x: "-" if x is None else f"{x:.4f}"
    for name, s in out["subsystems"].items():
        table.add_row(
            ("* " if name in route else "  ") + name,
            fmt(s["requirement"]),
            fmt(s["lower_bound"]),
            fmt(s["estimate"]),
            fmt(s["optimal"]),
            fmt(s["optimality_ratio"]),
            f"{s['steps']:,}",
            "yes" if s["capped"] else "",
        )
    console.print(table)
    emp = out["empirical_success"] or {}
    console.print(f"route: {' -> '.join(out['path']) or '(none)'}   status: {out['status']} ({out['reason']})")
    if out["status"] == "contradicted":  # loudly: the guarantee holds for a model that is not the system
        console.print("[bold red]warning[/]: the guarantee below is contradicted by the empirical check")
    console.print(
        f"guaranteed success {out['guaranteed_success']:.4f}  (required {1 - out['delta']:.4f}; "
        + ("exact for the tabular model" if out["confidence"] is None else f"with confidence {out['confidence']:g}")
        + ("; the model checked against the environment" if out.get("fidelity") else "")
        + ")\n"
        f"predicted success  {out['predicted_success']:.4f}  (the paper's point estimate)\n"
        f"exact success      {fmt(out['exact_success'])}\n"
        f"empirical success  {fmt(emp.get('mean'))}  [{fmt(emp.get('lower'))}, {fmt(emp.get('upper'))}] from {emp.get('rollouts', 0)} rollouts\n"
        f"wall time {out['wall_time_s']:.1f} s"
    )
    written = "summary.json, iterations.jsonl, config.yaml, policies/" + (", report.html" if report else "")
    console.print(f"artifacts: {rundir.path}/ ({written})")


def cmd_run(args) -> int:

    from vcrl import experiment
    from vcrl.progress import progress

    console = _console(stderr=True)
    if args.resume:
        if args.layout is not None:
            raise UsageError("give either a layout or --resume DIR, not both")
        fixed = [
            f"--{k.replace('_', '-')}"
            for k in ("seed", "out", "delta", "config", "trainer", "observation", "tile_size", "batch")
            if getattr(args, k) is not None
        ]
        if fixed:  # a resumed run keeps its recorded configuration, or it would not end as the original
            raise UsageError(f"--resume continues the run as recorded in its config.yaml; drop {', '.join(fixed)}")
        with progress(console) as on_event:
            summary, rundir = experiment.resume(Path(args.resume), on_event, **_executor_options(args))
    else:
        if args.layout is None:
            raise UsageError("a layout is needed (e.g. 'labyrinth'), or --resume DIR")
        user = experiment.with_env(experiment.load_config(args.config), args.observation, args.tile_size)
        if args.batch is not None:
            user["loop"] = dict(user.get("loop") or {}) | {"batch": args.batch}
        config = experiment.resolve(args.layout, user, args.seed, args.delta, args.trainer)
        out = Path(args.out) if args.out else experiment.default_out(config)
        from vcrl.rundir import RunDir

        RunDir.check_new(out)  # before the first progress line: bad input gets exactly one line on stderr
        with progress(console) as on_event:
            summary, rundir = experiment.run(config, out, on_event, **_executor_options(args))
    if not args.no_report:
        from vcrl.report import write_report

        with rundir.lock():  # the run has released it; a report is written by one process at a time too
            write_report(rundir.path)
    if args.json:
        print_json(summary)
    else:
        _print_summary(_console(), summary, rundir, report=not args.no_report)
    return 0


def _executor_options(args) -> dict:
    """--executor, --workers and --address, for experiment.run and resume."""
    if args.address is not None and args.executor != "ray":
        raise UsageError("--address names a Ray cluster: it needs --executor ray")
    if args.workers is not None and args.executor == "local":
        raise UsageError("--workers sizes a process pool or Ray: it needs --executor process or ray")
    return {"executor": args.executor, "workers": args.workers, "address": args.address}


def _check_prism_flags(args) -> None:
    if args.prism is not None and not args.prism.strip():
        raise UsageError("--prism needs a file name")
    if args.parametric and not args.prism:
        raise UsageError("--parametric needs --prism FILE")


def _write_certified_prism(args, hlm, values: dict, basis: str) -> None:
    """The run's certified HLM as PRISM: Storm's Pmax on it is the run's guaranteed success where entry sets are
    finite; where they are sampled, it holds for the sampled entry distributions only (`basis` says which)."""
    from vcrl.hlm.prism import to_prism

    write_atomic(args.prism, to_prism(hlm, values, parametric=args.parametric, note=f"a run's certified HLM; {basis}"))


def cmd_report(args) -> int:
    from vcrl.report import write_report
    from vcrl.rundir import RunDir

    _check_prism_flags(args)
    run = RunDir.open(args.dir)
    with run.lock():  # it writes report.html and plots/: one process at a time
        if args.prism:
            from vcrl.experiment import certified_model

            _write_certified_prism(args, *certified_model(run.path))
        path = write_report(run.path)
    print(path)
    return 0


def cmd_verify(args) -> int:
    """Exit 0 when every recorded value agrees with its recomputation (and Theorem 1 holds), 1 when one does not
    (the run does not verify: both values are printed), 2 for records that cannot be read or checked."""
    from rich.table import Table

    from vcrl import experiment

    _check_prism_flags(args)
    out = experiment.verify(Path(args.dir), args.rollouts, args.seed)
    if args.prism:  # the recorded model with the p_c that verify recomputed
        hlm, _, basis = experiment.certified_model(Path(args.dir))
        _write_certified_prism(args, hlm, out["certified_values"], basis + ", recomputed by vcrl verify")
    status = 0 if out["verified"] else 1
    if args.json:
        print_json(out)
        return status
    table = Table(title=f"verification of {args.dir}")
    for col in ("subsystem", "steps", "exact inf σ", "recorded", "rollout mean", "CP lower bound", "rollouts"):
        table.add_column(col, justify="left" if col == "subsystem" else "right")
    f = lambda x: "-" if x is None else f"{x:.4f}"
    for n, s in out["subsystems"].items():
        table.add_row(
            n,
            f"{s['steps']:,}",
            f(s["exact"]),
            f(s["recorded_exact"]),
            f(s["estimate"]),
            f(s["lower_bound"]),
            str(s["rollouts"]),
        )
    con = _console()
    con.print(table)
    con.print(
        f"route {' -> '.join(out['route']) or '-'}: guaranteed {out['guaranteed_success']:.4f} ({out['guarantee']}), "
        f"exact {f(out['exact_success'])}; Theorem 1 {'holds' if out['theorem1_holds'] else 'VIOLATED'}\n"
        f"fresh check (not part of the certificate): empirical {out['empirical_success']:.4f} "
        f"from {out['rollouts']} new rollouts"
    )
    if out["status"] == "contradicted":
        con.print(
            "the run ended contradicted: its final empirical check contradicted the guarantee, which holds for a "
            "model that does not stand for the environment (summary.json's reason)"
        )
    rec = out["recorded_certificate"]
    if rec is not None:
        con.print(
            f"certificate recomputed from the recorded rollouts of attempt {rec['attempt']}: {rec['value']:.6f} "
            f"({'matches' if rec['matches'] else 'DIFFERS FROM'} the recorded {rec['recorded_value']:.6f})"
        )
    tol = out["tolerance"]
    if out["verified"]:
        con.print(
            f"the run verifies: every recorded value agrees with its recomputation (within {tol['tables']:g} from "
            f"policy tables, {tol['counts']:g} from rollout counts)"
        )
        return 0
    con.print(f"the run does not verify: {len(out['mismatches'])} recorded values differ from their recomputation")
    for m in out["mismatches"]:
        within = "" if m["tolerance"] is None else f" (tolerance {m['tolerance']:g})"
        con.print(f"  {m['record']}: {m['field']} is {m['recorded']!r}, recomputed {m['recomputed']!r}{within}")
    if not out["theorem1_holds"]:
        con.print(f"  Theorem 1: the exact success {f(out['exact_success'])} is below the guarantee")
    return 1


def cmd_baseline(args) -> int:

    from vcrl import experiment

    console = _console(stderr=True)

    def on_event(ev):
        what = "exact task success" if ev.get("exact", True) else "task success estimate"
        console.print(f"monolithic PPO: {ev['steps']:>11,} steps, {what} {ev['success']:.4f}")

    out = experiment.monolithic(
        args.layout, experiment.load_config(args.config), args.seed, args.max_steps, args.delta, on_event
    )
    if args.json:
        print_json(out)
    else:
        success = (
            f"exact success {out['exact_success']:.4f}"
            if out["exact_success"] is not None
            else f"success >= {out['guaranteed_success']:.4f} with confidence {out['confidence']:g} "
            f"(estimate {out['estimate']:.4f} from {out['rollouts']} fresh MuJoCo rollouts)"
        )
        _console().print(
            f"monolithic PPO on {args.layout}: {out['status']} after {out['total_steps']:,} steps, "
            f"{success} (required {1 - out['delta']:.4f}), {out['wall_time_s']:.1f} s"
        )
    return 0


def cmd_export_mdp(args) -> int:
    from vcrl.envs.export import export_mdp, export_prism

    if args.prism is not None and not args.prism.strip():
        raise UsageError("--prism needs a file name")
    data = export_mdp(args.layout)
    if args.prism:
        write_atomic(args.prism, export_prism(args.layout))
    if args.json or not args.prism:
        print_json(data, indent=None)
    return 0


def cmd_env_grid(args) -> int:
    """Write an R x R grid labyrinth (vcrl.envs.grid): OUT/grid-R.yaml and its room files; prints the file."""
    from vcrl.envs.grid import room_dicts, subsystem_count, write_grid

    out = Path(args.out)
    for path in (out / f"grid-{args.size}.yaml", out / f"grid-{args.size}-rooms"):
        if path.exists():
            raise UsageError(f"{path} already exists: choose another --out (nothing was written)")
    try:
        room_dicts(args.size, args.seed, args.walls, args.lava)  # every check before anything is written
        path = write_grid(out, args.size, args.seed, args.walls, args.lava)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        raise UsageError(f"cannot write {out}: {exc.strerror or exc}") from None
    print(f"{path} ({subsystem_count(args.size):,} subsystems)")
    return 0


def cmd_env_show(args) -> int:
    """The layout's map with each subsystem's entry and exit cells, as text (and with --png as a picture)."""
    from vcrl.atomic import write_atomic as write_bytes
    from vcrl.envs.layout import load_layout
    from vcrl.report.maps import layout_png, render_layout

    if args.png is not None and not args.png.strip():
        raise UsageError("--png needs a file name")
    from vcrl.envs.system import is_system_text

    try:
        is_system = Path(args.layout).is_file() and is_system_text(Path(args.layout).read_text())
    except (OSError, UnicodeDecodeError):
        is_system = False  # load_layout reports unreadable files
    if is_system:
        raise UsageError(f"{args.layout} is a system file: env show draws labyrinth layouts (a system has no map)")
    layout = load_layout(args.layout)
    if args.png:  # written before anything is printed: a failure leaves one line on stderr and nothing else
        path = Path(args.png)
        if path.is_dir():
            raise UsageError(f"cannot write {path}: it is a directory")
        data = layout_png(layout)
        try:
            write_bytes(path, data)
        except OSError as exc:
            raise UsageError(f"cannot write {path}: {exc.strerror or exc}") from None
    sys.stdout.write(render_layout(layout))
    return 0


# ---------------------------------------------------------------- entry point


def _transfer_table(record: dict):
    from rich.table import Table

    table = Table(title=f"task transfer: {record['sequence']} (seed {record['seed']})")
    cols = ("labyrinth", "status", "trained", "reused", "training steps", "before any step", "guaranteed", "exact")
    for col in (*cols, "empirical"):
        table.add_column(col, justify="left" if col in ("labyrinth", "status") else "right")
    fmt = lambda x: "-" if x is None else f"{x:.4f}"
    for r in record["labyrinths"]:
        emp = r.get("empirical_success") or {}
        table.add_row(
            r["labyrinth"],
            r.get("status") or "running",
            str(len(r.get("trained", []))),
            str(len(r.get("reused", []))),
            f"{r.get('training_steps', 0):,}",
            fmt(r["planned_before_steps"]["value"]),
            fmt(r.get("guaranteed_success")),
            fmt(r.get("exact_success")),
            fmt(emp.get("mean")),
        )
    return table


def cmd_transfer(args) -> int:
    from vcrl.progress import progress
    from vcrl.transfer import load_sequence, run_transfer

    sequence = load_sequence(args.sequence)
    out = Path(args.out) if args.out else Path("runs") / f"transfer-{sequence.name}-seed{args.seed}"
    console = _console(stderr=True)

    def note(event: dict) -> None:
        kind = event["event"]
        if kind == "transfer_refused":
            console.print(f"{event['labyrinth']}: not reused: {event['reason']}")
        elif kind == "transfer_start":
            row = event["row"]
            reused = ", ".join(row["reused_available"]) or "none"
            before = row["planned_before_steps"]
            sampled = before.get("holds_for", "every entry state") != "every entry state"
            what = "the HLM bound for the sampled entry distributions is" if sampled else "the HLM guarantees"
            console.print(
                f"{event['labyrinth']}: reused from the library: {reused}; before any step {what} "
                f"{before['value']:.4f} on {' -> '.join(before['route']) or '(no route)'}"
            )
        elif kind == "transfer_skip":
            console.print(f"{event['labyrinth']}: done already ({event['row']['status']})")

    with progress(console) as on_event:

        def both(event: dict) -> None:
            note(event)
            if not event["event"].startswith("transfer"):
                on_event(event)

        record = run_transfer(sequence, out, args.seed, both)
    if not args.no_report:
        from vcrl.report.transfer import plot_transfer

        plot_transfer(out)
    if args.json:
        print_json(record)
    else:
        c = _console()
        c.print(_transfer_table(record))
        c.print(f"artifacts: {out}/ (transfer.json, library/, one run directory per labyrinth, transfer.png)")
    return 0


def cmd_library(args) -> int:
    from rich.table import Table

    from vcrl.transfer import Library

    library = Library.open(args.dir)
    if args.library_command == "list":
        if args.json:
            print_json(
                {k: {f: v for f, v in e.to_dict().items() if f != "local_model"} for k, e in library.entries.items()}
            )
            return 0
        table = Table(title=f"subsystem library {library.path} ({len(library.entries)} entries)")
        for col in ("subsystem", "bound", "capability", "estimate", "steps", "trained in", "fingerprint"):
            table.add_column(col, justify="left" if col in ("subsystem", "trained in", "fingerprint") else "right")
        for k, e in sorted(library.entries.items()):
            table.add_row(
                k,
                f"{e.bound:.4f}",
                "-" if e.capability is None else f"{e.capability:.4f}",
                f"{e.estimate:.4f}",
                f"{e.steps:,}",
                e.trained_in,
                e.fingerprint[:12],
            )
        _console().print(table)
        return 0
    from vcrl.envs.ball import is_ball_text, load_ball
    from vcrl.envs.layout import load_layout, resolve_layout_path
    from vcrl.transfer.sequence import reusable

    path = resolve_layout_path(args.layout)
    try:
        ball = path.is_file() and is_ball_text(path.read_text())
    except (OSError, UnicodeDecodeError):  # load_layout reports an unreadable file
        ball = False
    rows = reusable(library, load_ball(args.layout) if ball else load_layout(args.layout))
    if args.json:
        print_json(rows)
        return 0
    c = _console()
    for name, r in rows.items():
        c.print(
            f"{name}: reusable, local bound {r['bound']:.4f} ({r['basis']}, trained in {r['trained_in']}; "
            "vcrl transfer also requires the same trainer settings)"
            if r["reusable"]
            else f"{name}: not reusable: {r['reason']}"
        )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="vcrl", description="Verifiable compositional reinforcement learning.")
    parser.add_argument("--version", action="version", version=f"vcrl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    plan = sub.add_parser("plan", help="decompose a task specification into subtask requirements")
    plan.add_argument("spec", help="a YAML or JSON spec file, or a built-in name (labyrinth)")
    plan.add_argument(
        "--delta", type=_probability, metavar="D", help="allowed failure probability (overrides the spec)"
    )
    plan.add_argument(
        "--solver",
        choices=["exact", "scip", "gurobi"],
        default="exact",
        help="exact: vcrl's proven branch and bound (default); scip or gurobi: the bilinear program as written",
    )
    plan.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    plan.add_argument("--prism", metavar="FILE", help="write the HLM as a PRISM model (p_c = the requirements)")
    plan.add_argument(
        "--parametric", action="store_true", help="with --prism: leave every p_c undefined (Storm's parametric engine)"
    )
    plan.set_defaults(func=cmd_plan)

    run = sub.add_parser("run", help="run ICRL (Algorithm 1) on a labyrinth layout, a system file or a ball file")
    run.add_argument(
        "layout",
        nargs="?",
        help="a layout, system or ball file, or a built-in (labyrinth, labyrinth-pixels, labyrinth-continuous)",
    )
    run.add_argument("--seed", type=_integer(0), help="random seed (default 0)")
    run.add_argument("--out", metavar="DIR", help="run directory (default runs/<layout>-seed<N>-<time>)")
    run.add_argument(
        "--delta", type=_probability, metavar="D", help="allowed failure probability (default: the layout's)"
    )
    run.add_argument(
        "--config", metavar="FILE", help="YAML file with trainer, env, ppo, sb3, model_based and loop parameters"
    )
    run.add_argument(
        "--trainer",
        type=_trainer,
        metavar="TRAINER",
        help="ppo (default), optimal (the value-iteration oracle), model-based (learns a layout's or model's "
        "dynamics from episodes and plans on them; settings in the config's model_based section) or sb3:ALGO, a "
        "Stable-Baselines3 algorithm (sb3:PPO, sb3:A2C, sb3:DQN; discrete actions on layouts, any SB3 action "
        "space on a system without a model, whose default is sb3:PPO; settings in the config's sb3 section; "
        "extra vcrl[sb3])",
    )
    run.add_argument(
        "--observation",
        choices=["index", "xyd", "pixels", "local"],
        help="network input (pixels: egocentric images, Nature CNN; local: a rooms labyrinth's room-local state, "
        "each subsystem trained in its room alone, as task transfer needs; for a ball file built on a rooms "
        "labyrinth, the ball relative to its room, trained in the room's local model)",
    )
    run.add_argument(
        "--tile-size",
        type=_integer(1),
        metavar="N",
        help="pixels per cell of the egocentric view (implies --observation pixels)",
    )
    run.add_argument(
        "--batch",
        type=_integer(1),
        metavar="K",
        help="train the K subsystems with the largest gaps together in each iteration (loop.batch; default 1, "
        "Algorithm 1's one per iteration); an executor runs them in parallel",
    )
    run.add_argument(
        "--executor",
        choices=["local", "process", "ray"],
        default="local",
        help="where trainings and estimates run: local (default, in this process), process (a spawned process "
        "pool on this machine) or ray (Ray tasks; extra vcrl[ray]); the same seed gives the same run on each",
    )
    run.add_argument(
        "--workers",
        type=_integer(1),
        metavar="N",
        help="process and ray: tasks run at once (default: this machine's cores, or the Ray cluster's CPUs)",
    )
    run.add_argument(
        "--address",
        metavar="ADDR",
        help="ray: the cluster to run on, HOST:PORT, ray://HOST:PORT or auto (default: start Ray on this machine)",
    )
    run.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last complete iteration")
    run.add_argument("--json", action="store_true", help="print summary.json on stdout")
    run.add_argument("--no-report", action="store_true", help="do not write report.html")
    run.set_defaults(func=cmd_run)

    rep = sub.add_parser("report", help="write report.html for a run directory")
    rep.add_argument("dir", help="a run directory")
    rep.add_argument("--prism", metavar="FILE", help="also write the run's certified HLM as a PRISM model")
    rep.add_argument("--parametric", action="store_true", help="with --prism: leave every p_c undefined")
    rep.set_defaults(func=cmd_report)

    ver = sub.add_parser(
        "verify",
        help="check a run's records without training: recompute every recorded value and compare (exit 1 if one "
        "differs)",
    )
    ver.add_argument("dir", help="a run directory")
    ver.add_argument(
        "--rollouts", type=_integer(1), metavar="N", help="fresh rollouts per subsystem (default: the run's)"
    )
    ver.add_argument("--seed", type=_integer(0), metavar="N", help="seed of the fresh rollouts (default: the run's)")
    ver.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    ver.add_argument("--prism", metavar="FILE", help="write the certified HLM (recomputed p_c) as a PRISM model")
    ver.add_argument("--parametric", action="store_true", help="with --prism: leave every p_c undefined")
    ver.set_defaults(func=cmd_verify)

    base = sub.add_parser("baseline", help="baselines to compare ICRL against")
    base_sub = base.add_subparsers(dest="baseline", required=True, parser_class=_Parser)
    mono = base_sub.add_parser("monolithic", help="one PPO policy from the initial state to the target")
    mono.add_argument("layout", help="labyrinth, labyrinth-continuous, or a layout or ball file")
    mono.add_argument(
        "--max-steps", type=_integer(1), default=30_000_000, metavar="N", help="step bound (default 30,000,000)"
    )
    mono.add_argument("--seed", type=_integer(0), default=0, metavar="N", help="random seed (default 0)")
    mono.add_argument("--delta", type=_probability, metavar="D", help="allowed failure probability")
    mono.add_argument("--config", metavar="FILE", help="YAML file with ppo and loop parameters")
    mono.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    mono.set_defaults(func=cmd_baseline)

    env = sub.add_parser("env", help="environment tools")
    env_sub = env.add_subparsers(dest="env_command", required=True, parser_class=_Parser)
    exp = env_sub.add_parser("export-mdp", help="the layout's tabular MDP as JSON (or PRISM)")
    exp.add_argument("layout", help="labyrinth, or a layout file")
    exp.add_argument("--json", action="store_true", help="print the JSON object on stdout")
    exp.add_argument("--prism", metavar="FILE", help="write the MDP in the PRISM language")
    exp.set_defaults(func=cmd_export_mdp)
    show = env_sub.add_parser("show", help="the layout's map with each subsystem's entry and exit cells")
    show.add_argument("layout", help="labyrinth, or a layout file")
    show.add_argument("--png", metavar="FILE", help="also write the map as a PNG picture")
    show.set_defaults(func=cmd_env_show)
    grid = env_sub.add_parser(
        "grid", help="generate an R x R grid labyrinth of rooms with doors, walls and lava (about 12 R^2 subsystems)"
    )
    grid.add_argument("size", type=_integer(2), help="R, the rooms per side")
    grid.add_argument("--seed", type=_integer(0), default=0, metavar="N", help="seed of the rooms' walls and lava")
    grid.add_argument("--walls", type=_probability, default=0.15, metavar="P", help="wall per inner cell (0.15)")
    grid.add_argument("--lava", type=_probability, default=0.1, metavar="P", help="lava per inner cell (0.1)")
    grid.add_argument("--out", metavar="DIR", default=".", help="where grid-R.yaml and grid-R-rooms/ go (default .)")
    grid.set_defaults(func=cmd_env_grid)

    tr = sub.add_parser(
        "transfer", help="solve rooms labyrinths in order, reusing trained subsystems where their rooms' dynamics agree"
    )
    tr.add_argument("sequence", help="a sequence file (e.g. examples/transfer/sequence.yaml)")
    tr.add_argument(
        "--out", metavar="DIR", help="transfer directory (default runs/transfer-<name>-seed<N>); resumed if it exists"
    )
    tr.add_argument(
        "--seed", type=_integer(0), default=0, metavar="N", help="random seed of every labyrinth's run (default 0)"
    )
    tr.add_argument("--json", action="store_true", help="print transfer.json on stdout")
    tr.add_argument("--no-report", action="store_true", help="do not write transfer.png")
    tr.set_defaults(func=cmd_transfer)

    lib = sub.add_parser("library", help="a subsystem library (the library/ of a transfer directory)")
    lib_sub = lib.add_subparsers(dest="library_command", required=True, parser_class=_Parser)
    ls = lib_sub.add_parser("list", help="every entry: bound, capability, estimate, steps, where it was trained")
    ls.add_argument("dir", help="a library directory")
    ls.add_argument("--json", action="store_true", help="print the entries as JSON on stdout")
    ls.set_defaults(func=cmd_library)
    chk = lib_sub.add_parser(
        "check", help="which subsystems of a labyrinth the library can supply by their rooms' fingerprints, and why not"
    )
    chk.add_argument("dir", help="a library directory")
    chk.add_argument(
        "layout",
        help="a rooms labyrinth file (or a layout file whose subsystems name rooms), or a ball file built on one",
    )
    chk.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    chk.set_defaults(func=cmd_library)
    return parser


def _error_types() -> tuple[type[BaseException], ...]:
    """The exceptions that mean bad input (one line, exit 2), imported only once a command runs."""
    from vcrl.spec import SpecError

    errors: tuple[type[BaseException], ...] = (UsageError, SpecError)
    try:
        from vcrl.executors import ExecutorError
        from vcrl.experiment import ConfigError
        from vcrl.learn.io import PolicyFileError
        from vcrl.rundir import RunDirError
        from vcrl.transfer import LibraryError, TransferError

        errors += (ConfigError, RunDirError, PolicyFileError, LibraryError, TransferError, ExecutorError)
    except ImportError:  # the learning extras are missing: plan still works
        pass
    return errors


def main(argv: list[str] | None = None) -> int:
    """Run one command: exit status 0, 2 for bad input (one line on stderr), 130 for Ctrl-C.

    With `argv` None, in the main thread, main runs as the process itself (the `vcrl` script, `python -m
    vcrl`) and ends it with os._exit (below); with a list of arguments it returns the status (in-process use).
    """
    import threading

    def command() -> int:
        try:
            # parse first: --help and --version answer before any of the library is imported
            args = build_parser().parse_args(argv)
            errors = _error_types()
        except UsageError as exc:
            print(f"vcrl: error: {exc}", file=sys.stderr)
            return 2
        try:
            return args.func(args)
        except errors as exc:
            print(f"vcrl: error: {exc}", file=sys.stderr)
            return 2

    if argv is not None or threading.current_thread() is not threading.main_thread():
        try:
            return command()
        except KeyboardInterrupt:
            print("vcrl: interrupted", file=sys.stderr)
            return 130

    # Ctrl-C as a process (issue 13).  Python's own SIGINT handling failed in four ways: (1) `vcrl verify` of a
    # PPO run ended in a segmentation fault (exit 139) when the Ctrl-C came while XLA compiled a policy network:
    # backend.compile_and_load returns early on a pending signal while XLA's compile threads go on, the
    # KeyboardInterrupt unwound cleanly to "vcrl: interrupted", and the interpreter's teardown then destroyed the
    # XLA client under those threads (faulthandler: a crash in C++ with "<no Python frame>" left); (2) the
    # KeyboardInterrupt is raised at whatever bytecode runs, also in JAX's gc callback (_xla_gc_callback) or a
    # __del__, where Python prints "Exception ignored ... Traceback" and drops it: the command went on and exited
    # 0; (3) raised in __set_name__ while a class is made (an import of scipy), it became a RuntimeError and a
    # traceback, and while numpy is imported an ImportError; (4) raised while jaxlib's C++ extension initialises
    # (its module code imports Python modules), nanobind turns it into a C++ exception where none may pass:
    # std::terminate, an abort (exit 134), and once a segmentation fault.  So: SIGINT raises KeyboardInterrupt in
    # the main thread while the command runs (the atomic writes' cleanup runs as it unwinds: nothing is
    # half-written), except inside an import, where it waits until the import is done; one that Python drops is
    # delivered again; whatever escapes after a Ctrl-C counts as the interruption; and the process always ends
    # with os._exit after flushing stdout and stderr (the libraries' atexit handlers run first unless
    # interrupted), never through the interpreter's teardown, where SIGINT would kill it or be lost.  A Ctrl-C
    # after the command's work is only noted: the status is 130 all the same.
    import _thread
    import atexit
    import os
    import signal

    interrupted = finished = False
    main_thread = threading.main_thread().ident
    later: list[threading.Timer] = []

    def deliver_again() -> None:  # a real signal to the main thread, which also ends a wait it is in (EINTR)
        later.clear()
        if hasattr(signal, "pthread_kill") and main_thread is not None:
            signal.pthread_kill(main_thread, signal.SIGINT)
        else:
            _thread.interrupt_main()

    def deliver_later() -> None:  # in 20 ms, from another thread: by then Python is out of where it was
        if not finished and not later:
            later.append(threading.Timer(0.02, deliver_again))
            later[0].daemon = True
            later[0].start()

    def importing(frame) -> bool:
        while frame is not None:
            if frame.f_code.co_filename.startswith("<frozen importlib"):
                return True
            frame = frame.f_back
        return False

    def on_sigint(signum, frame) -> None:
        nonlocal interrupted
        interrupted = True
        if finished:
            return
        if importing(frame):  # raised in a module's code, it would abort jaxlib or become an ImportError: wait
            deliver_later()
            return
        raise KeyboardInterrupt

    python_hook = sys.unraisablehook

    def unraisable(info) -> None:
        if info.exc_type is not None and issubclass(info.exc_type, KeyboardInterrupt):  # discarded: deliver again
            deliver_later()
            return
        python_hook(info)

    signal.signal(signal.SIGINT, on_sigint)
    sys.unraisablehook = unraisable
    status = 130
    try:
        try:
            status = command()
        finally:
            finished = True
    except KeyboardInterrupt:
        pass
    except BaseException:
        # Python turns a KeyboardInterrupt into another exception in places, e.g. RuntimeError("Error calling
        # __set_name__ ...") when it comes while a class is made during an import (seen in scipy, under `plan`):
        # after a Ctrl-C, whatever escapes is the interruption's doing
        if not interrupted:
            raise
    if not interrupted:
        atexit._run_exitfuncs()  # the libraries' exit handlers (logging, JAX), as a normal exit would run them
    if hasattr(signal, "pthread_sigmask"):  # from here a Ctrl-C stays pending, and is seen in time
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        interrupted = signal.SIGINT in signal.sigpending() or interrupted
    if interrupted:
        status = 130
        print("vcrl: interrupted", file=sys.stderr)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more can be said
            pass
    os._exit(status)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
