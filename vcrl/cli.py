"""The `vcrl` command line: a thin shell over the library.

Bad input exits with status 2 and one line on stderr, never a traceback.
With `--json`, stdout carries only the JSON object; everything else goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from pathlib import Path

from vcrl import __version__


class UsageError(Exception):
    """Bad input from the user: reported as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2, like every other bad input
        raise UsageError(f"{message} (see '{self.prog} --help')")


def write_atomic(path: str | Path, text: str) -> None:
    """Write to a temporary file beside `path`, then rename: a crash never leaves half a file."""
    path = Path(path)
    if not path.parent.exists():
        raise UsageError(f"cannot write {path}: directory {path.parent} does not exist")
    if path.is_dir():
        raise UsageError(f"cannot write {path}: it is a directory")
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise UsageError(f"cannot write {path}: {exc.strerror or exc}") from None
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise UsageError(f"cannot write {path}: {exc.strerror or exc}") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _json_default(x):
    if hasattr(x, "item"):
        return x.item()
    if isinstance(x, tuple | set | frozenset):
        return list(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def _clean(x):
    """Replace non-finite floats (not valid JSON) by None."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    return x


def print_json(obj) -> None:
    sys.stdout.write(json.dumps(_clean(obj), default=_json_default, indent=2) + "\n")


# ---------------------------------------------------------------- plan


def cmd_plan(args) -> int:
    from rich.console import Console
    from rich.table import Table

    from vcrl.hlm import build_hlm
    from vcrl.hlm.prism import to_prism
    from vcrl.spec import load_spec
    from vcrl.synthesis import decompose
    from vcrl.synthesis.gurobi import available as gurobi_available

    if args.prism is not None and not args.prism.strip():
        raise UsageError("--prism needs a file name")
    if args.solver == "gurobi" and not gurobi_available():
        raise UsageError("the gurobi solver needs gurobipy, which is not installed (pip install 'vcrl[gurobi]')")
    spec = load_spec(args.spec, delta=args.delta)
    hlm = build_hlm(spec)
    result = decompose(hlm, solver=args.solver)
    if args.prism:
        p = result.requirements if result.feasible else {c.name: c.estimate for c in spec.subsystems}
        write_atomic(args.prism, to_prism(hlm, p))

    out = result.to_dict()
    out["delta"] = spec.task.delta
    out["estimates"] = {c.name: c.estimate for c in spec.subsystems}
    out["converged"] = [c.name for c in spec.subsystems if c.converged]
    if args.json:
        print_json(out)
        return 0

    console = Console()
    table = Table(title=f"Subtask requirements ({result.solver} solver, delta = {spec.task.delta:g})")
    for col, just in (("subsystem", "left"), ("estimate", "right"), ("requirement", "right"), ("gap", "right"), ("", "left")):
        table.add_column(col, justify=just)
    on_path = set(result.path)
    for c in spec.subsystems:
        req = result.requirements[c.name] if result.feasible else None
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
        console.print(f"objective: {result.objective:.6f}   route success under requirements: {result.plan_success:.6f}")
    else:
        console.print(f"[bold red]infeasible[/]: {result.reason}")
    console.print(f"predicted success (estimates): {result.predicted_success:.6f}   required: {result.required_success:.6f}")
    return 0


# ---------------------------------------------------------------- entry point


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="vcrl", description="Verifiable compositional reinforcement learning.")
    parser.add_argument("--version", action="version", version=f"vcrl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    plan = sub.add_parser("plan", help="decompose a task specification into subtask requirements")
    plan.add_argument("spec", help="a YAML or JSON spec file, or a built-in name (labyrinth)")
    plan.add_argument("--delta", type=float, help="allowed failure probability (overrides the spec)")
    plan.add_argument("--solver", choices=["exact", "scip", "gurobi"], default="exact")
    plan.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    plan.add_argument("--prism", metavar="FILE", help="write the HLM as a PRISM model")
    plan.set_defaults(func=cmd_plan)
    return parser


def main(argv: list[str] | None = None) -> int:
    from vcrl.spec import SpecError

    try:
        args = build_parser().parse_args(argv)
        return args.func(args)
    except (UsageError, SpecError) as exc:
        print(f"vcrl: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vcrl: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
