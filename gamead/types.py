"""Typed containers shared by every part of gamead.

Canonical ego frame (docs/architecture.md): origin at the ego reference point, x forward, y left, z up; metres, radians
counter-clockwise, seconds. Every source (world, nuScenes, CARLA) converts into it at its boundary.

Shape letter key, used in docstrings and in a comment on every reshape, gather and einsum:

    B  batch                 V  cameras               H, W  image height, width
    N  agents (boxes)        M  selected agents       A  agent motion modes
    P  plan modes            T  time steps            L  polyline points
    K  map elements          C  channels              D  box / state dimension
    S  evaluated samples     Q  detection queries     G  groups / heads

A `Frame` is one keyframe record as it lives on disk (numpy arrays, no batch axis). A `Batch` is a padded stack of
frames as torch tensors, with boolean masks that mark the real (not padded) entries.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

# --- timing conventions -------------------------------------------------------------------------------------------

KEYFRAME_DT = 0.5
"""Seconds between keyframes (nuScenes keyframes are 2 Hz)."""
PLAN_STEPS = 6
"""Ego plan / GT future: 6 steps of 0.5 s (3 s)."""
MOTION_STEPS = 12
"""Agent futures: 12 steps of 0.5 s (6 s)."""
HISTORY_STEPS = 4
"""Ego history: 4 past keyframes (2 s), oldest first."""
EGO_LENGTH = 4.084
"""Ego box length in metres (SparseDrive's collision convention)."""
EGO_WIDTH = 1.85
"""Ego box width in metres (SparseDrive's collision convention)."""


class Command(enum.IntEnum):
    """High-level driving command, SparseDrive's order (one-hot index)."""

    RIGHT = 0
    LEFT = 1
    STRAIGHT = 2


COMMAND_LATERAL_THRESHOLD = 2.0
"""Metres of lateral offset at 3 s that make a turn command."""


def command_from_future(future: np.ndarray, mask: np.ndarray | None = None) -> Command:
    """Derive the command from the GT ego future (T, 2) in the canonical frame (y left).

    Uses the last valid step (the 3 s position when the whole future is valid): lateral offset <= -2 m (to the
    right) gives RIGHT, >= 2 m (to the left) gives LEFT, anything else STRAIGHT.
    """
    future = np.asarray(future, dtype=np.float64)
    if mask is not None:
        valid = np.flatnonzero(np.asarray(mask, dtype=bool))
        if valid.size == 0:
            return Command.STRAIGHT
        lateral = future[valid[-1], 1]
    else:
        lateral = future[-1, 1]
    if lateral <= -COMMAND_LATERAL_THRESHOLD:
        return Command.RIGHT
    if lateral >= COMMAND_LATERAL_THRESHOLD:
        return Command.LEFT
    return Command.STRAIGHT


class BoxIndex(enum.IntEnum):
    """Columns of a 3D box (N, 7) in the canonical ego frame. `x, y, z` is the box centre."""

    X = 0
    Y = 1
    Z = 2
    LENGTH = 3  # along the box heading
    WIDTH = 4
    HEIGHT = 5
    YAW = 6


class BevBoxIndex(enum.IntEnum):
    """Columns of a bird's-eye-view box (..., 5): centre x, y, length, width, yaw."""

    X = 0
    Y = 1
    LENGTH = 2
    WIDTH = 3
    YAW = 4


class EgoStatusIndex(enum.IntEnum):
    """The 10-d ego status (SparseDrive): acceleration xyz, angular rate xyz, velocity xyz, steering."""

    ACC_X = 0
    ACC_Y = 1
    ACC_Z = 2
    RATE_X = 3
    RATE_Y = 4
    RATE_Z = 5
    VEL_X = 6
    VEL_Y = 7
    VEL_Z = 8
    STEERING = 9


EGO_STATUS_DIM = len(EgoStatusIndex)

AGENT_CLASSES: tuple[str, ...] = (
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "barrier",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
)
"""The 10 nuScenes detection classes; `Frame.agent_class` indexes this tuple."""

MAP_CLASSES: tuple[str, ...] = ("divider", "ped_crossing", "boundary")
"""Online-map classes (SparseDrive); `Frame.map_class` indexes this tuple."""

MAP_POINTS = 20
"""Points per stored map polyline (resampled uniformly by arc length)."""

CAMERA_NAMES: tuple[str, ...] = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)


