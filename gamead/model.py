"""GameAD = an input encoder + the motion/planning head, one model for both input modes.

`outputs, memory = model(batch, memory)`: temporal state is passed in and returned, reset per batch slot by
`batch.is_first` (docs/architecture.md, "Conventions"). Both encoders keep one contract,

    tokens, perception, encoder_memory = encoder(batch, encoder_memory)

- object mode: `ObjectEncoder` (gamead/planning/object_encoder.py), the record's boxes and polylines -> tokens; no
  perception outputs, no memory (both None);
- camera mode: `SparsePerception` (gamead/perception/sparse_perception.py), the six cameras -> detection + online map
  (+ RTA) -> tokens, with the detection / map outputs and both heads' instance memories;

and the planner (gamead/planning/motion_planner.py) turns the tokens into plans. The model returns one `Outputs` and
one `Memory` (gamead/outputs.py) in both modes. Every GameAD module has its config in `config.ModulesConfig`, None
when it is off; all off gives the SparseDrive baseline. Camera training stage 1 has no planner
(`planner=None`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from gamead.config import ExperimentConfig
from gamead.device import apply_channels_last
from gamead.outputs import Memory, Outputs
from gamead.perception.sparse_perception import SparsePerception
from gamead.planning.motion_planner import MotionPlanner
from gamead.planning.object_encoder import ObjectEncoder
from gamead.types import AGENT_CLASSES, Batch

if TYPE_CHECKING:
    from gamead.data.anchors import TrajectoryAnchors

Encoder = ObjectEncoder | SparsePerception
"""The two encoders (module docstring: the contract they share)."""


class GameAD(nn.Module):
    """The composed model: `GameAD(encoder=ObjectEncoder(...) or SparsePerception(...), planner=MotionPlanner(...))`.

    Checkpoints keep the encoder's tensors under `encoder.` and the planner's under `planner.` (its anchor buffers at
    `planner.motion_anchors` / `planner.plan_anchors`, which `gamead.checkpoint` rebuilds a model from).
    """

    def __init__(self, encoder: Encoder, planner: MotionPlanner | None) -> None:
        super().__init__()
        self.encoder = encoder
        self.planner = planner

    @property
    def needs_images(self) -> bool:
        """Whether the model reads the batch's camera images (load the store / render the world with cameras)."""
        return self.encoder.needs_images

    def forward(self, batch: Batch, memory: Memory | None = None) -> tuple[Outputs, Memory]:
        memory = memory or Memory()
        tokens, perception, perception_memory = self.encoder(batch, memory.perception)
        planner_out, planner_memory = None, None
        if self.planner is not None:
            planner_out, planner_memory = self.planner(tokens, batch, memory.planner)
        return Outputs(tokens, perception, planner_out), Memory(perception_memory, planner_memory)

    def empty_memory(self, batch_size: int, device: torch.device | str = "cpu") -> Memory:
        """The memory of `batch_size` slots before their first frame."""
        planner = None if self.planner is None else self.planner.empty_memory(batch_size, device)
        return Memory(None, planner)

    def memory_from_state(self, state: dict[str, Any]) -> Memory:
        """Inverse of Memory.to_state, checked against this model (a planner and RCES where the memory has them)."""
        memory = Memory.from_state(state)
        if memory.planner is not None:
            if self.planner is None:
                raise ValueError("GameAD.memory_from_state: the state holds planner memory, the model has no planner")
            if memory.planner.plan is not None and self.planner.rces is None:
                raise ValueError("GameAD.memory_from_state: the state holds RCES plan memory but RCES is off")
        return memory

    def parameter_groups(self, lr: float) -> list[dict[str, Any]]:
        """AdamW groups: the encoder's (camera mode: its ResNet trunk in a second, slower group), with the planner's
        parameters in the first group at lr (so that the loop's logged lr is train.lr)."""
        groups = self.encoder.parameter_groups(lr)
        if self.planner is not None:
            groups[0]["params"] += [p for p in self.planner.parameters() if p.requires_grad]
        return groups


def place_model(model: GameAD, cfg: ExperimentConfig, device: str | torch.device) -> GameAD:
    """Move `model` to `device` and set its memory layout there: in camera mode on CUDA with
    `camera.backbone.channels_last`, the image encoder's weights become channels_last (gamead/device.py); on CPU
    only the move. Returns the model (moved in place, as nn.Module.to does)."""
    model = model.to(device)
    if cfg.mode == "camera":
        if not isinstance(model.encoder, SparsePerception):
            name = type(model.encoder).__name__
            raise TypeError(f"place_model: camera mode needs a SparsePerception encoder, not {name}")
        apply_channels_last(model.encoder.image_encoder, device, cfg.camera.backbone.channels_last)
    return model


def anchor_arrays(anchors: TrajectoryAnchors | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(motion (classes, 6, 12, 2), planning (3, 6, 6, 2)) from a gamead.data.anchors.Anchors, or its defaults."""
    if anchors is None:
        from gamead.data.anchors import default_anchors

        anchors = default_anchors()
    motion, planning = np.asarray(anchors.motion), np.asarray(anchors.planning)
    if motion.shape[0] != len(AGENT_CLASSES):
        raise ValueError(f"anchors.motion: expected {len(AGENT_CLASSES)} classes first, got shape {motion.shape}")
    return motion, planning


def build_planner(cfg: ExperimentConfig, anchors: TrajectoryAnchors | None = None) -> MotionPlanner:
    """The motion planner of a config, seeded with the anchors' k-means motion and planning trajectories."""
    motion, planning = anchor_arrays(anchors)
    modules = cfg.modules
    return MotionPlanner(
        cfg.planner, torch.as_tensor(motion, dtype=torch.float32), torch.as_tensor(planning),
        spa=modules.spa, mrsa=modules.mrsa, rces=modules.rces,
    )  # fmt: skip


def build_model(cfg: ExperimentConfig, anchors: TrajectoryAnchors | None = None) -> GameAD:
    """Build the model a config describes. `anchors`: an Anchors record (None: the data-free defaults).

    `cfg.mode` picks the encoder here, and only here. The parts are created in the order the two model classes
    before the merge created them (object mode: planner first; camera mode: encoder first), so that a seed gives
    the same weights as it did then.
    """
    if cfg.mode == "object":
        if cfg.encoder.embed_dim != cfg.planner.embed_dim:
            raise ValueError(
                f"config: encoder.embed_dim ({cfg.encoder.embed_dim}) must equal "
                f"planner.embed_dim ({cfg.planner.embed_dim})"
            )
        planner = build_planner(cfg, anchors)
        return GameAD(encoder=ObjectEncoder(cfg.encoder), planner=planner)
    if cfg.mode == "camera":
        end_to_end = cfg.camera.stage == 2
        encoder = SparsePerception(
            cfg.camera, cfg.planner.embed_dim, rta=cfg.modules.rta, anchors=anchors, planner_tokens=end_to_end
        )
        return GameAD(encoder=encoder, planner=build_planner(cfg, anchors) if end_to_end else None)
    raise ValueError(f"config.mode: expected 'object' or 'camera', got {cfg.mode!r}")
