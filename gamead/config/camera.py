"""Camera mode's settings: SparseDrive's ResNet + FPN -> sparse detection + online map (+ RTA) -> the planner.

`CameraConfig` nests one config per component: the backbone, the decoder stack both heads share, the detection head
(with its instance bank and loss), the map head (likewise); RTA between the heads is `ModulesConfig.rta`. C, the FPN
channels (= the instance channels of both heads and of RTA), is `CameraConfig.embed_dim`, the one home of that width;
the components get it as a plain argument when they are built. The defaults are the CPU-sized `tiny-camera` preset.
"""

from __future__ import annotations

import dataclasses

from gamead.types import AGENT_CLASSES, MAP_CLASSES, MAP_POINTS

RESNET_DEPTHS = (18, 34, 50)
"""The ResNet depths perception/backbone.py builds."""


@dataclasses.dataclass(frozen=True)
class BackboneConfig:
    """ResNet + FPN image encoder (perception/backbone.py); the FPN has `CameraConfig.embed_dim` channels.

    Attributes:
        depth: ResNet depth, one of 18, 34, 50.
        out_stages: which ResNet stages feed the FPN, 1..4 = C2..C5 (strides 4, 8, 16, 32).
        frozen_bn: keep every BatchNorm in eval mode (running statistics used, not updated) with frozen affine
            parameters, also while the model is training.
        frozen_stages: freeze the stem and the first `frozen_stages` stages (0 = stem frozen only, -1 = none).
        grad_checkpoint: gradient checkpointing per residual block while training (less memory, one more forward).
            With trainable BN the recomputed forward updates the running statistics a second time (as mmcv's with_cp
            does); with frozen_bn it is exact.
        normalize: subtract the ImageNet mean and divide by its std inside the encoder (inputs in [0, 1]).
        weights: torchvision / timm ResNet checkpoint loaded at the start of a fresh run ("" = none).
        lr_scale: the ResNet trunk's learning rate as a fraction of train.lr (SparseDrive: 0.5 in training stage 1,
            0.1 in stage 2; `with_stage` sets it).
        channels_last: on CUDA, keep the ResNet + FPN weights and the images in channels_last (NHWC) memory layout,
            which cuDNN's tensor-core convolutions want (gamead/device.py); a no-op on CPU. Numerically the same.
    """

    depth: int = 18
    out_stages: tuple[int, ...] = (1, 2, 3, 4)
    frozen_bn: bool = False
    frozen_stages: int = -1
    grad_checkpoint: bool = False
    normalize: bool = True
    weights: str = ""
    lr_scale: float = 0.1
    channels_last: bool = True

    def __post_init__(self) -> None:
        if self.depth not in RESNET_DEPTHS:
            raise ValueError(f"BackboneConfig.depth: expected one of {list(RESNET_DEPTHS)}, got {self.depth}")
        if not self.out_stages or any(s not in (1, 2, 3, 4) for s in self.out_stages):
            raise ValueError(f"BackboneConfig.out_stages: expected a non-empty subset of 1..4, got {self.out_stages}")
        if tuple(sorted(set(self.out_stages))) != tuple(self.out_stages):
            raise ValueError(f"BackboneConfig.out_stages: expected increasing distinct stages, got {self.out_stages}")
        if not -1 <= self.frozen_stages <= 4:
            raise ValueError(f"BackboneConfig.frozen_stages: expected -1..4, got {self.frozen_stages}")


