"""Tests for gamead.perception.online_map: orderings, matching, losses, the head, decoding."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gamead.config import DecoderConfig, InstanceBankConfig, MapConfig
from gamead.outputs import DecoderPrediction, HeadOutput
from gamead.perception.online_map import (
    MapHead,
    MapTargets,
    decode_map,
    map_loss,
    match_polylines,
    normalise_points,
    polyline_orderings,
    random_polyline_anchors,
)
from gamead.types import MAP_POINTS
from tests.perception.test_detection import make_ctx

TINY = MapConfig(bank=InstanceBankConfig(num_queries=16, num_temporal=4), num_learned_points=1, num_heights=1)
"""A CPU-sized map head: 16 queries (4 remembered), 20-point polylines, one key point each at z = 0."""
TINY_DECODER = DecoderConfig(num_heads=4, num_layers=2, ffn_dim=64, dropout=0.0, num_groups=4)


def _line(x0: float, y0: float, x1: float, y1: float, n: int = MAP_POINTS) -> torch.Tensor:
    t = torch.linspace(0, 1, n)[:, None]
    return torch.tensor([x0, y0]) * (1 - t) + torch.tensor([x1, y1]) * t


def _square(cx: float, cy: float, half: float, n: int = MAP_POINTS) -> torch.Tensor:
    """A closed square ring with n points (the last repeats the first), evenly spaced along the perimeter."""
    corners = torch.tensor([[1.0, 1], [-1, 1], [-1, -1], [1, -1], [1, 1]]) * half + torch.tensor([cx, cy])
    s = torch.linspace(0, 4, n)
    seg = s.floor().clamp(max=3).long()
    frac = (s - seg)[:, None]
    return corners[seg] * (1 - frac) + corners[seg + 1] * frac


def make_targets(b: int = 2, empty: bool = False) -> MapTargets:
    lines = torch.stack([_line(-20, 3, 20, 3), _line(-20, -3, 25, -4), _square(10, 8, 2)])[None].repeat(b, 1, 1, 1)
    mask = torch.ones(b, 3, dtype=torch.bool)
    if empty:
        mask[:] = False
    return MapTargets(lines, torch.tensor([[0, 2, 1]] * b), mask)


def test_orderings_known_values() -> None:
    a, b_, c = [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]
    ring = torch.tensor([[a, b_, c, a]])
    orders, mask = polyline_orderings(ring)
    assert orders.shape == (1, 6, 4, 2) and mask.all()
    expected = [[a, b_, c, a], [b_, c, a, b_], [c, a, b_, c], [a, c, b_, a], [c, b_, a, c], [b_, a, c, b_]]
    torch.testing.assert_close(orders[0], torch.tensor(expected))
    open_line = torch.tensor([[a, b_, c, [5.0, 5.0]]])
    orders, mask = polyline_orderings(open_line)
    assert mask[0].tolist() == [True, True, False, False, False, False]
    torch.testing.assert_close(orders[0, 1], open_line[0].flip(0))
    assert polyline_orderings(torch.zeros(0, 4, 2))[0].shape == (0, 6, 4, 2)


@settings(max_examples=20, deadline=None)
@given(shift=st.integers(0, MAP_POINTS - 2), reverse=st.booleans(), closed=st.booleans())
def test_any_equivalent_ordering_matches_with_zero_cost(shift: int, reverse: bool, closed: bool) -> None:
    """A prediction that is the GT in another point order has zero regression loss."""
    cfg = TINY
    gt = _square(5, 5, 3) if closed else _line(-10, 2, 12, -1)
    pred = gt.flip(0) if reverse else gt
    if closed:
        pred = torch.cat([pred[:-1].roll(-shift, 0), pred[:-1].roll(-shift, 0)[:1]])
    anchor = torch.stack([pred.flatten(), _line(20, 10, 25, 10).flatten()])[None]  # (1, 2, L*2)
    cls = torch.full((1, 2, 3), -5.0)
    out = HeadOutput(
        [DecoderPrediction(anchor, cls)], torch.zeros(1, 2, 4), torch.zeros(1, 2, 4), torch.zeros(1, 2), None
    )
    targets = MapTargets(gt[None, None], torch.tensor([[1]]), torch.ones(1, 1, dtype=torch.bool))
    losses, matching = map_loss(out, targets, cfg)
    assert matching[0][0].tolist() == [0]
    assert losses.reg.item() == pytest.approx(0.0, abs=1e-6)


def test_matching_prefers_the_closer_prediction() -> None:
    cfg = TINY
    targets = make_targets(b=1)
    near = targets.polylines[0, 1] + 0.3
    far = targets.polylines[0, 1] + 5.0
    anchor = torch.stack([far.flatten(), near.flatten()])[None]
    pred = DecoderPrediction(anchor, torch.zeros(1, 2, 3))
    one = MapTargets(targets.polylines[:, 1:2], targets.label[:, 1:2], targets.mask[:, 1:2])
    q_idx, g_idx, _ = match_polylines(pred, one, cfg)[0]
    assert q_idx.tolist() == [1] and g_idx.tolist() == [0]


def test_normalise_points() -> None:
    pts = torch.tensor([[-30.0, -15.0], [30.0, 15.0], [0.0, 0.0]])
    torch.testing.assert_close(
        normalise_points(pts, (-30, 30), (-15, 15)), torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.5, 0.5]])
    )


def _head(seed: int = 0) -> MapHead:
    torch.manual_seed(seed)
    return MapHead(TINY, TINY_DECODER, 32, 4)


def test_head_shapes_black_images_no_gt_and_decode() -> None:
    head = _head()
    out, memory = head(make_ctx(black=True))
    assert out.last.anchor.shape == (2, 16, MAP_POINTS * 2) and out.last.cls_logits.shape == (2, 16, 3)
    assert out.last.quality is None and memory.anchor.shape == (2, 4, MAP_POINTS * 2)
    assert all(torch.isfinite(p.anchor).all() for p in out.layers)
    losses, matching = map_loss(out, make_targets(empty=True), head.config)
    assert losses.reg == 0 and losses.cls > 0 and all(q.numel() == 0 for q, _, _ in matching)
    pred = decode_map(out, top_k=5)
    assert pred.polylines.shape == (2, 5, MAP_POINTS, 2) and (pred.score[:, :-1] >= pred.score[:, 1:]).all()
    torch.testing.assert_close(pred.polylines[0, 0].flatten(), out.last.anchor[0, pred.query[0, 0]])


def test_every_parameter_gets_a_gradient() -> None:
    head = _head()
    with torch.no_grad():
        _, memory = head(make_ctx(t=0.0))
    out, _ = head(make_ctx(t=0.5, first=False, seed=1), memory)
    map_loss(out, make_targets(), head.config)[0].total.backward()
    for name, p in head.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name


def test_a_few_dozen_steps_reduce_the_loss() -> None:
    head = _head(seed=2)
    ctx, targets = make_ctx(b=1, seed=4), make_targets(b=1)
    opt = torch.optim.Adam(head.parameters(), lr=2e-3)
    history = []
    for _ in range(40):
        losses, _ = map_loss(head(ctx)[0], targets, head.config)
        opt.zero_grad()
        losses.total.backward()
        opt.step()
        history.append(losses.total.item())
    assert all(math.isfinite(h) for h in history)
    assert np.mean(history[-5:]) < 0.6 * np.mean(history[:3]), history


def test_random_anchors_and_config_checks() -> None:
    anchors = random_polyline_anchors(8, 5, length=4.0)
    pts = anchors.view(8, 5, 2)
    torch.testing.assert_close((pts[:, -1] - pts[:, 0]).norm(dim=-1), torch.full((8,), 4.0))
    with pytest.raises(ValueError, match="num_heights"):
        dataclasses.replace(TINY, num_heights=0)
