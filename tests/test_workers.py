"""Worker pools end with their parent: SIGTERM to the parent ends its workers, a SIGKILLed parent's workers exit by
themselves, and a `gamead study` stopped by SIGTERM says what it kept and leaves no worker running its tasks."""

from __future__ import annotations

import multiprocessing
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from gamead.data import store
from gamead.testing.fakes import random_scene
from gamead.workers import WATCH_EVERY, sigterm_as_interrupt, worker_pool

pytestmark = pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads process children from /proc")

_POOL_SCRIPT = textwrap.dedent(
    """
    import sys, time
    from gamead.workers import sigterm_as_interrupt, worker_pool

    if __name__ == "__main__":
        with sigterm_as_interrupt():
            try:
                with worker_pool(2, context=sys.argv[1]) as pool:
                    futures = [pool.submit(time.sleep, 120) for _ in range(4)]
                    while not all(f.running() for f in futures[:2]):
                        time.sleep(0.05)
                    print("busy", flush=True)
                    for f in futures:
                        f.result()
            except KeyboardInterrupt:
                print("ended", flush=True)
                sys.exit(143)
    """
)


def _children(pid: int) -> list[int]:
    found = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            found += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return found


def _is_pool_worker(pid: int) -> bool:
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
    except OSError:
        return False
    return "resource_tracker" not in cmdline  # spawn's tracker is not a worker; it exits when its pipe closes


def _alive(pid: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    state = next((line.split()[1] for line in status.splitlines() if line.startswith("State:")), "X")
    return state not in {"Z", "X"}  # a zombie has ended; only its exit status waits to be read


def _wait_gone(pids: list[int], seconds: float) -> list[int]:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.1)
    return [p for p in pids if _alive(p)]


def _start_pool(tmp_path: Path, context: str) -> tuple[subprocess.Popen, list[int]]:
    script = tmp_path / "pool.py"
    script.write_text(_POOL_SCRIPT)
    proc = subprocess.Popen([sys.executable, str(script), context], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "busy"
    workers = [c for c in _children(proc.pid) if _is_pool_worker(c)]
    assert len(workers) == 2, workers
    return proc, workers


@pytest.mark.parametrize("context", ["spawn", "fork"])
def test_sigterm_to_the_parent_ends_its_busy_workers(tmp_path, context) -> None:
    proc, workers = _start_pool(tmp_path, context)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 143  # not 120 s later, when the tasks would have finished
    assert proc.stdout.read().strip() == "ended"
    assert _wait_gone(workers, 5.0) == []


def test_workers_exit_by_themselves_when_their_parent_is_killed(tmp_path) -> None:
    proc, workers = _start_pool(tmp_path, "spawn")
    proc.kill()  # SIGKILL: no handler runs in the parent
    proc.wait(timeout=10)
    assert _wait_gone(workers, 10 * WATCH_EVERY + 5.0) == []


@pytest.mark.slow
def test_a_study_stopped_by_sigterm_keeps_what_it_did_and_leaves_no_worker(tmp_path) -> None:
    rng = np.random.default_rng(0)
    for family in ("intersection", "highway"):
        for i in range(3):
            store.write_scene(tmp_path / "d", f"{family}-{i:06d}", random_scene(rng, f"{family}-{i:06d}", 6, 6, 4))
    argv = [sys.executable, "-m", "gamead", "study", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "runs"),
            "--results", str(tmp_path / "res"), "--preset", "tiny-object", "--steps", "100000", "--chunk", "100000",
            "--batch-size", "2", "--train-per-family", "1", "--val-per-family", "1", "--variants", "gamead",
            "baseline", "--main-seeds", "0", "--workers", "2"]  # fmt: skip
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})  # fmt: skip
    deadline = time.monotonic() + 120
    workers: list[int] = []
    while time.monotonic() < deadline and proc.poll() is None:
        workers = [c for c in _children(proc.pid) if _is_pool_worker(c)]
        if len(workers) == 2 and (tmp_path / "runs" / "starts.jsonl").is_file():
            break
        time.sleep(0.2)
    assert len(workers) == 2, f"the study did not start two workers: {proc.poll()=}"
    time.sleep(3.0)  # the workers are importing torch or training: both must be ended
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert "gamead study: terminated (SIGTERM); finished models, evaluations and episodes" in err
    assert "Traceback" not in err
    assert _wait_gone(workers, 5.0) == []


def _signal_actions(_: int) -> tuple[object, object]:
    return signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)


def test_forked_workers_do_not_inherit_the_commands_sigterm_handler():
    """Inside a gamead command SIGTERM raises Terminated; a converter's forked worker must not inherit that handler
    (a plain forked Pool's workers do), so that ending the pool ends them whatever lock they wait on."""
    with sigterm_as_interrupt():
        with multiprocessing.get_context("fork").Pool(1) as plain:
            inherited = plain.map(_signal_actions, [0])[0]
        with worker_pool(2, context="fork") as pool:
            actions = list(pool.map(_signal_actions, [0, 1]))
    assert inherited[0] not in (signal.SIG_DFL, signal.SIG_IGN)  # the premise: the handler is inherited
    assert actions == [(signal.SIG_DFL, signal.SIG_IGN)] * 2
