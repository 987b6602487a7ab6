"""`gamead export`: a model as one ONNX file. onnxruntime must give PyTorch's plans and scores (<= 1e-4) over frames of
two scenes with the memory carried, the file must drive the same closed-loop episodes as its checkpoint, and every
consumer (closed loop, eval, the Bench2Drive bridge) takes it where it takes a checkpoint."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from gamead import cli
from gamead.config import ExperimentConfig, tiny_object
from gamead.export import ExportConfig, check_parity, example_batches, example_frames, export_checkpoint
from gamead.io import save_torch
from gamead.model import build_model
from gamead.onnx_runtime import (
    OnnxModel,
    check_counts,
    flatten,
    load_model,
    pad_batch,
    set_postprocessing,
    unflatten,
)
from gamead.outputs import Memory, PlanMemory
from gamead.sim import closed_loop as cl
from gamead.types import collate
from tests.sim.test_closed_loop_camera import _camera_cfg

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")

TOLERANCE = 1e-4
"""The parity goal: max |onnxruntime - PyTorch| on plans and scores, float32."""


def _save(cfg: ExperimentConfig, path: Path, seed: int = 0) -> str:
    torch.manual_seed(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_torch({"model": build_model(cfg).state_dict(), "config": cfg.to_dict(), "step": 7}, path)
    return str(path)


@pytest.fixture(scope="module")
def object_file(tmp_path_factory) -> tuple[str, str, dict]:
    root = tmp_path_factory.mktemp("object")
    ckpt = _save(tiny_object(), root / "run" / "checkpoint.pt")
    out = str(root / "model.onnx")
    return ckpt, out, export_checkpoint(ckpt, out)


@pytest.fixture(scope="module")
def camera_file(tmp_path_factory) -> tuple[str, str, dict]:
    root = tmp_path_factory.mktemp("camera")
    ckpt = _save(_camera_cfg(stage=2), root / "run" / "checkpoint.pt")
    out = str(root / "model.onnx")
    return ckpt, out, export_checkpoint(ckpt, out)


SCENES = (("merge", 3), ("intersection", 5), ("city", 2))
"""Episodes the parity runs on besides the export's own: few agents (merge: about 10), and a crowd (city: 60-100,
above every top-k of the planner: 32 kept by MRSA, 50 agent keys, 64 risk agents)."""


def _two_scenes(cfg: ExperimentConfig, frames: int = 6, scenes: tuple = SCENES[:2]) -> list:
    """Batches of world episodes in a row (other families and seeds than the export's), is_first at each start."""
    configs = [dataclasses.replace(ExportConfig(), family=f, seed=s) for f, s in scenes]
    return [b for scene in configs for b in example_batches(example_frames(cfg, scene, frames), 1)]


@pytest.mark.parametrize("which", ["object_file", "camera_file"])
def test_onnxruntime_matches_pytorch_over_two_scenes_with_memory(which: str, request) -> None:
    torch.set_num_threads(1)
    ckpt, out, result = request.getfixturevalue(which)
    assert result["plan"] <= TOLERANCE and result["scores"] <= TOLERANCE and result["frames"] >= 6
    model, cfg, _ = load_model(ckpt)
    batches = _two_scenes(cfg, scenes=SCENES if cfg.mode == "object" else SCENES[:2])
    diff = check_parity(model.eval(), OnnxModel(out), batches, TOLERANCE)
    assert diff["frames"] == len(batches) and diff["plan"] <= TOLERANCE and diff["scores"] <= TOLERANCE
    counts = {int(b.agent_boxes.shape[1]) for b in batches}
    if cfg.mode == "object":  # the file took every agent count of these frames, from few to a crowd
        assert min(counts) < 32 and max(counts) > 64, counts
    if cfg.mode == "camera":
        assert diff["detection_confidence"] <= TOLERANCE


def test_the_difference_check_can_fail(object_file) -> None:
    ckpt, out, _ = object_file
    model, cfg, _ = load_model(ckpt)
    with torch.no_grad():  # another model's weights: the check must see it
        for p in model.planner.parameters():
            p.add_(0.05)
    with pytest.raises(ValueError, match="differs from PyTorch"):
        check_parity(model.eval(), OnnxModel(out), _two_scenes(cfg, 2), TOLERANCE)


def test_the_file_says_what_it_holds(object_file) -> None:
    ckpt, out, result = object_file
    model = OnnxModel(out)
    meta = model.meta
    assert meta["checkpoint_sha256"] == __import__("hashlib").sha256(Path(ckpt).read_bytes()).hexdigest()
    assert meta["step"] == 7 and meta["preset"] == "tiny-object" and meta["version"] == __import__("gamead").__version__
    assert model.config == load_model(ckpt)[1]
    assert meta["batch_size"] == 1 and meta["max_agents"] == 160 and meta["rescore"] is True
    specs = {spec["name"]: spec["shape"] for spec in meta["inputs"]}
    assert specs["agent_boxes"] == [1, None, 7] and specs["map_polylines"][1] is None  # any count
    names = [spec["name"] for spec in meta["inputs"]]
    assert names[:3] == ["timestamp", "is_first", "ego_pose"] and "memory.planner.queue_feat" in names
    assert result["bytes"] == Path(out).stat().st_size > 0
    assert model.planner is not None and model.planner.cfg.rescore


def test_a_stage1_camera_file_gives_perception_only(tmp_path) -> None:
    torch.set_num_threads(1)
    ckpt = _save(_camera_cfg(stage=1), tmp_path / "s1" / "checkpoint.pt")
    result = export_checkpoint(ckpt, str(tmp_path / "s1.onnx"), ExportConfig(check_frames=3))
    assert result["detection_confidence"] <= TOLERANCE and "plan" not in result  # no planner: nothing to compare
    model = OnnxModel(tmp_path / "s1.onnx")
    outputs, memory = model(example_batches(example_frames(model.config, ExportConfig(), 1), 1)[0])
    assert model.planner is None and outputs.planner is None and memory.planner is None
    assert outputs.perception.detection.confidence.shape[1] == model.config.camera.detection.bank.num_queries


def test_closed_loop_drives_the_same_episodes_as_the_checkpoint(object_file, tmp_path) -> None:
    torch.set_num_threads(1)
    ckpt, out, _ = object_file
    runs = {}
    for name, planner in (("ckpt", ckpt), ("onnx", out)):
        cfg = cl.ClosedLoopConfig(planner=planner, family="intersection", out=str(tmp_path / name), episodes=3,
                                  world_overrides={"episode_keyframes": 8})  # fmt: skip
        cl.run_closed_loop(cfg, progress=False)
        runs[name] = cl.read_episodes(cfg.episode_file)
    assert [e["status"] for e in runs["onnx"]] == ["ok"] * 3
    for a, b in zip(runs["ckpt"], runs["onnx"], strict=True):
        assert a["seed"] == b["seed"] and a["collision"] == b["collision"] and a["keyframes"] == b["keyframes"]
        assert abs(a["route_completion"] - b["route_completion"]) / 100 <= 1e-3  # percent in the record
    identity = cl.run_identity(cl.ClosedLoopConfig(planner=out, family="intersection", out=str(tmp_path)))
    assert identity["planner"]["name"] == "onnx"


def test_eval_takes_the_file_and_gives_the_checkpoints_numbers(object_file, tmp_path) -> None:
    from gamead.testing.fakes import random_store

    ckpt, out, _ = object_file
    store = random_store(tmp_path / "store", num_scenes=2, num_frames=4)
    base = cli.main(["eval", "--ckpt", ckpt, "--data", store, "--out", str(tmp_path / "a"), "--batch-size", "1"])
    assert base == 0
    assert cli.main(["eval", "--ckpt", out, "--data", store, "--out", str(tmp_path / "b")]) == 0
    a = np.load(tmp_path / "a" / "planning.npz")["pred"]
    b = np.load(tmp_path / "b" / "planning.npz")["pred"]
    assert a.shape == b.shape and np.abs(a - b).max() <= TOLERANCE
    metrics = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert metrics["checkpoint"] == out and metrics["step"] == 7


def test_the_bridge_drives_a_camera_file(camera_file, tmp_path) -> None:
    torch.set_num_threads(1)
    _, out, _ = camera_file
    args = ["closed-loop", "--planner", out, "--family", "intersection", "--episodes", "1",
            "--episode-keyframes", "2", "--out", str(tmp_path / "b2d"), "--through", "bench2drive"]  # fmt: skip
    assert cli.main(args) == 0
    episodes = cl.read_episodes(next((tmp_path / "b2d").glob("episodes_*.jsonl")))
    assert [e["status"] for e in episodes] == ["ok"]


def test_refusals_name_the_file_and_the_flag(object_file, tmp_path, capsys) -> None:
    ckpt, out, _ = object_file
    model = OnnxModel(out)
    with pytest.raises(ValueError, match="export it again with --no-rescore"):
        set_postprocessing(model, False, None, out)
    with pytest.raises(ValueError, match=r"--risk-select 0\.5"):
        set_postprocessing(model, True, 0.5, out)
    frames = example_frames(model.config, ExportConfig(), 1)
    with pytest.raises(ValueError, match="--batch-size 2"):
        model(collate(frames * 2))
    with pytest.raises(ValueError, match=r"at most 2 \(export again with a larger --max-agents\)"):
        check_counts(collate(frames), 2, 64, out)
    small = OnnxModel(out)
    small.meta["max_map"] = 1
    with pytest.raises(ValueError, match=r"map elements \(map_polylines\), the file takes at most 1"):
        small(collate(frames))
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(ValueError, match=r"bad\.onnx: not a readable ONNX file"):
        OnnxModel(bad)
    assert cli.main(["export", "--ckpt", ckpt, "--out", str(tmp_path / "m.pt")]) == 2
    assert "expected a file name ending in .onnx" in capsys.readouterr().err
    assert cli.main(["export", "--ckpt", str(tmp_path / "none.pt"), "--out", str(tmp_path / "m.onnx")]) == 2
    assert "no such checkpoint" in capsys.readouterr().err and not (tmp_path / "m.onnx").exists()
    assert cli.main(["closed-loop", "--planner", out, "--family", "merge", "--episodes", "1", "--no-rescore",
                     "--out", str(tmp_path / "cl")]) == 2  # fmt: skip
    assert "exported with rescoring on" in capsys.readouterr().err


def test_export_cli_writes_a_file_without_rescoring(object_file, tmp_path, capsys) -> None:
    ckpt, _, _ = object_file
    out = tmp_path / "plain.onnx"
    assert cli.main(["export", "--ckpt", ckpt, "--out", str(out), "--no-rescore", "--check-frames", "3"]) == 0
    assert "max |diff| plan" in capsys.readouterr().out
    assert OnnxModel(out).planner.cfg.rescore is False


def test_padding_agents_and_map_changes_no_plan() -> None:
    torch.manual_seed(0)
    cfg = tiny_object()
    model = build_model(cfg).eval()
    for batch in example_batches(example_frames(cfg, ExportConfig(), 2), 1)[:1]:
        with torch.no_grad():
            plain, _ = model(batch)
            padded, _ = model(pad_batch(batch, 40, 40))
        assert torch.allclose(plain.plan, padded.plan, atol=1e-5)
        assert torch.allclose(plain.planner.command_scores, padded.planner.command_scores, atol=1e-5)


def test_flatten_and_unflatten_round_trip_with_shared_tensors() -> None:
    shared = torch.arange(3.0)
    plan = PlanMemory.empty(1, 2, 6, 4)
    tree = (Memory(None, None), [shared, shared, {"no": 1}.get("no")], plan, (2, "x"))
    schema, named = flatten(tree)
    assert [name for name, _ in named][:1] == ["1.0"] and len(named) == 1 + 6  # the shared tensor once
    back = unflatten(json.loads(json.dumps(schema)), [t for _, t in named])
    assert back[1][0] is back[1][1] and back[1][2] == 1 and back[3] == (2, "x")
    assert isinstance(back[2], PlanMemory) and torch.equal(back[2].command, plan.command)
    _, every = flatten(tree, dedupe=False)
    assert len(every) == 2 + 6
    with pytest.raises(TypeError, match="holds a dict"):
        flatten({"a": shared})


def test_atan2_exports_with_torchs_values_at_zeros(tmp_path) -> None:
    import io

    import onnxruntime

    from gamead.export import OPSET, _atan2

    values = torch.tensor([0.0, -0.0, 1.0, -1.0, 1e-30, -2.5, 3.0])
    y, x = torch.meshgrid(values, values, indexing="ij")

    class Atan2(torch.nn.Module):
        def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
            return torch.atan2(a, b)

    buffer = io.BytesIO()
    torch.onnx.register_custom_op_symbolic("aten::atan2", _atan2, OPSET)
    try:
        torch.onnx.export(Atan2(), (y, x), buffer, input_names=["a", "b"], opset_version=OPSET, dynamo=False)
    finally:
        torch.onnx.unregister_custom_op_symbolic("aten::atan2", OPSET)
    session = onnxruntime.InferenceSession(buffer.getvalue())
    got = session.run(None, {"a": y.numpy(), "b": x.numpy()})[0]
    np.testing.assert_allclose(got, torch.atan2(y, x).numpy(), atol=1e-6)


def test_a_part_that_cannot_be_exported_is_named(monkeypatch, tmp_path) -> None:
    from gamead.export import export_model
    from gamead.perception import dense_heads

    monkeypatch.setattr(dense_heads, "inverse_4x4", torch.linalg.inv)  # ONNX has no matrix inverse
    torch.manual_seed(0)
    cfg = _camera_cfg(stage=1)
    with pytest.raises(ValueError, match=r"cannot be exported: .*linalg_inv.* \(in dense_heads\.py:\d+, lift_peaks\)"):
        export_model(build_model(cfg), cfg, tmp_path / "m.onnx", ExportConfig(check_frames=2))
    assert not (tmp_path / "m.onnx").exists()
