"""Camera mode end to end on the world's rendered cameras: the loss falls, two-stage training through the CLI, exact
resume, evaluation (planning, motion, map) and detection through the devkit on converted nuScenes data (issue 7
items 6-8)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from gamead import cli
from gamead.checkpoint import CHECKPOINT, load_checkpoint
from gamead.config import ExperimentConfig, get_config
from gamead.data import anchors as anchors_mod
from gamead.data import record
from gamead.data.loader import FrameDataset
from gamead.evaluate import evaluate
from gamead.train import train

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")

RESOLUTION = (96, 32)  # (W, H) of the rendered cameras


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> str:
    """Two rendered intersection scenes of 8 keyframes at 96x32, 6 cameras, with small k-means anchors."""
    root = tmp_path_factory.mktemp("camera_world")
    record.record_dataset(
        "intersection", 2, root, cameras=True, resolution=RESOLUTION, world_overrides={"episode_keyframes": 8},
        progress=False,
    )  # fmt: skip
    found = anchors_mod.compute_anchors(root, num_detection=16, num_map=8, progress=False)
    anchors_mod.save_anchors(found, root / "anchors.npz")
    return str(root)


def _cfg(steps: int, stage: int = 2) -> ExperimentConfig:
    return get_config("tiny-camera").replace(
        camera__embed_dim=32, camera__decoder__ffn_dim=64, camera__detection__bank__num_queries=16,
        camera__detection__bank__num_temporal=8, camera__detection__num_learned_points=1,
        camera__map__bank__num_queries=8, camera__map__bank__num_temporal=2, camera__backbone__frozen_stages=1,
        camera__stage=stage, train__steps=steps, train__batch_size=2, train__lr=1e-3, train__warmup_steps=3,
        train__checkpoint_every=100, train__log_every=100,
    )  # fmt: skip


@pytest.mark.slow
def test_camera_training_reduces_the_loss(world: str, tmp_path) -> None:
    torch.set_num_threads(1)
    # 12 stage-2 steps (measured: total 0.87 x, det_cls 0.72 x, map_cls 0.70 x, plan_reg 0.63 x, last 4 / first 4);
    # stage 1's perception learning is tested at length in tests/test_camera_heldout.py
    result = train(_cfg(12), world, tmp_path / "run", progress=False)
    totals = [r["total"] for r in result.losses]
    assert len(totals) == 12 and all(math.isfinite(t) for t in totals)
    assert np.mean(totals[-4:]) < 0.95 * np.mean(totals[:4])
    for key in ("det_cls", "map_cls", "plan_reg"):
        series = [r[key] for r in result.losses]
        assert np.mean(series[-4:]) < np.mean(series[:4]), key


@pytest.mark.slow
def test_two_stage_training_through_the_cli(world: str, tmp_path, capsys) -> None:
    torch.set_num_threads(1)
    config = tmp_path / "cam.json"
    config.write_text(_cfg(2).to_json())
    base = ["train", "--config", str(config), "--data", world, "--steps", "2"]
    assert cli.main([*base, "--out", str(tmp_path / "s1"), "--stage", "1"]) == 0
    stage1 = load_checkpoint(tmp_path / "s1" / CHECKPOINT)
    assert stage1["config"]["camera"]["stage"] == 1 and stage1["config"]["camera"]["backbone"]["lr_scale"] == 0.5
    assert not any(k.startswith("planner.") for k in stage1["model"])
    assert stage1["memory"]["planner"] is None and stage1["memory"]["detection"] is not None
    # the config says the size it was trained at (the store's, not tiny-camera's 352 x 128): what closed loop renders
    assert (_cfg(2).camera.image_width, _cfg(2).camera.image_height) == (352, 128) != RESOLUTION
    camera = stage1["config"]["camera"]
    assert (camera["image_width"], camera["image_height"]) == RESOLUTION
    assert "352 x 128 -> 96 x 32, the store's images" in capsys.readouterr().out
    init = ["--init", str(tmp_path / "s1" / CHECKPOINT)]
    assert cli.main([*base, "--out", str(tmp_path / "s2"), "--stage", "2", *init]) == 0
    stage2 = load_checkpoint(tmp_path / "s2" / CHECKPOINT)
    assert stage2["config"]["camera"]["stage"] == 2 and any(k.startswith("planner.") for k in stage2["model"])
    groups = stage2["optimizer"]["param_groups"]
    assert groups[1]["initial_lr"] == pytest.approx(0.1 * groups[0]["initial_lr"])
    assert cli.main(["train", "--config", "tiny-object", "--data", world, "--out", str(tmp_path / "o"), "--stage", "1"])
    assert "two-stage training is for camera configs" in capsys.readouterr().err
    assert cli.main(["eval", "--ckpt", str(tmp_path / "s1" / CHECKPOINT), "--data", world,
                     "--out", str(tmp_path / "eval")]) == 0  # fmt: skip
    saved = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert saved["stage"] == 1 and set(saved) >= {"detection_ap", "map"} and "motion" not in saved
    assert not (tmp_path / "eval" / "planning.npz").exists()
    assert "stage-1 checkpoint: perception metrics only" in capsys.readouterr().out


def test_camera_resume_is_exact(world: str, tmp_path) -> None:
    torch.set_num_threads(1)
    full = train(_cfg(4), world, tmp_path / "full", progress=False)
    train(_cfg(4), world, tmp_path / "part", progress=False, stop_after=2)
    rest = train(_cfg(4), world, tmp_path / "part", resume=True, progress=False)
    assert [r["step"] for r in rest.losses] == [3, 4]
    assert [r["total"] for r in rest.losses] == [r["total"] for r in full.losses[2:]]


def test_evaluate_a_camera_checkpoint(world: str, tmp_path) -> None:
    torch.set_num_threads(1)
    train(_cfg(1), world, tmp_path / "run", progress=False)
    metrics = evaluate(tmp_path / "run" / CHECKPOINT, world, tmp_path / "eval", progress=False)
    assert "motion" in metrics and "map" in metrics and "detection_ap" in metrics
    assert set(metrics["motion"]) >= {"minADE", "minFDE", "MR", "EPA"}
    ap = metrics["detection_ap"]
    assert ap["frames"] == len(FrameDataset(world)) and ap["max_range"] == 30.0 and "car" in ap["num_gt"]
    assert 0.0 <= ap["AP_car"] <= 1.0
    assert "mAP" in metrics["map"]
    saved = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert saved["config"] == "tiny-camera"
    frames = np.load(tmp_path / "eval" / "planning.npz")["pred"]
    assert frames.shape == (len(FrameDataset(world)), 6, 2) and np.isfinite(frames).all()


@pytest.mark.slow
def test_detection_through_the_devkit_on_converted_nuscenes(tmp_path, capsys) -> None:
    """`gamead eval --nuscenes` on a converted store: planning, motion, map, and the devkit's DetectionEval of the
    decoded boxes (an untrained model: the pipeline is checked, not the score)."""
    from gamead.data import nuscenes as nu
    from gamead.testing import nuscenes_fixture as fx

    torch.set_num_threads(1)
    info = fx.make_nuscenes_fixture(tmp_path / "nuscenes")
    nu.convert_nuscenes(info.root, info.version, tmp_path / "store", nu.ConvertConfig(RESOLUTION), progress=False)
    args = ["eval", "--ckpt", _checkpoint(tmp_path), "--data", str(tmp_path / "store"), "--out", str(tmp_path / "ev")]
    assert cli.main([*args, "--nuscenes", str(info.root), info.version, info.split]) == 0
    metrics = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    detection = metrics["detection"]
    assert 0.0 <= detection["mean_ap"] <= 1.0 and 0.0 <= detection["nd_score"] <= 1.0
    assert set(detection["present_classes"]) >= {"car", "pedestrian"}
    results = json.loads((tmp_path / "ev" / "detection_results.json").read_text())["results"]
    assert results and all(len(boxes) <= 500 for boxes in results.values())
    assert "detection: mean_ap=" in capsys.readouterr().out


def _checkpoint(tmp_path) -> str:
    """An untrained tiny camera checkpoint in the train loop's format (no data needed)."""
    from gamead.model import build_model

    cfg = _cfg(1)
    model = build_model(cfg)
    path = tmp_path / "ckpt.pt"
    torch.save({"model": model.state_dict(), "config": cfg.to_dict(), "step": 0}, path)
    return str(path)


