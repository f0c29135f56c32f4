"""Coverage of statistical task transfer: the whole two-labyrinth procedure, many seeds, where the truth is known.

Labyrinths 1 and 2 of examples/transfer with every room's T_c cut to 11
steps, so that subsystems succeed with probability 0.73-0.96, and the
`optimal` trainer with observation local (the same greedy local policy at
every training, so its exact local success is known).  Each seed runs
`vcrl.transfer.run_transfer` in rollouts mode (confidence 0.95): labyrinth 1
(delta 0.5) certifies its route and enters it in the library, with each
subsystem's alpha share; labyrinth 2 reuses start.start-e and goal.n-goal
from the library and must certify the lava room afresh with the alpha that
is left.  Labyrinth 2's requirement is 1 - delta = (the best route's exact
local success) + 1e-9, so every `satisfied` there is a false certificate:
its rate must stay within alpha = 0.05, with everything the run looked at
accounted (library bounds, repeated attempts, route choice).  Controls: a
reachable requirement (the best route's success - 0.15) as the positive one,
and as the negative one the same tight requirement with every library
certificate's confidence replaced by 0.5 (a bound whose alpha is not
accounted), which must exceed alpha.  Rates carry two-sided 95%
Clopper-Pearson intervals.

    python benchmarks/bench_transfer_coverage.py --runs 200 --out benchmarks/results/transfer-coverage.md
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_certificate import interval
from common import PAPER_LOOP, REPO, cpu_model, git_rev, table

HORIZON = 11
LOOP = {
    "n_train": 1000,
    "n_max": 4000,
    "estimate_rollouts": 100,
    "rollouts": 10,
    "estimator": "rollouts",
    "capability_bounds": False,
    "certify_margin": 0.02,
    "confidence": 0.95,
    "max_certifications": 6,
    **PAPER_LOOP,
}


def prepare(tmp: Path) -> tuple[Path, dict[str, float]]:
    """The example's rooms with T_c 11, labyrinths 1 and 2, and labyrinth 1 again as `transfer-1b`; returns the
    directory and, per second labyrinth, its best route's exact local success (what the certificate bounds)."""
    from vcrl.envs.layout import load_layout
    from vcrl.envs.rooms import local_model
    from vcrl.spec import Subsystem
    from vcrl.verify import greedy_optimal_table, subsystem_success

    src = REPO / "examples" / "transfer"
    d = tmp / "transfer"
    shutil.copytree(src / "rooms", d / "rooms")
    for f in (d / "rooms").glob("*.yaml"):
        f.write_text(re.sub(r"^horizon: \d+", f"horizon: {HORIZON}", f.read_text(), flags=re.M))
    for k in (1, 2):
        shutil.copy(src / f"labyrinth-{k}.yaml", d / f"labyrinth-{k}.yaml")
    text = (src / "labyrinth-1.yaml").read_text()
    (d / "labyrinth-1b.yaml").write_text(text.replace("name: transfer-1\n", "name: transfer-1b\n"))

    def truth(lay, name: str) -> float:  # the greedy local policy's exact local success (what a bound bounds)
        m = local_model(lay, name)
        table_ = greedy_optimal_table(m.mdp, m.exit, m.horizon)
        return subsystem_success(m.mdp, Subsystem(name, m.entry, m.exit, m.horizon), table_).infimum

    routes = {
        "labyrinth-1b.yaml": [("start.start-e", "hall.w-s", "goal.n-goal")],
        "labyrinth-2.yaml": [
            ("start.start-e", "lava.w-s", "goal.n-goal"),
            ("start.start-s", "hall.n-e", "goal.w-goal"),
        ],
    }
    best = {}
    for f, rs in routes.items():
        lay = load_layout(d / f)
        best[f] = max(float(np.prod([truth(lay, n) for n in r])) for r in rs)
    return d, best


def write_sequence(d: Path, second: str, delta2: float) -> Path:
    for f, delta in (("labyrinth-1.yaml", 0.5), (second, delta2)):
        p = d / f
        p.write_text(re.sub(r"^delta: .*$", f"delta: {delta!r}", p.read_text(), flags=re.M))
    (d / "config.yaml").write_text(json.dumps({"trainer": "optimal", "env": {"observation": "local"}, "loop": LOOP}))
    seq = d / "sequence.yaml"
    seq.write_text(
        json.dumps({"name": "coverage", "labyrinths": ["labyrinth-1.yaml", second], "config": "config.yaml"})
    )
    return seq


