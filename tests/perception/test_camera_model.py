"""Camera-mode GameAD (perception/sparse_perception.py as the encoder): gradients everywhere, black and empty frames,
the ego feature, module switches, memory, two-stage weights, the paper preset's forward (issue 7 item 8)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from gamead.checkpoint import initialise_weights
from gamead.config import ExperimentConfig, get_config
from gamead.losses import compute_losses, matched_motion_targets
from gamead.model import GameAD, build_model
from gamead.perception.online_map import map_heights
from gamead.perception.sparse_perception import SparsePerception, detection_anchors, map_anchors
from gamead.perception.topology_anchoring import BidirectionalTopologyAnchoring, TopologyAnchoring
from gamead.testing.fakes import random_cameras, random_frame
from gamead.types import MAP_POINTS, MOTION_STEPS, PLAN_STEPS, CameraSet, collate, empty_frame

IMAGE = (32, 64)


SMALL = {
    "camera__embed_dim": 32, "camera__decoder__ffn_dim": 64, "camera__detection__bank__num_queries": 16,
    "camera__detection__bank__num_temporal": 8, "camera__detection__num_learned_points": 1,
    "camera__map__bank__num_queries": 8, "camera__map__bank__num_temporal": 2,
}  # fmt: skip
"""ExperimentConfig.replace changes of the test-sized camera config."""


def tiny_cfg(**changes: object) -> ExperimentConfig:
    """A test-sized camera config: C = 32 perception, 16 / 8 queries, the tiny-object planner (C = 64); `changes` as
    ExperimentConfig.replace takes them (on top of SMALL)."""
    return get_config("tiny-camera").replace(**{**SMALL, **changes})


def camera_batch(seed: int = 0, b: int = 2, index: int = 0, agents: int = 4, maps: int = 3, first: bool = True):
    rng = np.random.default_rng(seed)
    frames = [random_frame(rng, f"s{i}", index, agents, maps, cameras=True, image_size=IMAGE) for i in range(b)]
    return collate(frames, is_first=[first] * b)


def _two_frames(model: torch.nn.Module, cfg: ExperimentConfig):
    """Run a first and a second frame (memory used); return the second frame's losses."""
    batch = camera_batch(0)
    _, memory = model(batch)
    batch2 = camera_batch(1, index=1, first=False)
    batch2.command = batch.command
    out, memory = model(batch2, memory.detach())
    return compute_losses(out, batch2, cfg), out


@pytest.mark.parametrize("variant", ["full", "baseline", "bidirectional", "tiny-camera"])
def test_every_parameter_gets_a_gradient(variant: str) -> None:
    torch.manual_seed(0)
    cfg = tiny_cfg(modules__rta__bidirectional=variant == "bidirectional")
    if variant == "tiny-camera":  # the preset itself: 100 / 20 queries, C = 64
        cfg = get_config("tiny-camera")
    if variant == "baseline":
        cfg = cfg.replace(modules=cfg.modules.baseline())
    model = build_model(cfg)
    loss, _ = _two_frames(model, cfg)
    loss.total.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert missing == []
    trunk = model.encoder.image_encoder.backbone
    assert any(p.grad.abs().sum() > 0 for p in trunk.parameters())
    assert any(p.grad.abs().sum() > 0 for p in model.planner.parameters())


def test_rta_switch_changes_the_module_set() -> None:
    types = lambda m: {type(x) for x in m.modules()}  # noqa: E731
    full = types(build_model(tiny_cfg()))
    assert TopologyAnchoring in full and BidirectionalTopologyAnchoring not in full
    assert TopologyAnchoring not in types(build_model(tiny_cfg(modules__rta=None)))
    assert BidirectionalTopologyAnchoring in types(build_model(tiny_cfg(modules__rta__bidirectional=True)))


def _black(frame):
    frame.cameras.images[:] = 0
    return frame


@pytest.mark.parametrize("case", ["black", "no_gt", "black_no_gt"])
def test_black_frames_and_no_ground_truth_stay_finite(case: str) -> None:
    torch.manual_seed(0)
    cfg = tiny_cfg()
    model = build_model(cfg)
    rng = np.random.default_rng(0)
    frames = []
    for i in range(2):
        if "no_gt" in case:
            frame = empty_frame(f"e{i}")
            frame.cameras = random_cameras(rng, *IMAGE)
        else:
            frame = random_frame(rng, f"s{i}", 0, 3, 2, cameras=True, image_size=IMAGE)
        frames.append(_black(frame) if "black" in case else frame)
    batch = collate(frames)
    out, memory = model(batch)
    out, memory = model(dataclasses.replace(batch, is_first=torch.zeros(2, dtype=torch.bool)), memory.detach())
    loss = compute_losses(out, batch, cfg)
    loss.total.backward()
    assert torch.isfinite(loss.total)
    assert out.plan.shape == (2, PLAN_STEPS, 2) and torch.isfinite(out.plan).all()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    if "no_gt" in case:
        assert loss.det_box == 0 and loss.map_reg == 0 and loss.motion_reg == 0


