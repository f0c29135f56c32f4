"""Training schedules side by side (`loop.schedule`, vcrl.icrl.schedule): steps and wall time to a guarantee.

One `vcrl run LAYOUT` process per (seed, schedule), the schedules of one seed
run one after the other, so that every schedule meets the same machine state;
the paper's loop settings otherwise (JAX PPO, N_train 50k, N_max 500k, exact
estimator), JAX's compilation cache off.  Per schedule: runs satisfied, median
and max training steps (the issue's goal on the labyrinth: median <= 400k, max
<= 600k), median estimation steps, median wall time of the whole process and
peak RSS, and the final routes.

    python benchmarks/bench_schedule.py                                   # labyrinth, seeds 0-9, every schedule
    python benchmarks/bench_schedule.py --seeds 0 1 --schedules paper adaptive
    python benchmarks/bench_schedule.py --md benchmarks/results/schedule.md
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
from vcrl.icrl.schedule import SCHEDULES


def run_one(layout: str, schedule: str, seed: int, out: Path, timeout: float | None) -> dict:
    cfg = out / f"{schedule}.yaml"
    cfg.write_text(yaml.safe_dump({"loop": {"schedule": schedule}}))
    run = out / f"{schedule}-seed{seed}"
    cmd = [sys.executable, "-m", "vcrl.cli", "run", layout, "--config", str(cfg), "--seed", str(seed)]
    cmd += ["--out", str(run), "--json", "--no-report"]
    rc, wall, rss = run_child(
        cmd, out / f"{schedule}-{seed}.json", out / f"{schedule}-{seed}.log", child_env(), timeout
    )
    row = {"schedule": schedule, "seed": seed, "exit": rc, "wall_s": wall, "peak_rss_mib": rss}
    if rc != 0:
        return row | {"status": "error", "error": (out / f"{schedule}-{seed}.log").read_text()[-300:]}
    s = json.loads((out / f"{schedule}-{seed}.json").read_text())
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
        routes = Counter(r.get("route", "error") for r in rs)
        summary.append(
            [
                sch,
                f"{len(ok)} / {len(rs)}",
                fmt(int(statistics.median(steps))) if steps else "-",
                fmt(max(steps)) if steps else "-",
                fmt(int(statistics.median(est))) if est else "-",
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
    ap.add_argument("--layout", default="labyrinth", help="layout name or file (default labyrinth)")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)), help="seeds (default 0-9)")
    ap.add_argument("--schedules", nargs="+", choices=SCHEDULES, default=list(SCHEDULES))
    ap.add_argument("--out", help="directory for the runs (default: a new temporary one, kept)")
    ap.add_argument("--timeout", type=float, help="seconds per run before it is killed (default: none)")
    ap.add_argument("--md", metavar="FILE", help="also write the markdown report to FILE")
    ap.add_argument("--json", metavar="FILE", help="write the raw rows as JSON")
    args = ap.parse_args(argv)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-schedule-"))
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in args.seeds:
        for sch in args.schedules:
            row = run_one(args.layout, sch, seed, out, args.timeout)
            rows.append(row)
            print(
                f"seed {seed} {sch}: {row['status']}, {row.get('training_steps', 0):,} steps, {row['wall_s']:.1f} s",
                flush=True,
            )
    text = (
        f"# Training schedules on {args.layout}\n\n"
        f"`python benchmarks/bench_schedule.py --layout {args.layout}` (one `vcrl run` process per seed and schedule, "
        f"seeds {', '.join(map(str, args.seeds))}; the paper's loop settings otherwise: JAX PPO, N_train 50k, N_max "
        f"500k, exact estimator; compilation cache off), {time.strftime('%Y-%m-%d')}, on {cpu_model()} "
        f"({os.cpu_count()} cores, no GPU), vcrl {git_rev()}. Training steps are PPO environment steps; estimation "
        "steps are the environment steps of rollouts (estimates and the composite checks).\n\n"
        + report(rows, args.schedules)
    )
    print(text)
    if args.md:
        Path(args.md).write_text(text)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0 if all(r["status"] != "error" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
