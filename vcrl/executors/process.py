"""`--executor process`: the tasks on a pool of worker processes on this machine.

The pool uses the *spawn* start method: JAX is multithreaded and a forked
child of a process that has started JAX's threads can deadlock.  Each worker
builds the backend once (`vcrl.executors.worker`), runs on a core of its
own (`worker.pin`), and inherits the driver's environment, vcrl's XLA thread
limit included (`vcrl.jaxsetup`), so its numbers are the driver's.

Workers ignore Ctrl-C: the driver handles it and stops them (`close`).
A worker that dies mid-task (killed, out of memory) breaks the pool: the
pool is started again and every task without a result is submitted again,
up to `max_retries` times.  Tasks are pure functions of their fields, so a
retried task returns what the first try would have.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from vcrl.executors import ExecutorError, check_version, one_line
from vcrl.executors import worker as worker_module
from vcrl.executors.worker import Factory
from vcrl.icrl.executor import EstimateTask, TrainResult, TrainTask
from vcrl.verify.estimate import Estimate

PROBE_TIMEOUT_S = 300.0  # a spawned worker imports vcrl (and NumPy, SciPy) before it answers


class ProcessExecutor:
    """A spawned process pool of `workers` processes (default: the machine's cores)."""

    name = "process"

    def __init__(self, factory: Factory, config: dict, workers: int | None = None, max_retries: int = 3):
        self.factory, self.config = factory, config
        self.workers = int(workers or os.cpu_count() or 1)
        self.max_retries = max_retries
        self.restarts = 0  # pools started again after a worker died
        self._pool: ProcessPoolExecutor | None = None
        self._start()
        try:
            probe = self._pool_or_start().submit(worker_module.probe, factory, config)
            info = probe.result(timeout=PROBE_TIMEOUT_S)
        except Exception as exc:
            self.close()
            raise ExecutorError(
                f"a process worker could not start, import vcrl and build the backend ({one_line(exc)})"
            ) from None
        check_version(info, "process worker")

    def _start(self) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._pool = ProcessPoolExecutor(
            self.workers, mp_context=ctx, initializer=worker_module.start_pool_worker, initargs=(ctx.Value("i", 0),)
        )

    def _pool_or_start(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._start()
        assert self._pool is not None
        return self._pool

    def pids(self) -> list[int]:
        """The worker processes' ids (for a test that kills one)."""
        procs = getattr(self._pool, "_processes", None) or {}
        return list(procs)

    def _run(self, fn: Callable[..., Any], tasks: Sequence[Any]) -> list[Any]:
        results: list[Any] = [None] * len(tasks)
        todo = list(range(len(tasks)))
        tries = 0
        while todo:
            pool = self._pool_or_start()
            futures: dict[int, Future] = {i: pool.submit(fn, self.factory, self.config, tasks[i]) for i in todo}
            died = []
            for i, future in futures.items():
                try:
                    results[i] = future.result()
                except BrokenProcessPool:
                    died.append(i)
            if died:
                tries += 1
                if tries > self.max_retries:
                    self.close()
                    names = ", ".join(tasks[i].name for i in died)
                    raise ExecutorError(f"process workers died {tries} times running {names}; giving up")
                pool.shutdown(wait=True, cancel_futures=True)
                self._pool = None
                self.restarts += 1
            todo = died
        return results

    def train(self, tasks: Sequence[TrainTask]) -> list[TrainResult]:
        return self._run(worker_module.train, tasks)

    def estimate(self, tasks: Sequence[EstimateTask]) -> list[Estimate]:
        return self._run(worker_module.estimate, tasks)

    def close(self) -> None:
        """Stop the workers at once, a task still running included (after Ctrl-C, or an error in the driver)."""
        if self._pool is not None:
            for proc in list((getattr(self._pool, "_processes", None) or {}).values()):
                if proc.is_alive():
                    proc.terminate()
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
