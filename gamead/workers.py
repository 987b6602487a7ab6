"""Process pools whose workers never outlive the process that started them.

A plain `ProcessPoolExecutor` leaves its workers running when its parent is killed: they finish their task (or sit
idle, holding their memory) and a restarted job finds its tasks locked by them. `worker_pool` closes both holes:

- the parent: when the block ends by an exception (Ctrl-C, `Terminated` from SIGTERM, a bug), the workers are
  terminated before the exception goes on, instead of being waited for;
- each worker: it ignores SIGINT (its parent decides; a Ctrl-C in a terminal reaches the whole process group), takes
  SIGTERM's default action (a forked worker would otherwise inherit its parent's handler), and exits by itself within
  `WATCH_EVERY` seconds of its parent's death, SIGKILL included.

A task that is terminated is lost, not half-written: everything gamead writes from a worker is written atomically or
under a lock that dies with its holder, so a rerun redoes exactly the killed tasks.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, TypeVar

from gamead.errors import Terminated

F = TypeVar("F", bound=Callable[..., Any])

WATCH_EVERY = 0.5
"""Seconds between a worker's checks that its parent is still alive."""

ORPHANED_EXIT = 70
"""A worker's exit status when it finds its parent gone."""


@contextmanager
def worker_pool(workers: int, context: str | None = "spawn") -> Iterator[cf.ProcessPoolExecutor]:
    """A ProcessPoolExecutor of `workers` processes (`context`: a multiprocessing start method, None for the
    platform's default) whose workers end with the block's failure and with the parent's death (see the module)."""
    mp_context = multiprocessing.get_context(context)
    pool = cf.ProcessPoolExecutor(
        max_workers=workers, mp_context=mp_context, initializer=_start_worker, initargs=(os.getpid(),)
    )
    try:
        yield pool
    except BaseException:
        for process in list((getattr(pool, "_processes", None) or {}).values()):
            process.terminate()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block SIGTERM raises `Terminated` (a KeyboardInterrupt) in the main thread, so that a job stopped by
    `kill` or by a scheduler's preemption ends as Ctrl-C ends it: what was kept is kept, the workers are ended. The
    previous handler comes back after the block. Outside the main thread (where handlers cannot be set) a no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated(f"stopped by signal {signum}")


def _start_worker(parent: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    threading.Thread(target=_watch_parent, args=(parent,), name="watch-parent", daemon=True).start()


def _watch_parent(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(WATCH_EVERY)
    os._exit(ORPHANED_EXIT)


@contextmanager
def exclusive(path: str | os.PathLike, busy: str) -> Iterator[None]:
    """Hold an exclusive advisory lock (fcntl.flock) on the file `path` for the block: a second process that asks for
    it stops at once with RunLocked, `busy` formatted with the holder's pid (`{pid}`). The lock dies with its holder
    (kill -9 included); the file keeps the last holder's pid and stays behind, harmless."""
    import fcntl
    from pathlib import Path

    from gamead.errors import RunLocked

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as handle:
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            raise RunLocked(busy.format(pid=handle.read().strip() or "?")) from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"{os.getpid()}\n")
        handle.flush()
        try:
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


def holds_lock(folder: Callable[[dict[str, Any]], str | os.PathLike], verb: str) -> Callable[[F], F]:
    """Run the decorated job under `exclusive(<folder>/.<verb>.lock)`, `folder` computed from the call's bound
    arguments: a second `gamead <verb>` on the same output folder stops at once, naming the first one's pid. Under
    torchrun only rank 0 takes it (the ranks of one run share their folder). A job that fails before it wrote
    anything into a folder it created removes the folder again."""
    import functools
    import inspect
    from pathlib import Path

    def wrap(fn: F) -> F:
        signature = inspect.signature(fn)

        @functools.wraps(fn)
        def run(*args: Any, **kwargs: Any) -> Any:
            bound = signature.bind(*args, **kwargs)
            bound.apply_defaults()
            if int(os.environ.get("RANK", "0")) != 0:
                return fn(*args, **kwargs)
            path = Path(folder(bound.arguments))
            busy = f"{path}: another `gamead {verb}` (pid {{pid}}) is writing this folder; wait for it or use another"
            lock = path / f".{verb}.lock"
            created = not path.exists()
            try:
                with exclusive(lock, busy):
                    return fn(*args, **kwargs)
            except BaseException:
                if created and path.is_dir() and [p.name for p in path.iterdir()] == [lock.name]:
                    lock.unlink()  # a job refused before it wrote anything leaves no folder behind
                    path.rmdir()
                raise

        return run  # type: ignore[return-value]

    return wrap
