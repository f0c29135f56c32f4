"""What runs inside a worker process (process pool or Ray): its backend, built once, and the tasks.

A worker gets a picklable recipe for the backend, `(factory, config)`: a
top-level function and the run's resolved configuration (for vcrl's own
runs, `vcrl.experiment.build_backend` and config.yaml as a dict), so it
builds exactly the backend the driver has, and nothing but the recipe, the
tasks and their results crosses the wire.  The backend is kept for the
life of the process, keyed by the recipe: building it, and tracing PPO in
its first training, take seconds.

Before JAX is imported here, the worker takes vcrl's JAX settings
(`vcrl.jaxsetup`), the XLA thread limit among them, which every vcrl
process shares, the driver included, so that a task computes the same
numbers wherever it runs.
"""

from __future__ import annotations

import hashlib
import json
import os
import resource
import signal
import socket
import sys
from collections.abc import Callable
from typing import Any

from vcrl.icrl.backend import Backend
from vcrl.icrl.executor import EstimateTask, TrainResult, TrainTask, run_estimate, run_train
from vcrl.jaxsetup import OFF, jax_defaults
from vcrl.verify.estimate import Estimate

#: The backend recipe: factory(config) -> Backend
Factory = Callable[[dict], Backend]

_BACKENDS: dict[str, Backend] = {}


def recipe_key(factory: Factory, config: dict) -> str:
    """One key per recipe: the factory's qualified name and the configuration's canonical JSON."""
    text = json.dumps([factory.__module__, factory.__qualname__, config], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def backend(factory: Factory, config: dict) -> Backend:
    """This process's backend for the recipe, built on first use."""
    key = recipe_key(factory, config)
    if key not in _BACKENDS:
        os.environ.update(jax_defaults())
        _BACKENDS[key] = factory(config)
    return _BACKENDS[key]


#: The cores this process may run on, read before any pinning (`pin`)
CORES: tuple[int, ...] = tuple(sorted(os.sched_getaffinity(0))) if hasattr(os, "sched_getaffinity") else ()


def pin(slot: int | None) -> None:
    """Run this process on one core, `CORES[slot % len(CORES)]` (nothing for None, or where Linux's affinity
    call is missing).  Workers that share a machine each get their own core: unpinned, two JAX trainings on two
    cores took 6.2 s and 8.2 s for what one takes 3.5 s alone (their threads contend and migrate), pinned 3.2 s
    and 3.8 s (benchmarks/results/executors.md, process:2 against process:2:unpinned).  Pinning changes no number
    a task computes; `VCRL_PIN_WORKERS=off` turns it off (a machine shared with other work)."""
    if slot is not None and CORES and os.environ.get("VCRL_PIN_WORKERS", "").strip().lower() not in OFF:
        os.sched_setaffinity(0, {CORES[slot % len(CORES)]})


def start_pool_worker(counter) -> None:
    """A process-pool worker's initializer: its own core (slots handed out in start order by `counter`, a
    shared integer), and Ctrl-C left to the driver (SIGINT reaches the terminal's whole process group; the driver
    stops the pool, and a worker interrupted mid-task would only print a traceback)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with counter.get_lock():
        slot = counter.value
        counter.value += 1
    pin(slot)


def where() -> str:
    """This worker, for the records: host:pid."""
    return f"{socket.gethostname()}:{os.getpid()}"


def peak_rss_mib() -> float:
    """This process's peak resident memory so far, in MiB (Linux reports KiB, macOS bytes)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024 * 1024) if sys.platform == "darwin" else peak / 1024


def train(factory: Factory, config: dict, task: TrainTask, slot: int | None = None) -> TrainResult:
    """One training task in this worker (on core `slot`, see `pin`, where the executor hands out slots)."""
    pin(slot)
    result = run_train(backend(factory, config), task, where())
    return TrainResult(result.state, result.updates, result.seconds, result.worker, peak_rss_mib())


def estimate(factory: Factory, config: dict, task: EstimateTask, slot: int | None = None) -> Estimate:
    """One rollout estimate in this worker (on core `slot`)."""
    pin(slot)
    return run_estimate(backend(factory, config), task)


def probe(factory: Factory | None = None, config: dict | None = None) -> dict[str, Any]:
    """What the driver checks before any training: the worker imports this vcrl (its version), builds the run's
    backend from the recipe when given (kept for the tasks that follow), and where it is."""
    from vcrl import __version__

    if factory is not None and config is not None:
        backend(factory, config)
    return {"vcrl": __version__, "python": sys.version.split()[0], "worker": where()}
