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

    if args.prism is not None and not args.prism.strip():
        raise UsageError("--prism needs a file name")
    if args.solver == "gurobi" and not gurobi_available():
        raise UsageError("the gurobi solver needs gurobipy, which is not installed (pip install 'vcrl[gurobi]')")
    spec = load_spec(args.spec, delta=args.delta)
    hlm = build_hlm(spec)
    result = decompose(hlm, Reach.from_delta(spec.task.delta), solver=args.solver)
    if args.parametric and not args.prism:
        raise UsageError("--parametric needs --prism FILE")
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


def _progress_printer(console):
    """Turn loop events into one stderr line per iteration (the progress display)."""

    def on_event(ev: dict) -> None:
        if ev["event"] == "start":  # the run directory exists: from here on, progress lines
            c = ev["config"]
            console.print(
                f"vcrl run: {c['layout']['name']}, seed {c['loop']['seed']}, trainer {c['trainer']}, output {ev['out']}"
            )
        elif ev["event"] == "train":
            console.print(
                f"[dim]iteration {ev['iteration']}: training {ev['subsystem']} for {ev['steps']} steps "
                f"(requirement {ev['requirement']:.4f})[/]"
            )
        elif ev["event"] == "iteration":
            r = ev["record"]
            sps = r.get("train_steps_per_s") or 0.0
            sub = r["subsystems"][r["trained"]]
            console.print(
                f"iteration {r['iteration']:>3}  {r['trained']:<5} exact {sub['exact'] if sub['exact'] is not None else float('nan'):.4f}"
                f"  steps {r['total_steps']:>9,}  {sps:>8,.0f} steps/s"
                # a route only once it is worth something: an all-zero system has no route to speak of
                f"  route {'-'.join(r['route']) if r['planned_success'] > 0 else '-'}"
                f"  guaranteed {r['guaranteed_success']:.4f}  planned {r['planned_success']:.4f}"
                f"  predicted {r['predicted_success']:.4f}  empirical {r['empirical_success']['mean']:.3f}"
            )
        elif ev["event"] == "capped":
            console.print(
                f"capped: {ev['subsystem']} after {ev['steps']:,} steps at {ev['value']:.4f} "
                f"(requirement {ev['requirement']:.4f}); it is not trained again"
            )
        elif ev["event"] == "replan":
            console.print(f"replanned: route {'-'.join(ev['before'])} -> {'-'.join(ev['after'])}")
        elif ev["event"] == "certification":
            a = ev["attempt"]
            console.print(
                f"certification attempt {a['attempt']} on {'-'.join(a['route'])}: "
                f"{'passed' if a['passed'] else 'failed'}, certified {a['value']:.4f} from "
                f"{a['steps']:,} fresh rollout steps (alpha {a['alpha']:.3g}, {a['alpha_spent']:.3g} spent)"
            )

    return on_event


def _print_summary(console, out: dict, rundir) -> None:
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
    console.print(
        f"guaranteed success {out['guaranteed_success']:.4f}  (required {1 - out['delta']:.4f}; "
        + ("exact for the tabular model" if out["confidence"] is None else f"with confidence {out['confidence']:g}")
        + ")\n"
        f"predicted success  {out['predicted_success']:.4f}  (the paper's point estimate)\n"
        f"exact success      {fmt(out['exact_success'])}\n"
        f"empirical success  {fmt(emp.get('mean'))}  [{fmt(emp.get('lower'))}, {fmt(emp.get('upper'))}] from {emp.get('rollouts', 0)} rollouts\n"
        f"wall time {out['wall_time_s']:.1f} s"
    )
    console.print(f"artifacts: {rundir.path}/ (summary.json, iterations.jsonl, config.yaml, policies/, report.html)")


def cmd_run(args) -> int:

    from vcrl import experiment

    console = _console(stderr=True)
    if args.resume:
        if args.layout is not None:
            raise UsageError("give either a layout or --resume DIR, not both")
        fixed = [
            f"--{k.replace('_', '-')}"
            for k in ("seed", "out", "delta", "config", "trainer", "observation", "tile_size")
            if getattr(args, k) is not None
        ]
        if fixed:  # a resumed run keeps its recorded configuration, or it would not end as the original
            raise UsageError(f"--resume continues the run as recorded in its config.yaml; drop {', '.join(fixed)}")
        summary, rundir = experiment.resume(Path(args.resume), _progress_printer(console))
    else:
        if args.layout is None:
            raise UsageError("a layout is needed (e.g. 'labyrinth'), or --resume DIR")
        user = experiment.with_env(experiment.load_config(args.config), args.observation, args.tile_size)
        config = experiment.resolve(args.layout, user, args.seed, args.delta, args.trainer)
        out = Path(args.out) if args.out else experiment.default_out(config)
        from vcrl.rundir import RunDir

        RunDir.check_new(out)  # before the first progress line: bad input gets exactly one line on stderr
        summary, rundir = experiment.run(config, out, _progress_printer(console))
    if not args.no_report:
        from vcrl.report import write_report

        write_report(rundir.path)
    if args.json:
        print_json(summary)
    else:
        _print_summary(_console(), summary, rundir)
    return 0


def cmd_report(args) -> int:
    from vcrl.report import write_report
    from vcrl.rundir import RunDir

    run = RunDir.open(args.dir)
    path = write_report(run.path)
    print(path)
    return 0


def cmd_verify(args) -> int:
    from rich.table import Table

    from vcrl import experiment

    out = experiment.verify(Path(args.dir), args.rollouts, args.seed)
    if args.json:
        print_json(out)
        return 0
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
    rec = out["recorded_certificate"]
    if rec is not None:
        con.print(
            f"certificate recomputed from the recorded rollouts of attempt {rec['attempt']}: {rec['value']:.6f} "
            f"({'matches' if rec['matches'] else 'DIFFERS FROM'} the recorded {rec['recorded_value']:.6f})"
        )
    return 0


