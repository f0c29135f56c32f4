"""Per-iteration overhead of ICRL at scale: synthesis plus planning with 1,000 and 10,000 subsystems (issue 17).

What the loop computes in every iteration besides training and estimation
(`vcrl.icrl.loop.ICRL.run`): the planning spec (`planning_spec`), the
decomposition under the schedule (`scheduled_decomposition`, vcrl's exact
solver; `adaptive`, the default, and `paper`, Algorithm 1), the largest
gaps (the batch), and the replanned meta-policy (`planned`: the HLM and its
maximal reach).  Instances:

- `grid-R`: the R x R rooms labyrinth of `vcrl.envs.grid` (R = 10: 968
  subsystems, R = 11: 1,196, R = 30: 10,088), its spec part-way through
  training (`common.midtraining`);
- `random-N`: `vcrl.hlm.generate.random_spec(N)`, as bench_schedule_overhead.

Times are medians over `--repeats`; each instance runs in a fresh spawned
child, whose peak RSS is reported (the grid's layout build included).

    python benchmarks/bench_scale.py [--grids 10 11 30] [--randoms 1000 10000] [--repeats 3] [--md FILE]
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

SCHEDULES = ("adaptive", "paper")
GOALS = {1_000: 1.0, 10_000: 5.0}  # the bounds, seconds per iteration, by size class


def _child(kind: str, size: int, seed: int, repeats: int, queue) -> None:
    import numpy as np

    from vcrl.icrl.config import ICRLConfig
    from vcrl.icrl.loop import planned, planning_spec
    from vcrl.icrl.schedule import scheduled_decomposition

    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    if kind == "grid":
        from vcrl.envs.grid import grid_labyrinth

        spec, state, task = midtraining(grid_labyrinth(size, seed).spec(), rng, fresh=True)
    else:
        from vcrl.hlm.generate import random_spec

        spec, state, task = midtraining(random_spec(size, seed, p_converged=0.1, estimate_low=0.9), rng)
    build_s = time.perf_counter() - t0
    out: dict = {"subsystems": len(spec.subsystems), "build_s": build_s}
    for schedule in SCHEDULES:
        config = ICRLConfig(schedule=schedule, batch=2)
        dec_t, plan_t, total_t, proven = [], [], [], True
        for _ in range(repeats):
            t0 = time.perf_counter()
            spec_i = planning_spec(spec, state)
            dec, _soft = scheduled_decomposition(spec_i, state, config, task)
            t1 = time.perf_counter()
            assert dec.requirements is not None
            gaps = {
                c.name: dec.requirements[c.name] - spec_i.subsystem(c.name).estimate
                for c in spec.subsystems
                if not state.subsystems[c.name].capped
            }
            sorted(gaps, key=lambda n: -gaps[n])[: config.batch]
            planned(spec, state)
            t2 = time.perf_counter()
            dec_t.append(t1 - t0)
            plan_t.append(t2 - t1)
            total_t.append(t2 - t0)
            proven = proven and dec.proven
        out[schedule] = {
            "decompose_s": statistics.median(dec_t),
            "plan_s": statistics.median(plan_t),
            "total_s": statistics.median(total_t),
            "proven": proven,
            "feasible": dec.feasible,
        }
    out["rss"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    queue.put(out)


def measure(kind: str, size: int, seed: int, repeats: int) -> dict:
    return in_child(_child, kind, size, seed, repeats)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--grids", type=int, nargs="*", default=[10, 11, 30])
    ap.add_argument("--randoms", type=int, nargs="*", default=[1000, 10000])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--md", metavar="FILE", help="also write the markdown report to FILE")
    args = ap.parse_args()
    rows = []
    for kind, sizes in (("grid", args.grids), ("random", args.randoms)):
        for size in sizes:
            r = measure(kind, size, args.seed, args.repeats)
            n = r["subsystems"]
            goal = GOALS[1_000] if n < 5_000 else GOALS[10_000]
            for s in SCHEDULES:
                m = r[s]
                rows.append(
                    [
                        f"{kind}-{size}",
                        f"{n:,}",
                        s,
                        f"{m['decompose_s']:.3f}",
                        f"{m['plan_s']:.3f}",
                        f"{m['total_s']:.3f}",
                        f"< {goal:g} s: {'yes' if m['total_s'] < goal else 'no'}",
                        "yes" if m["proven"] else "no",
                        "yes" if m["feasible"] else "no",
                        f"{r['rss']:.0f}",
                    ]
                )
            print(
                f"{kind}-{size} ({n} subsystems): " + ", ".join(f"{s} {r[s]['total_s']:.3f} s" for s in SCHEDULES),
                file=sys.stderr,
                flush=True,
            )
    text = (
        "# Per-iteration overhead at scale: synthesis plus planning\n\n"
        f"`python benchmarks/bench_scale.py --grids {' '.join(map(str, args.grids))} --randoms "
        f"{' '.join(map(str, args.randoms))} --repeats {args.repeats}` (seed {args.seed}; medians), "
        f"{time.strftime('%Y-%m-%d')}, on {cpu_model()} (2 cores, no GPU), vcrl {git_rev()}.  Per iteration: the "
        "planning spec, the decomposition (vcrl's exact solver under the schedule), the batch's gaps and the "
        "replanned meta-policy (HLM and maximal reach).  The issue's bounds: below 1 s at 1,000 subsystems and "
        "5 s at 10,000, the decomposition proven optimal.\n\n"
        + table(
            [
                "instance",
                "subsystems",
                "schedule",
                "decompose s",
                "plan s",
                "per iteration s",
                "goal",
                "proven",
                "feasible",
                "peak RSS MiB (process)",
            ],
            rows,
        )
        + "\n"
    )
    print(text)
    if args.md:
        Path(args.md).write_text(text)


if __name__ == "__main__":
    main()
