"""What every verb of the command line is (`Verb`: name, help, arguments, run, outputs, what an interruption keeps)
and the small helpers the verbs share."""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable
from typing import Any, TypeVar

from gamead.errors import EpisodesFailed

T = TypeVar("T")

NOTHING_KEPT = "no output was written (outputs are written atomically, at the end); rerun the same command"


@dataclasses.dataclass(frozen=True)
class Verb:
    """One `gamead <name>`: `arguments(parser)` adds its flags, `run(args)` does the work and returns the exit code.

    `output_dirs` / `output_files`: (attribute, flag as the user types it) of its outputs, checked before any work
    (a directory must not be a file, a file not a folder, neither may sit under a file). `kept`: what an
    interrupted run leaves and how to go on ("{out}" is the run's --out), NOTHING_KEPT when it writes only at the end.
    Heavy imports happen inside `run`, so that `gamead --help` stays fast.
    """

    name: str
    help: str
    arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]
    output_dirs: tuple[tuple[str, str], ...] = ()
    output_files: tuple[tuple[str, str], ...] = ()
    kept: str = NOTHING_KEPT


OUT_DIR = (("out", "--out"),)
"""The usual output: a directory named by --out."""


def config_from_args(cls: type[T], args: argparse.Namespace, **values: Any) -> T:
    """`cls(...)` (a dataclass) from the parsed arguments named like its fields, `values` taking precedence. A list
    becomes a tuple; an argument left at None keeps the field's default, and so do fields no argument names."""
    given: dict[str, Any] = {}
    for field in dataclasses.fields(cls):  # type: ignore[arg-type]
        value = getattr(args, field.name, None)
        if field.name not in values and value is not None:
            given[field.name] = tuple(value) if isinstance(value, list) else value
    return cls(**given, **values)


def world_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The world settings a verb's --episode-keyframes (or --keyframes) overrides."""
    keyframes = getattr(args, "episode_keyframes", None)
    keyframes = getattr(args, "keyframes", None) if keyframes is None else keyframes
    return {} if keyframes is None else {"episode_keyframes": keyframes}


def read_scene_list(path: str | None) -> list[str] | None:
    """The scene ids of a --scenes text file (whitespace-separated), None without one."""
    from pathlib import Path

    return Path(path).read_text().split() if path else None


def check_nuscenes_root(dataroot: str, version: str) -> None:
    """The devkit asserts on a missing table folder; say which folder was expected instead."""
    from pathlib import Path

    if not (Path(dataroot) / version).is_dir():
        raise FileNotFoundError(
            f"--dataroot {dataroot}: expected a nuScenes root holding {version}/ (the tables; see --version)"
        )


def stop_after_seconds(minutes: float | None) -> float | None:
    """--stop-after in seconds; a negative or non-finite value is refused (it would start nothing and say nothing)."""
    import math

    if minutes is None:
        return None
    if not math.isfinite(minutes) or minutes < 0:
        raise ValueError(f"--stop-after {minutes}: expected minutes >= 0 (0 starts no task)")
    return 60.0 * minutes


def raise_failed(verb: str, report: dict) -> None:
    """A study that finished with failed tasks exits 3, naming the first three."""
    if report.get("failed"):
        raise EpisodesFailed(f"{verb}: {len(report['failed'])} task(s) failed: " + "; ".join(
            f"{k}: {v}" for k, v in list(report["failed"].items())[:3]))  # fmt: skip


def command_line(verb: str) -> str:
    """The command as the user typed it, for a results file to state ("" when `main` was called from Python)."""
    import shlex
    import sys

    return "gamead " + shlex.join(sys.argv[1:]) if sys.argv[1:2] == [verb] else ""
