"""The study's scheduler: every unfinished task of the plan in worker processes, the report rewritten as they finish
(`run_tasks`, shared by `gamead study` and `gamead camera-study`)."""

from __future__ import annotations

import functools
import json
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

from gamead.study.plan import StudyConfig, check_split, check_study_models, plan, store_families, training_view
from gamead.study.report import code_commit, write_report
from gamead.study.tasks import run_task
from gamead.workers import holds_lock, worker_pool

# --- the scheduler --------------------------------------------------------------------------------------------------


@holds_lock(lambda a: a["cfg"].root, "study")
def run_study(cfg: StudyConfig, command: str = "", progress: bool = True, stop_after: float | None = None) -> dict:
    """Run every unfinished task of the plan in cfg.workers processes, rewriting the report after each; returns the
    report's data. `stop_after` (seconds): start no new task after this much wall time (the running ones finish)."""
    check_study_models(cfg)
    splits = check_split(cfg, record=True)
    families = list(cfg.families or store_families(splits["train"]))
    training_view(cfg.data, splits["train"], cfg.root / "train_store")  # once, before the workers race to it
    tasks = plan(cfg, families)
    append_start(cfg.root, command)
    failed = run_tasks(tasks, functools.partial(run_task, cfg), cfg.workers, cfg.root,
                       lambda: write_report(cfg, families, command), progress, stop_after)  # fmt: skip
    report = write_report(cfg, families, command)
    if failed:
        report["failed"] = failed
    return report


class Runnable(Protocol):
    """What the scheduler needs of a task: a unique name, and the name of the task it waits for (or None)."""

    @property
    def name(self) -> str: ...

    @property
    def needs(self) -> str | None: ...


def run_tasks(
    tasks: Sequence[Runnable], run_one: Callable[[Any], Mapping[str, Any]], workers: int, root: Path,
    rewrite: Callable[[], Any], progress: bool = True, stop_after: float | None = None, label: str = "study",
) -> dict[str, str]:  # fmt: skip
    """Run `run_one(task)` (picklable; returns {"task", "seconds", "worked"}) for every task in `workers` processes,
    in list order as each task's `needs` finish; append each result that worked to ROOT/timings.jsonl and call
    `rewrite()` (the report) at most every REPORT_EVERY seconds. A failed task fails the tasks that need it, never
    the others. Returns {task name: error} of the failed ones. `stop_after` (seconds): start no new task after it."""
    import concurrent.futures as cf

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    started = time.perf_counter()
    done: set[str] = set()
    failed: dict[str, str] = {}
    pending = list(tasks)
    running: dict[cf.Future, Runnable] = {}
    rewrite()
    last_report = time.perf_counter()
    with worker_pool(workers) as pool:  # a killed study ends its workers: no orphan keeps running its task
        while pending or running:
            late = stop_after is not None and time.perf_counter() - started > stop_after
            while not late and len(running) < workers:
                ready = next((t for t in pending if t.needs is None or t.needs in done), None)
                if ready is None:
                    break
                pending.remove(ready)
                running[pool.submit(run_one, ready)] = ready
            if not running:
                break  # everything left waits on a failed or unstarted task
            finished, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
            for future in finished:
                task = running.pop(future)
                try:
                    result = future.result()
                except Exception as err:  # one failed task must not stop the others
                    failed[task.name] = f"{type(err).__name__}: {err}"
                    pending = [t for t in pending if t.needs != task.name]
                    print(f"{label}: FAILED {task.name}: {failed[task.name]}", file=sys.stderr, flush=True)
                    continue
                done.add(task.name)
                if result["worked"]:
                    _append_timing(root, result)
                if progress:
                    print(f"{label}: {len(done)}/{len(tasks)} {task.name} ({result['seconds']:.0f} s)", flush=True)
                if result["worked"] and time.perf_counter() - last_report > REPORT_EVERY:
                    rewrite()
                    last_report = time.perf_counter()
    return failed


def append_start(root: Path, command: str) -> None:
    """Log each start of the study (commit, command, time) to OUT/starts.jsonl: a resumed study names every commit
    whose code ran part of it."""
    path = root / "starts.jsonl"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as handle:
        record = {"commit": code_commit(), "command": command, "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
        handle.write(json.dumps(record) + "\n")


REPORT_EVERY = 120.0
"""Seconds between report rewrites while tasks finish (the report reads every result; it is rewritten at the end)."""


def _append_timing(root: Path, result: Mapping[str, Any]) -> None:
    path = root / "timings.jsonl"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as handle:
        handle.write(json.dumps({**result, "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}) + "\n")
        handle.flush()
        os.fsync(handle.fileno())
