"""GameAD = an input encoder (object mode here; camera perception elsewhere) + the motion/planning head.

`outputs, memory = model(batch, memory)`: temporal state is passed in and returned, reset per batch slot by
`batch.is_first` (DESIGN "Conventions"). Every GameAD module is switched by `config.ModulesConfig`; all off gives the
SparseDrive baseline (REFERENCE section 6).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from gamead.config import ExperimentConfig
from gamead.planning.motion_planner import MotionPlanner, PlannerMemory, PlannerOutput
from gamead.planning.object_encoder import ObjectEncoder
from gamead.types import AGENT_CLASSES, Batch


class GameAD(nn.Module):
    """The composed model: `GameAD(encoder=ObjectEncoder(...), planner=MotionPlanner(...))`."""

    def __init__(self, encoder: ObjectEncoder, planner: MotionPlanner) -> None:
        super().__init__()
        self.encoder = encoder
        self.planner = planner

    def forward(self, batch: Batch, memory: PlannerMemory | None = None) -> tuple[PlannerOutput, PlannerMemory]:
        tokens = self.encoder(batch)
        return self.planner(tokens, batch, memory)

    def empty_memory(self, batch_size: int, device: torch.device | str = "cpu") -> PlannerMemory:
        return self.planner.empty_memory(batch_size, device)

    def memory_from_state(self, state: dict[str, Any]) -> PlannerMemory:
        """Inverse of PlannerMemory.to_state for this model (knows RCES's memory type when RCES is on)."""
        plan_cls = None
        if self.planner.rces is not None:
            from gamead.planning.equilibrium import PlanMemory

            plan_cls = PlanMemory
        return PlannerMemory.from_state(state, plan_cls)


def anchor_arrays(anchors: Any | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(motion (classes, 6, 12, 2), planning (3, 6, 6, 2)) from a gamead.data.anchors.Anchors, or its defaults."""
    if anchors is None:
        from gamead.data.anchors import default_anchors

        anchors = default_anchors()
    motion, planning = np.asarray(anchors.motion), np.asarray(anchors.planning)
    if motion.shape[0] != len(AGENT_CLASSES):
        raise ValueError(f"anchors.motion: expected {len(AGENT_CLASSES)} classes first, got shape {motion.shape}")
    return motion, planning


def build_model(cfg: ExperimentConfig, anchors: Any | None = None) -> GameAD:
    """Build the model a config describes. `anchors`: an Anchors record (None: the data-free defaults).

    mode "camera" builds perception/sparse_perception.py's CameraGameAD (same call signature, memory and checkpoint
    layout; stage 1 has no planner).
    """
    if cfg.mode == "camera":
        from gamead.perception.sparse_perception import build_camera_model

        return build_camera_model(cfg, anchors)  # type: ignore[return-value]
    if cfg.mode != "object":
        raise ValueError(f"config.mode: expected 'object' or 'camera', got {cfg.mode!r}")
    if cfg.encoder.embed_dim != cfg.planner.embed_dim:
        raise ValueError(
            f"config: encoder.embed_dim ({cfg.encoder.embed_dim}) must equal "
            f"planner.embed_dim ({cfg.planner.embed_dim})"
        )
    motion, planning = anchor_arrays(anchors)
    planner = MotionPlanner(
        cfg.planner, cfg.modules, torch.as_tensor(motion, dtype=torch.float32), torch.as_tensor(planning)
    )
    return GameAD(encoder=ObjectEncoder(cfg.encoder), planner=planner)
