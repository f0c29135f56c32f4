"""PPO training: vcrl's JAX PPO against Stable-Baselines3 PPO on the real MiniGrid environment, side by side.

Both use the paper's settings (8 environments x 64 steps = 512 per rollout,
minibatch 64, 10 epochs, lr 2.5e-4, gamma 0.99, GAE 0.95, clip 0.2, entropy
0, value coefficient 0.5, MLP 2 x 64 tanh) and the same network input
(`--observation`):
- `index` (default, the labyrinth backend's): the one-hot of the tabular
  state.  vcrl computes the first layer as a row lookup (`n_categories`);
  SB3 gets LabyrinthEnv(observation="index"), a Discrete(1600) space that it
  one-hot encodes before its MLP.  The same function on both sides.
- `xyd`: one-hot x, y and d concatenated (44 floats), LabyrinthEnv
  observation "onehot".

(a) throughput on labyrinth subsystem c4 (the lava room): environment steps
    per second, median of `--repeats` runs of `--steps` steps each, after the
    compile (JAX) or a 512-step warm-up (SB3, DummyVecEnv of 8 LabyrinthEnv);
(b) vcrl's compile time (first call of init and of the update, minus one
    steady-state update);
(c) peak resident memory (ru_maxrss) of each side, each in its own spawned
    process that does nothing else;
(d) learning: exact success (subtask_success on the policy's action table over
    all 1600 states) after each checkpoint (25k, 50k and 200k steps), over
    `--seeds` seeds, on a subsystem that learns (default c5, uniform-policy
    success 0.020).  With the index input vcrl runs twice: its default lazy
    Adam on the lookup layer, and dense Adam (`sparse_updates: false`, SB3's
    optimiser semantics).  With `--observation xyd`, c5 was bimodal for both
    trainers when vcrl used SB3's value-head gain 1.0 (vcrl 2 of 8 seeds, SB3 2
    of 4 collapsed at 25k steps); compare on c2 there (`--learn-subsystem c2`).

Every measurement runs in a fresh child process, one at a time; torch uses one
thread.  Prints a markdown table.

    python benchmarks/bench_ppo.py            # 10-20 minutes here, SB3 dominates
    python benchmarks/bench_ppo.py --quick    # 2-4 minutes
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import os
import resource
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# ---------------------------------------------------------------- children


def _vcrl_setup(subsystem: str, observation: str, ppo: dict | None = None):
    """vcrl's PPO on the JAX environment, exactly as the labyrinth backend builds it (`ppo`: PPOConfig overrides)."""
    os.environ.setdefault("JAX_PLATFORMS", "cpu")

    from vcrl.backends.trainers import PPOTrainer
    from vcrl.envs.layout import load_layout
    from vcrl.envs.tabular import tabular_model

    layout = load_layout("labyrinth")
    mdp = tabular_model(layout)
    trainer = PPOTrainer(layout, mdp, ppo or {}, observation)
    return trainer.algo, trainer.env_params[subsystem], layout, mdp, trainer.features


def _vcrl_throughput(subsystem: str, observation: str, steps: int, repeats: int, ppo: dict | None, queue) -> None:
    import jax

    algo, params, *_ = _vcrl_setup(subsystem, observation, ppo)
    t0 = time.perf_counter()
    state = jax.block_until_ready(algo.init(params, 0))
    t_init = time.perf_counter() - t0
    t0 = time.perf_counter()
    state = jax.block_until_ready(algo.train(state, params, 512))
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    state = jax.block_until_ready(algo.train(state, params, 512 * 20))
    per_update = (time.perf_counter() - t0) / 20
    rates = []
    for r in range(repeats):
        state = jax.block_until_ready(algo.init(params, 1 + r))
        start = int(state.steps)
        t0 = time.perf_counter()
        state = jax.block_until_ready(algo.train(state, params, steps))
        rates.append((int(state.steps) - start) / (time.perf_counter() - t0))
    queue.put({"rates": rates, "init_s": t_init, "compile_s": t_init + t_first - per_update, "rss_mb": _rss_mb()})