@dataclasses.dataclass(frozen=True)
class DecoderConfig:
    """The Sparse4D-style layer stack both heads share (perception/sparse_decoder.py); its channels are
    `CameraConfig.embed_dim` and its FPN levels the backbone's `out_stages`.

    Attributes:
        num_heads: heads of the decoupled (2C) attention, and of RTA's gate.
        num_layers: decoder layers (refinement steps) of each head; RTA pairs the two heads' layers.
        ffn_dim: hidden width of the FFN.
        dropout: dropout in attention and FFN.
        num_groups: channel groups of the deformable aggregation.
        num_cameras: cameras V (used only without the camera embedding).
        camera_embed: embed each camera's projection for the aggregation weights.
        temporal: use the temporal attention and the instance bank's memory.
        max_elements: chunking bound of the deformable gather (perception/deformable.py); 2**24 entries keep one
            chunk's gather near 200 MB.
        recompute: rebuild the deformable gather in the backward pass instead of keeping it (less memory when
            training large batches).
        detach_anchors: each layer refines the previous layer's anchors detached (no gradient from a later layer's
            box reaches an earlier layer's refinement). False keeps them in the graph, as Sparse4D does.
        first_layer_attention: layer 0 runs temporal and self-attention (on the bank's all-zero features). False
            starts layer 0 at the deformable aggregation, as Sparse4D's operation order does (no attention modules
            are built for it).
        ffn_pre_norm: layer-normalise the FFN's 2C input (concat of the aggregated and the input features) before
            its layers and its identity path, as Sparse4D's FFN does (`pre_norm=LN`). False feeds it unnormalised.
    """

    num_heads: int = 4
    num_layers: int = 2
    ffn_dim: int = 128
    dropout: float = 0.0
    num_groups: int = 4
    num_cameras: int = 6
    camera_embed: bool = True
    temporal: bool = True
    max_elements: int = 2**24
    recompute: bool = False
    detach_anchors: bool = True
    first_layer_attention: bool = True
    ffn_pre_norm: bool = False


@dataclasses.dataclass(frozen=True)
class InstanceBankConfig:
    """A head's queries and its temporal instance memory, Sparse4D style (perception/instance_bank.py).

    Attributes:
        num_queries: queries Q per frame (one learned anchor each).
        num_temporal: instances Q_t kept between frames (must be <= num_queries).
        confidence_decay: a remembered instance's confidence is multiplied by this each frame, then maxed with its
            new confidence.
        max_gap: seconds; a longer (or non-positive) gap since the memory resets that batch slot.
        default_dt: seconds used as the frame interval when a slot has no memory (velocity refinement).
        track_threshold: confidence at which an instance without a track id gets a new one.
        memory_threshold: a remembered instance takes part in the next frame (temporal attention, the merge after
            the first layer) only when its remembered confidence reaches this; below it, the current frame's own
            instance keeps the slot. 0 carries the top Q_t whatever their confidence (Sparse4D). A bank of
            from-scratch detections all scoring ~0.05 otherwise hands 50 ghosts to every frame.
    """

    num_queries: int = 900
    num_temporal: int = 600
    confidence_decay: float = 0.6
    max_gap: float = 2.0
    default_dt: float = 0.5
    track_threshold: float = 0.25
    memory_threshold: float = 0.0

    def __post_init__(self) -> None:
        if not 0 <= self.num_temporal <= self.num_queries:
            raise ValueError(
                f"InstanceBankConfig: num_temporal {self.num_temporal} must be in [0, num_queries={self.num_queries}]"
            )
        if not 0.0 <= self.memory_threshold <= 1.0:
            raise ValueError(f"InstanceBankConfig.memory_threshold: expected 0..1, got {self.memory_threshold}")


REFERENCE_MATCH_WEIGHTS = (2.0, 2.0, 2.0, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0)
"""Sparse4D's Hungarian box-cost weights per anchor column (x, y, z, log w, l, h, sin, cos, vx, vy, vz)."""


