"""Risk-Aware Topology Anchoring (RTA), paper section "Risk-Aware Topology Anchoring".

Map element embeddings E_map (K, C) are mean-pooled into a scene embedding E_bar (1, C) (paper eq. 1); a global gate
g (1, C) comes from self-attention with a residual connection followed by a sigmoid (eq. 2). Detection embeddings
E_det pass through pointwise 1-d convolutions and an activation to give a modulation delta; the fused detections are
E_det + g * delta (the asymmetric gated fusion the paper describes in words).

Our reading of eq. 2, g = sigmoid(Attention(E_bar + E_map)): the pooled token E_bar is the query; the keys and values
are E_bar itself and the map tokens E_bar + E_map (the sum in the equation); the attention output is added to E_bar
(the residual) before the sigmoid. Keeping E_bar among the keys makes a scene with zero map instances well defined
(g = sigmoid(E_bar + Attention(E_bar)) with E_bar = 0 there). The 1-d convolutions use kernel size 1, because the
detection instances are an unordered set: a wider kernel would mix whichever queries happen to be neighbours.

Unidirectional by default (map -> detection, the paper's): the map embeddings are detached, so the detection
losses do not train the map branch through RTA; `stop_map_gradient=False` lets the gradient flow. The bidirectional
variant (the paper's ablation, which it reports as worse) adds the mirror path detection -> map.

`run_anchored_heads` places RTA inside perception where the paper puts it: map layer i runs, then detection layer i,
whose instance features are gated by map layer i's instances right before its refinement.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from gamead.config import RTAConfig
from gamead.outputs import DecoderPrediction, HeadOutput, InstanceMemory
from gamead.perception.sparse_decoder import FrameContext, SparseDecoder


def masked_mean(tokens: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Mean over the token axis of (B, K, C) -> (B, 1, C), counting only mask (B, K) True; 0 where none is."""
    if mask is None:
        return (
            tokens.mean(1, keepdim=True) if tokens.shape[1] else tokens.new_zeros(tokens.shape[0], 1, tokens.shape[2])
        )
    weight = mask.to(tokens.dtype)[..., None]  # (B, K, 1)
    return (tokens * weight).sum(1, keepdim=True) / weight.sum(1, keepdim=True).clamp_min(1.0)


