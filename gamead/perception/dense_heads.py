"""Dense auxiliary heads on the FPN maps, for a backbone trained from scratch.

A sparse detector trained only through the few pixels its key points sample learns slowly from a random backbone.
Two dense heads give every pixel a target:

- `DenseDepthHead`, SparseDrive's DenseDepthNet: a 1 x 1 conv per FPN level predicts log depth, scaled by
  focal / equal_focal, trained by `depth_loss` (L1 against the batch's depth map at each level's cell centres).
- `Aux2DHead`, the 2D auxiliary head of StreamPETR / Far3D: on one FPN level, a per-class heatmap of the detection
  targets' projected centres, their sub-cell offsets and log depths (`aux2d_loss`, CenterNet's Gaussian focal loss
  and L1). `lift_peaks` turns its heatmap peaks into 3D box anchors that can seed detection queries.

Both run in training; the 2D head also at inference when it seeds queries (config.camera.aux2d.seed_fraction).
"""

from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn.functional as F
from torch import nn

from gamead.config import Aux2DConfig, DepthConfig
from gamead.geometry import inverse_4x4, top_k_indices
from gamead.outputs import Aux2DOutput, ImageFeatures
from gamead.perception.instance_bank import AnchorIndex, boxes_to_anchor
from gamead.types import BoxIndex

_HEATMAP_BIAS = -math.log((1 - 0.1) / 0.1)  # CenterNet's 10 % prior on the heatmap logits
_MAX_LOG = 10.0  # log-depth logits are clamped here: exp stays finite whatever an untrained conv gives
_START_DEPTH = 15.0  # metres: the 2D head's depth before training
_NEAR = 0.5  # metres: centres closer to (or behind) a camera's plane are not targets of that camera


def _focal_scale(intrinsics: torch.Tensor, equal_focal: float) -> torch.Tensor:
    """(B, V, 1, 1) focal / equal_focal of each camera (intrinsics (B, V, 3, 3))."""
    return (intrinsics[..., 0, 0] / equal_focal)[..., None, None]