@dataclasses.dataclass(frozen=True)
class DetectionLossConfig:
    """Detection losses and matching costs (SparseDrive's; perception/detection_loss.py).

    Attributes:
        cls_weight: focal classification weight.
        box_weight: L1 box weight.
        centerness_weight: BCE weight of the centerness target exp(-|centre error|).
        yawness_weight: focal weight of the yawness target (predicted heading within 90 degrees of the GT).
        code_weights: per-column L1 weights of the 11-number box (xyz x2; vz 0, since no source labels it).
        focal_alpha: focal loss alpha.
        focal_gamma: focal loss gamma.
        match_cls: classification cost weight in the Hungarian matching.
        match_box: L1 box cost weight in the matching.
        match_code_weights: per-column weights of the matching's L1 box cost; None = `code_weights` (the loss's).
            Sparse4D / SparseDrive match on position and size only: (2, 2, 2, 0.5, 0.5, 0.5, 0, 0, 0, 0, 0)
            (REFERENCE_MATCH_WEIGHTS).
        weight: factor on every detection term (the head's share of the total loss).
        min_points: GT boxes with fewer LiDAR points (Frame.agent_num_points; the world's visibility proxy) are
            not targets: nuScenes practice trains on boxes with at least one point.
        target_range: GT boxes whose centre lies outside the square |x|, |y| <= this (metres, ego frame) are not
            targets: SparseDrive's range filter on its +-50 m point-cloud range. (Without either, 70 % of the
            world's boxes, up to 400 m down a highway, were targets, and stage 1 learned no detection: AP 0.000.)
    """

    cls_weight: float = 2.0
    box_weight: float = 0.25
    centerness_weight: float = 1.0
    yawness_weight: float = 1.0
    code_weights: tuple[float, ...] = (2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0)
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    match_cls: float = 2.0
    match_box: float = 0.25
    match_code_weights: tuple[float, ...] | None = None
    weight: float = 1.0
    min_points: int = 1
    target_range: float = 50.0

    def __post_init__(self) -> None:
        if len(self.code_weights) != 11:
            raise ValueError(f"DetectionLossConfig.code_weights: expected 11 values, got {len(self.code_weights)}")
        if self.match_code_weights is not None and len(self.match_code_weights) != 11:
            raise ValueError(
                "DetectionLossConfig.match_code_weights: expected 11 values or null, got "
                f"{len(self.match_code_weights)}"
            )
        if self.min_points < 0:
            raise ValueError(f"DetectionLossConfig.min_points: expected >= 0, got {self.min_points}")
        if not self.target_range > 0:
            raise ValueError(f"DetectionLossConfig.target_range: expected > 0 metres, got {self.target_range}")


@dataclasses.dataclass(frozen=True)
class DenoiseConfig:
    """Sparse4D v3's denoising groups (perception/denoising.py; training only): `groups` groups of noisy copies of
    the frame's detection targets are decoded beside the real queries, each query trained towards its own GT box
    without matching. Per group, every GT gives a positive (noise uniform in +-scale per anchor column, trained to
    the GT's class and box) and, with `negatives`, a negative (noise of 1 to 2 scales, either sign, trained to
    background). Real queries never attend to them and groups not to each other; they enter neither the instance
    bank's memory, the track ids nor the head's output, and nothing is added in eval mode.

    Attributes:
        groups: denoising groups per frame (Sparse4D v3: 5).
        max_gt: GT boxes per frame that get copies (the first ones; Sparse4D v3: 32).
        position_noise: metres; the noise scale of x, y, z (Sparse4D v3: 2.0).
        shape_noise: the noise scale of the log sizes, sin / cos yaw and vx, vy (Sparse4D v3: 0.5; vz gets none).
        negatives: add a negative copy of every GT per group (Sparse4D v3: on).
        weight: factor on the denoising terms (times the detection loss's `weight`, cls_weight and box_weight).
    """

    groups: int = 5
    max_gt: int = 32
    position_noise: float = 2.0
    shape_noise: float = 0.5
    negatives: bool = True
    weight: float = 1.0

    def __post_init__(self) -> None:
        if self.groups < 1 or self.max_gt < 1:
            raise ValueError(f"DenoiseConfig: groups and max_gt must be >= 1, got {self.groups} and {self.max_gt}")
        if self.position_noise < 0 or self.shape_noise < 0 or self.weight < 0:
            raise ValueError("DenoiseConfig: position_noise, shape_noise and weight must be >= 0")


@dataclasses.dataclass(frozen=True)
class DetectionConfig:
    """The sparse detection head (perception/detection.py).

    Attributes:
        bank: its queries and temporal memory.
        num_classes: detection classes (AGENT_CLASSES).
        num_learned_points: learned key points per box (besides the 7 fixed ones).
        loss: losses and matching.
        denoise: Sparse4D v3's denoising groups (training only), None for off.
    """

    bank: InstanceBankConfig = InstanceBankConfig(num_queries=100, num_temporal=50)
    num_classes: int = len(AGENT_CLASSES)
    num_learned_points: int = 2
    loss: DetectionLossConfig = DetectionLossConfig()
    denoise: DenoiseConfig | None = None


