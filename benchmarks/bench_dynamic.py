"""ICRL on MiniGrid-Dynamic-Obstacles-5x5-v0 (examples/dynamic-obstacles.yaml): a statistical system, SB3 PPO.

One `vcrl run` process per ICRL seed, one after the other, with the example's
config (examples/dynamic-obstacles-config.yaml).  Per seed: status, training
and estimation steps, the process's wall time and peak RSS, the route, the
end-to-end certificate (what `satisfied` rests on) beside the HLM bound
(conditional on the sampled entry distributions), the run's own fresh
empirical rate, and a replay of the final route's SB3 policies written here
directly on `gymnasium.make` + MiniGrid's wrappers (not vcrl's
`SubsystemEnv`), outside the timed process.

    python benchmarks/bench_dynamic.py                       # seeds 0-2
    python benchmarks/bench_dynamic.py --md benchmarks/results/dynamic-obstacles.md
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
from common import REPO, child_env, cpu_model, fmt, git_rev, replay_route, run_child, table

SYSTEM = REPO / "examples" / "dynamic-obstacles.yaml"
CONFIG = REPO / "examples" / "dynamic-obstacles-config.yaml"


def replay(run: Path, path: list[str], n: int, seed: int) -> float:
    """Success rate of the route in the real env, policies sampled from SB3's distribution (as certified)."""
    import gymnasium
    import minigrid  # noqa: F401
    import numpy as np
    from gymnasium.wrappers import FlattenObservation
    from minigrid.wrappers import FullyObsWrapper, ImgObsWrapper

    from vcrl.experiment import loop_state, rebuild
    from vcrl.rundir import RunDir

    data = yaml.safe_load(SYSTEM.read_text())
    rundir = RunDir.open(run)
    backend, _ = rebuild(rundir)
    policies = rundir.load_policies(loop_state(rundir), backend)
    env = FlattenObservation(ImgObsWrapper(FullyObsWrapper(gymnasium.make(data["env"]["id"]))))
    rng = np.random.default_rng(seed)

    def act(name: str, obs) -> int:
        p = backend.adapter.action_probs(policies[name], obs[None])[0]
        return int(rng.choice(len(p), p=p))

    wins = 0
    for _ in range(n):
        obs, _ = env.reset(seed=int(rng.integers(2**31)))
        wins += replay_route(env, path, data, obs, act)
    return wins / n


def run_seed(seed: int, out: Path, args) -> dict:
    run = out / f"seed{seed}"
    cmd = [sys.executable, "-m", "vcrl.cli", "run", str(SYSTEM), "--config", str(CONFIG), "--seed", str(seed)]
    cmd += ["--out", str(run), "--json", "--no-report"]
    rc, wall, rss = run_child(cmd, out / f"seed{seed}.json", out / f"seed{seed}.log", child_env(), args.timeout)
    row: dict = {"seed": seed, "exit": rc, "process_wall_s": wall, "peak_rss_mib": rss, "run": str(run)}
    if rc != 0:
        tail = (out / f"seed{seed}.log").read_text().strip().splitlines()[-3:]
        return row | {"status": "error", "reason": " | ".join(tail)}
    s = json.loads((out / f"seed{seed}.json").read_text())
    records = [json.loads(line) for line in (run / "iterations.jsonl").read_text().splitlines()]
    passing = [a for r in records for a in r.get("certifications", []) if a["passed"]]
    row |= {
        "status": s["status"],
        "reason": s["reason"],
        "iterations": s["iterations"],
        "total_steps": s["total_steps"],
        "estimation_steps": s["estimation_steps"],
        "loop_wall_s": s["wall_time_s"],
        "path": s["path"],
        "guaranteed": s["guaranteed_success"],
        "hlm_conditional": passing[0]["hlm_value_conditional"] if passing else None,
        "e2e_rollouts": passing[0]["end_to_end"]["rollouts"] if passing else None,
        "attempts": s["certification"]["attempts"],
        "empirical": s["empirical_success"]["mean"] if s["empirical_success"] else None,
    }
    if args.replay and s["path"]:
        row["real"] = replay(run, s["path"], args.replay, seed)
    return row


