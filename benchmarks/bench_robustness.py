"""Ctrl-C at random moments in every command (issue 13): exit statuses, crashes, and resumes that end as the original.

The heavier variant of tests/test_robustness.py's Ctrl-C tests: `--moments`
seeded random moments per command, each a fresh `python -m vcrl` process that
gets one SIGINT.  A moment falls within the command's own duration (measured
once, uninterrupted); for `run`, a third of them while Python starts and the
rest while the loop runs (after the run directory appears), and every
interrupted run is finished with `run --resume` and compared with the
uninterrupted run (summary, iterations, state.json, policies; wall times
aside).  Every Ctrl-C must give exit 130, "vcrl: interrupted" last on stderr,
no traceback and no segmentation fault; a run directory must be left whole
(every file parseable, no temporary file).

    python benchmarks/bench_robustness.py [--moments 30] [--ppo-moments 10] [--out benchmarks/results/robustness.md]

Commands: `run labyrinth --trainer optimal`; `run` of a small PPO run on
tests/data/two-rooms.yaml (interrupted inside JAX's training and compiles);
`verify` of that PPO run (XLA compiles its policies while it loads them: the
moment that used to crash); `report`, `plan labyrinth --json --prism`,
`baseline monolithic` (small PPO, --max-steps 512, a warm JAX compilation
cache) and `env export-mdp labyrinth --prism`.
"""

from __future__ import annotations

import argparse
import os
import platform
import random
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

from common import PAPER_LOOP, REPO, cpu_model

sys.path.insert(0, str(REPO / "tests"))

from test_icrl_common import TWO_ROOMS, cli_env, main_inprocess, write_yaml
from test_robustness import (
    EARLIEST,
    PPO,
    VCRL,
    check_interrupted_command,
    interrupt,
    interrupted_run,
    same_run,
    unparseable,
)

PPO_LOOP = {"n_train": 256, "n_max": 512, "budget": 1024, "rollouts": 20, "estimate_rollouts": 20}


def timed(args: list, env: dict) -> float:
    t0 = time.monotonic()
    r = subprocess.run([*VCRL, *map(str, args)], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, args))} failed: {r.stderr[-500:]}")
    return time.monotonic() - t0


class Row:
    def __init__(self, command: str):
        self.command, self.moments, self.ended_before, self.too_late = command, 0, 0, 0
        self.exits: Counter = Counter()
        self.problems: list[str] = []
        self.resumed = self.matched = 0

    def add(self, cut, problems: list[str]) -> None:
        self.moments += 1
        if cut.running and cut.too_late:
            self.too_late += 1
        elif cut.running:
            self.exits[cut.returncode] += 1
        else:
            self.ended_before += 1
        self.problems += problems

    def cells(self) -> list[str]:
        interrupted = sum(self.exits.values())
        exits = ", ".join(f"{k}: {v}" for k, v in sorted(self.exits.items())) or "-"
        crashes = sum(v for k, v in self.exits.items() if k in (-11, 139))
        resumes = f"{self.matched} / {self.resumed}" if self.resumed else "-"
        return [
            f"`{self.command}`",
            str(self.moments),
            str(interrupted),
            exits,
            str(crashes),
            str(self.ended_before),
            str(self.too_late),
            resumes,
            str(len(self.problems)),
        ]


