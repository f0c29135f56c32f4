"""Task transfer over the example sequence (examples/transfer/sequence.yaml): four labyrinths, six rooms.

With --continuous, the same four labyrinths with a ball in MuJoCo
(examples/transfer/continuous/sequence.yaml): every subsystem trains and is
certified in its room's local model, a labyrinth is satisfied by fresh
end-to-end rollouts of the composed system, and the table shows, before any
step in a labyrinth, the HLM bound from the library's certified bounds
(conditional on the sampled entry distributions) and the paper's prediction
(the library's point estimates along the planned route), against the
two-sided 95% Clopper-Pearson interval of those fresh rollouts.

One `vcrl transfer` process per seed, one after the other (JAX PPO, observation
local, the paper's loop settings).  Per seed and labyrinth: status, subsystems
trained and reused, training steps, the HLM value planned before any step in
that labyrinth, the guaranteed success (Theorem 1, exact for the tabular
model), the exact composite success computed afterwards, and the run's
empirical rate (300 rollouts).  Per seed: the whole process's wall time and
peak RSS.

    python benchmarks/bench_transfer.py                         # seeds 0-4
    python benchmarks/bench_transfer.py --md benchmarks/results/transfer.md
    python benchmarks/bench_transfer.py --continuous --md benchmarks/results/ball-transfer.md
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

from common import REPO, child_env, cpu_model, fmt, git_rev, run_child, table

SEQUENCE = REPO / "examples" / "transfer" / "sequence.yaml"
CONTINUOUS = REPO / "examples" / "transfer" / "continuous" / "sequence.yaml"


def run_seed(seed: int, out: Path, timeout: float | None, sequence: Path = SEQUENCE) -> dict:
    tdir = out / f"seed{seed}"
    cmd = [sys.executable, "-m", "vcrl.cli", "transfer", str(sequence), "--seed", str(seed), "--out", str(tdir)]
    cmd += ["--json", "--no-report"]
    rc, wall, rss = run_child(cmd, out / f"seed{seed}.json", out / f"seed{seed}.log", child_env(), timeout)
    row: dict = {"seed": seed, "exit": rc, "process_wall_s": wall, "peak_rss_mib": rss}
    if rc != 0:
        tail = (out / f"seed{seed}.log").read_text().strip().splitlines()[-3:]
        return row | {"error": " | ".join(tail), "labyrinths": []}
    return row | {"labyrinths": json.loads((out / f"seed{seed}.json").read_text())["labyrinths"]}


def per_labyrinth(rows: list[dict], names: list[str], last: str, cell) -> str:
    """The per-labyrinth table over seeds; its last column is `last`, filled by cell(name, rows of that name)."""
    summary = []
    for k, name in enumerate(names):
        labs = [r["labyrinths"][k] for r in rows if len(r["labyrinths"]) > k]
        steps = [lab["training_steps"] for lab in labs]
        summary.append(
            [
                name,
                f"{sum(lab['status'] == 'satisfied' for lab in labs)} / {len(rows)}",
                f"{statistics.median(len(lab['trained']) for lab in labs):g}",
                f"{statistics.median(len(lab['reused']) for lab in labs):g}",
                f"{fmt(int(statistics.median(steps)))} / {fmt(max(steps))}",
                fmt(min(lab["guaranteed_success"] for lab in labs)),
                cell(name, labs),
            ]
        )
    header = ["labyrinth", "satisfied", "trained (median)", "reused (median)", "training steps: median / max"]
    return "### Per labyrinth (over seeds)\n\n" + table([*header, "guaranteed: min", last], summary)


def sequence_table(rows: list[dict], names: list[str], planned: str) -> str:
    """The whole sequence over seeds: satisfied, training steps, the last labyrinth's 0-step plan, wall, RSS."""
    totals = [sum(lab["training_steps"] for lab in r["labyrinths"]) for r in rows if r["labyrinths"]]
    walls = [r["process_wall_s"] for r in rows]
    rss = [r["peak_rss_mib"] for r in rows]
    last = [r["labyrinths"][-1] for r in rows if r["labyrinths"]]
    done = sum(
        all(lab["status"] == "satisfied" for lab in r["labyrinths"]) and len(r["labyrinths"]) == len(names)
        for r in rows
    )
    zero = sum(lab["training_steps"] == 0 and lab["planned_before_steps"]["value"] >= 0.95 for lab in last)
    overall = [
        ["seeds", ", ".join(str(r["seed"]) for r in rows)],
        ["every labyrinth satisfied", f"{done} / {len(rows)} seeds"],
        [
            "training steps of the sequence: median / max",
            f"{fmt(int(statistics.median(totals)))} / {fmt(max(totals))}" if totals else "-",
        ],
        [
            f"{names[-1] if names else 'last'}: 0 training steps and {planned} ≥ 0.95 before any step",
            f"{zero} / {len(last)} seeds",
        ],
        ["wall time s (whole process): median / max", f"{statistics.median(walls):.1f} / {max(walls):.1f}"],
        ["peak RSS MiB: median / max", f"{statistics.median(rss):.0f} / {max(rss):.0f}"],
    ]
    return "### The sequence\n\n" + table(["quantity", "value"], overall)


