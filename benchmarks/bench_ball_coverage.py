"""Coverage of the continuous labyrinth's per-subsystem bound, where the truth is known to within a small error.

A c0 policy is trained (JAX PPO, 100k steps, the built-in T_c of 250 decisions) and then run with a T_c short
enough that it fails often (72 decisions), so that its success under the entry distribution is well inside
(0, 1).  The truth is estimated once from
`--truth` fresh stratified rollouts (its own 99.9% Clopper-Pearson interval is printed); then the whole
estimation procedure (`BallBackend.estimate`: stratified entries, MuJoCo rollouts, Clopper-Pearson on the
pooled count at confidence 0.95) is repeated `--runs` times with fresh seeds, and the miss rate (bound above
the truth) must stay within 0.05.  The negative control claims the point estimate as the bound: it misses
about half the time.

    python benchmarks/bench_ball_coverage.py --md benchmarks/results/ball-coverage.md
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from common import cpu_model, git_rev
from scipy.stats import beta


def ci(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    a = 1 - level
    lo = beta.ppf(a / 2, k, n - k + 1) if k > 0 else 0.0
    hi = beta.ppf(1 - a / 2, k + 1, n - k) if k < n else 1.0
    return float(lo), float(hi)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--rollouts", type=int, default=304, help="rollouts per estimate (a multiple of the 16 strata)")
    ap.add_argument("--truth", type=int, default=40_960)
    ap.add_argument("--horizon", type=int, default=72, help="c0's T_c when estimated (short: the policy often fails)")
    ap.add_argument("--md", type=Path)
    args = ap.parse_args()

    from vcrl import yamlio
    from vcrl.backends.ball import BallBackend
    from vcrl.envs.ball import ball_from_dict
    from vcrl.envs.layout import LAYOUT_DIR

    t0 = time.perf_counter()
    data = dict(yamlio.load((LAYOUT_DIR / "labyrinth-continuous.yaml").read_text()))
    state = BallBackend(ball_from_dict(data, "labyrinth-continuous")).train("c0", None, 100_000, seed=0)
    data["horizon"] = args.horizon  # the trained policy, run with a shorter T_c: it often runs out of time
    be = BallBackend(ball_from_dict(data, "labyrinth-continuous (coverage)"))
    truth_est = be.estimate("c0", state, args.truth, 0.95, seed=10**6)
    k_t, n_t = sum(truth_est.successes), truth_est.rollouts
    truth = k_t / n_t
    t_lo, t_hi = ci(k_t, n_t, 0.999)
    bounds, means = [], []
    for r in range(args.runs):
        est = be.estimate("c0", state, args.rollouts, 0.95, seed=r)
        bounds.append(est.lower_bound)
        means.append(est.mean)
    misses = sum(b > truth for b in bounds)
    at_hi, at_lo = sum(b > t_hi for b in bounds), sum(b > t_lo for b in bounds)  # the truth's error, both ways
    bad = sum(m > truth for m in means)
    lo, hi = ci(misses, args.runs)
    blo, bhi = ci(bad, args.runs)
    md = f"""# Coverage of the continuous labyrinth's per-subsystem bound

`python benchmarks/bench_ball_coverage.py --runs {args.runs} --rollouts {args.rollouts} --truth {args.truth}
--horizon {args.horizon}` at {git_rev()}, {time.strftime("%Y-%m-%d")}; {cpu_model()}, 2 cores, {time.perf_counter() - t0:.0f} s.

Subsystem c0 of labyrinth-continuous, a JAX PPO policy trained 100k steps (seed 0, T_c 250), run with T_c = {args.horizon}.
Its success under the stratified entry distribution, from {n_t:,} fresh rollouts: **{truth:.4f}**
(99.9% interval [{t_lo:.4f}, {t_hi:.4f}]).  Each run is `BallBackend.estimate` with {args.rollouts} fresh
rollouts at confidence 0.95; a miss is a bound above the truth.  The truth is itself an estimate: the second
row counts misses against either end of its interval (near the bound's 5% quantile, a shift of the truth by
0.01 moves the miss rate by a few points).

| procedure | stated level | misses | rate [95% CI] |
|---|---:|---:|---|
| Clopper-Pearson on the pooled stratified count (vcrl) | 0.05 | {misses} / {args.runs} | {misses / args.runs:.3f} [{lo:.3f}, {hi:.3f}] |
| the same, against the ends of the truth's 99.9% interval ({t_hi:.4f}, {t_lo:.4f}) | 0.05 | {at_hi} to {at_lo} / {args.runs} | {at_hi / args.runs:.3f} to {at_lo / args.runs:.3f} |
| negative control: the point estimate claimed as a bound | 0.05 | {bad} / {args.runs} | {bad / args.runs:.3f} [{blo:.3f}, {bhi:.3f}] |
"""
    print(md)
    if args.md:
        args.md.write_text(md)
    ok = lo <= 0.05 and blo > 0.05
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