class ValidationError(ValueError):
    """A record or batch field has the wrong shape, dtype or content; the message names the field."""


def _check(name: str, value: Any, shape: Sequence[int | None], kinds: str) -> None:
    """Check an array's shape (None = any size) and dtype kind ('f' float, 'i' int, 'b' bool, 'u' uint)."""
    if not isinstance(value, np.ndarray):
        raise ValidationError(f"{name}: expected a numpy array of shape {_fmt(shape)}, got {type(value).__name__}")
    if value.ndim != len(shape) or any(s is not None and s != v for s, v in zip(shape, value.shape, strict=False)):
        raise ValidationError(f"{name}: expected shape {_fmt(shape)}, got {tuple(value.shape)}")
    if value.dtype.kind not in kinds:
        raise ValidationError(f"{name}: expected dtype kind in {kinds!r}, got {value.dtype}")
    if value.dtype.kind == "f" and not np.isfinite(value).all():
        raise ValidationError(f"{name}: contains NaN or infinite values")


def _fmt(shape: Sequence[int | None]) -> str:
    return "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"


@dataclasses.dataclass
class CameraSet:
    """Images of one keyframe and their calibration.

    Attributes:
        images: (V, H, W, 3) uint8 RGB.
        intrinsics: (V, 3, 3) pinhole matrices in pixels, for the stored resolution.
        sensor2ego: (V, 4, 4) camera-to-ego transforms; camera axes are OpenCV's (x right, y down, z forward).
        names: V camera names (CAMERA_NAMES order for the nuScenes rig).
        depth: optional (V, H, W) float32 metric depth along the camera z axis, 0 where there is nothing (sky).
    """

    images: np.ndarray
    intrinsics: np.ndarray
    sensor2ego: np.ndarray
    names: tuple[str, ...] = CAMERA_NAMES
    depth: np.ndarray | None = None

    def lidar2img(self) -> np.ndarray:
        """(V, 4, 4) ego-to-pixel projection (the ego frame plays the LiDAR's role here)."""
        v = self.intrinsics.shape[0]
        k = np.zeros((v, 4, 4))
        k[:, :3, :3] = self.intrinsics
        k[:, 3, 3] = 1.0
        return k @ np.linalg.inv(self.sensor2ego)  # (V, 4, 4)

    def validate(self, prefix: str = "cameras") -> None:
        _check(f"{prefix}.images", self.images, (None, None, None, 3), "u")
        v, h, w = self.images.shape[:3]
        _check(f"{prefix}.intrinsics", self.intrinsics, (v, 3, 3), "f")
        _check(f"{prefix}.sensor2ego", self.sensor2ego, (v, 4, 4), "f")
        if len(self.names) != v:
            raise ValidationError(f"{prefix}.names: expected {v} names, got {len(self.names)}")
        if self.depth is not None:
            _check(f"{prefix}.depth", self.depth, (v, h, w), "f")