def _sb3_setup(observation: str):
    """SB3 PPO (paper settings, 8 envs in a DummyVecEnv, 1 torch thread) on the MiniGrid environment."""
    import numpy as np

    from vcrl.envs.layout import load_layout
    from vcrl.envs.minigrid_env import LabyrinthEnv
    from vcrl.envs.tabular import tabular_model
    from vcrl.learn.sb3 import SB3Trainer

    layout = load_layout("labyrinth")
    kind = "index" if observation == "index" else "onehot"
    trainer = SB3Trainer(lambda c: LabyrinthEnv(layout, c, observation=kind))
    mdp = tabular_model(layout)
    if observation == "index":
        return trainer, layout, mdp, np.arange(mdp.n_states)
    w, h = layout.shape
    st = np.array(mdp.states)
    obs = np.zeros((len(st), w + h + 4), np.float32)
    rows = np.arange(len(st))
    obs[rows, st[:, 0]] = obs[rows, w + st[:, 1]] = obs[rows, w + h + st[:, 2]] = 1.0
    return trainer, layout, mdp, obs


def _sb3_throughput(subsystem: str, observation: str, steps: int, repeats: int, queue) -> None:
    trainer, *_ = _sb3_setup(observation)
    rates = []
    for r in range(repeats):
        state = trainer.train(subsystem, None, 512, seed=1 + r)  # warm-up: build, reset, one update
        start = trainer.steps(state)
        t0 = time.perf_counter()
        state = trainer.train(subsystem, state, steps)
        rates.append((trainer.steps(state) - start) / (time.perf_counter() - t0))
    queue.put({"rates": rates, "rss_mb": _rss_mb()})


def _vcrl_learning(
    subsystem: str, observation: str, seeds: list[int], checkpoints: list[int], ppo: dict | None, queue
) -> None:
    from vcrl.verify import subtask_success

    algo, params, layout, mdp, feats = _vcrl_setup(subsystem, observation, ppo)
    c = layout.subsystem(subsystem)
    out, t0 = {n: [] for n in checkpoints}, time.perf_counter()
    for seed in seeds:
        state = algo.init(params, seed)
        for n in checkpoints:
            state = algo.train(state, params, n - int(state.steps))
            table = algo.action_probs(state.params, feats)
            out[n].append(subtask_success(mdp, table, c.entry, c.exit, c.horizon).infimum)
    queue.put({"success": out, "wall_s": time.perf_counter() - t0})


def _sb3_learning(subsystem: str, observation: str, seeds: list[int], checkpoints: list[int], queue) -> None:
    from vcrl.verify import subtask_success

    trainer, layout, mdp, obs = _sb3_setup(observation)
    c = layout.subsystem(subsystem)
    out, t0 = {n: [] for n in checkpoints}, time.perf_counter()
    for seed in seeds:
        state = None
        for n in checkpoints:
            state = trainer.train(subsystem, state, n - (trainer.steps(state) if state else 0), seed=seed)
            table = trainer.action_probs(state, obs)
            out[n].append(subtask_success(mdp, table, c.entry, c.exit, c.horizon).infimum)
    queue.put({"success": out, "wall_s": time.perf_counter() - t0})


def _run(target, *args):
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=target, args=(*args, queue))
    proc.start()
    result = queue.get()
    proc.join()
    if proc.exitcode != 0:
        raise RuntimeError(f"{target.__name__} exited with {proc.exitcode}")
    return result


# ---------------------------------------------------------------- report


def _mean_std(xs: list[float]) -> str:
    sd = statistics.stdev(xs) if len(xs) > 1 else 0.0
    return f"{statistics.mean(xs):.3f} ± {sd:.3f}"


