"""GameAD as a Bench2Drive leaderboard agent: `get_entry_point()` and `GameADAgent`.

The leaderboard (leaderboard_evaluator.py) builds the agent as `cls(host, port, debug)`, then calls
`set_global_plan(global_plan_gps, global_plan_world_coord)`, `setup(agent_config + "+" + save_name)` and `sensors()`,
and then, every 20 Hz tick, `run_step(input_data, timestamp)` with `input_data[sensor id] = (frame, data)`: BGRA
uint8 images (H, W, 4), GNSS [lat, lon, alt], IMU [ax, ay, az, gx, gy, gz, compass], speedometer {"speed": v}; at the
end `destroy()`. The class subclasses the leaderboard's AutonomousAgent when that package is importable.

What one tick does:

- Localise: the GNSS (minus its mounting offset, x -1.4 m) in metres (route.gps_to_carla, with the map reference
  solved from the global plan), the heading from the IMU compass (NaN for a few frames at the start: the last valid
  heading is kept, the route's initial direction before any). Between GNSS fixes the pose used for the plan and the
  model's ego_pose is dead-reckoned from the speedometer and the compass (the leaderboard's GNSS noise is ~0.5 m).
- Command: our RoutePlanner over the global plan's RoadOptions (route.py) -> RIGHT / LEFT / STRAIGHT.
- Model: every `model_every` ticks (10: our keyframes are 2 Hz, like the training data) the checkpoint plans from
  the six cameras (resized and cropped to its image size with calibration computed from the rig, rig.fit_images),
  the ego status (speedometer velocity; the IMU's acceleration and yaw rate averaged over the last keyframe, which is
  what the world's backward differences measure; the bicycle steering estimate) and the command; its temporal memory
  is carried from call to call.
- Between model calls the last plan is driven as gamead.sim.controller.PIDFollower drives it: time-shifted by the
  time since it was made, moved into the current (dead-reckoned) ego frame, and through Bench2Drive's PID controller
  (throttle capped at 0.75) into a VehicleControl (CARLA's steer is positive to the right: ours is negated).
- Creep guard (as peers, e.g. TransFuser / carla_garage's stuck detector, unblock a standing car): after
  `stuck_seconds` below `stuck_speed` the agent applies `creep_throttle` for `creep_seconds` (brake released), then
  starts counting again. It acts only when the model keeps the car standing that long, which in CARLA is mostly a
  false stop (traffic lights our world does not have, a misread scene); set stuck_seconds to 0 to switch it off.

Object-mode checkpoints read privileged inputs (ground-truth agents and map) that CARLA does not give an agent; the
agent accepts them only when `privileged` (a callable returning the current observation Frame) is set before
`setup`, as the bridge does. Its real use is a camera-mode checkpoint.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gamead import geometry
from gamead.bench2drive import rig
from gamead.bench2drive import route as rt
from gamead.bench2drive.carla_api import leaderboard_base, vehicle_control
from gamead.sim import controller as ctl
from gamead.types import EGO_LENGTH, HISTORY_STEPS, EgoStatusIndex, Frame, empty_frame

AutonomousAgent, SENSORS_TRACK = leaderboard_base()


def get_entry_point() -> str:
    """The agent class's name (the leaderboard reads it from the module named by --agent / TEAM_AGENT)."""
    return "GameADAgent"


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """The agent; `setup` reads it from a checkpoint path or from a JSON file {"checkpoint": ..., field: value}.

    Attributes:
        checkpoint: a gamead checkpoint (RUN/checkpoint.pt) of a stage-2 model (camera mode for CARLA).
        model_every: ticks between model calls (20 Hz / 10 = our 2 Hz keyframes); the plan is driven in between.
        sensor_hz: ticks per second (Bench2Drive: 20).
        controller: Bench2Drive's PID controller (gamead.sim.controller; throttle capped at 0.75).
        route: the route planner's look-ahead (route.RouteConfig).
        stuck_seconds: standing this long (below stuck_speed) starts the creep guard; 0 switches it off.
        stuck_speed: m/s below which the car counts as standing.
        creep_seconds: how long the creep guard drives.
        creep_throttle: throttle while creeping (brake released).
        rescore: the checkpoint planner's collision-aware rescoring (PlannerConfig.rescore).
        save_path: the folder of each route's metric_info.json (SAVE_PATH/<save name>/, as Bench2DriveZoo's agents
            write it; the save name is the "+<save name>" suffix of the agent config path); empty: the SAVE_PATH
            environment variable, and no file without it.
    """

    checkpoint: str = ""
    model_every: int = 10
    sensor_hz: int = rig.SENSOR_HZ
    controller: ctl.ControllerConfig = dataclasses.field(default_factory=ctl.ControllerConfig)
    route: rt.RouteConfig = dataclasses.field(default_factory=rt.RouteConfig)
    stuck_seconds: float = 20.0
    stuck_speed: float = 0.1
    creep_seconds: float = 1.5
    creep_throttle: float = 0.4
    rescore: bool = True
    save_path: str = ""

    def __post_init__(self) -> None:
        if self.model_every < 1 or self.sensor_hz < 1:
            raise ValueError(f"AgentConfig: model_every and sensor_hz must be >= 1, got {self.model_every}, "
                             f"{self.sensor_hz}")  # fmt: skip


