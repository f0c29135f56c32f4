"""Batched ICRL and its executors (issue 17): the same seed gives the same run on every executor and batch size 1
gives the sequential loop's record; a worker killed mid-task is retried and the run ends identical; bad executor
input is one line and exit 2, before any training.

Oracles: the committed record of the sequential loop (`benchmarks/results/labyrinth-seed0`, written before
batching existed, by `bench_icrl.py`), and runs on the in-process executor compared file by file
(`assert_same_run`: summary, every iteration line, checkpoint, policy arrays bit for bit).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest
from hypothesis import given
from hypothesis import strategies as st
from test_cli_run import assert_one_line_error
from test_icrl_common import (
    REPO,
    assert_same_run,
    cli_env,
    main_inprocess,
    read_iterations,
    record_tolerance,
    vcrl_cmd,
)

from vcrl import experiment
from vcrl.executors import ExecutorError
from vcrl.icrl.loop import choose_batch

SEED0 = REPO / "benchmarks" / "results" / "labyrinth-seed0"  # vcrl's defaults, sequential, before batching


def _run(out: Path, *extra) -> None:
    rc, _, err = main_inprocess("run", "labyrinth", "--seed", 0, "--out", out, "--no-report", *extra)
    assert rc == 0, err


@pytest.fixture(scope="module")
def local_batch2(tmp_path_factory) -> Path:
    """The reference: labyrinth seed 0, loop.batch 2, in process."""
    out = tmp_path_factory.mktemp("local") / "run"
    _run(out, "--batch", 2)
    return out


def _vcrl_process(*args, cwd: Path = REPO) -> None:
    """`vcrl ARGS` as a process of its own, which must succeed."""
    r = subprocess.run(vcrl_cmd(*args), capture_output=True, text=True, cwd=cwd, env=cli_env(), timeout=600)
    assert r.returncode == 0, r.stderr


def _config(batch: int) -> dict:
    return experiment.resolve("labyrinth", {"loop": {"batch": batch}}, 0, None)


# ---------------------------------------------------------------- the batch


@given(
    gaps=st.dictionaries(st.sampled_from([f"c{i}" for i in range(8)]), st.floats(-1, 1), min_size=1),
    pending=st.lists(st.sampled_from([f"c{i}" for i in range(8)]), unique=True, max_size=3),
    k=st.integers(1, 5),
)
def test_a_batch_starts_with_the_sequential_choice_then_pending_then_the_largest_gaps(gaps, pending, k):
    names = [f"c{i}" for i in range(8)]
    first = max(gaps, key=lambda n: (gaps[n], -names.index(n)))
    batch = choose_batch(first, gaps, pending, k, names)
    assert batch[0] == first and len(batch) == len(set(batch)) <= k
    open_ = [n for n in gaps if gaps[n] > 1e-12 and n != first]
    rest = [n for n in pending if n != first] + sorted(
        (n for n in open_ if n not in pending), key=lambda n: (-gaps[n], names.index(n))
    )
    assert batch[1:] == rest[: k - 1]  # by hand: pending first, then gaps in decreasing order, ties in layout order


def test_batch_one_is_the_sequential_loop_of_the_committed_record(tmp_path):
    """loop.batch 1 (the default) reproduces the record the sequential loop wrote: trainings, steps, routes,
    guarantees, and no `batch` field."""
    out = tmp_path / "run"
    _run(out, "--batch", 1)
    want = [json.loads(x) for x in (SEED0 / "iterations.jsonl").read_text().splitlines()]
    got = read_iterations(out)
    keys = ("iteration", "trained", "steps_trained", "total_steps", "planned_route", "route", "caps")
    assert [{k: r[k] for k in keys} for r in got] == [{k: r[k] for k in keys} for r in want]
    for a, b in zip(got, want, strict=True):
        assert a["guaranteed_success"] == pytest.approx(b["guaranteed_success"], abs=record_tolerance(1e-9))
        assert "batch" not in a
    assert json.loads((out / "summary.json").read_text())["status"] == "satisfied"


def test_batch_two_trains_two_subsystems_per_iteration_and_records_them(local_batch2):
    lines = read_iterations(local_batch2)
    summary = json.loads((local_batch2 / "summary.json").read_text())
    assert summary["status"] == "satisfied"
    seq = [json.loads(x) for x in (SEED0 / "iterations.jsonl").read_text().splitlines()]
    assert len(lines) < len(seq)  # fewer iterations than one training each
    for r in lines:
        batch = r["batch"]
        assert list(batch)[0] == r["trained"] and sum(batch.values()) == r["steps_trained"]
        assert 1 <= len(batch) <= 2
    assert any(len(r["batch"]) == 2 for r in lines)
    # the steps each subsystem has are what its batches trained it
    totals: dict[str, int] = {}
    for r in lines:
        for n, k in r["batch"].items():
            totals[n] = totals.get(n, 0) + k
    assert {n: s["steps"] for n, s in lines[-1]["subsystems"].items() if s["steps"]} == totals


def test_a_batch_that_does_not_add_up_is_refused_when_the_run_is_read(local_batch2, tmp_path):
    import shutil

    from vcrl.rundir import RunDir, RunDirError

    copy = tmp_path / "copy"
    shutil.copytree(local_batch2, copy)
    lines = (copy / "iterations.jsonl").read_text().splitlines()
    first = json.loads(lines[0])
    name = next(iter(first["batch"]))
    first["batch"][name] += 1
    (copy / "iterations.jsonl").write_text("\n".join([json.dumps(first), *lines[1:]]) + "\n")
    with pytest.raises(RunDirError, match="the batch"):
        RunDir.open(copy).iterations()


# ---------------------------------------------------------------- same seed, same run, on every executor


def test_the_process_executor_gives_the_local_run(local_batch2, tmp_path):
    out = tmp_path / "run"
    _run(out, "--batch", 2, "--executor", "process", "--workers", 2)
    assert_same_run(local_batch2, out)


def test_the_ray_executor_gives_the_local_run(local_batch2, ray_cluster, tmp_path):
    """A real `vcrl run` process on the test run's Ray instance (`--address`)."""
    out = tmp_path / "run"
    args = ["run", "labyrinth", "--seed", 0, "--out", out, "--no-report", "--batch", 2]
    _vcrl_process(*args, "--executor", "ray", "--address", ray_cluster, cwd=tmp_path)
    assert_same_run(local_batch2, out)