def _ddp_worker(rank: int, world: str, out: str, port: int) -> None:
    """One rank of the two-stage DDP smoke: stage 1 (2 steps), then stage 2 from its checkpoint, one process group."""
    import os

    os.environ.update(WORLD_SIZE="2", RANK=str(rank), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))  # fmt: skip
    torch.set_num_threads(1)
    try:
        train(_cfg(2, stage=1).replace(train__batch_size=1), world, f"{out}/s1", progress=False)
        torch.distributed.barrier()  # rank 0 writes the checkpoint stage 2 starts from (torchrun: a second launch)
        train(_cfg(2, stage=2).replace(train__batch_size=1), world, f"{out}/s2", progress=False,
              init=f"{out}/s1/{CHECKPOINT}")  # fmt: skip
    finally:
        torch.distributed.destroy_process_group()


@pytest.mark.slow
def test_two_process_gloo_camera_smoke(world: str, tmp_path) -> None:
    """DDP (gloo, 2 ranks), both stages in one process group: stage 1 leaves the planner-input projections unused,
    stage 2 (from stage 1's checkpoint) uses everything. (One spawn for both: each costs ~8 s of start-up.)"""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "ddp"
    torch.multiprocessing.spawn(_ddp_worker, args=(world, str(out), port), nprocs=2, join=True)
    for stage in (1, 2):
        state = load_checkpoint(out / f"s{stage}" / CHECKPOINT)
        assert state["step"] == 2 and state["config"]["camera"]["stage"] == stage
        assert all(torch.isfinite(v).all() for v in state["model"].values() if v.is_floating_point())
    assert any(k.startswith("planner.") for k in state["model"])  # stage 2 holds the planner
