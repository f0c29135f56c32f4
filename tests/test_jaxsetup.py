"""vcrl's JAX settings (vcrl.jaxsetup): the CPU and the persistent compilation cache, applied before JAX is
imported, left to the user where the user set them; and, in real processes, a cache that is filled by the
first run and changes no result of the second."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

from test_icrl_common import TWO_ROOMS, cli_env, write_yaml

from vcrl import jaxsetup

REPO = Path(__file__).resolve().parent.parent


def test_defaults_name_a_cache_keyed_by_the_jax_versions(monkeypatch, tmp_path):
    from importlib import metadata

    for k in (
        "VCRL_JAX_CACHE",
        "JAX_COMPILATION_CACHE_DIR",
        "JAX_COMPILATION_CACHE_MAX_SIZE",
        "JAX_PLATFORMS",
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
        "XLA_FLAGS",
    ):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    out = jaxsetup.jax_defaults()
    where = tmp_path / "vcrl" / f"jax-{metadata.version('jax')}-{metadata.version('jaxlib')}"
    assert out == {
        "JAX_PLATFORMS": "cpu",
        "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",  # one thread everywhere
        "JAX_COMPILATION_CACHE_DIR": str(where),
        "JAX_COMPILATION_CACHE_MAX_SIZE": str(2 * 1024**3),  # a cap turns on JAX's eviction and its file lock
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.1",
    }
    assert where.is_dir()


def test_what_the_user_set_wins_and_off_turns_the_cache_off(monkeypatch, tmp_path):
    monkeypatch.setenv("JAX_PLATFORMS", "cuda")
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "mine"))
    assert jaxsetup.jax_defaults() == {}
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
    monkeypatch.setenv("VCRL_JAX_CACHE", "off")
    assert jaxsetup.jax_defaults() == {}
    monkeypatch.setenv("VCRL_JAX_CACHE", str(tmp_path / "chosen"))
    assert jaxsetup.jax_defaults()["JAX_COMPILATION_CACHE_DIR"] == str(tmp_path / "chosen")


def test_an_unwritable_cache_directory_means_no_cache(monkeypatch, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("VCRL_JAX_CACHE", str(blocker / "cache"))
    assert "JAX_COMPILATION_CACHE_DIR" not in jaxsetup.jax_defaults()


def test_the_settings_reach_jax_before_it_is_imported(tmp_path):
    code = "import vcrl.learn.ppo, jax; print(jax.config.jax_compilation_cache_dir); print(jax.default_backend())"
    env = cli_env({"VCRL_JAX_CACHE": str(tmp_path / "c")})
    for k in ("JAX_COMPILATION_CACHE_DIR", "JAX_PLATFORMS"):
        env.pop(k, None)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=REPO, check=True)
    assert out.stdout.split() == [str(tmp_path / "c"), "cpu"]


def test_a_second_run_loads_the_compiled_update_and_ends_the_same(tmp_path):
    """Two real `vcrl run` processes on one new cache directory: the first writes entries, the second (which
    reads them) writes the same summary and byte-identical policy files; the cache is JAX's own format."""
    cache = tmp_path / "cache"
    cfg = write_yaml(
        tmp_path / "c.yaml",
        {
            "ppo": {"n_envs": 8, "n_steps": 32, "n_epochs": 2, "minibatch_size": 128},
            "loop": {"n_train": 2048, "n_max": 4096, "rollouts": 20, "estimate_rollouts": 20},
        },
    )
    # every compile is cached (by default only those of 0.1 s or more, a set that moves with the machine's load)
    env = cli_env({"VCRL_JAX_CACHE": str(cache), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"})
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    results = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        cmd = [sys.executable, "-m", "vcrl.cli", "run", str(TWO_ROOMS), "--config", str(cfg), "--out", str(out)]
        proc = subprocess.run(cmd + ["--json", "--no-report"], capture_output=True, text=True, env=env, cwd=REPO)
        assert proc.returncode == 0, proc.stderr[-2000:]
        summary = json.loads(proc.stdout)
        policies = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted((out / "policies").iterdir())}
        entries = sorted(p.name for p in cache.glob("*-cache"))
        results.append((summary, policies, entries))
        if k == 0:
            assert entries, "the first run compiled nothing into the cache"
    (s0, p0, e0), (s1, p1, e1) = results
    keys = ("status", "iterations", "total_steps", "path", "guaranteed_success", "subsystems")
    assert {k: s0[k] for k in keys} == {k: s1[k] for k in keys}
    assert p0 == p1
    assert e1 == e0  # the second run found every computation it compiles already there