def cmd_baseline(args) -> int:

    from vcrl import experiment

    console = _console(stderr=True)

    def on_event(ev):
        console.print(f"monolithic PPO: {ev['steps']:>11,} steps, exact task success {ev['success']:.4f}")

    out = experiment.monolithic(
        args.layout, experiment.load_config(args.config), args.seed, args.max_steps, args.delta, on_event
    )
    if args.json:
        print_json(out)
    else:
        _console().print(
            f"monolithic PPO on {args.layout}: {out['status']} after {out['total_steps']:,} steps, "
            f"exact success {out['exact_success']:.4f} (required {1 - out['delta']:.4f}), {out['wall_time_s']:.1f} s"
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


# ---------------------------------------------------------------- entry point


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="vcrl", description="Verifiable compositional reinforcement learning.")
    parser.add_argument("--version", action="version", version=f"vcrl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    plan = sub.add_parser("plan", help="decompose a task specification into subtask requirements")
    plan.add_argument("spec", help="a YAML or JSON spec file, or a built-in name (labyrinth)")
    plan.add_argument("--delta", type=_probability, help="allowed failure probability (overrides the spec)")
    plan.add_argument("--solver", choices=["exact", "scip", "gurobi"], default="exact")
    plan.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    plan.add_argument("--prism", metavar="FILE", help="write the HLM as a PRISM model (p_c = the requirements)")
    plan.add_argument(
        "--parametric", action="store_true", help="with --prism: leave every p_c undefined (Storm's parametric engine)"
    )
    plan.set_defaults(func=cmd_plan)

    run = sub.add_parser("run", help="run ICRL (Algorithm 1) on a labyrinth layout")
    run.add_argument("layout", nargs="?", help="a layout file, or a built-in layout (labyrinth, labyrinth-pixels)")
    run.add_argument("--seed", type=_integer(0), help="random seed (default 0)")
    run.add_argument("--out", help="run directory (default runs/<layout>-seed<N>-<time>)")
    run.add_argument("--delta", type=_probability, help="allowed failure probability (default: the layout's)")
    run.add_argument("--config", help="YAML file with trainer, ppo and loop parameters")
    run.add_argument("--trainer", choices=["ppo", "optimal"], help="ppo (default) or the value-iteration oracle")
    run.add_argument(
        "--observation",
        choices=["index", "xyd", "pixels"],
        help="network input (pixels: egocentric images, Nature CNN)",
    )
    run.add_argument(
        "--tile-size",
        type=_integer(1),
        metavar="N",
        help="pixels per cell of the egocentric view (implies --observation pixels)",
    )
    run.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last complete iteration")
    run.add_argument("--json", action="store_true", help="print summary.json on stdout")
    run.add_argument("--no-report", action="store_true", help="do not write report.html")
    run.set_defaults(func=cmd_run)

    rep = sub.add_parser("report", help="write report.html for a run directory")
    rep.add_argument("dir")
    rep.set_defaults(func=cmd_report)

    ver = sub.add_parser("verify", help="re-check a run's saved policies without training")
    ver.add_argument("dir")
    ver.add_argument("--rollouts", type=_integer(1), help="rollouts per subsystem (default: the run's)")
    ver.add_argument("--seed", type=_integer(0), help="seed of the fresh rollouts")
    ver.add_argument("--json", action="store_true")
    ver.set_defaults(func=cmd_verify)

    base = sub.add_parser("baseline", help="baselines to compare ICRL against")
    base_sub = base.add_subparsers(dest="baseline", required=True, parser_class=_Parser)
    mono = base_sub.add_parser("monolithic", help="one PPO policy from the initial state to the target")
    mono.add_argument("layout")
    mono.add_argument("--max-steps", type=_integer(1), default=30_000_000)
    mono.add_argument("--seed", type=_integer(0), default=0)
    mono.add_argument("--delta", type=_probability)
    mono.add_argument("--config", help="YAML file with ppo and loop parameters")
    mono.add_argument("--json", action="store_true")
    mono.set_defaults(func=cmd_baseline)

    env = sub.add_parser("env", help="environment tools")
    env_sub = env.add_subparsers(dest="env_command", required=True, parser_class=_Parser)
    exp = env_sub.add_parser("export-mdp", help="the layout's tabular MDP as JSON (or PRISM)")
    exp.add_argument("layout", help="labyrinth, or a layout file")
    exp.add_argument("--json", action="store_true", help="print the JSON object on stdout")
    exp.add_argument("--prism", metavar="FILE", help="write the MDP in the PRISM language")
    exp.set_defaults(func=cmd_export_mdp)
    return parser


def _error_types() -> tuple[type[BaseException], ...]:
    """The exceptions that mean bad input (one line, exit 2), imported only once a command runs."""
    from vcrl.spec import SpecError

    errors: tuple[type[BaseException], ...] = (UsageError, SpecError)
    try:
        from vcrl.experiment import ConfigError
        from vcrl.learn.io import PolicyFileError
        from vcrl.rundir import RunDirError

        errors += (ConfigError, RunDirError, PolicyFileError)
    except ImportError:  # the learning extras are missing: plan still works
        pass
    return errors


def main(argv: list[str] | None = None) -> int:
    try:
        # parse first: --help and --version answer before any of the library is imported
        args = build_parser().parse_args(argv)
        errors = _error_types()
    except UsageError as exc:
        print(f"vcrl: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vcrl: interrupted", file=sys.stderr)
        return 130
    try:
        return args.func(args)
    except errors as exc:
        print(f"vcrl: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vcrl: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
