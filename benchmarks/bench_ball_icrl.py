"""ICRL on the continuous labyrinth (MuJoCo) over seeds: `vcrl run labyrinth-continuous`, one process per seed.

One process after another (never two at once on 2 cores), each with vcrl's default settings for the ball
labyrinth (vcrl/data/ball-defaults.yaml) and JAX's compilation cache off, so every seed pays its compile.
Per seed: status, training steps, estimation and certification steps, the end-to-end certificate (fresh
MuJoCo rollouts of the composed system: what `satisfied` rests on), the HLM bound from per-subsystem samples
(conditional on the entry distributions), the empirical success of the last evaluation, the route, the
whole process's wall time and peak RSS.  Medians over the seeds.

    python benchmarks/bench_ball_icrl.py                       # seeds 0-4
    python benchmarks/bench_ball_icrl.py --md benchmarks/results/ball-icrl.md
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from common import child_env, cpu_model, fmt, git_rev, run_child


def run_seed(seed: int, out: Path, timeout: float | None) -> dict:
    rdir = out / f"seed{seed}"
    cmd = [sys.executable, "-m", "vcrl.cli", "run", "labyrinth-continuous", "--seed", str(seed), "--out", str(rdir)]
    cmd += ["--json", "--no-report"]
    rc, wall, rss = run_child(cmd, out / f"seed{seed}.json", out / f"seed{seed}.log", child_env(), timeout)
    row: dict = {"seed": seed, "exit": rc, "process_wall_s": wall, "peak_rss_mib": rss}
    if rc != 0:
        tail = (out / f"seed{seed}.log").read_text().strip().splitlines()[-3:]
        return row | {"error": " | ".join(tail)}
    s = json.loads((out / f"seed{seed}.json").read_text())
    attempts = [
        a
        for line in (rdir / "iterations.jsonl").read_text().splitlines()
        for a in json.loads(line).get("certifications", [])
    ]
    last = attempts[-1] if attempts else {}
    e2e = last.get("end_to_end") or {}
    return row | {
        "status": s["status"],
        "training_steps": s["total_steps"],
        "estimation_steps": s["estimation_steps"],
        "certification_steps": s["certification_steps"],
        "end_to_end": s["guaranteed_success"],
        "e2e_counts": f"{e2e.get('successes', '-')}/{e2e.get('rollouts', '-')}",
        "hlm_conditional": last.get("hlm_value_conditional"),
        "attempts": len(attempts),
        "empirical": (s.get("empirical_success") or {}).get("mean"),
        "route": " → ".join(s.get("path") or []),
        "steps_by_subsystem": {n: v["steps"] for n, v in s["subsystems"].items() if v["steps"]},
    }


def report(rows: list[dict], seeds: list[int]) -> str:
    body = [
        [
            r["seed"],
            r.get("status", f"exit {r['exit']}: {r.get('error', '')}"),
            fmt(r.get("training_steps")),
            fmt(r.get("estimation_steps")),
            fmt(r.get("certification_steps")),
            fmt(r.get("end_to_end")),
            r.get("e2e_counts", "-"),
            fmt(r.get("hlm_conditional")),
            fmt(r.get("empirical"), 3),
            r.get("attempts", "-"),
            f"{r['process_wall_s']:.0f}",
            f"{r['peak_rss_mib']:.0f}",
            r.get("route", "-"),
        ]
        for r in rows
    ]
    ok = [r for r in rows if r.get("status") == "satisfied"]
    med = lambda key: statistics.median(r[key] for r in rows if r.get(key) is not None) if rows else None
    per_sub = "\n".join(
        f"- seed {r['seed']}: " + ", ".join(f"{n} {v:,}" for n, v in r.get("steps_by_subsystem", {}).items())
        for r in rows
    )
    return (
        f"""# ICRL on the continuous labyrinth (MuJoCo)

`python benchmarks/bench_ball_icrl.py --seeds {" ".join(map(str, seeds))}` at {git_rev()}, {time.strftime("%Y-%m-%d")};
{cpu_model()}, 2 cores, JAX on the CPU, compilation cache off (every seed compiles).  One `vcrl run
labyrinth-continuous --seed N` process per seed, one at a time, vcrl's default settings for the ball
labyrinth (vcrl/data/ball-defaults.yaml: N_train 50k, N_max 250k, 64 x 64 PPO rollouts, certify margin 0.01).

`end to end` is the certificate `satisfied` rests on: the Clopper-Pearson bound on fresh MuJoCo rollouts of
the composed system from the initial distribution (counts beside it), at the confidence the attempt was
given (the run's 0.95 split over its attempts).  `HLM (cond.)` is the HLM bound from per-subsystem samples,
conditional on the sampled entry distributions.  `empirical` is the last evaluation's rate (300 rollouts),
not a certificate.

| seed | status | training steps | estimation steps | certification steps | end to end | e2e counts | HLM (cond.) | empirical | attempts | wall (s) | peak RSS (MiB) | route |
|---|---|---|---|---|---|---|---|---|---|---|---|---|
"""
        + "\n".join("| " + " | ".join(str(c) for c in row) + " |" for row in body)
        + f"""

**Satisfied: {len(ok)}/{len(rows)}.**  Medians over the seeds: training steps {fmt(med("training_steps"))},
wall {fmt(med("process_wall_s"), 0)} s, peak RSS {fmt(med("peak_rss_mib"), 0)} MiB.

Training steps per subsystem:
{per_sub}
"""
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per seed")
    ap.add_argument("--md", type=Path, help="write the markdown table here")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="vcrl-bench-ball-") as tmp:
        for seed in args.seeds:
            rows.append(run_seed(seed, Path(tmp), args.timeout))
            print(json.dumps(rows[-1]), flush=True)
    md = report(rows, args.seeds)
    print(md)
    if args.md:
        args.md.write_text(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
