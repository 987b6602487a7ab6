"""Box anchors and the temporal instance bank of the Sparse4D-style heads.

The bank holds the learned anchors and zero initial features. Its temporal memory (`InstanceMemory`) is explicit:
`get` turns the previous frame's memory into warped temporal instances, `merge` appends them to the top current
instances after the first decoder layer, `cache` returns the next memory (top Q_t by decayed confidence). A slot
resets when its frame `is_first`, or when the gap since its memory is not in (0, max_gap] seconds. Track ids count
up per slot from 0 and restart only where `is_first`, so an id is never reused within a sequence (a gap reset drops
the remembered instances but not the count): the planner's instance queue associates agents by these ids.

Anchor layout: the 11-number box of `AnchorIndex`, in the canonical ego frame (x forward, y left, z up). Lengths are
stored as logarithms; length is along the heading (box x axis), width across it (box y axis), as in
`gamead.types.BoxIndex`.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable

import torch
from torch import nn

from gamead.config import InstanceBankConfig
from gamead.geometry import from_frame, relative_pose, rotate, top_k_indices
from gamead.outputs import InstanceMemory
from gamead.types import BoxIndex


class AnchorIndex(enum.IntEnum):
    """Columns of a box anchor / box prediction (..., 11)."""

    X = 0
    Y = 1
    Z = 2
    LOG_W = 3
    LOG_L = 4
    LOG_H = 5
    SIN_YAW = 6
    COS_YAW = 7
    VX = 8
    VY = 9
    VZ = 10


ANCHOR_DIM = len(AnchorIndex)
_XYZ = slice(AnchorIndex.X, AnchorIndex.Z + 1)
_LOG_SIZE = slice(AnchorIndex.LOG_W, AnchorIndex.LOG_H + 1)
_VEL = slice(AnchorIndex.VX, AnchorIndex.VZ + 1)


def anchor_size(anchor: torch.Tensor) -> torch.Tensor:
    """Box extents (..., 3) along the box axes: length (x), width (y), height (z), in metres."""
    return torch.stack(
        [anchor[..., AnchorIndex.LOG_L], anchor[..., AnchorIndex.LOG_W], anchor[..., AnchorIndex.LOG_H]], -1
    ).exp()


def anchor_yaw(anchor: torch.Tensor) -> torch.Tensor:
    """Yaw (...) in radians from the sin / cos columns."""
    return torch.atan2(anchor[..., AnchorIndex.SIN_YAW], anchor[..., AnchorIndex.COS_YAW])


def boxes_to_anchor(boxes: torch.Tensor, velocity: torch.Tensor | None = None) -> torch.Tensor:
    """Boxes (..., 7) in BoxIndex layout and velocity (..., 2) m/s -> anchors (..., 11); vz = 0."""
    out = boxes.new_zeros(*boxes.shape[:-1], ANCHOR_DIM)
    out[..., _XYZ] = boxes[..., BoxIndex.X : BoxIndex.Z + 1]
    size = boxes[..., BoxIndex.LENGTH : BoxIndex.HEIGHT + 1].clamp_min(1e-3)
    out[..., AnchorIndex.LOG_L] = size[..., 0].log()
    out[..., AnchorIndex.LOG_W] = size[..., 1].log()
    out[..., AnchorIndex.LOG_H] = size[..., 2].log()
    out[..., AnchorIndex.SIN_YAW] = boxes[..., BoxIndex.YAW].sin()
    out[..., AnchorIndex.COS_YAW] = boxes[..., BoxIndex.YAW].cos()
    if velocity is not None:
        out[..., AnchorIndex.VX : AnchorIndex.VY + 1] = velocity
    return out


def anchor_to_boxes(anchor: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Anchors (..., 11) -> boxes (..., 7) in BoxIndex layout and BEV velocity (..., 2)."""
    size = anchor_size(anchor)
    boxes = torch.cat([anchor[..., _XYZ], size, anchor_yaw(anchor)[..., None]], -1)
    return boxes, anchor[..., AnchorIndex.VX : AnchorIndex.VY + 1]