def test_a_run_killed_locally_resumes_on_the_process_executor_to_the_same_end(local_batch2, tmp_path):
    """The executor is not part of a run's configuration: SIGKILL a local run after its first checkpoint, resume
    it with `--executor process`, and it ends as the uninterrupted local run."""
    out = tmp_path / "run"
    args = ["run", "labyrinth", "--seed", 0, "--out", out, "--no-report", "--batch", 2]
    proc = subprocess.Popen(vcrl_cmd(*args), cwd=REPO, env=cli_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 300
    while not (out / "state.json").exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL  # killed mid-run, not finished
    assert json.loads((out / "state.json").read_text())["status"] is None
    _vcrl_process("run", "--resume", out, "--no-report", "--executor", "process")
    assert_same_run(local_batch2, out)


def test_a_resume_refused_by_its_checks_starts_no_worker(local_batch2, tmp_path):
    """A run directory that fails its checks (a train.csv row out of order) is refused, one line and exit 2,
    before any worker starts: a worker left running would hold the terminal's pipes and the command would hang."""
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(local_batch2, copy)
    lines = (copy / "train.csv").read_text().splitlines(keepends=True)
    (copy / "train.csv").write_text("".join([lines[0], lines[2], lines[1], *lines[3:]]))
    r = subprocess.run(
        vcrl_cmd("run", "--resume", copy, "--no-report", "--executor", "process"),
        capture_output=True,
        text=True,
        cwd=REPO,
        env=cli_env(),
        timeout=120,
    )
    assert r.returncode == 2 and len(r.stderr.splitlines()) == 1 and "train.csv" in r.stderr, r.stderr


def test_ctrl_c_on_the_process_executor_exits_130_cleanly_and_resumes_to_the_same_end(local_batch2, tmp_path):
    """SIGINT to the whole process group, as a terminal's Ctrl-C, while the workers train: exit 130, no
    traceback from the driver or a worker, no worker left running; the run then resumes to the uninterrupted end."""
    out = tmp_path / "run"
    args = ["run", "labyrinth", "--seed", 0, "--out", out, "--no-report", "--batch", 2, "--executor", "process"]
    proc = subprocess.Popen(
        vcrl_cmd(*args),
        cwd=REPO,
        env=cli_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    assert proc.stderr is not None
    lines = []
    for line in proc.stderr:  # the progress lines: wait for the second batch's trainings to start
        lines.append(line)
        if "iteration 2: training" in line:
            break
    workers = [p.pid for p in psutil.Process(proc.pid).children(recursive=True)]
    time.sleep(1.0)
    os.killpg(proc.pid, signal.SIGINT)
    rest = proc.stderr.read()
    proc.wait(timeout=120)
    err = "".join(lines) + rest
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert workers  # the pool's workers and multiprocessing's resource tracker, which goes once the driver has gone
    alive = []
    for pid in workers:
        try:
            psutil.Process(pid).wait(timeout=10)
        except psutil.NoSuchProcess:
            pass
        except psutil.TimeoutExpired:
            alive.append(pid)
    assert not alive, [" ".join(psutil.Process(p).cmdline()) for p in alive]
    _vcrl_process("run", "--resume", out, "--no-report")
    assert_same_run(local_batch2, out)


# ---------------------------------------------------------------- a worker killed mid-task


def _kill_when(find, killed: list, timeout: float = 120.0):
    """A thread that waits until `find()` names a live process, lets it work a moment, and SIGKILLs it."""

    def run():
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            pid = find()
            if pid is not None:
                time.sleep(0.5)
                try:
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                except ProcessLookupError:
                    continue
                return
            time.sleep(0.05)

    t = threading.Thread(target=run, daemon=True)
    return t


def test_a_killed_process_worker_is_retried_and_the_run_is_the_same(local_batch2, tmp_path):
    from vcrl.executors.process import ProcessExecutor

    config = _config(2)
    executor = ProcessExecutor(experiment.build_backend, config, workers=2)
    killed: list[int] = []
    killer = _kill_when(lambda: (executor.pids() or [None])[0], killed)

    def on_event(ev):
        if ev["event"] == "train" and ev["iteration"] == 2 and not killer.is_alive() and not killed:
            killer.start()

    out = tmp_path / "run"
    experiment.run(config, out, on_event, executor=executor)
    killer.join(timeout=5)
    assert killed and executor.restarts >= 1
    assert_same_run(local_batch2, out)


def _ray_training_worker() -> int | None:
    for p in psutil.process_iter(["cmdline"]):
        cmd = " ".join(p.info["cmdline"] or [])
        if cmd.startswith("ray::train"):
            return p.pid
    return None


def test_a_killed_ray_worker_is_retried_and_the_run_is_the_same(local_batch2, ray_cluster, tmp_path):
    from vcrl.executors.ray import RayExecutor

    config = _config(2)
    executor = RayExecutor(experiment.build_backend, config)
    killed: list[int] = []
    killer = _kill_when(_ray_training_worker, killed)

    def on_event(ev):
        if ev["event"] == "train" and ev["iteration"] == 2 and not killer.is_alive() and not killed:
            killer.start()

    out = tmp_path / "run"
    experiment.run(config, out, on_event, executor=executor)
    killer.join(timeout=5)
    assert killed  # a worker died mid-training; Ray ran its task again
    assert_same_run(local_batch2, out)


# ---------------------------------------------------------------- bad input: one line, exit 2, nothing trained


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_unreachable_address_is_one_line_before_any_training(tmp_path):
    out = tmp_path / "run"
    port = _free_port()
    t0 = time.monotonic()
    rc, stdout, stderr = main_inprocess(
        "run", "labyrinth", "--out", out, "--executor", "ray", "--address", f"127.0.0.1:{port}"
    )
    assert_one_line_error(rc, stdout, stderr, f"cannot reach a Ray cluster at 127.0.0.1:{port}")
    assert not out.exists() and time.monotonic() - t0 < 60


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--address", "127.0.0.1:1"], "--address names a Ray cluster: it needs --executor ray"),
        (["--workers", "2"], "--workers sizes a process pool or Ray"),
        (["--executor", "ray", "--address", "nowhere"], "is not HOST:PORT"),
        (["--executor", "threads"], "invalid choice: 'threads'"),
        (["--batch", "0"], "must be at least 1"),
    ],
)
def test_bad_executor_flags_are_one_line(tmp_path, args, needle):
    out = tmp_path / "run"
    rc, stdout, stderr = main_inprocess("run", "labyrinth", "--out", out, *args)
    assert_one_line_error(rc, stdout, stderr, needle)
    assert not out.exists()