def test_tokens_follow_the_detection_head() -> None:
    """Agent tokens = the top planner_agents queries by confidence, with their decoded geometry."""
    torch.manual_seed(0)
    cfg = tiny_cfg(camera__planner_agents=5)
    model = build_model(cfg).eval()
    batch = camera_batch(0)
    with torch.no_grad():
        out, _ = model(batch)
    p, tokens = out.perception, out.tokens
    last = p.detection.last
    conf = last.cls_logits.sigmoid().amax(-1)  # (B, Q): the max class probability, SparseDrive's (no centerness)
    assert tokens.agent_feat.shape == (2, 5, cfg.planner.embed_dim)
    assert torch.equal(p.agent_query, conf.topk(5, dim=1).indices)
    q = p.agent_query[0, 0]
    assert torch.allclose(tokens.agent_pos[0, 0], last.anchor[0, q, :2])
    assert torch.allclose(tokens.agent_confidence[0], conf[0, p.agent_query[0]])
    assert tokens.map_feat.shape == (2, cfg.camera.map.bank.num_queries, cfg.planner.embed_dim)
    centre = p.map.last.anchor[0, 0].view(MAP_POINTS, 2).mean(0)  # (2,)
    assert torch.allclose(tokens.map_centre[0, 0], centre)
    assert out.planner.final.motion.shape[:2] == (2, 5)


def _ego(model: torch.nn.Module, batch) -> torch.Tensor:
    return model.encoder(batch)[0].ego_feat


def test_ego_feature_comes_from_the_front_camera_only() -> None:
    torch.manual_seed(0)
    cfg = tiny_cfg()
    model = build_model(cfg).eval()
    batch = camera_batch(0)
    with torch.no_grad():
        base = _ego(model, batch)
        side = batch.images.clone()
        side[:, 1:] = 1.0 - side[:, 1:]
        other_cams = _ego(model, dataclasses.replace(batch, images=side))
        front = batch.images.clone()
        front[:, 0] = 1.0 - front[:, 0]
        other_front = _ego(model, dataclasses.replace(batch, images=front))
    assert base.shape == (2, cfg.planner.embed_dim)
    assert torch.allclose(base, other_cams, atol=1e-6)
    assert not torch.allclose(base, other_front, atol=1e-4)


def test_matched_motion_targets_by_hand() -> None:
    batch = collate([empty_frame("a")])
    gt = torch.arange(2 * MOTION_STEPS * 2, dtype=torch.float32).view(1, 2, MOTION_STEPS, 2)
    mask = torch.ones(1, 2, MOTION_STEPS, dtype=torch.bool)
    mask[0, 1, 6:] = False
    batch = dataclasses.replace(batch, agent_future=gt, agent_future_mask=mask)
    matching = [(torch.tensor([3, 0]), torch.tensor([1, 0]))]  # query 3 <- GT 1, query 0 <- GT 0
    agent_query = torch.tensor([[3, 2, 0]])  # tokens: queries 3, 2 (unmatched), 0
    future, future_mask, matched = matched_motion_targets(matching, batch, 4, agent_query)
    assert matched.tolist() == [[True, False, True]]
    assert torch.equal(future[0, 0], gt[0, 1]) and torch.equal(future[0, 2], gt[0, 0])
    assert future_mask[0, 0].sum() == 6 and future_mask[0, 1].sum() == 0 and future_mask[0, 2].all()


def test_stage_one_has_no_planner_and_perception_losses_only() -> None:
    torch.manual_seed(0)
    cfg = tiny_cfg(camera__stage=1)
    model = build_model(cfg)
    assert model.planner is None
    batch = camera_batch(0)
    out, memory = model(batch)
    assert memory.planner is None
    loss = compute_losses(out, batch, cfg)
    assert loss.plan_reg is None and loss.motion_cls is None and loss.det_cls > 0
    assert "plan_reg" not in loss.scalars() and "det_cls" in loss.scalars()
    loss.total.backward()
    assert out.tokens is None and out.planner is None  # the planner-input projections stay out of the graph (DDP)
    assert out.perception.agent_query is None
    no_grad = [n for n, p in model.encoder.named_parameters() if p.grad is None]
    assert no_grad and all(n.split(".")[0] in ("agent_proj", "map_proj", "ego_proj") for n in no_grad)
    with pytest.raises(ValueError, match="stage-1"):
        _ = out.plan


