"""Regenerate the README's numbers, figures and command reference from their sources.

One source of truth each: the benchmark tables committed under
`benchmarks/results/`, the seed-0 run records in
`benchmarks/results/labyrinth-seed0/` (written by `bench_icrl.py --keep`),
and the CLI's own parser.  The README holds generated blocks between

    <!-- generated: NAME (scripts/readme.py) -->
    ...
    <!-- end: NAME -->

and nothing else in it is touched.  `tests/test_readme.py` renders every
block again and fails when the README differs (drift), and checks that the
figures were drawn from the committed records.

    python scripts/readme.py            # rewrite README.md and docs/img/*.png
    python scripts/readme.py --check    # exit 1 if README.md is not current (what the test does)
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"
RESULTS = REPO / "benchmarks" / "results"
SEED0 = RESULTS / "labyrinth-seed0"
FIGURES = {
    "success": REPO / "docs" / "img" / "labyrinth-success.png",
    "route": REPO / "docs" / "img" / "labyrinth-route.png",
}
SOURCE_KEY = "vcrl-source-sha256"  # PNG text chunk: the sha256 of the records a figure was drawn from
BLOCK = re.compile(
    r"<!-- generated: (?P<name>[\w-]+) \(scripts/readme.py\) -->\n(?P<body>.*?)<!-- end: (?P=name) -->", re.S
)


# ---------------------------------------------------------------- reading the results


def md_tables(path: Path) -> list[list[dict[str, str]]]:
    """Every markdown table of a results file, as rows of {header: cell}."""
    return md_tables_text(path.read_text())


def md_tables_text(text: str) -> list[list[dict[str, str]]]:
    """Every markdown table of a piece of a results file, as rows of {header: cell}."""
    tables, current, header = [], [], None
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if header is None:
                header = cells
            elif not all(set(c) <= set("-: ") for c in cells):
                current.append(dict(zip(header, cells, strict=True)))
        elif header is not None:
            tables.append(current)
            current, header = [], None
    return tables


def number(cell: str) -> float:
    return float(re.sub(r"[^\d.\-]", "", cell.split()[0].replace(",", "")))


def quantity(table: list[dict[str, str]], name: str) -> str:
    return next(r["value"] for r in table if r["quantity"] == name)


def seed0_records() -> tuple[dict, list[dict], dict]:
    import yaml

    config = yaml.safe_load((SEED0 / "config.yaml").read_text())
    history = [json.loads(x) for x in (SEED0 / "iterations.jsonl").read_text().splitlines() if x.strip()]
    summary = json.loads((SEED0 / "summary.json").read_text())
    return config, history, summary


def records_digest() -> str:
    h = hashlib.sha256()
    for name in ("config.yaml", "iterations.jsonl", "summary.json"):
        h.update((SEED0 / name).read_bytes())
    return h.hexdigest()


# ---------------------------------------------------------------- the blocks


def block_labyrinth() -> str:
    """What `vcrl run labyrinth` does over seeds 0-9 (icrl-10-seeds.md), against Algorithm 1 (schedule.md) and
    the monolithic baseline (icrl-10-seeds.md's seeds 0-4; the 30M-step runs in monolithic.md)."""
    tables = md_tables(RESULTS / "icrl-10-seeds.md")
    per_seed, summary = tables[:2]
    n = len(per_seed)
    satisfied = sum(r["status"] == "satisfied" for r in per_seed)
    first = sorted({r["first plan"] for r in per_seed})
    final = sorted({r["final route"] for r in per_seed})
    sigma = number(per_seed[0]["c4 exact / σ*"].split("/")[1])
    steps_med, steps_max = quantity(summary, "training steps: median / max").split(" / ")
    est_med = quantity(summary, "estimation steps: median")
    cold = quantity(summary, "wall time s (whole process): median / max").split(" / ")[0]
    warm = quantity(summary, "wall time s, warm compilation cache (whole process): median / max").split(" / ")[0]
    paper = next(r for r in md_tables(RESULTS / "schedule.md")[1] if r["schedule"] == "paper")
    versus = next(t for t in tables if t and "method" in t[0])
    icrl, mono = versus[0], versus[1]
    mono_bound = re.search(r"monolithic bound of ([\d,]+) steps", (RESULTS / "icrl-10-seeds.md").read_text())
    return (
        f"On the built-in labyrinth with the paper's PPO settings and the default schedule (`adaptive`), the first "
        f"plan takes the {'/'.join(first)} route c1, c3, c8, c10, c11 on every seed: c4, the lava room of the "
        f"left route, has sigma* = {sigma:.4f}, which leaves no headroom for the 0.984 that route would ask of it.  "
        f"Over seeds 0-{n - 1} on a 2-core CPU: {satisfied} of {n} satisfied, all on the {'/'.join(final)} route, "
        f"median {steps_med} training steps (max {steps_max}) and {est_med} estimation steps, median {warm} s wall "
        f"time for the whole process with a warm compilation cache ({cold} s cold; `benchmarks/bench_icrl.py "
        f"--warm`, table in `benchmarks/results/icrl-10-seeds.md`).  Algorithm 1 as published (`loop.schedule: "
        f"paper`) behaves as the paper describes: it plans the left route first, PPO gets c4 to 0.93 at best, c4 is "
        f"capped after N_max = 500k steps, and the refinement moves to the right route; that costs median "
        f"{paper['training steps: median']} training steps (max {paper['max']}; `benchmarks/results/schedule.md`).  "
        f"The monolithic PPO baseline (`vcrl baseline monolithic labyrinth`, 1600-step episodes, bounded at "
        f"{mono_bound.group(1) if mono_bound else '?'} steps, failures counted at the bound) satisfies "
        f"{mono['satisfied'].replace(' ', '')} of seeds 0-4 with median {mono['training steps: median']} steps; "
        f"ICRL satisfies {icrl['satisfied'].replace(' ', '')} with median {icrl['training steps: median']} "
        f"({icrl['ICRL / monolithic']}x monolithic's).  Given 30M steps, monolithic's two failing seeds stay "
        f"below 0.95 (`benchmarks/results/monolithic.md`).\n"
    )


def block_figure() -> str:
    """The hero figure's caption: what the committed seed-0 run shows."""
    _, history, summary = seed0_records()
    cap = next((r for r in history if r["subsystems"]["c4"]["capped"]), None)
    return (
        f"![task success over training](docs/img/labyrinth-success.png)\n\n"
        f"*Seed 0 (`benchmarks/results/labyrinth-seed0/`, drawn by `scripts/readme.py`): "
        f"{summary['status']} after {summary['iterations']} iterations and {summary['total_steps']:,} training steps, "
        f"guaranteed {summary['guaranteed_success']:.4f}, exact {summary['exact_success']:.4f}"
        + (
            f"; c4 capped at iteration {cap['iteration']} with exact {cap['subsystems']['c4']['exact']:.4f}"
            if cap
            else ""
        )
        + ".*\n"
    )


def block_estimators() -> str:
    rows = md_tables(RESULTS / "estimators.md")[1]
    by = {r["mode"]: r for r in rows}
    ex, ro = by["exact"], by["rollouts"]
    return (
        f"On the labyrinth over seeds 0-9 (`benchmarks/results/estimators.md`, Algorithm 1's schedule) both "
        f"estimators end satisfied "
        f"({ex['satisfied']} exact, {ro['satisfied']} rollouts), with median {ro['median training']} training "
        f"steps in rollouts mode (exact: {ex['median training']}) and a median {ro['median certification']} "
        f"certification rollout steps; every certified bound lay below the exact value "
        f"({ro['self-check violations']} violated).\n"
    )


def block_certificate() -> str:
    rows = md_tables(RESULTS / "certificate.md")[0]
    false = next(r for r in rows if "all false certificates" in r["quantity"])
    old = next(r for r in rows if r["quantity"].startswith("negative control"))
    pos = next(r for r in rows if r["quantity"].startswith("positive control"))
    return (
        f"Tested by coverage (`tests/test_certificate.py`, and `benchmarks/bench_certificate.py` for the table in "
        f"`benchmarks/results/certificate.md`): whole runs with a fixed policy whose requirement is 1e-9 above its "
        f"true success, so that every `satisfied` is false.  Over {false['runs'].split('/')[1].strip()} runs "
        f"{false['rate']} of them ended `satisfied` ({false['95% interval']}, allowed 0.05); the old rule of "
        f"stopping at the first bound above 1 - delta, the negative control, did so in {old['rate']}; the "
        f"positive control (requirement 0.05 below) was satisfied in {pos['runs'].replace(' ', '')}.\n"
    )


def block_fourrooms() -> str:
    """ICRL on MiniGrid's FourRooms over ICRL seeds, from fourrooms.md."""
    per_seed, summary = md_tables(RESULTS / "fourrooms.md")[:2]
    ok = sum(r["goal"] == "yes" for r in per_seed)
    routes = quantity(summary, "routes")
    steps_med, steps_max = quantity(summary, "training steps: median / max").split(" / ")
    wall_med = quantity(summary, "wall time s (whole process): median / max").split(" / ")[0]
    return (
        f"Over ICRL seeds {per_seed[0]['seed']}-{per_seed[-1]['seed']} with vcrl's JAX PPO "
        f"(`benchmarks/results/fourrooms.md`): {ok} of {len(per_seed)} satisfied with exact verification and "
        f"exact >= guaranteed, median {steps_med} training steps (max {steps_max}), median {wall_med} s for the "
        f"whole process; routes: {routes}.\n"
    )


def block_dynamic() -> str:
    """ICRL on MiniGrid Dynamic Obstacles (a statistical system) over ICRL seeds, from dynamic-obstacles.md."""
    per_seed, summary = md_tables(RESULTS / "dynamic-obstacles.md")[:2]
    ok = quantity(summary, "satisfied")
    steps_med, steps_max = quantity(summary, "training steps: median / max").split(" / ")
    wall_med = quantity(summary, "wall time s (whole process): median / max").split(" / ")[0]
    held = quantity(summary, "replayed success ≥ guaranteed (satisfied seeds)")
    certs = ", ".join(r["guaranteed (end to end)"].split(" (")[0] for r in per_seed if r["status"] == "satisfied")
    return (
        f"Over ICRL seeds {per_seed[0]['seed']}-{per_seed[-1]['seed']} with `sb3:PPO` "
        f"(`benchmarks/results/dynamic-obstacles.md`): {ok.replace(' ', '')} satisfied, end-to-end certificates "
        f"{certs or '-'} at confidence 0.95 against the required 0.75, median {steps_med} training steps "
        f"(max {steps_max}), median {wall_med} s for the whole process; a replay of the final policies written "
        f"directly on MiniGrid met the certified value on {held.replace(' ', '')} seeds.\n"
    )


def block_transfer() -> str:
    """Task transfer over the example sequence and seeds, from transfer.md."""
    per_lab, overall = md_tables(RESULTS / "transfer.md")[1:3]
    rows = "\n".join(
        f"| {r['labyrinth']} | {r['satisfied'].replace(' ', '')} | {r['trained (median)']} | {r['reused (median)']} | "
        f"{r['training steps: median / max']} | {r['guaranteed: min']} |"
        for r in per_lab
    )
    seeds = quantity(overall, "seeds")
    total = quantity(overall, "training steps of the sequence: median / max")
    wall = quantity(overall, "wall time s (whole process): median / max").split(" / ")[0]
    cpu = re.search(r", on (.+?) \(\d+ cores", (RESULTS / "transfer.md").read_text())
    return (
        f"Over seeds {seeds} (`benchmarks/results/transfer.md`; median {total.split(' / ')[0]} training steps for "
        f"the whole sequence, max {total.split(' / ')[1]}, median {wall} s per sequence on "
        f"{cpu.group(1) if cpu else 'the benchmark machine'}, 2 cores):\n\n"
        "| labyrinth | satisfied | trained | reused | training steps: median / max | guaranteed: min |\n"
        "|---|---:|---:|---:|---:|---:|\n" + rows + "\n"
    )


def block_transfer_coverage() -> str:
    """The coverage table of statistical transfer, from transfer-coverage.md."""
    rows = md_tables(RESULTS / "transfer-coverage.md")[0]
    lines = [
        "| second labyrinth | 1 - delta | satisfied | rate [95% CI] |",
        "|---|---:|---:|---|",
    ]
    lines += [f"| {r['second labyrinth']} | {r['1 - delta']} | {r['satisfied']} | {r['rate [95% CI]']} |" for r in rows]
    return "\n".join(lines) + "\n"


def block_startup() -> str:
    """Cold against warm start with the compilation cache, from startup.md."""
    rows = {r["quantity"]: r for r in md_tables(RESULTS / "startup.md")[0]}
    whole, first = rows["whole process, s (median)"], rows["first iteration, s (median)"]
    cpu = re.search(r", on (.+?) \(\d+ cores", (RESULTS / "startup.md").read_text())
    return (
        f"  `vcrl run labyrinth` under Algorithm 1's schedule on {cpu.group(1) if cpu else 'the benchmark machine'} "
        f"(`benchmarks/results/startup.md`): {whole['cold']} s cold, {whole['warm']} s warm for the whole process "
        f"(first iteration {first['cold']} s against {first['warm']} s); the rest is training.\n"
    )


def block_ball() -> str:
    """ICRL on the continuous labyrinth over seeds, from ball-icrl.md (and the training paths, ball-paths.md)."""
    text = (RESULTS / "ball-icrl.md").read_text()
    rows = md_tables(RESULTS / "ball-icrl.md")[0]
    cpu = re.search(r";\s+([^;\n]+?), 2 cores", text)
    ok = re.search(r"\*\*Satisfied: (\d+/\d+)\.\*\*", text)
    med = re.search(r"training steps ([\d,]+),\s+wall (\d+) s", text)
    lines = [
        f"`benchmarks/results/ball-icrl.md` ({cpu.group(1) if cpu else 'the benchmark machine'}, 2 cores, "
        f"compilation cache off): satisfied on {ok.group(1) if ok else '?'} seeds; medians "
        f"{med.group(1) if med else '?'} training steps and {med.group(2) if med else '?'} s for the whole process "
        "(the paper: 450k steps, 60 minutes on a GPU laptop).",
        "",
        "| seed | status | training steps | end to end (certificate) | HLM bound (conditional) | empirical | wall (s) |",
        "|---:|---|---:|---:|---:|---:|---:|",
    ]
    lines += [
        f"| {r['seed']} | {r['status']} | {r['training steps']} | {r['end to end']} ({r['e2e counts']}) | "
        f"{r['HLM (cond.)']} | {r['empirical']} | {r['wall (s)']} |"
        for r in rows
    ]
    cov = RESULTS / "ball-coverage.md"
    if cov.exists():
        truth = re.search(r"fresh rollouts: \*\*([\d.]+)\*\*", cov.read_text())
        lines += [
            "",
            "Coverage of the per-subsystem bound (`benchmarks/results/ball-coverage.md`: c0 with a short T_c, "
            f"true success {truth.group(1) if truth else '?'} from 40,960 rollouts):",
            "",
        ]
        lines += [ln for ln in cov.read_text().splitlines() if ln.startswith("|")]
    mono = RESULTS / "ball-monolithic.md"
    if mono.exists():
        lines += ["", "The monolithic baseline (`benchmarks/results/ball-monolithic.md`):", ""]
        lines += [ln for ln in mono.read_text().splitlines() if ln.startswith("|")]
    paths = RESULTS / "ball-paths.md"
    if paths.exists():
        lines += ["", "Training paths, side by side (`benchmarks/results/ball-paths.md`):", ""]
        lines += [ln for ln in paths.read_text().splitlines() if ln.startswith("|")][:12]
    return "\n".join(lines) + "\n"


def block_ball_transfer() -> str:
    """Task transfer in the continuous labyrinth over seeds, from ball-transfer.md."""
    path = RESULTS / "ball-transfer.md"
    per_lab, overall = md_tables(path)[1:3]
    rows = "\n".join(
        f"| {r['labyrinth']} | {r['satisfied'].replace(' ', '')} | {r['trained (median)']} | {r['reused (median)']} | "
        f"{r['training steps: median / max']} | {r['guaranteed: min']} | "
        f"{r['prediction in CI (planned on library bounds)']} |"
        for r in per_lab
    )
    seeds = quantity(overall, "seeds")
    total = quantity(overall, "training steps of the sequence: median / max")
    wall = quantity(overall, "wall time s (whole process): median / max").split(" / ")[0]
    cpu = re.search(r", on (.+?) \(\d+ cores", path.read_text())
    return (
        f"Over seeds {seeds} (`benchmarks/results/ball-transfer.md`; median {total.split(' / ')[0]} training steps "
        f"for the whole sequence, max {total.split(' / ')[1]}, median {wall} s per sequence on "
        f"{cpu.group(1) if cpu else 'the benchmark machine'}, 2 cores; 'guaranteed' is the end-to-end bound at "
        "confidence 0.95, 'prediction in CI' counts the seeds whose prediction before any step lies in the two-sided "
        "95% interval of the fresh end-to-end rollouts, where the route was planned on library bounds alone):\n\n"
        "| labyrinth | satisfied | trained | reused | training steps: median / max | guaranteed: min | "
        "prediction in CI |\n"
        "|---|---:|---:|---:|---:|---:|---:|\n" + rows + "\n"
    )


def block_schedule() -> str:
    """The schedules side by side on the labyrinth, from schedule.md."""
    path = RESULTS / "schedule.md"
    rows = md_tables(path)[1]
    cpu = re.search(r", on (.+?) \(\d+ cores", path.read_text())
    seeds = re.search(r"seeds ([\d, ]+);", path.read_text())
    lines = [
        f"Seeds {seeds.group(1) if seeds else '?'} on {cpu.group(1) if cpu else 'the benchmark machine'} "
        "(`benchmarks/results/schedule.md`, the paper's loop settings otherwise, compilation cache off):",
        "",
        "| schedule | satisfied | training steps: median / max | wall s: median | final routes |",
        "|---|---:|---:|---:|---|",
    ]
    lines += [
        f"| {r['schedule']} | {r['satisfied'].replace(' ', '')} | {r['training steps: median']} / {r['max']} | "
        f"{r['wall s: median']} | {r['final routes']} |"
        for r in rows
    ]
    return "\n".join(lines) + "\n"


def _sections(path: Path) -> list[tuple[str, str]]:
    """A results file's `## NAME` sections: (name, text)."""
    parts = re.split(r"^## (\S+)\n", path.read_text(), flags=re.M)
    return list(zip(parts[1::2], parts[2::2], strict=True))


def block_suite() -> str:
    """The schedule suite (examples/suite), paper against the default, and the optimism screening."""
    path = RESULTS / "schedule-suite.md"
    cpu = re.search(r", on (.+?) \(\d+ cores", path.read_text())
    seeds = re.search(r"seeds ([\d, ]+);", path.read_text())
    lines = [
        f"The suite layouts (`examples/suite/`), seeds {seeds.group(1) if seeds else '?'} on "
        f"{cpu.group(1) if cpu else 'the benchmark machine'} (`benchmarks/results/schedule-suite.md`):",
        "",
        "| layout | schedule | satisfied | training steps: median / max | estimation steps: median | "
        "interactions: median | wall s: median | final routes |",
        "|---|---|---:|---:|---:|---:|---:|---|",
    ]
    for name, text in _sections(path):
        for r in md_tables_text(text)[1]:
            lines.append(
                f"| {name} | {r['schedule']} | {r['satisfied'].replace(' ', '')} | {r['training steps: median']} / "
                f"{r['max']} | {r['estimation steps: median']} | {r['interactions (sum): median']} | "
                f"{r['wall s: median']} | {r['final routes']} |"
            )
    path = RESULTS / "schedule-optimism.md"
    seeds = re.search(r"seeds ([\d, ]+);", path.read_text())
    by = {r["schedule"]: r for r in md_tables(path)[1]}
    opt, ada = by["optimism"], by["adaptive"]
    lines += [
        "",
        f"On the labyrinth (`benchmarks/results/schedule-optimism.md`, seeds {seeds.group(1) if seeds else '?'}, "
        f"side by side): `optimism` median {opt['training steps: median']} training steps (max {opt['max']}), "
        f"`adaptive` {ada['training steps: median']} (max {ada['max']}).",
    ]
    return "\n".join(lines) + "\n"


def block_c4() -> str:
    """The c4 learner study, from c4-learner.md."""
    path = RESULTS / "c4-learner.md"
    rows = md_tables(path)[0]
    head = list(rows[0])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r[h] for h in head) + " |" for r in rows]
    text = path.read_text()
    notes = [m.group(0) for m in re.finditer(r"^(For scale|Where sigma\* comes from): .*$", text, flags=re.M)]
    return "\n".join(lines) + "".join("\n\n" + n for n in notes) + "\n"


