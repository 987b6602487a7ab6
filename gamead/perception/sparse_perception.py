"""Camera mode: images in, planner tokens out (SparseDrive's image side, the paper's RTA).

`SparsePerception` is the camera-mode encoder: ResNet + FPN (backbone.py) -> one FeatureTable per frame -> the sparse
detection head and the sparse online-map head stepped layer by layer, with RTA after each map layer gating the same
detection layer (topology_anchoring.run_anchored_heads) -> the `ObjectTokens` the motion
planner also gets from the object encoder in object mode:

- agent tokens = Linear(detection instance feature + anchor embedding) of the (top-k most confident) detection
  queries, with their decoded centre, yaw, velocity, size (detached: geometry seeds the planner, gradients reach the
  detection features only), argmax class, track id and confidence = max class probability (SparseDrive's);
- map tokens = Linear(map instance feature + anchor embedding), centred at each polyline's mean point;
- the ego feature = Linear(mean over the front camera's stride-32 FPN map), SparseDrive's ego
  feature, added to the planner's ego token.

The encoder contract of gamead/model.py: `tokens, perception, memory = encoder(batch, memory)`, where the memory holds
both heads' instance banks (explicit, detached, reset per slot by `batch.is_first`). Two-stage training (as
SparseDrive trains): stage 1 builds the model without a planner and the encoder with `planner_tokens=False`
(perception losses only); stage 2 builds the whole model and is initialised from a stage-1 checkpoint
(gamead/checkpoint.py `initialise_weights`), with the backbone on a lower learning rate (`parameter_groups`).

Settings: `gamead.config.CameraConfig`, one config per component (backbone, decoder, detection, map) that each
component takes as it is, with C = `CameraConfig.embed_dim`; RTA's is `ModulesConfig.rta`. The dense auxiliary heads
(dense_heads.py: SparseDrive's depth branch, a 2D centre head that can also seed detection queries) are
`CameraConfig.dense_depth` and `CameraConfig.aux2d`, each None for off; they run in training (the 2D head also at
inference when it seeds) and their maps go out in `PerceptionOutput.depth` / `.aux2d` for the losses. With
`DetectionConfig.denoise`, training adds Sparse4D v3's denoising queries to the detection head (denoising.py); their
predictions go out in `PerceptionOutput.denoise` only.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch
from torch import nn

from gamead.config import CameraConfig, ExperimentConfig, RTAConfig
from gamead.geometry import top_k_indices
from gamead.outputs import Aux2DOutput, HeadOutput, ImageFeatures, ObjectTokens, PerceptionMemory, PerceptionOutput
from gamead.perception.backbone import ImageEncoder, load_backbone_weights
from gamead.perception.deformable import FeatureTable
from gamead.perception.denoising import DenoisingQueries, make_denoising_queries
from gamead.perception.dense_heads import Aux2DHead, DenseDepthHead, distinct_seeds, lift_peaks
from gamead.perception.detection import DetectionHead, random_box_anchors
from gamead.perception.detection_loss import DetectionTargets
from gamead.perception.instance_bank import AnchorIndex, anchor_size, anchor_yaw, boxes_to_anchor
from gamead.perception.online_map import MapHead, random_polyline_anchors
from gamead.perception.sparse_decoder import FrameContext
from gamead.perception.topology_anchoring import BidirectionalTopologyAnchoring, TopologyAnchoring, run_anchored_heads
from gamead.types import MAP_POINTS, Batch, BoxIndex

if TYPE_CHECKING:
    from gamead.data.anchors import TrajectoryAnchors

DEFAULT_BOX_SIZE = (4.5, 1.9, 1.7)
"""Length, width, height (m) given to detection anchors built from k-means centres."""


# --- anchors ------------------------------------------------------------------------------------------------------


def _spread(n_have: int, n_want: int) -> np.ndarray:
    """n_want indices spread evenly over range(n_have) (all of them, repeated cyclically, when n_have < n_want)."""
    if n_have >= n_want:
        return np.linspace(0, n_have - 1, n_want).round().astype(np.int64)
    return np.arange(n_want) % n_have


def detection_anchors(anchors: TrajectoryAnchors | None, num: int) -> torch.Tensor:
    """(num, 11) box anchors from an Anchors record's k-means centres (car-sized, yaw 0), or the data-free disc."""
    centres = getattr(anchors, "detection", None)
    if centres is None or len(centres) == 0:
        return random_box_anchors(num)
    centres = np.asarray(centres, dtype=np.float32)[_spread(len(centres), num)]  # (num, 3)
    boxes = torch.zeros(num, len(BoxIndex))
    boxes[:, BoxIndex.X : BoxIndex.Z + 1] = torch.as_tensor(centres)
    boxes[:, BoxIndex.LENGTH : BoxIndex.HEIGHT + 1] = torch.tensor(DEFAULT_BOX_SIZE)
    return boxes_to_anchor(boxes)


