"""Coverage of the statistical certificate (issue 11): the whole ICRL loop, many seeds, where the truth is known.

A one-subsystem layout (tests/data/one-room.yaml), the `optimal` trainer (the
same policy table at every training, so its exact success sigma is known), the
requirement 1 - delta = sigma + 1e-9: every `satisfied` is a false
certificate.  Rates are given with two-sided 95% Clopper-Pearson intervals,
beside the old rule (stop the first time a re-estimated bound clears
1 - delta, up to 11 looks) as a negative control and a reachable requirement
(sigma - 0.05) as a positive control.

    python benchmarks/bench_certificate.py               # 1000 seeds (about 3 minutes here)
    python benchmarks/bench_certificate.py --runs 300 --out benchmarks/results/certificate.md
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

from common import PAPER_LOOP
from scipy.stats import beta

REPO = Path(__file__).resolve().parent.parent
LOOP = {
    "n_train": 1000,
    "n_max": 10_000,
    "estimate_rollouts": 100,
    "rollouts": 10,
    "estimator": "rollouts",
    "capability_bounds": False,
    "certify_margin": 0.02,
    "confidence": 0.95,
    **PAPER_LOOP,
}


def interval(k: int, n: int) -> tuple[float, float]:
    lo = beta.ppf(0.025, k, n - k + 1) if k else 0.0
    hi = beta.ppf(0.975, k + 1, n - k) if k < n else 1.0
    return float(lo), float(hi)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--out", help="also write the markdown table to this file")
    args = ap.parse_args()

    from vcrl.backends import LabyrinthBackend
    from vcrl.icrl import ICRL, ICRLConfig
    from vcrl.verify import subsystem_success

    be = LabyrinthBackend(REPO / "tests" / "data" / "one-room.yaml", trainer="optimal")
    policy = be.train("go", None, 1, 0)
    sigma = subsystem_success(be.mdp, be.spec.subsystem("go"), policy.table).infimum
    n = args.runs
    t0 = time.perf_counter()
    tight = [ICRL(be, ICRLConfig(**LOOP, seed=s, delta=1 - (sigma + 1e-9))).run() for s in range(n)]
    t_tight = time.perf_counter() - t0
    false_sat = sum(s.status == "satisfied" for s in tight)
    above = sum(s.history[-1]["guaranteed_success"] > sigma for s in tight)
    attempts = sum(s.attempts for s in tight)
    old = 0
    for seed in range(n):
        for look in range(11):
            if be.estimate("go", policy, 300, 0.95, seed * 100 + look).lower_bound >= sigma + 1e-9:
                old += 1
                break
    easy = [ICRL(be, ICRLConfig(**LOOP, seed=s, delta=1 - (sigma - 0.05))).run() for s in range(n)]
    easy_sat = sum(s.status == "satisfied" for s in easy)
    allowed = 0.05 + 2.33 * (0.05 * 0.95 / n) ** 0.5

    def row(what: str, k: int) -> str:
        lo, hi = interval(k, n)
        return f"| {what} | {k} / {n} | {k / n:.4f} | [{lo:.4f}, {hi:.4f}] |"

    lines = [
        f"Coverage of the statistical certificate, `python benchmarks/bench_certificate.py --runs {n}` "
        f"({platform.processor() or platform.machine()}, {time.strftime('%Y-%m-%d')}).",
        "",
        f"Layout tests/data/one-room.yaml, `optimal` trainer (fixed policy), exact sigma = {sigma:.6f}; "
        f"loop {LOOP}; confidence 0.95, so the allowed rate is 0.05 + 2.33 sqrt(0.0475 / n) = {allowed:.4f}.",
        "",
        "| quantity | runs | rate | 95% interval |",
        "|---|---:|---:|---:|",
        row("requirement sigma + 1e-9: ended `satisfied` (all false certificates)", false_sat),
        row("requirement sigma + 1e-9: guaranteed > exact composite success", above),
        row("negative control, the old rule (stop at the first CP bound >= 1 - delta, 11 looks)", old),
        row("positive control, requirement sigma - 0.05: ended `satisfied`", easy_sat),
        "",
        f"Certification attempts in the tight runs: {attempts} ({attempts / n:.2f} per run); "
        f"wall time of the {n} tight runs: {t_tight:.1f} s.",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
