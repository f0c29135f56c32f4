"""ICRL end to end on the discrete labyrinth over several seeds: `vcrl run labyrinth`, one process per seed.

Each seed runs as its own process, exactly as a user runs it (PPO compiles in
every process; no JAX compilation cache unless --jax-cache), one after the
other.  For each seed it measures the wall time of the whole process and its
peak RSS (os.wait4 of that child), and reads the run directory: status and
reason, iterations, training and estimation steps, the route, whether
exact >= guaranteed held on every iteration (Theorem 1), the gap between the
predicted and the empirical success, and the behaviour to compare with the
paper (first plan, c4's cap, refinement, final route).  With --monolithic it
also runs the monolithic PPO baseline (`vcrl baseline monolithic`, 30M steps by
default) on each of --mono-seeds, and compares medians on those seeds with
failures counted at the bound.  With --warm every seed also runs with a warm
JAX compilation cache, right after its cold run.  Prints markdown tables; --json FILE keeps the raw rows.

    python benchmarks/bench_icrl.py                      # 10 seeds, vcrl's defaults (~4 min here)
    python benchmarks/bench_icrl.py --seeds 0 1          # two seeds
    python benchmarks/bench_icrl.py --quick              # smoke test: 2 seeds, small N_train / N_max
    python benchmarks/bench_icrl.py --trainer model-based > benchmarks/results/icrl-model-based.md   # 10 seeds
    python benchmarks/bench_icrl.py --monolithic         # plus one monolithic baseline run (seconds to ~15 min)
    python benchmarks/bench_icrl.py --seeds 0 --keep benchmarks/results/labyrinth-seed0   # the README figure's records
    python benchmarks/bench_icrl.py --warm --monolithic --mono-seeds 0 1 2 3 4 --mono-max-steps 3000000 \
        --keep benchmarks/results/labyrinth-seed0          # benchmarks/results/icrl-10-seeds.md (issue 14)
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

import yaml
from common import child_env, fmt, run_child, table

QUICK_LOOP = {"n_train": 10_000, "n_max": 100_000, "rollouts": 100, "estimate_rollouts": 100}
PAPER_MONOLITHIC_STEPS = 30_000_000
# The goals for the labyrinth with the paper's settings.
GOAL_MEDIAN_WALL_S = 90.0
GOAL_PEAK_RSS_MIB = 2048.0
GOAL_MEDIAN_STEPS = 1_500_000
GOAL_MAX_STEPS = 3_000_000
LEFT = ["c0", "c4", "c5", "c9"]
RIGHT = ["c1", "c3", "c8", "c10", "c11"]


def read_lines(run: Path) -> list[dict]:
    p = run / "iterations.jsonl"
    return [json.loads(x) for x in p.read_text().splitlines()] if p.exists() else []


def analyse(run: Path, summary: dict) -> dict:
    """Behaviour and checks from the run directory."""
    lines = read_lines(run)
    trained = [r for r in lines if r.get("trained") is not None]
    theorem1 = all(r["exact_success"] is None or r["exact_success"] >= r["guaranteed_success"] - 1e-9 for r in lines)
    gaps = [r["predicted_success"] - r["empirical_success"]["mean"] for r in trained if r["empirical_success"]]
    planned = [r["planned_route"] for r in lines]
    refinements = [r["iteration"] for prev, r in zip(lines, lines[1:]) if r["planned_route"] != prev["planned_route"]]
    c4 = summary["subsystems"].get("c4", {})
    c4_cap_line = next((r for r in lines if r["subsystems"].get("c4", {}).get("capped")), None)
    return {
        "theorem1_all_iterations": theorem1,
        "iterations_checked": len(lines),
        "mean_gap_predicted_minus_empirical": statistics.fmean(gaps) if gaps else None,
        "mean_abs_gap": statistics.fmean(abs(g) for g in gaps) if gaps else None,
        "final_gap": (summary["predicted_success"] - summary["empirical_success"]["mean"])
        if summary.get("empirical_success")
        else None,
        "first_plan": planned[0] if planned else [],
        "refinement_iterations": refinements,
        "c4_steps": c4.get("steps"),
        "c4_exact": c4.get("exact"),
        "c4_optimal": c4.get("optimal"),
        "c4_capped": c4.get("capped"),
        "c4_capped_below_requirement": (
            c4_cap_line is not None
            and c4_cap_line["subsystems"]["c4"]["lower_bound"] < c4_cap_line["requirements"]["c4"] - 1e-12
        ),
        "schedule": [r["trained"] for r in trained],
    }


def run_seed(seed: int, out: Path, args, config: Path | None, jax_cache: str | None = None, tag: str = "") -> dict:
    run = out / f"seed{seed}{tag}"
    cmd = [sys.executable, "-m", "vcrl.cli", "run", args.layout, "--seed", str(seed), "--out", str(run), "--json"]
    if args.trainer:
        cmd += ["--trainer", args.trainer]
    if config is not None:
        cmd += ["--config", str(config)]
    if args.no_report:
        cmd.append("--no-report")
    log, js = out / f"seed{seed}{tag}.log", out / f"seed{seed}{tag}.json"
    rc, wall, rss = run_child(cmd, js, log, child_env(jax_cache or args.jax_cache), args.timeout)
    row = {"seed": seed, "exit": rc, "process_wall_s": wall, "peak_rss_mib": rss, "run": str(run)}
    if rc != 0:
        tail = log.read_text().strip().splitlines()[-3:]
        row |= {"status": "error", "reason": " | ".join(tail)}
        return row
    s = json.loads(js.read_text())
    row |= {
        "status": s["status"],
        "reason": s["reason"],
        "iterations": s["iterations"],
        "total_steps": s["total_steps"],
        "estimation_steps": s["estimation_steps"],
        "loop_wall_s": s["wall_time_s"],
        "path": s["path"],
        "predicted": s["predicted_success"],
        "guaranteed": s["guaranteed_success"],
        "exact": s["exact_success"],
        "empirical": s["empirical_success"]["mean"] if s["empirical_success"] else None,
    }
    row |= analyse(run, s)
    return row


def run_monolithic(out: Path, args, config: Path | None, seed: int) -> dict:
    cmd = [
        sys.executable,
        "-m",
        "vcrl.cli",
        "baseline",
        "monolithic",
        args.layout,
        "--max-steps",
        str(args.mono_max_steps),
        "--seed",
        str(seed),
        "--json",
    ]
    if config is not None:
        cmd += ["--config", str(config)]
    js, log = out / f"monolithic{seed}.json", out / f"monolithic{seed}.log"
    rc, wall, rss = run_child(cmd, js, log, child_env(args.jax_cache), None)
    row = {"seed": seed, "exit": rc, "process_wall_s": wall, "peak_rss_mib": rss, "max_steps": args.mono_max_steps}
    if rc == 0:
        m = json.loads(js.read_text())
        row |= {k: m.get(k) for k in ("status", "total_steps", "exact_success", "wall_time_s", "delta")}
    else:
        row["status"] = "error"
    return row


# ---------------------------------------------------------------- output


def route_name(path: list[str]) -> str:
    if path == LEFT:
        return "left"
    if path == RIGHT:
        return "right"
    return "-".join(path) or "(none)"


def same_result(a: dict, b: dict) -> bool:
    """Whether two runs of one seed agree: status, iterations, steps, route and guaranteed success (1e-9)."""
    keys = ("status", "iterations", "total_steps", "path")
    return all(a.get(k) == b.get(k) for k in keys) and abs(a.get("guaranteed", 0) - b.get("guaranteed", 0)) <= 1e-9


def median_at_bound(rows: list[dict], bound: int) -> float:
    """Median training steps with every run not satisfied counted at `bound`."""
    return statistics.median(r["total_steps"] if r.get("status") == "satisfied" else bound for r in rows)


def report(rows: list[dict], mono: list[dict], args, quick: bool) -> str:
    parts = []
    per_seed = []
    for r in rows:
        if r["status"] == "error":
            per_seed.append(
                [
                    r["seed"],
                    "error",
                    "-",
                    "-",
                    "-",
                    fmt(r["process_wall_s"], 1),
                    fmt(r["peak_rss_mib"], 0),
                    "-",
                    "-",
                    "-",
                    "-",
                    "-",
                    "-",
                    "-",
                ]
            )
            continue
        per_seed.append(
            [
                r["seed"],
                r["status"],
                fmt(r["iterations"]),
                fmt(r["total_steps"]),
                fmt(r["estimation_steps"]),
                fmt(r["process_wall_s"], 1) + (f" / {r['warm_wall_s']:.1f}" if "warm_wall_s" in r else ""),
                fmt(r["peak_rss_mib"], 0),
                route_name(r["first_plan"]),
                ",".join(map(str, r["refinement_iterations"])) or "none",
                f"{fmt(r['c4_exact'])} / {fmt(r['c4_optimal'])}" + (" capped" if r["c4_capped"] else ""),
                route_name(r["path"]),
                f"{fmt(r['guaranteed'])} / {fmt(r['exact'])}",
                fmt(r["final_gap"]),
                fmt(r["theorem1_all_iterations"]),
            ]
        )
    parts.append(
        "### Per seed\n\n"
        + table(
            [
                "seed",
                "status",
                "iterations",
                "training steps",
                "estimation steps",
                "wall s" + (" (cold / warm cache)" if any("warm_wall_s" in r for r in rows) else ""),
                "peak RSS MiB",
                "first plan",
                "refined at",
                "c4 exact / σ*",
                "final route",
                "guaranteed / exact",
                "predicted − empirical",
                "Theorem 1 every iteration",
            ],
            per_seed,
        )
    )

    ok = [r for r in rows if r["status"] != "error"]
    statuses = {}
    for r in rows:
        statuses.setdefault(r["status"], []).append(r)
    steps = [r["total_steps"] for r in ok]
    walls = [r["process_wall_s"] for r in rows]
    gaps = [r["mean_gap_predicted_minus_empirical"] for r in ok if r["mean_gap_predicted_minus_empirical"] is not None]
    abs_gaps = [r["mean_abs_gap"] for r in ok if r["mean_abs_gap"] is not None]
    final_gaps = [r["final_gap"] for r in ok if r["final_gap"] is not None]
    routes = {}
    for r in ok:
        routes[route_name(r["path"])] = routes.get(route_name(r["path"]), 0) + 1
    theorem1 = all(r["theorem1_all_iterations"] for r in ok) if ok else None
    rss = max((r["peak_rss_mib"] for r in rows), default=None)
    summary_rows = [
        ["seeds", f"{len(rows)} ({', '.join(str(r['seed']) for r in rows)})"],
        *[[f"{k}", f"{len(v)}"] for k, v in sorted(statuses.items())],
        ["training steps: median / max", f"{fmt(int(statistics.median(steps)))} / {fmt(max(steps))}" if steps else "-"],
        [
            "estimation steps: median",
            fmt(int(statistics.median(r["estimation_steps"] for r in ok))) if ok else "-",
        ],
        [
            "environment interactions (training + estimation): median",
            fmt(int(statistics.median(r["total_steps"] + r["estimation_steps"] for r in ok))) if ok else "-",
        ],
        [
            "wall time s (whole process): median / max",
            f"{statistics.median(walls):.1f} / {max(walls):.1f}" if walls else "-",
        ],
        *(
            [
                [
                    "wall time s, warm compilation cache (whole process): median / max",
                    f"{statistics.median(warm):.1f} / {max(warm):.1f}",
                ],
                [
                    "warm run's result identical to the cold run's (status, iterations, steps, route, guarantee)",
                    f"{sum(r['warm_identical'] for r in rows if 'warm_identical' in r)} of {len(warm)}",
                ],
            ]
            if (warm := [r["warm_wall_s"] for r in rows if "warm_wall_s" in r])
            else []
        ),
        ["loop wall time s: median", f"{statistics.median([r['loop_wall_s'] for r in ok]):.1f}" if ok else "-"],
        [
            "iterations: median / max",
            f"{statistics.median([r['iterations'] for r in ok]):g} / {max(r['iterations'] for r in ok)}" if ok else "-",
        ],
        ["routes chosen", ", ".join(f"{k}: {v}" for k, v in sorted(routes.items())) or "-"],
        ["exact ≥ guaranteed on every iteration of every seed (Theorem 1)", fmt(theorem1)],
        ["mean gap predicted − empirical (over iterations, then seeds)", fmt(statistics.fmean(gaps)) if gaps else "-"],
        [
            "mean abs(predicted − empirical) (over iterations, then seeds)",
            fmt(statistics.fmean(abs_gaps)) if abs_gaps else "-",
        ],
        ["mean gap predicted − empirical at the end", fmt(statistics.fmean(final_gaps)) if final_gaps else "-"],
        ["peak RSS MiB (max over seeds)", fmt(rss, 0) if rss is not None else "-"],
    ]
    parts.append("### Summary\n\n" + table(["quantity", "value"], summary_rows))

    reasons = [[r["seed"], r["status"], r["reason"]] for r in rows if r["status"] != "satisfied"]
    if reasons:
        parts.append("### Runs not satisfied\n\n" + table(["seed", "status", "reason"], reasons))

    if mono:
        bound = mono[0]["max_steps"]
        parts.append(
            "### Monolithic PPO baseline\n\n"
            + table(
                ["seed", "status", "training steps", "max steps", "exact success", "wall s", "peak RSS MiB"],
                [
                    [
                        m["seed"],
                        m.get("status"),
                        fmt(m.get("total_steps")),
                        fmt(m["max_steps"]),
                        fmt(m.get("exact_success")),
                        fmt(m["process_wall_s"], 1),
                        fmt(m["peak_rss_mib"], 0),
                    ]
                    for m in mono
                ],
            )
        )
        same = [r for r in ok if r["seed"] in {m["seed"] for m in mono}]
        if same:
            ic, mo = median_at_bound(same, bound), median_at_bound(mono, bound)
            parts.append(
                f"On seeds {', '.join(str(m['seed']) for m in mono)}, runs not satisfied counted at the monolithic "
                f"bound of {bound:,} steps:\n\n"
                + table(
                    ["method", "satisfied", "training steps: median", "ICRL / monolithic"],
                    [
                        [
                            "ICRL",
                            f"{sum(r['status'] == 'satisfied' for r in same)} / {len(same)}",
                            fmt(int(ic)),
                            f"{ic / mo:.2f}",
                        ],
                        [
                            "monolithic PPO",
                            f"{sum(m.get('status') == 'satisfied' for m in mono)} / {len(mono)}",
                            fmt(int(mo)),
                            "",
                        ],
                    ],
                )
            )

    if quick or args.trainer in ("optimal", "model-based") or args.config or args.layout != "labyrinth":
        parts.append(
            "Goals not assessed: these are not the paper's settings (--quick, --trainer optimal or model-based, "
            "--config or another layout)."
        )
    elif ok:
        honest = all(r["status"] == "satisfied" or (r["status"] == "infeasible" and r["reason"]) for r in rows)
        goals = [
            [
                "median wall time ≤ 90 s",
                f"{statistics.median(walls):.1f} s",
                fmt(statistics.median(walls) <= GOAL_MEDIAN_WALL_S),
            ],
            ["peak RSS ≤ 2 GiB", f"{rss:.0f} MiB", fmt(rss <= GOAL_PEAK_RSS_MIB)],
            [
                "median training steps ≤ 1.5M",
                fmt(int(statistics.median(steps))),
                fmt(statistics.median(steps) <= GOAL_MEDIAN_STEPS),
            ],
            ["max training steps ≤ 3M", fmt(max(steps)), fmt(max(steps) <= GOAL_MAX_STEPS)],
            [
                "every seed satisfied or honestly infeasible",
                ", ".join(f"{k} {len(v)}" for k, v in sorted(statuses.items())),
                fmt(honest),
            ],
            ["Theorem 1 on every iteration", "", fmt(theorem1)],
        ]
        parts.append("### Goals (issue 5)\n\n" + table(["goal", "measured", "met"], goals))
        warm = [r["warm_wall_s"] for r in rows if "warm_wall_s" in r]
        goals14 = [
            [
                "every seed satisfied",
                f"{len(statuses.get('satisfied', []))} of {len(rows)}",
                fmt(len(statuses.get("satisfied", [])) == len(rows)),
            ],
            [
                "median training steps ≤ 400k",
                fmt(int(statistics.median(steps))),
                fmt(statistics.median(steps) <= 400_000),
            ],
            ["max training steps ≤ 600k", fmt(max(steps)), fmt(max(steps) <= 600_000)],
        ]
        if warm:
            goals14.append(
                [
                    "median wall ≤ 25 s, warm compilation cache (cold beside it)",
                    f"{statistics.median(warm):.1f} s (cold {statistics.median(walls):.1f} s)",
                    fmt(statistics.median(warm) <= 25.0),
                ]
            )
        parts.append("### Goals (issue 14)\n\n" + table(["goal", "measured", "met"], goals14))
    return "\n\n".join(parts) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", help="seeds to run (default 0..9, or 0 1 with --quick)")
    ap.add_argument(
        "--quick",
        action="store_true",
        help=f"smoke test: seeds 0 1 and small loop settings {QUICK_LOOP} (goals not assessed)",
    )
    ap.add_argument("--layout", default="labyrinth", help="layout name or file (default labyrinth)")
    ap.add_argument("--trainer", choices=["ppo", "optimal", "model-based"], help="default: the run's default (ppo)")
    ap.add_argument("--config", help="a vcrl run --config file (replaces --quick's loop settings)")
    ap.add_argument("--no-report", action="store_true", help="pass --no-report (the default times the report too)")
    ap.add_argument("--monolithic", action="store_true", help="also run the monolithic PPO baseline (long)")
    ap.add_argument(
        "--mono-max-steps",
        type=int,
        help=f"monolithic step bound (default {PAPER_MONOLITHIC_STEPS:,}; 1M with --quick)",
    )
    ap.add_argument("--mono-seeds", type=int, nargs="+", default=[0], help="monolithic seeds (default 0)")
    ap.add_argument(
        "--warm",
        action="store_true",
        help="also run every seed with a warm JAX compilation cache (filled by one unmeasured run first), right "
        "after its cold run, and check that both give the same result",
    )
    ap.add_argument("--out", help="directory for the run directories (default: a new temporary directory, kept)")
    ap.add_argument(
        "--jax-cache", help="a JAX compilation cache directory for the children (default: none, cold compiles)"
    )
    ap.add_argument("--timeout", type=float, help="seconds per seed before it is killed (default: none)")
    ap.add_argument("--json", metavar="FILE", help="write the raw rows as JSON")
    ap.add_argument(
        "--keep",
        metavar="DIR",
        help="copy the first seed's records (config.yaml, iterations.jsonl, summary.json) to DIR: the README's "
        "figure is drawn from benchmarks/results/labyrinth-seed0 (scripts/readme.py)",
    )
    args = ap.parse_args(argv)

    seeds = args.seeds if args.seeds is not None else ([0, 1] if args.quick else list(range(10)))
    if args.mono_max_steps is None:
        args.mono_max_steps = 1_000_000 if args.quick else PAPER_MONOLITHIC_STEPS
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-icrl-"))
    out.mkdir(parents=True, exist_ok=True)
    existing = [s for s in seeds if (out / f"seed{s}").exists()]
    if existing:
        ap.error(f"{out} already holds runs for seeds {existing}: choose another --out")
    config = Path(args.config) if args.config else None
    if config is None and args.quick:
        config = out / "quick-config.yaml"
        config.write_text(yaml.safe_dump({"loop": QUICK_LOOP}))

    print(
        f"bench_icrl: {len(seeds)} seeds on {args.layout}, trainer {args.trainer or 'ppo'}, runs in {out}",
        file=sys.stderr,
    )
    rows = []
    cache = None
    if args.warm:
        cache = str(out / "jax-cache")
        run_seed(seeds[0], out, args, config, cache, "-warmup")  # fills the cache; not measured
    for seed in seeds:
        row = run_seed(seed, out, args, config)
        if cache is not None and row["status"] != "error":
            warm = run_seed(seed, out, args, config, cache, "-warm")
            row |= {"warm_wall_s": warm["process_wall_s"], "warm_identical": same_result(row, warm)}
        rows.append(row)
        print(
            f"seed {seed}: {row['status']} after {row.get('iterations', '-')} iterations, "
            f"{fmt(row.get('total_steps'))} steps, {row['process_wall_s']:.1f} s, {row['peak_rss_mib']:.0f} MiB, "
            f"route {route_name(row.get('path', []))}",
            file=sys.stderr,
            flush=True,
        )
    if args.keep and rows and rows[0]["status"] != "error":
        keep = Path(args.keep)
        keep.mkdir(parents=True, exist_ok=True)
        for name in ("config.yaml", "iterations.jsonl", "summary.json"):
            shutil.copyfile(Path(rows[0]["run"]) / name, keep / name)
    mono = []
    if args.monolithic:
        if args.mono_max_steps < PAPER_MONOLITHIC_STEPS:
            print(
                f"note: the monolithic bound {args.mono_max_steps:,} is below the paper's {PAPER_MONOLITHIC_STEPS:,} steps",
                file=sys.stderr,
            )
        for seed in args.mono_seeds:
            m = run_monolithic(out, args, config, seed)
            mono.append(m)
            print(
                f"monolithic seed {seed}: {m.get('status')} after {fmt(m.get('total_steps'))} steps, "
                f"{m['process_wall_s']:.1f} s",
                file=sys.stderr,
            )

    print(report(rows, mono, args, args.quick))
    if args.json:
        Path(args.json).write_text(json.dumps({"seeds": rows, "monolithic": mono}, indent=2) + "\n")
    return 0 if all(r["status"] != "error" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
