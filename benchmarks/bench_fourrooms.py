"""ICRL on MiniGrid-FourRooms-v0 (examples/fourrooms.yaml) over several ICRL seeds: `vcrl run`, one process per seed.

The grid seed stays the system file's; `--seed N` is the ICRL seed (PPO
initialisation, rollouts).  Each seed runs as its own process, as a user runs
it (`vcrl run examples/fourrooms.yaml --seed N --out DIR --json`, PPO
compiling in every process), one after the other.  Per seed: status, whether
the goal holds (satisfied, exact verification, exact composite success >=
guaranteed), training steps, the process's wall time and peak RSS, the route;
then the run's policies replayed in the real MiniGrid behind `SlipWrapper`
(outside the timed process), whose success rate should match the exact one.

    python benchmarks/bench_fourrooms.py                       # seeds 0-4, PPO, default loop settings
    python benchmarks/bench_fourrooms.py --seeds 0 --trainer optimal
    python benchmarks/bench_fourrooms.py --md benchmarks/results/fourrooms.md
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import yaml
from common import REPO, child_env, cpu_model, fmt, git_rev, paper_config, replay_route, run_child, table

SYSTEM = REPO / "examples" / "fourrooms.yaml"
SHORT = ["start_to_south", "south_to_goal"]
LONG = ["start_to_west", "west_to_north", "north_to_east", "east_to_goal"]


def replay(run: Path, path: list[str], n: int, seed: int) -> float:
    """Success rate of the run's route in the real MiniGrid behind SlipWrapper, with the run's policy tables.

    Each subsystem's table acts until its exit cells are entered within its
    T_c; MiniGrid's termination elsewhere, or a spent horizon, fails.
    """
    import gymnasium
    import numpy as np

    from vcrl.envs.minigrid_model import SlipWrapper
    from vcrl.experiment import loop_state, rebuild
    from vcrl.rundir import RunDir

    data = yaml.safe_load(SYSTEM.read_text())
    rundir = RunDir.open(run)
    backend, _ = rebuild(rundir)
    policies = rundir.load_policies(loop_state(rundir), backend)
    index = backend.mdp.index
    env = SlipWrapper(gymnasium.make(data["env"]["id"]), **data["slip"])
    env.reset(seed=data["env"]["seed"])
    u = env.unwrapped
    start = (int(u.agent_pos[0]), int(u.agent_pos[1]), int(u.agent_dir))
    rng = np.random.default_rng(seed)

    def act(name: str, obs) -> int:
        s = (int(u.agent_pos[0]), int(u.agent_pos[1]), int(u.agent_dir))
        return int(rng.choice(3, p=backend.table(name, policies[name])[index[s]]))

    wins = 0
    for _ in range(n):
        u.agent_pos, u.agent_dir, u.step_count = start[:2], start[2], 0  # reset(seed) would redraw the slip too
        wins += replay_route(env, path, data, None, act)
    return wins / n


def run_seed(seed: int, out: Path, args) -> dict:
    run = out / f"seed{seed}"
    cmd = [sys.executable, "-m", "vcrl.cli", "run", str(SYSTEM), "--seed", str(seed), "--out", str(run), "--json"]
    cmd += ["--no-report"] + (["--trainer", args.trainer] if args.trainer else [])
    cmd += [
        "--config",
        str(paper_config(out / "paper-loop.yaml")),
    ]  # the committed results predate the adaptive default
    rc, wall, rss = run_child(cmd, out / f"seed{seed}.json", out / f"seed{seed}.log", child_env(), args.timeout)
    row: dict = {"seed": seed, "exit": rc, "process_wall_s": wall, "peak_rss_mib": rss, "run": str(run)}
    if rc != 0:
        tail = (out / f"seed{seed}.log").read_text().strip().splitlines()[-3:]
        return row | {"status": "error", "reason": " | ".join(tail), "goal": False}
    s = json.loads((out / f"seed{seed}.json").read_text())
    config = yaml.safe_load((run / "config.yaml").read_text())
    exact_mode = config["loop"]["estimator"] == "exact"
    goal = (
        s["status"] == "satisfied"
        and exact_mode
        and s["exact_success"] is not None
        and s["exact_success"] >= s["guaranteed_success"] - 1e-12
    )
    row |= {
        "status": s["status"],
        "reason": s["reason"],
        "goal": goal,
        "iterations": s["iterations"],
        "total_steps": s["total_steps"],
        "loop_wall_s": s["wall_time_s"],
        "path": s["path"],
        "guaranteed": s["guaranteed_success"],
        "exact": s["exact_success"],
        "empirical": s["empirical_success"]["mean"] if s["empirical_success"] else None,
    }
    if args.replay and s["path"]:
        row["real"] = replay(run, s["path"], args.replay, seed)
    return row


def route_name(path: list[str]) -> str:
    return {tuple(SHORT): "short (south hallway)", tuple(LONG): "long (west, north, east)"}.get(
        tuple(path), "-".join(path) or "(none)"
    )


def report(rows: list[dict], args) -> str:
    n = args.replay
    per_seed = []
    for r in rows:
        real = r.get("real")
        if real is not None and r.get("exact") is not None:
            sd = math.sqrt(max(r["exact"] * (1 - r["exact"]), 1e-12) / n)
            real_txt = f"{real:.4f} ({(real - r['exact']) / sd:+.1f} sd)"
        else:
            real_txt = "-"
        per_seed.append(
            [
                r["seed"],
                r["status"],
                fmt(r["goal"]),
                fmt(r.get("iterations")),
                fmt(r.get("total_steps")),
                fmt(r["process_wall_s"], 1),
                fmt(r["peak_rss_mib"], 0),
                route_name(r.get("path") or []),
                f"{fmt(r.get('guaranteed'))} / {fmt(r.get('exact'))}",
                fmt(r.get("empirical"), 3),
                real_txt,
            ]
        )
    header = ["seed", "status", "goal", "iterations", "training steps", "wall s", "peak RSS MiB", "route"]
    header += ["guaranteed / exact", "empirical (model, 300)", f"real MiniGrid ({n} episodes)"]
    parts = ["### Per seed\n\n" + table(header, per_seed)]
    ok = [r for r in rows if r["status"] != "error"]
    steps = [r["total_steps"] for r in ok]
    walls = [r["process_wall_s"] for r in rows]
    routes: dict[str, int] = {}
    for r in ok:
        routes[route_name(r["path"])] = routes.get(route_name(r["path"]), 0) + 1
    summary = [
        ["seeds", ", ".join(str(r["seed"]) for r in rows)],
        ["goal met (satisfied, exact, exact ≥ guaranteed)", f"{sum(r['goal'] for r in rows)} / {len(rows)}"],
        ["training steps: median / max", f"{fmt(int(statistics.median(steps)))} / {fmt(max(steps))}" if steps else "-"],
        ["wall time s (whole process): median / max", f"{statistics.median(walls):.1f} / {max(walls):.1f}"],
        ["loop wall time s: median", f"{statistics.median([r['loop_wall_s'] for r in ok]):.1f}" if ok else "-"],
        ["routes", ", ".join(f"{k}: {v}" for k, v in sorted(routes.items())) or "-"],
    ]
    parts.append("### Summary\n\n" + table(["quantity", "value"], summary))
    bad = [[r["seed"], r["status"], r["reason"]] for r in rows if not r["goal"]]
    if bad:
        parts.append("### Seeds that missed the goal\n\n" + table(["seed", "status", "reason"], bad))
    return "\n\n".join(parts) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], help="ICRL seeds (default 0-4)")
    ap.add_argument("--trainer", choices=["ppo", "optimal"], help="default: the run's default (ppo)")
    ap.add_argument("--replay", type=int, default=1000, help="real-MiniGrid episodes per seed (0: none)")
    ap.add_argument("--out", help="directory for the run directories (default: a new temporary directory, kept)")
    ap.add_argument("--timeout", type=float, help="seconds per seed before it is killed (default: none)")
    ap.add_argument("--md", metavar="FILE", help="also write the markdown report to FILE")
    ap.add_argument("--json", metavar="FILE", help="write the raw rows as JSON")
    args = ap.parse_args(argv)

    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-fourrooms-"))
    out.mkdir(parents=True, exist_ok=True)
    existing = [s for s in args.seeds if (out / f"seed{s}").exists()]
    if existing:
        ap.error(f"{out} already holds runs for seeds {existing}: choose another --out")
    rows = []
    for seed in args.seeds:
        row = run_seed(seed, out, args)
        rows.append(row)
        print(
            f"seed {seed}: {row['status']} goal {fmt(row['goal'])} steps {fmt(row.get('total_steps'))} "
            f"wall {row['process_wall_s']:.1f}s real {fmt(row.get('real'))}",
            file=sys.stderr,
        )
    data = yaml.safe_load(SYSTEM.read_text())
    header = (
        f"# ICRL on MiniGrid-FourRooms-v0 (examples/fourrooms.yaml), ICRL seeds {', '.join(map(str, args.seeds))}\n\n"
        f"`python benchmarks/bench_fourrooms.py{' --trainer ' + args.trainer if args.trainer else ''}` "
        f"(trainer {args.trainer or 'ppo'}, default loop settings, one process per seed, cold JAX compiles), "
        f"{time.strftime('%Y-%m-%d')}, on {cpu_model()} ({os.cpu_count()} cores, no GPU), vcrl {git_rev()}. "
        f"Grid seed {data['env']['seed']} (the file's), slip {data['slip']['probability']} "
        f"'{data['slip']['convention']}', T_c {data['horizon']}, delta {data['delta']}. "
        "Wall time is the whole `vcrl run` process (imports and compiles included); the real-MiniGrid column "
        "replays the final route's policies in `gymnasium.make('MiniGrid-FourRooms-v0')` behind `SlipWrapper` "
        "(outside the timed process), with its distance from the exact success in binomial standard deviations.\n\n"
    )
    text = header + report(rows, args)
    print(text)
    if args.md:
        Path(args.md).write_text(text)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0 if all(r["goal"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
