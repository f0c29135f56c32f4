"""Helpers shared by the benchmark scripts: child processes measured alone, machine facts, markdown tables."""

from __future__ import annotations

import os
import platform
import subprocess
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parent.parent
# Algorithm 1's schedule and rollouts (benchmarks/paper-loop.yaml).  The benchmarks whose committed results
# predate vcrl's adaptive default (issue 14) run with these, so that they reproduce those results;
# bench_icrl and bench_schedule measure the defaults against them.
PAPER_LOOP: dict = yaml.safe_load((REPO / "benchmarks" / "paper-loop.yaml").read_text())["loop"]


def paper_config(path: Path, loop: dict | None = None, **sections) -> Path:
    """Write a `vcrl run --config` file with PAPER_LOOP (plus `loop` and other sections) to `path`."""
    path.write_text(yaml.safe_dump({**sections, "loop": {**PAPER_LOOP, **(loop or {})}}))
    return path


def child_env(jax_cache: str | None = None) -> dict:
    """The environment of a measured child: CPU JAX, this checkout first, and no compilation cache unless given."""
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    for k in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"):
        env.pop(k, None)
    env["VCRL_JAX_CACHE"] = jax_cache or "off"  # vcrl's default cache (vcrl.jaxsetup) would hide the compile
    return env


def run_child(
    cmd: list[str], stdout: Path, stderr: Path, env: dict | None = None, timeout: float | None = None
) -> tuple[int, float, float]:
    """Run one process; (exit status, wall seconds, peak RSS MiB of that process alone, from os.wait4)."""
    with open(stdout, "w") as fo, open(stderr, "w") as fe:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=fo, stderr=fe, env=env or child_env(), cwd=REPO)
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if deadline is not None and time.monotonic() > deadline:
                proc.kill()
                pid, status, ru = os.wait4(proc.pid, 0)
                break
            time.sleep(0.05)
        wall = time.perf_counter() - t0
    return os.waitstatus_to_exitcode(status), wall, ru.ru_maxrss / 1024.0  # ru_maxrss is in KiB on Linux


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def git_rev() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True)
        return out.stdout.strip() or "unknown"
    except OSError:
        return "unknown"


def fmt(x, nd: int = 4) -> str:
    """A table cell: '-' for None, yes/NO for booleans, thousands separators for integers."""
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "NO"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    if isinstance(x, int):
        return f"{x:,}"
    return str(x)


def table(header: list[str], rows: list[list]) -> str:
    """A markdown table."""
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(out + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows])


def replay_route(env, path: list[str], system: dict, obs, act) -> bool:
    """One episode of a route of MiniGrid subsystems in `env` (already reset, observation `obs`): each
    subsystem acts (`act(name, obs) -> action`) until the agent enters its exit cells within its T_c;
    MiniGrid's own termination elsewhere, or a spent horizon, fails.  `system` is the parsed system file."""
    subs = {c["name"]: c for c in system["subsystems"]}
    u = env.unwrapped
    for name in path:
        exit_cells = {tuple(c) for c in system["regions"][subs[name]["exit"]]["cells"]}
        for _ in range(subs[name].get("horizon", system["horizon"])):
            obs, _, terminated, truncated, _ = env.step(act(name, obs))
            if (int(u.agent_pos[0]), int(u.agent_pos[1])) in exit_cells:
                break
            if terminated or truncated:
                return False
        else:
            return False
    return True


def midtraining(spec, rng, fresh: bool = False):
    """A spec part-way through ICRL training, for the per-iteration overhead benchmarks: (spec, LoopState, task).

    With `fresh` (a generated layout's spec, every estimate 0) 60% of the subsystems get an estimate in
    [0.9, 1) and a sixth of those are converged (capped); a random_spec already has them.  Then sigma* in
    [0.95, 1] for a third of the subsystems, learning curves of two trainings with random gains (some stalled),
    and a task that asks for 90% of the best reach the caps allow."""
    from vcrl.hlm import build_hlm, max_reach
    from vcrl.icrl.state import LoopState, SubsystemRecord
    from vcrl.properties import Reach

    if fresh:
        lower, capped = {}, {}
        for c in spec.subsystems:
            trained = rng.random() < 0.6
            lower[c.name] = float(rng.uniform(0.9, 1.0)) if trained else 0.0
            capped[c.name] = bool(trained and rng.random() < 1 / 6)
        spec = spec.with_estimates(lower, capped)
    sigma = {c.name: float(rng.uniform(0.95, 1.0)) for c in spec.subsystems if rng.random() < 1 / 3}
    spec = spec.with_estimates(upper_bounds={k: max(v, spec.subsystem(k).estimate) for k, v in sigma.items()})
    base = build_hlm(spec)
    best = max_reach(base, base.upper).value
    spec = spec.with_delta(1.0 - 0.9 * best)
    state = LoopState(subsystems={})
    for c in spec.subsystems:
        v = c.estimate
        gain = float(rng.choice([0.0, 0.002, 0.05]))
        curve = [max(0.0, v - 2 * gain), max(0.0, v - gain), v] if v > 0 else []
        state.subsystems[c.name] = SubsystemRecord(curve=curve, capped=c.converged)
    return spec, state, Reach.from_delta(spec.task.delta)


def in_child(target, *args):
    """`target(*args, queue)` in a fresh spawned process, measured alone; what it puts on the queue."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=target, args=(*args, queue))
    proc.start()
    result = queue.get()
    proc.join()
    return result
