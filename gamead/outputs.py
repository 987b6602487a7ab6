"""The model's tokens, outputs and temporal memory: typed containers that every layer may import.

`outputs, memory = model(batch, memory)` (gamead/model.py) returns one `Outputs` and one `Memory` in both input modes:

- an encoder turns the batch into `ObjectTokens` for the planner: the object encoder from the record's boxes and
  polylines (object mode, gamead/planning/object_encoder.py), or the sparse perception from the cameras (camera mode,
  gamead/perception/sparse_perception.py), which also returns its detection / map outputs (`PerceptionOutput`) and
  instance memories (`PerceptionMemory`);
- the motion planner (gamead/planning/motion_planner.py) turns the tokens into a `PlannerOutput` and its
  `PlannerMemory` (with RCES's `PlanMemory`).

Everything is in the canonical ego frame of the current keyframe unless an attribute says otherwise; shape letters as
in gamead/types.py. Temporal state is explicit and detached: it goes in and comes out, never cached on a module.
Memories turn into plain tensors / dicts / None (`to_state`) for checkpoints loadable with
`torch.load(weights_only=True)`, and back (`Memory.from_state`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch

# --- the planner's input --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class ObjectTokens:
    """Agent and map tokens in the canonical ego frame of the current keyframe.

    Attributes:
        agent_feat: (B, N, C) agent tokens.
        agent_pos: (B, N, 2) centres (m), after any training noise.
        agent_yaw: (B, N) headings (rad).
        agent_velocity: (B, N, 2) m/s.
        agent_size: (B, N, 2) length, width (m).
        agent_class: (B, N) int64 index into AGENT_CLASSES.
        agent_track_id: (B, N) int64, -1 for padding.
        agent_confidence: (B, N) in [0, 1]; 0 for padded / dropped agents.
        agent_mask: (B, N) bool, real and not dropped.
        map_feat: (B, K, C) map tokens.
        map_centre: (B, K, 2) mean point of each polyline (m).
        map_mask: (B, K) bool real elements.
        ego_feat: optional (B, C) image feature of the ego, added to the planner's ego token (camera mode: pooled
            from the front camera's stride-32 map, perception/sparse_perception.py); None in object mode.
    """

    agent_feat: torch.Tensor
    agent_pos: torch.Tensor
    agent_yaw: torch.Tensor
    agent_velocity: torch.Tensor
    agent_size: torch.Tensor
    agent_class: torch.Tensor
    agent_track_id: torch.Tensor
    agent_confidence: torch.Tensor
    agent_mask: torch.Tensor
    map_feat: torch.Tensor
    map_centre: torch.Tensor
    map_mask: torch.Tensor
    ego_feat: torch.Tensor | None = None


# --- the motion planner ---------------------------------------------------------------------------------------------


@dataclasses.dataclass
class LayerPrediction:
    """One planner refine's predictions, all in the current ego frame.

    Attributes:
        motion: (B, N, A, Tm, 2) agent future positions per mode (cumulative).
        motion_score: (B, N, A) logits.
        plan: (B, P, Tp, 2) ego plan per mode (cumulative), P = commands x modes, command-major.
        plan_offsets: (B, P, Tp, 2) the per-step offsets whose cumsum is `plan`.
        plan_score: (B, P) logits.
    """

    motion: torch.Tensor
    motion_score: torch.Tensor
    plan: torch.Tensor
    plan_offsets: torch.Tensor
    plan_score: torch.Tensor


@dataclasses.dataclass
class PlannerOutput:
    """What the motion planner returns.

    Attributes:
        layers: every supervised refine, first layer first; `layers[-1]` is the final (stabilised when RCES is on).
        ego_status: (B, 10) predicted ego status (EgoStatusIndex layout).
        templates: (B, P, Tp, 2) the plan anchors the queries were seeded with (SPA-refined when SPA is on).
        command_plans: (B, modes, Tp, 2) the command's modes after post-processing.
        command_scores: (B, modes) rescored logits (COLLISION_PENALTY for colliding modes).
        chosen_index: (B,) int64 index into P of the chosen mode.
        plan: (B, Tp, 2) the chosen plan.
        attention: (B, P, N) head-averaged plan-to-agent attention of the last layer.
        risk: (B, P, N) the last layer's risk matrix (zeros when MRSA is off).
        refined_anchors: (B, P, Tp, 2) SPA's refined anchors T_bar (the same tensor as `templates`), None when SPA is
            off; the loss supervises them (LossConfig.spa_anchor).
    """

    layers: list[LayerPrediction]
    ego_status: torch.Tensor
    templates: torch.Tensor
    command_plans: torch.Tensor
    command_scores: torch.Tensor
    chosen_index: torch.Tensor
    plan: torch.Tensor
    attention: torch.Tensor
    risk: torch.Tensor
    refined_anchors: torch.Tensor | None = None

    @property
    def final(self) -> LayerPrediction:
        return self.layers[-1]


@dataclasses.dataclass
class PlanMemory:
    """RCES's history: the last H chosen plans of every batch slot, newest first (h = 0).

    Attributes:
        plans: (B, H, T, 2) chosen plans, each in the ego frame of the keyframe it was made in (metres).
        queries: (B, H, C) their plan queries.
        command: (B, H) int64 Command they were made under (-1 where empty).
        ego_pose: (B, H, 3) global x, y, yaw of the ego when they were made.
        timestamp: (B, H) float64 seconds when they were made.
        valid: (B, H) bool, real entries.
    """

    plans: torch.Tensor
    queries: torch.Tensor
    command: torch.Tensor
    ego_pose: torch.Tensor
    timestamp: torch.Tensor
    valid: torch.Tensor

    @staticmethod
    def empty(
        batch: int,
        history: int,
        steps: int,
        dim: int,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> PlanMemory:
        """A memory with no valid entry."""
        return PlanMemory(
            plans=torch.zeros(batch, history, steps, 2, device=device, dtype=dtype),
            queries=torch.zeros(batch, history, dim, device=device, dtype=dtype),
            command=torch.full((batch, history), -1, device=device, dtype=torch.int64),
            ego_pose=torch.zeros(batch, history, 3, device=device, dtype=dtype),
            timestamp=torch.zeros(batch, history, device=device, dtype=torch.float64),
            valid=torch.zeros(batch, history, device=device, dtype=torch.bool),
        )

    def validate(self) -> PlanMemory:
        """Check shapes and dtypes; raise ValueError naming the field."""
        b, h = self.plans.shape[:2]
        expected = {
            "queries": (b, h, self.queries.shape[-1]),
            "command": (b, h),
            "ego_pose": (b, h, 3),
            "timestamp": (b, h),
            "valid": (b, h),
        }
        for name, shape in expected.items():
            if tuple(getattr(self, name).shape) != shape:
                raise ValueError(f"PlanMemory.{name}: expected shape {shape}, got {tuple(getattr(self, name).shape)}")
        if self.valid.dtype != torch.bool or self.command.dtype != torch.int64:
            raise ValueError(
                f"PlanMemory: valid must be bool and command int64, got {self.valid.dtype}, {self.command.dtype}"
            )
        return self

    def detach(self) -> PlanMemory:
        return PlanMemory(**{f.name: getattr(self, f.name).detach() for f in dataclasses.fields(self)})


@dataclasses.dataclass
class PlannerMemory:
    """Per batch slot, detached: every agent's instance queue, the previous frame's ego feature, RCES's plan history.

    The instance queue of SparseDrive's motion and planning head: for each agent slot n of the frame the
    memory was made in, that agent's own final agent queries of the last L frames, newest first (l = 0: that frame
    itself, l = 1: the frame before, ...), keyed by its track id. An entry is valid only where the agent was real,
    tracked (id >= 0) and confident (PlannerConfig.queue_confidence) in that frame. The next frame's agents find
    their queue by track id (motion_planner.agent_history). Slots of different agent counts are padded: padding has
    track id -1 and no valid entry.

    Attributes:
        queue_feat: (B, N', L, C) agent queries.
        queue_pos: (B, N', L, 2) agent centres (m), in the ego frame of the frame the memory was made in.
        queue_valid: (B, N', L) bool, real entries.
        track_id: (B, N') int64 track id of each agent slot, -1 for padding and untracked agents.
        ego_feat: (B, C) previous frame's chosen plan query.
        ego_valid: (B,) bool.
        ego_pose: (B, 3) global x, y, yaw of the ego in the frame the memory was made in (moves queue_pos across).
        plan: RCES's PlanMemory, or None when RCES is off.
    """

    queue_feat: torch.Tensor
    queue_pos: torch.Tensor
    queue_valid: torch.Tensor
    track_id: torch.Tensor
    ego_feat: torch.Tensor
    ego_valid: torch.Tensor
    ego_pose: torch.Tensor
    plan: PlanMemory | None = None

    @staticmethod
    def empty(batch_size: int, dim: int, device: torch.device | str, queue_length: int) -> PlannerMemory:
        """A memory with no agent and no ego feature (every slot before its first frame)."""
        b, n, q = batch_size, 0, queue_length
        return PlannerMemory(
            queue_feat=torch.zeros(b, n, q, dim, device=device),
            queue_pos=torch.zeros(b, n, q, 2, device=device),
            queue_valid=torch.zeros(b, n, q, dtype=torch.bool, device=device),
            track_id=torch.full((b, n), -1, dtype=torch.int64, device=device),
            ego_feat=torch.zeros(b, dim, device=device),
            ego_valid=torch.zeros(b, dtype=torch.bool, device=device),
            ego_pose=torch.zeros(b, 3, device=device),
        )

    def validate(self) -> PlannerMemory:
        """Check shapes and dtypes; raise ValueError naming the field."""
        b, n, q, c = self.queue_feat.shape
        expected = {
            "queue_pos": (b, n, q, 2),
            "queue_valid": (b, n, q),
            "track_id": (b, n),
            "ego_feat": (b, c),
            "ego_valid": (b,),
            "ego_pose": (b, 3),
        }
        for name, shape in expected.items():
            if tuple(getattr(self, name).shape) != shape:
                raise ValueError(
                    f"PlannerMemory.{name}: expected shape {shape}, got {tuple(getattr(self, name).shape)}"
                )
        if self.queue_valid.dtype != torch.bool or self.ego_valid.dtype != torch.bool:
            raise ValueError("PlannerMemory: queue_valid and ego_valid must be bool")
        if self.track_id.dtype != torch.int64:
            raise ValueError(f"PlannerMemory.track_id: expected int64, got {self.track_id.dtype}")
        return self

    def reset(self, is_first: torch.Tensor) -> PlannerMemory:
        """A copy with the slots where `is_first` (B,) is True emptied (RCES's plan memory is reset by RCES)."""
        keep = ~is_first.to(self.queue_valid.device)  # (B,)
        return dataclasses.replace(
            self,
            queue_valid=self.queue_valid & keep[:, None, None],
            track_id=torch.where(keep[:, None], self.track_id, torch.full_like(self.track_id, -1)),
            ego_valid=self.ego_valid & keep,
        )

    def to_state(self) -> dict[str, Any]:
        """Plain tensors (and None) for checkpoints loadable with torch.load(weights_only=True)."""
        state: dict[str, Any] = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "plan"}
        state["plan"] = None if self.plan is None else dataclasses.asdict(self.plan)
        return state

    @staticmethod
    def from_state(state: dict[str, Any]) -> PlannerMemory:
        """Inverse of `to_state`. A state written before the instance queue (keys `agent_feat` / `agent_mask`: every
        previous-frame agent, no track ids) loads with an empty queue and its ego feature kept."""
        plan = state.get("plan")
        plan_memory = None if plan is None else PlanMemory(**plan)
        if "agent_feat" in state:
            ego = state["ego_feat"]
            empty = PlannerMemory.empty(ego.shape[0], ego.shape[1], ego.device, queue_length=0)
            return dataclasses.replace(empty, ego_feat=ego, ego_valid=state["ego_valid"], plan=plan_memory).validate()
        fields = [f.name for f in dataclasses.fields(PlannerMemory) if f.name != "plan"]
        return PlannerMemory(**{name: state[name] for name in fields}, plan=plan_memory).validate()

    def detach(self) -> PlannerMemory:
        plan = None if self.plan is None else self.plan.detach()
        tensors = {f.name: getattr(self, f.name).detach() for f in dataclasses.fields(self) if f.name != "plan"}
        return PlannerMemory(**tensors, plan=plan)


# --- camera perception ----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class ImageFeatures:
    """Multi-scale camera features.

    Attributes:
        levels: one tensor (B, V, C, H_l, W_l) per FPN level, finest first.
        strides: pixel stride of each level relative to the input image.
    """

    levels: list[torch.Tensor]
    strides: tuple[int, ...]

    def validate(self) -> ImageFeatures:
        if len(self.levels) != len(self.strides):
            raise ValueError(f"ImageFeatures: {len(self.levels)} levels but {len(self.strides)} strides")
        for i, level in enumerate(self.levels):
            if level.ndim != 5:
                raise ValueError(f"ImageFeatures.levels[{i}]: expected (B, V, C, H, W), got {tuple(level.shape)}")
        return self


@dataclasses.dataclass
class DecoderPrediction:
    """One Sparse4D-style decoder layer's predictions (detection or map head).

    Attributes:
        anchor: (B, Q, D) refined anchors (boxes: AnchorIndex layout; polylines: L * 2 metres).
        cls_logits: (B, Q, K) per-class logits.
        quality: (B, Q, 2) centerness and yawness logits (detection only), else None.
    """

    anchor: torch.Tensor
    cls_logits: torch.Tensor
    quality: torch.Tensor | None = None


@dataclasses.dataclass
class HeadOutput:
    """A detection or map head's output for one frame.

    Attributes:
        layers: predictions of every decoder layer (the last is the head's answer).
        feature: (B, Q, C) final instance features (for motion / planning and RTA).
        anchor_embed: (B, Q, C) embedding of the final anchors.
        track_id: (B, Q) int64 track ids (-1 below the tracking threshold).
        confidence: (B, Q) max class probability of the last layer.
    """

    layers: list[DecoderPrediction]
    feature: torch.Tensor
    anchor_embed: torch.Tensor
    track_id: torch.Tensor
    confidence: torch.Tensor

    @property
    def last(self) -> DecoderPrediction:
        return self.layers[-1]


@dataclasses.dataclass
class InstanceMemory:
    """Explicit temporal state of one head, carried from frame to frame (detached).

    Attributes:
        feature: (B, Q_t, C) instance features of the kept instances.
        anchor: (B, Q_t, D) their anchors, in the ego frame of the frame they were cached in.
        confidence: (B, Q_t) decayed confidence.
        track_id: (B, Q_t) int64, -1 where none was assigned.
        timestamp: (B,) float64 seconds of the cached frame.
        ego_pose: (B, 3) global x, y, yaw of the ego at that frame.
        next_track_id: (B,) int64, the next unused track id of each slot.
    """

    feature: torch.Tensor
    anchor: torch.Tensor
    confidence: torch.Tensor
    track_id: torch.Tensor
    timestamp: torch.Tensor
    ego_pose: torch.Tensor
    next_track_id: torch.Tensor


@dataclasses.dataclass
class Aux2DOutput:
    """The 2D head's maps on one FPN level.

    Attributes:
        heatmap: (B, V, K, h, w) class logits of "a target's centre projects into this cell".
        offset: (B, V, 2, h, w) sub-cell position of that centre (x, y, cells, from the cell centre).
        log_depth: (B, V, h, w) log of its depth along the camera axis (metres), focal-scaled.
        stride: pixels per cell.
    """

    heatmap: torch.Tensor
    offset: torch.Tensor
    log_depth: torch.Tensor
    stride: int


@dataclasses.dataclass
class DenoiseOutput:
    """The detection head's denoising queries (training with camera.detection.denoise on): noisy copies of the
    frame's GT boxes, decoded beside the real queries (perception/denoising.py). D = groups x copies per group.

    Attributes:
        layers: every decoder layer's predictions for them, anchor (B, D, 11), cls_logits (B, D, K), quality.
        target: (B, D, 11) the GT box each query copies, AnchorIndex layout, ego frame (zeros for padding).
        label: (B, D) int64 class of that GT (0 for padding).
        positive: (B, D) bool, a small-noise copy: trained to its GT's class and box.
        valid: (B, D) bool, a copy of a real GT (False for padding); valid and not positive: trained as background.
    """

    layers: list[DecoderPrediction]
    target: torch.Tensor
    label: torch.Tensor
    positive: torch.Tensor
    valid: torch.Tensor


@dataclasses.dataclass
class PerceptionOutput:
    """What camera perception returns for one frame besides the planner's tokens.

    Attributes:
        detection: the detection head's output (every layer, for the losses).
        map: the map head's output.
        features: the FPN features (levels (B, V, C, H_l, W_l)).
        agent_query: (B, N) int64 index of the detection query behind each agent token; None when no tokens are
            built (a perception-only model).
        depth: the dense depth branch's maps, (B, V, H_l, W_l) metres per FPN level, finest first (training with
            camera.dense_depth on; else None).
        aux2d: the 2D auxiliary head's maps (training with camera.aux2d on, or whenever it seeds queries; else None).
        denoise: the detection head's denoising queries (training with camera.detection.denoise on; else None).
    """

    detection: HeadOutput
    map: HeadOutput
    features: ImageFeatures
    agent_query: torch.Tensor | None = None
    depth: list[torch.Tensor] | None = None
    aux2d: Aux2DOutput | None = None
    denoise: DenoiseOutput | None = None


@dataclasses.dataclass
class PerceptionMemory:
    """Temporal state of both heads (each None before the first frame); detached by the banks.

    Attributes:
        detection: the detection head's InstanceMemory.
        map: the map head's InstanceMemory.
    """

    detection: InstanceMemory | None = None
    map: InstanceMemory | None = None


# --- the whole model ------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Outputs:
    """What `GameAD` returns for one frame, in either input mode.

    Attributes:
        tokens: the encoder's tokens, the planner's input (None from a perception-only model, whose projections stay
            out of the graph: DDP needs every parameter in the graph to get a gradient).
        perception: camera perception's detection and map outputs (None in object mode).
        planner: the planner's output (None in a perception-only model: camera training stage 1).
    """

    tokens: ObjectTokens | None
    perception: PerceptionOutput | None
    planner: PlannerOutput | None

    @property
    def plan(self) -> torch.Tensor:
        """(B, T, 2) the chosen plan."""
        if self.planner is None:
            raise ValueError("Outputs.plan: a perception-only (stage-1) model has no planner")
        return self.planner.plan


@dataclasses.dataclass
class Memory:
    """Everything `GameAD` carries from one keyframe to the next, per batch slot (detached).

    Attributes:
        perception: both perception heads' instance memories (None in object mode and before the first frame).
        planner: the planner's memory (None before the first frame and in a model without a planner).
    """

    perception: PerceptionMemory | None = None
    planner: PlannerMemory | None = None

    def detach(self) -> Memory:
        """The banks detach what they cache; the planner memory is detached here."""
        return Memory(self.perception, None if self.planner is None else self.planner.detach())

    def to_state(self) -> dict[str, Any]:
        """{"detection", "map", "planner"}: plain tensors / dicts / None (torch.load(weights_only=True) reads it)."""
        p = self.perception or PerceptionMemory()
        return {
            "detection": None if p.detection is None else dataclasses.asdict(p.detection),
            "map": None if p.map is None else dataclasses.asdict(p.map),
            "planner": None if self.planner is None else self.planner.to_state(),
        }

    @staticmethod
    def from_state(state: dict[str, Any]) -> Memory:
        """Inverse of `to_state`. Also reads object-mode checkpoints written before the two modes shared one model,
        whose memory state was the planner's alone (`PlannerMemory.to_state`)."""
        if "ego_feat" in state:  # a PlannerMemory state (both of its layouts have the ego feature)
            return Memory(None, PlannerMemory.from_state(state))
        det, mp, planner = state.get("detection"), state.get("map"), state.get("planner")
        perception = None
        if det is not None or mp is not None:
            perception = PerceptionMemory(
                None if det is None else InstanceMemory(**det), None if mp is None else InstanceMemory(**mp)
            )
        return Memory(perception, None if planner is None else PlannerMemory.from_state(planner))
