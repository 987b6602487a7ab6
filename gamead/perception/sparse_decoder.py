"""The Sparse4D-style instance decoder both perception heads share.

Each layer = temporal attention (to the remembered instances), self-attention, norm, deformable aggregation, FFN on
concat(aggregated, input), norm, refine; with `first_layer_attention` off layer 0 starts at the aggregation, as in
Sparse4D. Attention is decoupled: queries and keys are concat(feature, anchor embedding) (2C), values are projected
to 2C and the output back to C. After the first layer the instance bank merges the top
current instances with the remembered ones. The decoder is stepped layer by layer (`begin` / `step` / `finish`) so
that a caller can put RTA between the map head's and the detection head's layers (where the paper puts it); `forward`
runs all layers. What kind of instance it decodes (boxes in detection.py, polylines in online_map.py) comes in as the
anchor encoder, the key-point generator and the refinement module.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch
from torch import nn

from gamead.config import DecoderConfig
from gamead.outputs import DecoderPrediction, HeadOutput, InstanceMemory
from gamead.perception.deformable import DeformableAggregation, DeformableConfig, FeatureTable
from gamead.perception.instance_bank import BankQueries, InstanceBank
from gamead.types import Batch


def deformable_config(config: DecoderConfig, embed_dim: int, num_levels: int, num_points: int) -> DeformableConfig:
    """The deformable aggregation of one decoder layer: `num_points` key points over `num_levels` FPN levels."""
    return DeformableConfig(
        embed_dim=embed_dim,
        num_groups=config.num_groups,
        num_levels=num_levels,
        num_cameras=config.num_cameras,
        num_points=num_points,
        camera_embed=config.camera_embed,
        dropout=config.dropout,
        max_elements=config.max_elements,
        recompute=config.recompute,
    )


def mlp_block(in_dim: int, out_dim: int, repeats: int = 2) -> nn.Sequential:
    """`repeats` x (Linear, ReLU) then LayerNorm: the small embedding / refinement block of Sparse4D."""
    layers: list[nn.Module] = []
    for i in range(repeats):
        layers += [nn.Linear(in_dim if i == 0 else out_dim, out_dim), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers, nn.LayerNorm(out_dim))


class DecoupledAttention(nn.Module):
    """Attention with query = concat(feature, anchor embedding) in 2C, value = Linear(key feature) in 2C -> C."""

    def __init__(self, embed_dim: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.attention = nn.MultiheadAttention(2 * embed_dim, num_heads, dropout=dropout, batch_first=True)
        self.value_in = nn.Linear(embed_dim, 2 * embed_dim)
        self.out = nn.Linear(2 * embed_dim, embed_dim)
        self.dropout = nn.Dropout(dropout)

    def forward(
        self,
        query: torch.Tensor,
        query_pos: torch.Tensor,
        key: torch.Tensor,
        key_pos: torch.Tensor,
        key_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """query (B, Q, C) + residual; keys (B, K, C); key_mask (B, K) True = attend. A row with no key adds 0."""
        if key.shape[1] == 0:
            return query
        has_key = torch.ones(query.shape[0], dtype=torch.bool, device=query.device)
        padding = None
        if key_mask is not None:
            has_key = key_mask.any(1)  # (B,)
            padding = ~(key_mask | ~has_key[:, None])  # all-padded rows attend to everything, then get zeroed
        q = torch.cat([query, query_pos], -1)  # (B, Q, 2C)
        k = torch.cat([key, key_pos], -1)  # (B, K, 2C)
        out, _ = self.attention(q, k, self.value_in(key), key_padding_mask=padding, need_weights=False)
        out = self.out(out) * has_key[:, None, None].to(query.dtype)
        return query + self.dropout(out)


class AsymmetricFFN(nn.Module):
    """FFN from concat(aggregated, input) (2C) to C, with a linear identity path (Sparse4D's residual mode "cat")."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int, dropout: float) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(in_dim, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(hidden, out_dim)
        )
        self.identity = nn.Linear(in_dim, out_dim)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.identity(x) + self.dropout(self.net(x))


