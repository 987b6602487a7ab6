"""Box anchors and the temporal instance bank of the Sparse4D-style heads (REFERENCE section 1, "Detection head").

Anchor layout: the 11-number box of `AnchorIndex`, in the canonical ego frame (x forward, y left, z up). Lengths are
stored as logarithms; length is along the heading (box x axis), width across it (box y axis), as in
`gamead.types.BoxIndex`.
"""

from __future__ import annotations

import enum

import torch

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
