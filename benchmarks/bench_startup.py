"""Start-up with and without JAX's persistent compilation cache (vcrl.jaxsetup), side by side in one run.

`vcrl run labyrinth` (JAX PPO, the paper's settings, seed 0) as a whole
process, repeated: each repeat runs once with a new, empty cache directory
(cold: it compiles, and fills the cache) and once more with the same
directory (warm: it loads the compiled update).  Reported per condition: the
median whole-process wall time, the median first iteration (which carries
the compile), peak RSS, and the warm/cold ratios; and that both runs of a
repeat end with the same summary (the cache changes no result).

    python benchmarks/bench_startup.py --repeats 3 --md benchmarks/results/startup.md
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from common import child_env, cpu_model, git_rev, paper_config, run_child, table

KEYS = ("status", "iterations", "total_steps", "path", "guaranteed_success")


def one(tmp: Path, name: str, cache: Path) -> dict:
    run = tmp / name
    cmd = [sys.executable, "-m", "vcrl.cli", "run", "labyrinth", "--out", str(run), "--json", "--no-report"]
    cmd += [
        "--config",
        str(paper_config(tmp / "paper-loop.yaml")),
    ]  # the committed results predate the adaptive default
    rc, wall, rss = run_child(cmd, tmp / f"{name}.json", tmp / f"{name}.log", child_env(str(cache)))
    if rc != 0:
        raise SystemExit(f"{name} failed: {(tmp / f'{name}.log').read_text()[-500:]}")
    summary = json.loads((tmp / f"{name}.json").read_text())
    first = json.loads((run / "iterations.jsonl").read_text().splitlines()[0])
    return {"wall": wall, "rss": rss, "first": first["wall_time_s"], "summary": {k: summary[k] for k in KEYS}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--md", metavar="FILE", help="also write the markdown table to FILE")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-startup-"))
    cold, warm, same = [], [], []
    for r in range(args.repeats):
        cache = tmp / f"cache{r}"
        cold.append(one(tmp, f"cold{r}", cache))
        entries = len(list(cache.glob("*-cache")))
        warm.append(one(tmp, f"warm{r}", cache))
        same.append(cold[-1]["summary"] == warm[-1]["summary"])
        print(
            f"repeat {r}: cold {cold[-1]['wall']:.1f} s, warm {warm[-1]['wall']:.1f} s, {entries} entries", flush=True
        )

    def med(rows: list[dict], key: str) -> float:
        return statistics.median(x[key] for x in rows)

    rows = [
        [
            "whole process, s (median)",
            f"{med(cold, 'wall'):.1f}",
            f"{med(warm, 'wall'):.1f}",
            f"{med(warm, 'wall') / med(cold, 'wall'):.2f}",
        ],
        [
            "first iteration, s (median)",
            f"{med(cold, 'first'):.1f}",
            f"{med(warm, 'first'):.1f}",
            f"{med(warm, 'first') / med(cold, 'first'):.2f}",
        ],
        [
            "peak RSS, MiB (median)",
            f"{med(cold, 'rss'):.0f}",
            f"{med(warm, 'rss'):.0f}",
            f"{med(warm, 'rss') / med(cold, 'rss'):.2f}",
        ],
    ]
    text = (
        "# Start-up: JAX's persistent compilation cache, cold against warm\n\n"
        f"`python benchmarks/bench_startup.py --repeats {args.repeats}` (`vcrl run labyrinth`, JAX PPO, seed 0, "
        f"whole processes run one after the other), {time.strftime('%Y-%m-%d')}, on {cpu_model()} "
        f"({os.cpu_count()} cores, no GPU), vcrl {git_rev()}. Cold: a new, empty cache directory; warm: the same "
        f"directory again. The same summary (status, iterations, steps, route, guaranteed success) in cold and "
        f"warm runs: {sum(same)} of {len(same)} repeats.\n\n"
        + table(["quantity", "cold", "warm", "warm / cold"], rows)
        + "\n"
    )
    print(text)
    if args.md:
        Path(args.md).write_text(text)


if __name__ == "__main__":
    main()
