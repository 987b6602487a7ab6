"""Deformable feature aggregation, pure PyTorch (Sparse4D's, without its CUDA op).

Each instance owns a set of 3D key points (boxes: 7 fixed points at the centre and +-0.45 x size along each box axis,
plus learned offsets, rotated by the yaw and moved to the centre; polylines: learned offsets around every point, lifted
to a few heights). The points are projected into every camera with lidar2img and normalised by the image size.
Weights come from Linear(instance feature + anchor embedding + camera embedding) and are soft-maxed jointly over
cameras x levels x points within each channel group. Features are sampled bilinearly (grid_sample's convention: zero
padding, align_corners=False); points behind a camera or outside (0, 1) contribute nothing.

The fast path (`sample_multiview`) gathers the 4 bilinear neighbours of every point from channels-last tables of
pixel rows built once per frame (`FeatureTable`: the FPN map itself where it is stored channels-last, else one copy
of the levels grouped by channel group) and sums them with F.embedding_bag, weighted by attention weight x bilinear
coefficient: the same arithmetic as grid_sample (checked against it and against an explicit loop in the tests)
without materialising a (B, V, C, Q, P) tensor per level. One row index per table serves every group (int32 where
the table fits, int64 beyond), and `max_elements` bounds memory by chunking the queries.
`sample_per_camera` (one grid_sample per camera and level) is the naive baseline of bench/deformable_speed.py.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from gamead.perception.instance_bank import AnchorIndex, anchor_size

INT32_MAX = 2**31 - 1
_BEHIND_EPS = 1e-5
_OUTSIDE = -1.0  # normalised coordinate of a point that must sample nothing (grid -3: zero padding)


@dataclasses.dataclass(frozen=True)
class DeformableConfig:
    """Deformable aggregation over cameras x levels x key points.

    Attributes:
        embed_dim: instance feature channels C (= FPN channels).
        num_groups: channel groups G, each with its own softmax over cameras x levels x points.
        num_levels: FPN levels sampled.
        num_cameras: cameras V (needed only without the camera embedding, which makes weights per camera slot).
        num_points: key points P per instance (from the key-point generator).
        camera_embed: add an embedding of each camera's projection matrix before the weight layer (Sparse4D).
        dropout: dropout on the output projection.
        max_elements: largest number of gathered entries of one table segment (B * Q * k * V * L_s * P * 4, k = G
            for a level used in place while gradients flow, else 1) built at once; bigger inputs are processed in
            chunks of queries (bounds the transient memory; a chunk's backward makes a whole table gradient of its
            own, so chunking raises the peak of training).
        recompute: rebuild the gather in the backward pass instead of keeping it (see sample_multiview); for
            large training batches, the map head above all.
    """

    embed_dim: int = 256
    num_groups: int = 8
    num_levels: int = 4
    num_cameras: int = 6
    num_points: int = 13
    camera_embed: bool = True
    dropout: float = 0.0
    max_elements: int = INT32_MAX
    recompute: bool = False

    def __post_init__(self) -> None:
        if self.embed_dim % self.num_groups:
            raise ValueError(
                f"DeformableConfig: embed_dim {self.embed_dim} must be divisible by num_groups {self.num_groups}"
            )
        if min(self.num_levels, self.num_points, self.num_cameras, self.max_elements) < 1:
            raise ValueError("DeformableConfig: num_levels, num_points, num_cameras and max_elements must be >= 1")


@dataclasses.dataclass(frozen=True)
class BoxKeyPointsConfig:
    """Key points of a box anchor.

    Attributes:
        embed_dim: instance feature channels C.
        fixed_scale: the 6 fixed non-centre points sit at +-fixed_scale x size along each box axis.
        num_learned: learned points, each offset by (sigmoid(Linear(feature)) - 0.5) x size in the box frame.
    """

    embed_dim: int = 256
    fixed_scale: float = 0.45
    num_learned: int = 6

    @property
    def num_points(self) -> int:
        return 7 + self.num_learned


class BoxKeyPoints(nn.Module):
    """Anchors (B, Q, 11) + features (B, Q, C) -> key points (B, Q, P, 3) in the ego frame, P = 7 + num_learned."""

    fixed: torch.Tensor  # buffer (7, 3), the fixed points' box-frame offsets (not saved)

    def __init__(self, config: BoxKeyPointsConfig) -> None:
        super().__init__()
        self.config = config
        s = config.fixed_scale
        fixed = [[0, 0, 0], [s, 0, 0], [-s, 0, 0], [0, s, 0], [0, -s, 0], [0, 0, s], [0, 0, -s]]
        self.register_buffer("fixed", torch.tensor(fixed, dtype=torch.float32), persistent=False)  # (7, 3)
        self.learned = nn.Linear(config.embed_dim, config.num_learned * 3) if config.num_learned else None

    def forward(self, anchor: torch.Tensor, feature: torch.Tensor) -> torch.Tensor:
        size = anchor_size(anchor)[:, :, None]  # (B, Q, 1, 3)
        local = self.fixed.expand(*anchor.shape[:2], -1, -1) * size  # (B, Q, 7, 3)
        if self.learned is not None:
            offsets = self.learned(feature).unflatten(-1, (self.config.num_learned, 3))  # (B, Q, P_l, 3)
            local = torch.cat([local, (offsets.sigmoid() - 0.5) * size], 2)  # (B, Q, P, 3)
        sin = anchor[..., AnchorIndex.SIN_YAW, None]  # (B, Q, 1)
        cos = anchor[..., AnchorIndex.COS_YAW, None]
        norm = torch.sqrt(sin.square() + cos.square()).clamp_min(1e-6)
        sin, cos = sin / norm, cos / norm
        x = cos * local[..., 0] - sin * local[..., 1]
        y = sin * local[..., 0] + cos * local[..., 1]
        rotated = torch.stack([x, y, local[..., 2]], -1)  # (B, Q, P, 3)
        return rotated + anchor[:, :, None, AnchorIndex.X : AnchorIndex.Z + 1]


@dataclasses.dataclass(frozen=True)
class PolylineKeyPointsConfig:
    """Key points of a polyline anchor (online map head).

    Attributes:
        embed_dim: instance feature channels C.
        num_points: polyline points L.
        num_learned: learned BEV offsets per polyline point (metres, tanh-bounded by max_offset).
        max_offset: largest learned offset in metres.
        heights: z values (ego frame, metres) at which every BEV point is sampled.
    """

    embed_dim: int = 256
    num_points: int = 20
    num_learned: int = 3
    max_offset: float = 2.0
    heights: tuple[float, ...] = (-1.0, -0.5, 0.0, 0.5, 1.0)

    @property
    def num_keypoints(self) -> int:
        return self.num_points * self.num_learned * len(self.heights)


class PolylineKeyPoints(nn.Module):
    """Polylines (B, Q, L * 2) + features (B, Q, C) -> key points (B, Q, L * num_learned * len(heights), 3)."""

    heights: torch.Tensor  # buffer (Z,), the sampling heights (not saved)

    def __init__(self, config: PolylineKeyPointsConfig) -> None:
        super().__init__()
        self.config = config
        self.learned = nn.Linear(config.embed_dim, config.num_points * config.num_learned * 2)
        self.register_buffer("heights", torch.tensor(config.heights, dtype=torch.float32), persistent=False)

    def forward(self, anchor: torch.Tensor, feature: torch.Tensor) -> torch.Tensor:
        cfg = self.config
        b, q = anchor.shape[:2]
        points = anchor.reshape(b, q, cfg.num_points, 1, 2)  # (B, Q, L, 1, 2)
        offsets = self.learned(feature).view(b, q, cfg.num_points, cfg.num_learned, 2)  # (B, Q, L, n, 2)
        bev = (points + cfg.max_offset * offsets.tanh()).flatten(2, 3)  # (B, Q, L*n, 2)
        z = self.heights.view(1, 1, 1, -1, 1).expand(b, q, bev.shape[2], -1, 1)  # (B, Q, L*n, Z, 1)
        bev = bev[:, :, :, None].expand(-1, -1, -1, len(cfg.heights), -1)  # (B, Q, L*n, Z, 2)
        return torch.cat([bev, z], -1).flatten(2, 3)  # (B, Q, P, 3)


def project_points(
    points: torch.Tensor, lidar2img: torch.Tensor, image_size: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project ego-frame points (B, Q, P, 3) into every camera.

    Args:
        points: (B, Q, P, 3) metres, canonical ego frame.
        lidar2img: (B, V, 4, 4) ego-to-pixel projections of the input image resolution.
        image_size: (H, W) of the input images in pixels.

    Returns:
        uv: (B, V, Q, P, 2) pixel position / (W, H), in (0, 1) inside the image; invalid points are set to -1.
        valid: (B, V, Q, P) bool, in front of the camera and strictly inside the image.
    """
    h, w = image_size
    homo = torch.cat([points, torch.ones_like(points[..., :1])], -1)  # (B, Q, P, 4)
    cam = torch.einsum("bvij,bqpj->bvqpi", lidar2img, homo)  # (B, V, Q, P, 4)
    depth = cam[..., 2]
    uv = cam[..., :2] / depth.clamp_min(_BEHIND_EPS)[..., None]
    uv = uv / uv.new_tensor([w, h])
    valid = (depth > _BEHIND_EPS) & (uv > 0).all(-1) & (uv < 1).all(-1)
    uv = torch.where(valid[..., None], uv, torch.full_like(uv, _OUTSIDE))
    return uv, valid