class TopologyGate(nn.Module):
    """Source embeddings (B, K, C) + mask (B, K) -> the global gate g (B, 1, C) in (0, 1) (paper eqs. 1-2)."""

    def __init__(self, embed_dim: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.attention = nn.MultiheadAttention(embed_dim, num_heads, dropout=dropout, batch_first=True)

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        pooled = masked_mean(tokens, mask)  # (B, 1, C) = E_bar
        keys = torch.cat([pooled, pooled + tokens], 1)  # (B, 1 + K, C)
        if mask is None:
            mask = torch.ones(tokens.shape[:2], dtype=torch.bool, device=tokens.device)
        always = torch.ones(mask.shape[0], 1, dtype=torch.bool, device=mask.device)
        valid = torch.cat([always, mask.bool()], 1)  # (B, 1 + K); E_bar is always a key
        attended, _ = self.attention(pooled, keys, keys, key_padding_mask=~valid, need_weights=False)
        return torch.sigmoid(pooled + attended)  # (B, 1, C)


class Modulation(nn.Module):
    """Target embeddings (B, N, C) -> delta (B, N, C) by pointwise 1-d convolutions and ReLU."""

    def __init__(self, config: RTAConfig, embed_dim: int) -> None:
        super().__init__()
        c = embed_dim
        layers: list[nn.Module] = []
        for i in range(config.delta_layers):
            layers.append(nn.Conv1d(c, c, kernel_size=1))
            if i < config.delta_layers - 1 or config.delta_final_activation:
                layers.append(nn.ReLU(inplace=True))
        self.net = nn.Sequential(*layers)
        if config.zero_init_delta:
            last = [m for m in self.net if isinstance(m, nn.Conv1d)][-1]
            nn.init.zeros_(last.weight)
            if last.bias is not None:  # nn.Conv1d's default: it has one
                nn.init.zeros_(last.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x.transpose(1, 2)).transpose(1, 2)  # (B, C, N) for Conv1d, back to (B, N, C)


class TopologyAnchoring(nn.Module):
    """RTA, map -> detection: E_det_bar = E_det + g(E_map) * delta(E_det).

    Args:
        config: RTA's settings (`bidirectional` is ignored here: that is `BidirectionalTopologyAnchoring`).
        embed_dim: channels C of both the map and the detection embeddings.
        num_heads: heads of the gate's attention; embed_dim must divide by it.
    """

    def __init__(self, config: RTAConfig, embed_dim: int, num_heads: int) -> None:
        super().__init__()
        if embed_dim % num_heads:
            raise ValueError(f"RTA: embed_dim {embed_dim} not divisible by num_heads {num_heads}")
        self.config = config
        self.gate = TopologyGate(embed_dim, num_heads, config.dropout)
        self.modulation = Modulation(config, embed_dim)

    def forward(
        self, det_embed: torch.Tensor, map_embed: torch.Tensor, map_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """det_embed (B, N, C), map_embed (B, K, C), map_mask (B, K) real map instances -> fused (B, N, C)."""
        _check(det_embed, map_embed, map_mask)
        if self.config.stop_map_gradient:
            map_embed = map_embed.detach()
        g = self.gate(map_embed, map_mask)  # (B, 1, C)
        return det_embed + g * self.modulation(det_embed)


@dataclasses.dataclass
class BidirectionalOutput:
    """Both fused embeddings of the bidirectional ablation.

    Attributes:
        det: (B, N, C) detection embeddings gated by the map.
        map: (B, K, C) map embeddings gated by the detections.
    """

    det: torch.Tensor
    map: torch.Tensor


class BidirectionalTopologyAnchoring(nn.Module):
    """The paper's bidirectional ablation: map -> detection and detection -> map, gradients flowing both ways."""

    def __init__(self, config: RTAConfig, embed_dim: int, num_heads: int) -> None:
        super().__init__()
        both_ways = dataclasses.replace(config, stop_map_gradient=False)
        self.map_to_det = TopologyAnchoring(both_ways, embed_dim, num_heads)
        self.det_to_map = TopologyAnchoring(both_ways, embed_dim, num_heads)

    def forward(
        self,
        det_embed: torch.Tensor,
        map_embed: torch.Tensor,
        det_mask: torch.Tensor | None = None,
        map_mask: torch.Tensor | None = None,
    ) -> BidirectionalOutput:
        """Both directions read the un-fused inputs, so the result does not depend on an update order."""
        return BidirectionalOutput(
            det=self.map_to_det(det_embed, map_embed, map_mask),
            map=self.det_to_map(map_embed, det_embed, det_mask),
        )


def _check(det_embed: torch.Tensor, map_embed: torch.Tensor, map_mask: torch.Tensor | None) -> None:
    if det_embed.ndim != 3 or map_embed.ndim != 3 or det_embed.shape[-1] != map_embed.shape[-1]:
        raise ValueError(
            f"TopologyAnchoring: expected det (B, N, C) and map (B, K, C), got {tuple(det_embed.shape)} and "
            f"{tuple(map_embed.shape)}"
        )
    if det_embed.shape[0] != map_embed.shape[0]:
        raise ValueError(f"TopologyAnchoring: batch sizes differ: {det_embed.shape[0]} vs {map_embed.shape[0]}")
    if map_mask is not None and tuple(map_mask.shape) != tuple(map_embed.shape[:2]):
        raise ValueError(
            f"TopologyAnchoring: map_mask expected {tuple(map_embed.shape[:2])}, got {tuple(map_mask.shape)}"
        )


@dataclasses.dataclass
class AnchoredPerception:
    """Both heads' outputs and next memories for one frame.

    Attributes:
        detection: the detection head's output.  map: the map head's output.
        detection_memory / map_memory: temporal state for the next frame.
        detection_extra: every detection layer's predictions (B, E, ...) for the extra queries (None without).
    """

    detection: HeadOutput
    map: HeadOutput
    detection_memory: InstanceMemory
    map_memory: InstanceMemory
    detection_extra: list[DecoderPrediction] | None = None


def run_anchored_heads(
    detection: nn.Module,
    online_map: nn.Module,
    rta: TopologyAnchoring | BidirectionalTopologyAnchoring | None,
    ctx: FrameContext,
    detection_memory: InstanceMemory | None = None,
    map_memory: InstanceMemory | None = None,
    detection_seeds: torch.Tensor | None = None,
    detection_extra: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> AnchoredPerception:
    """Run the detection and map heads (each with a `.decoder: SparseDecoder`) layer by layer with RTA between them.

    rta None gives SparseDrive's parallel heads. A TopologyAnchoring gates detection layer i by map layer i. The
    bidirectional variant also gates map layer i by detection layer i - 1 (nothing at layer 0), so that each
    direction reads features that already exist. detection_seeds (B, S, 11) replace the detection head's last S
    learned anchors; detection_extra = (anchor (B, E, 11), mask (E, E)) adds training-only detection queries
    (SparseDecoder.begin), whose predictions come back apart from the head's output.
    """
    det, mp = _decoder(detection, "detection"), _decoder(online_map, "online_map")
    if det.config.num_layers != mp.config.num_layers:
        raise ValueError(
            f"run_anchored_heads: the heads need the same number of layers, got {det.config.num_layers} (detection) "
            f"and {mp.config.num_layers} (map)"
        )
    extra_anchor, extra_mask = (None, None) if detection_extra is None else detection_extra
    d, m = det.begin(ctx, detection_memory, detection_seeds, extra_anchor, extra_mask), mp.begin(ctx, map_memory)
    for i in range(det.config.num_layers):
        map_gate = None
        if isinstance(rta, BidirectionalTopologyAnchoring) and i > 0:
            det_feature = d.feature
            map_gate = lambda x, f=det_feature: rta.det_to_map(x, f)  # noqa: E731
        m = mp.step(m, ctx, map_gate)
        det_gate = None
        if rta is not None:
            anchor = rta.map_to_det if isinstance(rta, BidirectionalTopologyAnchoring) else rta
            det_gate = lambda x, f=m.feature, a=anchor: a(x, f)  # noqa: E731
        d = det.step(d, ctx, det_gate)
    det_out, det_mem = det.finish(d, ctx)
    map_out, map_mem = mp.finish(m, ctx)
    extra_layers = None if d.extra is None else d.extra.layers
    return AnchoredPerception(det_out, map_out, det_mem, map_mem, extra_layers)


def _decoder(head: nn.Module, name: str) -> SparseDecoder:
    decoder = getattr(head, "decoder", head)
    if not isinstance(decoder, SparseDecoder):
        raise TypeError(f"run_anchored_heads: {name} must be a head with a SparseDecoder `.decoder`")
    return decoder
