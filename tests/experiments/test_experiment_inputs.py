"""The experiments that take user input answer bad input as the CLI does: one line naming the flag, exit 2, nothing
written. Each script's `main` runs in this process with its own argv, as `python -m experiments.<topic>.<name>`
would."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from experiments.camera import camera_detection_errors
from experiments.study import inference_probe

PROBE = ["--checkpoints", "{tmp}/none.pt", "--family", "merge", "--results", "{tmp}/res"]


def _exit_code(main: Callable[[list[str]], int], argv: list[str]) -> int:
    """`main`'s exit status, whether it returns it or raises SystemExit (argparse, or a script's own refusal)."""
    try:
        return main(argv)
    except SystemExit as stop:
        return stop.code


@pytest.mark.parametrize(
    ("module", "args", "names"),
    [
        (inference_probe, PROBE, "--checkpoints"),
        (inference_probe, [*PROBE, "--override", "x:nope=1"], "--override"),
        (camera_detection_errors, ["--data", "{tmp}", "--checkpoints", "{tmp}/none.pt"], "--checkpoints"),
        (camera_detection_errors, ["--data", "{tmp}/nowhere", "--checkpoints", "{tmp}"], "--checkpoints"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, module, args, names):
    args = [a.format(tmp=tmp_path) for a in args]
    code = _exit_code(module.main, [*args, "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and names in lines[0] and "Traceback" not in err
    assert lines[0].startswith(f"{module.__name__.rsplit('.', 1)[1]}.py: error: ")
    assert not (tmp_path / "res.md").exists() and not (tmp_path / "out.md").exists()