def report(rows: list[dict]) -> str:
    per = []
    for r in rows:
        for lab in r["labyrinths"]:
            emp = lab.get("empirical_success") or {}
            per.append(
                [
                    r["seed"],
                    lab["labyrinth"],
                    lab["status"],
                    len(lab["trained"]),
                    len(lab["reused"]),
                    fmt(lab["training_steps"]),
                    fmt(lab["planned_before_steps"]["value"]),
                    fmt(lab["guaranteed_success"]),
                    fmt(lab["exact_success"]),
                    f"{fmt(emp.get('mean'), 3)} [{fmt(emp.get('lower'), 3)}, {fmt(emp.get('upper'), 3)}]",
                    " → ".join(lab["route"]),
                ]
            )
        if not r["labyrinths"]:
            per.append([r["seed"], "-", "error", "-", "-", "-", "-", "-", "-", "-", r.get("error", "")])
    header = ["seed", "labyrinth", "status", "trained", "reused", "training steps", "HLM before any step"]
    header += ["guaranteed", "exact (afterwards)", "empirical (300, 95% CI)", "route"]
    parts = ["### Per seed and labyrinth\n\n" + table(header, per)]
    names = [lab["labyrinth"] for lab in rows[0]["labyrinths"]] if rows and rows[0]["labyrinths"] else []
    parts.append(
        per_labyrinth(
            rows,
            names,
            "guaranteed ≤ exact",
            lambda name, labs: (
                f"{sum(lab['guaranteed_success'] <= lab['exact_success'] + 1e-12 for lab in labs)} / {len(labs)}"
            ),
        )
    )
    parts.append(sequence_table(rows, names, "planned value"))
    return "\n\n".join(parts) + "\n"


