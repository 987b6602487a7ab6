"""The whole run's config: `ExperimentConfig` and its top-level sections, and how it round-trips through JSON.

`ExperimentConfig` nests one frozen config per component (object encoder, planner, GameAD modules, losses, training,
camera mode); `to_dict` / `from_dict` round-trip it through JSON, which is how checkpoints and run directories record
what produced them. `from_dict` refuses unknown keys naming their dotted path, reads null as None (a module that is
off) and fills what a partial dict leaves out from the defaults of the section it sits in.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from typing import Any, TypeVar, cast

from gamead.config.camera import CameraConfig
from gamead.config.modules import ModulesConfig
from gamead.types import MOTION_STEPS, PLAN_STEPS


@dataclasses.dataclass(frozen=True)
class ObjectEncoderConfig:
    """Object mode: boxes and polylines from the record -> agent and map tokens (no perception).

    Attributes:
        embed_dim: C, token width.
        hidden_dim: width of the per-point / per-box MLPs.
        position_scale: metres that map to 1.0 at the input of the MLPs (positions are divided by it).
        velocity_scale: m/s that map to 1.0.
        position_noise: std (m) of Gaussian noise on agent centres while training (0 = off).
        yaw_noise: std (rad) of noise on agent yaw while training.
        velocity_noise: std (m/s) of noise on agent velocity while training.
        drop_prob: probability that a real agent is dropped (masked out) while training.
        confidence_noise: while training, agent confidence = 1 - |N(0, confidence_noise)| clamped to [0, 1]; 0 keeps
            the GT confidence of exactly 1.
    """

    embed_dim: int = 64
    hidden_dim: int = 64
    position_scale: float = 50.0
    velocity_scale: float = 10.0
    position_noise: float = 0.0
    yaw_noise: float = 0.0
    velocity_noise: float = 0.0
    drop_prob: float = 0.0
    confidence_noise: float = 0.0


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """The SparseDrive-style motion and planning head.

    Attributes:
        embed_dim: C.
        num_heads: attention heads.
        num_layers: planner layers (temporal, agent-agent, plan-agent, agent-map, FFN, refine).
        ffn_dim: hidden width of the FFNs.
        dropout: attention / FFN dropout.
        motion_modes: A, motion modes per agent.
        motion_steps: agent future steps (12 x 0.5 s).
        plan_modes: plan modes per command (6); P = 3 commands x plan_modes.
        plan_steps: ego plan steps (6 x 0.5 s).
        max_agent_keys: agent-agent attention keys, the most confident agents (SparseDrive: 50).
        max_map_keys: agent-map attention keys, the nearest map elements (SparseDrive: 10).
        rescore: collision-aware rescoring of the command's modes (off: the best-scoring mode as it is; the study
            reports every number with it on and off, `gamead eval --no-rescore`).
        rescore_confidence: collision-aware rescoring, agents with confidence >= this count.
        rescore_motion_modes: collision-aware rescoring checks each agent along its this many most likely motion
            modes, a worst case over them (the paper's minimax reading applied to the check); 1 is SparseDrive's
            rule, the most likely only. Default 3, chosen on validation (results/study_crowd/
            probe_k_decision.md): in closed loop it cut GameAD's collisions 36.0 -> 21.6 % and left the baseline's at
            25.6 %; 6 (every mode) flags every plan mode in 43-46 % of frames. More than motion_modes checks them all.
            Post-processing only, no weights.
        ego_box_scale: collision-aware rescoring, ego box enlargement (4.08 x 1.73 m x 1.1).
        ego_forward_shift: metres the ego box centre sits ahead of the waypoint (the intended 0.5 m).
        use_ego_status: feed the 10-d ego status to the ego token (off by default, as the paper's comparison).
        temporal_queue: L, frames in each tracked agent's instance queue, the keys of its temporal attention
            (SparseDrive: 4; 0 = no agent history). A config saved before this field existed loads with the default:
            its checkpoint's agent temporal attention was trained with every previous-frame agent and the ego as keys
            and now reads the instance queue (same tensors, a new meaning; retrain to compare).
        queue_confidence: an agent enters the instance queue only with confidence > this (SparseDrive: 0.2).
        risk_select: weight of the risk-aware mode choice: each of the command's modes loses this many logits per
            unit of its largest minimax risk over the agents (risk.risk_matrix, in [0, 1]) before rescoring
            (plan_selection.select_plan); 0 (default) = off, SparseDrive's choice. Post-processing only, no weights,
            the same for every variant.
    """

    embed_dim: int = 64
    num_heads: int = 4
    num_layers: int = 1
    ffn_dim: int = 128
    dropout: float = 0.0
    motion_modes: int = 6
    motion_steps: int = MOTION_STEPS
    plan_modes: int = 6
    plan_steps: int = PLAN_STEPS
    max_agent_keys: int = 50
    max_map_keys: int = 10
    rescore: bool = True
    rescore_confidence: float = 0.5
    rescore_motion_modes: int = 3
    ego_box_scale: float = 1.1
    ego_forward_shift: float = 0.5
    use_ego_status: bool = False
    temporal_queue: int = 4
    queue_confidence: float = 0.2
    risk_select: float = 0.0

    def __post_init__(self) -> None:
        if self.temporal_queue < 0:
            raise ValueError(f"config.planner.temporal_queue: expected >= 0, got {self.temporal_queue}")
        if self.rescore_motion_modes < 1:
            raise ValueError(f"config.planner.rescore_motion_modes: expected >= 1, got {self.rescore_motion_modes}")
        if not self.risk_select >= 0:
            raise ValueError(f"config.planner.risk_select: expected >= 0 (0 = off), got {self.risk_select}")


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Loss weights (SparseDrive's terms).

    Attributes:
        motion_cls: motion mode focal loss weight.
        motion_reg: motion L1 weight (cumulative trajectories).
        plan_cls: plan mode focal loss weight.
        plan_reg: plan L1 weight (per-step offsets).
        ego_status: 10-d ego status L1 weight.
        spa_anchor: L1 weight of the winner-takes-all regression of SPA's refined anchors T_bar (the GT command's
            modes, per-step offsets, as plan_reg) to the GT plan; used only when SPA is on. 1.0, plan_reg's weight:
            T_bar seeds the plan queries and the first risk matrix, so it should be a plan in its own right.
        focal_alpha: sigmoid focal loss alpha.
        focal_gamma: sigmoid focal loss gamma.
        aux_layers: also supervise every intermediate layer's refine (deep supervision).
    """

    motion_cls: float = 0.2
    motion_reg: float = 0.2
    plan_cls: float = 0.5
    plan_reg: float = 1.0
    ego_status: float = 1.0
    spa_anchor: float = 1.0
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    aux_layers: bool = True


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation and bookkeeping.

    Attributes:
        steps: optimiser steps.
        batch_size: sequences walked in parallel (per process).
        lr: peak learning rate.
        weight_decay: AdamW weight decay.
        warmup_steps: linear warm-up steps.
        warmup_ratio: learning-rate factor at step 0 of the warm-up.
        min_lr_ratio: cosine floor as a fraction of lr.
        grad_clip: gradient-norm clip.
        amp: bf16 autocast on CUDA, in training and in `gamead eval` (always off on CPU).
        compile: torch.compile the model for training (gamead/device.py `compile_model`; off by default: the first
            steps pay the compilation, and a build that cannot compile is refused with an error naming this field).
        checkpoint_every: steps between atomic checkpoints (the last step always writes one).
        log_every: steps between TensorBoard scalars.
        seed: seed for the model, the sampler and the noise.
        num_workers: DataLoader workers.
    """

    steps: int = 300
    batch_size: int = 4
    lr: float = 3e-4
    weight_decay: float = 1e-3
    warmup_steps: int = 20
    warmup_ratio: float = 1.0 / 3.0
    min_lr_ratio: float = 0.0
    grad_clip: float = 25.0
    amp: bool = True
    compile: bool = False
    checkpoint_every: int = 100
    log_every: int = 10
    seed: int = 0
    num_workers: int = 0


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """Everything one run needs.

    Attributes:
        name: preset name this config came from (informational).
        mode: "object" (boxes + polylines -> object encoder) or "camera" (images -> perception).
        encoder: object encoder settings.
        planner: motion/planning head settings.
        modules: the GameAD modules, each None when off.
        loss: the planner's loss weights.
        train: optimisation settings.
        anchors: path of an anchors .npz (gamead.data.anchors); "" = compute from the training data, or the
            data-free defaults when that fails.
        camera: camera-mode perception and two-stage settings (ignored in object mode).
    """

    name: str = "tiny-object"
    mode: str = "object"
    encoder: ObjectEncoderConfig = ObjectEncoderConfig()
    planner: PlannerConfig = PlannerConfig()
    modules: ModulesConfig = dataclasses.field(default_factory=ModulesConfig)
    loss: LossConfig = LossConfig()
    train: TrainConfig = TrainConfig()
    anchors: str = ""
    camera: CameraConfig = dataclasses.field(default_factory=CameraConfig)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types (tuples as lists, a module that is off as None): what checkpoints and config.json hold."""
        return _json_types(dataclasses.asdict(self))

    @staticmethod
    def from_dict(data: dict[str, Any]) -> ExperimentConfig:
        """The config of a dict in today's nested layout (`gamead.config.migrate_config` reads the older flat one)."""
        return _from_dict(ExperimentConfig, data, "config")

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @staticmethod
    def from_json(text: str) -> ExperimentConfig:
        return ExperimentConfig.from_dict(json.loads(text))

    def replace(self, **changes: Any) -> ExperimentConfig:
        """A copy with fields replaced; `section__field=value` reaches into nested configs at any depth, e.g.
        `train__steps=5`, `modules__spa=None` (SPA off), `camera__detection__bank__num_queries=16`."""
        return _replace(self, {tuple(key.split("__")): value for key, value in changes.items()}, "config")


T = TypeVar("T")


def _replace(obj: T, changes: dict[tuple[str, ...], Any], where: str) -> T:
    """dataclasses.replace along dotted paths (tuples of field names); a whole section given with changes to its
    fields gets both, the changes on top."""
    names = {f.name for f in dataclasses.fields(cast(Any, obj))}
    unknown = sorted({path[0] for path in changes} - names)
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {unknown}; expected some of {sorted(names)}")
    direct = {path[0]: value for path, value in changes.items() if len(path) == 1}
    nested: dict[str, dict[tuple[str, ...], Any]] = {}
    for path, value in changes.items():
        if len(path) > 1:
            nested.setdefault(path[0], {})[path[1:]] = value
    for name, inner in nested.items():
        section = direct.get(name, getattr(obj, name))
        if not dataclasses.is_dataclass(section):
            raise ValueError(f"{where}.{name}: is {section!r}, not a config whose fields can be set (None = off)")
        direct[name] = _replace(section, inner, f"{where}.{name}")
    return cast(T, dataclasses.replace(cast(Any, obj), **direct))


def _from_dict(cls: type[T], data: Any, where: str, base: T | None = None) -> T:
    """Build dataclass `cls` from a dict, recursing into nested configs; unknown keys are an error. The fields the
    dict leaves out come from `base` (the default of the field this section fills), else from cls's defaults."""
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cast(Any, cls))}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {unknown}; expected some of {sorted(fields)}")
    hints = typing.get_type_hints(cls)
    values = {}
    for name, value in data.items():
        default = getattr(base, name) if base is not None else _default(fields[name])
        values[name] = _field_value(hints[name], value, f"{where}.{name}", default)
    return cast(T, dataclasses.replace(cast(Any, base), **values)) if base is not None else cls(**values)


def _field_value(hint: Any, value: Any, where: str, default: Any) -> Any:
    """A JSON value as the field typed `hint` holds it: a nested config, None for null where the field may be None,
    a tuple for a JSON list in a tuple field, anything else as it is."""
    arms = typing.get_args(hint) if isinstance(hint, types.UnionType) else (hint,)
    optional = type(None) in arms
    if value is None and optional:
        return None
    configs: list[Any] = [arm for arm in arms if dataclasses.is_dataclass(arm)]
    if configs:
        if not isinstance(value, dict):
            expected = "a JSON object or null (off)" if optional else "a JSON object"
            raise ValueError(f"{where}: expected {expected}, got {type(value).__name__}")
        kind = configs[0]
        return _from_dict(kind, value, where, default if isinstance(default, kind) else None)
    if any(typing.get_origin(arm) is tuple for arm in arms) and isinstance(value, list):
        return tuple(value)
    return value


def _json_types(value: Any) -> Any:
    if isinstance(value, dict):
        return {key: _json_types(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_json_types(item) for item in value]
    return value


def _default(field: dataclasses.Field) -> Any:
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return None if field.default is dataclasses.MISSING else field.default
