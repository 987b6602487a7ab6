"""The named presets, and `get_config`: a preset by name or a config JSON file by path.

Presets: `tiny-object` (CPU, trains in minutes), `small-object` (3 planner layers, C = 128: the issue-12 study),
`paper-object` (SparseDrive-S scale head, object input),
`tiny-camera` (CPU camera mode, the suite's), `small-camera` (the CPU camera recipe at 352 x 128 that is meant to
see held-out scenes) and `paper-camera` (SparseDrive-S sizes). Others add presets with `PRESETS[name] = factory`.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from gamead.config.camera import (
    REFERENCE_MATCH_WEIGHTS,
    Aux2DConfig,
    BackboneConfig,
    CameraConfig,
    DecoderConfig,
    DepthConfig,
    DetectionConfig,
    DetectionLossConfig,
    InstanceBankConfig,
    MapConfig,
)
from gamead.config.experiment import ExperimentConfig, ObjectEncoderConfig, PlannerConfig, TrainConfig
from gamead.config.migration import migrate_config


def tiny_object() -> ExperimentConfig:
    """CPU preset that trains in minutes: C = 64, one planner layer."""
    return ExperimentConfig(name="tiny-object")


def paper_object() -> ExperimentConfig:
    """SparseDrive-S head scale (C = 256, 8 heads, 3 layers) on object input."""
    width = 256
    return ExperimentConfig(
        name="paper-object",
        encoder=ObjectEncoderConfig(embed_dim=width, hidden_dim=256, position_noise=0.2, yaw_noise=0.05,
                                    velocity_noise=0.2, drop_prob=0.05),
        planner=PlannerConfig(embed_dim=width, num_heads=8, num_layers=3, ffn_dim=1024, dropout=0.1),
        train=TrainConfig(steps=20000, batch_size=16, lr=3e-4, warmup_steps=500, checkpoint_every=1000,
                          log_every=50),
    )  # fmt: skip


def small_object() -> ExperimentConfig:
    """The study's preset: SparseDrive's 3 planner layers (so the risk sees predicted motion after layer
    0) at C = 128, 4 heads, object input; trains on CPU in about an hour."""
    width = 128
    return ExperimentConfig(
        name="small-object",
        encoder=ObjectEncoderConfig(embed_dim=width, hidden_dim=128),
        planner=PlannerConfig(embed_dim=width, num_heads=4, num_layers=3, ffn_dim=256),
        train=TrainConfig(steps=3000, batch_size=8, lr=3e-4, warmup_steps=100, checkpoint_every=500, log_every=25),
    )  # fmt: skip


WORLD_TARGET_RANGE = 30.0
"""Metres: detection targets of the world-sized camera presets (a car at 50 m is 3.8 px tall at 176 x 64; the
evaluation counts boxes within 30 m). paper-camera keeps SparseDrive's 50 m for nuScenes."""


def reference_decoder(**sizes: Any) -> DecoderConfig:
    """A decoder with Sparse4D's details: layer 0 without attention, anchors kept in the graph between layers and the
    FFN's pre-norm; `sizes` are the other DecoderConfig fields."""
    return DecoderConfig(first_layer_attention=False, detach_anchors=False, ffn_pre_norm=True, **sizes)


def seeing_camera(queries: int, temporal: int, layers: int = 2, **camera: Any) -> CameraConfig:
    """The recipe for a from-scratch camera detector (results/camera_levers/levers_300.md): targets within
    30 m, the 2D centre head seeding half the detection queries from its peaks (the lever that moved the two-scene fit:
    car AP +0.13 to +0.15 at each of 3 seeds), and the details aligned with Sparse4D / SparseDrive, which the fit
    found neutral or slightly negative (depth and the memory gate -0.004 to -0.033): the dense depth branch, a
    temporal memory carrying only instances scoring >= 0.2, the matching weights, layer 0 without attention,
    anchors kept in the graph, and the FFN's pre-norm (car AP +0.015, +0.004, +0.023 at 3 seeds of the fit,
    results/camera_levers/recipe_levers_300.md)."""
    return CameraConfig(
        decoder=reference_decoder(num_layers=layers),
        detection=DetectionConfig(
            bank=InstanceBankConfig(num_queries=queries, num_temporal=temporal, memory_threshold=0.2),
            loss=DetectionLossConfig(target_range=WORLD_TARGET_RANGE, match_code_weights=REFERENCE_MATCH_WEIGHTS),
        ),
        dense_depth=DepthConfig(),
        aux2d=Aux2DConfig(seed_fraction=0.5),
        **camera,
    )


