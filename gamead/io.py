"""Atomic file writes: results and checkpoints are never left half-written.

Each writer writes to a temporary file in the destination's directory, flushes it to disk and renames it over the
destination (an atomic replace on POSIX), so a crash leaves either the old file or the new one. The file gets the
permissions the umask gives a new file (0644 under umask 022), as open() would, so a shared results folder stays
readable by the group.

The experiments (experiments/) write their results through `write_results` (OUT.json and OUT.md) and name their own
checkout with `checkout_commit`.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import subprocess
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Open a temporary file beside `path` for writing; on success it replaces `path`, on error it is removed."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as err:  # name the file asked for, not the temporary one beside it
        raise OSError(err.errno, f"cannot write it there ({err.strerror})", str(path)) from err
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; a written file gets the mode open() would give it
        with os.fdopen(fd, mode) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _umask() -> int:
    """The process's umask (read by setting it and setting it back)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def file_sha256(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """The sha256 hex digest of a file's bytes (read in 1 MiB chunks); a file read before with the same size and
    modification time is not read again (a report asks for each checkpoint's identity many times)."""
    stat = os.stat(path)
    return _sha256(str(Path(path).resolve()), stat.st_size, stat.st_mtime_ns, chunk)


@functools.lru_cache(maxsize=256)
def _sha256(path: str, size: int, mtime_ns: int, chunk: int) -> str:
    del size, mtime_ns  # part of the cache key only
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def write_json(obj: Any, path: str | os.PathLike) -> None:
    """Write `obj` as indented JSON, atomically. NaN becomes null so that strict JSON readers accept the file."""
    with atomic_open(path, "w") as handle:
        json.dump(finite(obj), handle, indent=2, sort_keys=False)
        handle.write("\n")


def write_npz(path: str | os.PathLike, /, **arrays: np.ndarray) -> None:
    """Write arrays to a compressed .npz atomically (any array name, `path` too)."""
    with atomic_open(path, "wb") as handle:
        np.savez_compressed(handle, **arrays)


def save_torch(obj: Any, path: str | os.PathLike) -> None:
    """torch.save to `path` atomically (for checkpoints)."""
    import torch

    with atomic_open(path, "wb") as handle:
        torch.save(obj, handle)


def finite(obj: Any) -> Any:
    """`obj` made strict-JSON ready: NaN and infinite floats become None, numpy scalars Python ones, tuples lists
    (recursively through dicts, lists and tuples)."""
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite(v) for v in obj]
    if isinstance(obj, np.generic):
        return finite(obj.item())
    return obj


def tree_differences(old: Any, new: Any, prefix: str = "", root: str = "value") -> list[str]:
    """Dotted names of the fields where two nested JSON-like trees differ (`planner.sha256`, `modules.spa`), keys in
    sorted order; leaves compare as strict JSON (a tuple equals its list); `root` names a difference at the top."""
    if isinstance(old, Mapping) and isinstance(new, Mapping):
        out = []
        for key in sorted(set(old) | set(new)):
            out += tree_differences(old.get(key), new.get(key), f"{prefix}{key}.", root)
        return out
    same = json.dumps(finite(old), sort_keys=True) == json.dumps(finite(new), sort_keys=True)
    return [] if same else [prefix.rstrip(".") or root]


def write_results(out: str | os.PathLike, result: Mapping[str, Any], lines: Sequence[str]) -> None:
    """An experiment's result: OUT.json (the data) and OUT.md (the markdown lines), each written atomically; the
    markdown is printed too."""
    out = Path(out)
    write_json(result, out.with_suffix(".json"))
    with atomic_open(out.with_suffix(".md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")
    print("\n".join(lines))


def checkout_commit(path: str | os.PathLike) -> str:
    """The short commit of the git checkout that holds `path` ("unknown" outside one). An experiment names its own
    checkout's commit this way: it may run from one checkout against another checkout's gamead (PYTHONPATH), whose
    commit `gamead.study.report.code_commit` gives."""
    here = Path(path).resolve()
    where = here if here.is_dir() else here.parent
    try:
        done = subprocess.run(["git", "-C", str(where), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    except OSError:
        return "unknown"
    return done.stdout.strip() or "unknown"