def _within_noise(a: list[float], b: list[float]) -> str:
    """|mean difference| against 2 standard errors of the difference (seed-to-seed spread)."""
    diff = statistics.mean(a) - statistics.mean(b)
    var = lambda xs: statistics.variance(xs) if len(xs) > 1 else 0.0
    se = math.sqrt(var(a) / len(a) + var(b) / len(b))
    verdict = "within noise" if abs(diff) <= max(2 * se, 0.02) else "differs"
    return f"{diff:+.3f} (2 SE {2 * se:.3f}: {verdict})"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="1 repeat of 10k steps; 2 seeds, checkpoints 10k and 25k")
    ap.add_argument("--subsystem", default="c4", help="throughput subsystem (c4, as the issue asks)")
    ap.add_argument("--steps", type=int, default=50_000, help="steps per throughput repeat")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--learn-subsystem", default="c5")
    ap.add_argument(
        "--observation",
        choices=("index", "xyd"),
        default="index",
        help="network input on both sides (index: the backend's default)",
    )
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--checkpoints", default="25000,50000,200000", help="comma-separated step counts")
    ap.add_argument("--no-learning", action="store_true", help="skip (d)")
    args = ap.parse_args(argv)
    if args.quick:
        args.steps, args.repeats, args.seeds, args.checkpoints = 10_000, 1, 2, "10000,25000"
    checkpoints = sorted(int(x) for x in args.checkpoints.split(","))
    seeds = list(range(args.seeds))

    import platform

    print(
        f"# PPO benchmark: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"python {platform.python_version()}, load average {os.getloadavg()[0]:.1f}",
        flush=True,
    )
    t_all = time.perf_counter()
    print(f"observation: {args.observation}", flush=True)
    dense = {"sparse_updates": False}  # dense Adam on every row of the lookup layer, as SB3 (index input only)
    jx = _run(_vcrl_throughput, args.subsystem, args.observation, args.steps, args.repeats, None)
    print(f"vcrl throughput: {[round(r) for r in jx['rates']]} steps/s", flush=True)
    jd = None
    if args.observation == "index":
        jd = _run(_vcrl_throughput, args.subsystem, args.observation, args.steps, args.repeats, dense)
        print(f"vcrl dense-Adam throughput: {[round(r) for r in jd['rates']]} steps/s", flush=True)
    sb = _run(_sb3_throughput, args.subsystem, args.observation, args.steps, args.repeats)
    print(f"SB3 throughput: {[round(r) for r in sb['rates']]} steps/s", flush=True)
    learn = None
    if not args.no_learning:
        lj = _run(_vcrl_learning, args.learn_subsystem, args.observation, seeds, checkpoints, None)
        print(f"vcrl learning ({lj['wall_s']:.0f} s): {lj['success']}", flush=True)
        ld = None
        if jd is not None:
            ld = _run(_vcrl_learning, args.learn_subsystem, args.observation, seeds, checkpoints, dense)
            print(f"vcrl dense-Adam learning ({ld['wall_s']:.0f} s): {ld['success']}", flush=True)
        ls = _run(_sb3_learning, args.learn_subsystem, args.observation, seeds, checkpoints)
        print(f"SB3 learning ({ls['wall_s']:.0f} s): {ls['success']}", flush=True)
        learn = (lj, ld, ls)

    rj, rs = statistics.median(jx["rates"]), statistics.median(sb["rates"])
    ratio = rj / rs
    print()
    print(f"| measure (observation: {args.observation}) | vcrl PPO (JAX) | SB3 PPO + MiniGrid | vcrl / SB3 |")
    print("|---|---|---|---|")
    print(
        f"| throughput on {args.subsystem}, steps/s (median of {args.repeats} x {args.steps:,}) "
        f"| {rj:,.0f} | {rs:,.0f} | {ratio:.1f}x |"
    )
    if jd is not None:
        rd = statistics.median(jd["rates"])
        print(f"| throughput, vcrl with dense Adam (sparse_updates: false) | {rd:,.0f} | {rs:,.0f} | {rd / rs:.1f}x |")
    print(f"| compile, s (init + first update) | {jx['compile_s']:.1f} | none | |")
    print(
        f"| peak memory (ru_maxrss), MB | {jx['rss_mb']:.0f} | {sb['rss_mb']:.0f} | {jx['rss_mb'] / sb['rss_mb']:.2f} |"
    )
    if learn:
        lj, ld, ls = learn
        for label, lv in (("", lj), (", vcrl dense Adam", ld)):
            if lv is None:
                continue
            for n in checkpoints:
                a, b = lv["success"][n], ls["success"][n]
                print(
                    f"| exact success of {args.learn_subsystem} after {n:,} steps{label} ({len(seeds)} seeds; seeds > 0.5) "
                    f"| {_mean_std(a)} ({sum(x > 0.5 for x in a)}/{len(a)}) "
                    f"| {_mean_std(b)} ({sum(x > 0.5 for x in b)}/{len(b)}) | {_within_noise(a, b)} |"
                )
        print(
            f"| learning wall time, s ({len(seeds)} seeds x {checkpoints[-1]:,} steps) "
            f"| {lj['wall_s']:.0f} | {ls['wall_s']:.0f} | SB3 takes {ls['wall_s'] / lj['wall_s']:.1f}x as long |"
        )
    print()
    goal = "met" if ratio >= 25 else "NOT met"
    print(
        f"Goal of at least 25x SB3's throughput: {goal} ({ratio:.1f}x). Total benchmark time "
        f"{time.perf_counter() - t_all:.0f} s; load average at the end {os.getloadavg()[0]:.1f} "
        f"(other jobs on this machine slow both sides)."
    )


if __name__ == "__main__":
    main()
