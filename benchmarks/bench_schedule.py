"""Training schedules side by side (`loop.schedule`, vcrl.icrl.schedule): steps and wall time to a guarantee.

One `vcrl run LAYOUT` process per (layout, seed, variant), the variants of one
seed run one after the other, so that every variant meets the same machine
state; the paper's loop settings otherwise (JAX PPO, N_train 50k, N_max 500k,
exact estimator), JAX's compilation cache off.  A variant is a schedule, or
`SCHEDULE:CHECKS` with `loop.rollout_checks` CHECKS (default: vcrl's,
`changes`).  Per layout and variant: runs satisfied, median and max training
steps (the issue's goal on the labyrinth: median <= 400k, max <= 600k),
median estimation steps and environment interactions (their sum), median wall
time of the whole process and peak RSS, and the final routes.  The suite
layouts are examples/suite/*.yaml.  `--trainer model-based` runs every variant
with vcrl's model-based trainer instead of JAX PPO.

    python benchmarks/bench_schedule.py                                   # labyrinth, seeds 0-9, every schedule
    python benchmarks/bench_schedule.py --seeds 0 1 --variants paper adaptive paper:every
    python benchmarks/bench_schedule.py --layouts examples/suite/*.yaml --variants paper adaptive optimism
    python benchmarks/bench_schedule.py --md benchmarks/results/schedule.md
    python benchmarks/bench_schedule.py --trainer model-based --layouts labyrinth examples/suite/*.yaml \
        --variants paper adaptive --md benchmarks/results/schedule-model-based.md
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import yaml
from common import child_env, cpu_model, fmt, git_rev, run_child, table

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from vcrl.icrl.config import ROLLOUT_CHECKS
from vcrl.icrl.schedule import SCHEDULES


def variant(text: str) -> str:
    """SCHEDULE or SCHEDULE:CHECKS (argparse type)."""
    schedule, _, checks = text.partition(":")
    if schedule not in SCHEDULES or (checks and checks not in ROLLOUT_CHECKS):
        raise argparse.ArgumentTypeError(
            f"{text!r}: a variant is SCHEDULE[:CHECKS], SCHEDULE one of {', '.join(SCHEDULES)}, "
            f"CHECKS one of {', '.join(ROLLOUT_CHECKS)}"
        )
    return text


def run_one(layout: str, name: str, seed: int, out: Path, timeout: float | None, trainer: str | None = None) -> dict:
    schedule, _, checks = name.partition(":")
    tag = f"{Path(layout).stem}-{name.replace(':', '-')}"
    cfg = out / f"{tag}.yaml"
    cfg.write_text(yaml.safe_dump({"loop": {"schedule": schedule} | ({"rollout_checks": checks} if checks else {})}))
    run = out / f"{tag}-seed{seed}"
    cmd = [sys.executable, "-m", "vcrl.cli", "run", layout, "--config", str(cfg), "--seed", str(seed)]
    cmd += ["--out", str(run), "--json", "--no-report"] + (["--trainer", trainer] if trainer else [])
    rc, wall, rss = run_child(cmd, out / f"{tag}-{seed}.json", out / f"{tag}-{seed}.log", child_env(), timeout)
    row = {"layout": layout, "schedule": name, "seed": seed, "exit": rc, "wall_s": wall, "peak_rss_mib": rss}
    if rc != 0:
        return row | {"status": "error", "error": (out / f"{tag}-{seed}.log").read_text()[-300:]}
    s = json.loads((out / f"{tag}-{seed}.json").read_text())
    lines = [json.loads(x) for x in (run / "iterations.jsonl").read_text().splitlines()]
    return row | {
        "status": s["status"],
        "training_steps": s["total_steps"],
        "estimation_steps": s.get("estimation_steps", 0),
        "iterations": s["iterations"],
        "route": "-".join(s["path"]),
        "guaranteed": s["guaranteed_success"],
        "soft_iterations": sum(r.get("caps") == "soft" for r in lines),
    }


def report(rows: list[dict], schedules: list[str]) -> str:
    per = [
        [
            r["seed"],
            r["schedule"],
            r["status"],
            fmt(r.get("training_steps")),
            fmt(r.get("estimation_steps")),
            r.get("iterations", "-"),
            fmt(r.get("guaranteed")),
            r.get("route", r.get("error", "")),
            f"{r['wall_s']:.1f}",
        ]
        for r in rows
    ]
    parts = [
        "### Per seed and schedule\n\n"
        + table(
            [
                "seed",
                "schedule",
                "status",
                "training steps",
                "estimation steps",
                "iterations",
                "guaranteed",
                "route",
                "wall s",
            ],
            per,
        )
    ]
    summary = []
    for sch in schedules:
        rs = [r for r in rows if r["schedule"] == sch]
        ok = [r for r in rs if r["status"] == "satisfied"]
        steps = [r["training_steps"] for r in rs if "training_steps" in r]
        est = [r["estimation_steps"] for r in rs if "estimation_steps" in r]
        both = [r["training_steps"] + r["estimation_steps"] for r in rs if "training_steps" in r]
        routes = Counter(r.get("route", "error") for r in rs)
        summary.append(
            [
                sch,
                f"{len(ok)} / {len(rs)}",
                fmt(int(statistics.median(steps))) if steps else "-",
                fmt(max(steps)) if steps else "-",
                fmt(int(statistics.median(est))) if est else "-",
                fmt(int(statistics.median(both))) if both else "-",
                f"{statistics.median(r['wall_s'] for r in rs):.1f}",
                f"{max(r['peak_rss_mib'] for r in rs):.0f}",
                "; ".join(f"{k} ×{v}" for k, v in routes.most_common()),
            ]
        )
    parts.append(
        "### Per schedule\n\n"
        + table(
            [
                "schedule",
                "satisfied",
                "training steps: median",
                "max",
                "estimation steps: median",
                "interactions (sum): median",
                "wall s: median",
                "peak RSS MiB: max",
                "final routes",
            ],
            summary,
        )
    )
    return "\n\n".join(parts) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--layouts", nargs="+", default=["labyrinth"], help="layout names or files (default labyrinth)")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)), help="seeds (default 0-9)")
    ap.add_argument("--variants", nargs="+", type=variant, default=list(SCHEDULES), help="SCHEDULE[:CHECKS] ...")
    ap.add_argument("--out", help="directory for the runs (default: a new temporary one, kept)")
    ap.add_argument("--timeout", type=float, help="seconds per run before it is killed (default: none)")
    ap.add_argument("--trainer", choices=["ppo", "model-based"], help="default: the run's default (ppo)")
    ap.add_argument("--md", metavar="FILE", help="also write the markdown report to FILE")
    ap.add_argument("--json", metavar="FILE", help="write the raw rows as JSON")
    args = ap.parse_args(argv)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-schedule-"))
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for layout in args.layouts:
        for seed in args.seeds:
            for name in args.variants:
                row = run_one(layout, name, seed, out, args.timeout, args.trainer)
                rows.append(row)
                print(
                    f"{layout} seed {seed} {name}: {row['status']}, {row.get('training_steps', 0):,} steps, "
                    f"{row['wall_s']:.1f} s",
                    flush=True,
                )
    command = "python benchmarks/bench_schedule.py" + (
        f" --layouts {' '.join(args.layouts)}" if args.layouts != ["labyrinth"] else ""
    )
    if args.variants != list(SCHEDULES):
        command += f" --variants {' '.join(args.variants)}"
    if args.trainer:
        command = command.replace("bench_schedule.py", f"bench_schedule.py --trainer {args.trainer}", 1)
    learner = "vcrl's model-based trainer" if args.trainer == "model-based" else "JAX PPO"
    text = (
        f"# Training schedules on {', '.join(Path(x).stem for x in args.layouts)}\n\n"
        f"`{command}` (one `vcrl run` process per layout, seed and variant, seeds "
        f"{', '.join(map(str, args.seeds))}; the paper's loop settings otherwise: {learner}, N_train 50k, N_max "
        f"500k, exact estimator; compilation cache off), {time.strftime('%Y-%m-%d')}, on {cpu_model()} "
        f"({os.cpu_count()} cores, no GPU), vcrl {git_rev()}. Training steps are the learner's environment steps; estimation "
        "steps are the environment steps of rollouts (estimates and the composite checks); a variant "
        "`SCHEDULE:every` draws the paper's rollouts (`loop.rollout_checks: every`), the others vcrl's default "
        "(`changes`).\n\n"
        + "\n".join(
            f"## {Path(layout).stem}\n\n" + report([r for r in rows if r["layout"] == layout], args.variants)
            for layout in args.layouts
        )
    )
    print(text)
    if args.md:
        Path(args.md).write_text(text)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0 if all(r["status"] != "error" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
