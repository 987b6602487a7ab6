"""The dense auxiliary heads (perception/dense_heads.py), the gated temporal memory and seeded queries: known values,
the lift being the projection's inverse, and a short fit whose dense terms must fall."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from gamead.config import REFERENCE_MATCH_WEIGHTS, Aux2DConfig, DepthConfig, get_config
from gamead.losses import compute_losses
from gamead.model import build_model
from gamead.outputs import Aux2DOutput, ImageFeatures
from gamead.perception.dense_heads import (
    DenseDepthHead,
    centre_targets,
    depth_loss,
    distinct_seeds,
    gaussian_focal_loss,
    lift_peaks,
    nearest_per_cell,
    project,
)
from gamead.perception.instance_bank import boxes_to_anchor
from gamead.testing.fakes import random_cameras, random_frame
from gamead.testing.fit import loss_history
from gamead.types import collate

SMALL = {
    "camera__embed_dim": 32, "camera__decoder__ffn_dim": 64, "camera__detection__bank__num_queries": 16,
    "camera__detection__bank__num_temporal": 8, "camera__detection__num_learned_points": 1,
    "camera__map__bank__num_queries": 8, "camera__map__bank__num_temporal": 2,
}  # fmt: skip
IMAGE = (32, 64)


def _rig(b: int = 1):
    cams = random_cameras(np.random.default_rng(0), *IMAGE)
    l2i = torch.as_tensor(cams.lidar2img(), dtype=torch.float32)[None].expand(b, -1, -1, -1)
    k = torch.as_tensor(cams.intrinsics, dtype=torch.float32)[None].expand(b, -1, -1, -1)
    return l2i, k


def _anchor(xyz: list[tuple[float, float, float]]) -> torch.Tensor:
    boxes = torch.zeros(1, len(xyz), 7)
    boxes[0, :, :3] = torch.tensor(xyz)
    boxes[0, :, 3:6] = torch.tensor([4.5, 1.9, 1.7])
    return boxes_to_anchor(boxes)


def test_nearest_per_cell_takes_the_nearest_known_pixel() -> None:
    depth = torch.zeros(1, 1, 4, 6)
    depth[0, 0, 0, 0], depth[0, 0, 1, 1] = 20.0, 8.0  # cell (0, 0): nearest 8
    depth[0, 0, 3, 5] = 90.0  # cell (1, 2): beyond max_depth only -> 0
    depth[0, 0, 2, 2] = 5.0  # cell (1, 1)
    out = nearest_per_cell(depth, (2, 3), 2, 60.0)
    assert out[0, 0].tolist() == [[8.0, 0.0, 0.0], [0.0, 5.0, 0.0]]
    ragged = nearest_per_cell(torch.full((1, 1, 5, 5), 3.0), (3, 3), 2, 60.0)  # the last row and column half cells
    assert ragged.shape == (1, 1, 3, 3) and (ragged == 3.0).all()


def test_depth_loss_known_value_ignores_sky_and_far_pixels() -> None:
    cfg = DepthConfig(num_levels=2, weight=0.5, max_depth=60.0)
    depth = torch.full((1, 2, 8, 16), 12.0)
    depth[:, :, :4] = 0.0  # sky
    depth[:, 1, 4:] = 80.0  # beyond max_depth: left out
    pred = [torch.full((1, 2, 4, 8), 10.0), torch.full((1, 2, 2, 4), 15.0)]
    loss = depth_loss(pred, depth, (2, 4), cfg)
    assert loss.item() == pytest.approx(0.5 * (2.0 + 3.0))


def test_depth_head_scales_with_the_focal_length() -> None:
    torch.manual_seed(0)
    head = DenseDepthHead(DepthConfig(num_levels=1, equal_focal=100.0), 8)
    feats = ImageFeatures([torch.randn(1, 2, 8, 4, 4)], (4,))
    k = torch.eye(3).repeat(1, 2, 1, 1)
    k[..., 0, 0] = 100.0
    base = head(feats, k)[0]
    k[:, 1, 0, 0] = 200.0
    doubled = head(feats, k)[0]
    assert torch.allclose(doubled[:, 0], base[:, 0]) and torch.allclose(doubled[:, 1], 2 * base[:, 1])


def test_centre_targets_known_value_in_the_front_camera() -> None:
    l2i, k = _rig()
    # camera 0 looks along ego +x from (1, 0, 1.6): a centre at (10, 0, 1.6) is 9 m deep at the image centre
    anchor = _anchor([(10.0, 0.0, 1.6), (-30.0, 80.0, 0.0)])
    label, mask = torch.tensor([[0, 1]]), torch.tensor([[True, True]])
    cfg = Aux2DConfig()
    t = centre_targets(anchor, label, mask, l2i, k, IMAGE, (4, 8), 8, 3, cfg)
    front = (t.index[:, 1] == 0).nonzero().squeeze(1)
    assert len(front) == 1
    r, c = t.index[front[0], 2:].tolist()
    assert (r, c) == (2, 4)  # pixel (32, 16) is cell x 32 / 8 - 0.5 = 3.5 -> 4, y 1.5 -> 2
    assert t.depth[front[0]].item() == pytest.approx(9.0, abs=1e-4)
    assert t.offset[front[0]].tolist() == pytest.approx([-0.5, -0.5], abs=1e-5)
    assert t.heatmap[0, 0, 0, 2, 4].item() == pytest.approx(1.0) and t.heatmap[0, 0, 1].max() == 0
    assert ((t.heatmap >= 1.0).sum() == t.index.shape[0]).item()
    masked = centre_targets(anchor, label, torch.tensor([[False, False]]), l2i, k, IMAGE, (4, 8), 8, 3, cfg)
    assert masked.index.shape[0] == 0 and masked.heatmap.max() == 0


def test_lift_peaks_inverts_the_projection() -> None:
    l2i, k = _rig()
    xyz = [(10.0, 0.5, 1.2), (4.0, -6.0, 0.8), (-12.0, 3.0, 1.0)]
    anchor = _anchor(xyz)
    t = centre_targets(anchor, torch.zeros(1, 3, dtype=torch.long), torch.ones(1, 3, dtype=torch.bool), l2i, k,
                       IMAGE, (4, 8), 8, 1, Aux2DConfig())  # fmt: skip
    uvz = project(anchor[..., :3], l2i)  # which camera sees each: keep one (b, v) per box for a clean heatmap
    heat = torch.full((1, 6, 1, 4, 8), -20.0)
    offset, log_depth = torch.zeros(1, 6, 2, 4, 8), torch.zeros(1, 6, 4, 8)
    seen = set()
    for (b, v, r, c), off, z in zip(t.index.tolist(), t.offset, t.depth, strict=True):
        n = int(((uvz[0, v, :, 2] - z).abs() < 1e-4).nonzero()[0])
        if n in seen:
            continue
        seen.add(n)
        heat[b, v, 0, r, c] = 5.0
        offset[b, v, :, r, c] = off
        log_depth[b, v, r, c] = z.log()
    seeds = lift_peaks(Aux2DOutput(heat, offset, log_depth, 8), l2i, len(seen), (4.5, 1.9, 1.7))
    assert len(seen) == 3
    got = np.array(sorted(map(tuple, seeds[0, :, :3].tolist())))
    assert np.allclose(got, np.array(sorted(xyz)), atol=1e-3)


def test_gaussian_focal_loss_rewards_the_right_heatmap() -> None:
    target = torch.zeros(1, 1, 1, 5, 5)
    target[..., 2, 2] = 1.0
    target[..., 2, 1] = target[..., 2, 3] = 0.6
    good = torch.where(target >= 1, torch.tensor(6.0), torch.tensor(-6.0))
    flat = torch.zeros_like(target)
    assert gaussian_focal_loss(good, target) < 0.01 < gaussian_focal_loss(flat, target)
    assert math.isfinite(gaussian_focal_loss(torch.full_like(target, 50.0), torch.zeros_like(target)).item())


def _batch(seed: int, first: bool, index: int = 0):
    rng = np.random.default_rng(seed)
    frames = [random_frame(rng, f"s{i}", index, 6, 3, cameras=True, depth=True, image_size=IMAGE) for i in range(2)]
    return collate(frames, is_first=[first] * 2)


def test_a_memory_below_threshold_is_not_carried() -> None:
    """With memory_threshold 1 no remembered instance reaches the next frame: its outputs equal a memoryless run."""
    torch.manual_seed(0)
    cfg = get_config("tiny-camera").replace(
        **SMALL, camera__stage=1, camera__detection__bank__memory_threshold=0.0, camera__map__bank__memory_threshold=0.0
    )
    gated = cfg.replace(camera__detection__bank__memory_threshold=1.0, camera__map__bank__memory_threshold=1.0)
    model = build_model(gated).eval()
    with torch.no_grad():
        _, memory = model(_batch(0, True))
        second = _batch(1, False, index=1)
        carried, _ = model(second, memory)
        alone, _ = model(second, None)
        open_model = build_model(cfg).eval()
        open_model.load_state_dict(model.state_dict())
        _, memory = open_model(_batch(0, True))
        remembered, _ = open_model(second, memory)
    same = carried.perception.detection.last.anchor
    assert torch.allclose(same, alone.perception.detection.last.anchor, atol=1e-6)
    assert not torch.allclose(remembered.perception.detection.last.anchor, same, atol=1e-4)


def test_seeds_replace_the_last_learned_anchors_and_reach_inference() -> None:
    torch.manual_seed(0)
    cfg = get_config("tiny-camera").replace(**SMALL, camera__stage=1, camera__aux2d=Aux2DConfig(seed_fraction=0.25))
    model = build_model(cfg).eval()
    batch = _batch(0, True)
    with torch.no_grad():
        out, _ = model(batch)
    assert out.perception.aux2d is not None and out.perception.depth is None
    seeds = lift_peaks(out.perception.aux2d, batch.lidar2img, 4, (4.5, 1.9, 1.7))
    decoder = model.encoder.detection.decoder
    from gamead.perception.sparse_decoder import FrameContext

    ctx = FrameContext.from_batch(batch, None)  # begin reads no features
    state = decoder.begin(ctx, None, seeds)
    assert torch.equal(state.anchor[:, -4:], seeds) and torch.equal(
        state.anchor[:, :-4], decoder.bank.anchor[None, :-4].expand(2, -1, -1)
    )


def test_distinct_seeds_drop_only_seeds_near_a_kept_stronger_one() -> None:
    xy = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [5.0, 0.0], [5.5, 1.0], [0.5, 0.5], [9.0, 9.0]],
                       [[0.0, 0.0], [1.5, 0.0], [3.0, 0.0], [3.0, 0.0], [-3.0, 0.0], [0.0, 2.5]]])  # fmt: skip
    anchor = torch.cat([xy, torch.zeros(2, 6, 9)], -1)  # (B, S, 11), strongest first
    keep = distinct_seeds(anchor, 2.0)
    assert keep[0].tolist() == [True, False, True, False, False, True]
    # (3, 0) is 1.5 m from a dropped seed only: kept; its repeat is dropped; (0, 2.5) is 2.5 m from the first
    assert keep[1].tolist() == [True, False, True, False, True, True]
    assert distinct_seeds(anchor, 0.1).sum(1).tolist() == [6, 5]  # only the exact repeat goes
    assert distinct_seeds(anchor, 100.0).sum(1).tolist() == [1, 1]


def test_dropped_seeds_keep_their_learned_anchors() -> None:
    """With seed_radius the seeded slots hold distinct seeds or the learned anchor of that slot; seed_radius 0 is the
    model it was, bit for bit."""
    torch.manual_seed(0)
    aux = Aux2DConfig(seed_fraction=0.25)
    cfg = get_config("tiny-camera").replace(**SMALL, camera__stage=1, camera__aux2d=aux)
    model = build_model(cfg).eval()
    batch = _batch(0, True)
    features = model.encoder.image_encoder(batch.images)
    with torch.no_grad():
        _, plain = model.encoder._aux2d(features, batch)
        model.encoder.cfg = dataclasses.replace(
            model.encoder.cfg, aux2d=Aux2DConfig(seed_fraction=0.25, seed_radius=3.0)
        )
        _, spread = model.encoder._aux2d(features, batch)
    assert plain is not None and spread is not None and plain.shape == spread.shape
    learned = model.encoder.detection.decoder.bank.anchor[-plain.shape[1] :]
    keep = distinct_seeds(plain, 3.0)
    assert not keep.all(), "the random model's peaks should crowd somewhere"
    for b in range(plain.shape[0]):
        assert torch.equal(spread[b][keep[b]], plain[b][keep[b]])
        assert torch.equal(spread[b][~keep[b]], learned[~keep[b]])
        kept = plain[b][keep[b], :2]
        gaps = torch.cdist(kept, kept) + 1e9 * torch.eye(len(kept))
        assert gaps.min() >= 3.0


def test_dense_terms_fall_in_a_short_fit() -> None:
    """Depth branch and 2D head on a fixed pair of frames: their terms fall over 25 steps."""
    torch.manual_seed(0)
    cfg = get_config("tiny-camera").replace(
        **SMALL, camera__stage=1, camera__dense_depth=DepthConfig(), camera__aux2d=Aux2DConfig(seed_fraction=0.125),
        camera__detection__loss__match_code_weights=REFERENCE_MATCH_WEIGHTS,
    )  # fmt: skip
    model = build_model(cfg).train()
    batch = _batch(3, True)
    rows = torch.arange(IMAGE[0], dtype=torch.float32)
    batch.depth = (4.0 + 40.0 * rows / IMAGE[0]).view(1, 1, -1, 1).expand_as(batch.depth).contiguous()  # learnable
    history = loss_history(model, batch, cfg, ("depth", "aux_heatmap", "aux_depth"))
    assert set(history[0]) == {"depth", "aux_heatmap", "aux_depth"}
    for key in history[0]:
        first, last = history[0][key], np.mean([h[key] for h in history[-3:]])
        assert last < 0.8 * first, (key, first, last)


def test_dense_config_is_checked() -> None:
    cfg = get_config("tiny-camera")
    with pytest.raises(ValueError, match=r"aux2d\.level"):
        cfg.replace(camera__aux2d=Aux2DConfig(level=4))
    with pytest.raises(ValueError, match=r"dense_depth\.num_levels"):
        cfg.replace(camera__dense_depth=DepthConfig(num_levels=5))
    with pytest.raises(ValueError, match="seed_fraction"):
        cfg.replace(camera__aux2d=Aux2DConfig(seed_fraction=1.0))
    assert [Aux2DConfig(seed_fraction=f).seeds_of(16) for f in (0.0, 0.01, 0.5, 0.99)] == [0, 1, 8, 15]
    with pytest.raises(ValueError, match="memory_threshold"):
        cfg.replace(camera__detection__bank__memory_threshold=1.5)
    with pytest.raises(ValueError, match="match_code_weights"):
        cfg.replace(camera__detection__loss__match_code_weights=(1.0, 2.0))


@pytest.mark.parametrize("detach", [True, False])
def test_reference_decoder_order_and_anchors_in_the_graph(detach: bool) -> None:
    """first_layer_attention off builds no attention for layer 0 and every parameter still learns; with anchors kept
    in the graph, the last layer's box loss reaches layer 0's box refinement, detached it does not."""
    torch.manual_seed(0)
    cfg = get_config("tiny-camera").replace(
        **SMALL, camera__stage=1, camera__decoder__first_layer_attention=False, camera__decoder__detach_anchors=detach
    )
    model = build_model(cfg).train()
    decoder = model.encoder.detection.decoder
    assert len(decoder.self_attn) == len(decoder.temporal_attn) == cfg.camera.decoder.num_layers - 1
    batch = _batch(0, True)
    out, _ = model(batch)
    compute_losses(out, batch, cfg).total.backward()
    unused = {"agent_proj", "map_proj", "ego_proj"}  # the planner's token projections: no planner in stage 1
    assert [n for n, p in model.named_parameters() if p.grad is None and n.split(".")[1] not in unused] == []
    model.zero_grad()
    out, _ = model(batch)
    out.perception.detection.last.anchor[..., :3].sum().backward()
    reg0 = decoder.refine[0].reg[-1].weight.grad
    assert (reg0 is not None and reg0.abs().sum() > 0) == (not detach)
