"""experiments/study/paired_episodes.py: known paired differences, and episode files that would mix runs are
refused (exit 2)."""

from __future__ import annotations

import json
import math
from pathlib import Path

from experiments.study.paired_episodes import compare, load, main


def _write(path: Path, rows: list[tuple[int, float, float]], run_key: str = "k", family: str = "merge") -> str:
    with open(path, "w") as handle:
        for seed, collision, rc in rows:
            handle.write(json.dumps({"family": family, "seed": seed, "status": "ok", "collision": collision,
                                     "driving_score": 100.0 * (1 - collision), "route_completion": rc,
                                     "run_key": run_key}) + "\n")  # fmt: skip
    return str(path)


def test_known_difference(tmp_path):
    a = _write(tmp_path / "a.jsonl", [(1, 0.0, 100.0), (2, 1.0, 50.0), (3, 0.0, 100.0), (4, 0.0, 100.0)])
    # seed 1 collides in B only; seed 2 is a retry: its last record (no collision) counts; seed 9 has no pair
    b = _write(tmp_path / "b.jsonl", [(1, 1.0, 40.0), (2, 1.0, 50.0), (2, 0.0, 100.0), (3, 0.0, 100.0), (9, 1.0, 0.0)])
    row = compare(load(a), load(b))
    assert row["pairs"] == 3 and row["families"] == ["merge"]
    assert math.isclose(row["collision"]["a"], 100 / 3) and math.isclose(row["collision"]["b"], 100 / 3)
    assert math.isclose(row["collision"]["diff"], 0.0)
    assert row["mcnemar"] == {"only_b": 1, "only_a": 1, "p": 1.0}
    assert math.isclose(row["route_completion"]["diff"], (-60.0 + 50.0 + 0.0) / 3)


