"""bench/camera_profile.py: each part's time excludes the parts nested in it, and a real profile of a tiny camera
model on random frames accounts for the whole step."""

from __future__ import annotations

import time

import pytest
import torch

from bench.camera_profile import PARTS, PartTimer, category, main, profile


class _Sleep(torch.nn.Module):
    def __init__(self, seconds: float, child: torch.nn.Module | None = None) -> None:
        super().__init__()
        self.seconds, self.child = seconds, child

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        time.sleep(self.seconds)
        return x if self.child is None else self.child(x)


def test_parts_are_found_by_path_and_type() -> None:
    assert category("encoder.image_encoder.neck", torch.nn.Identity()) == "fpn"
    assert category("encoder.image_encoder.neck.inner.0", torch.nn.Identity()) == "fpn"
    assert category("encoder.detection_x", torch.nn.Identity()) is None  # a prefix of a name is not its part
    assert category("planner.layers.0", torch.nn.Identity()) == "planner"


def test_nested_parts_are_counted_once_and_unnamed_children_count_to_their_parent() -> None:
    inner = _Sleep(0.06)
    model = torch.nn.Module()
    model.head = _Sleep(0.03, _Sleep(0.02, inner))  # head -> an unnamed layer -> a nested part of its own
    parts = {"head": "det head", "head.child.child": "deformable"}
    timer = PartTimer(model, lambda path, module: parts.get(path))
    model.head(torch.zeros(1))
    assert set(timer.seconds) == {"det head", "deformable"}
    assert timer.seconds["det head"] == pytest.approx(0.05, abs=0.015)  # 0.03 + the unnamed layer's 0.02
    assert timer.seconds["deformable"] == pytest.approx(0.06, abs=0.015)
    model.head(torch.zeros(1))
    assert timer.seconds["deformable"] == pytest.approx(0.12, abs=0.03)  # calls add up


@pytest.mark.slow
def test_a_tiny_profile_accounts_for_the_step(capsys) -> None:
    import argparse

    args = argparse.Namespace(preset="tiny-camera", stage=1, batch=1, steps=1, warmup=0, threads=1, data=None)
    result = profile(args)
    for variant in ("gamead", "baseline"):
        row = result["variants"][variant]
        assert set(row["parts_s"]) == set(PARTS) and row["parts_s"]["data"] == 0.0
        assert row["parts_s"]["backbone"] > 0 and row["parts_s"]["deformable"] > 0
        assert sum(row["parts_s"].values()) == pytest.approx(row["step_s_median"], rel=0.05)
    gamead, baseline = (result["variants"][v]["parts_s"] for v in ("gamead", "baseline"))
    assert baseline["rta"] == 0.0 and gamead["rta"] > 0
    assert main(["--steps", "0"]) == 2