def test_stage_two_starts_from_a_stage_one_checkpoint(tmp_path) -> None:
    torch.manual_seed(0)
    stage1 = build_model(tiny_cfg(camera__stage=1))
    path = tmp_path / "checkpoint.pt"
    torch.save({"model": stage1.state_dict()}, path)
    torch.manual_seed(1)
    cfg2 = tiny_cfg(camera__stage=2)
    stage2 = build_model(cfg2)
    missing = initialise_weights(stage2, path)
    assert missing and all(k.startswith("planner.") for k in missing)
    for name, value in stage1.state_dict().items():
        assert torch.equal(stage2.state_dict()[name], value), name
    other = build_model(tiny_cfg(camera__embed_dim=48, camera__decoder__num_groups=4))
    with pytest.raises(ValueError, match="other shapes"):
        initialise_weights(other, path)


def test_backbone_learning_rate_group() -> None:
    cfg = tiny_cfg(camera__backbone__lr_scale=0.1)
    model = build_model(cfg)
    groups = model.parameter_groups(1e-3)
    assert groups[1]["lr"] == pytest.approx(1e-4) and groups[0]["lr"] == 1e-3
    trunk = set(map(id, model.encoder.image_encoder.backbone.parameters()))
    assert {id(p) for p in groups[1]["params"]} == trunk
    assert len(groups[0]["params"]) + len(groups[1]["params"]) == len(list(model.parameters()))


def test_memory_round_trips_through_a_weights_only_checkpoint(tmp_path) -> None:
    torch.manual_seed(0)
    cfg = tiny_cfg()
    model = build_model(cfg).eval()
    batch = camera_batch(0)
    with torch.no_grad():
        _, memory = model(batch)
    torch.save(memory.to_state(), tmp_path / "m.pt")
    restored = model.memory_from_state(torch.load(tmp_path / "m.pt", weights_only=True))
    batch2 = camera_batch(1, index=1, first=False)
    with torch.no_grad():
        a, _ = model(batch2, memory)
        b, _ = model(batch2, restored)
    assert torch.equal(a.plan, b.plan)
    assert torch.equal(a.perception.detection.last.anchor, b.perception.detection.last.anchor)
    assert torch.equal(restored.perception.detection.track_id, memory.perception.detection.track_id)


def test_memory_is_used_and_reset_by_is_first() -> None:
    torch.manual_seed(0)  # an untrained model's confidences lie below the preset's memory_threshold: carry them all
    cfg = tiny_cfg(camera__detection__bank__memory_threshold=0.0, camera__map__bank__memory_threshold=0.0)
    model = build_model(cfg).eval()
    with torch.no_grad():
        _, memory = model(camera_batch(0))
        second = camera_batch(1, index=1, first=False)
        with_memory, _ = model(second, memory)
        fresh, _ = model(dataclasses.replace(second, is_first=torch.ones(2, dtype=torch.bool)), memory)
        none, _ = model(dataclasses.replace(second, is_first=torch.ones(2, dtype=torch.bool)))
    det = lambda o: o.perception.detection.last.anchor  # noqa: E731
    assert torch.allclose(det(fresh), det(none), atol=1e-5)
    assert not torch.allclose(det(with_memory), det(fresh), atol=1e-5)


def test_anchors_from_a_record_and_defaults() -> None:
    class Record:
        detection = np.stack([np.arange(10.0), np.zeros(10), np.full(10, 0.8)], -1)
        map = np.zeros((3, MAP_POINTS, 2))

    box = detection_anchors(Record(), 4)
    assert box.shape == (4, 11) and box[:, 0].tolist() == [0.0, 3.0, 6.0, 9.0]
    assert box[:, 4].exp().allclose(torch.tensor(4.5))  # LOG_L
    assert detection_anchors(None, 7).shape == (7, 11)
    assert map_anchors(Record(), 5).shape == (5, MAP_POINTS * 2)
    assert map_anchors(None, 5).shape == (5, MAP_POINTS * 2)
    assert map_heights(get_config("paper-camera").camera.map) == (-1.0, -0.5, 0.0, 0.5, 1.0)
    assert map_heights(get_config("tiny-camera").camera.map) == (0.0,)


