"""Sparse 3D detection head, Sparse4D style.

The head is the shared `SparseDecoder` (sparse_decoder.py) with the detection parts: the 11-number box anchor
(`AnchorIndex`), the anchor encoder (position 3 -> C/2, size 3 -> C/8, yaw 2 -> C/8, velocity 3 -> C/4), box key points
(deformable.py), the refinement (deltas on the box, velocity = delta / dt + anchor velocity, classification, quality =
centerness and yawness) and the top-k decoder (score = sigmoid(cls) x sigmoid(centerness)). Its loss (Hungarian
matching per layer, focal / L1 / BCE) is detection_loss.py.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Sequence
from typing import cast

import torch
from torch import nn

from gamead.config import DecoderConfig, DetectionConfig
from gamead.outputs import DecoderPrediction, HeadOutput, InstanceMemory
from gamead.perception.deformable import BoxKeyPoints, BoxKeyPointsConfig
from gamead.perception.instance_bank import (
    ANCHOR_DIM,
    AnchorIndex,
    InstanceBank,
    anchor_to_boxes,
    boxes_to_anchor,
    warp_box_anchors,
)
from gamead.perception.sparse_decoder import FrameContext, SparseDecoder, mlp_block

_PRIOR_BIAS = -math.log((1 - 0.01) / 0.01)  # classification bias for a 1 % prior (focal-loss practice)


class BoxAnchorEncoder(nn.Module):
    """Anchors (B, Q, 11) -> embeddings (B, Q, C): position C/2, size C/8, yaw C/8, velocity C/4, concatenated."""

    def __init__(self, embed_dim: int) -> None:
        super().__init__()
        pos, small, vel = embed_dim // 2, embed_dim // 8, embed_dim - embed_dim // 2 - 2 * (embed_dim // 8)
        self.pos = mlp_block(3, pos)
        self.size = mlp_block(3, small)
        self.yaw = mlp_block(2, small)
        self.vel = mlp_block(3, vel)

    def forward(self, anchor: torch.Tensor) -> torch.Tensor:
        return torch.cat(
            [
                self.pos(anchor[..., AnchorIndex.X : AnchorIndex.Z + 1]),
                self.size(anchor[..., AnchorIndex.LOG_W : AnchorIndex.LOG_H + 1]),
                self.yaw(anchor[..., AnchorIndex.SIN_YAW : AnchorIndex.COS_YAW + 1]),
                self.vel(anchor[..., AnchorIndex.VX : AnchorIndex.VZ + 1]),
            ],
            -1,
        )


class QualityIndex(enum.IntEnum):
    """Columns of the quality head (B, Q, 2)."""

    CENTERNESS = 0
    YAWNESS = 1


class BoxRefine(nn.Module):
    """Refinement: box deltas (velocity = delta / dt + anchor velocity), class logits, quality logits."""

    def __init__(self, embed_dim: int, num_classes: int) -> None:
        super().__init__()
        c = embed_dim
        self.reg = nn.Sequential(mlp_block(c, c), mlp_block(c, c), nn.Linear(c, ANCHOR_DIM))
        self.cls = nn.Sequential(mlp_block(c, c, 1), mlp_block(c, c, 1), nn.Linear(c, num_classes))
        self.quality = nn.Sequential(mlp_block(c, c, 1), mlp_block(c, c, 1), nn.Linear(c, 2))
        cls_out = cast(nn.Linear, self.cls[-1])  # the Linear built just above
        nn.init.constant_(cls_out.bias, _PRIOR_BIAS)

    def forward(
        self, feature: torch.Tensor, anchor: torch.Tensor, anchor_embed: torch.Tensor, dt: torch.Tensor
    ) -> DecoderPrediction:
        x = feature + anchor_embed
        delta = self.reg(x)  # (B, Q, 11)
        vel = slice(AnchorIndex.VX, AnchorIndex.VZ + 1)
        box = delta[..., : AnchorIndex.VX] + anchor[..., : AnchorIndex.VX]
        velocity = delta[..., vel] / dt.view(-1, 1, 1).to(delta.dtype) + anchor[..., vel]  # dt (B, 1, 1)
        return DecoderPrediction(torch.cat([box, velocity], -1), self.cls(feature), self.quality(x))


def random_box_anchors(
    num: int, x_range: float = 50.0, y_range: float = 50.0, size: Sequence[float] = (4.5, 1.9, 1.7), seed: int = 0
) -> torch.Tensor:
    """Deterministic stand-in for k-means anchors: centres uniform in [-x_range, x_range] x [-y_range, y_range] at
    z = 0, one car-like size (length, width, height), yaw 0, velocity 0. Returns (num, 11)."""
    gen = torch.Generator().manual_seed(seed)
    centres = (torch.rand(num, 2, generator=gen) * 2 - 1) * torch.tensor([x_range, y_range])
    boxes = torch.zeros(num, 7)
    boxes[:, :2] = centres
    boxes[:, 3:6] = torch.tensor(size, dtype=torch.float32)
    return boxes_to_anchor(boxes)


class DetectionHead(nn.Module):
    """Boxes from multi-view features: instance bank + SparseDecoder with box anchors.

    Args:
        config: the head's settings (queries, classes, key points; its loss is detection_loss.py's).
        decoder: the layer stack's settings, shared with the map head.
        embed_dim: instance channels C (= FPN channels).
        num_levels: FPN levels sampled.
        anchors: (num_queries, 11) initial box anchors (None: `random_box_anchors`).
    """

    def __init__(
        self,
        config: DetectionConfig,
        decoder: DecoderConfig,
        embed_dim: int,
        num_levels: int,
        anchors: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        self.config = config
        c = embed_dim
        if anchors is None:
            anchors = random_box_anchors(config.bank.num_queries)
        points = BoxKeyPointsConfig(embed_dim=c, num_learned=config.num_learned_points)
        self.decoder = SparseDecoder(
            decoder,
            c,
            num_levels,
            InstanceBank(config.bank, anchors, c, warp_box_anchors),
            BoxAnchorEncoder(c),
            keypoints=lambda: BoxKeyPoints(points),
            refine=lambda: BoxRefine(c, config.num_classes),
            num_points=points.num_points,
        )

    def forward(self, ctx: FrameContext, memory: InstanceMemory | None = None) -> tuple[HeadOutput, InstanceMemory]:
        return self.decoder(ctx, memory)


@dataclasses.dataclass
class Detections:
    """Decoded boxes, top-k per frame, best first.

    Attributes:
        boxes: (B, K, 7) BoxIndex layout, ego frame.
        velocity: (B, K, 2) m/s.
        score: (B, K) sigmoid(cls) x sigmoid(centerness).
        label: (B, K) int64 class index.
        track_id: (B, K) int64 (-1 = untracked).
        query: (B, K) int64 index of the query each box came from.
    """

    boxes: torch.Tensor
    velocity: torch.Tensor
    score: torch.Tensor
    label: torch.Tensor
    track_id: torch.Tensor
    query: torch.Tensor


def decode_detections(output: HeadOutput, top_k: int = 300) -> Detections:
    """Top-k over queries x classes of sigmoid(cls), each score multiplied by its query's sigmoid(centerness)."""
    last = output.last
    q, k = last.cls_logits.shape[1:]
    top_k = min(top_k, q * k)
    scores, flat = last.cls_logits.sigmoid().flatten(1).topk(top_k, dim=1)  # (B, K) over Q*classes
    query, label = flat // k, flat % k
    if last.quality is not None:
        centerness = last.quality[..., QualityIndex.CENTERNESS].sigmoid()  # (B, Q)
        scores = scores * torch.gather(centerness, 1, query)  # (B, K)
    scores, order = scores.sort(1, descending=True)
    query, label = torch.gather(query, 1, order), torch.gather(label, 1, order)  # (B, K)
    anchor = torch.gather(last.anchor, 1, query[..., None].expand(-1, -1, last.anchor.shape[-1]))  # (B, K, 11)
    boxes, velocity = anchor_to_boxes(anchor)
    track_id = torch.gather(output.track_id, 1, query)  # (B, K)
    return Detections(boxes, velocity, scores, label, track_id, query)