METRIC_FLUSH = 20
"""Ticks between rewrites of metric_info.json (Bench2DriveZoo rewrites it every tick; the file is complete at the
end of a route either way, written atomically)."""


def _metric_file(path_to_conf_file: str, save_path: str) -> Path | None:
    """SAVE_PATH/<save name>/metric_info.json, the save name being the config path's "+<save name>" suffix (the
    leaderboard evaluator's); None without a save path or a save name."""
    folder = save_path or os.environ.get("SAVE_PATH", "")
    path = str(path_to_conf_file)
    if not folder or Path(path).is_file() or "+" not in path:
        return None
    return Path(folder) / path.rsplit("+", 1)[1] / "metric_info.json"


def read_config(path_to_conf_file: str) -> AgentConfig:
    """The AgentConfig named by the leaderboard's agent config: a checkpoint path or a .json file, with Bench2Drive's
    "+<save name>" suffix (leaderboard_evaluator appends it) removed when the whole string names no file."""
    path = str(path_to_conf_file)
    if not Path(path).is_file() and "+" in path:
        path = path.rsplit("+", 1)[0]
    if not Path(path).is_file():
        raise FileNotFoundError(
            f"TEAM_CONFIG {path_to_conf_file}: expected a gamead checkpoint or a .json agent config"
        )
    if not path.endswith(".json"):
        return AgentConfig(checkpoint=path)
    try:
        fields = json.loads(Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from err
    known = {f.name: f for f in dataclasses.fields(AgentConfig) if f.name not in ("controller", "route")}
    if not isinstance(fields, dict):
        raise ValueError(f"{path}: expected a JSON object with 'checkpoint' and fields of {sorted(known)}, got a "
                         f"{type(fields).__name__}")  # fmt: skip
    unknown = set(fields) - set(known)
    if unknown or "checkpoint" not in fields:
        raise ValueError(f"{path}: expected a JSON object with 'checkpoint' and fields of {sorted(known)}, got "
                         f"{sorted(fields)}")  # fmt: skip
    for name, value in fields.items():
        _check_field(path, name, value, known[name].type)
    checkpoint = Path(fields["checkpoint"])
    if not checkpoint.is_absolute():
        fields["checkpoint"] = str(Path(path).parent / checkpoint)
    try:
        return AgentConfig(**fields)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from err


_JSON_TYPES: dict[str, tuple[type, ...]] = {"str": (str,), "int": (int,), "float": (int, float), "bool": (bool,)}
"""The JSON values an AgentConfig field of each annotated type accepts (an int is a float; a bool is no number)."""


def _check_field(path: str, name: str, value: Any, annotation: Any) -> None:
    """A ValueError naming the file, the key and the expected type when a JSON value has another."""
    expected = _JSON_TYPES[str(annotation)]
    wrong_bool = isinstance(value, bool) and bool not in expected
    if wrong_bool or not isinstance(value, expected):
        raise ValueError(f"{path}: {name!r} must be a JSON {annotation}, got {json.dumps(value)}")


def _speed(reading: Any) -> float:
    """The speedometer's m/s; None (which the leaderboard's speedometer gives before its first measurement) is 0."""
    value = reading.get("speed") if isinstance(reading, Mapping) else None
    if value is None:
        return 0.0
    speed = float(value)
    if not math.isfinite(speed):
        raise ValueError(f"input_data[{rig.SPEED_ID!r}]: expected a finite speed, got {value}")
    return speed


def load_agent_model(path: Path) -> tuple[Any, Any]:
    """(model, ExperimentConfig) of the agent's checkpoint or .onnx file, loaded once per file version."""
    return _load(str(path.resolve()), path.stat().st_mtime)


@functools.lru_cache(maxsize=2)
def _load(checkpoint: str, mtime: float) -> tuple[Any, Any]:
    """(model, ExperimentConfig) of a checkpoint or an exported .onnx file, loaded once per file version (routes
    re-create the agent)."""
    from gamead.onnx_runtime import load_model

    model, cfg, _ = load_model(checkpoint)
    if model.planner is None:
        raise ValueError(f"{checkpoint}: a stage-1 (perception-only) camera checkpoint has no planner; use stage 2")
    return model.eval(), cfg


@dataclasses.dataclass
class Odometry:
    """The agent's pose in the canonical global frame (x, y metres, yaw radians), dead-reckoned between ticks."""

    pose: np.ndarray
    time: float


class GameADAgent(AutonomousAgent):  # type: ignore[misc, valid-type]
    """GameAD behind the leaderboard's agent contract (see the module docstring). Per-route state lives on the
    instance, as the leaderboard builds one agent per route."""

    privileged: Callable[[], Frame] | None = None
    """The current observation Frame (only a simulator that has one can drive an object-mode checkpoint)."""
    config_overrides: Mapping[str, Any] = {}
    """AgentConfig fields that replace those setup() reads (the bridge passes --no-rescore this way)."""
    metric_info: Callable[[], dict[str, Any]] | None = None
    """The hero's metric info at the current tick (results.metric_info_step's fields); None: the leaderboard's own
    `get_metric_info` where the base class has it (Bench2Drive's leaderboard), else nothing is logged."""

    def __init__(self, carla_host: str | None = None, carla_port: int | None = None, debug: bool = False) -> None:
        if AutonomousAgent is not object and carla_host is not None:
            super().__init__(carla_host, carla_port, debug)  # the leaderboard's own bookkeeping (sensor interface)
        self.track = SENSORS_TRACK
        self._global_plan = self._global_plan_world_coord = None
        self.config: AgentConfig | None = None
        self.planner = None
        self.image_size: tuple[int, int] | None = None
        self.needs_images = True
        self._route: rt.Route | None = None
        self._reference: tuple[float, float] | None = None
        self._metric_file: Path | None = None
        self._metrics: dict[str, Any] = {}

    # --- the leaderboard contract -------------------------------------------------------------------------------

    def setup(self, path_to_conf_file: str) -> None:
        """Load the checkpoint or exported .onnx file (path or .json AgentConfig; Bench2Drive's '+save name' suffix
        is ignored)."""
        from gamead.onnx_runtime import set_postprocessing
        from gamead.sim.planners import CheckpointPlanner

        self.config = dataclasses.replace(read_config(path_to_conf_file), **dict(self.config_overrides))
        path = Path(self.config.checkpoint)
        if not path.is_file():
            raise FileNotFoundError(f"{path_to_conf_file}: checkpoint {path} does not exist")
        model, cfg = load_agent_model(path)
        set_postprocessing(model, self.config.rescore, None, str(path))
        self.needs_images = bool(model.needs_images)
        if not self.needs_images and self.privileged is None:
            raise ValueError(
                f"{path}: an object-mode checkpoint reads ground-truth agents and map, which CARLA does not give an "
                "agent; drive a camera-mode checkpoint (or the bridge, which has them)"
            )
        self.image_size = (cfg.camera.image_width, cfg.camera.image_height)
        self.planner = CheckpointPlanner(model)
        self._metric_file = _metric_file(path_to_conf_file, self.config.save_path)
        self._metrics = {}
        self._reset_drive()

    def sensors(self) -> list[dict[str, Any]]:
        """Bench2Drive's rig (rig.sensors): six 1600 x 900 cameras, IMU, GNSS, speedometer; 20 Hz."""
        return rig.sensors()

    def set_global_plan(self, global_plan_gps: Sequence[Any], global_plan_world_coord: Sequence[Any]) -> None:
        """Keep the route: [(gps dict {lat, lon, z}, RoadOption)] and [(carla.Transform, RoadOption)], same points.

        The whole plan is kept (not downsampled): the route planner reads its options directly. The map's GNSS
        reference is solved from the first point, known both ways.
        """
        if not global_plan_world_coord or len(global_plan_gps) != len(global_plan_world_coord):
            raise ValueError("set_global_plan: expected the same non-empty route in GNSS and in world coordinates")
        self._global_plan, self._global_plan_world_coord = list(global_plan_gps), list(global_plan_world_coord)
        xy = np.array([[t.location.x, t.location.y] for t, _ in global_plan_world_coord])
        self._route = rt.Route.from_plan(rt.carla_to_canonical(xy), [o for _, o in global_plan_world_coord])
        first = global_plan_gps[0][0]
        self._reference = rt.solve_reference((first["lat"], first["lon"]), xy[0])

    def run_step(self, input_data: Mapping[str, tuple[int, Any]], timestamp: float) -> Any:
        """One 20 Hz tick: sensors -> (every model_every ticks) a plan -> PID -> carla.VehicleControl."""
        if self.config is None or self._route is None:
            raise ValueError("run_step: call set_global_plan and setup first (the leaderboard does)")
        cfg = self.config
        speed, imu, pose = self._localise(input_data, float(timestamp))
        self._imu.append(imu)
        self._s = rt.progress(self._route, self._gnss_xy, self._s, cfg.route)
        command = rt.route_command(self._route, self._s, speed, cfg.route)
        if self._tick % cfg.model_every == 0:
            frame = self._frame(input_data, pose, speed, command, float(timestamp))
            self._plan, self._plan_pose, self._plan_tick = self.planner.plan(frame), pose.copy(), self._tick
            self._keyframe_poses.append(pose.copy())
        control = self._control(pose, speed)
        self._log_metrics()
        self._tick += 1
        return vehicle_control(control.throttle, -control.steer, control.brake)

    def destroy(self) -> None:
        """Write the route's metric_info.json, drop the model and the route (the leaderboard calls this after each
        route)."""
        self._write_metrics()
        self.planner = None
        self._route = None

    def _log_metrics(self) -> None:
        """This tick's metric info under its step number; the file is rewritten every METRIC_FLUSH ticks."""
        source = self.metric_info if self.metric_info is not None else getattr(self, "get_metric_info", None)
        if self._metric_file is None or source is None:
            return
        self._metrics[str(self._tick)] = source()
        if (self._tick + 1) % METRIC_FLUSH == 0:
            self._write_metrics()

    def _write_metrics(self) -> None:
        if self._metric_file is not None and self._metrics:
            from gamead.io import write_json

            self._metric_file.parent.mkdir(parents=True, exist_ok=True)
            write_json(self._metrics, self._metric_file)

    # --- internals ------------------------------------------------------------------------------------------------

    def _reset_drive(self) -> None:
        n = self.config.model_every
        self._tick, self._s = 0, 0.0
        self._imu: deque[np.ndarray] = deque(maxlen=n)
        self._keyframe_poses: deque[np.ndarray] = deque(maxlen=HISTORY_STEPS)
        self._odometry: Odometry | None = None
        self._yaw: float | None = None
        self._gnss_xy = np.zeros(2)
        self._pid = ctl.ControllerState()
        self._plan = self._plan_pose = None
        self._plan_tick = 0
        self._standing = 0
        self._creep_left = 0

    def _heading(self, compass: float) -> float:
        """Canonical yaw from the compass; the last valid one (the route's first direction before any) if NaN."""
        if math.isfinite(compass):
            self._yaw = rt.compass_to_yaw(compass)
        elif self._yaw is None:
            pts = self._route.points
            d = pts[min(1, len(pts) - 1)] - pts[0]
            self._yaw = float(math.atan2(d[1], d[0])) if np.linalg.norm(d) > 0 else 0.0
        return self._yaw

    def _localise(self, data: Mapping[str, tuple[int, Any]], time: float) -> tuple[float, np.ndarray, np.ndarray]:
        """(speed m/s, IMU in the canonical ego frame (4,) = acc x, acc y, yaw rate, valid, dead-reckoned pose (3,))."""
        speed = _speed(data[rig.SPEED_ID][1])
        imu = np.asarray(data[rig.IMU_ID][1], dtype=np.float64)
        yaw = self._heading(float(imu[6]))
        gnss = np.asarray(data[rig.GNSS_ID][1], dtype=np.float64)
        if gnss.shape[0] < 2 or not np.isfinite(gnss[:2]).all():
            raise ValueError(f"input_data[{rig.GNSS_ID!r}]: expected a finite [lat, lon, alt], got {gnss.tolist()}")
        carla_xy = rt.gps_to_carla(gnss[:2], *self._reference)
        mount = -rig.NAV_X * np.array([math.cos(yaw), math.sin(yaw)])  # GNSS sits 1.4 m behind the centre
        self._gnss_xy = rt.carla_to_canonical(carla_xy) + mount
        if self._odometry is None:
            self._odometry = Odometry(np.array([*self._gnss_xy, yaw]), time)
        else:
            dt = max(time - self._odometry.time, 0.0)
            xy = self._odometry.pose[:2] + speed * dt * np.array([math.cos(yaw), math.sin(yaw)])
            self._odometry = Odometry(np.array([*xy, yaw]), time)
        valid = bool(np.isfinite(imu[:6]).all() and math.isfinite(float(imu[6])))
        canonical = np.array([imu[0], -imu[1], -imu[5], 1.0]) if valid else np.zeros(4)  # mirror y: y, yaw flip
        return speed, canonical, self._odometry.pose.copy()

    def _ego_status(self, speed: float) -> np.ndarray:
        """(10,) EgoStatusIndex: speedometer velocity, keyframe-mean IMU acceleration and yaw rate, bicycle steering."""
        status = np.zeros(len(EgoStatusIndex))
        imu = np.stack(self._imu)
        valid = imu[:, 3] > 0
        mean = imu[valid, :3].mean(0) if valid.any() else np.zeros(3)
        status[EgoStatusIndex.ACC_X], status[EgoStatusIndex.ACC_Y] = mean[0], mean[1]
        status[EgoStatusIndex.RATE_Z] = mean[2]
        status[EgoStatusIndex.VEL_X] = speed
        if speed > 0.5:  # as gamead.world.labels: wheelbase 0.6 x ego length
            status[EgoStatusIndex.STEERING] = math.atan(0.6 * EGO_LENGTH * mean[2] / speed)
        return status

    def _frame(
        self, data: Mapping[str, tuple[int, Any]], pose: np.ndarray, speed: float, command: Any, time: float
    ) -> Frame:
        """The model's observation: cameras (or the privileged frame), ego pose, status, history and command."""
        index = self._tick // self.config.model_every
        if not self.needs_images:
            frame = self.privileged()
            return dataclasses.replace(frame, command=command)
        frame = empty_frame("bench2drive", index, time)
        frame.ego_pose = pose.copy()
        frame.ego_status = self._ego_status(speed)
        past = list(self._keyframe_poses)[-HISTORY_STEPS:]
        history = np.zeros((HISTORY_STEPS, 2))
        mask = np.zeros(HISTORY_STEPS, dtype=bool)
        if past:
            history[HISTORY_STEPS - len(past) :] = geometry.to_frame(np.stack(past)[:, :2], pose)
            mask[HISTORY_STEPS - len(past) :] = True
        frame.ego_history, frame.ego_history_mask = history, mask
        frame.command = command
        images = {name: data[name][1] for name in rig.camera_specs()}
        frame.cameras = rig.fit_images(images, *self.image_size)
        return frame

    def _control(self, pose: np.ndarray, speed: float) -> ctl.Control:
        """The plan, shifted by the time since it was made and moved into the current frame, through the PID; then
        the creep guard."""
        cfg = self.config
        elapsed = (self._tick - self._plan_tick) / cfg.sensor_hz
        shifted = ctl.shifted_waypoints(self._plan, elapsed, cfg.controller)
        local = geometry.to_frame(geometry.from_frame(shifted, self._plan_pose), pose)
        control, self._pid = ctl.control_step(cfg.controller, self._pid, local, speed)
        return self._creep(control, speed)

    def _creep(self, control: ctl.Control, speed: float) -> ctl.Control:
        cfg = self.config
        if self._creep_left > 0:
            self._creep_left -= 1
            return ctl.Control(throttle=cfg.creep_throttle, brake=0.0, steer=control.steer)
        self._standing = self._standing + 1 if speed < cfg.stuck_speed else 0
        if cfg.stuck_seconds > 0 and self._standing >= round(cfg.stuck_seconds * cfg.sensor_hz):
            self._standing, self._creep_left = 0, round(cfg.creep_seconds * cfg.sensor_hz)
        return control