def warp_box_anchors(anchor: torch.Tensor, motion: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
    """Move box anchors (B, Q, 11) of the previous frame into the current one.

    Each box first moves by its own velocity for dt (B,) seconds (constant velocity, in the previous frame), then
    the previous ego frame's pose in the current frame, motion (B, 3) = x, y, yaw, maps position, heading and
    velocity across.
    """
    pose = motion[:, None]  # (B, 1, 3)
    step = dt.view(-1, 1, 1).to(anchor.dtype)  # (B, 1, 1)
    xy = anchor[..., AnchorIndex.X : AnchorIndex.Y + 1] + anchor[..., AnchorIndex.VX : AnchorIndex.VY + 1] * step
    out = anchor.clone()
    out[..., AnchorIndex.X : AnchorIndex.Y + 1] = from_frame(xy, pose.to(anchor.dtype))
    sin_cos = torch.stack([anchor[..., AnchorIndex.COS_YAW], anchor[..., AnchorIndex.SIN_YAW]], -1)  # heading vector
    heading = rotate(sin_cos, pose[..., 2].to(anchor.dtype))
    out[..., AnchorIndex.COS_YAW] = heading[..., 0]
    out[..., AnchorIndex.SIN_YAW] = heading[..., 1]
    out[..., AnchorIndex.VX : AnchorIndex.VY + 1] = rotate(
        anchor[..., AnchorIndex.VX : AnchorIndex.VY + 1], pose[..., 2].to(anchor.dtype)
    )
    return out


def warp_polyline_anchors(anchor: torch.Tensor, motion: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
    """Move polyline anchors (B, Q, L * 2) of the previous frame into the current one (static map: dt unused)."""
    del dt
    points = anchor.unflatten(-1, (-1, 2))  # (B, Q, L, 2)
    moved = from_frame(points, motion[:, None, None].to(anchor.dtype))
    return moved.flatten(-2)  # (B, Q, L*2)


WarpFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


@dataclasses.dataclass
class BankQueries:
    """What the bank hands the decoder at the start of a frame.

    Attributes:
        feature: (B, Q, C) initial instance features (zeros, not trained).
        anchor: (B, Q, D) the learned anchors.
        temporal_feature: (B, Q_t, C) remembered features (zeros where unusable).
        temporal_anchor: (B, Q_t, D) remembered anchors warped into the current frame.
        temporal_confidence: (B, Q_t) remembered confidence.
        temporal_track_id: (B, Q_t) int64.
        has_memory: (B,) bool, the slot's memory is usable (not first, gap within max_gap).
        dt: (B,) seconds since the memory (default_dt where there is none).
        next_track_id: (B,) int64.
        temporal_valid: (B, Q_t) bool, the remembered instance is carried: its slot has memory and its confidence
            reaches the bank's memory_threshold (None: every instance of a slot with memory).
    """

    feature: torch.Tensor
    anchor: torch.Tensor
    temporal_feature: torch.Tensor
    temporal_anchor: torch.Tensor
    temporal_confidence: torch.Tensor
    temporal_track_id: torch.Tensor
    has_memory: torch.Tensor
    dt: torch.Tensor
    next_track_id: torch.Tensor
    temporal_valid: torch.Tensor | None = None

    @property
    def temporal_mask(self) -> torch.Tensor:
        """(B, Q_t) bool: which remembered instances may be attended to / merged."""
        if self.temporal_valid is not None:
            return self.temporal_valid
        return self.has_memory[:, None].expand_as(self.temporal_confidence)


@dataclasses.dataclass
class MergedInstances:
    """Instances after the first decoder layer: top current ones plus remembered ones, as Sparse4D merges them.

    Attributes:
        feature: (B, Q, C).  anchor: (B, Q, D).
        track_id: (B, Q) int64, remembered ids, -1 for current instances.
        prior_confidence: (B, Q) remembered confidence (0 for current instances).
    """

    feature: torch.Tensor
    anchor: torch.Tensor
    track_id: torch.Tensor
    prior_confidence: torch.Tensor


def _gather(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """x (B, Q, ...) gathered along Q by index (B, K) -> (B, K, ...)."""
    shape = index.shape + (1,) * (x.ndim - 2)
    return torch.gather(x, 1, index.view(shape).expand(*index.shape, *x.shape[2:]))  # (B, K, ...)


class InstanceBank(nn.Module):
    """Learned anchors + the temporal instance memory; state goes in and comes out, nothing is cached here."""

    feature: torch.Tensor  # buffer (Q, C) of zeros, the initial query features (not saved)

    def __init__(self, config: InstanceBankConfig, anchors: torch.Tensor, embed_dim: int, warp: WarpFn) -> None:
        super().__init__()
        if anchors.ndim != 2 or anchors.shape[0] != config.num_queries:
            raise ValueError(f"InstanceBank: anchors expected ({config.num_queries}, D), got {tuple(anchors.shape)}")
        self.config = config
        self.warp = warp
        self.anchor = nn.Parameter(anchors.clone().float())
        self.register_buffer("feature", torch.zeros(config.num_queries, embed_dim), persistent=False)

    def get(
        self,
        timestamp: torch.Tensor,
        ego_pose: torch.Tensor,
        is_first: torch.Tensor,
        memory: InstanceMemory | None,
    ) -> BankQueries:
        """Initial queries for the frame at timestamp (B,) with global ego_pose (B, 3); is_first (B,) resets slots."""
        b = timestamp.shape[0]
        cfg = self.config
        feature = self.feature.expand(b, -1, -1)  # (B, Q, C)
        anchor = self.anchor.expand(b, -1, -1)  # (B, Q, D)
        if memory is None:
            qt, c, d = cfg.num_temporal, feature.shape[-1], anchor.shape[-1]
            return BankQueries(
                feature=feature,
                anchor=anchor,
                temporal_feature=feature.new_zeros(b, qt, c),
                temporal_anchor=anchor.new_zeros(b, qt, d),
                temporal_confidence=feature.new_zeros(b, qt),
                temporal_track_id=torch.full((b, qt), -1, dtype=torch.long, device=feature.device),
                has_memory=torch.zeros(b, dtype=torch.bool, device=feature.device),
                dt=torch.full((b,), cfg.default_dt, dtype=feature.dtype, device=feature.device),
                next_track_id=torch.zeros(b, dtype=torch.long, device=feature.device),
            )
        if memory.feature.shape[0] != b or memory.feature.shape[1] != cfg.num_temporal:
            raise ValueError(
                f"InstanceBank.get: memory holds {tuple(memory.feature.shape[:2])} (B, Q_t) instances, expected "
                f"({b}, {cfg.num_temporal}); pass memory=None (or is_first) when the batch layout changes"
            )
        gap = (timestamp.double() - memory.timestamp.double()).to(feature.dtype)  # (B,)
        first = is_first.bool().to(feature.device)  # (B,)
        has = ~first & (gap > 0) & (gap <= cfg.max_gap)
        dt = torch.where(has, gap, torch.full_like(gap, cfg.default_dt))
        motion = relative_pose(memory.ego_pose.to(feature.dtype), ego_pose.to(feature.dtype))  # (B, 3)
        warped = self.warp(memory.anchor, motion, torch.where(has, gap, torch.zeros_like(gap)))
        keep = has[:, None] & (memory.confidence >= cfg.memory_threshold)  # (B, Q_t)
        return BankQueries(
            feature=feature,
            anchor=anchor,
            temporal_feature=memory.feature * keep[..., None],
            temporal_anchor=torch.where(keep[..., None], warped, torch.zeros_like(warped)),
            temporal_confidence=memory.confidence * keep,
            temporal_track_id=torch.where(keep, memory.track_id, torch.full_like(memory.track_id, -1)),
            has_memory=has,
            dt=dt,
            next_track_id=torch.where(first, torch.zeros_like(memory.next_track_id), memory.next_track_id),
            temporal_valid=keep,
        )

    def merge(
        self, feature: torch.Tensor, anchor: torch.Tensor, confidence: torch.Tensor, queries: BankQueries
    ) -> MergedInstances:
        """After the first layer: keep the top Q - Q_t current instances and append the remembered Q_t ones.

        Slots without memory keep all Q current instances (sorted by confidence), and so does each remembered slot
        below the memory threshold (BankQueries.temporal_mask). feature (B, Q, C), anchor (B, Q, D), confidence
        (B, Q).
        """
        q, qt = feature.shape[1], self.config.num_temporal
        order = top_k_indices(confidence.detach(), confidence.shape[1], dim=1)  # (B, Q) best first, ties by index
        feature, anchor = _gather(feature, order), _gather(anchor, order)  # (B, Q, C), (B, Q, D)
        keep = queries.temporal_mask  # (B, Q_t)
        new_ids = torch.full(feature.shape[:2], -1, dtype=torch.long, device=feature.device)
        tail = slice(q - qt, q)
        merged_feature = torch.cat(
            [feature[:, : q - qt], torch.where(keep[..., None], queries.temporal_feature, feature[:, tail])], 1
        )
        merged_anchor = torch.cat(
            [anchor[:, : q - qt], torch.where(keep[..., None], queries.temporal_anchor, anchor[:, tail])], 1
        )
        track_id = torch.cat([new_ids[:, : q - qt], torch.where(keep, queries.temporal_track_id, new_ids[:, tail])], 1)
        prior = torch.cat(
            [confidence.new_zeros(feature.shape[0], q - qt), queries.temporal_confidence * keep], 1
        ).detach()
        return MergedInstances(merged_feature, merged_anchor, track_id, prior)

    def assign_track_ids(
        self, track_id: torch.Tensor, confidence: torch.Tensor, next_track_id: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Give a new id to each instance (B, Q) without one whose confidence reaches track_threshold."""
        new = (track_id < 0) & (confidence.detach() >= self.config.track_threshold)  # (B, Q)
        rank = new.long().cumsum(1) - 1  # (B, Q)
        ids = torch.where(new, next_track_id[:, None] + rank, track_id)
        return ids, next_track_id + new.long().sum(1)

    def cache(
        self,
        feature: torch.Tensor,
        anchor: torch.Tensor,
        confidence: torch.Tensor,
        prior_confidence: torch.Tensor,
        track_id: torch.Tensor,
        next_track_id: torch.Tensor,
        timestamp: torch.Tensor,
        ego_pose: torch.Tensor,
    ) -> InstanceMemory:
        """The memory for the next frame: top Q_t of max(confidence, decay x prior confidence), all detached."""
        conf = torch.maximum(confidence.detach(), prior_confidence.detach() * self.config.confidence_decay)
        top = top_k_indices(conf, self.config.num_temporal, dim=1)  # (B, Q_t)
        return InstanceMemory(
            feature=_gather(feature.detach(), top),  # (B, Q_t, C)
            anchor=_gather(anchor.detach(), top),  # (B, Q_t, D)
            confidence=torch.gather(conf, 1, top),  # (B, Q_t)
            track_id=torch.gather(track_id, 1, top),  # (B, Q_t)
            timestamp=timestamp.detach().double(),
            ego_pose=ego_pose.detach(),
            next_track_id=next_track_id.detach(),
        )