@dataclasses.dataclass
class Frame:
    """One keyframe record, all geometry in the canonical ego frame of this keyframe.

    Attributes:
        scene_id: identifier of the scene (sequence) this keyframe belongs to.
        frame_index: index of the keyframe within its scene, from 0.
        timestamp: seconds (float); keyframes of a scene are KEYFRAME_DT apart.
        ego_pose: (3,) global x, y, yaw of the ego (metres, radians); global frame is x east-like, y north-like, z up.
        ego_status: (10,) EgoStatusIndex layout, in the ego frame (m/s^2, rad/s, m/s, rad); zeros where unknown.
        ego_history: (HISTORY_STEPS, 2) past ego positions, oldest first, in this frame.
        ego_history_mask: (HISTORY_STEPS,) bool, False before the scene start.
        ego_future: (PLAN_STEPS, 2) GT ego positions at +0.5 s ... +3 s, in this frame.
        ego_future_mask: (PLAN_STEPS,) bool, False past the scene end (the last valid position is repeated there).
        command: Command derived from the GT future (command_from_future).
        agent_boxes: (N, 7) BoxIndex layout.
        agent_velocity: (N, 2) m/s, in this frame.
        agent_class: (N,) int64 index into AGENT_CLASSES.
        agent_track_id: (N,) int64, stable over the scene.
        agent_num_points: (N,) int64 LiDAR points in the box (synthetic sources: a visibility proxy, >= 1 if seen).
        agent_future: (N, MOTION_STEPS, 2) the agent's future centre positions, in this frame.
        agent_future_mask: (N, MOTION_STEPS) bool.
        future_boxes: (PLAN_STEPS, F, 5) BevBoxIndex layout: GT boxes present at future plan step t (every agent
            that counts for collision), in THIS keyframe's frame; padded to F with future_box_mask False.
        future_box_mask: (PLAN_STEPS, F) bool.
        future_box_velocity: (PLAN_STEPS, F, 2) m/s in this frame.
        map_polylines: (K, MAP_POINTS, 2) map elements, resampled by arc length, in this frame.
        map_class: (K,) int64 index into MAP_CLASSES.
        cameras: optional CameraSet.
        source: where the record came from ("world:intersection", "nuscenes", ...).
    """

    scene_id: str
    frame_index: int
    timestamp: float
    ego_pose: np.ndarray
    ego_status: np.ndarray
    ego_history: np.ndarray
    ego_history_mask: np.ndarray
    ego_future: np.ndarray
    ego_future_mask: np.ndarray
    command: Command
    agent_boxes: np.ndarray
    agent_velocity: np.ndarray
    agent_class: np.ndarray
    agent_track_id: np.ndarray
    agent_num_points: np.ndarray
    agent_future: np.ndarray
    agent_future_mask: np.ndarray
    future_boxes: np.ndarray
    future_box_mask: np.ndarray
    future_box_velocity: np.ndarray
    map_polylines: np.ndarray
    map_class: np.ndarray
    cameras: CameraSet | None = None
    source: str = ""

    @property
    def num_agents(self) -> int:
        return int(self.agent_boxes.shape[0])

    @property
    def num_map(self) -> int:
        return int(self.map_polylines.shape[0])

    def validate(self) -> Frame:
        """Check every field's shape, dtype and finiteness; raise ValidationError naming the field. Returns self."""
        if not isinstance(self.scene_id, str) or not self.scene_id:
            raise ValidationError(f"scene_id: expected a non-empty string, got {self.scene_id!r}")
        if not np.isfinite(self.timestamp):
            raise ValidationError(f"timestamp: expected a finite number of seconds, got {self.timestamp!r}")
        try:
            Command(int(self.command))
        except ValueError as err:
            raise ValidationError(
                f"command: expected one of {[c.name for c in Command]}, got {self.command!r}"
            ) from err
        _check("ego_pose", self.ego_pose, (3,), "f")
        _check("ego_status", self.ego_status, (EGO_STATUS_DIM,), "f")
        _check("ego_history", self.ego_history, (HISTORY_STEPS, 2), "f")
        _check("ego_history_mask", self.ego_history_mask, (HISTORY_STEPS,), "b")
        _check("ego_future", self.ego_future, (PLAN_STEPS, 2), "f")
        _check("ego_future_mask", self.ego_future_mask, (PLAN_STEPS,), "b")
        _check("agent_boxes", self.agent_boxes, (None, len(BoxIndex)), "f")
        n = self.num_agents
        _check("agent_velocity", self.agent_velocity, (n, 2), "f")
        _check("agent_class", self.agent_class, (n,), "i")
        _check("agent_track_id", self.agent_track_id, (n,), "i")
        _check("agent_num_points", self.agent_num_points, (n,), "i")
        _check("agent_future", self.agent_future, (n, MOTION_STEPS, 2), "f")
        _check("agent_future_mask", self.agent_future_mask, (n, MOTION_STEPS), "b")
        if n and (self.agent_class.min() < 0 or self.agent_class.max() >= len(AGENT_CLASSES)):
            raise ValidationError(f"agent_class: expected values in [0, {len(AGENT_CLASSES)}), got {self.agent_class}")
        _check("future_boxes", self.future_boxes, (PLAN_STEPS, None, len(BevBoxIndex)), "f")
        f = self.future_boxes.shape[1]
        _check("future_box_mask", self.future_box_mask, (PLAN_STEPS, f), "b")
        _check("future_box_velocity", self.future_box_velocity, (PLAN_STEPS, f, 2), "f")
        _check("map_polylines", self.map_polylines, (None, MAP_POINTS, 2), "f")
        k = self.num_map
        _check("map_class", self.map_class, (k,), "i")
        if k and (self.map_class.min() < 0 or self.map_class.max() >= len(MAP_CLASSES)):
            raise ValidationError(f"map_class: expected values in [0, {len(MAP_CLASSES)}), got {self.map_class}")
        if self.cameras is not None:
            self.cameras.validate()
        return self

    def array_fields(self) -> dict[str, np.ndarray]:
        """Every numpy field by name (not cameras), for storage."""
        out = {}
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, np.ndarray):
                out[field.name] = value
        return out


