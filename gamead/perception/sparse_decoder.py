"""The Sparse4D-style instance decoder both perception heads share.

Each layer = temporal attention (to the remembered instances), self-attention, norm, deformable aggregation, FFN on
concat(aggregated, input), norm, refine; with `first_layer_attention` off layer 0 starts at the aggregation, as in
Sparse4D. Attention is decoupled: queries and keys are concat(feature, anchor embedding) (2C), values are projected
to 2C and the output back to C. After the first layer the instance bank merges the top
current instances with the remembered ones. Training may add extra queries (`ExtraQueries`: Sparse4D v3's denoising
groups, perception/denoising.py), decoded in the same layers beside the bank's behind a self-attention mask; they
never enter the bank's merge, its memory, the track ids or the head's output.
The decoder is stepped layer by layer (`begin` / `step` / `finish`) so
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
        attn_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """query (B, Q, C) + residual; keys (B, K, C); key_mask (B, K) True = attend; attn_mask (Q, K) True = may
        not attend (every row must keep a key). A row with no key adds 0."""
        if key.shape[1] == 0:
            return query
        has_key = torch.ones(query.shape[0], dtype=torch.bool, device=query.device)
        padding = None
        if key_mask is not None:
            has_key = key_mask.any(1)  # (B,)
            padding = ~(key_mask | ~has_key[:, None])  # all-padded rows attend to everything, then get zeroed
        q = torch.cat([query, query_pos], -1)  # (B, Q, 2C)
        k = torch.cat([key, key_pos], -1)  # (B, K, 2C)
        value = self.value_in(key)
        out, _ = self.attention(q, k, value, key_padding_mask=padding, attn_mask=attn_mask, need_weights=False)
        out = self.out(out) * has_key[:, None, None].to(query.dtype)
        return query + self.dropout(out)


class AsymmetricFFN(nn.Module):
    """FFN from concat(aggregated, input) (2C) to C, with a linear identity path (Sparse4D's residual mode "cat").

    With `pre_norm` the 2C input is layer-normalised first and both paths read the normalised input, as in the
    reference's FFN (`pre_norm=LN`); without it (the default, and every checkpoint written before) the input goes in
    as it is.
    """

    def __init__(self, in_dim: int, hidden: int, out_dim: int, dropout: float, pre_norm: bool = False) -> None:
        super().__init__()
        self.pre_norm = nn.LayerNorm(in_dim) if pre_norm else None
        self.net = nn.Sequential(
            nn.Linear(in_dim, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(hidden, out_dim)
        )
        self.identity = nn.Linear(in_dim, out_dim)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.pre_norm is not None:
            x = self.pre_norm(x)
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
class ExtraQueries:
    """Training-only queries decoded beside the bank's Q queries (Sparse4D v3's denoising groups: built by
    perception/denoising.py), in rows Q.. of every layer. Self-attention goes through `attn_mask`; the per-query
    parts (temporal attention, aggregation, FFN, RTA's gate, refinement) treat them as any query.

    Attributes:
        feature: (B, D, C) instance features (zeros at the start, as the bank's).
        anchor: (B, D, Dim) their anchors.
        anchor_embed: (B, D, C).
        attn_mask: (Q + D, Q + D) bool self-attention mask over [bank queries, extra queries], True = may not attend
            (`joint_attention_mask`).
        layers: their predictions, one per finished layer.
    """

    feature: torch.Tensor
    anchor: torch.Tensor
    anchor_embed: torch.Tensor
    attn_mask: torch.Tensor
    layers: list[DecoderPrediction] = dataclasses.field(default_factory=list)


def joint_attention_mask(num_queries: int, extra_mask: torch.Tensor) -> torch.Tensor:
    """(Q + D, Q + D) bool, True = may not attend: the Q bank queries see each other only, the D extra queries
    see each other as extra_mask (D, D) says (True = may not attend) and never a bank query, as Sparse4D v3 masks its
    denoising queries."""
    d = extra_mask.shape[0]
    mask = torch.ones(num_queries + d, num_queries + d, dtype=torch.bool, device=extra_mask.device)
    mask[:num_queries, :num_queries] = False
    mask[num_queries:, num_queries:] = extra_mask
    return mask


def _joined(state: DecoderState) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Feature (B, Q + D, C), anchor embedding (B, Q + D, C), anchor (B, Q + D, Dim) of the bank queries followed by
    the extra ones, and the self-attention mask; the state's own tensors and None without extra queries."""
    extra = state.extra
    if extra is None:
        return state.feature, state.anchor_embed, state.anchor, None
    return (
        torch.cat([state.feature, extra.feature], 1),
        torch.cat([state.anchor_embed, extra.anchor_embed], 1),
        torch.cat([state.anchor, extra.anchor], 1),
        extra.attn_mask,
    )


def _split_prediction(pred: DecoderPrediction, q: int) -> tuple[DecoderPrediction, DecoderPrediction]:
    """A prediction over (B, Q + D, ...) -> the bank queries' (B, Q, ...) and the extra queries' (B, D, ...)."""
    quality = pred.quality
    return (
        DecoderPrediction(pred.anchor[:, :q], pred.cls_logits[:, :q], None if quality is None else quality[:, :q]),
        DecoderPrediction(pred.anchor[:, q:], pred.cls_logits[:, q:], None if quality is None else quality[:, q:]),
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
        extra: training-only queries decoded beside these (None: none).
    """

    feature: torch.Tensor
    anchor: torch.Tensor
    anchor_embed: torch.Tensor
    track_id: torch.Tensor
    prior_confidence: torch.Tensor
    queries: BankQueries
    layers: list[DecoderPrediction]
    layer: int = 0
    extra: ExtraQueries | None = None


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
        self.ffn = nn.ModuleList(
            AsymmetricFFN(2 * c, config.ffn_dim, c, config.dropout, config.ffn_pre_norm) for _ in range(n)
        )
        self.norm_ffn = nn.ModuleList(nn.LayerNorm(c) for _ in range(n))
        self.refine = nn.ModuleList(refine() for _ in range(n))

    def begin(
        self,
        ctx: FrameContext,
        memory: InstanceMemory | None,
        seeds: torch.Tensor | None = None,
        extra_anchor: torch.Tensor | None = None,
        extra_mask: torch.Tensor | None = None,
    ) -> DecoderState:
        """The state before layer 0: the bank's anchors and zero features, and the warped memory (None: no memory).

        seeds (B, S, D), detached, replace the last S learned anchors for this frame (queries started near objects
        found in the images: dense_heads.lift_peaks). extra_anchor (B, E, D), detached, adds E training-only queries
        (`ExtraQueries`) whose self-attention among themselves extra_mask (E, E) masks (True = may not attend)."""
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
            extra=None if extra_anchor is None else self._extra_queries(queries, extra_anchor, extra_mask),
        )

    def _extra_queries(
        self, queries: BankQueries, anchor: torch.Tensor, group_mask: torch.Tensor | None
    ) -> ExtraQueries:
        """Extra queries at anchor (B, E, D) with zero features; group_mask (E, E) is their mutual attention mask."""
        if group_mask is None or tuple(group_mask.shape) != (anchor.shape[1],) * 2:
            raise ValueError(f"SparseDecoder.begin: extra_anchor {tuple(anchor.shape)} needs an (E, E) extra_mask")
        b, q, c = queries.feature.shape
        anchor = anchor.detach().to(queries.anchor.dtype)
        feature = queries.feature.new_zeros(b, anchor.shape[1], c)
        return ExtraQueries(feature, anchor, self.anchor_encoder(anchor), joint_attention_mask(q, group_mask))

    def step(
        self,
        state: DecoderState,
        ctx: FrameContext,
        modulate: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ) -> DecoderState:
        """Run layer `state.layer`: attention, aggregation, FFN, refine (and the bank merge after layer 0).

        `modulate` maps the layer's instance features (B, Q, C), or (B, Q + D, C) with extra queries, to new ones
        right before the refinement: RTA's entry point (topology_anchoring.run_anchored_heads), so the gated features
        make this layer's predictions and feed the next layer.
        """
        i = state.layer
        x, embed, anchor, attn_mask = _joined(state)  # (B, Q [+ D], ...): the bank's queries [and the extra ones]
        a = i - self.first_attention  # this layer's attention modules (none at layer 0 without first_layer_attention)
        if self.config.temporal and a >= 0:
            qs = state.queries
            temporal_embed = self.anchor_encoder(qs.temporal_anchor)
            x = self.temporal_attn[a](x, embed, qs.temporal_feature, temporal_embed, qs.temporal_mask)
        if a >= 0:
            x = self.norm_attn[a](self.self_attn[a](x, embed, x, embed, attn_mask=attn_mask))
        points = self.keypoints[i](anchor, x + embed)
        sampled = self.aggregate[i](x, embed, points, ctx.features, ctx.lidar2img, ctx.image_size)
        x = self.norm_ffn[i](self.ffn[i](torch.cat([sampled, x], -1)))
        if modulate is not None:
            x = modulate(x)
        pred = self.refine[i](x, anchor, embed, state.queries.dt)
        extra = state.extra
        if extra is not None:
            q = state.feature.shape[1]
            pred, extra_pred = _split_prediction(pred, q)
            extra = self._advance_extra(extra, x[:, q:], extra_pred)
            x = x[:, :q]  # (B, Q, C)
        state = dataclasses.replace(state, layers=[*state.layers, pred], layer=i + 1, extra=extra)
        anchor = pred.anchor.detach() if self.config.detach_anchors else pred.anchor
        track_id, prior = state.track_id, state.prior_confidence
        if i == 0 and self.config.temporal:
            merged = self.bank.merge(x, anchor, pred.cls_logits.sigmoid().amax(-1), state.queries)
            x, anchor, track_id, prior = merged.feature, merged.anchor, merged.track_id, merged.prior_confidence
        return dataclasses.replace(
            state, feature=x, anchor=anchor, anchor_embed=self.anchor_encoder(anchor), track_id=track_id,
            prior_confidence=prior,
        )  # fmt: skip

    def _advance_extra(self, extra: ExtraQueries, feature: torch.Tensor, pred: DecoderPrediction) -> ExtraQueries:
        """The extra queries after a layer: its features (B, D, C) and refined anchors, as the bank's advance."""
        anchor = pred.anchor.detach() if self.config.detach_anchors else pred.anchor
        embed = self.anchor_encoder(anchor)
        layers = [*extra.layers, pred]
        return dataclasses.replace(extra, feature=feature, anchor=anchor, anchor_embed=embed, layers=layers)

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
