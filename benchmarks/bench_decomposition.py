"""Decomposition speed: the `exact` backend against SCIP (and Gurobi when installed), side by side.

Each (solver, size) runs in a fresh child process so its peak resident memory
is its own; times are medians over repeats of the solve alone (HLM built once).
SCIP gets a time limit; a run that hits it is reported as a timeout.

    python benchmarks/bench_decomposition.py [--sizes 12 100 1000 10000] [--repeats 5] [--scip-limit 300]

Instances come from vcrl.hlm.generate.random_spec (long labyrinth-like routes,
cycles, dead ends, shared entry sets).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import statistics
import sys
import time


def _child(solver: str, n: int, seed: int, repeats: int, limit: float, queue) -> None:
    from vcrl.hlm import build_hlm, max_reach
    from vcrl.hlm.generate import random_spec
    from vcrl.properties import Reach
    from vcrl.synthesis import make_solver

    # Subsystems part-way through training: estimates in [0.9, 1) for 60%, 10% of them converged;
    # the task asks for 90% of the best reach the caps allow, so the problem is feasible but tight.
    spec = random_spec(n, seed, p_converged=0.1, estimate_low=0.9)
    base = build_hlm(spec)
    capped = max_reach(base, base.upper).value
    hlm = build_hlm(spec.with_delta(1.0 - 0.9 * capped))
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    options = {"time_limit": limit} if solver != "exact" else {}
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        try:
            result = make_solver(solver, **options).solve(hlm, Reach.from_delta(hlm.spec.task.delta))
        except Exception as exc:  # a time limit, or Gurobi's size-limited licence
            queue.put({"error": f"{type(exc).__name__}: {exc}", "elapsed": time.perf_counter() - t0})
            return
        times.append(time.perf_counter() - t0)
    queue.put(
        {
            "times": times,
            "status": result.status,
            "objective": result.objective,
            "path": result.path,
            "hlm_states": hlm.n_states,
            "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "rss_base_mb": base / 1024,
        }
    )


def measure(solver: str, n: int, seed: int, repeats: int, limit: float) -> dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(solver, n, seed, repeats, limit, queue))
    proc.start()
    out = queue.get()
    proc.join()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[12, 100, 1000, 10000])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--scip-repeats", type=int, default=3)
    ap.add_argument("--scip-limit", type=float, default=300.0, help="seconds per SCIP solve")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 3])
    ap.add_argument("--scip-max-size", type=int, default=1000, help="larger sizes run the exact backend only")
    args = ap.parse_args()

    from vcrl.synthesis.gurobi import available as gurobi_available

    solvers = ["exact", "scip"] + (["gurobi"] if gurobi_available() else [])
    rows = []
    for seed in args.seeds:
        for n in args.sizes:
            res = {}
            for s in solvers:
                if s != "exact" and n > args.scip_max_size:
                    continue
                reps = args.repeats if s == "exact" else args.scip_repeats
                res[s] = measure(s, n, seed, reps, args.scip_limit)
                r = res[s]
                if "error" in r:
                    print(f"n={n} seed={seed} {s}: {r['error']} after {r['elapsed']:.1f}s", file=sys.stderr)
                else:
                    print(f"n={n} seed={seed} {s}: median {statistics.median(r['times']):.4f}s", file=sys.stderr)
            rows.append((n, seed, res))

    print(
        "| subsystems | HLM states | solver | status | objective | median time (s) | exact speed-up | same answer | peak RSS (MB) | RSS after build (MB) |"
    )
    print("|---:|---:|---|---|---:|---:|---:|---|---:|---:|")
    for n, seed, res in rows:
        ex = res["exact"]
        t_ex = statistics.median(ex["times"])
        for s, r in res.items():
            if "error" in r:
                what = "licence limit" if "size-limited" in r["error"] else "timeout"
                print(
                    f"| {n} | {ex['hlm_states']} | {s} | {what} | - | > {r['elapsed']:.1f} | > {r['elapsed'] / t_ex:.0f}x | - | - | - |"
                )
                continue
            t = statistics.median(r["times"])
            same = "-"
            if s != "exact":
                same_obj = (r["objective"] is None) == (ex["objective"] is None) and (
                    r["objective"] is None or abs(r["objective"] - ex["objective"]) <= 1e-5
                )
                same = "yes" if same_obj and r["status"] == ex["status"] and r["path"] == ex["path"] else "NO"
            obj = "-" if r["objective"] is None else f"{r['objective']:.6f}"
            speed = "1x" if s == "exact" else f"{t / t_ex:.0f}x"
            print(
                f"| {n} | {r['hlm_states']} | {s} | {r['status']} | {obj} | {t:.4f} | {speed} | {same} "
                f"| {r['rss_mb']:.0f} | {r['rss_base_mb']:.0f} |"
            )


if __name__ == "__main__":
    main()
