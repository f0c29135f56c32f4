"""What a schedule's soft caps cost per ICRL iteration: the decomposition with them against Algorithm 1's alone.

Per iteration (`vcrl.icrl.schedule.scheduled_decomposition`, as the loop
calls it), `paper` solves the refinement once (vcrl's exact solver);
`adaptive` builds its soft caps, tests them for a route and, where they leave
none, solves under the hard caps (the fallback); `optimism` also compares the
lightest MAX_ROUTES routes (`allocate` on each) before it solves.  Instances come from
vcrl.hlm.generate.random_spec (as bench_decomposition), part-way through
training: estimates in [0.9, 1) for 60%, 10% converged; sigma* in [0.95, 1]
for a third of the subsystems; learning curves of two trainings with random
gains (some stalled).  The task asks for 90% of the best reach the caps allow.
Times are medians over repeats of the whole per-iteration decision (HLM built
inside, as the loop does); each size runs in a fresh child process, whose
peak RSS is reported.

    python benchmarks/bench_schedule_overhead.py [--sizes 12 1000 10000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time
from pathlib import Path

from common import cpu_model, git_rev, in_child, midtraining, table

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

SCHEDULES = ("paper", "adaptive", "optimism")


def _child(n: int, seed: int, repeats: int, queue) -> None:
    import numpy as np

    from vcrl.hlm.generate import random_spec
    from vcrl.icrl.config import ICRLConfig
    from vcrl.icrl.schedule import scheduled_decomposition

    rng = np.random.default_rng(seed)
    spec, state, task = midtraining(random_spec(n, seed, p_converged=0.1, estimate_low=0.9), rng)
    out = {}
    for schedule in SCHEDULES:
        times, proven, fallback = [], True, False
        for _ in range(repeats):
            t0 = time.perf_counter()
            dec, soft = scheduled_decomposition(spec, state, ICRLConfig(schedule=schedule), task)
            times.append(time.perf_counter() - t0)
            fallback = fallback or (schedule != "paper" and not soft)
            proven = proven and dec.proven
        out[schedule] = {"median_s": statistics.median(times), "proven": proven, "fallback": fallback}
    out["rss"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    queue.put(out)


def measure(n: int, seed: int, repeats: int) -> dict:
    return in_child(_child, n, seed, repeats)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[12, 1000, 10000])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--md", metavar="FILE", help="also write the markdown report to FILE")
    args = ap.parse_args()
    rows = []
    for n in args.sizes:
        r = measure(n, args.seed, args.repeats)
        p = r["paper"]["median_s"]
        for s in SCHEDULES:
            m = r[s]
            rows.append(
                [
                    f"{n:,}",
                    s,
                    f"{m['median_s']:.3f}",
                    f"{m['median_s'] / p:.2f}",
                    "yes" if m["proven"] else "no",
                    "yes" if m["fallback"] else "no",
                    f"{r['rss']:.0f}",
                ]
            )
        print(f"n={n}: " + ", ".join(f"{s} {r[s]['median_s']:.3f} s" for s in SCHEDULES), file=sys.stderr, flush=True)
    text = (
        "# Per-iteration cost of the schedules' soft caps\n\n"
        f"`python benchmarks/bench_schedule_overhead.py --sizes {' '.join(map(str, args.sizes))} --repeats "
        f"{args.repeats}` (random_spec seed {args.seed}; medians of the whole per-iteration decision), "
        f"{time.strftime('%Y-%m-%d')}, on {cpu_model()} (2 cores, no GPU), vcrl {git_rev()}.  The issue's bound: "
        "at most 2x Algorithm 1's time at 10,000 subsystems, the decomposition proven optimal.\n\n"
        + table(
            ["subsystems", "schedule", "s per iteration", "/ paper", "proven", "fell back", "peak RSS MiB (process)"],
            rows,
        )
        + "\n"
    )
    print(text)
    if args.md:
        Path(args.md).write_text(text)


if __name__ == "__main__":
    main()