def report(rows: list[dict], args) -> str:
    per_seed = []
    for r in rows:
        real = r.get("real")
        real_txt = "-"
        if real is not None:
            sd = math.sqrt(max(real * (1 - real), 1e-12) / args.replay)
            real_txt = f"{real:.4f} ± {sd:.4f}"
        per_seed.append(
            [
                r["seed"],
                r["status"],
                fmt(r.get("iterations")),
                fmt(r.get("total_steps")),
                fmt(r.get("estimation_steps")),
                fmt(r["process_wall_s"], 1),
                fmt(r["peak_rss_mib"], 0),
                "-".join(r.get("path") or []) or "-",
                f"{fmt(r.get('guaranteed'))} ({fmt(r.get('e2e_rollouts'))} rollouts)",
                fmt(r.get("hlm_conditional")),
                fmt(r.get("empirical"), 3),
                real_txt,
            ]
        )
    header = ["seed", "status", "iterations", "training steps", "estimation steps", "wall s", "peak RSS MiB"]
    header += ["route", "guaranteed (end to end)", "HLM bound (conditional)", "empirical (run, 200)"]
    header += [f"replayed ({args.replay} episodes)"]
    parts = ["### Per seed\n\n" + table(header, per_seed)]
    ok = [r for r in rows if r["status"] != "error"]
    steps = [r["total_steps"] for r in ok]
    walls = [r["process_wall_s"] for r in rows]
    held = [r for r in ok if r.get("real") is not None and r["status"] == "satisfied"]
    summary = [
        ["seeds", ", ".join(str(r["seed"]) for r in rows)],
        ["satisfied", f"{sum(r['status'] == 'satisfied' for r in rows)} / {len(rows)}"],
        ["training steps: median / max", f"{fmt(int(statistics.median(steps)))} / {fmt(max(steps))}" if steps else "-"],
        ["wall time s (whole process): median / max", f"{statistics.median(walls):.1f} / {max(walls):.1f}"],
        [
            "replayed success ≥ guaranteed (satisfied seeds)",
            f"{sum(r['real'] >= r['guaranteed'] for r in held)} / {len(held)}" if held else "-",
        ],
    ]
    parts.append("### Summary\n\n" + table(["quantity", "value"], summary))
    bad = [[r["seed"], r["status"], r["reason"]] for r in rows if r["status"] != "satisfied"]
    if bad:
        parts.append("### Seeds not satisfied\n\n" + table(["seed", "status", "reason"], bad))
    return "\n\n".join(parts) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="ICRL seeds (default 0-2)")
    ap.add_argument("--replay", type=int, default=1000, help="replayed episodes per seed (0: none)")
    ap.add_argument("--out", help="directory for the run directories (default: a new temporary directory, kept)")
    ap.add_argument("--timeout", type=float, help="seconds per seed before it is killed (default: none)")
    ap.add_argument("--md", metavar="FILE", help="also write the markdown report to FILE")
    ap.add_argument("--json", metavar="FILE", help="write the raw rows as JSON")
    args = ap.parse_args(argv)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-dynamic-"))
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in args.seeds:
        row = run_seed(seed, out, args)
        rows.append(row)
        print(f"seed {seed}: {row['status']} steps {fmt(row.get('total_steps'))} wall {row['process_wall_s']:.1f}s")
    data = yaml.safe_load(SYSTEM.read_text())
    header = (
        "# ICRL on MiniGrid-Dynamic-Obstacles-5x5-v0 (examples/dynamic-obstacles.yaml), a statistical system\n\n"
        f"`python benchmarks/bench_dynamic.py` (trainer sb3:PPO, examples/dynamic-obstacles-config.yaml, one process "
        f"per seed, seeds {', '.join(map(str, args.seeds))}), {time.strftime('%Y-%m-%d')}, on {cpu_model()} "
        f"({os.cpu_count()} cores, no GPU), vcrl {git_rev()}. delta {data['delta']}, T_c {data['horizon']}, "
        "confidence 0.95. No model: each `satisfied` rests on the end-to-end Clopper-Pearson bound from fresh "
        "rollouts of the composed system (its alpha share accounted across attempts); the HLM bound from "
        "per-subsystem samples holds only for the sampled entry distributions. The replay column runs the final "
        "route's policies on `gymnasium.make` and MiniGrid's wrappers directly (not vcrl's SubsystemEnv).\n\n"
    )
    text = header + report(rows, args)
    print(text)
    if args.md:
        Path(args.md).write_text(text)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0 if all(r["status"] == "satisfied" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