def test_executor_ray_without_ray_installed_is_one_line(tmp_path):
    """A Python where `import ray` fails (a `ray` package that raises, first on the path, stands for it)."""
    fake = tmp_path / "site" / "ray"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError(\"No module named 'ray'\")\n")
    out = tmp_path / "run"
    env = cli_env({"PYTHONPATH": f"{fake.parent}{os.pathsep}{REPO}"})
    r = subprocess.run(
        vcrl_cmd("run", "labyrinth", "--out", out, "--executor", "ray"),
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
        timeout=300,
    )
    assert r.returncode == 2, r.stderr
    assert r.stderr.splitlines() == [
        "vcrl: error: --executor ray needs Ray, an optional extra: pip install 'vcrl[ray]'"
    ]
    assert not out.exists()


def test_a_ray_worker_that_cannot_import_vcrl_is_one_line(ray_cluster, tmp_path):
    """Workers whose vcrl is another one, broken (first on their PYTHONPATH): the probe says so, before any
    training, in one line naming the worker's own error."""
    from vcrl.executors.ray import RayExecutor

    broken = tmp_path / "broken" / "vcrl"
    broken.mkdir(parents=True)
    (broken / "__init__.py").write_text('raise ImportError("this vcrl is broken")\n')
    with pytest.raises(ExecutorError) as err:
        RayExecutor(experiment.build_backend, _config(2), runtime_env={"env_vars": {"PYTHONPATH": str(broken.parent)}})
    message = str(err.value)
    assert "\n" not in message
    assert (
        message.startswith("a Ray worker cannot import vcrl and build the backend") and "this vcrl is broken" in message
    )


def test_the_executors_need_no_ray_for_local_and_process():
    """`vcrl.executors` and its process pool import no Ray: the extra stays optional."""
    code = (
        "import sys; import vcrl.executors, vcrl.executors.process, vcrl.executors.worker; print('ray' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True)
    assert out.stdout.strip() == "False"
