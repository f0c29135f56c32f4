"""Learner settings for the labyrinth's lava room c4: exact success and optimality ratio (exact / sigma*).

c4 (T_c = 100) is the subsystem the paper's PPO settings fail: sigma* = 0.9877
and they reach about 0.93.  Each setting trains c4 from scratch, as ICRL does
(the same seed derivation, `derive_seed(seed, index of c4, 0)`), for
`--steps` steps in chunks of N_train = 50k, and after each chunk computes the
exact success from c4's entry state on the policy's action table (vcrl's
value iteration over the 1600-state model), so "within 500k" means at one of
the ten checkpoints.  Settings are PPOConfig overrides of the paper's
(`vcrl/learn/ppo.py`); `paper` is none; `model-based` is another learner,
vcrl's model-based trainer (`vcrl/backends/model_based.py`, its default
settings).  One process per setting, settings one after the other, JAX on
the CPU.

Beside the learners the report computes exact ceilings, which need no training:

- sigma*, and sigma* of the policies that pass no door but c4's own
  (`optimal_subtask_success(avoid=Layout.foreign_door_states("c4"))`,
  Pmax [ !other doors U<=T_c exit ]): the part of sigma* that needs a tour
  through other rooms, with the nominal route of the `optimal` trainer's table;
- per setting, the exact success of the best stationary policy for the
  setting's own training objective (reward 1 at the exit, lava 0, discount
  gamma, time-outs bootstrapped, so the infinite-horizon discounted value):
  the greedy policy of `reach_q_values` at that discount.  A learner that
  solves its objective perfectly reaches this number and no more.  For
  `model-based`, whose objective is the reach probability within T_c, it is
  the `optimal` trainer's: the stationary policy greedy with T_c steps to go
  on the true model.

    python benchmarks/bench_c4.py                                 # every setting, seeds 0-9
    python benchmarks/bench_c4.py --settings paper gamma-0.999 --seeds 0 1
    python benchmarks/bench_c4.py --json benchmarks/results/c4-learner.json --md benchmarks/results/c4-learner.md
    python benchmarks/bench_c4.py --settings lr-1e-3 --add-to benchmarks/results/c4-learner.json \
        --json c4.json --md c4.md                                 # one more setting beside the committed curves
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from common import cpu_model, git_rev, table

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

# name -> (PPOConfig overrides, what it changes); the observation stays the one-hot state index (a stationary policy)
SETTINGS: dict[str, tuple[dict, str]] = {
    "paper": ({}, "the paper's appendix: 8 x 64 rollouts, gamma 0.99, entropy 0"),
    "long-rollouts": ({"n_steps": 256}, "8 x 256 = 2048 steps per rollout"),
    "entropy-0.01": ({"ent_coef": 0.01}, "entropy bonus 0.01"),
    "gamma-0.999": ({"gamma": 0.999}, "discount 0.999: a safe detour costs less than under 0.99"),
    "gamma-1": ({"gamma": 1.0}, "undiscounted: the return is the reach indicator itself"),
    "gamma-0.9999": ({"gamma": 0.9999}, "discount 0.9999: its objective's optimum takes the tour through other rooms"),
    "gamma-0.999-long": ({"gamma": 0.999, "n_steps": 256}, "discount 0.999 and 8 x 256 rollouts"),
    "lr-1e-3": ({"learning_rate": 1e-3}, "learning rate 1e-3 (4x)"),
    "entropy-0.05-long": ({"ent_coef": 0.05, "n_steps": 256}, "entropy bonus 0.05 and 8 x 256 rollouts"),
}
MODEL_BASED = "model-based"
SETTINGS[MODEL_BASED] = (
    {},
    "vcrl's model-based trainer (`--trainer model-based`): learns the dynamics, plans with T_c steps to go",
)
TARGET = 0.965  # the goal for the best setting: median exact success within 500k steps


def _child(setting: str, seeds: list[int], steps: int, chunk: int, queue) -> None:
    from vcrl.backends import LabyrinthBackend
    from vcrl.icrl.loop import derive_seed
    from vcrl.verify import subsystem_success

    if setting == MODEL_BASED:
        be = LabyrinthBackend("labyrinth", trainer="model-based")
    else:
        be = LabyrinthBackend("labyrinth", ppo=SETTINGS[setting][0])
    sigma = be.capability_bounds()["c4"]
    k = be.spec.names.index("c4")
    sub = be.spec.subsystem("c4")
    out = []
    t0 = time.perf_counter()
    for seed in seeds:
        policy, curve = None, []
        while policy is None or be.steps(policy) < steps:
            policy = be.train("c4", policy, chunk, derive_seed(seed, k, 0))
            exact = subsystem_success(be.mdp, sub, be.table("c4", policy)).infimum
            curve.append((be.steps(policy), float(exact)))
        out.append({"seed": seed, "curve": curve})
    queue.put(
        {
            "setting": setting,
            "sigma": float(sigma),
            "runs": out,
            "wall_s": time.perf_counter() - t0,
            "cpu": cpu_model(),
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        }
    )


def run_setting(setting: str, seeds: list[int], steps: int, chunk: int) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(setting, seeds, steps, chunk, q))
    p.start()
    res = q.get()
    p.join()
    return res


def summarise(res: dict) -> dict:
    final = [r["curve"][-1][1] for r in res["runs"]]
    best = [max(e for _, e in r["curve"]) for r in res["runs"]]
    first = [next((s for s, e in r["curve"] if e >= TARGET), None) for r in res["runs"]]
    reached = [s for s in first if s is not None]
    return {
        "setting": res["setting"],
        "seeds": len(final),
        "median_final": statistics.median(final),
        "min_final": min(final),
        "ratio": statistics.median(final) / res["sigma"],
        "median_best": statistics.median(best),
        "reached": len(reached),
        "median_first": statistics.median(reached) if len(reached) * 2 > len(first) else None,
        "wall_s": res["wall_s"],
        "rss": res["peak_rss_mib"],
    }


def objective_optimum(backend, gamma: float) -> float | None:
    """Exact success within T_c of the best stationary policy for PPO's discounted objective at `gamma`.

    That objective (reward 1 on reaching the exit, 0 on lava, time-outs
    bootstrapped) is the infinite-horizon value E[gamma^steps; exit reached];
    its greedy policy comes from value iteration to convergence.  None for
    gamma = 1, where every action that keeps the exit reachable ties.
    """
    import math

    from vcrl.verify import subsystem_success
    from vcrl.verify.policies import reach_q_values

    if gamma >= 1.0:
        return None
    sub = backend.spec.subsystem("c4")
    q = reach_q_values(backend.mdp, sub.exit, discount=gamma, iterations=min(200_000, math.ceil(40 / (1 - gamma))))
    table = np.eye(q.shape[1])[q.argmax(axis=1)]
    return float(subsystem_success(backend.mdp, sub, table).infimum)


def nominal_route(backend, table: np.ndarray) -> tuple[int, list[tuple[int, int]]]:
    """Steps of the route `table` takes from c4's entry when no action slips, and the other doors it passes."""
    mdp, sub, layout = backend.mdp, backend.spec.subsystem("c4"), backend.layout
    other = {(x, y) for x, y, _ in layout.foreign_door_states("c4")}
    s, steps, doors = mdp.index[tuple(sub.entry)[0]], 0, []
    exits = set(mdp.indices(sub.exit).tolist())
    while s not in exits and steps < sub.horizon:
        a = int(table[s].argmax())
        s = int(mdp.next_states[s, a, mdp.probs[s, a].argmax()])
        steps += 1
        cell = mdp.states[s][:2]
        if cell in other and (not doors or doors[-1] != cell):
            doors.append(cell)
    return steps, doors


