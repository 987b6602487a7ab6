"""`gamead camera-study --plan-steps`: a whole tiny study through stage 2, the object twins, open loop and closed loop
from rendered cameras, and a rerun that finds it finished (gamead/study/camera_planning.py)."""

from __future__ import annotations

import json

import pytest

from gamead.cli import main
from gamead.study.camera_planning import PLANNERS
from tests.camera_world import tiny_camera_study


@pytest.mark.slow
def test_tiny_planning_study_runs_reports_and_resumes(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")
    # 8 keyframes: two frames per scene with the 3 s future the L2 needs
    argv = [*tiny_camera_study(tmp_path, keyframes=8), "--steps", "1", "--plan-steps", "1", "--family",
            "intersection", "--episodes", "1", "--episode-keyframes", "3"]  # fmt: skip
    assert main(argv) == 0
    tasks = [json.loads(line)["task"] for line in (tmp_path / "runs" / "timings.jsonl").read_text().splitlines()]
    assert {f"{k} {p}-seed0" for p in PLANNERS for k in ("plan_train", "plan_test", "drive")} <= set(tasks)
    # a camera planner trains after its stage-1 model (stage 2 starts from it)
    assert tasks.index("plan_train cam_gamead-seed0") > tasks.index("train rta-seed0")
    assert tasks.index("plan_train cam_baseline-seed0") > tasks.index("train rta_off-seed0")
    planning = json.loads((tmp_path / "res" / "camera_study.json").read_text())["planning"]
    for name, row in planning["rows"].items():
        assert row["episodes"] == 1 and row["L2_avg"] > 0 and row["ms_per_keyframe"] > 0, name
    rows = planning["rows"]
    assert rows["cam_gamead"]["L2_over_object"] == pytest.approx(rows["cam_gamead"]["L2_avg"] /
                                                                 rows["obj_gamead"]["L2_avg"])  # fmt: skip
    assert {p["pairs"] for p in planning["pairs"].values()} == {1}
    text = (tmp_path / "res" / "camera_study.md").read_text()
    assert "## Closed loop from images: intersection" in text and "| cam_gamead − cam_baseline | 1 |" in text
    done = (tmp_path / "runs" / "timings.jsonl").read_text().splitlines()
    assert main(argv) == 0  # a rerun finds every task finished: no new work is timed
    assert (tmp_path / "runs" / "timings.jsonl").read_text().splitlines() == done
