"""Sparse online vector-map head.

A second Sparse4D-style head on the shared `SparseDecoder`: each query is a polyline of 20 (x, y) points in metres in
the ego frame (anchors from k-means of training polylines), 3 classes (MAP_CLASSES: divider, pedestrian crossing,
boundary). Key points: learned offsets around every polyline point, lifted to a few heights (20 x 3 x 5 = 300 at the
paper's size). Refinement adds point deltas to the anchor. The temporal memory warps polylines by the ego motion only.

Loss: Hungarian matching over all point orderings of each GT polyline (both directions of an open polyline; every
cyclic shift in both directions of a closed one, whose first and last points coincide), focal classification and
smooth L1 on coordinates normalised by the perception range (60 m along x, 30 m along y by default).
"""

from __future__ import annotations

import dataclasses
import math
from typing import cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from gamead.config import DecoderConfig, MapConfig
from gamead.outputs import DecoderPrediction, HeadOutput, InstanceMemory
from gamead.perception.deformable import PolylineKeyPoints, PolylineKeyPointsConfig
from gamead.perception.detection_loss import focal_class_cost, hungarian, sigmoid_focal_loss
from gamead.perception.instance_bank import InstanceBank, warp_polyline_anchors
from gamead.perception.sparse_decoder import FrameContext, SparseDecoder, mlp_block
from gamead.types import MAP_POINTS, Batch

_PRIOR_BIAS = -math.log((1 - 0.01) / 0.01)


def map_heights(config: MapConfig) -> tuple[float, ...]:
    """config.num_heights values evenly spread over [-height_span, height_span] (0.0 alone for one)."""
    if config.num_heights == 1:
        return (0.0,)
    return tuple(float(z) for z in np.linspace(-config.height_span, config.height_span, config.num_heights))


def random_polyline_anchors(
    num: int,
    num_points: int = MAP_POINTS,
    x_range: tuple[float, float] = (-30.0, 30.0),
    y_range: tuple[float, float] = (-15.0, 15.0),
    length: float = 10.0,
    seed: int = 0,
) -> torch.Tensor:
    """Deterministic stand-in for k-means polylines: straight segments of `length` metres with random centre (in the
    range) and heading. Returns (num, num_points * 2)."""
    gen = torch.Generator().manual_seed(seed)
    lo = torch.tensor([x_range[0], y_range[0]])
    hi = torch.tensor([x_range[1], y_range[1]])
    centre = lo + torch.rand(num, 2, generator=gen) * (hi - lo)  # (num, 2)
    yaw = torch.rand(num, generator=gen) * math.pi
    direction = torch.stack([yaw.cos(), yaw.sin()], -1)  # (num, 2)
    s = torch.linspace(-length / 2, length / 2, num_points)  # (L,)
    points = centre[:, None] + s[None, :, None] * direction[:, None]  # (num, L, 2)
    return points.flatten(1)  # (num, L*2)


class PolylineAnchorEncoder(nn.Module):
    """Polylines (B, Q, L * 2) in metres -> embeddings (B, Q, C); coordinates scaled by the range first."""

    def __init__(self, embed_dim: int, num_points: int, scale: float) -> None:
        super().__init__()
        self.scale = scale
        self.net = nn.Sequential(mlp_block(2 * num_points, embed_dim), mlp_block(embed_dim, embed_dim))

    def forward(self, anchor: torch.Tensor) -> torch.Tensor:
        return self.net(anchor / self.scale)


class PolylineRefine(nn.Module):
    """Refinement: point deltas (metres) added to the anchor, and class logits."""

    def __init__(self, embed_dim: int, num_points: int, num_classes: int) -> None:
        super().__init__()
        c = embed_dim
        self.reg = nn.Sequential(mlp_block(c, c), mlp_block(c, c), nn.Linear(c, 2 * num_points))
        self.cls = nn.Sequential(mlp_block(c, c, 1), mlp_block(c, c, 1), nn.Linear(c, num_classes))
        cls_out = cast(nn.Linear, self.cls[-1])  # the Linear built just above
        nn.init.constant_(cls_out.bias, _PRIOR_BIAS)

    def forward(
        self, feature: torch.Tensor, anchor: torch.Tensor, anchor_embed: torch.Tensor, dt: torch.Tensor
    ) -> DecoderPrediction:
        del dt  # the map is static
        return DecoderPrediction(anchor + self.reg(feature + anchor_embed), self.cls(feature), None)


