"""Executors side by side (issue 17): local, process and ray with batch k, on a rooms grid of at least 40 subsystems.

Each variant EXECUTOR:K is one `experiment.run` of `--layout` (default
examples/grid/grid-5.yaml: 188 subsystems, a route of 9) with loop.batch K
on executor EXECUTOR with `--workers` workers, in a fresh child process;
the variants run one after the other, interleaved over `--repeats`, so that
they share the machine's state.  The child wraps the executor to time every
batch: its wall time in the driver against each task's own training time in
its worker, whose difference (the slowest task's) is the per-task overhead
(dispatch, pickling the policy state both ways, result collection).  Each
child reports:

- wall: the whole run in the loop (`summary.wall_time_s`), and the
  executor's start (process pool spawn, or Ray's start, and the probe);
- steps, iterations, status, route, guaranteed success, and whether the
  run is identical (every iteration record, times aside) to the local run
  with the same K;
- memory: the driver's peak RSS, each worker's peak RSS, and per subsystem
  the bytes of its policy (network parameters) plus optimiser state (Adam's
  moments), and of its whole policy state (with its environments' states).

The extrapolation to M machines (8 and 64) is on paper, from the measured
per-iteration driver time, task time and overhead (see the report's text).  One uncounted local:1 run first fills a
compilation cache that every child and worker then shares (warm starts).

A variant EXECUTOR:K:unpinned runs with VCRL_PIN_WORKERS=off: its workers
are not pinned to cores of their own (`vcrl.executors.worker.pin`).

    python benchmarks/bench_executors.py [--variants local:1 local:2 process:2 process:2:unpinned ray:2]
        [--repeats 3] [--md FILE] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import REPO, child_env, cpu_model, git_rev, table

sys.path.insert(0, str(REPO))

VARIANTS = ("local:1", "local:2", "process:2", "process:2:unpinned", "ray:2")
LAYOUT = REPO / "examples" / "grid" / "grid-5.yaml"
TIME_KEYS = {"wall_time_s", "train_steps_per_s"}


class Timed:
    """An executor that times every batch of the one it wraps (the benchmark's probe; it changes no result)."""

    def __init__(self, inner):
        self.inner, self.name, self.workers = inner, inner.name, inner.workers
        self.batches: list[dict] = []
        self.final: dict = {}

    def train(self, tasks):
        t0 = time.perf_counter()
        results = self.inner.train(tasks)
        wall = time.perf_counter() - t0
        self.batches.append(
            {
                "tasks": len(tasks),
                "wall_s": wall,
                "task_s": [r.seconds for r in results],
                "workers": [r.worker for r in results],
                "worker_rss_mib": [r.peak_rss_mib for r in results],
            }
        )
        for t, r in zip(tasks, results, strict=True):
            self.final[t.name] = r.state
        return results

    def estimate(self, tasks):
        return self.inner.estimate(tasks)

    def close(self):
        self.inner.close()


def _nbytes(tree) -> int:
    import jax

    return int(sum(getattr(x, "nbytes", 0) for x in jax.tree_util.tree_leaves(tree)))


def child(kind: str, k: int, workers: int, layout: str, out: str) -> None:
    from vcrl import experiment
    from vcrl.executors import make_executor

    config = experiment.resolve(layout, {"loop": {"batch": k}}, 0, None)
    t0 = time.perf_counter()
    inner = make_executor(kind, experiment.build_backend(config), experiment.build_backend, config, workers=workers)
    start_s = time.perf_counter() - t0
    timed = Timed(inner)
    summary, rundir = experiment.run(config, Path(out), None, executor=timed)
    states = timed.final.values()
    print(
        json.dumps(
            {
                "summary": {k_: summary[k_] for k_ in ("status", "path", "total_steps", "iterations")}
                | {"guaranteed": summary["guaranteed_success"], "wall_s": summary["wall_time_s"]},
                "start_s": start_s,
                "batches": timed.batches,
                "driver_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                "policy_bytes": statistics.median(_nbytes(s.params) + _nbytes(s.opt_state) for s in states),
                "state_bytes": statistics.median(_nbytes(s) for s in states),
            }
        )
    )


def records(out: Path) -> list[dict]:
    lines = [json.loads(x) for x in (out / "iterations.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in TIME_KEYS} for r in lines]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), metavar="EXECUTOR:K")
    ap.add_argument("--layout", default=str(LAYOUT))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--md", metavar="FILE", help="also write the markdown report to FILE")
    ap.add_argument("--json", metavar="FILE", help="also write every run's measurements (batches included) to FILE")
    ap.add_argument("--child", nargs=4, metavar=("KIND", "K", "WORKERS", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        kind, k, workers, out = args.child
        child(kind, int(k), int(workers), args.layout, out)
        return
    runs: dict[str, list[dict]] = {v: [] for v in args.variants}
    with tempfile.TemporaryDirectory() as tmp:
        env = child_env(jax_cache=str(Path(tmp) / "jax-cache"))  # one warm compilation cache, workers included
        for rep in range(-1, args.repeats):  # repeat -1 fills the cache and is not counted
            for v in args.variants if rep >= 0 else ["local:1"]:
                kind, k, *how = v.split(":")  # EXECUTOR:K, or EXECUTOR:K:unpinned (VCRL_PIN_WORKERS=off)
                out = Path(tmp) / f"{kind}-{k}-{'-'.join(how)}-{rep}"
                cmd = [
                    sys.executable,
                    __file__,
                    "--layout",
                    args.layout,
                    "--child",
                    kind,
                    k,
                    str(args.workers),
                    str(out),
                ]
                t0 = time.perf_counter()
                env_v = env | ({"VCRL_PIN_WORKERS": "off"} if "unpinned" in how else {})
                proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=env_v)
                if proc.returncode != 0:
                    raise SystemExit(f"{v} failed: {proc.stderr[-2000:]}")
                r = json.loads(proc.stdout.strip().splitlines()[-1])
                r["process_s"] = time.perf_counter() - t0
                r["records"] = records(out)
                if rep < 0:
                    continue
                runs[v].append(r)
                print(f"{v} repeat {rep}: {r['summary']['wall_s']:.1f} s loop", file=sys.stderr, flush=True)
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {v: [{k: x for k, x in r.items() if k != "records"} for r in rs] for v, rs in runs.items()}, indent=1
            )
        )
    text = report(runs, args)
    print(text)
    if args.md:
        Path(args.md).write_text(text)


def _shown(layout: str) -> str:
    """A layout file relative to the repository, or a built-in name as given."""
    path = Path(layout).resolve()
    return str(path.relative_to(REPO)) if path.is_file() and path.is_relative_to(REPO) else layout


def _med(xs) -> float:
    return float(statistics.median(xs))


def report(runs: dict[str, list[dict]], args) -> str:
    base = {v.split(":")[1]: runs[v] for v in runs if v.startswith("local:") and v.count(":") == 1}
    local1 = runs.get("local:1")
    rows, stats = [], {}
    for v, rs in runs.items():
        kind, k = v.split(":")[:2]
        ref = base.get(k)
        same = ref is not None and all(r["records"] == ref[0]["records"] for r in rs)
        same_rep = all(r["records"] == rs[0]["records"] for r in rs)
        wall = _med(r["summary"]["wall_s"] for r in rs)
        # in process the tasks of a batch run one after the other; elsewhere at once, where the batch fits the
        # workers (a larger batch queues, and its wall time is no measure of the overhead)
        over = [
            b["wall_s"] - (sum if kind == "local" else max)(b["task_s"])
            for r in rs
            for b in r["batches"]
            if kind == "local" or b["tasks"] <= args.workers
        ] or [float("nan")]
        task = [t for r in rs for b in r["batches"] for t in b["task_s"]]
        driver = [
            (r["summary"]["wall_s"] - sum(b["wall_s"] for b in r["batches"])) / max(1, r["summary"]["iterations"])
            for r in rs
        ]
        wrss = [x for r in rs for b in r["batches"] for x in b["worker_rss_mib"] if x is not None]
        stats[v] = {"task": _med(task), "over": _med(over), "driver": _med(driver), "wall": wall}
        s = rs[0]["summary"]
        rows.append(
            [
                v,
                s["status"],
                f"{s['total_steps']:,}",
                s["iterations"],
                f"{wall:.1f}",
                f"{_med(r['start_s'] for r in rs):.1f}",
                f"{_med(r['process_s'] for r in rs):.1f}",
                f"{_med(local1[i]['summary']['wall_s'] for i in range(len(local1))) / wall:.2f}" if local1 else "-",
                f"{_med(task):.2f}",
                f"{_med(over) * 1000:.0f}",
                f"{_med(driver):.2f}",
                ("yes" if same else "no") + ("" if same_rep else " (repeats differ)"),
                f"{_med(r['driver_rss_mib'] for r in rs):.0f}",
                f"{max(wrss):.0f}" if wrss else "-",
            ]
        )
    any_run = next(iter(runs.values()))[0]
    text = (
        "# Executors × batch size: steps, wall, speed-up, identical results\n\n"
        f"`python benchmarks/bench_executors.py --variants {' '.join(runs)} --repeats {args.repeats}` on "
        f"`{_shown(args.layout)}` (seed 0, vcrl's default loop; {args.workers} workers), "
        f"{time.strftime('%Y-%m-%d')}, on {cpu_model()} (2 cores, no GPU), vcrl {git_rev()}.  Medians over "
        f"{args.repeats} repeats, variants interleaved; each run in a fresh process.  *loop s*: the run "
        "(summary.wall_time_s); *start s*: the executor's start (pool spawn or Ray start, and the probe); "
        "*process s*: the whole child process (imports, start, loop, exit); *speed-up*: local:1's loop time over "
        "this one's; *task s*: one training in its worker; *overhead ms*: a batch's driver-side wall time less its "
        "tasks' own time (the slowest one's where they run at once, batches no larger than the workers; for "
        "local their sum): dispatch, pickling policy states both ways, collection; *driver s/iter*: the "
        "loop's time outside training per iteration (decomposition, exact verification, composite checks, "
        "checkpoint); *identical*: every iteration record (times aside) equal to local with the same K.\n\n"
        + table(
            [
                "executor:K",
                "status",
                "steps",
                "iterations",
                "loop s",
                "start s",
                "process s",
                "speed-up",
                "task s",
                "overhead ms",
                "driver s/iter",
                "identical",
                "driver RSS MiB",
                "worker RSS MiB",
            ],
            rows,
        )
        + f"\n\nMemory per subsystem: policy (parameters) plus Adam state {any_run['policy_bytes'] / 1024:.1f} KiB; "
        f"the whole policy state, with its {any_run['state_bytes'] / 1024:.1f} KiB (the vectorised environments' "
        "states included), is what crosses the wire per task, each way.\n"
    )
    text += extrapolation(stats, runs)
    return text


def extrapolation(stats: dict, runs: dict) -> str:
    """Per-iteration time with M machines and K = M: driver + one task + overhead; iterations from the route."""
    ray = stats.get("ray:2") or stats.get("process:2")
    if ray is None or "local:1" not in runs:
        return ""
    ray = ray | {"task": stats["local:1"]["task"]}  # a task alone on its machine, as on M machines
    n_train = runs["local:1"][0]["summary"]["iterations"]  # trainings the sequential run needed
    route = len(runs["local:1"][0]["summary"]["path"])
    lines = [
        "\n## Extrapolation to M machines (on paper)\n",
        "With M machines and K = M, an iteration costs the driver's time D, one task T and the overhead O "
        "(the tasks of a batch run at once), so a run of I(K) iterations takes I(K) (D + T + O).  Measured here: "
        f"D = {ray['driver']:.2f} s and O = {ray['over'] * 1000:.0f} ms (ray:2, or process:2), T = "
        f"{ray['task']:.2f} s (local:1: a training with its machine to itself); "
        f"the sequential run needs {n_train} trainings, one per subsystem of its {route}-subsystem route.  ICRL "
        "trains only what the decomposition asks for, so I(K) >= the trainings of the most-trained subsystem "
        f"(1 here) and >= {n_train}/K: the speed-up is bounded by the route's width of work, not by M.\n",
    ]
    rows = []
    for m in (1, 2, 8, 64):
        iters = max(1, math.ceil(n_train / m))
        t = iters * (ray["driver"] + ray["task"] + ray["over"])
        t1 = n_train * (ray["driver"] + ray["task"])
        rows.append([m, iters, f"{t:.1f}", f"{t1 / t:.2f}"])
    lines.append(table(["machines M = K", "iterations I", "predicted loop s", "speed-up over 1"], rows))
    lines.append(
        "\nA system whose decomposition asks for W trainings at once (many routes, or transfer's independent "
        "rooms) scales as min(M, W) until D + O, which grow with the HLM (bench_scale: D below 1 s at 1,000 "
        "subsystems and 5 s at 10,000) and with the policy state's size, reach T.\n"
    )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