@dataclasses.dataclass
class FrameContext:
    """Per-frame camera inputs of the decoder.

    Attributes:
        features: the frame's FeatureTable (built once, shared by every layer of both heads).
        lidar2img: (B, V, 4, 4) ego-to-pixel projections of the input resolution.
        image_size: (H, W) input image size in pixels.
        timestamp: (B,) float64 seconds.
        ego_pose: (B, 3) global x, y, yaw of the ego.
        is_first: (B,) bool, the frame starts a new sequence for its slot.
    """

    features: FeatureTable
    lidar2img: torch.Tensor
    image_size: tuple[int, int]
    timestamp: torch.Tensor
    ego_pose: torch.Tensor
    is_first: torch.Tensor

    @classmethod
    def from_batch(cls, batch: Batch, features: FeatureTable) -> FrameContext:
        """Context of a camera Batch (images, lidar2img required) with its FPN features as a FeatureTable."""
        if batch.images is None or batch.lidar2img is None:
            raise ValueError("FrameContext.from_batch: the batch has no cameras (batch.images / batch.lidar2img)")
        return cls(
            features=features,
            lidar2img=batch.lidar2img.float(),
            image_size=(int(batch.images.shape[-2]), int(batch.images.shape[-1])),
            timestamp=batch.timestamp,
            ego_pose=batch.ego_pose.float(),
            is_first=batch.is_first.bool(),
        )


@dataclasses.dataclass
class DecoderState:
    """The running state between layers of one frame.

    Attributes:
        feature: (B, Q, C) instance features.  anchor: (B, Q, D).  anchor_embed: (B, Q, C).
        track_id: (B, Q) int64 (-1 = none yet).  prior_confidence: (B, Q) remembered confidence.
        queries: what the bank handed out at `begin`.
        layers: predictions so far, one per finished layer.
        layer: index of the next layer.
    """

    feature: torch.Tensor
    anchor: torch.Tensor
    anchor_embed: torch.Tensor
    track_id: torch.Tensor
    prior_confidence: torch.Tensor
    queries: BankQueries
    layers: list[DecoderPrediction]
    layer: int = 0