def ceilings(settings: list[str]) -> dict:
    """The exact numbers the learners are measured against (see the module docstring)."""
    from vcrl.backends import LabyrinthBackend
    from vcrl.verify import optimal_subtask_success, subsystem_success

    be = LabyrinthBackend("labyrinth", trainer="optimal")
    sub = be.spec.subsystem("c4")
    table = be.table("c4", be.train("c4", None, 1, 0))
    confined = optimal_subtask_success(
        be.mdp, sub.entry, sub.exit, sub.horizon, avoid=be.layout.foreign_door_states("c4")
    ).infimum
    steps, doors = nominal_route(be, table)
    gammas = {SETTINGS[s][0].get("gamma", 0.99) for s in settings if s != MODEL_BASED}
    return {
        "sigma": float(be.capability_bounds()["c4"]),
        "confined": float(confined),
        "stationary": float(subsystem_success(be.mdp, sub, table).infimum),
        "route_steps": steps,
        "route_doors": doors,
        "objective": {str(g): objective_optimum(be, g) for g in sorted(gammas)},
    }


def _by_cpu(results: list[dict]) -> dict[str, list[str]]:
    """CPU model -> the settings measured on it (a result without a `cpu` field is this machine's)."""
    out: dict[str, list[str]] = {}
    for r in results:
        out.setdefault(r.get("cpu") or cpu_model(), []).append(r["setting"])
    return out


