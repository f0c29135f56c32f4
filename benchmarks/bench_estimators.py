"""The cost of the sound statistical certificate: `vcrl run labyrinth` in exact and in rollouts mode, side by side.

For each seed both modes run as their own process, one after the other
(exact, then `loop: {estimator: rollouts}`), with the paper's loop settings
otherwise; the table gives status, training steps, estimation steps (of
which certification), certification attempts, the guaranteed and exact
composite success and the process wall time, then the medians.

    python benchmarks/bench_estimators.py                 # seeds 0-9 (about 12 minutes here)
    python benchmarks/bench_estimators.py --seeds 0 1 --out benchmarks/results/estimators.md
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import paper_config

REPO = Path(__file__).resolve().parent.parent


def run(seed: int, mode: str, root: Path) -> dict:
    out = root / f"{mode}-seed{seed}"
    cmd = [
        sys.executable,
        "-m",
        "vcrl.cli",
        "run",
        "labyrinth",
        "--seed",
        str(seed),
        "--out",
        str(out),
        "--json",
        "--no-report",
    ]
    # Algorithm 1's schedule and rollouts (common.PAPER_LOOP): the committed results predate the adaptive default
    cfg = paper_config(root / f"{mode}.yaml", {"estimator": "rollouts"} if mode == "rollouts" else {})
    cmd += ["--config", str(cfg)]
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        return {"seed": seed, "mode": mode, "status": "error", "reason": proc.stderr.strip().splitlines()[-1:]}
    s = json.loads(proc.stdout)
    cert = s.get("certification") or {}
    return {
        "seed": seed,
        "mode": mode,
        "status": s["status"],
        "training": s["total_steps"],
        "estimation": s["estimation_steps"],
        "certification": s["certification_steps"],
        "attempts": cert.get("attempts", 0),
        "guaranteed": s["guaranteed_success"],
        "exact": s["exact_success"],
        "wall": wall,
        "self_check": s.get("self_check"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--out", help="also write the markdown to this file")
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="vcrl-estimators-"))
    rows = []
    for seed in args.seeds:
        for mode in ("exact", "rollouts"):
            rows.append(run(seed, mode, root))
            print(json.dumps(rows[-1]), file=sys.stderr)
    lines = [
        f"`python benchmarks/bench_estimators.py --seeds {' '.join(map(str, args.seeds))}` "
        f"({platform.processor() or platform.machine()}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d')}); "
        "`vcrl run labyrinth`, paper loop settings, exact mode against `loop: {estimator: rollouts}` "
        "(certify_margin 0.005, confidence 0.95), each seed and mode its own process.",
        "",
        "| seed | mode | status | training steps | estimation steps | of which certification | attempts "
        "| guaranteed | exact composite | wall s |",
        "|---:|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        if r["status"] == "error":
            lines.append(f"| {r['seed']} | {r['mode']} | error: {r['reason']} | | | | | | | |")
            continue
        lines.append(
            f"| {r['seed']} | {r['mode']} | {r['status']} | {r['training']:,} | {r['estimation']:,} "
            f"| {r['certification']:,} | {r['attempts']} | {r['guaranteed']:.4f} | {r['exact']:.4f} | {r['wall']:.1f} |"
        )
    lines += [
        "",
        "| mode | satisfied | median training | median estimation | median certification | "
        "median attempts | exact >= guaranteed | self-check violations | median wall s |",
        "|---|---:|---:|---:|---:|---:|---|---:|---:|",
    ]
    for mode in ("exact", "rollouts"):
        ok = [r for r in rows if r["mode"] == mode and r["status"] != "error"]
        if not ok:
            continue

        def med(k: str, ok=ok) -> float:
            return statistics.median(r[k] for r in ok)

        viol = sum((r["self_check"] or {}).get("violations", 0) for r in ok)
        bounds = sum((r["self_check"] or {}).get("bounds", 0) for r in ok)
        lines.append(
            f"| {mode} | {sum(r['status'] == 'satisfied' for r in ok)} / {len(ok)} | {med('training'):,.0f} "
            f"| {med('estimation'):,.0f} | {med('certification'):,.0f} | {med('attempts'):g} "
            f"| {all(r['exact'] >= r['guaranteed'] - 1e-9 for r in ok)} "
            f"| {viol} of {bounds} bounds | {med('wall'):.1f} |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
