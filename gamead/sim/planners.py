"""Planner adapters for closed-loop driving, all behind one small Protocol (`Planner`).

A planner sees one observation `Frame` per keyframe (2 Hz) and returns a plan (PLAN_STEPS, 2) in the current ego
frame (x forward, y left), the positions at +0.5 s ... +3 s. Privileged planners (the expert, IDM) also read the
World they are bound to; `planner_factory(spec)` returns a function World -> Planner, so that a checkpoint is loaded
once and bound to each episode's world.

- `ExpertPlanner`: the privileged look-ahead expert of gamead.world.expert (the demonstrations' author).
- `ConstantVelocityPlanner` ("cv"): keeps the current velocity (ego frame) for 3 s. Reads only the frame.
- `IDMPlanner` ("idm"): follows the route's centreline with the Intelligent Driver Model behind the nearest agent on
  the route ahead (highway-env's IDM constants), speed capped in curves; blind to crossing traffic until it is on the
  route: a plain IDM ego.
- `CheckpointPlanner` (a .pt path): a trained model of either input mode (`outputs, memory = model(batch, memory)`),
  its temporal memory carried from keyframe to keyframe and reset at each episode. A camera-mode model sees the six
  nuScenes-rig cameras rendered from the world it is bound to at each keyframe (gamead/world/scene.py), at the
  image size of its config (`CameraConfig.image_width` x `image_height`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from gamead import geometry
from gamead.io import file_sha256
from gamead.types import EGO_LENGTH, KEYFRAME_DT, PLAN_STEPS, CameraSet, EgoStatusIndex, Frame
from gamead.world import idm
from gamead.world import world as world_lib
from gamead.world.idm import IDMParams
from gamead.world.routes import Route

if TYPE_CHECKING:
    from gamead.model import GameAD
    from gamead.outputs import Memory

BUILTIN_PLANNERS: tuple[str, ...] = ("expert", "cv", "idm")
"""Planner names `planner_factory` knows besides checkpoint paths."""


class Planner(Protocol):
    """What closed-loop driving needs from a planner."""

    def reset(self, seed: int) -> None:
        """Start a new episode (clear any temporal state)."""

    def plan(self, frame: Frame) -> np.ndarray:
        """The plan (PLAN_STEPS, 2) in the frame's ego frame for the observation `frame`."""


PlannerFactory = Callable[[world_lib.World], Planner]


def plan_times() -> np.ndarray:
    """(PLAN_STEPS,) seconds of the plan's waypoints: 0.5, 1.0, ..., 3.0."""
    return KEYFRAME_DT * np.arange(1, PLAN_STEPS + 1)


# --- frame-only baselines -----------------------------------------------------------------------------------------


class ConstantVelocityPlanner:
    """Keeps the ego's current velocity (frame.ego_status VEL_X, VEL_Y, ego frame) for the whole plan."""

    def reset(self, seed: int) -> None:
        """Stateless."""

    def plan(self, frame: Frame) -> np.ndarray:
        velocity = frame.ego_status[[EgoStatusIndex.VEL_X, EgoStatusIndex.VEL_Y]]
        return plan_times()[:, None] * velocity[None, :]


# --- privileged planners ------------------------------------------------------------------------------------------


class ExpertPlanner:
    """The privileged look-ahead expert (gamead.world.expert.Expert) driving the world it is bound to."""

    def __init__(self, world: world_lib.World, config: Any | None = None) -> None:
        from gamead.world.expert import Expert

        self.world = world
        self.expert = Expert(config)

    def reset(self, seed: int) -> None:
        self.expert.reset(self.world)

    def plan(self, frame: Frame) -> np.ndarray:
        return np.asarray(self.expert.plan(self.world), dtype=np.float64)


@dataclasses.dataclass(frozen=True)
class IDMConfig:
    """The route-following IDM baseline.

    Attributes:
        idm: the IDM constants (gamead.world.idm; highway-env's IDMVehicle values by default).
        lateral_accel: the speed is capped at sqrt(lateral_accel / curvature) ahead (m/s^2).
        corridor: an agent counts as on the route when its centre is within this many metres of the centreline.
        lookahead: metres of route searched for a leader.
        integration_dt: seconds per integration step of the roll-out.
    """

    idm: IDMParams = dataclasses.field(default_factory=IDMParams)
    lateral_accel: float = 3.0
    corridor: float = 2.0
    lookahead: float = 80.0
    integration_dt: float = 0.1


