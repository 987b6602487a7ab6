"""gamead.io: strict-JSON values (`finite`) and atomic JSON writes."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gamead import io
from gamead.io import write_json


def test_finite_makes_values_strict_json():
    value = {"a": math.nan, "b": [1.0, -math.inf, (np.float32(2.5), np.int64(3))], "c": np.float64(math.inf), "d": "x"}
    out = io.finite(value)
    assert out == {"a": None, "b": [1.0, None, [2.5, 3]], "c": None, "d": "x"}
    assert type(out["b"][2][1]) is int
    json.dumps(out, allow_nan=False)  # would raise on a NaN left behind


def test_write_json_writes_nan_as_null(tmp_path):
    io.write_json({"x": float("nan"), "y": (1, 2)}, tmp_path / "out.json")
    assert json.loads((tmp_path / "out.json").read_text()) == {"x": None, "y": [1, 2]}


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_atomic_writes_get_the_mode_open_would_give(tmp_path, umask: int, mode: int) -> None:
    import os
    import stat

    from gamead.io import save_torch, write_npz

    old = os.umask(umask)
    try:
        write_json({"a": 1}, tmp_path / "a.json")
        write_npz(tmp_path / "b.npz", x=np.zeros(2))
        save_torch({"w": 1}, tmp_path / "c.pt")
        with open(tmp_path / "plain", "w"):
            pass
    finally:
        os.umask(old)
    for name in ("a.json", "b.npz", "c.pt", "plain"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == mode, name


def test_write_results_writes_the_json_and_the_markdown(tmp_path, capsys) -> None:
    io.write_results(tmp_path / "sub" / "probe", {"x": math.nan, "n": 2}, ["# title", "", "| a |"])
    assert json.loads((tmp_path / "sub" / "probe.json").read_text()) == {"x": None, "n": 2}
    assert (tmp_path / "sub" / "probe.md").read_text() == "# title\n\n| a |\n"
    assert capsys.readouterr().out == "# title\n\n| a |\n"


def test_checkout_commit_names_the_checkout_or_unknown(tmp_path) -> None:
    here = io.checkout_commit(io.__file__)
    assert here == "unknown" or (len(here) >= 7 and all(c in "0123456789abcdef" for c in here))
    assert io.checkout_commit(tmp_path) == "unknown"  # no git checkout holds a fresh temporary folder