def _machine(path: Path) -> str:
    cpu = re.search(r", on (.+?) \(\d+ cores", path.read_text())
    return cpu.group(1) if cpu else "the benchmark machine"


def _repeats(path: Path) -> str:
    found = re.search(r"Medians over (\d+) repeats", path.read_text())
    return found.group(1) if found else "?"


def block_executors() -> str:
    """Executors x batch size on the grid, the memory line and the extrapolation, from executors.md."""
    path = RESULTS / "executors.md"
    text = path.read_text()
    main, extra = md_tables(path)[:2]
    cols = ["executor:K", "steps", "iterations", "loop s", "speed-up", "start s", "task s", "overhead ms"]
    cols += ["identical", "driver RSS MiB", "worker RSS MiB"]
    layout = re.search(r"on `([^`]+)` \(seed", text)
    lines = [
        f"On `{layout.group(1) if layout else '?'}`, {_machine(path)}, medians of {_repeats(path)} "
        "runs (`benchmarks/results/executors.md`; "
        "*loop s* is the run itself, *start s* the executor's start, *task s* one training in its worker, "
        "*overhead ms* a batch's wall time less its tasks' own):",
        "",
        "| " + " | ".join(cols) + " |",
        "|" + "---|" * len(cols),
    ]
    lines += ["| " + " | ".join(r[c] for c in cols) + " |" for r in main]
    kib = re.search(r"Adam state ([\d.]+) KiB; the whole policy state, with its ([\d.]+) KiB", text)
    memory = (
        f"Memory per subsystem: {float(kib.group(1)):,.0f} KiB of network parameters and Adam state; the whole "
        f"policy state, its environments' states included, is {float(kib.group(2)):,.0f} KiB, and crosses the "
        "wire once each way per task."
        if kib
        else ""
    )
    measured = re.search(r"Measured here: (.+?); the sequential", text)
    lines += ["", memory, ""]
    lines += [
        "Extrapolated on paper to M machines with K = M (measured "
        + (measured.group(1) if measured else "D, T, O")
        + "; an iteration costs D + T + O):",
        "",
        "| " + " | ".join(extra[0]) + " |",
        "|" + "---|" * len(extra[0]),
    ]
    lines += ["| " + " | ".join(r.values()) + " |" for r in extra]
    return "\n".join(lines) + "\n"


