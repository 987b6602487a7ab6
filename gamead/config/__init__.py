"""Frozen configuration dataclasses, one per component, nested as the model is (detectron2 style), and the presets.

Configs are built only at the entry point (`gamead train`, the benches, the tests) and handed down as small pieces:
the object encoder gets an `ObjectEncoderConfig`, the planner a `PlannerConfig` and the GameAD modules' configs, each
perception head its own config. The tree, with the file each part lives in:

    ExperimentConfig                  experiment.py: name, mode, anchors, and
      encoder: ObjectEncoderConfig    experiment.py
      planner: PlannerConfig          experiment.py
      modules: ModulesConfig          modules.py: each module's config, None = off (all None: the SparseDrive baseline)
        spa: SPAConfig | None
        mrsa: MRSAConfig | None         risk: RiskConfig
        rces: RCESConfig | None
        rta: RTAConfig | None           (camera mode)
      loss: LossConfig                experiment.py
      train: TrainConfig              experiment.py
      camera: CameraConfig            camera.py
        backbone: BackboneConfig
        decoder: DecoderConfig
        detection: DetectionConfig      bank: InstanceBankConfig, loss: DetectionLossConfig, denoise: DenoiseConfig
        map: MapConfig                  bank: InstanceBankConfig, loss: MapLossConfig

A config holds what only its component reads; a width shared with the component's parent (C, heads, FFN width) has
one home, the parent's config, and is handed down as a plain argument. A whole `ExperimentConfig` round-trips through
JSON (`to_dict` / `from_dict`); migration.py reads the flat layout saved before the nesting. Presets and
`get_config`: presets.py.
"""

from gamead.config.camera import (
    REFERENCE_MATCH_WEIGHTS,
    Aux2DConfig,
    BackboneConfig,
    CameraConfig,
    DecoderConfig,
    DenoiseConfig,
    DepthConfig,
    DetectionConfig,
    DetectionLossConfig,
    InstanceBankConfig,
    MapConfig,
    MapLossConfig,
)
from gamead.config.experiment import ExperimentConfig, LossConfig, ObjectEncoderConfig, PlannerConfig, TrainConfig
from gamead.config.migration import migrate_config
from gamead.config.modules import ModulesConfig, MRSAConfig, RCESConfig, RiskConfig, RTAConfig, SPAConfig
from gamead.config.presets import PRESETS, get_config, paper_camera, paper_object, tiny_camera, tiny_object

__all__ = [
    "PRESETS",
    "REFERENCE_MATCH_WEIGHTS",
    "Aux2DConfig",
    "BackboneConfig",
    "CameraConfig",
    "DecoderConfig",
    "DenoiseConfig",
    "DepthConfig",
    "DetectionConfig",
    "DetectionLossConfig",
    "ExperimentConfig",
    "InstanceBankConfig",
    "LossConfig",
    "MRSAConfig",
    "MapConfig",
    "MapLossConfig",
    "ModulesConfig",
    "ObjectEncoderConfig",
    "PlannerConfig",
    "RCESConfig",
    "RTAConfig",
    "RiskConfig",
    "SPAConfig",
    "TrainConfig",
    "get_config",
    "migrate_config",
    "paper_camera",
    "paper_object",
    "tiny_camera",
    "tiny_object",
]
