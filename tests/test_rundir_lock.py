"""One process at a time on a run directory (issue 28, item 5): two real processes, the second refused.

The old code let two `vcrl run --resume` of one directory both write it and exit 0.  Now `vcrl run`, `--resume`,
`vcrl report` and `vcrl verify` hold an exclusive lock (fcntl.flock on DIR/run.lock, the holder's pid in it); a
second process exits 2 with "run directory in use by pid N" and writes nothing.

To hold the first process inside its lock without timing it, its system file's target region is a predicate in a
module that, in a process started with VCRL_TEST_GATE=FIFO, opens that FIFO and reads it to its end once: the
test's opening of the writing end returns when the first process has reached the gate (an event, no sleep), and
the first process goes on when the test closes it.  A resume takes the lock before it rebuilds the system (and so
before the predicate runs), so at the gate the lock is held.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
from test_cli_run import assert_one_line_error, snapshot
from test_icrl_common import REPO, cli_env, main_inprocess, run_vcrl, vcrl_cmd

fcntl = pytest.importorskip("fcntl")  # POSIX: flock and FIFOs

MODULE = "vcrl_test_lock_gate"
GATE = '''\
import os

_passed = False


def goal(s):
    """FrozenLake's goal; with VCRL_TEST_GATE set, the first call waits until the test closes that FIFO."""
    global _passed
    gate = os.environ.get("VCRL_TEST_GATE")
    if gate and not _passed:
        _passed = True
        with open(gate) as f:
            f.read()
    return s == 15