def block_batch() -> str:
    """The batch size K against steps and wall time, on the labyrinth and the suite's parallel layout."""
    lines = [
        "| layout | executor:K | steps | iterations | loop s | speed-up | identical |",
        "|---|---|---:|---:|---:|---:|---|",
    ]
    for name in ("labyrinth", "parallel"):
        path = RESULTS / f"batch-{name}.md"
        for r in md_tables(path)[0]:
            row = [name, r["executor:K"], r["steps"], r["iterations"], r["loop s"], r["speed-up"], r["identical"]]
            lines.append("| " + " | ".join(row) + " |")
    return (
        f"Seed 0, medians of {_repeats(RESULTS / 'batch-labyrinth.md')} runs, on {_machine(RESULTS / 'batch-labyrinth.md')} "
        "(`benchmarks/results/batch-*.md`, "
        "`bench_executors.py --layout labyrinth` and `--layout examples/suite/parallel.yaml`):\n\n"
        + "\n".join(lines)
        + "\n"
    )


def block_scale() -> str:
    """Synthesis plus planning per iteration at 1,000 and 10,000 subsystems, from scale.md."""
    path = RESULTS / "scale.md"
    cols = ["instance", "subsystems", "schedule", "decompose s", "plan s", "per iteration s", "goal", "proven"]
    lines = [
        f"Per ICRL iteration, besides training and estimation, on {_machine(path)} (`benchmarks/results/scale.md`, "
        "medians):",
        "",
        "| " + " | ".join(cols) + " |",
        "|" + "---|" * len(cols),
    ]
    lines += ["| " + " | ".join(r[c] for c in cols) + " |" for r in md_tables(path)[0]]
    return "\n".join(lines) + "\n"