@pytest.mark.parametrize("name", ["tiny-camera", "paper-camera"])
def test_camera_presets_round_trip(name: str) -> None:
    cfg = get_config(name)
    again = ExperimentConfig.from_json(cfg.to_json())
    assert again == cfg and json.loads(again.to_json()) == cfg.to_dict()
    assert cfg.mode == "camera"


def test_camera_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="stage"):
        tiny_cfg(camera__stage=3)
    with pytest.raises(ValueError, match="num_layers"):
        tiny_cfg(camera__decoder__num_layers=1)
    with pytest.raises(ValueError, match="no images"):
        build_model(tiny_cfg())(collate([empty_frame("a")]))


def test_presets_sizes() -> None:
    tiny, paper = get_config("tiny-camera").camera, get_config("paper-camera").camera
    assert (tiny.backbone.depth, tiny.detection.bank.num_queries, tiny.map.bank.num_queries) == (18, 100, 20)
    assert tiny.image_height * tiny.image_width <= 128 * 352
    sizes = (paper.backbone.depth, paper.embed_dim, paper.detection.bank.num_queries, paper.map.bank.num_queries)
    assert sizes == (50, 256, 900, 100)
    assert (paper.image_height, paper.image_width, paper.decoder.num_layers) == (256, 704, 6)