class IDMPlanner:
    """Route-following IDM (privileged: reads the World's route); the leader comes from the frame's agents."""

    def __init__(self, world: world_lib.World, config: IDMConfig = IDMConfig()) -> None:
        self.world = world
        self.config = config

    def reset(self, seed: int) -> None:
        """Stateless."""

    def plan(self, frame: Frame) -> np.ndarray:
        route = self.world.route
        s0, _, _ = route.project(self.world.ego.position)
        ahead = np.arange(0.0, self.config.lookahead + 1e-9, 1.0)
        centre = geometry.to_frame(world_lib.he_to_global(route.interpolate(s0 + ahead)), frame.ego_pose)  # (L, 2)
        gap, leader_speed = self._leader(frame, centre, ahead)
        speed = float(np.linalg.norm(frame.ego_status[[EgoStatusIndex.VEL_X, EgoStatusIndex.VEL_Y]]))
        s = self._rollout(speed, gap, leader_speed, self._speed_cap(route, s0))
        return _interpolate_path(centre, ahead, s)

    def _leader(self, frame: Frame, centre: np.ndarray, ahead: np.ndarray) -> tuple[float, float]:
        """Bumper gap (m) to the nearest agent on the route ahead and its speed along the route (inf, 0 if none)."""
        if frame.num_agents == 0:
            return math.inf, 0.0
        xy = frame.agent_boxes[:, :2]
        d = np.linalg.norm(xy[:, None, :] - centre[None, :, :], axis=-1)  # (N, L)
        nearest = d.argmin(1)
        on_route = (d.min(1) <= self.config.corridor) & (nearest > 0)
        if not on_route.any():
            return math.inf, 0.0
        tangent = np.gradient(centre, axis=0)
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
        gaps = ahead[nearest] - (EGO_LENGTH + frame.agent_boxes[:, 3]) / 2.0
        gaps = np.where(on_route, gaps, np.inf)
        i = int(np.argmin(gaps))
        leader_speed = float(np.dot(frame.agent_velocity[i], tangent[nearest[i]]))
        return max(float(gaps[i]), 0.0), leader_speed

    def _speed_cap(self, route: Route, s0: float) -> Callable[[float], float]:
        """Speed cap at metres ahead: the family's limit and the curvature limit, looked 10 m ahead."""
        kappa = route.curvature()
        limit = self.world.config.ego_speed_limit
        cap = np.minimum(np.sqrt(self.config.lateral_accel / np.maximum(kappa, 1e-6)), limit)
        return lambda s: float(np.interp(s0 + s + 10.0, route.s, cap))

    def _rollout(self, speed: float, gap: float, leader_speed: float, cap: Callable[[float], float]) -> np.ndarray:
        """Arc lengths (PLAN_STEPS,) driven at the plan times; the leader keeps its speed."""
        cfg = self.config
        per_step = round(KEYFRAME_DT / cfg.integration_dt)
        dt = KEYFRAME_DT / per_step
        s, v, out = 0.0, speed, []
        for _ in range(PLAN_STEPS):
            for _ in range(per_step):
                acc = idm.acceleration(v, cap(s), gap - s, leader_speed, cfg.idm)
                acc = max(acc, -2.0 * cfg.idm.comfort_deceleration)
                v_next = max(v + acc * dt, 0.0)
                s += 0.5 * (v + v_next) * dt
                gap += leader_speed * dt
                v = v_next
            out.append(s)
        return np.asarray(out)