'''
SYSTEM = f"""\
name: lake-lock
env: {{id: FrozenLake-v1, kwargs: {{map_name: 4x4, is_slippery: true}}}}
model: toy-text
delta: 0.3
initial: start
target: goal
failure: holes
regions:
  start: {{states: [0]}}
  goal: {{predicate: "{MODULE}:goal"}}
  holes: {{states: [5, 7, 11, 12]}}
subsystems:
  - {{name: walk, entry: start, exit: goal, horizon: 100}}
"""
WAIT = 120.0  # seconds a process may take to reach the gate (it imports gymnasium and builds the model first)


@pytest.fixture(scope="module")
def lake(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("lock")
    mods = tmp / "mods"
    mods.mkdir()
    (mods / f"{MODULE}.py").write_text(GATE)
    system = tmp / "lake.yaml"
    system.write_text(SYSTEM)
    sys.path.insert(0, str(mods))
    try:
        run = tmp / "run"
        rc, _, err = main_inprocess("run", system, "--trainer", "optimal", "--out", run, "--no-report")
        assert rc == 0, err
        assert not (run / "run.lock").exists()  # released (and removed) when the run ended
        yield SimpleNamespace(run=run, system=system, env={"PYTHONPATH": f"{REPO}{os.pathsep}{mods}"})
    finally:
        sys.path.remove(str(mods))
        sys.modules.pop(MODULE, None)


def at_the_gate(args: list, fifo: Path, env: dict) -> tuple[subprocess.Popen, int]:
    """Start `vcrl ARGS` gated on `fifo`; return once it waits at the gate, with the FIFO's writing end."""
    proc = subprocess.Popen(
        vcrl_cmd(*args),
        cwd=REPO,
        env=cli_env({**env, "VCRL_TEST_GATE": str(fifo)}),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    opened: dict[str, int] = {}
    opener = threading.Thread(target=lambda: opened.setdefault("fd", os.open(fifo, os.O_WRONLY)), daemon=True)
    opener.start()  # os.open of a FIFO's writing end returns when a reader has opened it: the process is at the gate
    deadline = time.monotonic() + WAIT
    while opener.is_alive() and proc.poll() is None and time.monotonic() < deadline:
        opener.join(0.1)
    if "fd" not in opened:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"the process did not reach the gate (exit {proc.returncode}): {err[-500:]}")
    return proc, opened["fd"]


def fifo_in(tmp_path: Path) -> Path:
    fifo = tmp_path / "gate"
    os.mkfifo(fifo)
    return fifo


def test_a_second_process_is_refused_while_a_resume_holds_the_lock(lake, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(lake.run, run)
    before = snapshot(run)
    first, gate = at_the_gate(["run", "--resume", run, "--no-report", "--json"], fifo_in(tmp_path), lake.env)
    try:
        assert (run / "run.lock").read_text().strip() == str(first.pid)
        held = snapshot(run)
        for args in (["run", "--resume", run, "--no-report"], ["report", run], ["verify", run]):
            r = run_vcrl(*args, env=lake.env)
            assert_one_line_error(
                r.returncode, r.stdout, r.stderr, f"run directory in use by pid {first.pid}", str(run)
            )
            assert snapshot(run) == held  # the second process wrote nothing
    finally:
        os.close(gate)  # the first process goes on
    out, err = first.communicate(timeout=WAIT)
    assert first.returncode == 0, err
    assert not (run / "run.lock").exists()
    # whole: the resumed finished run is the run as it was, and it verifies
    assert json.loads(out) == json.loads(before["summary.json"])
    assert snapshot(run) == before
    r = run_vcrl("verify", run, "--json", env=lake.env)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["verified"] is True


def test_a_new_run_into_a_locked_directory_writes_nothing(lake, tmp_path):
    """This process holds the lock of an empty directory; `vcrl run --out` there is refused before config.yaml."""
    from vcrl.rundir import RunDir

    out = tmp_path / "new"
    out.mkdir()
    with RunDir(out).lock():
        r = run_vcrl("run", lake.system, "--trainer", "optimal", "--out", out, "--no-report", env=lake.env)
        assert_one_line_error(r.returncode, r.stdout, r.stderr, f"run directory in use by pid {os.getpid()}")
        assert not (out / "config.yaml").exists() and (out / "run.lock").read_text().strip() == str(os.getpid())
    assert not (out / "run.lock").exists()
    rc, _, err = main_inprocess("run", lake.system, "--trainer", "optimal", "--out", out, "--no-report")
    assert rc == 0, err  # free again: the run is made


def test_ctrl_c_releases_the_lock(lake, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(lake.run, run)
    first, gate = at_the_gate(["run", "--resume", run, "--no-report"], fifo_in(tmp_path), lake.env)
    try:
        first.send_signal(signal.SIGINT)
        _, err = first.communicate(timeout=WAIT)
    finally:
        os.close(gate)
    assert first.returncode == 130 and err.rstrip().endswith("vcrl: interrupted") and "Traceback" not in err
    assert not (run / "run.lock").exists()
    rc, _, err = main_inprocess("run", "--resume", run, "--no-report")
    assert rc == 0, err


def test_a_killed_holder_leaves_a_stale_file_that_the_next_process_takes_over(lake, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(lake.run, run)
    first, gate = at_the_gate(["run", "--resume", run, "--no-report"], fifo_in(tmp_path), lake.env)
    try:
        first.kill()  # SIGKILL: no cleanup runs, the kernel releases the flock
        first.communicate(timeout=WAIT)
    finally:
        os.close(gate)
    assert (run / "run.lock").read_text().strip() == str(first.pid)
    rc, _, err = main_inprocess("run", "--resume", run, "--no-report")
    assert rc == 0, err
    assert not (run / "run.lock").exists()


def test_a_failing_command_releases_the_lock(lake, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(lake.run, run)
    (run / "summary.json").write_text('{"schema_version": 2, "sta')  # verify and report refuse it
    for args in (["verify", run], ["report", run]):
        rc, out, err = main_inprocess(*args)
        assert_one_line_error(rc, out, err, "summary.json")
        assert not (run / "run.lock").exists()
    from vcrl.rundir import RunDir

    with RunDir(run).lock():  # and it can be taken again
        assert (run / "run.lock").read_text().strip() == str(os.getpid())
