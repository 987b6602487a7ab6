"""experiments/study/study_summary.py: the page carries its sources' numbers unchanged; a bad source is one line,
exit 2."""

from __future__ import annotations

import json
from pathlib import Path

from experiments.study import paired_episodes, study_summary
from gamead.study.report import pairs_table
from tests.experiments.study.test_paired_episodes import _write


def _study(path: Path) -> str:
    """A study.json with two validation candidates (one never driven) and open-loop rows of two splits."""
    row = {"seeds": [0], "mean": {"cumulative:L2_avg": 1.869, "cumulative:col_avg": 1.038, "at-step:L2_avg": 3.2,
                                  "at-step:col_avg": None}}  # fmt: skip
    data = {"commit": "abc1234", "command": "gamead study --x", "choice": {"chosen": "beta_0", "rule": "lowest col"},
            "validation_closed_loop": {"beta_0": {"episodes": 125, "scores": {"collision": 19.2, "driving_score": 73.1,
                                                                              "route_completion": 91.1}},
                                       "beta_1": {"episodes": 0}},
            "open_loop": {"no_rces:test:on": row, "no_rces:val:on": {**row, "mean": {"cumulative:L2_avg": 9.99}},
                          "gamead:test:off": {"seeds": [], "mean": {}}}}  # fmt: skip
    path.write_text(json.dumps(data))
    return str(path)


def test_the_page_copies_every_source(tmp_path):
    a = _write(tmp_path / "a.jsonl", [(1, 0.0, 100.0), (2, 1.0, 50.0), (3, 0.0, 100.0)])
    b = _write(tmp_path / "b.jsonl", [(1, 1.0, 40.0), (2, 0.0, 100.0), (3, 0.0, 100.0)])
    assert paired_episodes.main(["--pair", "B − A", a, b, "--out", str(tmp_path / "pairs")]) == 0
    out = tmp_path / "page"
    argv = ["--pairs", "Both sides", str(tmp_path / "pairs.json"), "--study", _study(tmp_path / "study.json"),
            "--out", str(out)]  # fmt: skip
    assert study_summary.main(argv) == 0
    text = (tmp_path / "page.md").read_text()
    pairs = json.loads((tmp_path / "pairs.json").read_text())
    assert "## Both sides" in text and "\n".join(pairs_table(pairs["rows"])) in text
    assert "| B − A | 3 | 33.3 → 33.3 | +0.0 [" in text and "1 / 1, 1 |" in text
    assert "Chosen: **beta_0**" in text and "| beta_0 | 125 | 19.2 | 73.1 | 91.1 |" in text
    assert "| beta_1 |" not in text  # a candidate without episodes has no row
    assert "| no_rces | on | [0] | 1.869 | 1.038 | 3.200 | - |" in text
    assert "9.99" not in text and "| gamead | off |" not in text  # validation rows and unmeasured rows stay out
    assert "commit `abc1234`, `gamead study --x`" in text
    assert json.loads((tmp_path / "page.json").read_text())["sources"]["studies"] == [str(tmp_path / "study.json")]


def test_a_bad_source_is_one_line_and_exit_2(tmp_path, capsys):
    (tmp_path / "broken.json").write_text("{not json")
    (tmp_path / "other.json").write_text(json.dumps({"rows": {}}))
    cases = (
        (["--pairs", "t", str(tmp_path / "nope.json")], "nope.json: no such file"),
        (["--study", str(tmp_path / "broken.json")], "broken.json: not readable as JSON"),
        (["--pairs", "t", str(tmp_path / "other.json")], "other.json: lacks commit, command"),
    )
    for argv, says in cases:
        assert study_summary.main([*argv, "--out", str(tmp_path / "page")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("study_summary.py: error:") and says in err[0]
    assert not (tmp_path / "page.md").exists()