def empty_frame(scene_id: str = "empty", frame_index: int = 0, timestamp: float = 0.0) -> Frame:
    """A valid frame with no agents, no map and a standing ego: the base for tests and hand-made cases."""
    return Frame(
        scene_id=scene_id,
        frame_index=frame_index,
        timestamp=timestamp,
        ego_pose=np.zeros(3),
        ego_status=np.zeros(EGO_STATUS_DIM),
        ego_history=np.zeros((HISTORY_STEPS, 2)),
        ego_history_mask=np.zeros(HISTORY_STEPS, dtype=bool),
        ego_future=np.zeros((PLAN_STEPS, 2)),
        ego_future_mask=np.ones(PLAN_STEPS, dtype=bool),
        command=Command.STRAIGHT,
        agent_boxes=np.zeros((0, len(BoxIndex))),
        agent_velocity=np.zeros((0, 2)),
        agent_class=np.zeros(0, dtype=np.int64),
        agent_track_id=np.zeros(0, dtype=np.int64),
        agent_num_points=np.zeros(0, dtype=np.int64),
        agent_future=np.zeros((0, MOTION_STEPS, 2)),
        agent_future_mask=np.zeros((0, MOTION_STEPS), dtype=bool),
        future_boxes=np.zeros((PLAN_STEPS, 0, len(BevBoxIndex))),
        future_box_mask=np.zeros((PLAN_STEPS, 0), dtype=bool),
        future_box_velocity=np.zeros((PLAN_STEPS, 0, 2)),
        map_polylines=np.zeros((0, MAP_POINTS, 2)),
        map_class=np.zeros(0, dtype=np.int64),
    )


