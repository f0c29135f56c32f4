"""The monolithic PPO baseline (`vcrl baseline monolithic`) on the labyrinth, over seeds and variants.

One PPO policy from the initial state to the target, trained with the ICRL
trainer's settings until its exact task success reaches 1 - delta (0.95) or
the step bound runs out; each run is its own process, one after the other
(wall time and peak RSS of that process).  Variants:
- `default`: vcrl's defaults, episodes of the layout's task_horizon (1600
  steps = 4 x 20 x 20, the authors' training episode length), bound 30M steps
  (the paper's monolithic agent needed about 30M);
- `sb3-value-init`: the value head initialised as SB3 does (value_head_gain
  1.0), everything else the same;
- `horizon-500`: task episodes of 500 steps, the sum of T_c over the right
  route (5 x 100), so that the monolithic task asks what ICRL's composition
  delivers.

    python benchmarks/bench_monolithic.py                       # all variants (up to ~30 min here)
    python benchmarks/bench_monolithic.py --variants default --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import REPO, child_env, fmt, run_child

VARIANTS = {
    "default": ({}, None, 30_000_000),
    "sb3-value-init": ({"ppo": {"value_head_gain": 1.0}}, None, 5_000_000),
    "horizon-500": ({}, 500, 10_000_000),
}


def run(variant: str, seed: int, out: Path, max_steps: int | None) -> dict:
    user, horizon, bound = VARIANTS[variant]
    bound = max_steps or bound
    layout = "labyrinth"
    if horizon is not None:
        text = (REPO / "vcrl" / "envs" / "layouts" / "labyrinth.yaml").read_text()
        data = yaml.safe_load(text)
        data["task_horizon"] = horizon
        layout = str(out / f"labyrinth-task-horizon-{horizon}.yaml")
        Path(layout).write_text(yaml.safe_dump(data, sort_keys=False))
    cmd = [
        sys.executable,
        "-m",
        "vcrl.cli",
        "baseline",
        "monolithic",
        layout,
        "--max-steps",
        str(bound),
        "--seed",
        str(seed),
        "--json",
    ]
    if user:
        cfg = out / f"{variant}.yaml"
        cfg.write_text(yaml.safe_dump(user))
        cmd += ["--config", str(cfg)]
    stem = out / f"{variant}-seed{seed}"
    rc, wall, rss = run_child(cmd, stem.with_suffix(".json"), stem.with_suffix(".log"), child_env(None), None)
    row = {"variant": variant, "seed": seed, "bound": bound, "exit": rc, "process_wall_s": wall, "peak_rss_mib": rss}
    if rc == 0:
        m = json.loads(stem.with_suffix(".json").read_text())
        row |= {k: m.get(k) for k in ("status", "total_steps", "exact_success", "task_horizon")}
    else:
        row["status"] = "error"
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--variant-seeds", type=int, nargs="+", default=[0, 1, 2], help="seeds of the non-default variants")
    ap.add_argument("--max-steps", type=int, help="override every variant's step bound")
    ap.add_argument("--out", help="directory for the outputs (default: a new temporary directory)")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-mono-"))
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for variant in args.variants:
        for seed in args.seeds if variant == "default" else args.variant_seeds:
            row = run(variant, seed, out, args.max_steps)
            rows.append(row)
            print(
                f"{variant} seed {seed}: {row['status']} after {fmt(row.get('total_steps'))} steps, "
                f"{row['process_wall_s']:.1f} s",
                file=sys.stderr,
                flush=True,
            )
    print("| variant | task horizon | seed | status | training steps | exact task success | wall s | peak RSS MiB |")
    print("|---|---:|---:|---|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['variant']} | {fmt(r.get('task_horizon'))} | {r['seed']} | {r['status']} (bound {r['bound']:,}) | "
            f"{fmt(r.get('total_steps'))} | {fmt(r.get('exact_success'))} | {r['process_wall_s']:.1f} | {r['peak_rss_mib']:.0f} |"
        )
    print()
    print("| variant | satisfied | median steps (satisfied runs) | max steps |")
    print("|---|---:|---:|---:|")
    for v in args.variants:
        rs = [r for r in rows if r["variant"] == v]
        ok = [r["total_steps"] for r in rs if r["status"] == "satisfied"]
        steps = [r["total_steps"] for r in rs if r.get("total_steps") is not None]
        print(
            f"| {v} | {len(ok)}/{len(rs)} | {fmt(int(statistics.median(ok))) if ok else '-'} | {fmt(max(steps)) if steps else '-'} |"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0 if all(r["status"] != "error" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
