"""Environment speed: the batched JAX environment against the MiniGrid environment, side by side.

Both run the built-in labyrinth in subsystem mode (c4, the lava room) under
uniformly random actions, resetting episodes as they end.  The JAX rollout is
one jitted `lax.scan` of `vmap(step_autoreset)` over a batch of environments
(actions drawn inside the scan); MiniGrid is the plain Python loop over
`LabyrinthEnv.step`.  Each backend runs in a fresh child process so that its
peak resident memory is its own; rates are medians over repeats, after the
compile (JAX) or a warm-up (MiniGrid).

    python benchmarks/bench_envs.py [--batch 4096] [--steps 500] [--repeats 5] [--minigrid-steps 20000]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import resource
import statistics
import time


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _jax_child(batch: int, steps: int, repeats: int, subsystem: str, queue) -> None:
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import jax.numpy as jnp

    from vcrl.envs import jax_env as je
    from vcrl.envs.layout import load_layout

    params = je.make_params(load_layout("labyrinth"), subsystem)

    def rollout(key, params):
        k0, k1 = jax.random.split(key)
        state, _ = jax.vmap(je.reset, in_axes=(0, None))(jax.random.split(k0, batch), params)

        def body(carry, key):
            state, episodes, reward = carry
            ka, ks = jax.random.split(key)
            action = jax.random.randint(ka, (batch,), 0, 3)
            out = jax.vmap(je.step_autoreset, in_axes=(0, 0, 0, None))(
                jax.random.split(ks, batch), state, action, params
            )
            done = out.terminated | out.truncated
            return (out.state, episodes + done.sum(), reward + out.reward.sum()), None

        init = (state, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.float32))
        (state, episodes, reward), _ = jax.lax.scan(body, init, jax.random.split(k1, steps))
        return episodes, reward

    base = _rss_mb()
    t0 = time.perf_counter()
    compiled = jax.jit(rollout).lower(jax.random.key(0), params).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(jax.random.key(0), params))  # first run: allocation
    rates, episodes, reward = [], 0, 0.0
    for r in range(repeats):
        t0 = time.perf_counter()
        e, w = jax.block_until_ready(compiled(jax.random.key(r + 1), params))
        rates.append(batch * steps / (time.perf_counter() - t0))
        episodes, reward = episodes + int(e), reward + float(w)
    queue.put(
        {
            "rates": rates,
            "compile_s": compile_s,
            "episodes": episodes,
            "successes": reward,
            "rss_mb": _rss_mb(),
            "rss_base_mb": base,
            "devices": f"{len(jax.devices())} x {jax.devices()[0].platform}",
        }
    )


def _minigrid_child(steps: int, repeats: int, subsystem: str, queue) -> None:
    import numpy as np

    from vcrl.envs.minigrid_env import LabyrinthEnv

    base = _rss_mb()
    env = LabyrinthEnv("labyrinth", subsystem=subsystem)
    rng = np.random.default_rng(0)
    env.reset(seed=0)

    def run(n: int) -> tuple[int, float]:
        episodes, reward = 0, 0.0
        for a in rng.integers(0, 3, n):
            _, r, term, trunc, _ = env.step(int(a))
            reward += r
            if term or trunc:
                env.reset()
                episodes += 1
        return episodes, reward

    run(min(steps, 2000))  # warm-up
    rates, episodes, reward = [], 0, 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        e, w = run(steps)
        rates.append(steps / (time.perf_counter() - t0))
        episodes, reward = episodes + e, reward + w
    queue.put(
        {
            "rates": rates,
            "compile_s": None,
            "episodes": episodes,
            "successes": reward,
            "rss_mb": _rss_mb(),
            "rss_base_mb": base,
        }
    )


def _measure(target, *args) -> dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=target, args=(*args, queue))
    proc.start()
    out = queue.get()
    proc.join()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, nargs="+", default=[4096], help="JAX batch sizes")
    ap.add_argument("--steps", type=int, default=500, help="scan length of one JAX rollout")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--minigrid-steps", type=int, default=20000, help="steps of one MiniGrid run")
    ap.add_argument("--subsystem", default="c4")
    args = ap.parse_args()

    rows = []
    mg = _measure(_minigrid_child, args.minigrid_steps, args.repeats, args.subsystem)
    rows.append(("MiniGrid (LabyrinthEnv.step)", 1, args.minigrid_steps, mg))
    for b in args.batch:
        jx = _measure(_jax_child, b, args.steps, args.repeats, args.subsystem)
        rows.append((f"JAX (jit scan of vmap step_autoreset, {jx['devices']})", b, b * args.steps, jx))

    mg_rate = statistics.median(mg["rates"])
    cores = os.cpu_count()
    print(f"labyrinth, subsystem {args.subsystem}, random actions, {cores} CPU cores, medians of {args.repeats}\n")
    head = ["environment", "batch", "steps per run", "compile (s)", "median steps/s", "min", "max", "vs MiniGrid"]
    head += ["episodes", "successes", "peak RSS (MB)", "RSS after imports (MB)"]
    print("| " + " | ".join(head) + " |")
    print("|---" + "|---:" * (len(head) - 1) + "|")
    for name, batch, per_run, r in rows:
        med = statistics.median(r["rates"])
        comp = "-" if r["compile_s"] is None else f"{r['compile_s']:.2f}"
        cells = [name, batch, per_run, comp, f"{med:,.0f}", f"{min(r['rates']):,.0f}", f"{max(r['rates']):,.0f}"]
        cells += [f"{med / mg_rate:,.0f}x", r["episodes"], f"{r['successes']:.0f}"]
        cells += [f"{r['rss_mb']:.0f}", f"{r['rss_base_mb']:.0f}"]
        print("| " + " | ".join(map(str, cells)) + " |")


if __name__ == "__main__":
    main()