@dataclasses.dataclass
class FeatureTable:
    """Multi-camera, multi-level features as channels-last tables of pixel rows, built once per frame.

    Every layer of every head samples the same frame, so the rows are made once. A level whose (B, V, C, H, W) map is
    stored channels-last (the FPN's output when the backbone runs channels_last, see gamead/device.py) is used as it
    is: its rows are a view, nothing is copied, and the gather reads each channel group as rows of the (N * G, C / G)
    view. Consecutive other levels are copied once into one table, group-major, (G, N, C / G), so that the gather of
    group g reads one contiguous (N, C / G) table with indices shared by every group and levels.

    Attributes:
        segments: the row tables, each (G_s, N_s, C / G_s) for a run of consecutive levels; rows in level, batch,
            camera, row, column order. G_s = 1 for a level used in place (a segment of its own).
        spans: (first level, end level) of each segment.
        offsets: first row of each level within its segment.
        batch: B.  cameras: V.  channels: C.
        shapes: (H_l, W_l) of each level.
        levels: the (B, V, C, H_l, W_l) maps themselves (references, nothing copied): an exported graph samples them
            with GridSample (`sample_multiview`).
    """

    segments: tuple[torch.Tensor, ...]
    spans: tuple[tuple[int, int], ...]
    offsets: tuple[int, ...]
    batch: int
    cameras: int
    channels: int
    shapes: tuple[tuple[int, int], ...]
    levels: tuple[torch.Tensor, ...] = ()

    @classmethod
    def from_levels(cls, levels: Sequence[torch.Tensor], groups: int = 1) -> FeatureTable:
        """levels: per level (B, V, C, H_l, W_l), finest first; `groups` G divides C and sets the copied tables'
        groups (the aggregation's num_groups: weights with G' groups need G' to be a multiple of G, and G' = G reads
        the least memory). Levels stored channels-last are not copied and have one group whatever `groups` is."""
        if not levels or any(lvl.ndim != 5 for lvl in levels):
            raise ValueError("FeatureTable.from_levels: expected a non-empty list of (B, V, C, H, W) feature maps")
        b, v, c = levels[0].shape[:3]
        if any(tuple(lvl.shape[:3]) != (b, v, c) for lvl in levels):
            got = [tuple(x.shape) for x in levels]
            raise ValueError(f"FeatureTable.from_levels: levels differ in (B, V, C): {got}")
        if groups < 1 or c % groups:
            raise ValueError(f"FeatureTable.from_levels: groups {groups} must be >= 1 and divide the channels {c}")
        nhwc = [lvl.permute(0, 1, 3, 4, 2) for lvl in levels]  # (B, V, H, W, C) views
        in_place = [x.is_contiguous() for x in nhwc]  # stored channels-last
        segments, spans, offsets = [], [], []
        first = 0
        while first < len(levels):
            end = first + 1
            if in_place[first]:
                segments.append(nhwc[first].view(1, -1, c))  # (1, N, C), a view
                offsets.append(0)
            else:
                while end < len(levels) and not in_place[end]:
                    end += 1
                rows, starts = _copy_rows(levels[first:end], groups)
                segments.append(rows)
                offsets += starts
            spans.append((first, end))
            first = end
        shapes = tuple((int(lvl.shape[-2]), int(lvl.shape[-1])) for lvl in levels)
        return cls(tuple(segments), tuple(spans), tuple(offsets), b, v, c, shapes, tuple(levels))

    @property
    def num_levels(self) -> int:
        return len(self.shapes)

    @property
    def groups(self) -> tuple[int, ...]:
        """G_s of each segment."""
        return tuple(t.shape[0] for t in self.segments)