def block_sb3() -> str:
    """SB3's PPO beside vcrl's JAX PPO on the labyrinth, from sb3-icrl.md."""
    per_run, medians = md_tables(RESULTS / "sb3-icrl.md")[:2]
    by = {r["trainer"]: r for r in medians}
    sb3, jax = by["sb3:PPO"], by["ppo"]
    ok = [r["seed"] for r in per_run if r["trainer"] == "sb3:PPO" and r["status"] == "satisfied"]
    bad = [f"{r['seed']} ({r['status']})" for r in per_run if r["trainer"] == "sb3:PPO" and r["status"] != "satisfied"]
    ratio = number(jax["train steps/s"]) / number(sb3["train steps/s"])
    return (
        f"On the labyrinth with the paper's settings and Algorithm 1's schedule (`benchmarks/results/sb3-icrl.md`, "
        f"side by side in one run) "
        f"SB3's PPO trained {ratio:.1f}x slower than vcrl's JAX PPO ({sb3['train steps/s']} against "
        f"{jax['train steps/s']} steps/s, medians) and ended satisfied on {sb3['satisfied']} of {sb3['runs']} seeds "
        f"({', '.join(ok)})" + (f"; not on seed {', '.join(bad)}" if bad else "") + ". " + _sb3_intel()
    )


