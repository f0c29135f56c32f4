"""The monolithic PPO baseline on the continuous labyrinth: `vcrl baseline monolithic labyrinth-continuous`.

One JAX PPO policy from the start disc to the goal (episodes of task_horizon = 2000 decisions), the same PPO
settings and the same (shaped) reward as ICRL's subsystems, trained to `--max-steps` or until a look (every
500k steps, 304 rollouts) reaches 1 - delta; its bound is Clopper-Pearson on 304 fresh MuJoCo rollouts of the
final policy at confidence 0.95.  One process per seed, one after the other.

    python benchmarks/bench_ball_monolithic.py --seeds 0 1 --max-steps 6500000
    python benchmarks/bench_ball_monolithic.py --md benchmarks/results/ball-monolithic.md
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from common import child_env, cpu_model, fmt, git_rev, run_child, table


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--max-steps", type=int, default=13_000_000)
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per seed")
    ap.add_argument("--md", type=Path)
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="vcrl-bench-ball-mono-") as tmp:
        for seed in args.seeds:
            cmd = [sys.executable, "-m", "vcrl.cli", "baseline", "monolithic", "labyrinth-continuous"]
            cmd += ["--seed", str(seed), "--max-steps", str(args.max_steps), "--json"]
            out, log = Path(tmp) / f"seed{seed}.json", Path(tmp) / f"seed{seed}.log"
            rc, wall, rss = run_child(cmd, out, log, child_env(), args.timeout)
            row = {"seed": seed, "exit": rc, "wall_s": wall, "peak_rss_mib": rss}
            if rc == 0:
                row |= json.loads(out.read_text())
            else:
                row["error"] = " | ".join(log.read_text().strip().splitlines()[-3:])
            rows.append(row)
            print(json.dumps(row), flush=True)
    body = [
        [
            r["seed"],
            r.get("status", f"exit {r['exit']}: {r.get('error', '')}"),
            fmt(r.get("total_steps")),
            fmt(r.get("guaranteed_success")),
            fmt(r.get("estimate"), 3),
            r.get("rollouts", "-"),
            f"{r['wall_s']:.0f}",
            f"{r['peak_rss_mib']:.0f}",
            ", ".join(f"{s / 1e6:.1f}M: {m:.2f}" for s, m in r.get("curve", [])),
        ]
        for r in rows
    ]
    header = ["seed", "status", "training steps", "bound (0.95)", "estimate", "rollouts", "wall (s)", "peak RSS (MiB)"]
    md = f"""# Monolithic PPO on the continuous labyrinth

`python benchmarks/bench_ball_monolithic.py --seeds {" ".join(map(str, args.seeds))} --max-steps {args.max_steps}`
at {git_rev()}, {time.strftime("%Y-%m-%d")}; {cpu_model()}, 2 cores, one process at a time.  `bound` is the
Clopper-Pearson lower bound (confidence 0.95) on the task success of the final policy from 304 fresh MuJoCo
rollouts (300 rounded up to the 16 entry strata); `curve` is the point estimate of each look (304 rollouts every
500k steps), which decides when to
stop and is not a certificate.

{table(header + ["curve (steps: estimate)"], body)}
"""
    print(md)
    if args.md:
        args.md.write_text(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
