"""Tests for gamead.perception.instance_bank and gamead.perception.detection."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linear_sum_assignment

from gamead.config import DecoderConfig, DetectionConfig, InstanceBankConfig
from gamead.outputs import DecoderPrediction, HeadOutput, InstanceMemory
from gamead.perception.deformable import FeatureTable
from gamead.perception.detection import DetectionHead, QualityIndex, decode_detections
from gamead.perception.detection_loss import DetectionTargets, detection_loss, hungarian
from gamead.perception.instance_bank import (
    AnchorIndex,
    InstanceBank,
    anchor_to_boxes,
    anchor_yaw,
    boxes_to_anchor,
    warp_box_anchors,
    warp_polyline_anchors,
)
from gamead.perception.sparse_decoder import AsymmetricFFN, DecoupledAttention, FrameContext

H, W = 64, 176


def ring_lidar2img(v: int = 6, focal: float = 60.0) -> torch.Tensor:
    """(V, 4, 4) projections of V cameras at the ego origin spaced evenly in yaw (OpenCV camera axes)."""
    mats = []
    for i in range(v):
        yaw = 2 * math.pi * i / v
        c, s = math.cos(yaw), math.sin(yaw)
        ego2cam = np.array([[s, -c, 0, 0], [0, 0, -1, 0], [c, s, 0, 0], [0, 0, 0, 1.0]])
        k = np.array([[focal, 0, W / 2, 0], [0, focal, H / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
        mats.append(k @ ego2cam)
    return torch.tensor(np.stack(mats), dtype=torch.float32)


def make_ctx(b: int = 2, c: int = 32, seed: int = 0, black: bool = False, t: float = 0.0, first: bool = True):
    gen = torch.Generator().manual_seed(seed)
    levels = [torch.randn(b, 6, c, H // s, W // s, generator=gen) for s in (4, 8, 16, 32)]
    if black:
        levels = [torch.zeros_like(lvl) for lvl in levels]
    return FrameContext(
        features=FeatureTable.from_levels(levels),
        lidar2img=ring_lidar2img().expand(b, -1, -1, -1),
        image_size=(H, W),
        timestamp=torch.full((b,), t, dtype=torch.float64),
        ego_pose=torch.zeros(b, 3),
        is_first=torch.full((b,), first),
    )


def make_targets(b: int = 2, empty: bool = False) -> DetectionTargets:
    boxes = torch.tensor(
        [[8.0, 2.0, 0.0, 4.5, 1.9, 1.6, 0.2], [-6.0, -3.0, 0.0, 4.0, 1.8, 1.5, 1.5], [3.0, 12.0, 0.0, 0.8, 0.8, 1.8, 0]]
    )
    anchor = boxes_to_anchor(boxes, torch.tensor([[3.0, 0.0], [0.0, 0.0], [0.0, 1.0]]))[None].repeat(b, 1, 1)
    mask = torch.ones(b, 3, dtype=torch.bool)
    if b > 1:
        mask[1, 2] = False
    if empty:
        mask[:] = False
    return DetectionTargets(anchor, torch.tensor([[0, 0, 8]] * b), mask)


# --- anchors and the instance bank --------------------------------------------------------------------------------


def test_anchor_round_trip() -> None:
    boxes = torch.tensor([[1.0, -2.0, 0.5, 4.2, 1.8, 1.5, -2.9]])
    anchor = boxes_to_anchor(boxes, torch.tensor([[1.0, 2.0]]))
    back, vel = anchor_to_boxes(anchor)
    torch.testing.assert_close(back, boxes)
    torch.testing.assert_close(vel, torch.tensor([[1.0, 2.0]]))
    assert anchor[0, AnchorIndex.LOG_W] == pytest.approx(math.log(1.8))
    assert anchor[0, AnchorIndex.VZ] == 0


def test_warp_box_known_values() -> None:
    anchor = boxes_to_anchor(torch.tensor([[[10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]]]), torch.tensor([[[2.0, 0.0]]]))
    # ego drove 5 m forward: the previous frame sits at x = -5 in the current one
    moved = warp_box_anchors(anchor, torch.tensor([[-5.0, 0.0, 0.0]]), torch.tensor([0.5]))
    torch.testing.assert_close(moved[0, 0, :2], torch.tensor([6.0, 0.0]))
    # ego turned left by 90 degrees in place: previous frame is rotated by -90 degrees in the current one
    turned = warp_box_anchors(anchor, torch.tensor([[0.0, 0.0, -math.pi / 2]]), torch.tensor([0.5]))
    torch.testing.assert_close(turned[0, 0, :2], torch.tensor([0.0, -11.0]), atol=1e-5, rtol=0)
    assert anchor_yaw(turned)[0, 0].item() == pytest.approx(-math.pi / 2)
    torch.testing.assert_close(turned[0, 0, AnchorIndex.VX : AnchorIndex.VY + 1], torch.tensor([0.0, -2.0]))
    torch.testing.assert_close(turned[..., AnchorIndex.LOG_W : AnchorIndex.LOG_H + 1], anchor[..., 3:6])
    line = torch.tensor([[[1.0, 0.0, 2.0, 0.0]]])
    torch.testing.assert_close(
        warp_polyline_anchors(line, torch.tensor([[-1.0, 0.0, math.pi / 2]]), torch.tensor([0.5])),
        torch.tensor([[[-1.0, 1.0, -1.0, 2.0]]]),
        atol=1e-6,
        rtol=0,
    )


def _bank(q: int = 6, qt: int = 3) -> InstanceBank:
    return InstanceBank(InstanceBankConfig(num_queries=q, num_temporal=qt), torch.randn(q, 11), 4, warp_box_anchors)


def _memory(b: int, qt: int, t: float) -> InstanceMemory:
    return InstanceMemory(
        feature=torch.ones(b, qt, 4),
        anchor=boxes_to_anchor(torch.tensor([[5.0, 0, 0, 4, 2, 1.5, 0]]).expand(b, qt, -1)),
        confidence=torch.tensor([[0.9, 0.5, 0.1]]).expand(b, -1),
        track_id=torch.tensor([[4, 7, -1]]).expand(b, -1),
        timestamp=torch.full((b,), t, dtype=torch.float64),
        ego_pose=torch.zeros(b, 3),
        next_track_id=torch.full((b,), 8),
    )


def test_bank_resets_per_slot() -> None:
    bank = _bank()
    memory = _memory(4, 3, t=10.0)
    now = torch.tensor([10.5, 10.5, 13.0, 10.0], dtype=torch.float64)  # ok, is_first, gap 3 s, gap 0
    q = bank.get(now, torch.zeros(4, 3), torch.tensor([False, True, False, False]), memory)
    assert q.has_memory.tolist() == [True, False, False, False]
    torch.testing.assert_close(q.dt, torch.tensor([0.5, 0.5, 0.5, 0.5]))
    assert (q.temporal_feature[1:] == 0).all() and (q.temporal_feature[0] == 1).all()
    assert q.temporal_track_id[0].tolist() == [4, 7, -1] and (q.temporal_track_id[1:] == -1).all()
    # ids restart only at is_first: a gap reset keeps counting, so the planner's instance queue never sees an id reused
    assert q.next_track_id.tolist() == [8, 0, 8, 8]
    assert bank.get(now, torch.zeros(4, 3), torch.ones(4, dtype=torch.bool), None).has_memory.sum() == 0
    with pytest.raises(ValueError, match="memory holds"):
        bank.get(now[:2], torch.zeros(2, 3), torch.zeros(2, dtype=torch.bool), memory)


def test_bank_merge_and_cache() -> None:
    bank = _bank()
    memory = _memory(2, 3, t=0.0)
    q = bank.get(torch.tensor([0.5, 0.5], dtype=torch.float64), torch.zeros(2, 3), torch.tensor([False, True]), memory)
    feature = torch.arange(6.0).view(1, 6, 1).expand(2, -1, 4)  # feature value = query index
    anchor = torch.zeros(2, 6, 11)
    conf = torch.tensor([[0.1, 0.9, 0.3, 0.8, 0.2, 0.7]]).expand(2, -1)
    merged = bank.merge(feature, anchor, conf, q)
    assert merged.feature[0, :, 0].tolist() == [1, 3, 5, 1, 1, 1]  # top 3 current + 3 remembered (feature 1.0)
    assert merged.feature[1, :, 0].tolist() == [1, 3, 5, 2, 4, 0]  # no memory: all current, by confidence
    assert merged.track_id[0].tolist() == [-1, -1, -1, 4, 7, -1] and (merged.track_id[1] == -1).all()
    torch.testing.assert_close(merged.prior_confidence[0], torch.tensor([0, 0, 0, 0.9, 0.5, 0.1]))
    # the remembered box moved with the ego: ego at rest, box at rest -> unchanged
    torch.testing.assert_close(merged.anchor[0, 3], memory.anchor[0, 0])

    new_conf = torch.tensor([[0.2, 0.1, 0.05, 0.3, 0.6, 0.0]]).expand(2, -1)
    ids, next_id = bank.assign_track_ids(merged.track_id, new_conf, q.next_track_id)
    assert ids[0].tolist() == [-1, -1, -1, 4, 7, -1] and next_id[0] == 8  # 0.3 >= 0.25 but already id 4
    assert ids[1].tolist() == [-1, -1, -1, 0, 1, -1] and next_id[1] == 2  # slot 1 restarted at id 0
    now = torch.tensor([0.5, 0.5], dtype=torch.float64)
    mem = bank.cache(
        merged.feature, merged.anchor, new_conf, merged.prior_confidence, ids, next_id, now, torch.zeros(2, 3)
    )
    # decayed: [0.2, 0.1, 0.05, max(0.3, 0.54), max(0.6, 0.3), max(0, 0.06)] -> top 3 = queries 4, 3, 0
    torch.testing.assert_close(mem.confidence[0], torch.tensor([0.6, 0.54, 0.2]))
    assert mem.track_id[0].tolist() == [7, 4, -1]
    torch.testing.assert_close(mem.confidence[1], torch.tensor([0.6, 0.3, 0.2]))  # no memory: nothing decayed in
    assert mem.timestamp.dtype == torch.float64 and not mem.feature.requires_grad


def test_bank_rejects_bad_sizes() -> None:
    with pytest.raises(ValueError, match="num_temporal"):
        InstanceBankConfig(num_queries=4, num_temporal=5)
    with pytest.raises(ValueError, match="anchors"):
        InstanceBank(InstanceBankConfig(num_queries=4, num_temporal=2), torch.zeros(3, 11), 8, warp_box_anchors)


# --- building blocks ------------------------------------------------------------------------------------------


def test_decoupled_attention_empty_and_masked_keys() -> None:
    attn = DecoupledAttention(8, 2, 0.0)
    q, pos = torch.randn(2, 3, 8), torch.randn(2, 3, 8)
    keys = torch.randn(2, 4, 8)
    torch.testing.assert_close(attn(q, pos, keys[:, :0], keys[:, :0]), q)
    mask = torch.tensor([[False] * 4, [True, True, False, False]])
    out = attn(q, pos, keys, keys, mask)
    torch.testing.assert_close(out[0], q[0])  # a row with no valid key is unchanged
    other = keys.clone()
    other[1, 2:] = 50.0
    torch.testing.assert_close(attn(q, pos, other, other, mask)[1], out[1])


def test_hungarian_matches_scipy_and_handles_empty() -> None:
    cost = torch.tensor([[4.0, 1.0, 3.0], [2.0, 0.0, 5.0], [3.0, 2.0, 2.0], [9.0, 9.0, 0.5]])
    rows, cols = hungarian(cost)
    r, c = linear_sum_assignment(cost.numpy())
    assert rows.tolist() == r.tolist() and cols.tolist() == c.tolist()
    assert cost[rows, cols].sum().item() == pytest.approx(1.0 + 2.0 + 0.5)
    assert hungarian(torch.zeros(5, 0))[0].numel() == 0


def test_decoder_score_is_cls_times_centerness() -> None:
    cls = torch.full((1, 3, 2), -10.0)
    cls[0, 1, 1] = 2.0
    cls[0, 2, 0] = 1.0
    quality = torch.zeros(1, 3, 2)
    quality[0, 1, QualityIndex.CENTERNESS] = -3.0  # high class score, low centerness
    anchor = boxes_to_anchor(torch.tensor([[[0.0, 0, 0, 1, 1, 1, 0], [5, 0, 0, 2, 1, 1, 0], [9, 0, 0, 3, 1, 1, 0]]]))
    out = HeadOutput(
        [DecoderPrediction(anchor, cls, quality)], torch.zeros(1, 3, 4), torch.zeros(1, 3, 4),
        torch.tensor([[0, 5, 6]]), torch.zeros(1, 3),
    )  # fmt: skip
    det = decode_detections(out, top_k=2)
    s1 = torch.sigmoid(torch.tensor(1.0)) * 0.5
    s2 = torch.sigmoid(torch.tensor(2.0)) * torch.sigmoid(torch.tensor(-3.0))
    torch.testing.assert_close(det.score[0], torch.stack([s1, s2]))
    assert det.query[0].tolist() == [2, 1] and det.label[0].tolist() == [0, 1] and det.track_id[0].tolist() == [6, 5]
    assert det.boxes[0, 0, 0] == pytest.approx(9.0) and det.boxes[0, 0, 3] == pytest.approx(3.0)


# --- the head -------------------------------------------------------------------------------------------------


TINY_DECODER = DecoderConfig(num_heads=4, num_layers=2, ffn_dim=64, dropout=0.0, num_groups=4)
TINY = DetectionConfig(bank=InstanceBankConfig(num_queries=32, num_temporal=16), num_learned_points=6)
"""A CPU-sized head: C = 32, 32 queries (16 remembered), 2 layers, over 4 FPN levels."""


def _head(seed: int = 0, config: DetectionConfig = TINY, decoder: DecoderConfig = TINY_DECODER) -> DetectionHead:
    torch.manual_seed(seed)
    return DetectionHead(config, decoder, 32, 4)


def test_head_shapes_black_images_and_no_gt() -> None:
    head = _head()
    out, memory = head(make_ctx(black=True))
    assert len(out.layers) == 2
    assert out.last.anchor.shape == (2, 32, 11) and out.last.cls_logits.shape == (2, 32, 10)
    assert out.last.quality.shape == (2, 32, 2) and out.feature.shape == (2, 32, 32)
    assert memory.feature.shape == (2, 16, 32) and memory.anchor.shape == (2, 16, 11)
    assert all(torch.isfinite(p.anchor).all() and torch.isfinite(p.cls_logits).all() for p in out.layers)
    losses, matching = detection_loss(out, make_targets(empty=True), head.config.loss)
    assert losses.box == 0 and losses.centerness == 0 and losses.cls > 0
    assert all(q.numel() == 0 for q, _ in matching)
    det = decode_detections(out, top_k=20)
    assert det.boxes.shape == (2, 20, 7) and (det.score[:, :-1] >= det.score[:, 1:]).all()


def test_every_parameter_gets_a_gradient() -> None:
    head = _head()
    with torch.no_grad():
        _, memory = head(make_ctx(t=0.0))
    out, _ = head(make_ctx(t=0.5, first=False, seed=1), memory)
    losses, _ = detection_loss(out, make_targets(), head.config.loss)
    losses.total.backward()
    for name, p in head.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name


def test_temporal_memory_changes_the_output_and_tracks() -> None:
    head = _head().eval()
    with torch.no_grad():
        _, memory = head(make_ctx(t=0.0))
        with_mem, _ = head(make_ctx(t=0.5, first=False), memory)
        reset, _ = head(make_ctx(t=0.5, first=True), memory)
        fresh, _ = head(make_ctx(t=0.5, first=True), None)
    torch.testing.assert_close(reset.last.anchor, fresh.last.anchor)  # is_first == no memory at all
    assert not torch.allclose(with_mem.last.anchor, fresh.last.anchor)


def test_track_ids_persist_through_the_memory() -> None:
    head = _head(config=dataclasses.replace(TINY, bank=dataclasses.replace(TINY.bank, track_threshold=0.0))).eval()
    with torch.no_grad():
        out0, memory = head(make_ctx(t=0.0))
        out1, memory1 = head(make_ctx(t=0.5, first=False), memory)
    for b in range(2):
        assert sorted(out0.track_id[b].tolist()) == list(range(32))  # every query tracked, ids 0..31
        ids = out1.track_id[b]
        assert ids.unique().numel() == 32  # unique within the slot
        kept = set(memory.track_id[b].tolist())
        assert kept <= set(ids.tolist())  # remembered instances keep their ids
        assert sorted(set(ids.tolist()) - kept) == list(range(32, 48))  # the rest are new, numbered on
        assert memory1.next_track_id[b] == 48


def test_a_few_dozen_steps_reduce_the_loss() -> None:
    head = _head(seed=3)
    ctx, targets = make_ctx(b=1, seed=5), make_targets(b=1)
    opt = torch.optim.Adam(head.parameters(), lr=2e-3)
    history = []
    for _ in range(40):
        losses, _ = detection_loss(head(ctx)[0], targets, head.config.loss)
        opt.zero_grad()
        losses.total.backward()
        opt.step()
        history.append(losses.total.item())
    assert all(math.isfinite(h) for h in history)
    assert np.mean(history[-5:]) < 0.6 * np.mean(history[:3]), history


def test_without_temporal() -> None:
    head = _head(decoder=dataclasses.replace(TINY_DECODER, temporal=False))
    assert len(head.decoder.temporal_attn) == 0
    out, memory = head(make_ctx())
    out2, _ = head(make_ctx(t=0.5, first=False), memory)  # memory is ignored
    assert out2.last.anchor.shape == out.last.anchor.shape


@given(st.floats(0.5, 10.0), st.floats(-5.0, 5.0), st.integers(0, 2**16))
@settings(max_examples=25, deadline=None)
def test_ffn_pre_norm_ignores_the_input_scale_and_offset(scale: float, offset: float, seed: int) -> None:
    """With the reference's pre-norm, the FFN (both paths) sees the layer-normalised input: a per-instance affine change
    of its 2C input does not change the output; without it, it does."""
    torch.manual_seed(seed)
    x = torch.randn(2, 5, 16)
    with_norm, without = AsymmetricFFN(16, 32, 8, 0.0, pre_norm=True), AsymmetricFFN(16, 32, 8, 0.0)
    torch.testing.assert_close(with_norm(scale * x + offset), with_norm(x), atol=2e-4, rtol=1e-4)
    assert not torch.allclose(without(3.0 * x + 1.0), without(x), atol=1e-2)


def test_ffn_pre_norm_is_one_layer_norm_per_layer_and_off_by_default() -> None:
    assert DecoderConfig().ffn_pre_norm is False
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in _head().decoder.ffn.modules())
    head = _head(decoder=dataclasses.replace(TINY_DECODER, ffn_pre_norm=True))
    norms = [m for m in head.decoder.ffn.modules() if isinstance(m, torch.nn.LayerNorm)]
    assert len(norms) == TINY_DECODER.num_layers and all(n.normalized_shape == (64,) for n in norms)
    out, _ = head(make_ctx())
    assert torch.isfinite(out.last.cls_logits).all()


def test_targets_from_batch() -> None:
    from gamead.testing.fakes import random_frame
    from gamead.types import collate

    rng = np.random.default_rng(0)
    frames = [random_frame(rng, num_agents=5), random_frame(rng, num_agents=0)]
    frames[0].agent_num_points[:2] = 0
    batch = collate(frames)
    targets = DetectionTargets.from_batch(batch)
    assert targets.anchor.shape == (2, 5, 11) and targets.mask.sum() == 5 and not targets.mask[1].any()
    boxes, vel = anchor_to_boxes(targets.anchor[0])
    torch.testing.assert_close(boxes[:, :6], batch.agent_boxes[0, :, :6])
    torch.testing.assert_close(vel, batch.agent_velocity[0])
    assert DetectionTargets.from_batch(batch, min_points=1).mask[0].tolist() == [False, False, True, True, True]


@settings(max_examples=25, deadline=None)
@given(
    prev=st.tuples(st.floats(-100, 100), st.floats(-100, 100), st.floats(-3.1, 3.1)),
    cur=st.tuples(st.floats(-100, 100), st.floats(-100, 100), st.floats(-3.1, 3.1)),
    box=st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-3.1, 3.1)),
)
def test_warp_matches_global_geometry(prev, cur, box) -> None:
    """A static box seen from the previous ego pose, warped, equals the same global box seen from the current pose."""
    from gamead.geometry import from_frame, relative_pose, to_frame, wrap_angle

    prev_pose, cur_pose = torch.tensor([prev], dtype=torch.float64), torch.tensor([cur], dtype=torch.float64)
    local = torch.tensor([[box[0], box[1], 0.0, 4.0, 2.0, 1.5, box[2]]], dtype=torch.float64)
    anchor = boxes_to_anchor(local)[None]  # (1, 1, 11)
    warped = warp_box_anchors(anchor, relative_pose(prev_pose, cur_pose), torch.tensor([0.5], dtype=torch.float64))
    world_xy = from_frame(local[:, :2], prev_pose)
    expected_xy = to_frame(world_xy, cur_pose)
    expected_yaw = wrap_angle(local[:, 6] + prev_pose[:, 2] - cur_pose[:, 2])
    torch.testing.assert_close(warped[0, :, :2], expected_xy, atol=1e-6, rtol=0)
    yaw_error = wrap_angle(anchor_yaw(warped)[0] - expected_yaw).abs()
    assert float(yaw_error.min(2 * math.pi - yaw_error)) < 1e-6
