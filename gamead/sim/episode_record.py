"""One closed-loop episode as its run's JSONL file holds it: `EpisodeRecord`, a read-only mapping over the line's flat
JSON object with typed accessors for what the closed loop and the studies read, so that a record read from a file of
any gamead version (or a plain dict of the same keys) is read alike.

A line is one flat JSON object: who drove (seed, family, planner, ego, and `through` unless native), how it ended
(status "ok" with the scores of `metrics.closed_loop.score_episode`, or "failed" with the error and where it was
raised), the wall and simulated seconds, the attempt and the run key. Keys a file written before they existed lacks
read as their defaults: first attempt, no run key (None), native driving.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

NATIVE = "native"
"""ClosedLoopConfig.through of the native closed loop (the planner's plan drives the ego model directly)."""
OK, FAILED = "ok", "failed"
"""The two `status` values."""


class EpisodeRecord(Mapping[str, Any]):
    """One episode of a closed-loop run: the line's keys as a mapping, and typed accessors.

    Build one with `ok_episode` / `failed_episode` (the closed loop) or `from_json` (a file's line); `with_run` stamps
    the attempt and run key. Compares equal to any mapping of the same keys and values.
    """

    __slots__ = ("_data",)

    def __init__(self, data: Mapping[str, Any]) -> None:
        self._data = dict(data)

    @classmethod
    def from_json(cls, data: Any, where: str = "episode") -> EpisodeRecord:
        """A record of a file's JSON value; anything but an object with an integer seed and a status is a ValueError
        naming `where`."""
        if not isinstance(data, Mapping):
            raise ValueError(f"{where}: expected an episode record (a JSON object), got {type(data).__name__}")
        if not isinstance(data.get("seed"), int) or isinstance(data.get("seed"), bool) or "status" not in data:
            raise ValueError(f"{where}: expected an episode record with an integer seed and a status")
        return cls(data)

    @classmethod
    def ok_episode(cls, meta: Mapping[str, Any], result: Mapping[str, Any]) -> EpisodeRecord:
        """A driven episode: `meta` (seed, family, planner, ego, through) and run_episode's scores and facts."""
        return cls({**_who(meta), "status": OK, **result})

    @classmethod
    def failed_episode(cls, meta: Mapping[str, Any], error: str, where: str) -> EpisodeRecord:
        """An episode that raised: the error ("Type: message") and the file:line it was raised at."""
        return cls({**_who(meta), "status": FAILED, "error": error, "where": where})

    def with_run(self, attempt: int, run_key: str) -> EpisodeRecord:
        """This record stamped with its attempt (1 for a seed's first) and the run key it was driven under."""
        return EpisodeRecord({**self._data, "attempt": attempt, "run_key": run_key})

    # typed accessors

    @property
    def seed(self) -> int:
        return int(self._data["seed"])

    @property
    def status(self) -> str:
        return str(self._data["status"])

    @property
    def ok(self) -> bool:
        return self.status == OK

    @property
    def run_key(self) -> str | None:
        return self._data.get("run_key")

    @property
    def attempt(self) -> int:
        return int(self._data.get("attempt", 1))

    @property
    def through(self) -> str:
        return str(self._data.get("through", NATIVE))

    @property
    def error(self) -> str | None:
        return self._data.get("error")

    # the mapping

    def __getitem__(self, key: str) -> Any:
        return self._data[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def __repr__(self) -> str:
        return f"EpisodeRecord({self._data!r})"


def _who(meta: Mapping[str, Any]) -> dict[str, Any]:
    """The record's first keys: seed, family, planner, ego, then `through` only when not native."""
    out = {k: meta[k] for k in ("seed", "family", "planner", "ego")}
    if meta.get("through", NATIVE) != NATIVE:
        out["through"] = meta["through"]
    return out
