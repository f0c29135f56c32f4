"""Egocentric image observations (the paper's Section 6.2): training throughput and one end-to-end run.

(a) Training throughput with images, on labyrinth subsystem c4, the paper's PPO
    settings (8 environments x 64 steps, minibatch 64, 10 epochs) and the
    Nature CNN, per tile size (7 x 7 view: tile 6 -> 42 x 42, 8 -> 56 x 56,
    20 -> 140 x 140, the paper's):
    - vcrl: JAX PPO, images by lookup in the per-state table (vcrl.envs.pixels),
      convolutions as patches + matmul (vcrl.learn.ppo.valid_conv);
    - vcrl-xla-conv (tile 6; at tile 20 it did not finish 512 steps in 15 minutes): the same with flax's nn.Conv, i.e. XLA's CPU
      convolution, to show why valid_conv is used;
    - SB3: Stable-Baselines3 PPO with CnnPolicy (its NatureCNN, VecTransposeImage)
      through vcrl's SB3 adapter, on the same images (PixelLabyrinthEnv with the
      same table), DummyVecEnv of 8, torch on one thread (the adapter's default)
      and, at tile 6, on two.
    Environment steps per wall-clock second after the compile / warm-up, and per
    CPU-second (a proxy for an idle machine when other jobs share the cores).
    Each measurement runs alone in a fresh child process.
(b) End to end: one seed of `vcrl run labyrinth-pixels` (tile 6, the paper's
    loop: N_train 50k, N_max 500k), in a subprocess: status, wall time, training
    steps, peak memory, route (first plan, refinements, final), and Theorem 1 at
    every iteration (exact composite success >= guaranteed success).

Prints a markdown table.

    python benchmarks/bench_pixels.py                 # (a) at tiles 6, 8, 20, then (b): up to an hour here
    python benchmarks/bench_pixels.py --no-e2e        # (a) only, a few minutes
    python benchmarks/bench_pixels.py --e2e-only --e2e-dir runs/bench-pixels   # (b), resumable
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


# ---------------------------------------------------------------- children


def _vcrl_child(tile: int, steps: int, xla_conv: bool, q) -> None:
    import jax

    import vcrl.learn.ppo as ppo_mod
    from vcrl.backends.trainers import pixel_functional_env
    from vcrl.envs.pixels import PixelConfig, make_pixel_params

    if xla_conv:  # flax's convolution (XLA's CPU kernel), same parameters
        import math

        import flax.linen as nn

        class XlaConv(nn.Module):
            features: int
            kernel_size: int
            stride: int

            @nn.compact
            def __call__(self, x):
                k, s = self.kernel_size, self.stride
                return nn.Conv(
                    self.features,
                    (k, k),
                    (s, s),
                    padding="VALID",
                    kernel_init=nn.initializers.orthogonal(math.sqrt(2)),
                    name="conv",
                )(x)

        ppo_mod._Conv = XlaConv
    params = make_pixel_params("labyrinth", "c4", pixels=PixelConfig(tile_size=tile))
    algo = ppo_mod.PPO(pixel_functional_env(), ppo_mod.PPOConfig(network="cnn"))
    t0 = time.perf_counter()
    state = algo.init(params, 0)
    state = jax.block_until_ready(algo.train(state, params, 512))
    first = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    state = jax.block_until_ready(algo.train(state, params, steps))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = int(state.steps) - 512
    q.put(
        {
            "steps": n,
            "sps": n / wall,
            "cpu_sps": n / cpu,
            "compile_s": first - wall * 512 / n,
            "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        }
    )


def _sb3_child(tile: int, steps: int, threads: int, q) -> None:
    from vcrl.envs.layout import load_layout
    from vcrl.envs.pixels import PixelConfig, PixelLabyrinthEnv, pixel_table
    from vcrl.learn.sb3 import SB3Trainer

    lay = load_layout("labyrinth")
    cfg = PixelConfig(tile_size=tile)
    images = pixel_table(lay, cfg)
    trainer = SB3Trainer(
        lambda c: PixelLabyrinthEnv(lay, c, pixels=cfg, images=images), policy="CnnPolicy", torch_threads=threads
    )
    state = trainer.train("c4", None, 512, seed=0)  # warm-up
    t0, c0 = time.perf_counter(), time.process_time()
    state = trainer.train("c4", state, steps, seed=0)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = trainer.steps(state) - 512
    q.put(
        {
            "steps": n,
            "sps": n / wall,
            "cpu_sps": n / cpu,
            "compile_s": None,
            "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        }
    )


def _spawn(target, *args) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=target, args=(*args, q))
    p.start()
    out = q.get()
    p.join()
    return out


# ---------------------------------------------------------------- end to end


def end_to_end(out: Path, seed: int, extra: list[str]) -> dict:
    """One seed of `vcrl run labyrinth-pixels` (resumed if `out` holds an unfinished run)."""
    env = dict(os.environ, PYTHONPATH=str(REPO), COLUMNS="200")
    resume = (out / "config.yaml").exists()
    cmd = [sys.executable, "-m", "vcrl.cli", "run"]
    cmd += ["--resume", str(out)] if resume else ["labyrinth-pixels", "--seed", str(seed), "--out", str(out), *extra]
    t0 = time.perf_counter()
    r = subprocess.run([*cmd, "--json"], capture_output=True, text=True, cwd=REPO, env=env)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"vcrl run failed ({r.returncode}):\n{r.stderr[-3000:]}")
    summary = json.loads(r.stdout)
    history = [json.loads(x) for x in (out / "iterations.jsonl").read_text().splitlines() if x.strip()]
    routes = []
    for h in history:
        if not routes or h["planned_route"] != routes[-1]:
            routes.append(h["planned_route"])
    theorem1 = all(h["exact_success"] is None or h["exact_success"] >= h["guaranteed_success"] - 1e-9 for h in history)
    return {
        "summary": summary,
        "wall_s": wall,
        "resumed": resume,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
        "planned_routes": routes,
        "theorem1_every_iteration": theorem1,
        "trained_steps_per_s": summary["total_steps"]
        / max(sum(h["steps_trained"] / (h["train_steps_per_s"] or float("inf")) for h in history), 1e-9),
    }


# ---------------------------------------------------------------- main


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiles", type=int, nargs="+", default=[6, 8, 20])
    ap.add_argument(
        "--steps", type=int, default=8192, help="measured steps per throughput run (a quarter at tile >= 16)"
    )
    ap.add_argument("--no-sb3", action="store_true")
    ap.add_argument("--no-e2e", action="store_true")
    ap.add_argument("--e2e-only", action="store_true")
    ap.add_argument(
        "--e2e-dir", type=Path, help="run directory of the end-to-end run (default: a fresh one under runs/)"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, help="also write the raw numbers to this file")
    args = ap.parse_args()

    raw: dict = {"throughput": [], "e2e": None, "cpus": os.cpu_count(), "load_before": os.getloadavg()}
    rows = []
    if not args.e2e_only:
        for tile in args.tiles:
            n = args.steps if tile < 16 else max(512, args.steps // 4)
            runs = [("vcrl", _vcrl_child, (tile, n, False))]
            if tile == 6:
                runs.append(("vcrl-xla-conv", _vcrl_child, (tile, max(512, n // 4), True)))
            if not args.no_sb3:
                for threads in (1, 2) if tile == 6 else (1,):
                    runs.append(
                        (
                            f"SB3 CnnPolicy, {threads} thread{'s' * (threads > 1)}",
                            _sb3_child,
                            (tile, n if tile < 16 else max(512, n // 2), threads),
                        )
                    )
            for name, fn, a in runs:
                res = _spawn(fn, *a)
                res.update(trainer=name, tile=tile, side=7 * tile)
                raw["throughput"].append(res)
                rows.append(res)
                print(
                    f"  {name:26s} tile {tile:2d}: {res['sps']:7.0f} steps/s  ({res['cpu_sps']:.0f} per CPU-s)",
                    file=sys.stderr,
                    flush=True,
                )
    if not args.no_e2e:
        out = args.e2e_dir or REPO / "runs" / f"bench-pixels-seed{args.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
        print(
            f"  end to end: vcrl run labyrinth-pixels --seed {args.seed} --out {out} ...", file=sys.stderr, flush=True
        )
        # Algorithm 1's schedule and rollouts: the committed results predate the adaptive default
        cfg = Path(__file__).resolve().parent / "paper-loop.yaml"
        raw["e2e"] = end_to_end(out, args.seed, ["--config", str(cfg)])
        raw["e2e"]["dir"] = str(out)
    raw["load_after"] = os.getloadavg()

    print(
        f"\nCPU: {os.cpu_count()} cores; load average before {raw['load_before'][0]:.1f}, after {raw['load_after'][0]:.1f} "
        "(other jobs on the machine slow the wall-clock numbers; steps per CPU-second are less affected)\n"
    )
    if rows:
        print("| trainer | tile | image | steps/s (wall) | steps per CPU-s | compile s | peak RSS MB | est. 1M steps |")
        print("|---|---:|---:|---:|---:|---:|---:|---:|")
        for r in rows:
            comp = "-" if r["compile_s"] is None else f"{r['compile_s']:.0f}"
            print(
                f"| {r['trainer']} | {r['tile']} | {r['side']}x{r['side']} | {r['sps']:.0f} | {r['cpu_sps']:.0f} | {comp} | "
                f"{r['rss_mb']:.0f} | {1e6 / r['sps'] / 60:.0f} min |"
            )
    e = raw["e2e"]
    if e:
        s = e["summary"]
        emp = s["empirical_success"] or {}
        print(f"\n| end to end (`vcrl run labyrinth-pixels`, seed {s['seed']}, tile 6) | value |")
        print("|---|---|")
        for k, v in [
            ("status", f"{s['status']} ({s['reason']})"),
            (
                "wall time",
                f"{s['wall_time_s']:.0f} s ({s['wall_time_s'] / 60:.1f} min; process {e['wall_s']:.0f} s{', resumed' if e['resumed'] else ''})",
            ),
            (
                "training steps",
                f"{s['total_steps']:,} in {s['iterations']} iterations (estimation steps {s['estimation_steps']:,})",
            ),
            ("training throughput", f"{e['trained_steps_per_s']:.0f} steps/s"),
            ("peak RSS", f"{e['peak_rss_mb']:.0f} MB"),
            ("first planned route", " -> ".join(e["planned_routes"][0]) if e["planned_routes"] else "-"),
            ("refinements (route changes)", str(max(0, len(e["planned_routes"]) - 1))),
            ("final route", " -> ".join(s["path"]) or "-"),
            ("guaranteed success (Theorem 1 bound)", f"{s['guaranteed_success']:.4f}"),
            ("exact composite success", "-" if s["exact_success"] is None else f"{s['exact_success']:.4f}"),
            ("predicted (point estimates)", f"{s['predicted_success']:.4f}"),
            ("empirical", f"{emp.get('mean', float('nan')):.3f} from {emp.get('rollouts', 0)} rollouts"),
            ("exact >= guaranteed at every iteration", "yes" if e["theorem1_every_iteration"] else "NO"),
            ("capped subsystems", ", ".join(n for n, x in s["subsystems"].items() if x["capped"]) or "-"),
            ("run directory", e["dir"]),
        ]:
            print(f"| {k} | {v} |")
        print("\n| subsystem | steps | exact inf σ | σ* | ratio | capped |")
        print("|---|---:|---:|---:|---:|---|")
        for n, x in s["subsystems"].items():
            if x["steps"]:
                f = lambda v: "-" if v is None else f"{v:.4f}"
                print(
                    f"| {n} | {x['steps']:,} | {f(x['lower_bound'])} | {f(x['optimal'])} | {f(x['optimality_ratio'])} | {'yes' if x['capped'] else ''} |"
                )
    if args.json:
        args.json.write_text(json.dumps(raw, indent=2, default=str) + "\n")


if __name__ == "__main__":
    main()