@dataclasses.dataclass
class Batch:
    """A padded stack of B frames as torch tensors (float32 geometry, int64 indices, bool masks).

    Field meanings, units and frames are those of `Frame`; each per-frame field gains a leading B axis, and the
    variable-size axes (N agents, F future boxes, K map elements) are padded to the batch maximum with masks.

    Attributes:
        scene_id: B scene ids.
        frame_index: (B,) int64.
        timestamp: (B,) float64 seconds.
        is_first: (B,) bool, True where this frame starts a new sequence for its batch slot (temporal memory of that
            slot must be reset). Set by the sequence sampler / collate; True for every slot by default.
        ego_pose (B, 3); ego_status (B, 10); ego_history (B, 4, 2) + ego_history_mask (B, 4);
        ego_future (B, 6, 2) + ego_future_mask (B, 6); command (B,) int64.
        agent_boxes (B, N, 7); agent_velocity (B, N, 2); agent_class, agent_track_id, agent_num_points (B, N);
        agent_future (B, N, 12, 2) + agent_future_mask (B, N, 12); agent_mask (B, N) real agents.
        future_boxes (B, 6, F, 5); future_box_mask (B, 6, F); future_box_velocity (B, 6, F, 2).
        map_polylines (B, K, 20, 2); map_class (B, K); map_mask (B, K) real elements.
        images: optional (B, V, 3, H, W) float32 in [0, 1]; intrinsics (B, V, 3, 3); sensor2ego (B, V, 4, 4);
            lidar2img (B, V, 4, 4).
        depth: optional (B, V, H, W) float32 metric depth along each camera's z axis, 0 where unknown (sky, or a
            store without depth); present when every frame's cameras carry depth (the dense depth branch's target).
    """

    scene_id: list[str]
    frame_index: torch.Tensor
    timestamp: torch.Tensor
    is_first: torch.Tensor
    ego_pose: torch.Tensor
    ego_status: torch.Tensor
    ego_history: torch.Tensor
    ego_history_mask: torch.Tensor
    ego_future: torch.Tensor
    ego_future_mask: torch.Tensor
    command: torch.Tensor
    agent_boxes: torch.Tensor
    agent_velocity: torch.Tensor
    agent_class: torch.Tensor
    agent_track_id: torch.Tensor
    agent_num_points: torch.Tensor
    agent_future: torch.Tensor
    agent_future_mask: torch.Tensor
    agent_mask: torch.Tensor
    future_boxes: torch.Tensor
    future_box_mask: torch.Tensor
    future_box_velocity: torch.Tensor
    map_polylines: torch.Tensor
    map_class: torch.Tensor
    map_mask: torch.Tensor
    images: torch.Tensor | None = None
    intrinsics: torch.Tensor | None = None
    sensor2ego: torch.Tensor | None = None
    lidar2img: torch.Tensor | None = None
    depth: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return len(self.scene_id)

    def to(self, device: torch.device | str) -> Batch:
        """A copy with every tensor moved to `device`."""
        moved: dict[str, Any] = {}
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            moved[field.name] = value.to(device) if isinstance(value, torch.Tensor) else value
        return Batch(**moved)

    def validate(self) -> Batch:
        """Check the batch's mutual shapes; raise ValidationError naming the field. Returns self."""
        b = self.batch_size
        n = self.agent_boxes.shape[1]
        k = self.map_polylines.shape[1]
        expected = {
            "frame_index": (b,),
            "timestamp": (b,),
            "is_first": (b,),
            "ego_pose": (b, 3),
            "ego_status": (b, EGO_STATUS_DIM),
            "ego_history": (b, HISTORY_STEPS, 2),
            "ego_future": (b, PLAN_STEPS, 2),
            "ego_future_mask": (b, PLAN_STEPS),
            "command": (b,),
            "agent_boxes": (b, n, len(BoxIndex)),
            "agent_velocity": (b, n, 2),
            "agent_future": (b, n, MOTION_STEPS, 2),
            "agent_future_mask": (b, n, MOTION_STEPS),
            "agent_mask": (b, n),
            "map_polylines": (b, k, MAP_POINTS, 2),
            "map_class": (b, k),
            "map_mask": (b, k),
        }
        for name, shape in expected.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise ValidationError(f"batch.{name}: expected shape {shape}, got {got}")
        return self


