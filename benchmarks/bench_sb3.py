"""ICRL on the labyrinth with Stable-Baselines3's PPO (`--trainer sb3:PPO`) beside vcrl's JAX PPO (`--trainer ppo`).

Each (trainer, seed) is `vcrl run LAYOUT --trainer T --seed S` in its own
process, as a user runs it, with the paper's loop settings (N_train 50k,
N_max 500k, budget 6M) unless --config says otherwise; the trainers alternate
seed by seed so that both see the same machine.  For each run: status,
iterations, training and estimation steps, the whole process's wall time and
peak RSS (os.wait4), training steps/s (training time only, from
iterations.jsonl), the route and the exact final success.  The header names
the CPU (/proc/cpuinfo), the date and the commit, and the load of the machine
at the start, at the end and its maximum in between (/proc/loadavg, sampled
every 10 s), with the other busy processes seen at the start and the end, so
that a shared CPU is on record.  Writes a markdown file (--md) and the raw
rows (--json).

    python benchmarks/bench_sb3.py                                # seeds 0 1 2, ~1 h here (SB3 is the slow one)
    python benchmarks/bench_sb3.py --md benchmarks/results/sb3-icrl.md
    python benchmarks/bench_sb3.py --seeds 0 --trainers sb3:PPO --config small.yaml   # a quick look
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from common import REPO, child_env, cpu_model, paper_config, run_child


def load_average() -> float:
    return float(Path("/proc/loadavg").read_text().split()[0])


def busy_processes(exclude: set[int]) -> list[str]:
    """Processes using more than 10% of a core right now (top's snapshot), other than `exclude` and top itself."""
    try:
        text = subprocess.run(["top", "-bn1", "-w", "200"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.TimeoutExpired):
        return ["(top unavailable)"]
    out, header = [], None
    for line in text.splitlines():
        cols = line.split()
        if cols[:1] == ["PID"]:
            header = cols
            continue
        if header is None or len(cols) < len(header):
            continue
        row = dict(zip(header, cols))
        try:
            pid, cpu = int(row["PID"]), float(row["%CPU"].replace(",", "."))
        except (KeyError, ValueError):
            continue
        if cpu > 10 and pid not in exclude and row.get("COMMAND") != "top":
            out.append(f"{row.get('COMMAND', '?')} (pid {pid}, {cpu:.0f}% CPU)")
    return out


class LoadSampler(threading.Thread):
    """The 1-minute load average every `every` seconds, in the background."""

    def __init__(self, every: float = 10.0):
        super().__init__(daemon=True)
        self.every, self.samples, self.stop = every, [load_average()], threading.Event()

    def run(self) -> None:
        while not self.stop.wait(self.every):
            self.samples.append(load_average())


def run_one(trainer: str, seed: int, out: Path, args) -> dict:
    name = f"{trainer.replace(':', '-')}-seed{seed}"
    run = out / name
    cmd = [sys.executable, "-m", "vcrl.cli", "run", args.layout, "--trainer", trainer, "--seed", str(seed)]
    # default: Algorithm 1's schedule and rollouts (the committed results predate the adaptive default)
    config = args.config or str(paper_config(out / "paper-loop.yaml"))
    cmd += ["--out", str(run), "--json", "--no-report", "--config", config]
    print(f"bench_sb3: {' '.join(cmd[3:])}", file=sys.stderr, flush=True)
    rc, wall, rss = run_child(cmd, out / f"{name}.json", out / f"{name}.log", child_env(), args.timeout)
    row = {"trainer": trainer, "seed": seed, "exit": rc, "process_wall_s": wall, "peak_rss_mib": rss}
    if rc != 0:
        tail = (out / f"{name}.log").read_text().strip().splitlines()[-2:]
        row |= {"status": "timeout" if wall > args.timeout else "error", "reason": " | ".join(tail)}
        if (run / "iterations.jsonl").exists():  # what it had done by then
            lines = [json.loads(x) for x in (run / "iterations.jsonl").read_text().splitlines() if x.strip()]
            row |= {"iterations": len(lines), "total_steps": lines[-1]["total_steps"] if lines else 0}
        return row
    s = json.loads((out / f"{name}.json").read_text())
    lines = [json.loads(x) for x in (run / "iterations.jsonl").read_text().splitlines() if x.strip()]
    trained = [r for r in lines if r["trained"] and r["train_steps_per_s"]]
    train_s = sum(r["steps_trained"] / r["train_steps_per_s"] for r in trained)
    row |= {
        "status": s["status"],
        "reason": s["reason"],
        "iterations": s["iterations"],
        "total_steps": s["total_steps"],
        "estimation_steps": s["estimation_steps"],
        "loop_wall_s": s["wall_time_s"],
        "train_s": train_s,
        "train_steps_per_s": s["total_steps"] / train_s if train_s else None,
        "path": s["path"],
        "guaranteed": s["guaranteed_success"],
        "exact": s["exact_success"],
        "policy": s.get("policy"),
        "c4": s["subsystems"].get("c4", {}).get("exact"),
    }
    if not args.keep:
        shutil.rmtree(run, ignore_errors=True)
    return row


def fmt(x, spec: str = ",.0f") -> str:
    return "–" if x is None else format(x, spec)


def median(rows: list[dict], key: str):
    values = [r[key] for r in rows if r.get(key) is not None]
    return statistics.median(values) if values else None


def markdown(rows: list[dict], meta: dict) -> str:
    lines = [
        "# ICRL on the labyrinth: Stable-Baselines3 PPO (`sb3:PPO`) beside vcrl's JAX PPO (`ppo`)",
        "",
        f"`python benchmarks/bench_sb3.py` ({meta['settings']}), {meta['date']}, on {meta['cpu']} "
        f"({meta['cores']} cores, no GPU), vcrl {meta['commit']}.  Each run is its own process, the two trainers "
        "alternating seed by seed; torch on 1 thread.",
        "",
        f"Machine load (1-minute average): {meta['load_start']:.2f} at the start, {meta['load_end']:.2f} at the end, "
        f"at most {meta['load_max']:.2f} in between (one run keeps about one core busy).  Other busy processes at the "
        f"start: {', '.join(meta['busy_start']) or 'none'}; at the end: {', '.join(meta['busy_end']) or 'none'}.",
        "",
        "### Per run",
        "",
        "| trainer | seed | status | iterations | training steps | estimation steps | wall s | train steps/s "
        "| peak RSS MiB | c4 exact | route | exact final success |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        route = "-".join(r.get("path") or []) or "–"
        lines.append(
            f"| {r['trainer']} | {r['seed']} | {r['status']} | {fmt(r.get('iterations'), 'd')} | "
            f"{fmt(r.get('total_steps'))} | {fmt(r.get('estimation_steps'))} | {fmt(r['process_wall_s'], '.1f')} | "
            f"{fmt(r.get('train_steps_per_s'))} | {fmt(r['peak_rss_mib'])} | {fmt(r.get('c4'), '.4f')} | {route} | "
            f"{fmt(r.get('exact'), '.4f')} |"
        )
    lines += [
        "",
        "### Medians",
        "",
        "| trainer | runs | satisfied | training steps | estimation steps | wall s | train steps/s | peak RSS MiB "
        "| exact final success |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for trainer in dict.fromkeys(r["trainer"] for r in rows):
        rs = [r for r in rows if r["trainer"] == trainer]
        sat = sum(r["status"] == "satisfied" for r in rs)
        lines.append(
            f"| {trainer} | {len(rs)} | {sat} | {fmt(median(rs, 'total_steps'))} | "
            f"{fmt(median(rs, 'estimation_steps'))} | {fmt(median(rs, 'process_wall_s'), '.1f')} | "
            f"{fmt(median(rs, 'train_steps_per_s'))} | {fmt(median(rs, 'peak_rss_mib'))} | "
            f"{fmt(median(rs, 'exact'), '.4f')} |"
        )
    failed = [r for r in rows if r["status"] not in ("satisfied",)]
    if failed:
        lines += ["", "Runs that did not end satisfied:", ""]
        lines += [f"- {r['trainer']} seed {r['seed']}: {r['status']} ({r.get('reason', '')})" for r in failed]
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layout", default="labyrinth")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--trainers", nargs="+", default=["ppo", "sb3:PPO"])
    parser.add_argument("--config", help="a --config file for every run (default: the paper's loop settings)")
    parser.add_argument("--timeout", type=float, default=3600.0, help="seconds per run before it is killed")
    parser.add_argument("--out", help="directory for the runs and their logs (default: a temporary one)")
    parser.add_argument("--keep", action="store_true", help="keep the run directories")
    parser.add_argument("--md", help="write the markdown tables here")
    parser.add_argument("--json", help="write the raw rows here")
    args = parser.parse_args()

    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-sb3-"))
    out.mkdir(parents=True, exist_ok=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=REPO)
    dirty = subprocess.run(["git", "status", "--porcelain"], capture_output=True, text=True, cwd=REPO).stdout
    meta = {
        "settings": f"--config {args.config}" if args.config else "paper loop settings: N_train 50k, N_max 500k",
        "date": time.strftime("%Y-%m-%d %H:%M %Z"),
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "commit": (commit.stdout.strip() or "?") + (" with uncommitted changes" if dirty.strip() else ""),
        "load_start": load_average(),
        "busy_start": busy_processes({os.getpid()}),
    }
    sampler = LoadSampler()
    sampler.start()
    rows = []
    for seed in args.seeds:
        for trainer in args.trainers:
            rows.append(run_one(trainer, seed, out, args))
            print(f"bench_sb3: {json.dumps(rows[-1])}", file=sys.stderr, flush=True)
            if args.json:
                Path(args.json).write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    sampler.stop.set()
    meta |= {"load_end": load_average(), "load_max": max(sampler.samples), "busy_end": busy_processes({os.getpid()})}
    text = markdown(rows, meta)
    if args.md:
        Path(args.md).write_text(text)
    if args.json:
        Path(args.json).write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
