"""Two vcrl source trees side by side: `vcrl run` of this checkout against an earlier commit, seed by seed.

    python benchmarks/bench_ab.py --base f8bf526 --seeds 0 1 2 3 4 5 6 7 8 9 > benchmarks/results/ab-labyrinth.md

The base commit is checked out into a temporary git worktree (removed at the end) and run from its own sources
(PYTHONPATH), with this checkout's virtual environment.  For every seed both trees run one after the other, the
order alternating from seed to seed so that drift of the machine falls on both; each tree has its own JAX
compilation cache, filled by one unmeasured run first, so wall times are warm (the first run after an install
compiles: `bench_startup.py`).  Measured per process: exit status, wall time, peak RSS (os.wait4), and from its
summary.json the status, training and estimation steps and the guaranteed success.  The table gives medians and
the ratio this / base of each.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import REPO, cpu_model, fmt, git_rev, run_child, table


def tree_env(tree: Path, cache: Path) -> dict:
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")
    env["PYTHONPATH"] = str(tree)
    for k in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"):
        env.pop(k, None)
    env["VCRL_JAX_CACHE"] = str(cache)
    return env


def run_once(tree: Path, cache: Path, layout: str, seed: int, extra: list[str], work: Path, tag: str) -> dict:
    out = work / f"{tag}-seed{seed}-{time.monotonic_ns()}"
    cmd = [sys.executable, "-m", "vcrl.cli", "run", layout, "--seed", str(seed), "--out", str(out), "--no-report"]
    rc, wall, rss = run_child(cmd + extra, out.with_suffix(".out"), out.with_suffix(".err"), tree_env(tree, cache))
    if rc != 0:
        raise SystemExit(f"{tag} seed {seed} failed ({rc}): {out.with_suffix('.err').read_text()[-2000:]}")
    s = json.loads((out / "summary.json").read_text())
    return {
        "wall": wall,
        "rss": rss,
        "status": s["status"],
        "steps": s["total_steps"],
        "estimation": s["estimation_steps"],
        "guaranteed": s["guaranteed_success"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--base", required=True, help="the earlier commit (any git revision)")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--layout", default="labyrinth")
    ap.add_argument("--trainer", default=None)
    args = ap.parse_args()
    extra = ["--trainer", args.trainer] if args.trainer else []
    work = Path(tempfile.mkdtemp(prefix="vcrl-ab-"))
    base_tree = work / "base"
    subprocess.run(
        ["git", "worktree", "add", "--detach", str(base_tree), args.base], cwd=REPO, check=True, capture_output=True
    )
    try:
        trees = {"base": base_tree, "this": REPO}
        caches = {tag: work / f"cache-{tag}" for tag in trees}
        for tag, tree in trees.items():  # fill each tree's compilation cache: unmeasured
            run_once(tree, caches[tag], args.layout, args.seeds[0], extra, work, f"warmup-{tag}")
        rows: dict[str, list[dict]] = {"base": [], "this": []}
        for i, seed in enumerate(args.seeds):
            order = ("base", "this") if i % 2 == 0 else ("this", "base")
            for tag in order:
                rows[tag].append(run_once(trees[tag], caches[tag], args.layout, seed, extra, work, tag))
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(base_tree)], cwd=REPO, capture_output=True)
    base_rev = subprocess.run(["git", "rev-parse", "--short", args.base], cwd=REPO, capture_output=True, text=True)
    print(
        f"# `vcrl run {args.layout}` side by side: this checkout ({git_rev()}) against {base_rev.stdout.strip()}\n\n"
        f"`python benchmarks/bench_ab.py --base {args.base} --seeds {' '.join(map(str, args.seeds))}"
        + (f" --layout {args.layout}" if args.layout != "labyrinth" else "")
        + (f" --trainer {args.trainer}" if args.trainer else "")
        + f"`, {time.strftime('%Y-%m-%d')}, on {cpu_model()} ({os.cpu_count()} cores, no GPU); one process per run, "
        "warm compilation cache per tree, the two trees alternating first from seed to seed.\n"
    )
    per_seed = []
    for seed, b, t in zip(args.seeds, rows["base"], rows["this"], strict=True):
        per_seed.append(
            [
                seed,
                f"{b['status']} / {t['status']}",
                f"{fmt(b['steps'])} / {fmt(t['steps'])}",
                f"{fmt(b['estimation'])} / {fmt(t['estimation'])}",
                f"{b['guaranteed']:.6f} / {t['guaranteed']:.6f}",
                f"{b['wall']:.1f} / {t['wall']:.1f}",
                f"{b['rss']:.0f} / {t['rss']:.0f}",
            ]
        )
    print("### Per seed (base / this)\n")
    print(
        table(
            ["seed", "status", "training steps", "estimation steps", "guaranteed", "wall s", "peak RSS MiB"], per_seed
        )
    )
    summary = []
    for key, what in (
        ("steps", "training steps"),
        ("estimation", "estimation steps"),
        ("wall", "wall time s (whole process)"),
        ("rss", "peak RSS MiB"),
    ):
        mb = statistics.median(r[key] for r in rows["base"])
        mt = statistics.median(r[key] for r in rows["this"])
        nd = 1 if key in ("wall", "rss") else 0
        summary.append([what, f"{mb:,.{nd}f}", f"{mt:,.{nd}f}", f"{mt / mb:.3f}" if mb else "-"])
    same = sum(b["steps"] == t["steps"] and b["status"] == t["status"] for b, t in zip(rows["base"], rows["this"]))
    print("\n### Medians\n")
    print(table(["quantity", "base", "this", "ratio this / base"], summary))
    print(f"\nSame status and training steps on {same} of {len(args.seeds)} seeds.")


if __name__ == "__main__":
    main()
