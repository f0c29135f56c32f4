"""Executors: where ICRL's trainings and rollout estimates run (`--executor`).

- `local` (the default): in the driver's process (`vcrl.icrl.executor.LocalExecutor`);
- `process`: a spawned process pool on this machine (`vcrl.executors.process`);
- `ray`: Ray tasks on a cluster (`vcrl.executors.ray`, the optional extra `vcrl[ray]`).

Every executor runs the same task functions on a backend built from the same
recipe, so the same seed gives the same run on each.  `make_executor` checks
what it can before any training starts (Ray installed, the cluster reachable,
the workers import this vcrl) and raises `ExecutorError`, a one-line error,
when it cannot.
"""

from __future__ import annotations

import re

from vcrl.icrl.backend import Backend
from vcrl.icrl.executor import Executor, LocalExecutor

EXECUTORS = ("local", "process", "ray")
_RAISED = re.compile(r"^\s*((?:\w+\.)*\w+(?:Error|Exception|Exit): .*)$", re.MULTILINE)


class ExecutorError(RuntimeError):
    """An executor cannot run (a one-line reason, for the CLI's exit 2)."""


def one_line(exc: BaseException, limit: int = 300) -> str:
    """An exception's message on one line, shortened to `limit` characters.  A message that carries a remote
    traceback (Ray's task errors) gives its last `SomeError: message` line, the error that started it."""
    raised = [m.group(1) for m in _RAISED.finditer(str(exc))]
    text = " ".join((raised[-1] if raised else str(exc)).split()) or type(exc).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def check_version(info: dict, what: str) -> None:
    """A worker's probe answer (`vcrl.executors.worker.probe`) must name this vcrl's version."""
    from vcrl import __version__

    if info.get("vcrl") != __version__:
        raise ExecutorError(f"the {what} {info.get('worker')} runs vcrl {info.get('vcrl')}, this driver {__version__}")


def make_executor(
    kind: str,
    backend: Backend,
    factory=None,
    config: dict | None = None,
    workers: int | None = None,
    address: str | None = None,
) -> Executor:
    """The executor `kind` for a run whose backend is `backend`, built in workers as `factory(config)`."""
    if kind not in EXECUTORS:
        raise ExecutorError(f"unknown executor {kind!r}: choose one of {', '.join(EXECUTORS)}")
    if address is not None and kind != "ray":
        raise ExecutorError(f"--address names a Ray cluster: it needs --executor ray, not {kind}")
    if workers is not None and workers < 1:
        raise ExecutorError(f"--workers must be a positive integer, got {workers}")
    if kind == "local":
        return LocalExecutor(backend)
    if factory is None or config is None:
        raise ExecutorError(f"--executor {kind} needs a backend recipe (factory, config) to build its workers")
    if kind == "process":
        from vcrl.executors.process import ProcessExecutor

        return ProcessExecutor(factory, config, workers)
    from vcrl.executors.ray import RayExecutor

    return RayExecutor(factory, config, workers=workers, address=address)