def _interpolate_path(points: np.ndarray, s_points: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points (len(s), 2) at arc lengths s along a polyline `points` (L, 2) sampled at `s_points` (L,)."""
    return np.stack([np.interp(s, s_points, points[:, 0]), np.interp(s, s_points, points[:, 1])], -1)


# --- trained checkpoints ------------------------------------------------------------------------------------------


CameraRenderer = Callable[[Frame], CameraSet]
"""The cameras of an observation Frame (closed loop renders them from the world; `world_cameras`)."""


@dataclasses.dataclass
class DecisionTrace:
    """How a checkpoint planner decided over one episode: at how many keyframes collision-aware rescoring penalised at
    least one of the command's modes, and how often the chosen mode changed from one keyframe to the next while the
    command stayed the same."""

    keyframes: int = 0
    flagged: int = 0
    pairs: int = 0
    flips: int = 0
    last: tuple[int, int] | None = None

    def add(self, command_scores: Any, chosen_index: int, command: int) -> None:
        """One keyframe: its (modes,) rescored scores, the chosen mode (index into all plan modes), the command."""
        from gamead.planning.plan_selection import COLLISION_PENALTY

        self.keyframes += 1
        self.flagged += bool((np.asarray(command_scores) == COLLISION_PENALTY).any())
        if self.last is not None and self.last[0] == command:
            self.pairs += 1
            self.flips += self.last[1] != chosen_index
        self.last = (command, chosen_index)

    def scores(self) -> dict[str, float | None]:
        """The episode's `rescore_flags` and `mode_flips` in % (None without keyframes or without a pair)."""
        return {"rescore_flags": 100.0 * self.flagged / self.keyframes if self.keyframes else None,
                "mode_flips": 100.0 * self.flips / self.pairs if self.pairs else None}  # fmt: skip


class CheckpointPlanner:
    """A trained model (either input mode); its temporal memory is carried between keyframes and reset per episode.
    `decisions` traces how it chose its plans in the current episode (DecisionTrace).

    Args:
        model: the model (set to eval mode here).
        cameras: renders the cameras of each observation, for a model that reads images (None: the frame is used as
            it is, which a camera model refuses unless the frame has cameras).
    """

    def __init__(self, model: GameAD, cameras: CameraRenderer | None = None) -> None:
        self.model = model.eval()
        self.cameras = cameras
        self.memory: Memory | None = None
        self.first = True
        self.decisions = DecisionTrace()

    def reset(self, seed: int) -> None:
        self.memory = None
        self.first = True
        self.decisions = DecisionTrace()

    def plan(self, frame: Frame) -> np.ndarray:
        import torch

        from gamead.types import collate

        if self.cameras is not None:
            frame = dataclasses.replace(frame, cameras=self.cameras(frame))
        batch = collate([frame], is_first=[self.first])
        with torch.no_grad():
            outputs, self.memory = self.model(batch, self.memory)
        self.first = False
        planner = outputs.planner
        self.decisions.add(planner.command_scores[0].detach().cpu().numpy(), int(planner.chosen_index[0]),
                           int(frame.command))  # fmt: skip
        plan = outputs.plan[0].detach().cpu().numpy().astype(np.float64)  # (T, 2)
        if plan.shape != (PLAN_STEPS, 2):
            raise ValueError(f"checkpoint planner: expected a ({PLAN_STEPS}, 2) plan, got shape {plan.shape}")
        if not np.isfinite(plan).all():
            raise ValueError(f"checkpoint planner: expected a finite ({PLAN_STEPS}, 2) plan, got non-finite values")
        return plan


def planner_tag(spec: str) -> str:
    """A short name for file names: the builtin name, or the checkpoint's file stem (its run directory's name for
    `gamead train`'s RUN/checkpoint.pt, so that two runs' checkpoints get two names)."""
    if spec in BUILTIN_PLANNERS:
        return spec
    path = Path(spec)
    return path.parent.name if path.stem == "checkpoint" and path.parent.name not in ("", ".", "..") else path.stem


def planner_identity(spec: str, rescore: bool = True, risk_select: float | None = None,
                     rescore_confidence: float | None = None) -> dict[str, Any]:  # fmt: skip
    """What determines a planner's behaviour, JSON-ready: a builtin's name and configuration, or the sha256 of a
    checkpoint file's bytes (so a checkpoint retrained in place is a different planner), with `rescore: False` when
    its collision-aware rescoring is switched off, `risk_select` when the risk-aware mode choice's weight is set and
    `rescore_confidence` when rescoring's confidence threshold is (all absent by default, so older run keys stay
    valid)."""
    if spec == "expert":
        from gamead.world.expert import ExpertConfig

        return {"name": "expert", "config": dataclasses.asdict(ExpertConfig())}
    if spec == "idm":
        return {"name": "idm", "config": dataclasses.asdict(IDMConfig())}
    if spec == "cv":
        return {"name": "cv"}
    path = Path(spec)
    if not path.is_file():
        raise FileNotFoundError(f"--planner {spec}: expected one of {BUILTIN_PLANNERS}, a checkpoint or an .onnx file")
    kind = "onnx" if path.suffix.lower() == ".onnx" else "checkpoint"
    identity: dict[str, Any] = {"name": kind, "sha256": file_sha256(path)}
    if not rescore:
        identity["rescore"] = False
    if risk_select is not None:
        identity["risk_select"] = float(risk_select)
    if rescore_confidence is not None:
        identity["rescore_confidence"] = float(rescore_confidence)
    return identity


def planner_factory(spec: str, rescore: bool = True, risk_select: float | None = None,
                    rescore_confidence: float | None = None) -> PlannerFactory:  # fmt: skip
    """World -> Planner for "expert", "cv", "idm" or a checkpoint path (loaded once, here); `rescore` sets a
    checkpoint planner's collision-aware rescoring (PlannerConfig.rescore), `risk_select` (None: the checkpoint's own)
    the weight of its risk-aware mode choice (PlannerConfig.risk_select), `rescore_confidence` (None: the
    checkpoint's own) the confidence from which rescoring counts an agent (PlannerConfig.rescore_confidence)."""
    if spec == "expert":
        return ExpertPlanner
    if spec == "cv":
        return lambda world: ConstantVelocityPlanner()
    if spec == "idm":
        return IDMPlanner
    path = Path(spec)
    if not path.is_file():
        raise FileNotFoundError(f"--planner {spec}: expected one of {BUILTIN_PLANNERS}, a checkpoint or an .onnx file")
    from gamead.onnx_runtime import load_model, set_postprocessing

    model, cfg, _ = load_model(path)
    if model.planner is None:
        raise ValueError(f"{path}: a stage-1 (perception-only) camera checkpoint has no planner; drive a stage-2 one")
    set_postprocessing(model, rescore, risk_select, f"--planner {path}", rescore_confidence)
    if not model.needs_images:
        return lambda world: CheckpointPlanner(model)
    size = (cfg.camera.image_width, cfg.camera.image_height)
    return lambda world: CheckpointPlanner(model, world_cameras(world, *size))


def world_cameras(world: world_lib.World, width: int, height: int) -> CameraRenderer:
    """Renders the nuScenes-rig cameras (width x height pixels) of an observation of `world`, with the road of the
    world's current episode."""
    from gamead.world.cameras import nuscenes_rig
    from gamead.world.scene import render_cameras

    rig = nuscenes_rig(width, height)
    return lambda frame: render_cameras(frame, world.geometry, world.config, rig)
