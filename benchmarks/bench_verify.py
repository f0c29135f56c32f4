"""Exact verification speed on the discrete labyrinth: per subsystem, the composite, the induced DTMC.

Times are medians over repeats of the call alone (tabular model and policies
built once, caches warm); peak memory is the tracemalloc peak of one call
(numpy buffers included). Policies are softmax of goal-directed logits
(beta 0.5: subsystems of 0.8 to 0.99), the meta-policies the HLM-optimal one
for p_c = inf sigma_c and a random stationary one (every subsystem, the c6/c7
cycle included). The first row is the quantity tests/test_verify_labyrinth.py
used to assert (under 50 ms): sigma_c4 for a random Dirichlet policy table,
successor cache warm.

    python benchmarks/bench_verify.py [--repeats 20] [--batch 256] [--no-storm]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time
import tracemalloc

import numpy as np


def measure(fn, repeats: int) -> tuple[float, float, object]:
    """(median seconds, peak MiB of one call, last result)."""
    result = fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    tracemalloc.start()
    fn()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return statistics.median(times), peak / 2**20, result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--batch", type=int, default=256, help="systems per batched composite evaluation")
    ap.add_argument("--no-storm", action="store_true", help="skip the Storm model-checking rows")
    args = ap.parse_args()

    from vcrl.envs.layout import load_layout
    from vcrl.envs.tabular import tabular_model
    from vcrl.hlm import MetaPolicy, build_hlm, max_reach
    from vcrl.verify import (
        compose,
        composite_success,
        induced_dtmc,
        optimal_subsystem_success,
        subsystem_success,
    )
    from vcrl.verify.policies import reach_q_values, softmax_policies

    layout = load_layout("labyrinth")
    mdp = tabular_model(layout)
    spec = layout.spec()
    hlm = build_hlm(spec)
    rng = np.random.default_rng(0)
    logits = {
        c.name: np.maximum(np.log(np.maximum(reach_q_values(mdp, c.exit, 0.9), 1e-300)) / -np.log(0.9), -1e3)
        for c in spec.subsystems
    }
    policies = {n: softmax_policies(0.5 * g) for n, g in logits.items()}
    p = compose(mdp, spec, policies).infima()[0]
    plan = max_reach(hlm, p)
    probs = np.zeros((hlm.n_states, hlm.n_subsystems))
    for s, acts in enumerate(hlm.actions):
        if acts:
            probs[s, list(acts)] = rng.dirichlet(np.ones(len(acts)))
    random_meta = MetaPolicy(probs)

    rows = []
    random_pi = np.random.default_rng(0).dirichlet(np.ones(mdp.n_actions), size=mdp.n_states)
    c4 = spec.subsystem("c4")
    t, mem, res = measure(lambda: subsystem_success(mdp, c4, random_pi), args.repeats)
    rows.append(
        (
            "sigma_c4, random Dirichlet policy",
            t,
            mem,
            f"inf sigma = {res.infimum:.4f}; target < 50 ms ({'met' if t < 0.050 else 'MISSED'})",
        )
    )
    print(
        f"labyrinth: {mdp.n_states} states, {mdp.n_actions} actions, {len(spec.subsystems)} subsystems, "
        f"T = {spec.subsystems[0].horizon}; {args.repeats} repeats\n"
    )
    for c in spec.subsystems:
        t, mem, res = measure(lambda c=c: subsystem_success(mdp, c, policies[c.name]), args.repeats)
        t_opt, mem_opt, best = measure(lambda c=c: optimal_subsystem_success(mdp, c), args.repeats)
        rows.append(
            (
                f"sigma_{c.name} (policy) / sigma*_{c.name}",
                t,
                mem,
                f"inf sigma = {res.infimum:.4f}, inf sigma* = {best.infimum:.4f} ({t_opt * 1e3:.2f} ms,"
                f" {mem_opt:.1f} MiB)",
            )
        )
    for label, meta in (("HLM-optimal", plan.policy), ("random", random_meta)):
        t, mem, value = measure(lambda meta=meta: composite_success(mdp, spec, meta, policies), args.repeats)
        rows.append((f"composite, {label} meta-policy", t, mem, f"P(reach F_targ) = {value:.6f}"))

    batch = {n: np.broadcast_to(pi, (args.batch, *pi.shape)) for n, pi in policies.items()}
    reps = max(1, args.repeats // 10)
    t, mem, system = measure(lambda: compose(mdp, spec, batch), reps)
    rows.append((f"compose {args.batch} systems x 12 subsystems", t, mem, f"{t / args.batch * 1e3:.2f} ms per system"))
    metas = np.broadcast_to(probs, (args.batch, *probs.shape))
    t, mem, _ = measure(lambda: system.success(metas), args.repeats)
    rows.append((f"success of {args.batch} composed systems", t, mem, "one batched linear solve"))

    for label, meta in (("HLM-optimal", plan.policy), ("random", random_meta)):
        t, mem, dtmc = measure(lambda meta=meta: induced_dtmc(mdp, spec, meta, policies), reps)
        rows.append((f"induced DTMC build, {label}", t, mem, f"{dtmc.n_states} nodes, {dtmc.matrix.nnz} transitions"))
        t, mem, x = measure(dtmc.reach_probability, reps)
        rows.append((f"induced DTMC scipy solve, {label}", t, mem, f"P = {x[dtmc.initial]:.6f}"))
        if not args.no_storm:
            try:
                from vcrl.verify.storm import storm_reach_probability
            except ImportError:
                continue
            try:
                t, mem, v = measure(lambda dtmc=dtmc: storm_reach_probability(dtmc), reps)
            except ImportError:
                continue
            rows.append((f"induced DTMC Storm check, {label}", t, mem, f"P = {v:.6f} (sound VI, 1e-12)"))

    print("| what | median time | peak memory | notes |")
    print("|---|---:|---:|---|")
    for what, t, mem, note in rows:
        shown = f"{t * 1e3:.2f} ms" if t < 1 else f"{t:.2f} s"
        print(f"| {what} | {shown} | {mem:.1f} MiB | {note} |")
    print(f"\nprocess peak RSS: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
