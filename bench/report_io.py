"""What the probe scripts under bench/ share: the held-out scenes they read and how they write their results."""

from __future__ import annotations

import argparse
import os
import subprocess
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from gamead.io import atomic_open, write_json


def add_heldout_args(parser: argparse.ArgumentParser) -> None:
    """--data, --checkpoints, --first-index and --scenes-per-family: the trained models and the held-out scenes."""
    parser.add_argument("--data", required=True)
    parser.add_argument("--checkpoints", nargs="+", required=True)
    parser.add_argument("--first-index", type=int, default=64, help="scenes <family>-<index> with index >= this")
    parser.add_argument("--scenes-per-family", type=int, default=8)


def heldout_scenes(data: str | os.PathLike, first_index: int, per_family: int) -> dict[str, list[str]]:
    """{family: its first `per_family` scenes `<family>-<index>` with index >= first_index}, families in store order."""
    from gamead.data.store import list_scenes

    scenes = list_scenes(data)
    families = list(dict.fromkeys(s.rsplit("-", 1)[0] for s in scenes))
    return {f: [s for s in scenes if s.rsplit("-", 1)[0] == f and int(s.rsplit("-", 1)[1]) >= first_index][:per_family]
            for f in families}  # fmt: skip


def write_results(out: str | os.PathLike, result: Mapping[str, Any], lines: Sequence[str]) -> None:
    """OUT.json (the result) and OUT.md (the lines), each written atomically; the markdown is printed too."""
    out = Path(out)
    write_json(result, out.with_suffix(".json"))
    with atomic_open(out.with_suffix(".md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")
    print("\n".join(lines))


def checkout_commit() -> str:
    """The commit of bench/'s own checkout: a probe may run from this one against another checkout's gamead, whose
    commit `gamead.study.report.code_commit` gives."""
    here = str(Path(__file__).resolve().parent)
    done = subprocess.run(["git", "-C", here, "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    return done.stdout.strip() or "unknown"
