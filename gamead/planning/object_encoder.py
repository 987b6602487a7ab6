"""Object mode: GT boxes and map polylines from the record -> agent and map tokens for the planner.

Each agent's box (x, y, z, log l, log w, log h, sin yaw, cos yaw) and velocity go through an MLP, plus a class
embedding; each map polyline (20 x 2 points) goes through a small PointNet (shared point MLP, max-pool) plus a class
embedding. While training, optional noise on position, yaw and velocity and random drop-out of agents stand in for
perception errors; agent confidence is 1 for GT (or a noised score), and it weights MRSA's risk matrix
(paper eq. R_pk <- R_pk * clamp(s_k, 0, 1)).
"""

from __future__ import annotations

import enum
from typing import Any, ClassVar

import torch
from torch import nn

from gamead.config import ObjectEncoderConfig
from gamead.outputs import ObjectTokens
from gamead.types import AGENT_CLASSES, MAP_CLASSES, Batch, BoxIndex


class AgentFeatureIndex(enum.IntEnum):
    """Columns of the agent box features fed to the agent MLP."""

    X = 0
    Y = 1
    Z = 2
    LOG_LENGTH = 3
    LOG_WIDTH = 4
    LOG_HEIGHT = 5
    SIN_YAW = 6
    COS_YAW = 7
    VX = 8
    VY = 9


AGENT_FEATURE_DIM = len(AgentFeatureIndex)


def _mlp(inp: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(inp, hidden), nn.ReLU(), nn.LayerNorm(hidden), nn.Linear(hidden, out), nn.LayerNorm(out)
    )


class ObjectEncoder(nn.Module):
    """Boxes, velocities and polylines -> tokens.

    The encoder contract of gamead/model.py: `tokens, perception, memory = encoder(batch, memory)`; object mode has
    no perception outputs and no temporal state, so both are None.
    """

    needs_images: ClassVar[bool] = False
    """Reads no camera images (the store is loaded without them)."""

    def __init__(self, cfg: ObjectEncoderConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c, h = cfg.embed_dim, cfg.hidden_dim
        self.agent_mlp = _mlp(AGENT_FEATURE_DIM, h, c)
        self.agent_class_embed = nn.Embedding(len(AGENT_CLASSES), c)
        self.point_mlp = nn.Sequential(nn.Linear(2, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU())
        self.map_mlp = _mlp(h + 2, h, c)
        self.map_class_embed = nn.Embedding(len(MAP_CLASSES), c)

    def forward(self, batch: Batch, memory: None = None) -> tuple[ObjectTokens, None, None]:
        boxes = batch.agent_boxes
        pos = boxes[..., BoxIndex.X : BoxIndex.Y + 1]  # (B, N, 2)
        yaw = boxes[..., BoxIndex.YAW]
        vel = batch.agent_velocity
        mask = batch.agent_mask
        confidence = mask.float()
        if self.training:
            pos, yaw, vel, mask, confidence = self._perturb(pos, yaw, vel, mask)
        feat = self._agent_features(boxes, pos, yaw, vel)
        agent_feat = self.agent_mlp(feat) + self.agent_class_embed(batch.agent_class)  # (B, N, C)
        agent_feat = agent_feat * mask[..., None]
        map_feat, centre = self._map_tokens(batch)
        tokens = ObjectTokens(
            agent_feat=agent_feat,
            agent_pos=pos,
            agent_yaw=yaw,
            agent_velocity=vel,
            agent_size=boxes[..., BoxIndex.LENGTH : BoxIndex.WIDTH + 1],
            agent_class=batch.agent_class,
            agent_track_id=torch.where(mask, batch.agent_track_id, torch.full_like(batch.agent_track_id, -1)),
            agent_confidence=confidence * mask,
            agent_mask=mask,
            map_feat=map_feat,
            map_centre=centre,
            map_mask=batch.map_mask,
        )
        return tokens, None, None

    def parameter_groups(self, lr: float) -> list[dict[str, Any]]:
        """AdamW groups of the encoder's parameters: one, at lr."""
        return [{"params": [p for p in self.parameters() if p.requires_grad], "lr": lr}]

    def load_pretrained(self) -> None:
        """Nothing to load: object mode has no pretrained parts."""

    def _agent_features(
        self, boxes: torch.Tensor, pos: torch.Tensor, yaw: torch.Tensor, vel: torch.Tensor
    ) -> torch.Tensor:
        """(B, N, AGENT_FEATURE_DIM) in AgentFeatureIndex order, positions and speeds scaled to about unit range."""
        size = boxes[..., BoxIndex.LENGTH : BoxIndex.HEIGHT + 1].clamp_min(1e-2).log()  # (B, N, 3)
        z = boxes[..., BoxIndex.Z : BoxIndex.Z + 1]
        return torch.cat(
            [
                pos / self.cfg.position_scale,
                z / self.cfg.position_scale,
                size,
                torch.sin(yaw)[..., None],
                torch.cos(yaw)[..., None],
                vel / self.cfg.velocity_scale,
            ],
            -1,
        )

    def _map_tokens(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """PointNet over each polyline: points relative to the centre, max-pooled, plus the scaled centre."""
        pts = batch.map_polylines  # (B, K, L, 2)
        centre = pts.mean(-2)  # (B, K, 2)
        local = self.point_mlp((pts - centre[..., None, :]) / 10.0)  # (B, K, L, H)
        pooled = torch.cat([local.amax(-2), centre / self.cfg.position_scale], -1)  # (B, K, H + 2)
        feat = self.map_mlp(pooled) + self.map_class_embed(batch.map_class)  # (B, K, C)
        return feat * batch.map_mask[..., None], centre

    def _perturb(
        self, pos: torch.Tensor, yaw: torch.Tensor, vel: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        """Training-time noise and agent drop-out (draws from the global torch RNG, saved in checkpoints)."""
        cfg = self.cfg
        if cfg.position_noise > 0:
            pos = pos + torch.randn_like(pos) * cfg.position_noise
        if cfg.yaw_noise > 0:
            yaw = yaw + torch.randn_like(yaw) * cfg.yaw_noise
        if cfg.velocity_noise > 0:
            vel = vel + torch.randn_like(vel) * cfg.velocity_noise
        if cfg.drop_prob > 0:
            mask = mask & (torch.rand(mask.shape, device=mask.device) >= cfg.drop_prob)
        confidence = mask.float()
        if cfg.confidence_noise > 0:
            noise = torch.randn(mask.shape, device=mask.device).abs() * cfg.confidence_noise
            confidence = (1.0 - noise).clamp(0.0, 1.0) * mask
        return pos, yaw, vel, mask, confidence