def report(results: list[dict], args, ref: dict) -> str:
    sigma, confined = results[0]["sigma"], ref["confined"]
    rows = []
    for res in results:
        s = summarise(res)
        if s["setting"] == MODEL_BASED:
            best = ref["stationary"]
        else:
            best = ref["objective"][str(SETTINGS[s["setting"]][0].get("gamma", 0.99))]
        rows.append(
            [
                f"`{s['setting']}`",
                SETTINGS[s["setting"]][1],
                "-" if best is None else f"{best:.4f}",
                f"{s['median_final']:.4f}",
                f"{s['min_final']:.4f}",
                f"{s['ratio']:.3f}",
                f"{s['median_final'] / confined:.3f}",
                f"{s['median_best']:.4f}",
                f"{s['reached']}/{s['seeds']}",
                "-" if s["median_first"] is None else f"{s['median_first']:,.0f}",
                f"{s['wall_s']:.0f}",
                f"{s['rss']:.0f}",
            ]
        )
    head = (
        f"# Learner settings for c4, the labyrinth's lava room\n\n"
        f"`python benchmarks/bench_c4.py` (seeds {', '.join(map(str, args.seeds))}; {args.steps:,} steps in chunks of "
        f"{args.chunk:,}; exact success from c4's entry state after each chunk), {time.strftime('%Y-%m-%d')}, "
        f"on {cpu_model()} (2 cores, no GPU), vcrl {git_rev()}.  sigma* of c4 = {sigma:.4f}; the goal: median "
        f"exact success >= {TARGET} (optimality ratio >= {TARGET / sigma:.3f}) within {args.steps:,} steps.  "
        f"Policies that pass no door but c4's own reach at most {confined:.4f} (sigma* without other doors, "
        f"Pmax [ !other doors U<=T_c exit ])."
        + (
            " Settings were run in more than one invocation (`--add-to`), one setting per process; wall s and "
            "peak RSS: "
            + "; ".join(f"{', '.join(f'`{r}`' for r in group)} on {cpu}" for cpu, group in _by_cpu(results).items())
            + "."
            if args.add_to
            else ""
        )
        + "\n\n"
    )
    cols = [
        "setting",
        "what",
        "its objective's optimum (exact)",
        f"exact at {args.steps // 1000}k: median",
        "min",
        "optimality ratio (median / sigma*)",
        "median / sigma* without other doors",
        "best checkpoint: median",
        f"seeds >= {TARGET} at a checkpoint",
        f"steps to {TARGET}: median",
        "wall s (all seeds)",
        "peak RSS MiB",
    ]
    doors = ", ".join(f"({x}, {y})" for x, y in ref["route_doors"])
    inside = [g for g, v in ref["objective"].items() if v is not None and v <= confined + 1e-9]
    outside = [g for g, v in ref["objective"].items() if v is not None and v > confined + 1e-9]
    foot = (
        f"\nFor scale: vcrl's `optimal` trainer (value iteration, acting greedily with T_c steps to go, a "
        f"stationary policy like PPO's) reaches {ref['stationary']:.4f} on c4 (optimality ratio "
        f"{ref['stationary'] / sigma:.3f}); sigma* itself may need the clock.\n\n"
        f"Where sigma* comes from: without a slip, the `optimal` trainer's policy takes {ref['route_steps']} steps "
        f"from c4's entry and passes the other doors {doors}: back through the start room, across the top room, "
        f"down the east room, along the bottom corridor and up the room below c4, entering c4's exit door from "
        f"the south.  A policy that stays in c4's room (and may turn in the start room) reaches at most "
        f'{confined:.4f}, so every success above it needs that tour.  "Its objective\'s optimum" is the exact '
        f"success of the best stationary policy for the setting's own objective (model-based: the `optimal` "
        f"trainer's); for the discounted ones: at gamma "
        f"{', '.join(inside) or '(none)'} a perfect learner stays in the room, at gamma {', '.join(outside) or '(none)'} "
        f"it would take the tour.\n"
    )
    return head + table(cols, rows) + "\n" + foot


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--settings", nargs="+", choices=list(SETTINGS), default=list(SETTINGS))
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--steps", type=int, default=500_000)
    ap.add_argument("--chunk", type=int, default=50_000)
    ap.add_argument("--json", metavar="FILE", help="write every curve as JSON")
    ap.add_argument(
        "--add-to",
        metavar="FILE",
        help="a --json file of an earlier run (same seeds and steps): report its settings too",
    )
    ap.add_argument("--md", metavar="FILE", help="write the markdown report")
    args = ap.parse_args(argv)
    results = json.loads(Path(args.add_to).read_text()) if args.add_to else []
    done = {r["setting"] for r in results}
    for setting in (x for x in args.settings if x not in done):
        res = run_setting(setting, args.seeds, args.steps, args.chunk)
        print(json.dumps(summarise(res)), flush=True)
        results.append(res)
    text = report(results, args, ceilings([r["setting"] for r in results]))
    print(text)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    if args.md:
        Path(args.md).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