def test_mixed_runs_are_refused(tmp_path, capsys):
    a = _write(tmp_path / "a.jsonl", [(1, 0.0, 100.0)])
    _write(tmp_path / "a_norescore.jsonl", [(1, 1.0, 10.0)], run_key="other")  # the same episode, another run
    mixed = _write(tmp_path / "mixed.jsonl", [(1, 0.0, 100.0)])
    with open(mixed, "a") as handle:
        handle.write(json.dumps({"family": "merge", "seed": 2, "status": "ok", "run_key": "other"}) + "\n")
    out = str(tmp_path / "res")
    for pattern, says in ((str(tmp_path / "a*.jsonl"), "both hold merge seed 1"), (mixed, "2 run keys"),
                          (str(tmp_path / "none*.jsonl"), "matches no episode file")):  # fmt: skip
        assert main(["--pair", "x", a, pattern, "--out", out]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("paired_episodes.py: error: --pair:") and says in err[0]
    assert not Path(out + ".md").exists()


def test_training_seed_groups_pool_the_pairs(tmp_path):
    """Two groups (training seeds) reuse the same episode seeds without mixing: means and McNemar pool every pair, the
    point difference is the mean of the groups' mean differences."""
    a0 = _write(tmp_path / "a0.jsonl", [(1, 0.0, 100.0), (2, 0.0, 100.0)])
    b0 = _write(tmp_path / "b0.jsonl", [(1, 1.0, 100.0), (2, 0.0, 100.0)])  # group 0: +50 points of collisions
    a1 = _write(tmp_path / "a1.jsonl", [(1, 1.0, 100.0), (2, 1.0, 100.0), (3, 1.0, 100.0), (4, 1.0, 100.0)])
    b1 = _write(tmp_path / "b1.jsonl", [(1, 1.0, 100.0), (2, 1.0, 100.0), (3, 1.0, 100.0), (4, 0.0, 100.0)])  # -25
    row = compare([load(a0), load(a1)], [load(b0), load(b1)])
    assert row["pairs"] == 6 and row["pairs_per_group"] == [2, 4]
    assert math.isclose(row["collision"]["diff"], (50.0 - 25.0) / 2)
    assert math.isclose(row["collision"]["a"], 100 * 4 / 6) and math.isclose(row["collision"]["b"], 100 * 4 / 6)
    assert row["mcnemar"]["only_b"] == 1 and row["mcnemar"]["only_a"] == 1
    assert row["collision"]["ci_low"] <= row["collision"]["diff"] <= row["collision"]["ci_high"]
    out = str(tmp_path / "res")
    assert main(["--pair", "x", f"{a0};{a1}", f"{b0};{b1}", "--out", out]) == 0
    assert "| x | 6 (2 + 4) |" in Path(out + ".md").read_text()


def test_unequal_groups_are_refused(tmp_path, capsys):
    a = _write(tmp_path / "a.jsonl", [(1, 0.0, 100.0)])
    b = _write(tmp_path / "b.jsonl", [(1, 0.0, 100.0)])
    assert main(["--pair", "x", a, f"{b};{b}", "--out", str(tmp_path / "res")]) == 2
    assert "1 training-seed groups and B 2" in capsys.readouterr().err


def test_route_completion_split_by_who_collides(tmp_path):
    """The outcome split of ΔRC: pair counts, mean differences, contributions that sum to the pooled ΔRC, and each
    side's time-out rate and efficiency where neither collides."""

    def write(path: Path, rows: list[tuple[int, float, float, float, float]]) -> str:
        with open(path, "w") as handle:
            for seed, collision, rc, timeout, eff in rows:
                handle.write(json.dumps({"family": "city", "seed": seed, "status": "ok", "collision": collision,
                                         "driving_score": rc, "route_completion": rc, "timeout": timeout,
                                         "efficiency": eff, "run_key": "k"}) + "\n")  # fmt: skip
        return str(path)

    # seed 1: only B collides (-60); seed 2: only A (+50); seeds 3, 4: neither (B times out on 4: -30); seed 5: both
    a = write(tmp_path / "a.jsonl", [(1, 0, 100, 0, 90), (2, 1, 50, 0, 80), (3, 0, 100, 0, 100), (4, 0, 100, 0, 80),
                                     (5, 1, 20, 0, 50)])  # fmt: skip
    b = write(tmp_path / "b.jsonl", [(1, 1, 40, 0, 70), (2, 0, 100, 0, 90), (3, 0, 100, 0, 90), (4, 0, 70, 1, 40),
                                     (5, 1, 30, 0, 60)])  # fmt: skip
    row = compare(load(a), load(b))
    split = row["rc_by_outcome"]
    assert [split[o]["pairs"] for o in ("neither", "only_a", "only_b", "both")] == [2, 1, 1, 1]
    assert math.isclose(split["only_b"]["mean_diff"], -60.0) and math.isclose(split["only_a"]["mean_diff"], 50.0)
    assert math.isclose(split["neither"]["mean_diff"], -15.0) and math.isclose(split["both"]["mean_diff"], 10.0)
    assert math.isclose(split["neither"]["contribution"], 2 / 5 * -15.0)
    assert math.isclose(split["pooled_diff"], row["route_completion"]["diff"])  # one group: the same mean
    assert math.isclose(split["pooled_diff"], (-60 + 50 + 0 - 30 + 10) / 5)
    neither = split["neither"]
    assert (neither["timeout_a"], neither["timeout_b"]) == (0.0, 50.0)
    assert (neither["efficiency_a"], neither["efficiency_b"]) == (90.0, 65.0)
    assert neither["ci_low"] <= -15.0 <= neither["ci_high"]
    out = str(tmp_path / "res")
    assert main(["--pair", "x", a, b, "--out", out]) == 0
    assert "| x | -6.00 | 2, -15.00 [" in Path(out + ".md").read_text()


def test_route_completion_split_without_pairs(tmp_path):
    a = _write(tmp_path / "a.jsonl", [(1, 0.0, 100.0)])
    b = _write(tmp_path / "b.jsonl", [(2, 0.0, 100.0)])
    split = compare(load(a), load(b))["rc_by_outcome"]
    assert split["pairs"] == 0 and all(split[o]["pairs"] == 0 for o in ("neither", "only_a", "only_b", "both"))
    assert math.isnan(split["pooled_diff"]) and math.isnan(split["neither"]["ci_low"])
