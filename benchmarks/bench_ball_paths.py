"""The continuous labyrinth: training-path throughput, side by side (subsystem c0 of labyrinth-continuous).

Four ways to train PPO on the same ball (the same MJCF model, the paper's reward), each in its own
child process (peak RSS of that process alone, from os.wait4), the paths interleaved repeat by repeat
so that all see the same machine:

- sb3-1: Stable-Baselines3 PPO (MlpPolicy, its defaults: n_steps 2048, batch 64, 10 epochs) on
  `vcrl.envs.ball_gym.BallLabyrinthEnv(subsystem='c0')`, one env, torch on 1 thread;
- sb3-8: the same in a DummyVecEnv of 8 with n_steps 256 per env (2048 per rollout, the same update);
- jax-ballsim: vcrl's JAX PPO (PPOConfig(n_envs=64, n_steps=64): 4096 per rollout, minibatch 64,
  10 epochs) on `vcrl.envs.ball_jax.functional_env`: MuJoCo's C engine on the host through
  jax.pure_callback, one mujoco.rollout call per decision for all 64 balls;
- jax-mjx: the same PPO on `vcrl.envs.ball_mjx.functional_env` (benchmark-only): MJX's mjx.step under
  vmap inside the jitted update, float32.

Each child first warms up (SB3: builds the model and learns one rollout; JAX: init and one update,
i.e. the compile), reported separately, then trains --steps more environment steps (whole rollouts;
20,480 for all four by default) and reports steps per wall-second and per CPU-second of that part.
Medians over --repeats; the ratio is to the fastest path's median.  A child that exceeds --timeout
(default 900 s, i.e. an MJX compile of more than ~5 minutes plus training) or fails is recorded as such.

    python benchmarks/bench_ball_paths.py --md benchmarks/results/ball-paths.md
    python benchmarks/bench_ball_paths.py --paths jax-mjx --repeats 1        # one path, a quick look
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

from common import REPO, child_env, cpu_model, git_rev, run_child, table

PATHS = ("sb3-1", "sb3-8", "jax-ballsim", "jax-mjx")
DESCRIBE = {
    "sb3-1": "SB3 PPO, BallLabyrinthEnv, 1 env (n_steps 2048, batch 64), torch 1 thread",
    "sb3-8": "SB3 PPO, DummyVecEnv of 8 BallLabyrinthEnv (n_steps 256 each), torch 1 thread",
    "jax-ballsim": "vcrl JAX PPO, ball_jax (MuJoCo C via pure_callback), 64 envs x 64 steps",
    "jax-mjx": "vcrl JAX PPO, ball_mjx (MJX mjx.step in vmap), 64 envs x 64 steps",
}
SUBSYSTEM = "c0"


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


# ---------------------------------------------------------------- children


def child_sb3(n_envs: int, steps: int, seed: int) -> dict:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from vcrl.envs.ball import load_ball
    from vcrl.envs.ball_gym import BallLabyrinthEnv

    torch.set_num_threads(1)
    lab = load_ball("labyrinth-continuous")
    t0 = time.perf_counter()
    venv = DummyVecEnv([lambda: BallLabyrinthEnv(lab, subsystem=SUBSYSTEM) for _ in range(n_envs)])
    n_steps = 2048 // n_envs  # 2048 environment steps per rollout either way (SB3's default for one env)
    model = PPO("MlpPolicy", venv, n_steps=n_steps, batch_size=64, seed=seed, device="cpu", verbose=0)
    model.learn(total_timesteps=n_steps * n_envs)  # the warm-up: one rollout and one update
    warm = time.perf_counter() - t0
    done0, c0, t1 = model.num_timesteps, _cpu(), time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    wall, cpu = time.perf_counter() - t1, _cpu() - c0
    return {"warmup_s": warm, "steps": model.num_timesteps - done0, "train_s": wall, "cpu_s": cpu}


def child_jax(kind: str, steps: int, seed: int) -> dict:
    import jax

    from vcrl.envs.ball import load_ball
    from vcrl.envs.ball_jax import BallParams
    from vcrl.learn.ppo import PPO, FunctionalEnv, PPOConfig

    if kind == "jax-mjx":
        from vcrl.envs.ball_mjx import functional_env
    else:
        from vcrl.envs.ball_jax import functional_env
    lab = load_ball("labyrinth-continuous")
    t0 = time.perf_counter()  # after the imports, as for SB3
    reset, step, feats = functional_env(lab)
    algo = PPO(FunctionalEnv(reset, step, feats, action_dim=2), PPOConfig(n_envs=64, n_steps=64))
    params = BallParams.of(lab, SUBSYSTEM)
    state = algo.init(params, seed)
    state = algo.train(state, params, algo.config.rollout_size)  # the warm-up: compile and one update
    jax.block_until_ready(state)
    warm = time.perf_counter() - t0
    done0, c0, t1 = int(state.steps), _cpu(), time.perf_counter()
    state = algo.train(state, params, steps)
    jax.block_until_ready(state)
    wall, cpu = time.perf_counter() - t1, _cpu() - c0
    return {"warmup_s": warm, "steps": int(state.steps) - done0, "train_s": wall, "cpu_s": cpu}


def child(path: str, steps: int, seed: int) -> None:
    if path == "sb3-1":
        out = child_sb3(1, steps, seed)
    elif path == "sb3-8":
        out = child_sb3(8, steps, seed)
    else:
        out = child_jax(path, steps, seed)
    print(json.dumps(out))


# ---------------------------------------------------------------- parent


def median(values):
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def measure(path: str, repeat: int, args, work: Path) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", path, "--steps", str(args.steps)]
    cmd += ["--seed", str(args.seed + repeat)]
    out, err = work / f"{path}-{repeat}.json", work / f"{path}-{repeat}.log"
    rc, wall, rss = run_child(cmd, out, err, child_env(), args.timeout)
    row: dict = {"path": path, "repeat": repeat, "exit": rc, "process_wall_s": wall, "peak_rss_mib": rss}
    if rc == 0:
        row |= json.loads(out.read_text().strip().splitlines()[-1])
        row["sps"] = row["steps"] / row["train_s"]
        row["cpu_sps"] = row["steps"] / row["cpu_s"]
    else:
        tail = [x for x in err.read_text().strip().splitlines() if x.strip()][-2:]
        row["status"] = f"timed out after {args.timeout:.0f} s" if wall >= args.timeout else f"failed (exit {rc})"
        row["reason"] = " | ".join(tail)
    shown = f"{row['sps']:,.0f} steps/s, warm-up {row['warmup_s']:.1f} s" if rc == 0 else row["status"]
    print(f"bench_ball_paths: {path} repeat {repeat}: {shown}, {rss:.0f} MiB", file=sys.stderr, flush=True)
    return row


def ball_facts() -> str:
    """What the built-in ball file says at the time of the run (the reward and horizon shape the episodes)."""
    from vcrl.envs.ball import load_ball
    from vcrl.envs.ball_sim import N_OBS

    lab = load_ball("labyrinth-continuous")
    return (
        f"{lab.reward}, c0's horizon {lab.subsystem(SUBSYSTEM).horizon} decisions, {N_OBS} features, "
        f"{lab.physics.decision_steps} physics steps of {lab.physics.timestep:g} s per decision"
    )


def markdown(rows: list[dict], meta: dict) -> str:
    by = {p: [r for r in rows if r["path"] == p] for p in meta["paths"]}
    med = {p: median([r.get("sps") for r in rs]) for p, rs in by.items()}
    fastest = max((v for v in med.values() if v), default=None)
    out_rows = []
    for p, rs in by.items():
        ok = [r for r in rs if r["exit"] == 0]
        if not ok:
            status = rs[0].get("status", "failed") if rs else "not run"
            out_rows.append(
                [p, DESCRIBE[p], status, "-", "-", "-", "-", f"{median([r['peak_rss_mib'] for r in rs]):.0f}", "-"]
            )
            continue
        each = ", ".join(f"{r['sps']:,.0f}" for r in ok)
        failed = len(rs) - len(ok)
        out_rows.append(
            [
                p,
                DESCRIBE[p],
                f"**{med[p]:,.0f}** ({each})" + (f"; {failed} run(s) failed" if failed else ""),
                f"{median([r['cpu_sps'] for r in ok]):,.0f}",
                f"{median([r['warmup_s'] for r in ok]):.1f}",
                f"{median([r['steps'] for r in ok]):,.0f}",
                f"{median([r['train_s'] for r in ok]):.1f}",
                f"{median([r['peak_rss_mib'] for r in ok]):.0f}",
                f"{med[p] / fastest:.3f}" if fastest else "-",
            ]
        )
    header = [
        "path",
        "what",
        "steps/s (median; each repeat)",
        "steps per CPU-s",
        "warm-up / compile s",
        "steps measured",
        "train s",
        "peak RSS MiB",
        "ratio to fastest",
    ]
    notes = [r for r in rows if r["exit"] != 0]
    lines = [
        "# Continuous labyrinth: training-path throughput (subsystem c0)",
        "",
        f"`python benchmarks/bench_ball_paths.py` ({meta['repeats']} repeats x {meta['steps']:,} measured steps per "
        f"path, after a warm-up reported separately), {meta['date']}, on **{meta['cpu']}** ({meta['cores']} cores, "
        f"no GPU), vcrl {meta['commit']}, jax {meta['jax']}, mujoco {meta['mujoco']}, stable-baselines3 {meta['sb3']}, "
        f"torch {meta['torch']}.",
        "",
        "Each measurement is its own child process (peak RSS of that process alone, os.wait4), the four paths "
        "interleaved repeat by repeat; the warm-up (after the imports) is the model's construction and one rollout + "
        "update (for JAX, the env's construction, init and the first update: the compile, without a compilation cache).  steps/s counts environment steps "
        "(decisions) of training after the warm-up, rollout and PPO update together.",
        "",
        f"The ball file as run (`labyrinth-continuous`, read at the start): {meta['ball']}.",
        "",
        (
            "**Shared CPU**: other work ran on this machine at the same time, so the wall-clock numbers are noisy "
            "and low; steps per CPU-second are less affected."
            if meta["load_start"] > 1.5
            else "Nothing else ran on the machine."
        )
        + f"  Load average (1 min) {meta['load_start']:.2f} at the start, {meta['load_end']:.2f} at the end.",
        "",
        table(header, out_rows),
        "",
        "Same update work per environment step on every path: 10 epochs of minibatch 64 over each rollout "
        "(SB3 2,048 steps per rollout, JAX 4,096).  JAX runs XLA on all cores; torch is on 1 thread; "
        "mujoco.rollout is single-threaded here.  MJX (`vcrl/envs/ball_mjx.py`, benchmark-only) computes in "
        "float32; it compiled in well under the 5-minute limit with jax " + meta["jax"] + ".",
    ]
    if notes:
        lines += ["", "Runs that did not finish:", ""]
        lines += [f"- {r['path']} repeat {r['repeat']}: {r['status']}: {r.get('reason', '')}" for r in notes]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--child", choices=PATHS, help=argparse.SUPPRESS)
    ap.add_argument("--paths", nargs="+", choices=PATHS, default=list(PATHS))
    ap.add_argument("--steps", type=int, default=20_000, help="measured environment steps per run (whole rollouts)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per child (compile included)")
    ap.add_argument("--md", type=Path, help="write the markdown table here")
    ap.add_argument("--json", type=Path, help="write the raw rows here")
    args = ap.parse_args()
    if args.child:
        child(args.child, args.steps, args.seed)
        return
    from importlib import metadata

    versions = {k: metadata.version(k) for k in ("jax", "mujoco", "stable_baselines3", "torch")}
    meta = {
        "paths": args.paths,
        "repeats": args.repeats,
        "steps": args.steps,
        "date": time.strftime("%Y-%m-%d"),
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "commit": git_rev(),
        "jax": versions["jax"],
        "mujoco": versions["mujoco"],
        "sb3": versions["stable_baselines3"],
        "torch": versions["torch"],
        "load_start": os.getloadavg()[0],
        "ball": ball_facts(),
    }
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-ball-") as tmp:
        for repeat in range(args.repeats):
            for path in args.paths:
                rows.append(measure(path, repeat, args, Path(tmp)))
    meta["load_end"] = os.getloadavg()[0]
    text = markdown(rows, meta)
    print(text)
    if args.md:
        args.md.write_text(text)
    if args.json:
        args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))


if __name__ == "__main__":
    os.chdir(REPO)
    main()