@dataclasses.dataclass(frozen=True)
class MapLossConfig:
    """Map losses and matching costs (perception/online_map.py).

    Attributes:
        cls_weight: focal classification weight.
        reg_weight: smooth L1 weight on normalised coordinates (our choice; the reference leaves it open).
        smooth_l1_beta: smooth L1 transition point, in normalised units.
        focal_alpha: focal loss alpha.
        focal_gamma: focal loss gamma.
        match_cls: classification cost weight in the matching.
        match_reg: mean-L1 (normalised) cost weight in the matching.
        closed_tol: metres; a GT polyline whose end points are closer than this is closed (a polygon).
        weight: factor on every map term (the head's share of the total loss).
    """

    cls_weight: float = 1.0
    reg_weight: float = 10.0
    smooth_l1_beta: float = 0.01
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    match_cls: float = 1.0
    match_reg: float = 10.0
    closed_tol: float = 0.05
    weight: float = 1.0


@dataclasses.dataclass(frozen=True)
class MapConfig:
    """The sparse online map head (perception/online_map.py).

    Attributes:
        bank: its queries and temporal memory (SparseDrive's stage 2: 100 queries, 33 remembered).
        num_classes: map classes (MAP_CLASSES).
        num_points: points per polyline.
        num_learned_points: learned offsets per polyline point.
        num_heights: heights at which each key point is sampled, spread evenly over +-height_span metres (0 alone for
            one).
        height_span: metres.
        x_range: (min, max) metres along x (forward) of the perception range, for normalisation and anchors.
        y_range: (min, max) metres along y (left).
        loss: losses and matching.
    """

    bank: InstanceBankConfig = InstanceBankConfig(num_queries=20, num_temporal=5)
    num_classes: int = len(MAP_CLASSES)
    num_points: int = MAP_POINTS
    num_learned_points: int = 1
    num_heights: int = 1
    height_span: float = 1.0
    x_range: tuple[float, float] = (-30.0, 30.0)
    y_range: tuple[float, float] = (-15.0, 15.0)
    loss: MapLossConfig = MapLossConfig()

    def __post_init__(self) -> None:
        if self.num_heights < 1:
            raise ValueError(f"MapConfig.num_heights: expected >= 1, got {self.num_heights}")


@dataclasses.dataclass(frozen=True)
class DepthConfig:
    """SparseDrive's dense depth branch (perception/dense_heads.py DenseDepthHead; training only): a 1 x 1 conv per
    FPN level predicts log depth, scaled by focal / equal_focal so one network serves every lens, with an L1 loss
    against the batch's depth map (the world's rendered depth; LiDAR points projected into the image elsewhere)
    sampled at each level's cell centres.

    Attributes:
        num_levels: the finest FPN levels that predict depth (SparseDrive: 3).
        weight: the loss's weight (SparseDrive: 0.2).
        equal_focal: focal length (px) at which the predicted depth is taken as it is.
        max_depth: metres; deeper (and unknown, 0) target pixels are left out.
    """

    num_levels: int = 3
    weight: float = 0.2
    equal_focal: float = 100.0
    max_depth: float = 60.0

    def __post_init__(self) -> None:
        if self.num_levels < 1:
            raise ValueError(f"DepthConfig.num_levels: expected >= 1, got {self.num_levels}")
        if not self.max_depth > 0 or not self.equal_focal > 0:
            raise ValueError("DepthConfig: max_depth and equal_focal must be > 0")