def _sb3_intel() -> str:
    """The rerun on another CPU model, from sb3-icrl-intel.md."""
    runs = [r for r in md_tables(RESULTS / "sb3-icrl-intel.md")[0] if r["trainer"] == "sb3:PPO"]
    done = ", ".join(f"seed {r['seed']} {r['status']} ({r['training steps']} steps)" for r in runs)
    return (
        f"Rerun on an Intel Xeon (`benchmarks/results/sb3-icrl-intel.md`): {done}; one seed's outcome depends on "
        "the CPU model's float path.\n"
    )


#: an example for every command and flag of the CLI; the reference block fails to render without one
EXAMPLES: dict[tuple[str, str], str] = {
    ("run", "layout"): "vcrl run examples/frozenlake.yaml",
    ("run", "--seed"): "vcrl run labyrinth --seed 3",
    ("run", "--out"): "vcrl run labyrinth --out runs/s3",
    ("run", "--delta"): "vcrl run examples/two-rooms.yaml --delta 0.1",
    ("run", "--config"): "vcrl run labyrinth --config runs/s3/config.yaml",
    ("run", "--trainer"): "vcrl run labyrinth --trainer optimal",
    ("run", "--observation"): "vcrl run labyrinth --observation xyd",
    ("run", "--tile-size"): "vcrl run labyrinth-pixels --tile-size 8",
    ("run", "--batch"): "vcrl run examples/grid/grid-5.yaml --batch 2",
    ("run", "--executor"): "vcrl run examples/grid/grid-5.yaml --batch 2 --executor process",
    ("run", "--workers"): "vcrl run labyrinth --batch 4 --executor process --workers 4",
    ("run", "--address"): "vcrl run labyrinth --batch 8 --executor ray --address head-node:6379",
    ("run", "--resume"): "vcrl run --resume runs/s3",
    ("run", "--json"): "vcrl run labyrinth --json > summary.json",
    ("run", "--no-report"): "vcrl run labyrinth --no-report",
    ("verify", "dir"): "vcrl verify runs/s3",
    ("verify", "--rollouts"): "vcrl verify runs/s3 --rollouts 1000",
    ("verify", "--seed"): "vcrl verify runs/s3 --rollouts 1000 --seed 1",
    ("verify", "--json"): "vcrl verify runs/s3 --json",
    ("verify", "--prism"): "vcrl verify runs/s3 --prism certified.prism",
    ("verify", "--parametric"): "vcrl verify runs/s3 --prism open.prism --parametric",
    ("report", "dir"): "vcrl report runs/s3",
    ("report", "--prism"): "vcrl report runs/s3 --prism certified.prism",
    ("report", "--parametric"): "vcrl report runs/s3 --prism open.prism --parametric",
    ("plan", "spec"): "vcrl plan labyrinth",
    ("plan", "--delta"): "vcrl plan labyrinth --delta 0.1",
    ("plan", "--solver"): "vcrl plan labyrinth --solver scip",
    ("plan", "--json"): "vcrl plan labyrinth --json",
    ("plan", "--prism"): "vcrl plan labyrinth --prism hlm.prism",
    ("plan", "--parametric"): "vcrl plan labyrinth --prism hlm.prism --parametric",
    ("baseline monolithic", "layout"): "vcrl baseline monolithic labyrinth",
    ("baseline monolithic", "--max-steps"): "vcrl baseline monolithic labyrinth --max-steps 3000000",
    ("baseline monolithic", "--seed"): "vcrl baseline monolithic labyrinth --seed 2",
    ("baseline monolithic", "--delta"): "vcrl baseline monolithic labyrinth --delta 0.1",
    ("baseline monolithic", "--config"): "vcrl baseline monolithic labyrinth --config ppo.yaml",
    ("baseline monolithic", "--json"): "vcrl baseline monolithic labyrinth --json",
    ("env export-mdp", "layout"): "vcrl env export-mdp labyrinth",
    ("env export-mdp", "--json"): "vcrl env export-mdp labyrinth --prism mdp.prism --json",
    ("env export-mdp", "--prism"): "vcrl env export-mdp labyrinth --prism mdp.prism",
    ("env show", "layout"): "vcrl env show examples/two-rooms.yaml",
    ("env show", "--png"): "vcrl env show labyrinth --png map.png",
    ("env grid", "size"): "vcrl env grid 10",
    ("env grid", "--seed"): "vcrl env grid 10 --seed 3",
    ("env grid", "--walls"): "vcrl env grid 10 --walls 0.2",
    ("env grid", "--lava"): "vcrl env grid 10 --lava 0",
    ("env grid", "--out"): "vcrl env grid 30 --out layouts/",
    ("transfer", "sequence"): "vcrl transfer examples/transfer/sequence.yaml",
    ("transfer", "--out"): "vcrl transfer examples/transfer/sequence.yaml --out runs/tr",
    ("transfer", "--seed"): "vcrl transfer examples/transfer/sequence.yaml --seed 3",
    ("transfer", "--json"): "vcrl transfer examples/transfer/sequence.yaml --json",
    ("transfer", "--no-report"): "vcrl transfer examples/transfer/sequence.yaml --no-report",
    ("library list", "dir"): "vcrl library list runs/tr/library",
    ("library list", "--json"): "vcrl library list runs/tr/library --json",
    ("library check", "dir"): "vcrl library check runs/tr/library examples/transfer/labyrinth-4.yaml",
    ("library check", "layout"): "vcrl library check runs/tr/library examples/transfer/labyrinth-4.yaml",
    ("library check", "--json"): "vcrl library check runs/tr/library examples/transfer/labyrinth-4.yaml --json",
}