def one(seq: Path, out: Path, seed: int, weaken: bool) -> dict:
    """Run the sequence; its last labyrinth's row.  With `weaken` (the negative control), labyrinth 2 is run by
    hand after labyrinth 1: the same adoption, then every library certificate at confidence 0.5 and its alpha not
    charged (an accounting bug on purpose), then the same loop."""
    from vcrl import experiment
    from vcrl.icrl import ICRL
    from vcrl.transfer import Library, load_sequence, run_transfer
    from vcrl.transfer.sequence import adopt
    from vcrl.verify.certify import SubsystemCertificate

    sequence = load_sequence(seq)
    if not weaken:
        return run_transfer(sequence, out, seed)["labyrinths"][-1]
    first = type(sequence)(sequence.name, sequence.labyrinths[:1], sequence.config, sequence.source)
    run_transfer(first, out, seed)
    user = experiment.load_config(sequence.config)
    backend, cfg = experiment.build(experiment.resolve(str(sequence.labyrinths[1]), user, seed, None))
    loop = ICRL(backend, cfg)
    state = loop.initial_state()
    adopt(Library.open(out / "library"), backend, loop, state)
    for name, inherited in state.inherited.items():
        cert = dict(inherited["certificate"]) | {"confidence": 0.5}
        weak = SubsystemCertificate.from_dict(cert).bound
        inherited.update(certificate=cert | {"bound": weak}, bound=weak, alpha=0.0)
        state.subsystems[name].lower_bound = weak
    state = loop.run(state)
    return {"status": state.status, "reused_available": dict(state.inherited)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--out", help="also write the markdown table to this file")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-transfer-coverage-"))
    d, best = prepare(tmp)
    rows = []
    t0 = time.perf_counter()
    all_reused, mixed = best["labyrinth-1b.yaml"], best["labyrinth-2.yaml"]
    for label, second, target, weaken, runs in (
        (
            "1b (all three reused), tight: every satisfied is false",
            "labyrinth-1b.yaml",
            all_reused + 1e-9,
            False,
            args.runs,
        ),
        (
            "1b, negative control: library alpha not accounted",
            "labyrinth-1b.yaml",
            all_reused + 1e-9,
            True,
            args.runs // 2,
        ),
        (
            "2 (two reused, lava fresh), tight: every satisfied is false",
            "labyrinth-2.yaml",
            mixed + 1e-9,
            False,
            args.runs,
        ),
        ("2, positive control: requirement best - 0.15", "labyrinth-2.yaml", mixed - 0.15, False, args.runs // 2),
    ):
        seq = write_sequence(d, second, 1.0 - target)
        sat = reused = 0
        t = time.perf_counter()
        for s in range(runs):
            out = tmp / f"run-{len(rows)}-{s}"
            row = one(seq, out, s, weaken)
            sat += row["status"] == "satisfied"
            reused += bool(row["reused_available"])
            shutil.rmtree(out)
        lo, hi = interval(sat, runs)
        rows.append(
            [
                label,
                f"{target:.6f}",
                f"{sat} / {runs}",
                f"{sat / runs:.3f} [{lo:.3f}, {hi:.3f}]",
                f"{reused} / {runs}",
                f"{time.perf_counter() - t:.0f}",
            ]
        )
        print(rows[-1], flush=True)
    header = ["second labyrinth", "1 - delta", "satisfied", "rate [95% CI]", "runs reusing library bounds", "wall s"]
    text = (
        "# Coverage of statistical task transfer (labyrinths 1 -> 2, library bounds with their alpha)\n\n"
        f"`python benchmarks/bench_transfer_coverage.py --runs {args.runs}`, {time.strftime('%Y-%m-%d')}, "
        f"on {cpu_model()} ({os.cpu_count()} cores), vcrl {git_rev()}, {time.perf_counter() - t0:.0f} s in all. "
        f"Rooms' T_c {HORIZON}; trainer optimal, observation local; estimator rollouts, confidence 0.95 "
        f"(alpha 0.05 for labyrinth 2's whole guarantee: its library bounds' shares plus its own attempts). "
        f"The best route's exact local success is {all_reused:.6f} in labyrinth 1b and {mixed:.6f} in labyrinth 2. "
        "Each run is the whole procedure: labyrinth 1 trains and certifies, its certified subsystems enter the "
        "library, and the second labyrinth adopts them, plans, certifies, retrains what fails and certifies again "
        f"(up to {LOOP['max_certifications']} attempts).\n\n" + table(header, rows) + "\n"
    )
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