class MapHead(nn.Module):
    """Vector map from multi-view features: instance bank + SparseDecoder with polyline anchors.

    Args:
        config: the head's settings (queries, classes, points, key points, range; its loss is `map_loss`'s).
        decoder: the layer stack's settings, shared with the detection head.
        embed_dim: instance channels C (= FPN channels).
        num_levels: FPN levels sampled.
        anchors: (num_queries, L * 2) initial polylines in metres (None: `random_polyline_anchors`).
    """

    def __init__(
        self,
        config: MapConfig,
        decoder: DecoderConfig,
        embed_dim: int,
        num_levels: int,
        anchors: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        self.config = config
        c, n = embed_dim, config.num_points
        if anchors is None:
            anchors = random_polyline_anchors(config.bank.num_queries, n, config.x_range, config.y_range)
        scale = max(abs(v) for v in (*config.x_range, *config.y_range))
        keypoints = PolylineKeyPointsConfig(
            embed_dim=c, num_points=n, num_learned=config.num_learned_points, heights=map_heights(config)
        )
        self.decoder = SparseDecoder(
            decoder,
            c,
            num_levels,
            InstanceBank(config.bank, anchors, c, warp_polyline_anchors),
            PolylineAnchorEncoder(c, n, scale),
            keypoints=lambda: PolylineKeyPoints(keypoints),
            refine=lambda: PolylineRefine(c, n, config.num_classes),
            num_points=keypoints.num_keypoints,
        )

    def forward(self, ctx: FrameContext, memory: InstanceMemory | None = None) -> tuple[HeadOutput, InstanceMemory]:
        return self.decoder(ctx, memory)


# --- targets, matching, losses, decoding ------------------------------------------------------------------------


@dataclasses.dataclass
class MapTargets:
    """GT map elements of a batch.

    Attributes:
        polylines: (B, K, L, 2) metres, ego frame.
        label: (B, K) int64 class index.
        mask: (B, K) bool real elements.
    """

    polylines: torch.Tensor
    label: torch.Tensor
    mask: torch.Tensor

    @classmethod
    def from_batch(cls, batch: Batch) -> MapTargets:
        """From a Batch's map_polylines (B, K, L, 2), map_class and map_mask (B, K)."""
        return cls(batch.map_polylines.float(), batch.map_class.long(), batch.map_mask.bool())


def polyline_orderings(points: torch.Tensor, closed_tol: float = 0.05) -> tuple[torch.Tensor, torch.Tensor]:
    """Every equivalent point ordering of polylines (N, L, 2).

    An open polyline has 2 (forward, reversed). A closed one (first and last point within closed_tol metres) has
    2 x (L - 1): each cyclic shift of its L - 1 distinct points, in both directions, closed again.

    Returns:
        orderings: (N, O, L, 2) with O = 2 * (L - 1) (or 2 when L < 3), unused slots repeating the first ordering.
        mask: (N, O) bool, the real orderings.
    """
    n, length = points.shape[:2]
    forward, backward = points, points.flip(1)
    if length < 3:
        return torch.stack([forward, backward], 1), torch.ones(n, 2, dtype=torch.bool, device=points.device)
    distinct = length - 1
    shifts = []
    for line in (forward, backward):
        ring = line[:, :distinct]  # (N, L-1, 2)
        for k in range(distinct):
            rolled = ring.roll(-k, dims=1)
            shifts.append(torch.cat([rolled, rolled[:, :1]], 1))  # (N, L, 2)
    closed_orders = torch.stack(shifts, 1)  # (N, 2(L-1), L, 2): forward shifts, then backward shifts
    closed = (points[:, 0] - points[:, -1]).norm(dim=-1) < closed_tol  # (N,)
    open_orders = torch.stack([forward, backward], 1)  # (N, 2, L, 2)
    pad = open_orders[:, :1].expand(-1, closed_orders.shape[1] - 2, -1, -1)
    open_orders = torch.cat([open_orders, pad], 1)  # (N, O, L, 2)
    orderings = torch.where(closed[:, None, None, None], closed_orders, open_orders)
    mask = torch.ones(n, closed_orders.shape[1], dtype=torch.bool, device=points.device)
    mask[:, 2:] = closed[:, None]
    return orderings, mask


def normalise_points(points: torch.Tensor, x_range: tuple[float, float], y_range: tuple[float, float]) -> torch.Tensor:
    """Metres (..., 2) -> [0, 1] over the perception range (outside points fall outside [0, 1])."""
    lo = points.new_tensor([x_range[0], y_range[0]])
    span = points.new_tensor([x_range[1] - x_range[0], y_range[1] - y_range[0]])
    return (points - lo) / span


def _ordering_distance(pred: torch.Tensor, orderings: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean L1 between predictions (Q, L, 2) and every ordering (N, O, L, 2) -> (Q, N, O); masked orders = inf."""
    d = (pred[:, None, None] - orderings[None]).abs().mean((-1, -2))  # (Q, N, O)
    return d.masked_fill(~mask[None], float("inf"))


Matching = list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]


def match_polylines(pred: DecoderPrediction, targets: MapTargets, cfg: MapConfig) -> Matching:
    """Hungarian per batch element over focal class cost + min over orderings of the mean normalised L1.

    Returns per batch element (query idx, GT idx, best ordering of that GT), int64 tensors.
    """
    loss = cfg.loss
    out = []
    for b in range(pred.anchor.shape[0]):
        gt = targets.mask[b].nonzero().squeeze(1)
        lines = pred.anchor[b].view(pred.anchor.shape[1], cfg.num_points, 2)  # (Q, L, 2)
        orders, omask = polyline_orderings(targets.polylines[b, gt], loss.closed_tol)
        dist = _ordering_distance(
            normalise_points(lines, cfg.x_range, cfg.y_range), normalise_points(orders, cfg.x_range, cfg.y_range), omask
        )  # (Q, N, O)
        reg_cost, best = dist.min(-1) if gt.numel() else (dist.new_zeros(lines.shape[0], 0),) * 2
        cls_cost = focal_class_cost(pred.cls_logits[b], loss.focal_alpha, loss.focal_gamma)  # (Q, K)
        cls_cost = cls_cost[:, targets.label[b, gt]]  # (Q, N)
        q_idx, g_idx = hungarian(loss.match_cls * cls_cost + loss.match_reg * reg_cost)
        out.append((q_idx, gt[g_idx], best[q_idx, g_idx].long() if gt.numel() else g_idx))
    return out


@dataclasses.dataclass
class MapLosses:
    """Weighted map losses summed over decoder layers.

    Attributes:
        cls: focal classification.  reg: smooth L1 on normalised points (best ordering).
    """

    cls: torch.Tensor
    reg: torch.Tensor

    @property
    def total(self) -> torch.Tensor:
        return self.cls + self.reg


def map_loss(output: HeadOutput, targets: MapTargets, cfg: MapConfig) -> tuple[MapLosses, Matching]:
    """Losses of every layer (each matched separately), times `cfg.loss.weight`. Returns the losses and the last
    layer's matching."""
    num_gt = targets.mask.sum().clamp_min(1).to(output.feature.dtype)
    cls_total = reg_total = output.feature.new_zeros(())
    matching: list = []
    for pred in output.layers:
        matching = match_polylines(pred, targets, cfg)
        cls, reg = _layer_losses(pred, targets, matching, cfg)
        cls_total, reg_total = cls_total + cls / num_gt, reg_total + reg / num_gt
    weight = cfg.loss.weight
    return MapLosses(cls_total * weight, reg_total * weight), matching


def _layer_losses(
    pred: DecoderPrediction, targets: MapTargets, matching: Matching, cfg: MapConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    loss = cfg.loss
    batch_idx = torch.cat([torch.full_like(q, b) for b, (q, _, _) in enumerate(matching)])
    q_idx = torch.cat([q for q, _, _ in matching])
    g_idx = torch.cat([g for _, g, _ in matching])
    order = torch.cat([o for _, _, o in matching])
    cls_target = torch.zeros_like(pred.cls_logits)
    cls_target[batch_idx, q_idx, targets.label[batch_idx, g_idx]] = 1.0
    cls = sigmoid_focal_loss(pred.cls_logits, cls_target, loss.focal_alpha, loss.focal_gamma).sum()
    if q_idx.numel() == 0:
        return loss.cls_weight * cls, pred.anchor.sum() * 0.0
    lines = pred.anchor[batch_idx, q_idx].view(-1, cfg.num_points, 2)  # (M, L, 2)
    orders, _ = polyline_orderings(targets.polylines[batch_idx, g_idx], loss.closed_tol)  # (M, O, L, 2)
    gt = orders[torch.arange(order.numel(), device=order.device), order]  # (M, L, 2)
    reg = F.smooth_l1_loss(
        normalise_points(lines, cfg.x_range, cfg.y_range),
        normalise_points(gt, cfg.x_range, cfg.y_range),
        beta=loss.smooth_l1_beta,
        reduction="none",
    ).mean((-1, -2))  # (M,)
    return loss.cls_weight * cls, loss.reg_weight * reg.sum()


@dataclasses.dataclass
class MapPredictions:
    """Decoded map elements, top-k per frame, best first.

    Attributes:
        polylines: (B, K, L, 2) metres, ego frame.
        score: (B, K) sigmoid(cls).
        label: (B, K) int64 index into MAP_CLASSES.
        query: (B, K) int64 query each element came from.
    """

    polylines: torch.Tensor
    score: torch.Tensor
    label: torch.Tensor
    query: torch.Tensor


def decode_map(output: HeadOutput, num_points: int = MAP_POINTS, top_k: int = 50) -> MapPredictions:
    """Top-k over queries x classes of sigmoid(cls)."""
    last = output.last
    q, k = last.cls_logits.shape[1:]
    scores, flat = last.cls_logits.sigmoid().flatten(1).topk(min(top_k, q * k), dim=1)  # (B, K) over Q*classes
    query, label = flat // k, flat % k
    lines = torch.gather(last.anchor, 1, query[..., None].expand(-1, -1, last.anchor.shape[-1]))  # (B, K, L*2)
    return MapPredictions(lines.unflatten(-1, (num_points, 2)), scores, label, query)  # lines (B, K, L, 2)