def interval(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """The two-sided Clopper-Pearson interval of k successes in n (vcrl's one-sided bounds at 1 - (1 - level) / 2)."""
    from vcrl.verify.estimate import clopper_pearson_lower, clopper_pearson_upper

    side = 1.0 - (1.0 - level) / 2
    return float(clopper_pearson_lower(k, n, side)), float(clopper_pearson_upper(k, n, side))


def report_continuous(rows: list[dict]) -> str:
    per = []
    inside: dict[str, list[bool]] = {}
    for r in rows:
        for lab in r["labyrinths"]:
            e2e, before = lab["end_to_end"] or {}, lab["planned_before_steps"]
            k, n = e2e.get("successes", 0), e2e.get("rollouts", 0)
            lo, hi = interval(k, n) if n else (0.0, 1.0)
            ok = lo <= before["predicted"] <= hi
            if before["value"] > 0:  # the route was planned on library bounds alone
                inside.setdefault(lab["labyrinth"], []).append(ok)
            per.append(
                [
                    r["seed"],
                    lab["labyrinth"],
                    lab["status"],
                    len(lab["trained"]),
                    len(lab["reused"]),
                    fmt(lab["training_steps"]),
                    fmt(lab["estimation_steps"]),
                    fmt(before["value"]),
                    fmt(before["predicted"]),
                    fmt(lab["guaranteed_success"]),
                    f"{k:,}/{n:,} [{fmt(lo)}, {fmt(hi)}]",
                    ("yes" if ok else "no") if before["value"] > 0 else "-",
                    " → ".join(lab["route"]),
                ]
            )
        if not r["labyrinths"]:
            per.append([r["seed"], "-", "error", *["-"] * 9, r.get("error", "")])
    header = ["seed", "labyrinth", "status", "trained", "reused", "training steps", "estimation steps"]
    header += ["HLM bound before any step", "predicted before any step", "guaranteed (end to end)"]
    header += ["fresh end-to-end rollouts (95% CI)", "prediction in CI", "route"]
    parts = ["### Per seed and labyrinth\n\n" + table(header, per)]
    names = [lab["labyrinth"] for lab in rows[0]["labyrinths"]] if rows and rows[0]["labyrinths"] else []
    parts.append(
        per_labyrinth(
            rows,
            names,
            "prediction in CI (planned on library bounds)",
            lambda name, labs: f"{sum(inside[name])} / {len(inside[name])}" if name in inside else "-",
        )
    )
    parts.append(sequence_table(rows, names, "HLM bound"))
    return "\n\n".join(parts) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], help="seeds (default 0-4)")
    ap.add_argument("--out", help="directory for the transfer directories (default: a new temporary one, kept)")
    ap.add_argument("--timeout", type=float, help="seconds per seed before it is killed (default: none)")
    ap.add_argument("--md", metavar="FILE", help="also write the markdown report to FILE")
    ap.add_argument("--json", metavar="FILE", help="write the raw rows as JSON")
    ap.add_argument("--continuous", action="store_true", help="the continuous sequence (a ball in MuJoCo)")
    args = ap.parse_args(argv)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-transfer-"))
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in args.seeds:
        row = run_seed(seed, out, args.timeout, CONTINUOUS if args.continuous else SEQUENCE)
        rows.append(row)
        steps = sum(lab["training_steps"] for lab in row["labyrinths"])
        print(f"seed {seed}: exit {row['exit']}, {steps:,} training steps, {row['process_wall_s']:.1f} s", flush=True)
    common = (
        f"one `vcrl transfer` process per seed, seeds {', '.join(map(str, args.seeds))}; JAX PPO, observation local"
    )
    if args.continuous:
        header = (
            "# Task transfer in the continuous labyrinth: four labyrinths from six rooms, a ball in MuJoCo "
            "(examples/transfer/continuous/sequence.yaml)\n\n"
            f"`python benchmarks/bench_transfer.py --continuous` ({common}; the continuous labyrinth's loop settings: "
            "N_train 50k, N_max 250k, estimator rollouts, confidence 0.95, certify margin 0.01, delta 0.05), "
            f"{time.strftime('%Y-%m-%d')}, on {cpu_model()} ({os.cpu_count()} cores, no GPU), vcrl {git_rev()}. "
            "Every subsystem trains and is certified in its room's local model (vcrl.envs.ball_local), whose success "
            "is at most the labyrinth's from every entry state; a library bound is a final certification with its "
            "alpha, charged to every later run that may use it. 'guaranteed' is the end-to-end Clopper-Pearson bound "
            "on fresh rollouts of the composed system in MuJoCo (the only thing that makes a labyrinth satisfied). "
            "'HLM bound before any step' is planned on the library's certified bounds alone, before the labyrinth's "
            "first training or estimation step; it holds for the sampled entry distributions only. 'predicted' is "
            "the paper's prediction from the library's point estimates along that route; it is compared with the "
            "two-sided 95% interval of the fresh end-to-end rollouts where the route was planned on library bounds "
            "alone. Training steps are PPO environment steps; estimation steps are MuJoCo decisions of rollouts.\n\n"
        )
        text = header + report_continuous(rows)
    else:
        header = (
            "# Task transfer: four labyrinths from six rooms (examples/transfer/sequence.yaml)\n\n"
            f"`python benchmarks/bench_transfer.py` ({common}, N_train 50k, N_max 500k, delta 0.05), "
            f"{time.strftime('%Y-%m-%d')}, on {cpu_model()} ({os.cpu_count()} cores, no GPU), vcrl {git_rev()}. "
            "Exact mode: each guarantee is Theorem 1's bound, exact for the tabular model (float64 policy tables); a "
            "reused subsystem's p_c is its exact success re-verified on the new labyrinth's model (0 environment "
            "steps), which is at least its library bound from the room's local model. 'HLM before any step' is the "
            "value planned with the library alone, before the labyrinth's first training or estimation step; the "
            "empirical check (300 composite rollouts) comes after.\n\n"
        )
        text = header + report(rows)
    print(text)
    if args.md:
        Path(args.md).write_text(text)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    ok = all(r["labyrinths"] and all(lab["status"] == "satisfied" for lab in r["labyrinths"]) for r in rows)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
