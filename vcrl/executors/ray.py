"""`--executor ray`: the tasks as Ray tasks, on a cluster (`--address`) or on a Ray instance started here.

Ray is an optional extra (`pip install 'vcrl[ray]'`); nothing else in vcrl
imports it.  Before any training the executor checks, and says in one line
when it cannot go on: that Ray is installed, that the cluster at
`--address` answers (a TCP connection to its host and port first, so an
unreachable address fails in seconds, not after Ray's own minute of
retries), and that a worker imports this very vcrl and builds the run's
backend (a probe task).

Each task needs one CPU; a worker builds the backend once from the recipe
(`vcrl.executors.worker`), which travels once, in Ray's object store.  The
driver's XLA settings travel in the tasks' runtime environment, so workers
compute the driver's numbers.  A worker that dies mid-task is retried by
Ray itself (`max_retries`, for system failures only: an exception raised by
the task is not retried, it is a bug to report).
"""

from __future__ import annotations

import os
import socket
from collections.abc import Sequence
from typing import Any
from urllib.parse import urlsplit

from vcrl.executors import ExecutorError, check_version, one_line
from vcrl.executors import worker as worker_module
from vcrl.executors.worker import Factory
from vcrl.icrl.executor import EstimateTask, TrainResult, TrainTask
from vcrl.jaxsetup import jax_defaults
from vcrl.verify.estimate import Estimate

PROBE_TIMEOUT_S = 300.0
CONNECT_TIMEOUT_S = 5.0
#: Environment variables a worker takes from the driver: those that decide what JAX computes
SHARED_ENV = ("JAX_PLATFORMS", "XLA_FLAGS")


def check_address(address: str) -> None:
    """Fail fast, in one line, when `address` (HOST:PORT or ray://HOST:PORT; 'auto' and 'local' are Ray's own) does
    not accept a TCP connection."""
    if address in ("auto", "local"):
        return
    parts = urlsplit(address if "://" in address else f"gcs://{address}")
    try:
        host, port = parts.hostname, parts.port
    except ValueError:
        host, port = None, None
    if not host or port is None:
        raise ExecutorError(f"--address {address!r} is not HOST:PORT, ray://HOST:PORT, auto or local")
    try:
        with socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        raise ExecutorError(f"cannot reach a Ray cluster at {address}: {one_line(exc)}") from None


class RayExecutor:
    """Ray tasks of one CPU each; `workers` is how many run at once (default: the cluster's CPUs)."""

    name = "ray"

    def __init__(
        self,
        factory: Factory,
        config: dict,
        workers: int | None = None,
        address: str | None = None,
        max_retries: int = 3,
        runtime_env: dict | None = None,
    ):
        try:
            import ray
        except ImportError:
            raise ExecutorError("--executor ray needs Ray, an optional extra: pip install 'vcrl[ray]'") from None
        self._ray = ray
        if address is not None:
            check_address(address)
        self._owned = False  # this executor connected (ray.init), so it disconnects (close)
        self._local = False  # ... to a Ray instance it started on this machine, whose cores it may hand out
        if not ray.is_initialized():
            try:
                ray.init(
                    address=address,
                    num_cpus=(workers or os.cpu_count() or 1) if address is None else None,
                    include_dashboard=False,
                    log_to_driver=False,
                    configure_logging=False,
                )
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise ExecutorError(
                    f"cannot connect to Ray at {address or 'a new local instance'}: {one_line(exc)}"
                ) from None
            self._owned, self._local = True, address is None
        self.workers = int(workers or max(1, int(ray.cluster_resources().get("CPU", 1))))
        os.environ.update(jax_defaults())
        env = dict(runtime_env or {})
        env["env_vars"] = {k: os.environ[k] for k in SHARED_ENV if k in os.environ} | dict(env.get("env_vars") or {})
        options: dict[str, Any] = {"num_cpus": 1, "runtime_env": env}
        self._probe = ray.remote(worker_module.probe).options(max_retries=0, **options)
        self._train = ray.remote(worker_module.train).options(max_retries=max_retries, **options)
        self._estimate = ray.remote(worker_module.estimate).options(max_retries=max_retries, **options)
        self._recipe = (ray.put(factory), ray.put(config))  # into the object store once; resolved in the worker
        try:
            info = ray.get(self._probe.remote(*self._recipe), timeout=PROBE_TIMEOUT_S)
        except Exception as exc:
            self.close()
            raise ExecutorError(f"a Ray worker cannot import vcrl and build the backend ({one_line(exc)})") from None
        check_version(info, "Ray worker")

    def _run(self, remote, tasks: Sequence[Any]) -> list[Any]:
        ray = self._ray
        # on a Ray instance of its own (this machine), a batch that runs all at once gets a core per task
        # (worker.pin); on a cluster, whose nodes' cores are unknown here, or with more tasks than workers (a slot
        # would be reused while its first task still runs), Ray and the OS place them
        pinned = self._local and len(tasks) <= self.workers
        slots = [i if pinned else None for i in range(len(tasks))]
        refs = [remote.remote(*self._recipe, t, s) for t, s in zip(tasks, slots, strict=True)]
        try:
            return list(ray.get(refs))
        except ray.exceptions.RayTaskError:  # the task itself raised: its error, as Ray re-raises it
            raise
        except ray.exceptions.RayError as exc:  # a worker or node lost beyond the retries
            raise ExecutorError(f"a Ray task was lost ({one_line(exc)})") from None

    def train(self, tasks: Sequence[TrainTask]) -> list[TrainResult]:
        return self._run(self._train, tasks)

    def estimate(self, tasks: Sequence[EstimateTask]) -> list[Estimate]:
        return self._run(self._estimate, tasks)

    def close(self) -> None:
        if self._owned and self._ray.is_initialized():
            self._ray.shutdown()
        self._owned = False
