"""The bench scripts that take user input answer bad input as the CLI does: one line naming the flag, exit 2.

Each script runs as `__main__` in this process (runpy, its own argv), which is what `python bench/x.py` does without
paying a fresh interpreter and torch import per case."""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "bench"
PROBE = ["--checkpoints", "{tmp}/none.pt", "--family", "merge", "--results", "{tmp}/res"]


def _run(monkeypatch, script: str, *args: str) -> int:
    path = BENCH / script
    monkeypatch.setattr(sys, "argv", [str(path), *args])
    monkeypatch.setattr(sys, "path", list(sys.path))  # the scripts put bench/ on sys.path
    with pytest.raises(SystemExit) as stop:
        runpy.run_path(str(path), run_name="__main__")
    return stop.value.code


@pytest.mark.parametrize(
    ("script", "args", "names"),
    [
        ("inference_probe.py", PROBE, "--checkpoints"),
        ("inference_probe.py", [*PROBE, "--override", "x:nope=1"], "--override"),
        ("risk_choice.py", ["--models", "{tmp}", "--study", "{tmp}", "--results", "{tmp}/res"], "--models"),
        ("camera_detection_errors.py", ["--data", "{tmp}", "--checkpoints", "{tmp}/none.pt"], "--checkpoints"),
        ("camera_detection_errors.py", ["--data", "{tmp}/nowhere", "--checkpoints", "{tmp}"], "--checkpoints"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys, script, args, names):
    args = [a.format(tmp=tmp_path) for a in args]
    code = _run(monkeypatch, script, *args, "--out", str(tmp_path / "out"))
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and names in lines[0] and "Traceback" not in err
    assert lines[0].startswith(f"{script}: error: ")
    assert not (tmp_path / "res.md").exists()