class SparseDecoder(nn.Module):
    """The Sparse4D-style decoder, parametrised by the anchor kind's encoder, key points and refinement modules.

    Args:
        config: the layer stack's settings.
        embed_dim: instance channels C (= FPN channels).
        num_levels: FPN levels the aggregation samples.
        bank: the head's instance bank.
        anchor_encoder: anchors (B, Q, D) -> embeddings (B, Q, C).
        keypoints: builds one layer's key-point generator.
        refine: builds one layer's refinement (-> DecoderPrediction).
        num_points: key points per instance the generator makes.
    """

    def __init__(
        self,
        config: DecoderConfig,
        embed_dim: int,
        num_levels: int,
        bank: InstanceBank,
        anchor_encoder: nn.Module,
        keypoints: Callable[[], nn.Module],
        refine: Callable[[], nn.Module],
        num_points: int,
    ) -> None:
        super().__init__()
        self.config = config
        c, n = embed_dim, config.num_layers
        self.first_attention = 0 if config.first_layer_attention else 1
        attending = n - self.first_attention  # layers with attention: all, or all but layer 0
        self.bank = bank
        self.anchor_encoder = anchor_encoder
        self.temporal_attn = nn.ModuleList(
            DecoupledAttention(c, config.num_heads, config.dropout) for _ in range(attending if config.temporal else 0)
        )
        self.self_attn = nn.ModuleList(
            DecoupledAttention(c, config.num_heads, config.dropout) for _ in range(attending)
        )
        self.norm_attn = nn.ModuleList(nn.LayerNorm(c) for _ in range(attending))
        self.keypoints = nn.ModuleList(keypoints() for _ in range(n))
        deformable = deformable_config(config, c, num_levels, num_points)
        self.aggregate = nn.ModuleList(DeformableAggregation(deformable) for _ in range(n))
        self.ffn = nn.ModuleList(AsymmetricFFN(2 * c, config.ffn_dim, c, config.dropout) for _ in range(n))
        self.norm_ffn = nn.ModuleList(nn.LayerNorm(c) for _ in range(n))
        self.refine = nn.ModuleList(refine() for _ in range(n))

    def begin(
        self, ctx: FrameContext, memory: InstanceMemory | None, seeds: torch.Tensor | None = None
    ) -> DecoderState:
        """The state before layer 0: the bank's anchors and zero features, and the warped memory (None: no memory).

        seeds (B, S, D), detached, replace the last S learned anchors for this frame (queries started near objects
        found in the images: dense_heads.lift_peaks)."""
        memory = memory if self.config.temporal else None
        queries = self.bank.get(ctx.timestamp, ctx.ego_pose, ctx.is_first, memory)
        if seeds is not None and seeds.shape[1] > 0:
            learned = queries.anchor[:, : queries.anchor.shape[1] - seeds.shape[1]]
            queries = dataclasses.replace(queries, anchor=torch.cat([learned, seeds.detach().to(learned.dtype)], 1))
        b, q = queries.feature.shape[:2]
        return DecoderState(
            feature=queries.feature,
            anchor=queries.anchor,
            anchor_embed=self.anchor_encoder(queries.anchor),
            track_id=torch.full((b, q), -1, dtype=torch.long, device=queries.feature.device),
            prior_confidence=queries.feature.new_zeros(b, q),
            queries=queries,
            layers=[],
        )

    def step(
        self,
        state: DecoderState,
        ctx: FrameContext,
        modulate: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ) -> DecoderState:
        """Run layer `state.layer`: attention, aggregation, FFN, refine (and the bank merge after layer 0).

        `modulate` maps the layer's instance features (B, Q, C) to new ones right before the refinement: RTA's
        entry point (topology_anchoring.run_anchored_heads), so the gated features make this layer's predictions
        and feed the next layer.
        """
        i = state.layer
        x, embed = state.feature, state.anchor_embed
        a = i - self.first_attention  # this layer's attention modules (none at layer 0 without first_layer_attention)
        if self.config.temporal and a >= 0:
            qs = state.queries
            temporal_embed = self.anchor_encoder(qs.temporal_anchor)
            x = self.temporal_attn[a](x, embed, qs.temporal_feature, temporal_embed, qs.temporal_mask)
        if a >= 0:
            x = self.norm_attn[a](self.self_attn[a](x, embed, x, embed))
        points = self.keypoints[i](state.anchor, x + embed)
        sampled = self.aggregate[i](x, embed, points, ctx.features, ctx.lidar2img, ctx.image_size)
        x = self.norm_ffn[i](self.ffn[i](torch.cat([sampled, x], -1)))
        if modulate is not None:
            x = modulate(x)
        pred = self.refine[i](x, state.anchor, embed, state.queries.dt)
        state = dataclasses.replace(state, layers=[*state.layers, pred], layer=i + 1)
        anchor = pred.anchor.detach() if self.config.detach_anchors else pred.anchor
        track_id, prior = state.track_id, state.prior_confidence
        if i == 0 and self.config.temporal:
            merged = self.bank.merge(x, anchor, pred.cls_logits.sigmoid().amax(-1), state.queries)
            x, anchor, track_id, prior = merged.feature, merged.anchor, merged.track_id, merged.prior_confidence
        return dataclasses.replace(
            state, feature=x, anchor=anchor, anchor_embed=self.anchor_encoder(anchor), track_id=track_id,
            prior_confidence=prior,
        )  # fmt: skip

    def finish(self, state: DecoderState, ctx: FrameContext) -> tuple[HeadOutput, InstanceMemory]:
        """Assign track ids and build the next frame's memory."""
        last = state.layers[-1]
        confidence = last.cls_logits.sigmoid().amax(-1)  # (B, Q)
        track_id, next_id = self.bank.assign_track_ids(state.track_id, confidence, state.queries.next_track_id)
        memory = self.bank.cache(
            state.feature, last.anchor, confidence, state.prior_confidence, track_id, next_id, ctx.timestamp,
            ctx.ego_pose,
        )  # fmt: skip
        out = HeadOutput(state.layers, state.feature, self.anchor_encoder(last.anchor), track_id, confidence)
        return out, memory

    def forward(self, ctx: FrameContext, memory: InstanceMemory | None) -> tuple[HeadOutput, InstanceMemory]:
        state = self.begin(ctx, memory)
        for _ in range(self.config.num_layers):
            state = self.step(state, ctx)
        return self.finish(state, ctx)