def run_rows(args, tmp: Path, env: dict, rows: list[Row]) -> None:
    """`run` of the labyrinth (oracle) and of the small PPO run, interrupted and resumed."""
    lab_ref = tmp / "lab-ref"
    rc, _, err = main_inprocess("run", "labyrinth", "--trainer", "optimal", "--out", lab_ref, "--no-report")
    assert rc == 0, err
    rng = random.Random("bench run labyrinth")
    row = Row("run labyrinth --trainer optimal")
    t_start = timed(["run", "labyrinth", "--trainer", "optimal", "--out", tmp / "lab-timed", "--no-report"], env)
    for k in range(args.moments):
        phase = "start" if k % 3 == 0 else "loop"
        when = rng.uniform(EARLIEST, 0.9 * t_start) if phase == "start" else rng.uniform(0.0, 0.8)
        cut, problems, matched = interrupted_run(lab_ref, tmp / f"lab-{k}", phase, when, env)
        row.add(cut, [f"{phase} + {when:.2f} s: {p}" for p in problems])
        row.resumed += 1
        row.matched += matched
        shutil.rmtree(tmp / f"lab-{k}", ignore_errors=True)
    rows.append(row)

    if args.ppo_moments:
        cfg = write_yaml(tmp / "ppo.yaml", {"ppo": PPO, "loop": {**PPO_LOOP, **PAPER_LOOP}})
        base = ["run", TWO_ROOMS, "--config", cfg, "--no-report", "--json"]
        ppo_ref = tmp / "ppo-ref"
        t_ppo = timed([*base, "--out", ppo_ref], env)
        row = Row("run two-rooms (PPO)")
        rng = random.Random("bench run ppo")
        for k in range(args.ppo_moments):
            out = tmp / f"ppo-{k}"
            cut = interrupt([*base, "--out", out], rng.uniform(EARLIEST, 0.9 * t_ppo), env)
            problems = cut.problems() + (unparseable(out) if out.exists() else [])
            resume = ["run", "--resume", out, "--no-report", "--json"]
            again = resume if (out / "config.yaml").exists() else [*base, "--out", out]
            done = subprocess.run([*VCRL, *map(str, again)], cwd=REPO, env=env, capture_output=True, text=True)
            row.resumed += 1
            differs = (
                same_run(ppo_ref, out) if done.returncode == 0 else f"exit {done.returncode}: {done.stderr[-200:]}"
            )
            row.matched += differs is None
            row.add(cut, problems + ([f"finished run: {differs}"] if differs else []))
            shutil.rmtree(out, ignore_errors=True)
        rows.append(row)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--moments", type=int, default=30, help="Ctrl-C moments per command")
    ap.add_argument("--ppo-moments", type=int, default=10, help="moments for the PPO `run` (0: skip it)")
    ap.add_argument("--out", type=Path, help="also write the table (Markdown) to this file")
    args = ap.parse_args()

    t0 = time.monotonic()
    tmp = Path(tempfile.mkdtemp(prefix="vcrl-bench-robustness-"))
    cache = tmp / "jax-cache"
    env = cli_env()
    jax_env = cli_env(
        {
            "JAX_COMPILATION_CACHE_DIR": str(cache),
            "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
            "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
        }
    )
    rows: list[Row] = []
    try:
        run_rows(args, tmp, env, rows)
        # the runs the other commands read: a small PPO run (verify) and an oracle run (report)
        cfg = write_yaml(tmp / "small-ppo.yaml", {"ppo": PPO, "loop": {**PPO_LOOP, "budget": 512}})
        rc, _, err = main_inprocess("run", TWO_ROOMS, "--config", cfg, "--out", tmp / "ppo-run", "--no-report")
        assert rc == 0, err
        rc, _, err = main_inprocess("run", TWO_ROOMS, "--trainer", "optimal", "--out", tmp / "exact-run")
        assert rc == 0, err
        mono = write_yaml(tmp / "mono.yaml", {"ppo": PPO, "loop": {"n_train": 128}})
        commands = {
            "verify": (["verify", tmp / "ppo-run", "--json"], env, tmp / "ppo-run"),
            "report": (["report", tmp / "exact-run"], env, tmp / "exact-run"),
            "plan": (["plan", "labyrinth", "--json", "--prism", tmp / "plan.prism"], env, None),
            "baseline monolithic": (
                ["baseline", "monolithic", TWO_ROOMS, "--max-steps", "512", "--config", mono, "--json"],
                jax_env,
                None,
            ),
            "env export-mdp": (
                ["env", "export-mdp", "labyrinth", "--json", "--prism", tmp / "labyrinth.prism"],
                env,
                None,
            ),
        }
        for name, (cmd, cmd_env, watch) in commands.items():
            timed(cmd, cmd_env)  # warms the JAX cache of the baseline, and the OS's file cache
            duration = timed(cmd, cmd_env)
            rng = random.Random(f"bench {name}")
            row = Row(name)
            moments = [rng.uniform(EARLIEST, max(EARLIEST, 0.95 * duration)) for _ in range(args.moments)]
            for cut, problems in check_interrupted_command(name.split()[0], cmd, moments, cmd_env, watch):
                row.add(cut, problems)
            rows.append(row)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    wall = time.monotonic() - t0

    header = [
        "command",
        "moments",
        "interrupted",
        "exit statuses of the interrupted",
        "segfaults",
        "ended before the signal",
        "signal as it exited (exit 0, all output)",
        "resumes equal to the uninterrupted run",
        "problems",
    ]
    lines = [
        f"Ctrl-C at seeded random moments, `python benchmarks/bench_robustness.py --moments {args.moments} "
        f"--ppo-moments {args.ppo_moments}` ({cpu_model()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"{time.strftime('%Y-%m-%d')}; {wall / 60:.1f} min).",
        "",
        "Each moment is one `python -m vcrl` process and one SIGINT. *Interrupted*: still running when the signal "
        "was sent and not yet at its very end (the others had ended and are not judged); *as it exited*: the "
        "signal came after the command's work, as the process exited 0 with all of its output. A problem is any "
        "other exit status than 130, a traceback or "
        "crash on stderr, a last stderr line other than `vcrl: interrupted`, a run directory left with an "
        "unparseable or temporary file, or a finished run that differs from the uninterrupted one.",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|",
        *("| " + " | ".join(r.cells()) + " |" for r in rows),
    ]
    problems = [f"{r.command}: {p}" for r in rows for p in r.problems]
    if problems:
        lines += ["", "Problems:", "", *(f"- {p}" for p in problems)]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
