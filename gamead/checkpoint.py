"""Checkpoints: what `gamead train` saves, how any reader loads them, and the model they rebuild.

A checkpoint is one `torch.save`d dict of plain tensors / dicts / lists / numbers, so that `torch.load(...,
weights_only=True)` reads it: the model's state dict, the config (`ExperimentConfig.to_dict`), the step, and for an
exact resume the optimizer, scheduler, sampler position, torch RNG states and the carried memory
(`Memory.to_state`). Evaluation, closed loop, the demo and `--init` read only `REQUIRED_KEYS`; a model is rebuilt
from the config, with the planner's k-means anchors taken from its own buffers.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gamead.config import ExperimentConfig, migrate_config
from gamead.model import GameAD, build_model
from gamead.outputs import Memory

CHECKPOINT = "checkpoint.pt"
"""File name of a run directory's checkpoint."""

REQUIRED_KEYS: tuple[str, ...] = ("model", "config", "step")
"""What every gamead checkpoint holds (evaluation, closed loop and `--init` read only these)."""
RESUME_KEYS: tuple[str, ...] = (*REQUIRED_KEYS, "optimizer", "scheduler", "epoch", "position", "rng", "memory")
"""What a resume reads besides."""


def checkpoint_state(
    model: GameAD,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    step: int,
    epoch: int,
    position: int,
    memory: Memory,
    cfg: ExperimentConfig,
) -> dict[str, Any]:
    """Everything a resume needs, as weights_only-loadable plain containers."""
    rng: dict[str, Any] = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        rng["cuda"] = torch.cuda.get_rng_state_all()
    return {
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "step": step,
        "epoch": epoch,
        "position": position,
        "rng": rng,
        "memory": memory.to_state(),
        "config": cfg.to_dict(),
    }


def load_checkpoint(path: str | os.PathLike, keys: Sequence[str] = REQUIRED_KEYS) -> dict[str, Any]:
    """torch.load with weights_only=True; names the file when it is missing, unreadable or lacks one of `keys`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(f"{path}: not a readable gamead checkpoint ({_load_failure(err)})") from err
    missing = [key for key in keys if key not in state] if isinstance(state, dict) else list(keys)
    if missing:
        raise ValueError(f"{path}: not a gamead checkpoint (missing keys {missing})")
    return state


def _load_failure(err: BaseException) -> str:
    """One line for why torch.load refused a file, without torch's advice to load it with weights_only=False (which
    would run whatever code a pickle carries)."""
    text = str(err)
    if "Weights only load failed" in text or "weights_only" in text:
        return "it holds pickled Python objects; a gamead checkpoint holds only tensors and plain values"
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    if not lines or not any(c.isalpha() for c in lines[0]):  # an unpickler's bare byte code says nothing
        return f"not a torch file: {type(err).__name__}"
    return lines[0]


def checkpoint_config(state: dict[str, Any], path: str | os.PathLike) -> ExperimentConfig:
    """The ExperimentConfig a checkpoint was trained with (one saved in the flat layout of before the nesting is
    migrated); a ValueError naming the file when it is not one."""
    try:
        return ExperimentConfig.from_dict(migrate_config(state["config"]))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: its config is not a gamead ExperimentConfig ({err})") from err


def model_from_checkpoint(path: str | os.PathLike) -> tuple[GameAD, ExperimentConfig, dict[str, Any]]:
    """Rebuild the model of a checkpoint (anchors come from its buffers) and load its weights."""
    state = load_checkpoint(path)
    cfg = checkpoint_config(state, path)
    model = build_model(cfg, ArrayAnchors(state["model"]))
    model.load_state_dict(state["model"])
    return model, cfg, state


@dataclasses.dataclass
class ArrayAnchors:
    """The planner's anchor arrays taken from a model state dict's buffers, to build the model it came from (the
    perception anchors are learned parameters, loaded with the rest of the state)."""

    state: dict[str, torch.Tensor]

    @property
    def motion(self) -> np.ndarray:
        """(classes, A, Tm, 2)."""
        return self.state["planner.motion_anchors"].numpy()

    @property
    def planning(self) -> np.ndarray:
        """(commands, modes, Tp, 2)."""
        return self.state["planner.plan_anchors"].numpy()


def initialise_weights(model: GameAD, init: str | os.PathLike | None = None) -> list[str]:
    """Start-of-run weights: the encoder's pretrained parts (camera mode: `camera.backbone.weights`), then the
    weights of checkpoint `init` (camera training stage 2 from a stage-1 run).

    `init` is a `gamead train` checkpoint.pt; every tensor of the model must be in it except the planner's (a stage-1
    run has none), and shapes must agree. Returns the names left at their initial values.
    """
    model.encoder.load_pretrained()
    if init is None:
        return []
    path = str(init)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"--init: no such checkpoint {path!r}")
    state = torch.load(path, map_location="cpu", weights_only=True)
    state = state.get("model", state) if isinstance(state, dict) else state
    own = model.state_dict()
    bad = [k for k, v in state.items() if k in own and own[k].shape != v.shape]
    if bad:
        raise ValueError(f"{path}: tensors with other shapes than the model's: {bad[:5]} (another preset?)")
    missing = [k for k in own if k not in state]
    lacking = [k for k in missing if not k.startswith("planner.")]
    if lacking:
        raise ValueError(
            f"{path}: lacks encoder tensors (expected a checkpoint of the same mode), first: {lacking[:5]}"
        )
    model.load_state_dict({k: v for k, v in state.items() if k in own}, strict=False)
    return missing
