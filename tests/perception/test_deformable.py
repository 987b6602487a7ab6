"""Tests for gamead.perception.deformable: projection, key points, fast path vs an explicit bilinear loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gamead.perception.deformable import (
    BoxKeyPoints,
    BoxKeyPointsConfig,
    DeformableAggregation,
    DeformableConfig,
    FeatureTable,
    PolylineKeyPoints,
    PolylineKeyPointsConfig,
    project_points,
    sample_multiview,
    sample_per_camera,
)
from gamead.perception.instance_bank import AnchorIndex, boxes_to_anchor

H, W, FOCAL = 64, 176, 50.0


def camera_rig(yaws: list[float], height: float = 0.0, focal: float = FOCAL) -> torch.Tensor:
    """lidar2img (V, 4, 4) of pinhole cameras at (0, 0, height) looking along each yaw (OpenCV camera axes)."""
    mats = []
    for yaw in yaws:
        forward = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
        down = np.array([0.0, 0.0, -1.0])
        sensor2ego = np.eye(4)
        sensor2ego[:3, :3] = np.stack([right, down, forward], 1)
        sensor2ego[:3, 3] = [0.0, 0.0, height]
        k = np.eye(4)
        k[:3, :3] = [[focal, 0, W / 2], [0, focal, H / 2], [0, 0, 1]]
        mats.append(k @ np.linalg.inv(sensor2ego))
    return torch.tensor(np.stack(mats), dtype=torch.float32)


def reference_aggregate(levels, points, lidar2img, weights) -> torch.Tensor:
    """Slow loop: explicit per-point perspective projection and bilinear interpolation (align_corners=False)."""
    b, q, p = points.shape[:3]
    v, c = levels[0].shape[1], levels[0].shape[2]
    g = weights.shape[-1]
    out = torch.zeros(b, q, c, dtype=torch.float64)
    for bi in range(b):
        for vi in range(v):
            m = lidar2img[bi, vi].double()
            for qi in range(q):
                for pi in range(p):
                    x, y, z = points[bi, qi, pi].double().tolist()
                    cam = m @ torch.tensor([x, y, z, 1.0], dtype=torch.float64)
                    if cam[2] <= 1e-5:
                        continue
                    u, w_ = (cam[0] / cam[2]).item() / W, (cam[1] / cam[2]).item() / H
                    if not (0 < u < 1 and 0 < w_ < 1):
                        continue
                    for li, level in enumerate(levels):
                        value = _bilinear(level[bi, vi].double(), u, w_)  # (C,)
                        wt = weights[bi, vi, qi, li, pi].double()  # (G,)
                        out[bi, qi] += (value.view(g, c // g) * wt[:, None]).flatten()
    return out


def _bilinear(feat: torch.Tensor, u: float, v: float) -> torch.Tensor:
    c, h, w = feat.shape
    x, y = u * w - 0.5, v * h - 0.5
    x0, y0 = math.floor(x), math.floor(y)
    acc = torch.zeros(c, dtype=torch.float64)
    for xi, yi in [(x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)]:
        weight = (1 - abs(x - xi)) * (1 - abs(y - yi))
        if 0 <= xi < w and 0 <= yi < h:
            acc += weight * feat[:, yi, xi]
    return acc


def _levels(b: int, v: int, c: int, seed: int = 0) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn(b, v, c, H // s, W // s, generator=gen) for s in (4, 8)]


def test_projection_known_values() -> None:
    lidar2img = camera_rig([0.0, math.pi])[None]  # front and back cameras
    points = torch.tensor([[[[10.0, 0.0, 0.0], [10.0, 1.0, 0.5], [-10.0, 0.0, 0.0], [1.0, 5.0, 0.0]]]])
    uv, valid = project_points(points, lidar2img, (H, W))
    # front camera: centre -> principal point; 1 m left at 10 m -> 5 px left; 0.5 m up -> 2.5 px up
    torch.testing.assert_close(uv[0, 0, 0, 0], torch.tensor([0.5, 0.5]))
    torch.testing.assert_close(uv[0, 0, 0, 1], torch.tensor([(88 - 5) / W, (32 - 2.5) / H]))
    assert valid[0, 0, 0].tolist() == [True, True, False, False]  # behind; outside (u = 88 - 250 px)
    assert valid[0, 1, 0].tolist() == [False, False, True, False]
    torch.testing.assert_close(uv[0, 1, 0, 2], torch.tensor([0.5, 0.5]))
    assert (uv[0, 0, 0, 2] == -1).all()  # invalid points are pushed outside the grid


def test_box_key_points_known_values() -> None:
    gen = BoxKeyPoints(BoxKeyPointsConfig(embed_dim=8, num_learned=1))
    with torch.no_grad():
        gen.learned.weight.zero_()
        gen.learned.bias.fill_(20.0)  # sigmoid -> 1, offset +0.5 x size on each axis
    boxes = torch.tensor([[[10.0, 2.0, 1.0, 4.0, 2.0, 1.5, math.pi / 2]]])  # length 4 along +y after the yaw
    pts = gen(boxes_to_anchor(boxes), torch.zeros(1, 1, 8))[0, 0]
    expected = torch.tensor(
        [
            [10.0, 2.0, 1.0],
            [10.0, 3.8, 1.0],
            [10.0, 0.2, 1.0],
            [9.1, 2.0, 1.0],  # +0.45 x width along box y = -x in the ego frame
            [10.9, 2.0, 1.0],
            [10.0, 2.0, 1.675],
            [10.0, 2.0, 0.325],
            [9.0, 4.0, 1.75],  # learned: (+2 along heading, +1 across, +0.75 up)
        ]
    )
    torch.testing.assert_close(pts, expected, atol=1e-4, rtol=0)


def test_polyline_key_points_known_values() -> None:
    cfg = PolylineKeyPointsConfig(embed_dim=8, num_points=3, num_learned=2, heights=(0.0, 1.0))
    gen = PolylineKeyPoints(cfg)
    assert cfg.num_keypoints == 12
    with torch.no_grad():
        gen.learned.weight.zero_()
        gen.learned.bias.zero_()
    line = torch.tensor([[[0.0, 0.0, 1.0, 0.0, 2.0, 0.0]]])
    pts = gen(line, torch.zeros(1, 1, 8))
    assert pts.shape == (1, 1, 12, 3)
    torch.testing.assert_close(pts[0, 0, :4], torch.tensor([[0.0, 0, 0], [0, 0, 1], [0, 0, 0], [0, 0, 1]]))
    torch.testing.assert_close(pts[0, 0, -1], torch.tensor([2.0, 0.0, 1.0]))


def test_fast_path_matches_explicit_bilinear_loop() -> None:
    torch.manual_seed(0)
    b, q, p, c, g = 2, 3, 5, 8, 2
    lidar2img = camera_rig([0.0, math.pi / 2, math.pi]).expand(b, -1, -1, -1)
    levels = _levels(b, 3, c)
    # points around the ego: many land in some camera, some behind / outside every one
    points = torch.randn(b, q, p, 3) * torch.tensor([8.0, 8.0, 0.5]) + torch.tensor([0.0, 0.0, 0.0])
    points[0, 0, 0] = torch.tensor([10.0, 0.0, 0.0])  # exactly the front principal point
    uv, valid = project_points(points, lidar2img, (H, W))
    assert valid.any() and not valid.all()
    weights = torch.rand(b, 3, q, 2, p, g) * valid[:, :, :, None, :, None]
    fast = sample_multiview(FeatureTable.from_levels(levels), uv, weights)
    naive = sample_per_camera(levels, uv, weights)
    slow = reference_aggregate(levels, points, lidar2img, weights)
    torch.testing.assert_close(fast.double(), slow, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(naive, fast, atol=1e-5, rtol=1e-5)


def test_chunking_over_queries_gives_the_same_result() -> None:
    torch.manual_seed(1)
    b, q, p, c = 1, 7, 4, 8
    lidar2img = camera_rig([0.0, math.pi])[None]
    points = torch.randn(b, q, p, 3) * 6.0
    uv, valid = project_points(points, lidar2img, (H, W))
    weights = torch.rand(b, 2, q, 2, p, 2) * valid[:, :, :, None, :, None]
    levels = _levels(b, 2, c)
    table = FeatureTable.from_levels(levels)
    whole = sample_multiview(table, uv, weights)
    chunked = sample_multiview(table, uv, weights, max_elements=b * 2 * 2 * p * 4 * 2 * 2)  # 2 queries per chunk
    odd = sample_multiview(table, uv, weights, max_elements=1)  # one query per chunk
    torch.testing.assert_close(whole, chunked)
    torch.testing.assert_close(whole, odd)
    torch.testing.assert_close(whole, sample_per_camera(levels, uv, weights), atol=1e-5, rtol=1e-5)


def test_constant_features_and_points_outside() -> None:
    """Constant maps + weights summing to one -> that constant; a point behind every camera gives exactly zero."""
    lidar2img = camera_rig([0.0, math.pi])[None]
    levels = [torch.full((1, 2, 4, H // s, W // s), 3.0) for s in (4, 8)]
    points = torch.tensor([[[[10.0, 0.5, 0.2]], [[0.0, 30.0, 0.0]]]])  # (1, 2, 1, 3): visible; far left, unseen
    uv, valid = project_points(points, lidar2img, (H, W))
    assert valid[0, :, 0, 0].tolist() == [True, False] and not valid[0, :, 1].any()
    weights = torch.full((1, 2, 2, 2, 1, 1), 0.25) * valid[:, :, :, None, :, None]
    weights[0, 0, 0] = 0.5  # the visible point: both levels of the front camera, sums to one
    out = sample_multiview(FeatureTable.from_levels(levels), uv, weights)
    torch.testing.assert_close(out[0, 0], torch.full((4,), 3.0))
    torch.testing.assert_close(out[0, 1], torch.zeros(4))


def _module(camera_embed: bool = True, c: int = 16) -> DeformableAggregation:
    cfg = DeformableConfig(
        embed_dim=c, num_groups=4, num_levels=2, num_cameras=3, num_points=9, camera_embed=camera_embed
    )
    return DeformableAggregation(cfg)


@pytest.mark.parametrize("camera_embed", [True, False])
def test_module_weights_softmax_and_gradients(camera_embed: bool) -> None:
    torch.manual_seed(0)
    c, b, q = 16, 2, 5
    agg = _module(camera_embed, c)
    keypoints = BoxKeyPoints(BoxKeyPointsConfig(embed_dim=c, num_learned=2))
    lidar2img = camera_rig([0.0, 2.1, -2.1]).expand(b, -1, -1, -1)
    feature, embed = torch.randn(b, q, c), torch.randn(b, q, c)
    weights = agg.attention_weights(feature + embed, lidar2img, (H, W))
    assert weights.shape == (b, 3, q, 2, 9, 4)
    torch.testing.assert_close(weights.sum((1, 3, 4)), torch.ones(b, q, 4))

    boxes = torch.cat([torch.rand(b, q, 3) * 10 + 3, torch.ones(b, q, 3) * 2, torch.rand(b, q, 1)], -1)
    anchor = boxes_to_anchor(boxes)
    levels = [lvl.requires_grad_() for lvl in _levels(b, 3, c)]
    out = agg(feature, embed, keypoints(anchor, feature), FeatureTable.from_levels(levels), lidar2img, (H, W))
    assert out.shape == (b, q, c) and torch.isfinite(out).all()
    out.square().sum().backward()
    for name, param in [*agg.named_parameters(), *keypoints.named_parameters()]:
        assert param.grad is not None and param.grad.abs().sum() > 0, name
    assert levels[0].grad.abs().sum() > 0


def test_module_black_images_and_no_visible_points() -> None:
    agg = _module()
    c, b, q = 16, 1, 4
    lidar2img = camera_rig([0.0, 2.1, -2.1])[None]
    levels = [torch.zeros(b, 3, c, H // s, W // s) for s in (4, 8)]
    points = torch.randn(b, q, 9, 3) * 5
    out = agg(torch.randn(b, q, c), torch.randn(b, q, c), points, FeatureTable.from_levels(levels), lidar2img, (H, W))
    torch.testing.assert_close(out, agg.output_proj.bias.expand(b, q, c))  # nothing sampled -> only the bias
    behind = torch.full((b, q, 9, 3), 0.0)
    behind[..., 2] = 50.0  # straight above the cameras: behind none, but outside every image
    ones = FeatureTable.from_levels([torch.ones_like(lvl) for lvl in levels])
    out = agg(torch.randn(b, q, c), torch.randn(b, q, c), behind, ones, lidar2img, (H, W))
    torch.testing.assert_close(out, agg.output_proj.bias.expand(b, q, c))


def test_bad_inputs_name_the_problem() -> None:
    agg = _module()
    lidar2img = camera_rig([0.0, 2.1, -2.1])[None]
    levels = _levels(1, 3, 16)
    table, one_level = FeatureTable.from_levels(levels), FeatureTable.from_levels(levels[:1])
    with pytest.raises(ValueError, match="key_points"):
        agg(torch.zeros(1, 2, 16), torch.zeros(1, 2, 16), torch.zeros(1, 2, 5, 3), table, lidar2img, (H, W))
    with pytest.raises(ValueError, match="feature levels"):
        agg(torch.zeros(1, 2, 16), torch.zeros(1, 2, 16), torch.zeros(1, 2, 9, 3), one_level, lidar2img, (H, W))
    with pytest.raises(ValueError, match="lidar2img"):
        agg(torch.zeros(1, 2, 16), torch.zeros(1, 2, 16), torch.zeros(1, 2, 9, 3), table, lidar2img[:, :2], (H, W))
    with pytest.raises(ValueError, match="divisible"):
        DeformableConfig(embed_dim=10, num_groups=4)


@settings(max_examples=25, deadline=None)
@given(x=st.floats(-40, 40), y=st.floats(-40, 40), z=st.floats(-3, 3), yaw=st.floats(-math.pi, math.pi))
def test_projection_validity_property(x: float, y: float, z: float, yaw: float) -> None:
    """A point is valid in a camera iff it is in front and its pixel lies strictly inside the image."""
    lidar2img = camera_rig([yaw])[None]
    uv, valid = project_points(torch.tensor([[[[x, y, z]]]]), lidar2img, (H, W))
    cam = lidar2img[0, 0].double() @ torch.tensor([x, y, z, 1.0], dtype=torch.float64)
    inside = cam[2] > 1e-5 and 0 < cam[0] / cam[2] / W < 1 and 0 < cam[1] / cam[2] / H < 1
    assert bool(valid[0, 0, 0, 0]) == bool(inside)
    if inside:
        assert 0 < uv[0, 0, 0, 0, 0] < 1
    assert torch.isfinite(uv).all()


def test_anchor_index_is_used_for_yaw() -> None:
    anchor = boxes_to_anchor(torch.tensor([[1.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.3]]))
    assert anchor[0, AnchorIndex.SIN_YAW] == pytest.approx(math.sin(0.3))
    assert anchor[0, AnchorIndex.LOG_L] == pytest.approx(math.log(4.0))


def test_gradients_match_grid_sample() -> None:
    """The gather path's gradients w.r.t. features, coordinates and weights equal grid_sample's."""
    torch.manual_seed(2)
    b, q, p, c = 1, 4, 3, 8
    lidar2img = camera_rig([0.0, math.pi / 2])[None]
    points = torch.randn(b, q, p, 3) * torch.tensor([6.0, 6.0, 0.3])
    uv, valid = project_points(points, lidar2img, (H, W))
    weights = torch.rand(b, 2, q, 2, p, 2) * valid[:, :, :, None, :, None]
    grads = []
    for fn in ("gather", "grid"):
        levels = [lvl.requires_grad_() for lvl in _levels(b, 2, c, seed=3)]
        u, w_ = uv.clone().requires_grad_(), weights.clone().requires_grad_()
        if fn == "gather":
            out = sample_multiview(FeatureTable.from_levels(levels), u, w_)
        else:
            out = sample_per_camera(levels, u, w_)
        (out * torch.linspace(-1, 1, c)).sum().backward()
        grads.append([levels[0].grad, levels[1].grad, u.grad, w_.grad])
    assert grads[0][2].abs().sum() > 0
    for a, b_ in zip(*grads):
        torch.testing.assert_close(a, b_, atol=1e-4, rtol=1e-4)


def test_recompute_gives_the_same_values_and_gradients() -> None:
    torch.manual_seed(4)
    b, q, p, c = 1, 5, 3, 8
    lidar2img = camera_rig([0.0, math.pi])[None]
    points = torch.randn(b, q, p, 3) * torch.tensor([6.0, 6.0, 0.3])
    uv, valid = project_points(points, lidar2img, (H, W))
    weights = torch.rand(b, 2, q, 2, p, 2) * valid[:, :, :, None, :, None]
    results = []
    for recompute in (False, True):
        levels = [lvl.requires_grad_() for lvl in _levels(b, 2, c, seed=5)]
        u, w_ = uv.clone().requires_grad_(), weights.clone().requires_grad_()
        out = sample_multiview(FeatureTable.from_levels(levels), u, w_, max_elements=200, recompute=recompute)
        (out * torch.linspace(-1, 1, c)).sum().backward()
        results.append([out.detach(), levels[0].grad, levels[1].grad, u.grad, w_.grad])
    for a, b_ in zip(*results):
        torch.testing.assert_close(a, b_)


@pytest.mark.parametrize("groups", [1, 2, 4])
def test_grouped_table_matches_grid_sample_forward_and_backward(groups: int) -> None:
    """A table grouped like the weights (G_t = G) or coarser (G_t | G) gives grid_sample's result and gradients."""
    torch.manual_seed(3)
    b, q, p, c, g = 2, 6, 5, 8, 4
    lidar2img = camera_rig([0.0, math.pi / 2, math.pi]).expand(b, -1, -1, -1)
    points = torch.randn(b, q, p, 3) * torch.tensor([8.0, 8.0, 0.5])
    uv, valid = project_points(points, lidar2img, (H, W))
    levels = [lvl.requires_grad_() for lvl in _levels(b, 3, c)]
    weights = (torch.rand(b, 3, q, 2, p, g) * valid[:, :, :, None, :, None]).requires_grad_()
    table = FeatureTable.from_levels(levels, groups)
    assert table.groups == (groups,) and table.spans == ((0, 2),)  # both levels copied into one table
    assert table.segments[0].shape == (groups, sum(b * 3 * h * w for h, w in table.shapes), c // groups)
    fast = sample_multiview(table, uv, weights)
    naive = sample_per_camera(levels, uv, weights)
    torch.testing.assert_close(fast, naive, atol=1e-5, rtol=1e-5)
    grad = torch.randn_like(fast)
    fast_grads = torch.autograd.grad(fast, [*levels, weights], grad)
    naive_grads = torch.autograd.grad(naive, [*levels, weights], grad)
    for got, want in zip(fast_grads, naive_grads, strict=True):
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("recompute", [False, True])
def test_channels_last_levels_are_used_in_place(recompute: bool) -> None:
    """Levels stored channels-last (the FPN's output under channels_last) become the table without a copy, and give
    the copied table's values and gradients, chunked or not, recomputed or not; a mix of layouts works too."""
    torch.manual_seed(4)
    b, v, q, p, c, g = 2, 3, 7, 5, 16, 4
    lidar2img = camera_rig([0.0, math.pi / 2, math.pi]).expand(b, -1, -1, -1)
    points = torch.randn(b, q, p, 3) * torch.tensor([8.0, 8.0, 0.5])
    uv, valid = project_points(points, lidar2img, (H, W))
    levels = _levels(b, v, c)
    nhwc = [lvl.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3).requires_grad_() for lvl in levels]
    nchw = [lvl.clone().requires_grad_() for lvl in levels]
    mixed = [nhwc[0], nchw[1]]
    weights = torch.rand(b, v, q, 2, p, g) * valid[:, :, :, None, :, None]
    table = FeatureTable.from_levels(nhwc, g)
    assert table.groups == (1, 1) and table.spans == ((0, 1), (1, 2))
    assert [t.data_ptr() for t in table.segments] == [lvl.data_ptr() for lvl in nhwc]  # no copy
    assert FeatureTable.from_levels(mixed, g).groups == (1, g)
    want = sample_multiview(FeatureTable.from_levels(nchw, g), uv, weights)
    grad = torch.randn_like(want)
    want_grads = torch.autograd.grad(want, nchw, grad)
    with torch.no_grad():  # inference gathers each weight group with its own index
        for inputs in (nhwc, mixed):
            got = sample_multiview(FeatureTable.from_levels(inputs, g), uv, weights, max_elements=500)
            torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    for inputs in (nhwc, mixed):
        got = sample_multiview(FeatureTable.from_levels(inputs, g), uv, weights, max_elements=500, recompute=recompute)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
        got_grads = torch.autograd.grad(got, inputs, grad)
        for got_grad, want_grad in zip(got_grads, want_grads, strict=True):
            torch.testing.assert_close(got_grad, want_grad, atol=1e-5, rtol=1e-5)