def commands() -> list[tuple[str, str, argparse.ArgumentParser]]:
    """Every leaf command of the CLI, (name, help, parser), in the parser's order."""
    sys.path.insert(0, str(REPO))
    from vcrl.cli import build_parser

    out = []

    def walk(prefix: str, text: str, parser: argparse.ArgumentParser) -> None:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            out.append((prefix, text, parser))
            return
        helps = {c.dest: c.help or "" for c in subs[0]._choices_actions}
        for name, child in subs[0].choices.items():
            walk(f"{prefix} {name}".strip(), helps.get(name, ""), child)

    walk("", "", build_parser())
    return out


def options(parser: argparse.ArgumentParser) -> list[tuple[str, str, str]]:
    """(name, metavar or choices, help) of each argument but --help."""
    out = []
    for a in parser._actions:
        if isinstance(a, argparse._HelpAction):
            continue
        name = a.option_strings[-1] if a.option_strings else a.dest
        if a.choices:
            what = "\\|".join(map(str, a.choices))  # a | inside a table cell, even in code, must be escaped
        elif a.nargs == 0:
            what = ""
        else:
            what = a.metavar or ("N" if a.type not in (None, str) else a.dest.upper())
        out.append((name, what, (a.help or "").replace("|", "\\|")))
    return out


