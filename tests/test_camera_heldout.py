"""A tiny stage-1 camera model learns something it can show on a scene it never saw: held-out map AP and the share of
vehicles it finds rise, and the held-out detection and map losses fall, against the untrained model (issue 14). Its
own file, so that the test runner can place it beside the other camera tests instead of after them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gamead.checkpoint import CHECKPOINT
from gamead.data import anchors as anchors_mod
from gamead.data import record
from gamead.data.loader import FrameDataset
from gamead.train import train
from tests.test_camera_training import RESOLUTION, _cfg

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> str:
    """Two rendered intersection scenes of 8 keyframes at 96x32 with small k-means anchors (the training set)."""
    root = tmp_path_factory.mktemp("camera_world")
    record.record_dataset("intersection", 2, root, cameras=True, resolution=RESOLUTION,
                          world_overrides={"episode_keyframes": 8}, progress=False)  # fmt: skip
    found = anchors_mod.compute_anchors(root, num_detection=16, num_map=8, progress=False)
    anchors_mod.save_anchors(found, root / "anchors.npz")
    return str(root)


@pytest.mark.slow
def test_held_out_perception_improves_over_the_untrained_model(world: str, tmp_path, monkeypatch) -> None:
    """Stage 1 on the two fixture scenes, evaluated on a scene recorded with another seed: the map AP rises, the
    share of GT boxes within 30 m that a prediction of their class finds within 4 m rises, and the detection losses
    fall on it. (Measured, 2026-12-23: found 0 of 6 -> 5 of 6 after 30 steps; the held-out car AP stays near 0 at
    this budget, 0.000 -> 0.003, so the test does not ask for it.)"""
    from gamead.checkpoint import model_from_checkpoint
    from gamead.evaluate import evaluate_perception

    torch.set_num_threads(1)
    monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")
    held = tmp_path / "held"
    record.record_dataset("intersection", 1, held, cameras=True, resolution=RESOLUTION, seed=7,
                          world_overrides={"episode_keyframes": 8}, progress=False)  # fmt: skip
    cfg = _cfg(30, stage=1).replace(train__lr=3e-3)
    scores = {}
    for steps in (1, 30):  # measured (loaded machine): map AP 0.007 -> 0.087 after 30 steps, 0.113 after 60
        result = train(cfg.replace(train__steps=steps), world, tmp_path / f"s{steps}", progress=False)
        model, model_cfg, _ = model_from_checkpoint(tmp_path / f"s{steps}" / CHECKPOINT)
        scores[steps] = evaluate_perception(model, held, batch_size=2, loss_cfg=model_cfg)
    for term in ("det_cls", "map_cls"):  # the training losses fall too (measured: 0.33 x and 0.28 x, last 6 / first 6)
        series = [r[term] for r in result.losses]
        assert np.mean(series[-6:]) < 0.7 * np.mean(series[:6]), term
    before, after = scores[1], scores[30]
    assert after["map"]["mAP"] > before["map"]["mAP"] + 0.02
    assert _found(after) >= _found(before) + 0.3 and sum(r["gt"] for r in after["detection_errors"]) >= 4
    for term in ("det_cls", "map_cls"):
        assert after["loss"][term] < before["loss"][term], term
    assert before["detection_ap"]["frames"] == after["detection_ap"]["frames"] == len(FrameDataset(held))


def _found(metrics: dict) -> float:
    """The share of GT boxes found (detection_errors), over every band."""
    rows = [r for r in metrics["detection_errors"] if r["gt"]]
    return sum(r["found"] * r["gt"] for r in rows) / max(1, sum(r["gt"] for r in rows))
