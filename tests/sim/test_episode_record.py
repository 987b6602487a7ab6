"""EpisodeRecord: the typed view of a closed-loop episode line, readable from files of any gamead version."""

from __future__ import annotations

import json

import pytest

from gamead.sim import closed_loop as cl
from gamead.sim.episode_record import FAILED, NATIVE, OK, EpisodeRecord

META = {"seed": 7, "family": "city", "planner": "ckpt.pt", "ego": "pid", "through": NATIVE}


def test_a_line_older_than_run_keys_reads_with_the_defaults() -> None:
    old = {"seed": 3, "family": "merge", "planner": "cv", "ego": "exact", "status": "ok", "collision": 1.0}
    record = EpisodeRecord.from_json(old)
    assert (record.seed, record.ok, record.attempt, record.run_key, record.through) == (3, True, 1, None, NATIVE)
    assert record == old and dict(record) == old  # the mapping is the line, unchanged
    assert record["collision"] == 1.0 and record.get("driving_score") is None


def test_the_closed_loop_writes_its_keys_in_the_order_files_have_held_them() -> None:
    ok = EpisodeRecord.ok_episode(META, {"driving_score": 80.0, "seconds": 1.5}).with_run(2, "abc")
    assert list(ok) == ["seed", "family", "planner", "ego", "status", "driving_score", "seconds", "attempt", "run_key"]
    assert (ok.status, ok.attempt, ok.run_key) == (OK, 2, "abc")
    failed = EpisodeRecord.failed_episode({**META, "through": "bench2drive"}, "RuntimeError: x", "world.py:3")
    assert list(failed) == ["seed", "family", "planner", "ego", "through", "status", "error", "where"]
    assert (failed.ok, failed.status, failed.error, failed.through) == (False, FAILED, "RuntimeError: x", "bench2drive")


def test_with_run_leaves_the_record_it_was_called_on_alone() -> None:
    first = EpisodeRecord.ok_episode(META, {})
    assert first.with_run(1, "k") != first and "run_key" not in first


@pytest.mark.parametrize("line", [[1, 2], {"status": "ok"}, {"seed": "3", "status": "ok"}, {"seed": True, "status": 1},
                                  {"seed": 3}])  # fmt: skip
def test_a_line_that_is_no_episode_is_refused(line) -> None:
    with pytest.raises(ValueError, match=r"f\.jsonl: line 2: expected an episode record"):
        EpisodeRecord.from_json(line, "f.jsonl: line 2")


def test_read_episodes_names_the_file_and_line_of_a_bad_record(tmp_path) -> None:
    path = tmp_path / "episodes.jsonl"
    cl.append_episode(path, EpisodeRecord.ok_episode(META, {"collision": 0.0}).with_run(1, "k"))
    with open(path, "a") as handle:
        handle.write(json.dumps(["not", "a", "record"]) + "\n")
    with pytest.raises(ValueError, match=r"episodes\.jsonl: line 2: expected an episode record"):
        cl.read_episodes(path)
