"""The demo end to end at toy scale: every stage runs, resumes, and writes the table, the JSON and the pictures."""

from __future__ import annotations

import json

import pytest

from gamead import demo
from gamead.demo import DemoConfig, run_demo

TOY = DemoConfig(train_scenes=2, val_scenes=1, steps=4, closed_loop_episodes=1, workers=1, pictures=1,
                 episode_keyframes=8)  # fmt: skip


@pytest.mark.slow
def test_demo_runs_end_to_end_and_resumes(tmp_path, capsys):
    results = run_demo(tmp_path, TOY, progress=False)
    printed = capsys.readouterr().out
    for name in ("expert", "cv", "GameAD", "SparseDrive"):
        assert f"| {name} |" in printed
        assert name in results["open_loop"] and name in results["closed_loop"]
    assert results["open_loop"]["expert"]["L2_avg"] == 0.0  # the expert row replays the GT drive
    assert results["open_loop"]["GameAD"]["num_samples"] == results["open_loop"]["cv"]["num_samples"] > 0
    report = tmp_path / "report"
    for name in ("report.md", "bev_0.png", "attention_0.png", "risk_0.png", "training_curves.png"):
        assert (report / name).stat().st_size > 0, name
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["closed_loop"]["expert"]["episodes"] == 1
    assert {name: run["step"] for name, run in saved["trained"].items()} == {"GameAD": 4, "SparseDrive": 4}
    assert "GameAD trained for 4 steps (preset `tiny-object`, seed 0)" in (report / "report.md").read_text()
    # the paired row: GameAD minus the baseline on the same seeds, here one pair, so the difference of the two means
    assert "| GameAD − SparseDrive | 1 |" in printed and saved["paired"]["pairs"] == 1
    for key in ("collision", "driving_score", "route_completion"):
        gamead, base = (saved["closed_loop"][n]["scores"][key]["mean"] for n in ("GameAD", "SparseDrive"))
        assert saved["paired"]["scores"][key]["mean"] == pytest.approx(gamead - base)
    # a second run reuses the data, the checkpoints and the finished episodes
    again = run_demo(tmp_path, TOY, progress=False)
    assert "reused 3" in capsys.readouterr().out
    assert again["open_loop"]["GameAD"]["L2_avg"] == pytest.approx(results["open_loop"]["GameAD"]["L2_avg"])


def test_paired_table_reads_the_paired_difference():
    """The demo's paired row: B (GameAD) minus A (SparseDrive), McNemar as only GameAD / only SparseDrive collides."""
    from gamead.metrics.paired import paired_difference

    base = {0: {"status": "ok", "collision": 0.0, "driving_score": 100.0, "route_completion": 100.0},
            1: {"status": "ok", "collision": 0.0, "driving_score": 100.0, "route_completion": 100.0}}  # fmt: skip
    mine = {0: {"status": "ok", "collision": 1.0, "driving_score": 30.0, "route_completion": 50.0},
            1: {"status": "ok", "collision": 0.0, "driving_score": 100.0, "route_completion": 100.0}}  # fmt: skip
    table = demo.paired_table(paired_difference({0: (base, mine)})).splitlines()
    assert (
        table[0]
        == "| paired (same seeds) | episodes | Δcol % [95 % CI] | ΔDS [95 % CI] | ΔRC % [95 % CI] | McNemar b / c, p |"
    )
    assert table[2].startswith(
        "| GameAD − SparseDrive | 2 | 50.0 [0.0, 100.0] | -35.0 [-70.0, 0.0] | -25.0 [-50.0, 0.0]"
    )
    assert table[2].endswith("| 1 / 0, 1 |")