@pytest.mark.slow
def test_paper_preset_builds_and_runs_one_forward_on_cpu() -> None:
    """The paper-camera preset end to end at 6 x 256 x 704: the ResNet-50 FPN's four levels, the detection head (900
    queries, 6 layers, a 600-instance bank, 300 decoded boxes), the map head (100 x 20-point instances, 300 keypoints
    per query, a 33-instance bank) and the plan. (One forward checks every head at paper size: ~15 s of a core.)"""
    from gamead.perception.detection import decode_detections

    torch.manual_seed(0)
    cfg = get_config("paper-camera")
    model = build_model(cfg).eval()
    assert isinstance(model, GameAD) and isinstance(model.encoder, SparsePerception)
    rng = np.random.default_rng(0)
    frame = random_frame(rng, "p", 0, 6, 4, cameras=True, image_size=(cfg.camera.image_height, cfg.camera.image_width))
    assert isinstance(frame.cameras, CameraSet)
    batch = collate([frame])
    with torch.no_grad():
        out, memory = model(batch)
    assert out.plan.shape == (1, PLAN_STEPS, 2) and torch.isfinite(out.plan).all()
    levels = out.perception.features.levels
    assert [tuple(f.shape) for f in levels] == [(1, 6, 256, 256 // s, 704 // s) for s in (4, 8, 16, 32)]
    det, vector_map = out.perception.detection, out.perception.map
    assert det.feature.shape == (1, 900, 256) and det.last.anchor.shape == (1, 900, 11) and len(det.layers) == 6
    assert memory.perception.detection.feature.shape == (1, 600, 256)
    boxes = decode_detections(det, 300)
    assert boxes.boxes.shape == (1, 300, 7) and torch.isfinite(boxes.score).all()
    assert model.encoder.online_map.decoder.keypoints[0].config.num_keypoints == 300  # 20 points x 3 x 5 heights
    assert vector_map.last.anchor.shape == (1, 100, MAP_POINTS * 2) and len(vector_map.layers) == 6
    assert memory.perception.map.feature.shape == (1, 33, 256) and torch.isfinite(vector_map.last.anchor).all()


def test_planner_instance_queue_follows_the_bank_track_ids() -> None:
    """Camera-mode agents carry the detection bank's track ids: an instance the bank propagates finds its own queue
    in the planner's memory, a newly tracked one starts empty (motion_planner.py point 2)."""
    torch.manual_seed(0)
    model = build_model(tiny_cfg()).eval()
    with torch.no_grad():
        for refine in model.encoder.detection.decoder.refine:  # confident detections, so that they get track ids
            refine.cls[-1].bias.fill_(5.0)
            refine.quality[-1].bias.fill_(5.0)
        first, memory = model(camera_batch(0))
        second = camera_batch(1, index=1, first=False)
        out, after = model(second, memory)
    ids = out.tokens.agent_track_id  # (B, N): 16 ids on frame 0, the 8 propagated keep theirs, 8 new from 16
    assert (first.tokens.agent_track_id >= 0).all()
    assert torch.equal(memory.planner.track_id, first.tokens.agent_track_id)
    propagated = ids < 16
    assert propagated.sum(1).tolist() == [8, 8] and torch.equal(after.planner.track_id, ids)
    queued = after.planner.queue_valid  # (B, N, L): this frame's entry, and frame 0's for the propagated only
    assert queued[..., 0].all() and torch.equal(queued[..., 1], propagated) and not queued[..., 2:].any()


def _with_extra_agents(frame, xy_points: list[tuple[float, float, int]]):
    """`frame` with one more agent per (x, y, num_points), copies of its agent 0 moved there (futures moved too)."""
    rows = np.zeros(len(xy_points), dtype=np.int64)
    shift = np.array([(x, y) for x, y, _ in xy_points]).reshape(-1, 2) - frame.agent_boxes[0, :2]  # (K, 2)
    extra_boxes = frame.agent_boxes[rows].copy()
    extra_boxes[:, :2] += shift
    frame.agent_boxes = np.concatenate([frame.agent_boxes, extra_boxes])
    frame.agent_num_points = np.concatenate([frame.agent_num_points, [p for _, _, p in xy_points]]).astype(np.int64)
    frame.agent_future = np.concatenate([frame.agent_future, frame.agent_future[rows] + shift[:, None]])
    for name in ("agent_velocity", "agent_class", "agent_future_mask"):
        setattr(frame, name, np.concatenate([getattr(frame, name), getattr(frame, name)[rows]]))
    frame.agent_track_id = np.concatenate([frame.agent_track_id, 1000 + np.arange(len(xy_points))])
    return frame


def test_detection_targets_leave_out_unseen_and_out_of_range_boxes() -> None:
    """The world labels every agent of a 400 m highway; a box with no points, or outside the +-50 m square, must not
    be a detection target (it once was, and stage 1 learned no detection). The losses ignore such boxes entirely;
    one in range with points is a target and changes them."""
    torch.manual_seed(0)
    cfg = tiny_cfg(camera__stage=1)
    model = build_model(cfg).eval()

    def losses(extra: list[tuple[float, float, int]]) -> dict[str, float]:
        rng = np.random.default_rng(3)
        frames = [random_frame(rng, f"s{i}", 0, 4, 3, cameras=True, image_size=IMAGE) for i in range(2)]
        for frame in frames:
            frame.agent_num_points[:] = 50
            frame.agent_boxes[:, :2] = np.clip(frame.agent_boxes[:, :2], -40, 40)
            _with_extra_agents(frame, extra)
        batch = collate(frames)
        with torch.no_grad():
            out, _ = model(batch)
        return compute_losses(out, batch, cfg).scalars()

    base = losses([])
    unreachable = losses([(250.0, 3.0, 0), (-60.0, 0.0, 40), (10.0, 45.0, 0), (3.0, 51.0, 9)])
    assert base.keys() == unreachable.keys()
    for key in ("det_cls", "det_box", "det_centerness", "det_yawness"):
        assert unreachable[key] == pytest.approx(base[key], rel=1e-5), key
    assert losses([(12.0, -6.0, 30)])["det_box"] != pytest.approx(base["det_box"], rel=1e-3)
    with pytest.raises(ValueError, match="target_range"):
        tiny_cfg(camera__detection__loss__target_range=0.0)
    with pytest.raises(ValueError, match="min_points"):
        tiny_cfg(camera__detection__loss__min_points=-1)


def test_camera_samples_leave_unseen_agents_out_of_the_motion_gt() -> None:
    """An agent without points (the world's traffic beyond its perception square) is no motion GT: a forecast nobody
    could make would count against EPA. The detection GT keeps every agent, with its points for the AP's filter."""
    from gamead.evaluate import CameraSamples

    torch.manual_seed(0)
    cfg = tiny_cfg()
    model = build_model(cfg).eval()
    rng = np.random.default_rng(5)
    frames = [random_frame(rng, f"s{i}", 0, 5, 3, cameras=True, image_size=IMAGE) for i in range(2)]
    frames[0].agent_num_points[:] = [0, 3, 0, 8, 1]
    frames[1].agent_num_points[:] = 0
    batch = collate(frames)
    with torch.no_grad():
        out, _ = model(batch)
    samples = CameraSamples()
    samples.add(batch, out, [0, 1])
    np.testing.assert_allclose(samples.motion[0].gt_pos, frames[0].agent_boxes[[1, 3, 4], :2], rtol=1e-6)
    assert len(samples.motion[1].gt_pos) == 0 and len(samples.gt[1].boxes) == 5
    assert samples.gt_points[0].tolist() == [0, 3, 0, 8, 1]
    metrics = samples.metrics()
    assert metrics["motion"]["num_gt_car"] + metrics["motion"].get("num_gt_pedestrian", 0) <= 3