def block_commands() -> str:
    """The command reference: every command and flag, its help and an example (from vcrl.cli's parser)."""
    lines = []
    for name, text, parser in commands():
        lines += [f"**`vcrl {name}`**: {text}", "", "| argument | meaning | example |", "|---|---|---|"]
        for opt, what, meaning in options(parser):
            if (name, opt) not in EXAMPLES:
                raise KeyError(f"scripts/readme.py: no example for `vcrl {name} {opt}`; add one to EXAMPLES")
            shown = f"`{opt} {what}`" if what and opt.startswith("-") else f"`{opt}`"
            lines.append(f"| {shown} | {meaning} | `{EXAMPLES[(name, opt)]}` |")
        lines.append("")
    return "\n".join(lines)


BLOCKS: dict[str, Callable[[], str]] = {
    "labyrinth": block_labyrinth,
    "figure": block_figure,
    "estimators": block_estimators,
    "certificate": block_certificate,
    "fourrooms": block_fourrooms,
    "dynamic": block_dynamic,
    "transfer": block_transfer,
    "transfer-coverage": block_transfer_coverage,
    "ball-transfer": block_ball_transfer,
    "schedule": block_schedule,
    "suite": block_suite,
    "c4": block_c4,
    "startup": block_startup,
    "sb3": block_sb3,
    "ball": block_ball,
    "executors": block_executors,
    "scale": block_scale,
    "batch": block_batch,
    "commands": block_commands,
}


