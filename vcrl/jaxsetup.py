"""JAX's settings for vcrl, applied before JAX is first imported: the CPU, and a persistent compilation cache.

Every module that imports JAX applies `jax_defaults()` to the environment
first.  They are defaults only, so what a user sets wins:

- `JAX_PLATFORMS=cpu` (vcrl runs on the CPU; set it to use an accelerator).
- `XLA_FLAGS` with XLA's CPU thread limit (`XLA_THREADS`: one intra-op
  thread, no multithreaded Eigen), in every vcrl process, the driver and
  the workers of `--executor process` and `ray` alike: the thread count may
  change how XLA splits a reduction, hence its floating-point result, and
  one setting everywhere makes a task compute the same numbers wherever it
  runs.  On vcrl's PPO networks the limit changed neither the trained
  parameters (bit for bit) nor the speed on a 2-core machine
  (benchmarks/results/executors.md); parallelism comes from the executors.
- JAX's persistent compilation cache in the user's cache directory,
  `$XDG_CACHE_HOME/vcrl/jax-<jax>-<jaxlib>` (default `~/.cache/...`), so that
  a second run of the same shapes loads the compiled PPO update, rollouts
  and policy tables instead of compiling them again (every compile of at
  least 0.1 s; the same executables, so results do not change).  The
  directory is keyed by the JAX and jaxlib versions; within it JAX keys each
  entry by the computation, the backend and the compiler flags.  The cache
  has a size cap (`JAX_COMPILATION_CACHE_MAX_SIZE`, 2 GiB), which turns on
  JAX's least-recently-used eviction and, with it, a file lock around every
  read and write, so concurrent runs never read an entry half-written
  (without the `filelock` package, which the lock needs, there is no cache).
  `VCRL_JAX_CACHE=off` turns the cache off; `VCRL_JAX_CACHE=DIR` puts it in
  DIR; a `JAX_COMPILATION_CACHE_DIR` of the user's own is left as it is.
"""

from __future__ import annotations

import importlib.util
import os
from importlib import metadata
from pathlib import Path

CACHE_MAX_BYTES = 2 * 1024**3
XLA_THREADS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
MIN_COMPILE_SECS = 0.1
OFF = ("0", "off", "false", "no", "none")


def cache_dir() -> Path | None:
    """Where the compilation cache goes (None when turned off)."""
    chosen = os.environ.get("VCRL_JAX_CACHE", "").strip()
    if chosen.lower() in OFF:
        return None
    if chosen:
        return Path(chosen).expanduser()
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    versions = []
    for pkg in ("jax", "jaxlib"):
        try:
            versions.append(metadata.version(pkg))
        except metadata.PackageNotFoundError:
            versions.append("unknown")
    return base / "vcrl" / f"jax-{versions[0]}-{versions[1]}"


def jax_defaults() -> dict[str, str]:
    """vcrl's JAX settings as environment variables, those the user has set left out: apply them with
    `os.environ.update(jax_defaults())` before `import jax`.  Once applied, later calls find them set and
    return {} without looking at the disk."""
    out = {"JAX_PLATFORMS": "cpu", "XLA_FLAGS": XLA_THREADS}
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ and importlib.util.find_spec("filelock"):
        where = cache_dir()  # None: turned off; without filelock (JAX's eviction lock) there is no shared cache
        if where is not None and _writable(where):
            out["JAX_COMPILATION_CACHE_DIR"] = str(where)
            out["JAX_COMPILATION_CACHE_MAX_SIZE"] = str(CACHE_MAX_BYTES)
            # JAX caches only compiles of at least 1 s by default; vcrl's policy tables and rollouts compile in
            # 0.1-1 s each, and a run has a dozen of them
            out["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(MIN_COMPILE_SECS)
    return {k: v for k, v in out.items() if k not in os.environ}


def _writable(where: Path) -> bool:
    """Make the directory; False when it cannot be made (then vcrl runs without the cache rather than fail)."""
    try:
        where.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return True