@dataclasses.dataclass(frozen=True)
class Aux2DConfig:
    """A 2D auxiliary head per camera (perception/dense_heads.py Aux2DHead), as StreamPETR / Far3D use to speed up
    convergence of a sparse detector: on one FPN level, a per-class heatmap of the detection targets' projected
    centres (CenterNet's Gaussian focal loss), the sub-cell offset of each centre and its log depth along the
    camera axis (exact from the GT box, so the flat world's ground geometry needs no shortcut). Training only, unless
    `seed_fraction` > 0: then the heatmap's peaks, lifted to 3D with the predicted depth, replace that share of the
    learned detection anchors in every frame (training and inference).

    Attributes:
        level: index into the FPN levels (1 = stride 8 with out_stages 1..4).
        heatmap_weight: weight of the heatmap focal loss (per GT centre).
        offset_weight: weight of the L1 offset loss (cells).
        depth_weight: weight of the L1 log-depth loss.
        sigma_scale: a centre's Gaussian sigma, in cells, is this times the smaller side of the box's projected
            extent (floored at min_sigma).
        min_sigma: cells.
        seed_fraction: share of the detection queries seeded from heatmap peaks in every frame (0 = none, below 1;
            `seeds_of(num_queries)` of them: at least one when > 0).
        seed_radius: metres; a seed whose BEV centre lies within this of a stronger seed is dropped and its slot keeps
            its learned anchor (0 = every peak seeds). A near car gives several peaks (over its cells and in two
            cameras), and one-to-one matching trains all but one of those queries towards background.
    """

    level: int = 1
    heatmap_weight: float = 1.0
    offset_weight: float = 1.0
    depth_weight: float = 1.0
    sigma_scale: float = 1.0 / 6.0
    min_sigma: float = 0.5
    seed_fraction: float = 0.0
    seed_radius: float = 0.0

    def __post_init__(self) -> None:
        if self.level < 0:
            raise ValueError(f"Aux2DConfig.level: expected >= 0, got {self.level}")
        if not self.seed_radius >= 0:
            raise ValueError(f"Aux2DConfig.seed_radius: expected metres >= 0, got {self.seed_radius}")
        if not 0.0 <= self.seed_fraction < 1.0 or not self.min_sigma > 0:
            raise ValueError("Aux2DConfig: seed_fraction must be in [0, 1) and min_sigma > 0")

    def seeds_of(self, num_queries: int) -> int:
        """How many of `num_queries` detection queries are seeded."""
        return 0 if self.seed_fraction == 0 else max(1, min(num_queries - 1, round(self.seed_fraction * num_queries)))


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Camera mode: images -> perception -> the planner's tokens (perception/sparse_perception.py). Ignored in object
    mode.

    Attributes:
        embed_dim: C, the FPN channels = the instance channels of both heads and of RTA.
        image_height: input height the preset is meant for (benchmarks, closed loop; the model runs at the batch's
            size).
        image_width: input width the preset is meant for.
        front_camera: index of CAM_FRONT among the batch's cameras (its stride-32 map gives the ego feature).
        planner_agents: most confident detection queries handed to the planner as agents (0 = every query).
        stage: training stage, 1 = perception only (no planner is built), 2 = end to end.
        backbone: ResNet + FPN.
        decoder: the layer stack of both heads.
        detection: the detection head.
        map: the online map head.
        dense_depth: the dense depth branch (training only), None for off.
        aux2d: the 2D auxiliary head (and query seeding), None for off.
    """

    embed_dim: int = 64
    image_height: int = 128
    image_width: int = 352
    front_camera: int = 0
    planner_agents: int = 0
    stage: int = 2
    backbone: BackboneConfig = BackboneConfig()
    decoder: DecoderConfig = DecoderConfig()
    detection: DetectionConfig = DetectionConfig()
    map: MapConfig = MapConfig()
    dense_depth: DepthConfig | None = None
    aux2d: Aux2DConfig | None = None

    def __post_init__(self) -> None:
        levels = len(self.backbone.out_stages)
        if self.dense_depth is not None and self.dense_depth.num_levels > levels:
            raise ValueError(f"config.camera.dense_depth.num_levels: expected <= the {levels} FPN levels")
        if self.aux2d is not None and self.aux2d.level >= levels:
            raise ValueError(f"config.camera.aux2d.level: expected < the {levels} FPN levels, got {self.aux2d.level}")
        if self.stage not in (1, 2):
            raise ValueError(f"config.camera.stage: expected 1 (perception) or 2 (end to end), got {self.stage}")
        if self.decoder.num_layers < 2:
            raise ValueError(f"config.camera.decoder.num_layers: expected >= 2, got {self.decoder.num_layers}")
        queries = self.detection.bank.num_queries
        if not 0 <= self.planner_agents <= queries:
            raise ValueError(f"config.camera.planner_agents: expected 0..detection.bank.num_queries ({queries})")