def test_grouped_table_refuses_weights_of_other_groups() -> None:
    levels = _levels(1, 2, 8)
    uv = torch.rand(1, 2, 3, 4, 2)
    with pytest.raises(ValueError, match="groups"):
        sample_multiview(FeatureTable.from_levels(levels, 4), uv, torch.rand(1, 2, 3, 2, 4, 2))
    with pytest.raises(ValueError, match="divide the channels 8"):
        FeatureTable.from_levels(levels, 3)


def test_bf16_table_under_autocast_samples_like_fp32() -> None:
    """Under (CPU) bf16 autocast the FPN levels are bf16 while the soft-maxed weights stay fp32: the gather runs in
    the table's dtype and stays close to the fp32 result (the CUDA amp path shares this code)."""
    torch.manual_seed(4)
    b, q, p, c, g = 1, 5, 4, 8, 2
    lidar2img = camera_rig([0.0, math.pi])[None]
    uv, valid = project_points(torch.randn(b, q, p, 3) * 6.0, lidar2img, (H, W))
    levels = _levels(b, 2, c)
    weights = torch.rand(b, 2, q, 2, p, g) * valid[:, :, :, None, :, None]
    want = sample_multiview(FeatureTable.from_levels(levels, g), uv, weights)
    got = sample_multiview(FeatureTable.from_levels([lvl.bfloat16() for lvl in levels], g), uv, weights)
    assert got.dtype == torch.bfloat16
    torch.testing.assert_close(got.float(), want, atol=0.05, rtol=0.05)