def _copy_rows(levels: Sequence[torch.Tensor], groups: int) -> tuple[torch.Tensor, list[int]]:
    """Levels (B, V, C, H_l, W_l) -> (one group-major table (G, N, C / G), each level's first row in it)."""
    c = levels[0].shape[2]
    sizes = [lvl.shape[0] * lvl.shape[1] * lvl.shape[-2] * lvl.shape[-1] for lvl in levels]
    offsets = [sum(sizes[:i]) for i in range(len(levels))]
    grouped = [lvl.unflatten(2, (groups, c // groups)).permute(2, 0, 1, 4, 5, 3) for lvl in levels]  # views
    if torch.is_grad_enabled() and any(lvl.requires_grad for lvl in levels):
        # per-level copies and one concatenation: its backward slices the gradient once (copies into a buffer
        # would clone the whole gradient once per level)
        return torch.cat([x.reshape(groups, -1, c // groups) for x in grouped], 1), offsets  # (G, N, C/G)
    rows = levels[0].new_empty(groups, sum(sizes), c // groups)  # inference: each level straight into its slice
    for x, start, size in zip(grouped, offsets, sizes):
        rows[:, start : start + size].view(x.shape).copy_(x)  # (G, B, V, H_l, W_l, C/G)
    return rows, offsets


def sample_multiview(
    table: FeatureTable,
    uv: torch.Tensor,
    weights: torch.Tensor,
    max_elements: int = DeformableConfig.max_elements,
    recompute: bool = False,
) -> torch.Tensor:
    """Weighted bilinear sampling of multi-camera, multi-level features (the fast path).

    Bilinear interpolation with zero padding and align_corners=False (grid_sample's convention), written as one
    weighted sum of gathered pixel rows per (batch, query, group): per table segment and group, F.embedding_bag over
    the 4 neighbours of every projected point in every camera and level of the segment, each weighted by attention
    weight x bilinear coefficient. A segment's (B, Q, V, L_s, P, 4) row index is shared by its groups; it is int32
    when the segment's rows fit, else int64. `max_elements` bounds the entries gathered at once (per segment) by
    chunking the queries.

    Args:
        table: the frame's FeatureTable (C channels, G_s groups per segment).
        uv: (B, V, Q, P, 2) normalised image coordinates (see project_points).
        weights: (B, V, Q, L, P, G), already zero for invalid points; G a multiple of every segment's groups
            (G = G_s gathers each row index once per group; G_s = 1 once per group into a G-times longer index).
        max_elements: largest number of gathered (row, weight) entries of one segment built at once.
        recompute: while gradients are recorded, keep only uv and weights for the backward pass and rebuild the
            gather index there (activation checkpointing per chunk), as the CUDA op of the reference saves only
            its sampling locations and weights.

    Returns:
        (B, Q, C): sum over cameras, levels and points of weight x bilinear sample, per channel group.
    """
    if torch.onnx.is_in_onnx_export() and table.levels:
        return sample_grid(table.levels, uv, weights)
    b, v, q, p = uv.shape[:4]
    g = weights.shape[-1]
    if any(g % groups for groups in table.groups):
        raise ValueError(
            f"sample_multiview: weights have {g} groups, not a multiple of the table's {table.groups} per segment "
            f"(FeatureTable.from_levels(levels, groups=...))"
        )
    per_query = max(  # the largest index's entries per query (k = G / G_s times longer while gradients flow)
        b * v * (end - first) * p * 4 * (g // segment.shape[0] if _gathers_subgroups_at_once(segment, weights) else 1)
        for segment, (first, end) in zip(table.segments, table.spans)
    )
    chunk = max(1, max_elements // max(1, per_query))

    def run(uv_part: torch.Tensor, weights_part: torch.Tensor) -> torch.Tensor:
        if recompute and torch.is_grad_enabled():
            return checkpoint(_sample_rows, table, uv_part, weights_part, *table.segments, use_reentrant=False)
        return _sample_chunk(table, uv_part, weights_part)

    if q <= chunk:
        return run(uv, weights)
    return torch.cat([run(uv[:, :, i : i + chunk], weights[:, :, i : i + chunk]) for i in range(0, q, chunk)], 1)


def _sample_rows(table: FeatureTable, uv: torch.Tensor, weights: torch.Tensor, *segments: torch.Tensor) -> torch.Tensor:
    """_sample_chunk with the table's segments as explicit tensor arguments (what checkpoint tracks)."""
    return _sample_chunk(dataclasses.replace(table, segments=segments), uv, weights)


def _bilinear_taps(
    uv: torch.Tensor, shape: tuple[int, int], first_row: int, cameras: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """uv (B, Q, V, P, 2) -> rows (cameras' dtype) and coefficients (B, Q, V, P, 4) of the 4 neighbours; outside
    pixels weigh 0."""
    h, w = shape
    x = uv[..., 0] * w - 0.5  # pixel centres at integer + 0.5 (align_corners=False)
    y = uv[..., 1] * h - 0.5
    x0, y0 = x.floor(), y.floor()
    fx, fy = x - x0, y - y0
    xs = torch.stack([x0, x0 + 1, x0, x0 + 1], -1)  # (B, Q, V, P, 4)
    ys = torch.stack([y0, y0, y0 + 1, y0 + 1], -1)
    coef = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], -1)
    inside = (xs >= 0) & (xs <= w - 1) & (ys >= 0) & (ys <= h - 1)
    ys = ys.clamp(0, h - 1).to(cameras.dtype)
    xs = xs.clamp(0, w - 1).to(cameras.dtype)
    rows = first_row + (cameras * h + ys) * w + xs
    return rows, coef * inside.to(coef.dtype)


def _gathers_subgroups_at_once(segment: torch.Tensor, weights: torch.Tensor) -> bool:
    """Whether a segment's k weight groups per table group are gathered in one call (a k-times longer index) rather
    than one call each: while gradients flow, so that the segment's gradient is made once."""
    return torch.is_grad_enabled() and (segment.requires_grad or weights.requires_grad)


def _sample_chunk(table: FeatureTable, uv: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """The gather for one chunk of queries, segment by segment (so only one segment's index exists at a time): per
    table group, embedding_bag over the segment's shared row index. Every large tensor is built directly in the
    (B, Q, [k,] V, L_s, P, 4) layout embedding_bag reads, so none is permuted (copied) afterwards.

    k = G / G_s weight groups share a table group (1 for a table grouped like the weights, G for a level used in
    place); they read it as rows of its (N_s * k, C / G) view. While gradients flow, the k of them are gathered in one
    call over a k-times longer index, so that the table's gradient is made once; otherwise (inference) one call per
    weight group, each with an index the size of one, so the transient memory does not grow with k."""
    b, v, q = uv.shape[:3]
    g = weights.shape[-1]
    width = table.channels // g
    uv = uv.permute(0, 2, 1, 3, 4)  # (B, Q, V, P, 2)
    group_weights = weights.permute(0, 2, 5, 1, 3, 4)  # (B, Q, G, V, L, P), a view
    out: torch.Tensor | None = None
    for segment, (first, end) in zip(table.segments, table.spans):
        gt = segment.shape[0]
        k = g // gt
        n = segment.shape[1] * k  # rows of one table group seen as (N_s * k, C/G)
        dtype = torch.int32 if n <= INT32_MAX else torch.int64
        cameras = torch.arange(b * v, device=uv.device, dtype=dtype).view(b, 1, v, 1, 1)  # flat (batch, camera)
        taps = [_bilinear_taps(uv, table.shapes[lvl], table.offsets[lvl], cameras) for lvl in range(first, end)]
        rows = torch.stack([r for r, _ in taps], 3)  # (B, Q, V, L_s, P, 4)
        coef = torch.stack([c for _, c in taps], 3)  # (B, Q, V, L_s, P, 4)
        del taps
        segment_weights = group_weights[:, :, :, :, first:end]  # (B, Q, G, V, L_s, P)
        if k > 1 and _gathers_subgroups_at_once(segment, weights):
            # row r of sub-group j in the (N_s*k, C/G) view is r * k + j: every j in one index
            sub = torch.arange(k, device=uv.device, dtype=dtype).view(1, 1, k, 1, 1, 1, 1)
            all_rows, all_coef = rows[:, :, None] * k + sub, coef[:, :, None]  # (B, Q, k, V, L_s, P, 4)
            subgroups: list[int | None] = [None]
        else:  # inference: one index per sub-group, made when it is gathered
            subgroups = list(range(k))
        parts = []
        for t, group_rows in enumerate(segment.unbind(0)):  # (N_s, C/G_s) each; unbind's backward stacks once
            w_t = segment_weights[:, :, t * k : (t + 1) * k]  # (B, Q, k, V, L_s, P)
            for j in subgroups:
                if j is None:
                    index, per_tap = all_rows, all_coef * w_t[..., None]  # (B, Q, k, V, L_s, P, 4)
                else:
                    index, per_tap = rows * k + j if k > 1 else rows, coef * w_t[:, :, j, ..., None]
                bags = b * q * (k if j is None else 1)
                sampled = F.embedding_bag(
                    index.reshape(bags, -1),
                    group_rows.reshape(n, width),
                    per_sample_weights=per_tap.to(group_rows.dtype).reshape(bags, -1),  # bf16 table: one dtype
                    mode="sum",
                )  # (bags, C/G)
                parts.append(sampled.view(b, q, -1))  # (B, Q, C/G or k * C/G)
        segment_out = parts[0] if len(parts) == 1 else torch.cat(parts, -1)  # (B, Q, C)
        out = segment_out if out is None else out + segment_out
    if out is None:
        raise ValueError("_sample_chunk: the feature table has no segments")
    return out


def sample_per_camera(levels: Sequence[torch.Tensor], uv: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """The naive path: one grid_sample per camera and level, same result as sample_multiview (benchmark baseline)."""
    b, v, q, p = uv.shape[:4]
    c, g = levels[0].shape[2], weights.shape[-1]
    out = uv.new_zeros(b, q, g, c // g)
    for cam in range(v):
        grid = 2.0 * uv[:, cam] - 1.0  # (B, Q, P, 2)
        for lvl, feat in enumerate(levels):
            sampled = F.grid_sample(feat[:, cam], grid, padding_mode="zeros", align_corners=False)  # (B, C, Q, P)
            sampled = sampled.view(b, g, c // g, q, p)  # (B, G, C/G, Q, P)
            out = out + torch.einsum("bgcqp,bqpg->bqgc", sampled, weights[:, cam, :, lvl])  # (B, Q, G, C/G)
    return out.flatten(2)  # (B, Q, C)


def sample_grid(levels: Sequence[torch.Tensor], uv: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """The same sum as sample_multiview with one grid_sample per level over every camera at once, weighted by a
    product and a sum: the form an exported graph takes (ONNX's GridSample is one kernel, while the row gather
    becomes a Gather and a Mul over every tap, which onnxruntime runs slower than PyTorch's embedding_bag).

    levels: per level (B, V, C, H_l, W_l); uv (B, V, Q, P, 2); weights (B, V, Q, L, P, G) -> (B, Q, C)."""
    b, v, q, p = uv.shape[:4]
    c, g = levels[0].shape[2], weights.shape[-1]
    grid = (2.0 * uv - 1.0).flatten(0, 1)  # (B*V, Q, P, 2)
    out: torch.Tensor | None = None
    for lvl, feat in enumerate(levels):
        sampled = F.grid_sample(feat.flatten(0, 1), grid, padding_mode="zeros", align_corners=False)  # (B*V, C, Q, P)
        sampled = sampled.view(b, v, g, c // g, q, p)  # (B, V, G, C/G, Q, P)
        w = weights[:, :, :, lvl].permute(0, 1, 4, 2, 3)[:, :, :, None]  # (B, V, G, 1, Q, P)
        part = (sampled * w).sum((1, 5))  # (B, G, C/G, Q)
        out = part if out is None else out + part
    if out is None:
        raise ValueError("sample_grid: expected at least one feature level")
    return out.permute(0, 3, 1, 2).flatten(2)  # (B, Q, C)


def camera_parameters(lidar2img: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
    """(B, V, 4, 4) projections -> (B, V, 12): the top 3x4 block with the pixel rows divided by (W, H).

    Dividing by the image size makes the embedding independent of the input resolution.
    """
    h, w = image_size
    scale = lidar2img.new_tensor([1.0 / w, 1.0 / h, 1.0])[:, None]  # (3, 1)
    return (lidar2img[..., :3, :] * scale).flatten(-2)  # (B, V, 12)


class DeformableAggregation(nn.Module):
    """Instance features (B, Q, C) + key points (B, Q, P, 3) + multi-view features -> aggregated features (B, Q, C)."""

    def __init__(self, config: DeformableConfig) -> None:
        super().__init__()
        self.config = config
        c, g = config.embed_dim, config.num_groups
        per_camera = config.num_levels * config.num_points * g
        self.camera_encoder: nn.Sequential | None
        if config.camera_embed:
            self.camera_encoder = nn.Sequential(
                nn.Linear(12, c), nn.ReLU(inplace=True), nn.Linear(c, c), nn.ReLU(inplace=True), nn.LayerNorm(c)
            )
            self.weights_fc = nn.Linear(c, per_camera)
        else:
            self.camera_encoder = None
            self.weights_fc = nn.Linear(c, config.num_cameras * per_camera)
        self.output_proj = nn.Linear(c, c)
        self.dropout = nn.Dropout(config.dropout)
        nn.init.normal_(self.weights_fc.weight, std=0.01)  # near-uniform weights at the start
        nn.init.zeros_(self.weights_fc.bias)

    def forward(
        self,
        instance_feature: torch.Tensor,
        anchor_embed: torch.Tensor,
        key_points: torch.Tensor,
        features: FeatureTable,
        lidar2img: torch.Tensor,
        image_size: tuple[int, int],
    ) -> torch.Tensor:
        """See the module docstring; features = FeatureTable.from_levels(levels), lidar2img (B, V, 4, 4), (H, W)."""
        self._check(instance_feature, key_points, features, lidar2img)
        uv, valid = project_points(key_points, lidar2img, image_size)
        weights = self.attention_weights(instance_feature + anchor_embed, lidar2img, image_size)
        weights = weights * valid[:, :, :, None, :, None].to(weights.dtype)  # (B, V, Q, L, P, G)
        out = sample_multiview(features, uv, weights, self.config.max_elements, self.config.recompute)
        return self.dropout(self.output_proj(out))

    def attention_weights(
        self, feature: torch.Tensor, lidar2img: torch.Tensor, image_size: tuple[int, int]
    ) -> torch.Tensor:
        """(B, Q, C) -> (B, V, Q, L, P, G), soft-maxed over V x L x P per group."""
        cfg = self.config
        b, q = feature.shape[:2]
        v = lidar2img.shape[1]
        if self.camera_encoder is not None:
            cam = self.camera_encoder(camera_parameters(lidar2img, image_size))  # (B, V, C)
            logits = self.weights_fc(feature[:, None] + cam[:, :, None])  # (B, V, Q, L*P*G)
            logits = logits.view(b, v, q, cfg.num_levels, cfg.num_points, cfg.num_groups)  # (B, V, Q, L, P, G)
        else:
            logits = self.weights_fc(feature).view(
                b, q, v, cfg.num_levels, cfg.num_points, cfg.num_groups
            )  # (B,Q,V,L,P,G)
            logits = logits.permute(0, 2, 1, 3, 4, 5)  # (B, V, Q, L, P, G)
        joint = logits.permute(0, 2, 5, 1, 3, 4).flatten(3)  # (B, Q, G, V*L*P)
        weights = joint.softmax(-1).view(b, q, cfg.num_groups, v, cfg.num_levels, cfg.num_points)  # (B, Q, G, V, L, P)
        return weights.permute(0, 3, 1, 4, 5, 2)  # (B, V, Q, L, P, G)

    def _check(
        self,
        instance_feature: torch.Tensor,
        key_points: torch.Tensor,
        features: FeatureTable,
        lidar2img: torch.Tensor,
    ) -> None:
        cfg = self.config
        if features.num_levels != cfg.num_levels:
            raise ValueError(
                f"DeformableAggregation: expected {cfg.num_levels} feature levels, got {features.num_levels}"
            )
        if key_points.shape[2] != cfg.num_points or key_points.shape[-1] != 3:
            raise ValueError(
                f"DeformableAggregation: key_points expected (B, Q, {cfg.num_points}, 3), got {tuple(key_points.shape)}"
            )
        if lidar2img.shape[-2:] != (4, 4) or tuple(lidar2img.shape[:2]) != (features.batch, features.cameras):
            raise ValueError(
                f"DeformableAggregation: lidar2img expected (B={features.batch}, V={features.cameras}, 4, 4), "
                f"got {tuple(lidar2img.shape)}"
            )
        if self.camera_encoder is None and lidar2img.shape[1] != cfg.num_cameras:
            raise ValueError(f"DeformableAggregation: expected {cfg.num_cameras} cameras, got {lidar2img.shape[1]}")
        if features.channels != instance_feature.shape[-1]:
            raise ValueError(
                f"DeformableAggregation: feature channels {features.channels} != embed_dim {instance_feature.shape[-1]}"
            )