def map_anchors(anchors: TrajectoryAnchors | None, num: int) -> torch.Tensor:
    """(num, L * 2) polyline anchors from an Anchors record's k-means polylines, or straight segments."""
    lines = getattr(anchors, "map", None)
    if lines is None or len(lines) == 0:
        return random_polyline_anchors(num)
    lines = np.asarray(lines, dtype=np.float32)[_spread(len(lines), num)]  # (num, L, 2)
    return torch.as_tensor(lines).flatten(1)  # (num, L*2)


def _token_proj(inp: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inp, out), nn.LayerNorm(out))


def _gather(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """x (B, Q, ...) gathered along Q by index (B, N) -> (B, N, ...)."""
    shape = index.shape + (1,) * (x.ndim - 2)
    return torch.gather(x, 1, index.view(shape).expand(*index.shape, *x.shape[2:]))  # (B, N, ...)


class SparsePerception(nn.Module):
    """Images -> FPN -> detection + online map (+ RTA) -> the planner's ObjectTokens (module docstring).

    `forward(batch, memory) -> (tokens, PerceptionOutput, PerceptionMemory)`, the encoder contract of gamead/model.py.

    Args:
        cfg: camera settings.
        token_dim: the planner's channels (tokens are projected from C to it).
        rta: RTA's settings (ModulesConfig.rta), None for SparseDrive's parallel heads.
        anchors: an Anchors record (k-means detection centres and map polylines), or None for data-free anchors.
        planner_tokens: build the planner's tokens; False for a model without a planner (training stage 1), whose
            token projections then stay out of the graph (DDP needs every parameter in the graph to get a gradient).
            The projections are built either way, so that both stages' checkpoints hold the same encoder tensors.
    """

    needs_images: ClassVar[bool] = True
    """Reads the batch's camera images (the store is loaded with them)."""

    def __init__(
        self,
        cfg: CameraConfig,
        token_dim: int,
        rta: RTAConfig | None,
        anchors: TrajectoryAnchors | None = None,
        planner_tokens: bool = True,
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.planner_tokens = planner_tokens
        c, levels = cfg.embed_dim, len(cfg.backbone.out_stages)
        det, mp = cfg.detection, cfg.map
        self.image_encoder = ImageEncoder(cfg.backbone, c)
        self.detection = DetectionHead(det, cfg.decoder, c, levels, detection_anchors(anchors, det.bank.num_queries))
        self.online_map = MapHead(mp, cfg.decoder, c, levels, map_anchors(anchors, mp.bank.num_queries))
        self.rta = None if rta is None else build_rta(rta, c, cfg.decoder.num_heads)
        self.depth_head = None if cfg.dense_depth is None else DenseDepthHead(cfg.dense_depth, c)
        self.aux2d = None if cfg.aux2d is None else Aux2DHead(cfg.aux2d, c, det.num_classes)
        self.agent_proj = _token_proj(c, token_dim)
        self.map_proj = _token_proj(c, token_dim)
        self.ego_proj = _token_proj(c, token_dim)

    def forward(
        self, batch: Batch, memory: PerceptionMemory | None = None
    ) -> tuple[ObjectTokens | None, PerceptionOutput, PerceptionMemory]:
        memory = memory or PerceptionMemory()
        if batch.images is None:
            raise ValueError("SparsePerception: the batch has no images (load the store with cameras=True)")
        features = self.image_encoder(batch.images)
        table = FeatureTable.from_levels(features.levels, groups=self.cfg.decoder.num_groups)  # as both heads group
        ctx = FrameContext.from_batch(batch, table)
        aux2d, seeds = self._aux2d(features, batch)
        denoising = self._denoising(batch)
        extra = None if denoising is None else (denoising.anchor, denoising.group_mask)
        heads = run_anchored_heads(
            self.detection, self.online_map, self.rta, ctx, memory.detection, memory.map, detection_seeds=seeds,
            detection_extra=extra,
        )  # fmt: skip
        tokens, agent_query = None, None
        if self.planner_tokens:
            tokens, agent_query = self._tokens(heads.detection, heads.map, self._ego_feature(features))
        depth = None
        if self.depth_head is not None and self.training:
            depth = self.depth_head(features, batch.intrinsics)
        denoise = None
        if denoising is not None and heads.detection_extra is not None:
            denoise = denoising.output(heads.detection_extra)
        out = PerceptionOutput(
            heads.detection, heads.map, features, agent_query, depth=depth, aux2d=aux2d, denoise=denoise
        )
        return tokens, out, PerceptionMemory(heads.detection_memory, heads.map_memory)

    def _aux2d(self, features: ImageFeatures, batch: Batch) -> tuple[Aux2DOutput | None, torch.Tensor | None]:
        """The 2D head's maps (training, or when seeding) and the seed anchors (B, S, 11) lifted from its peaks."""
        cfg = self.cfg.aux2d
        num = 0 if cfg is None else cfg.seeds_of(self.cfg.detection.bank.num_queries)
        if self.aux2d is None or cfg is None or not (self.training or num > 0):
            return None, None
        out = self.aux2d(features, batch.intrinsics)
        seeds = None
        if num > 0:
            if batch.lidar2img is None:
                raise ValueError("SparsePerception: the 2D head's seeds need batch.lidar2img")
            seeds = lift_peaks(out, batch.lidar2img.float(), num, DEFAULT_BOX_SIZE)
            if cfg.seed_radius > 0:  # a dropped seed's slot keeps the learned anchor it would have replaced
                keep = distinct_seeds(seeds, cfg.seed_radius)
                learned = self.detection.decoder.bank.anchor[-num:].detach().to(seeds.dtype)  # (S, D)
                seeds = torch.where(keep[..., None], seeds, learned.expand_as(seeds))
        return out, seeds

    def _denoising(self, batch: Batch) -> DenoisingQueries | None:
        """Sparse4D v3's denoising queries of the batch's detection targets (training with denoise on; else None)."""
        cfg = self.cfg.detection
        if cfg.denoise is None or not self.training:
            return None
        targets = DetectionTargets.from_batch(batch, cfg.loss.min_points, cfg.loss.target_range)
        return make_denoising_queries(targets, cfg.denoise)

    def parameter_groups(self, lr: float) -> list[dict[str, Any]]:
        """AdamW groups: everything but the ResNet trunk (FPN included) at lr first (so the loop's logged lr is
        train.lr), then the trunk at lr x backbone.lr_scale."""
        trunk = {id(p) for p in self.image_encoder.backbone.parameters()}
        backbone = [p for p in self.parameters() if id(p) in trunk and p.requires_grad]
        rest = [p for p in self.parameters() if id(p) not in trunk and p.requires_grad]
        return [{"params": rest, "lr": lr}, {"params": backbone, "lr": lr * self.cfg.backbone.lr_scale}]

    def load_pretrained(self) -> None:
        """The ImageNet backbone checkpoint of `cfg.backbone.weights`, when one is named (start of a fresh run)."""
        if self.cfg.backbone.weights:
            load_backbone_weights(self.image_encoder, self.cfg.backbone.weights)

    def _ego_feature(self, features: ImageFeatures) -> torch.Tensor:
        """(B, token_dim) from the front camera's coarsest (stride-32) FPN map, mean-pooled."""
        coarse = features.levels[-1]  # (B, V, C, H_l, W_l)
        if not 0 <= self.cfg.front_camera < coarse.shape[1]:
            raise ValueError(f"CameraConfig.front_camera: {self.cfg.front_camera} not among {coarse.shape[1]} cameras")
        return self.ego_proj(coarse[:, self.cfg.front_camera].mean((-2, -1)))  # (B, C) -> (B, token_dim)

    def _tokens(self, det: HeadOutput, mp: HeadOutput, ego: torch.Tensor) -> tuple[ObjectTokens, torch.Tensor]:
        """ObjectTokens of the last layer's instances (module docstring) and the query index (B, N) of each agent."""
        last = det.last
        # SparseDrive's planner reads the max class probability alone (its decoder, not the planner, multiplies by
        # the centerness): the agents kept, the instance queue and collision-aware rescoring all use it
        confidence = last.cls_logits.sigmoid().amax(-1).detach()  # (B, Q)
        b, q = confidence.shape
        k = self.cfg.planner_agents or q
        query = top_k_indices(confidence, k, dim=1) if k < q else torch.arange(q, device=confidence.device).expand(b, q)
        anchor = _gather(last.anchor.detach(), query)  # (B, N, 11)
        agent_feat = self.agent_proj(_gather(det.feature + det.anchor_embed, query))  # (B, N, token_dim)
        lines = mp.last.anchor.detach().unflatten(-1, (MAP_POINTS, 2))  # (B, K, L, 2)
        ones = torch.ones(b, k, dtype=torch.bool, device=anchor.device)
        tokens = ObjectTokens(
            agent_feat=agent_feat,
            agent_pos=anchor[..., AnchorIndex.X : AnchorIndex.Y + 1],
            agent_yaw=anchor_yaw(anchor),
            agent_velocity=anchor[..., AnchorIndex.VX : AnchorIndex.VY + 1],
            agent_size=anchor_size(anchor)[..., :2],  # (B, N, 2) length, width
            agent_class=_gather(last.cls_logits.argmax(-1), query),
            agent_track_id=_gather(det.track_id, query),
            agent_confidence=_gather(confidence, query),
            agent_mask=ones,
            map_feat=self.map_proj(mp.feature + mp.anchor_embed),  # (B, K, token_dim)
            map_centre=lines.mean(-2),  # (B, K, 2)
            map_mask=torch.ones(lines.shape[:2], dtype=torch.bool, device=lines.device),
            ego_feat=ego,
        )
        return tokens, query


def build_rta(cfg: RTAConfig, embed_dim: int, num_heads: int) -> TopologyAnchoring | BidirectionalTopologyAnchoring:
    """RTA map -> detection, or the paper's bidirectional ablation when `cfg.bidirectional`."""
    if cfg.bidirectional:
        return BidirectionalTopologyAnchoring(cfg, embed_dim, num_heads)
    return TopologyAnchoring(cfg, embed_dim, num_heads)


STAGE_BACKBONE_LR_SCALE = {1: 0.5, 2: 0.1}
"""SparseDrive's backbone learning-rate factor per training stage."""


def with_stage(cfg: ExperimentConfig, stage: int) -> ExperimentConfig:
    """The ExperimentConfig for training stage 1 (perception only) or 2 (end to end), with that stage's backbone
    learning-rate factor."""
    if stage not in STAGE_BACKBONE_LR_SCALE:
        raise ValueError(f"stage: expected 1 or 2, got {stage}")
    if cfg.mode != "camera":
        raise ValueError(f"stage: two-stage training is for camera configs, got mode {cfg.mode!r}")
    return cfg.replace(camera__stage=stage, camera__backbone__lr_scale=STAGE_BACKBONE_LR_SCALE[stage])