def render(text: str) -> str:
    """The README with every generated block rendered from its source."""
    names = [m["name"] for m in BLOCK.finditer(text)]
    unknown = set(names) - set(BLOCKS)
    if unknown or len(names) != len(set(names)):
        raise ValueError(f"README blocks {sorted(names)}: unknown {sorted(unknown)} or repeated")

    def body(m: re.Match) -> str:
        return f"<!-- generated: {m['name']} (scripts/readme.py) -->\n{BLOCKS[m['name']]()}<!-- end: {m['name']} -->"

    return BLOCK.sub(body, text)


# ---------------------------------------------------------------- the figures


def draw_figures() -> None:
    """docs/img/labyrinth-success.png and labyrinth-route.png from the seed-0 records, tagged with their sha256."""
    sys.path.insert(0, str(REPO))
    from PIL import Image, PngImagePlugin

    from vcrl.report.page import plot_route, plot_success

    config, history, summary = seed0_records()
    digest = records_digest()
    with tempfile.TemporaryDirectory() as tmp:
        drawn = {
            "success": plot_success(history, summary["delta"], Path(tmp)),
            "route": plot_route(config, summary["path"], Path(tmp), history=history),
        }
        for key, png in drawn.items():
            assert png is not None, f"the {key} figure could not be drawn"
            info = PngImagePlugin.PngInfo()
            info.add_text(SOURCE_KEY, digest)
            with Image.open(png) as im:
                im.save(FIGURES[key], pnginfo=info)


def figure_source(path: Path) -> str | None:
    """The records digest a README figure was drawn from (None if it carries none)."""
    from PIL import Image

    with Image.open(path) as im:
        return im.text.get(SOURCE_KEY)  # type: ignore[attr-defined]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if README.md or a figure is not current")
    args = ap.parse_args(argv)
    text = README.read_text()
    new = render(text)
    if args.check:
        stale = [k for k, p in FIGURES.items() if figure_source(p) != records_digest()]
        if new != text or stale:
            print(f"README.md is not current{f' (figures {stale})' if stale else ''}: run python scripts/readme.py")
            return 1
        return 0
    draw_figures()
    README.write_text(new)
    print(f"wrote {README.relative_to(REPO)} and {', '.join(str(p.relative_to(REPO)) for p in FIGURES.values())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