def tiny_camera() -> ExperimentConfig:
    """CPU camera preset (the suite's): ResNet-18, FPN 64, 128x352 input, 100 detection / 20 map queries, 2 decoder
    layers, with the from-scratch recipe (seeing_camera) and the cosine floor at 1e-3 of the peak."""
    return ExperimentConfig(
        name="tiny-camera",
        mode="camera",
        camera=seeing_camera(100, 50),
        train=TrainConfig(steps=300, batch_size=2, lr=3e-4, warmup_steps=20, min_lr_ratio=1e-3, checkpoint_every=50),
    )


def small_camera() -> ExperimentConfig:
    """The CPU camera preset at 352 x 128 for held-out training: tiny-camera's recipe with 3 decoder
    layers and 200 detection / 30 map queries."""
    return ExperimentConfig(
        name="small-camera",
        mode="camera",
        camera=seeing_camera(200, 100, layers=3, image_height=128, image_width=352,
                             map=MapConfig(bank=InstanceBankConfig(num_queries=30, num_temporal=10))),
        train=TrainConfig(steps=20000, batch_size=2, lr=3e-4, warmup_steps=200, min_lr_ratio=1e-3,
                          checkpoint_every=250, log_every=25),
    )  # fmt: skip


def paper_camera() -> ExperimentConfig:
    """SparseDrive-S sizes: ResNet-50, 256x704, FPN 256, 900 / 100 queries, 6 layers; 3-layer C = 256 planner; and
    the reference's details: layer 0 without attention, anchors kept in the graph, the FFN's pre-norm, Sparse4D's
    matching weights, the dense depth branch (weight 0.2) and the cosine floor at 1e-3 of the peak. Its targets stay
    SparseDrive's (within 50 m, no 2D head, no memory gate)."""
    width = 256
    paper = paper_object()
    return dataclasses.replace(
        paper,
        name="paper-camera",
        mode="camera",
        encoder=ObjectEncoderConfig(embed_dim=width, hidden_dim=256),
        camera=CameraConfig(
            embed_dim=width, image_height=256, image_width=704,
            backbone=BackboneConfig(depth=50, grad_checkpoint=True),
            decoder=reference_decoder(num_heads=8, num_layers=6, ffn_dim=1024, dropout=0.1, num_groups=8),
            detection=DetectionConfig(bank=InstanceBankConfig(num_queries=900, num_temporal=600), num_learned_points=6,
                                      loss=DetectionLossConfig(match_code_weights=REFERENCE_MATCH_WEIGHTS)),
            map=MapConfig(bank=InstanceBankConfig(num_queries=100, num_temporal=33), num_learned_points=3,
                          num_heights=5),
            dense_depth=DepthConfig(),
        ),
        train=TrainConfig(steps=20000, batch_size=8, lr=3e-4, warmup_steps=500, min_lr_ratio=1e-3,
                          checkpoint_every=1000, log_every=50),
    )  # fmt: skip


PRESETS: dict[str, Callable[[], ExperimentConfig]] = {
    "tiny-object": tiny_object,
    "small-object": small_object,
    "paper-object": paper_object,
    "tiny-camera": tiny_camera,
    "small-camera": small_camera,
    "paper-camera": paper_camera,
}
"""Named presets."""


def get_config(name: str) -> ExperimentConfig:
    """A preset by name, or a config JSON file's path (the flat layout of older files is migrated)."""
    if name in PRESETS:
        return PRESETS[name]()
    if os.path.isfile(name):
        try:
            data = json.loads(Path(name).read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"{name}: expected a config JSON file, not valid JSON: {err}") from err
        if not isinstance(data, dict):
            raise ValueError(f"{name}: expected a JSON object of config sections, got {type(data).__name__}")
        try:
            return ExperimentConfig.from_dict(migrate_config(data))
        except (TypeError, ValueError) as err:
            raise ValueError(f"{name}: {err}") from err
    raise ValueError(f"config: unknown preset {name!r}; expected one of {sorted(PRESETS)} or a .json path")