class DenseDepthHead(nn.Module):
    """Depth (B, V, H_l, W_l) in metres for each of the finest `cfg.num_levels` FPN levels."""

    def __init__(self, cfg: DepthConfig, embed_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        convs = [nn.Conv2d(embed_dim, 1, 1) for _ in range(cfg.num_levels)]
        self.layers = nn.ModuleList(convs)
        for conv in convs:  # start at a quarter of max_depth, not at exp(0) = 1 m: log depth moves ~lr a step
            if conv.bias is not None:  # nn.Conv2d's default: it has one
                nn.init.constant_(conv.bias, math.log(cfg.max_depth / 4))

    def forward(self, features: ImageFeatures, intrinsics: torch.Tensor) -> list[torch.Tensor]:
        scale = _focal_scale(intrinsics, self.cfg.equal_focal)
        out = []
        for conv, level in zip(self.layers, features.levels, strict=False):
            b, v = level.shape[:2]
            log = conv(level.flatten(0, 1)).clamp(max=_MAX_LOG)  # (B*V, 1, H_l, W_l)
            out.append(log.view(b, v, *log.shape[-2:]).exp() * scale)
        return out


def nearest_per_cell(depth: torch.Tensor, shape: tuple[int, int], stride: int, max_depth: float) -> torch.Tensor:
    """depth (B, V, H, W) -> (B, V, h, w): per `stride` x `stride` cell of an (h, w) map, the nearest valid depth
    (0 < depth <= max_depth) among its pixels, 0 where the cell has none. Dense rendered depth and sparse LiDAR
    points (most pixels 0) give targets alike: a cell is supervised wherever any of its pixels is known."""
    b, v, height, width = depth.shape
    known = torch.where((depth > 0) & (depth <= max_depth), depth, torch.full_like(depth, torch.inf))
    pad_h, pad_w = max(0, shape[0] * stride - height), max(0, shape[1] * stride - width)
    known = F.pad(known.flatten(0, 1)[:, None], (0, pad_w, 0, pad_h), value=torch.inf)
    nearest = -F.max_pool2d(-known, stride, stride)[:, 0, : shape[0], : shape[1]]  # (B*V, h, w)
    return torch.where(torch.isfinite(nearest), nearest, torch.zeros_like(nearest)).view(b, v, *shape)


def depth_loss(
    pred: list[torch.Tensor], depth: torch.Tensor, strides: tuple[int, ...], cfg: DepthConfig
) -> torch.Tensor:
    """Weighted L1 (metres) of each level's depth against `depth` (B, V, H, W), the nearest known depth of each cell
    (nearest_per_cell), per supervised cell, summed over the levels."""
    total = depth.new_zeros(())
    for level, stride in zip(pred, strides, strict=False):
        gt = nearest_per_cell(depth, (level.shape[-2], level.shape[-1]), stride, cfg.max_depth)
        valid = gt > 0
        error = (level - gt).abs() * valid
        total = total + error.sum() / valid.sum().clamp_min(1)
    return total * cfg.weight


# --- the 2D auxiliary head ----------------------------------------------------------------------------------------


class Aux2DHead(nn.Module):
    """A shared 3 x 3 conv, then 1 x 1 convs to the heatmap, offset and log depth of `cfg.level`'s FPN map."""

    def __init__(self, cfg: Aux2DConfig, embed_dim: int, num_classes: int, equal_focal: float = 100.0) -> None:
        super().__init__()
        self.cfg = cfg
        self.equal_focal = equal_focal
        self.trunk = nn.Sequential(nn.Conv2d(embed_dim, embed_dim, 3, padding=1), nn.ReLU(inplace=True))
        self.heatmap = nn.Conv2d(embed_dim, num_classes, 1)
        self.offset = nn.Conv2d(embed_dim, 2, 1)
        self.depth = nn.Conv2d(embed_dim, 1, 1)
        if self.heatmap.bias is not None:  # nn.Conv2d's default: it has one
            nn.init.constant_(self.heatmap.bias, _HEATMAP_BIAS)
        if self.depth.bias is not None:
            nn.init.constant_(self.depth.bias, math.log(_START_DEPTH))

    def forward(self, features: ImageFeatures, intrinsics: torch.Tensor) -> Aux2DOutput:
        level = features.levels[self.cfg.level]  # (B, V, C, h, w)
        b, v = level.shape[:2]
        x = self.trunk(level.flatten(0, 1))
        unflat = lambda t: t.view(b, v, *t.shape[1:])  # noqa: E731
        log_depth = unflat(self.depth(x))[:, :, 0].clamp(max=_MAX_LOG)
        log_depth = log_depth + _focal_scale(intrinsics, self.equal_focal).log()
        return Aux2DOutput(unflat(self.heatmap(x)), unflat(self.offset(x)), log_depth, features.strides[self.cfg.level])


@dataclasses.dataclass
class CentreTargets:
    """The detection targets as seen by each camera on the 2D head's grid.

    Attributes:
        heatmap: (B, V, K, h, w) Gaussian target in [0, 1], exactly 1 at each centre's cell.
        index: (M, 4) int64 (b, v, row, col) of the M (box, camera) pairs whose centre lies in the image.
        offset: (M, 2) the centre's position in its cell, x and y, cells from the cell centre ([-0.5, 0.5]).
        depth: (M,) its depth along the camera axis, metres.
    """

    heatmap: torch.Tensor
    index: torch.Tensor
    offset: torch.Tensor
    depth: torch.Tensor


def project(points: torch.Tensor, lidar2img: torch.Tensor) -> torch.Tensor:
    """Ego points (B, N, 3) through lidar2img (B, V, 4, 4) -> (B, V, N, 3): pixel u, v and depth z."""
    homo = torch.cat([points, torch.ones_like(points[..., :1])], -1)  # (B, N, 4)
    cam = torch.einsum("bvij,bnj->bvni", lidar2img, homo)[..., :3]  # (B, V, N, 3)
    z = cam[..., 2:3]
    return torch.cat([cam[..., :2] / z.clamp_min(1e-6), z], -1)


def centre_targets(
    anchor: torch.Tensor,
    label: torch.Tensor,
    mask: torch.Tensor,
    lidar2img: torch.Tensor,
    intrinsics: torch.Tensor,
    image_size: tuple[int, int],
    grid: tuple[int, int],
    stride: int,
    num_classes: int,
    cfg: Aux2DConfig,
) -> CentreTargets:
    """CentreTargets of GT anchors (B, N, 11) with labels (B, N) and mask (B, N) (DetectionTargets' fields).

    A box is a target of each camera its centre projects into (depth >= 0.5 m). Its Gaussian's sigma is
    cfg.sigma_scale times the smaller side of its projected extent in cells (focal x size / depth), at least
    cfg.min_sigma.
    """
    b, v = lidar2img.shape[:2]
    (height, width), (h, w) = image_size, grid
    uvz = project(anchor[..., : AnchorIndex.Z + 1], lidar2img)  # (B, V, N, 3)
    u, vv, z = uvz.unbind(-1)
    inside = mask[:, None] & (z >= _NEAR) & (u >= 0) & (u < width) & (vv >= 0) & (vv < height)  # (B, V, N)
    cu, cv = u / stride - 0.5, vv / stride - 0.5  # cell coordinates (cell i's centre at i)
    col, row = cu.round().clamp(0, w - 1), cv.round().clamp(0, h - 1)
    size = anchor[..., AnchorIndex.LOG_W : AnchorIndex.LOG_H + 1].exp()  # (B, N, 3) w, l, h
    extent = torch.minimum(size[..., :2].amax(-1), size[..., 2])[:, None]  # (B, 1, N) metres
    focal = intrinsics[..., 0, 0][..., None]  # (B, V, 1)
    sigma = (cfg.sigma_scale * focal * extent / z.clamp_min(_NEAR) / stride).clamp_min(cfg.min_sigma)  # (B, V, N)
    ys = torch.arange(h, device=anchor.device, dtype=anchor.dtype)
    xs = torch.arange(w, device=anchor.device, dtype=anchor.dtype)
    dist2 = (ys.view(1, 1, 1, h, 1) - row[..., None, None]) ** 2 + (xs.view(1, 1, 1, 1, w) - col[..., None, None]) ** 2
    gauss = torch.exp(-dist2 / (2 * sigma[..., None, None] ** 2)) * inside[..., None, None]  # (B, V, N, h, w)
    onehot = F.one_hot(label.clamp(0, num_classes - 1), num_classes).to(anchor.dtype)  # (B, N, K)
    per_class = gauss[:, :, :, None] * onehot[:, None, :, :, None, None]  # (B, V, N, K, h, w)
    heatmap = per_class.amax(2) if per_class.shape[2] else anchor.new_zeros(b, v, num_classes, h, w)
    bi, vi, ni = inside.nonzero(as_tuple=True)
    index = torch.stack([bi, vi, row[bi, vi, ni].long(), col[bi, vi, ni].long()], -1)  # (M, 4)
    offset = torch.stack([cu - col, cv - row], -1)[bi, vi, ni]  # (M, 2)
    return CentreTargets(heatmap.detach(), index, offset.detach(), z[bi, vi, ni].detach())


def gaussian_focal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """CenterNet's focal loss (alpha 2, beta 4) of heatmap logits against a Gaussian target, summed, divided by the
    number of peak cells (target == 1; at least 1)."""
    prob = logits.sigmoid().clamp(1e-4, 1 - 1e-4)
    peak = target >= 1.0
    pos = (1 - prob) ** 2 * prob.log() * peak
    neg = prob**2 * (1 - prob).log() * (1 - target) ** 4 * ~peak
    return -(pos.sum() + neg.sum()) / peak.sum().clamp_min(1)


def aux2d_loss(out: Aux2DOutput, targets: CentreTargets, cfg: Aux2DConfig) -> dict[str, torch.Tensor]:
    """The weighted heatmap, offset and log-depth terms (per target centre)."""
    num = max(1, targets.index.shape[0])
    b, v, r, c = targets.index.unbind(-1)
    offset = out.offset.permute(0, 1, 3, 4, 2)[b, v, r, c]  # (M, 2)
    log_depth = out.log_depth[b, v, r, c]  # (M,)
    return {
        "aux_heatmap": cfg.heatmap_weight * gaussian_focal_loss(out.heatmap, targets.heatmap),
        "aux_offset": cfg.offset_weight * (offset - targets.offset).abs().sum() / num,
        "aux_depth": cfg.depth_weight * (log_depth - targets.depth.clamp_min(_NEAR).log()).abs().sum() / num,
    }


# --- seeding detection queries ------------------------------------------------------------------------------------


@torch.no_grad()
def distinct_seeds(anchor: torch.Tensor, radius: float) -> torch.Tensor:
    """(B, S) bool: which seed anchors (B, S, D), strongest first (lift_peaks' order), to keep when a seed within
    `radius` metres (BEV centre distance) of a stronger kept one is dropped; greedy, as non-maximum suppression."""
    xy = anchor[..., :2].float()
    close = torch.cdist(xy, xy) < radius  # (B, S, S)
    keep = torch.ones(xy.shape[:2], dtype=torch.bool, device=anchor.device)
    for i in range(1, xy.shape[1]):
        keep[:, i] = ~(close[:, i, :i] & keep[:, :i]).any(-1)
    return keep


@torch.no_grad()
def lift_peaks(
    out: Aux2DOutput, lidar2img: torch.Tensor, num: int, box_size: tuple[float, float, float]
) -> torch.Tensor:
    """The `num` strongest heatmap peaks of each frame (3 x 3 local maxima of the class-max score over all cameras),
    lifted to box anchors (B, num, 11): the centre back-projected at its predicted depth, size `box_size`
    (length, width, height), yaw 0, velocity 0."""
    score = out.heatmap.sigmoid().amax(2)  # (B, V, h, w)
    b, v, h, w = score.shape
    flat = score.flatten(0, 1)[:, None]
    peaks = flat * (flat == F.max_pool2d(flat, 3, stride=1, padding=1))
    top = top_k_indices(peaks.view(b, -1), min(num, v * h * w), dim=1)  # (B, S) over V*h*w
    cam, cell = top // (h * w), top % (h * w)
    row, col = cell // w, cell % w
    bi = torch.arange(b, device=top.device)[:, None].expand_as(top)
    off = out.offset[bi, cam, :, row, col]  # (B, S, 2)
    z = out.log_depth[bi, cam, row, col].exp()  # (B, S)
    u = (col + 0.5 + off[..., 0]) * out.stride
    vv = (row + 0.5 + off[..., 1]) * out.stride
    pixel = torch.stack([u * z, vv * z, z, torch.ones_like(z)], -1)  # (B, S, 4)
    inverse = inverse_4x4(lidar2img.double()).to(pixel.dtype)[bi, cam]  # (B, S, 4, 4)
    centre = (inverse @ pixel[..., None])[..., :3, 0]  # (B, S, 3)
    boxes = centre.new_zeros(*centre.shape[:2], len(BoxIndex))
    boxes[..., BoxIndex.X : BoxIndex.Z + 1] = centre
    boxes[..., BoxIndex.LENGTH : BoxIndex.HEIGHT + 1] = centre.new_tensor(box_size)
    anchors = boxes_to_anchor(boxes)
    if anchors.shape[1] < num:  # fewer cells than seeds: repeat the strongest
        anchors = anchors[:, torch.arange(num, device=anchors.device) % anchors.shape[1]]
    return anchors