def _pad_stack(arrays: Sequence[np.ndarray], axis: int, fill: float | bool = 0) -> tuple[np.ndarray, np.ndarray]:
    """Stack arrays that differ only along `axis`, padding with `fill`. Returns (stacked, mask (B, max size))."""
    size = max((a.shape[axis] for a in arrays), default=0)
    out, masks = [], []
    for a in arrays:
        pad = [(0, 0)] * a.ndim
        pad[axis] = (0, size - a.shape[axis])
        out.append(np.pad(a, pad, constant_values=fill))
        mask = np.zeros(size, dtype=bool)
        mask[: a.shape[axis]] = True
        masks.append(mask)
    return np.stack(out), np.stack(masks)


def collate(frames: Sequence[Frame], is_first: Sequence[bool] | None = None) -> Batch:
    """Pad and stack frames into a Batch. `is_first` marks slots whose temporal memory must reset (default: all)."""
    if not frames:
        raise ValueError("collate: expected at least one frame")
    f32 = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32)  # noqa: E731
    i64 = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.int64)  # noqa: E731
    boolean = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.bool)  # noqa: E731
    stack = lambda name: np.stack([getattr(f, name) for f in frames])  # noqa: E731
    padded = lambda name, axis, fill=0: _pad_stack([getattr(f, name) for f in frames], axis, fill)[0]  # noqa: E731

    _, agent_mask = _pad_stack([f.agent_boxes for f in frames], 0)
    _, map_mask = _pad_stack([f.map_polylines for f in frames], 0)
    batch = Batch(
        scene_id=[f.scene_id for f in frames],
        frame_index=i64([f.frame_index for f in frames]),
        timestamp=torch.as_tensor([f.timestamp for f in frames], dtype=torch.float64),
        is_first=boolean([True] * len(frames) if is_first is None else list(is_first)),
        ego_pose=f32(stack("ego_pose")),
        ego_status=f32(stack("ego_status")),
        ego_history=f32(stack("ego_history")),
        ego_history_mask=boolean(stack("ego_history_mask")),
        ego_future=f32(stack("ego_future")),
        ego_future_mask=boolean(stack("ego_future_mask")),
        command=i64([int(f.command) for f in frames]),
        agent_boxes=f32(padded("agent_boxes", 0)),
        agent_velocity=f32(padded("agent_velocity", 0)),
        agent_class=i64(padded("agent_class", 0)),
        agent_track_id=i64(padded("agent_track_id", 0, -1)),
        agent_num_points=i64(padded("agent_num_points", 0)),
        agent_future=f32(padded("agent_future", 0)),
        agent_future_mask=boolean(padded("agent_future_mask", 0, False)),
        agent_mask=boolean(agent_mask),
        future_boxes=f32(padded("future_boxes", 1)),
        future_box_mask=boolean(padded("future_box_mask", 1, False)),
        future_box_velocity=f32(padded("future_box_velocity", 1)),
        map_polylines=f32(padded("map_polylines", 0)),
        map_class=i64(padded("map_class", 0)),
        map_mask=boolean(map_mask),
    )
    cams = [f.cameras for f in frames if f.cameras is not None]
    if len(cams) == len(frames):
        batch.images = torch.as_tensor(np.stack([c.images for c in cams])).permute(0, 1, 4, 2, 3).float() / 255.0
        batch.intrinsics = f32(np.stack([c.intrinsics for c in cams]))  # (B, V, 3, 3)
        batch.sensor2ego = f32(np.stack([c.sensor2ego for c in cams]))  # (B, V, 4, 4)
        batch.lidar2img = f32(np.stack([c.lidar2img() for c in cams]))  # (B, V, 4, 4)
        depths = [c.depth for c in cams if c.depth is not None]
        if len(depths) == len(cams):
            batch.depth = f32(np.stack(depths))  # (B, V, H, W)
    elif cams:
        raise ValidationError("collate: some frames have cameras and some do not; a batch must be all or none")
    return batch
