"""The bridge: our world plays CARLA for the leaderboard agent, so that the agent is proven without a CARLA server.

Per episode the bridge does what leaderboard_evaluator does per route: builds the agent (`GameADAgent(host, port,
debug)`), hands it the route (`set_global_plan`: the world's route from the ego's start, one point per metre, in
GNSS and CARLA world coordinates, with RoadOptions from the route's heading change), calls `setup(config)` and reads
`sensors()`. Then every 20 Hz tick it:

1. renders the world's cameras with exactly the poses and fields of view `sensors()` asks for (level cameras only), at
   `image_width` x round(image_width x 9 / 16) pixels instead of 1600 x 900 (`BridgeConfig.image_width`; by default
   the model's image width, so the agent only crops; the agent computes its calibration from the image it gets, so
   it is told the size by the pixels themselves). Measured on one CPU core, six cameras take ~13 ms at 352 x 198 and
   ~94 ms at 1600 x 900 (docs/bench2drive.md), hence the reduced size. Traffic is drawn where it is at the tick:
   the keyframe's boxes moved at their velocity for the time since the keyframe (highway-env advances the traffic
   one keyframe at a time after the ego's drive is known);
2. packs `input_data` as the leaderboard's sensor interface does: per sensor id a `(frame, data)` tuple, BGRA uint8
   images, GNSS [lat, lon, alt] (CARLA's projection about `lat_ref, lon_ref`, at the GNSS mount, with the
   leaderboard's noise), IMU [ax, ay, az, gx, gy, gz, compass] in CARLA's left-handed frame (gravity in az; the
   compass NaN for the first `compass_nan_ticks` ticks, as CARLA's is), speedometer {"speed": v};
3. calls `run_step(input_data, timestamp)` and applies the VehicleControl through the kinematic bicycle of
   gamead.sim.controller (`bicycle_step`: throttle x max_acceleration, brake x brake_deceleration, steer x
   max_steer as the front-wheel angle; CARLA's steer is positive to the right, so it is negated).

The bridge is both the World's ego follower (it drives one keyframe, 10 ticks, per World.step and returns the ego's
states at the simulation rate) and the closed loop's planner (it only hands the keyframe's observation to the
follower and returns a placeholder plan the follower ignores). `closed_loop_hooks` plugs it into
gamead.sim.closed_loop.run_closed_loop, so `gamead closed-loop --through bench2drive` scores its episodes exactly as
the native closed loop does.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from gamead import geometry
from gamead.bench2drive import results, rig
from gamead.bench2drive import route as rt
from gamead.bench2drive.agent import AgentConfig, GameADAgent
from gamead.bench2drive.carla_api import transform
from gamead.sim import closed_loop as cl
from gamead.sim import controller as ctl
from gamead.types import PLAN_STEPS, BoxIndex, Frame
from gamead.world.cameras import CameraSpec
from gamead.world.ego import EgoAtKeyframe
from gamead.world.families import family_config
from gamead.world.highway import he_to_global
from gamead.world.render import render
from gamead.world.scene import render_scene
from gamead.world.world import World

GRAVITY = 9.81
"""m/s^2 in the IMU's az (CARLA's accelerometer measures it)."""
THROUGH = "bench2drive"
"""ClosedLoopConfig.through of runs through this bridge."""


@dataclasses.dataclass(frozen=True)
class BridgeConfig:
    """How the bridge plays CARLA.

    Attributes:
        agent_config: what the agent's setup() receives (a checkpoint path or an agent .json).
        image_width: rendered image width in pixels (height: round(width x 9 / 16), the rig's aspect); None: the
            model's image width.
        lat_ref: the map's GNSS reference latitude, degrees (CARLA's projection; 42.0 is CARLA's default).
        lon_ref: the reference longitude, degrees.
        gnss_noise_deg: standard deviation of the GNSS latitude and longitude noise (the leaderboard: 5e-6 deg).
        compass_nan_ticks: the first ticks of an episode whose compass is NaN (CARLA sends NaN at the start).
        vehicle: the kinematic bicycle that carries out the VehicleControl (gamead.sim.controller).
        route_spacing: metres between the points of the route given to set_global_plan.
        turn_angle: radians of heading change within +-10 m of a route point that make it LEFT / RIGHT.
        save_path: the folder the agent writes each route's metric_info.json under (SAVE_PATH/<save name>/, the
            save name handed over as the leaderboard does, a "+<save name>" suffix of the agent config); None: none.
    """

    agent_config: str
    image_width: int | None = None
    lat_ref: float = 42.0
    lon_ref: float = 2.0
    gnss_noise_deg: float = 5e-6
    compass_nan_ticks: int = 2
    vehicle: ctl.ControllerConfig = dataclasses.field(default_factory=ctl.ControllerConfig)
    route_spacing: float = 1.0
    turn_angle: float = 0.35
    save_path: str | None = None


def level_camera(spec: Mapping[str, Any], width: int, height: int) -> CameraSpec:
    """The world renderer's camera for a leaderboard camera spec (CARLA frame -> canonical), at width x height."""
    if abs(float(spec.get("roll", 0.0))) > 1e-9 or abs(float(spec.get("pitch", 0.0))) > 1e-9:
        raise ValueError(f"bridge: camera {spec['id']}: the world renders level cameras only (roll = pitch = 0)")
    yaw = math.pi if abs(abs(float(spec["yaw"])) - 180.0) < 1e-9 else -math.radians(float(spec["yaw"]))
    return CameraSpec(spec["id"], float(spec["x"]), -float(spec["y"]), float(spec["z"]), yaw, float(spec["fov"]),
                      width, height)  # fmt: skip


def route_options(points: np.ndarray, s: np.ndarray, turn_angle: float) -> list[rt.RoadOption]:
    """RoadOptions of canonical route points (L, 2) at arc lengths s: LEFT / RIGHT where the heading changes by more
    than turn_angle between 10 m before and 10 m after the point (counter-clockwise = LEFT), else LANEFOLLOW."""
    heading = np.unwrap(np.arctan2(*np.gradient(points, axis=0)[:, ::-1].T))
    before = np.interp(s - 10.0, s, heading)
    after = np.interp(s + 10.0, s, heading)
    turn = after - before
    return [rt.RoadOption.LEFT if t > turn_angle else rt.RoadOption.RIGHT if t < -turn_angle
            else rt.RoadOption.LANEFOLLOW for t in turn]  # fmt: skip


def moved_frame(frame: Frame, ego: np.ndarray, elapsed: float) -> Frame:
    """The keyframe's observation seen from the ego state (4,) `elapsed` seconds later: every agent box moved at its
    velocity for that time, then into the new ego frame (what the cameras see at a tick between keyframes)."""
    pose = frame.ego_pose
    boxes = frame.agent_boxes.copy()
    xy = geometry.from_frame(boxes[:, [BoxIndex.X, BoxIndex.Y]], pose) + elapsed * geometry.rotate(
        frame.agent_velocity, pose[2]
    )
    boxes[:, [BoxIndex.X, BoxIndex.Y]] = geometry.to_frame(xy, ego[:3])
    boxes[:, BoxIndex.YAW] = geometry.wrap_angle(boxes[:, BoxIndex.YAW] + pose[2] - ego[2])
    return dataclasses.replace(frame, ego_pose=np.asarray(ego[:3], dtype=np.float64), agent_boxes=boxes)


class Bridge:
    """Plays CARLA for a GameADAgent in a World: the World's ego follower and the closed loop's planner at once."""

    def __init__(
        self,
        config: BridgeConfig,
        agent_factory: Callable[[], GameADAgent] | None = None,
        overrides: Mapping[str, Any] | None = None,
    ) -> None:
        self.config = config
        self.overrides = dict(overrides or {})
        self.agent_factory = agent_factory or (lambda: GameADAgent("localhost", 2000, False))
        self.world: World | None = None
        self.agent: GameADAgent | None = None
        self.frame: Frame | None = None
        self.cameras: list[CameraSpec] = []
        self.tick = 0
        self.rng = np.random.default_rng(0)
        self.tick_seconds: list[float] = []
        self.metric: dict[str, list[float]] = {}

    # --- the closed loop's planner --------------------------------------------------------------------------------

    def reset(self, seed: int) -> None:
        """A new route: a fresh agent, its global plan, setup and sensors (the leaderboard's order)."""
        if self.agent is not None:
            self.agent.destroy()
        self.rng = np.random.default_rng(seed)
        self.tick = 0
        agent = self.agent_factory()
        agent.privileged = lambda: self.frame
        agent.metric_info = lambda: self.metric
        agent.config_overrides = dict(self.overrides)
        agent.set_global_plan(*self.global_plan())
        if self.config.save_path:  # the leaderboard evaluator's "+<save name>" and Bench2DriveZoo's SAVE_PATH
            agent.config_overrides = {**agent.config_overrides, "save_path": self.config.save_path}
            agent.setup(f"{self.config.agent_config}+{results.save_name(seed, self.world.config.family)}")
        else:
            agent.setup(self.config.agent_config)
        width = self.config.image_width or agent.image_size[0]
        height = round(width * rig.CAMERA_HEIGHT_PX / rig.CAMERA_WIDTH)
        self.cameras = [level_camera(s, width, height) for s in rig.camera_specs(agent.sensors()).values()]
        self.agent = agent

    def plan(self, frame: Frame) -> np.ndarray:
        """Keep the keyframe's observation for the follower; the placeholder plan (zeros) is never driven."""
        self.frame = frame
        return np.zeros((PLAN_STEPS, 2))

    # --- the World's ego follower ---------------------------------------------------------------------------------

    def initial_state(self) -> np.ndarray:
        """The follower's state: the ego's last (x, y, yaw, speed) tick state (for the IMU's differences); zeros."""
        return np.full(4, np.nan)

    def follow(self, plan: np.ndarray, ego: EgoAtKeyframe, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Drive one keyframe in 20 Hz ticks of the agent: the ego's states (ego.substeps, 4) at the sim rate."""
        hz = self.config.vehicle.control_hz
        ticks = round(ego.sim_dt * ego.substeps * hz)
        per_substep = ticks // ego.substeps
        if per_substep * ego.substeps != ticks:
            raise ValueError(f"bridge: {hz} Hz ticks do not divide the world's {1 / ego.sim_dt:g} Hz simulation steps")
        current = np.array([*ego.pose, ego.speed])
        previous = state if np.isfinite(state).all() else current
        out = []
        for j in range(ticks):
            start = time.perf_counter()
            data = self.input_data(current, previous, j / hz)
            self.metric = results.metric_info_step(current, previous, 1.0 / hz)
            control = self.agent.run_step(data, self.world.time + j / hz)
            self.tick_seconds.append(time.perf_counter() - start)
            applied = ctl.Control(throttle=float(control.throttle), brake=float(control.brake),
                                  steer=-float(control.steer))  # fmt: skip
            previous, current = current, ctl.bicycle_step(self.config.vehicle, current, applied, 1.0 / hz)
            self.tick += 1
            if (j + 1) % per_substep == 0:
                out.append(current.copy())
        return np.stack(out), previous

    # --- what CARLA would send ------------------------------------------------------------------------------------

    def input_data(self, ego: np.ndarray, previous: np.ndarray, elapsed: float) -> dict[str, tuple[int, Any]]:
        """The leaderboard's input_data at ego state (4,) (canonical global), `elapsed` s after the keyframe."""
        hz = self.config.vehicle.control_hz
        data: dict[str, tuple[int, Any]] = {}
        if self.cameras:
            cams = render(render_scene(moved_frame(self.frame, ego, elapsed), self.world.geometry, self.world.config),
                          self.cameras)  # fmt: skip
            for name, image in zip(cams.names, cams.images, strict=True):
                alpha = np.full((*image.shape[:2], 1), 255, dtype=np.uint8)
                data[name] = (self.tick, np.concatenate([image[..., ::-1], alpha], -1))
        data[rig.GNSS_ID] = (self.tick, self.gnss(ego))
        data[rig.IMU_ID] = (self.tick, self.imu(ego, previous, 1.0 / hz))
        data[rig.SPEED_ID] = (self.tick, {"speed": float(ego[3])})
        return data

    def gnss(self, ego: np.ndarray) -> np.ndarray:
        """[lat, lon, alt] of the GNSS mount (x -1.4 m) with the leaderboard's noise."""
        mount = ego[:2] + rig.NAV_X * np.array([math.cos(ego[2]), math.sin(ego[2])])
        latlon = rt.carla_to_gps(rt.carla_to_canonical(mount), self.config.lat_ref, self.config.lon_ref)
        latlon = latlon + self.rng.normal(0.0, self.config.gnss_noise_deg, 2)
        return np.array([latlon[0], latlon[1], 0.0])

    def imu(self, ego: np.ndarray, previous: np.ndarray, dt: float) -> np.ndarray:
        """[ax, ay, az, gx, gy, gz, compass] in CARLA's frame from the last tick's motion: longitudinal and centripetal
        acceleration, yaw rate (CARLA's gz is clockwise-positive), gravity in az; compass NaN in the first ticks."""
        rate = float(geometry.wrap_angle(ego[2] - previous[2])) / dt
        accel = (ego[3] - previous[3]) / dt
        compass = math.nan if self.tick < self.config.compass_nan_ticks else rt.yaw_to_compass(float(ego[2]))
        return np.array([accel, -ego[3] * rate, GRAVITY, 0.0, 0.0, -rate, compass])

    def global_plan(self) -> tuple[list[tuple[dict[str, float], Any]], list[tuple[Any, Any]]]:
        """The world's route from the ego ahead, every route_spacing metres, as the leaderboard hands it over."""
        cfg = self.config
        route = self.world.route
        s0, _, _ = route.project(self.world.ego.position)
        s = np.arange(s0, route.length, cfg.route_spacing)
        if len(s) < 2:
            s = np.array([s0, route.length])
        points = he_to_global(route.interpolate(s))  # (L, 2) canonical
        options = route_options(points, s - s0, cfg.turn_angle)
        carla_xy = rt.carla_to_canonical(points)
        latlon = rt.carla_to_gps(carla_xy, cfg.lat_ref, cfg.lon_ref)
        heading = np.arctan2(*np.gradient(points, axis=0)[:, ::-1].T)
        gps = [({"lat": float(a), "lon": float(b), "z": 0.0}, o) for (a, b), o in zip(latlon, options, strict=True)]
        world = [(transform(float(x), float(y), 0.0, -math.degrees(h)), o)
                 for (x, y), h, o in zip(carla_xy, heading, options, strict=True)]  # fmt: skip
        return gps, world


def bridge_world(cfg: cl.ClosedLoopConfig, bridge_cfg: BridgeConfig) -> World:
    """The run's World (its family with cfg.world_overrides) driven by a Bridge, which is also its planner; the
    agent's rescoring follows cfg.rescore."""
    bridge = Bridge(bridge_cfg, overrides={"rescore": cfg.rescore})
    world = World(family_config(cfg.family, **dict(cfg.world_overrides)), bridge)
    bridge.world = world
    return world


def check_loadable(planner: str) -> None:
    """Load the agent's model once before any episode (cached for the agent's setup), so that a file that is no
    stage-2 gamead model is refused as the native closed loop refuses it (exit 2), not recorded as failed episodes."""
    from pathlib import Path

    from gamead.bench2drive.agent import load_agent_model, read_config

    path = Path(read_config(planner).checkpoint)
    if not path.is_file():
        raise FileNotFoundError(f"--planner {planner}: no such checkpoint {path}")
    load_agent_model(path)


def closed_loop_hooks(
    planner: str, image_width: int | None = None, save_path: str | None = None
) -> tuple[dict[str, Any], Callable[[cl.ClosedLoopConfig], World], Callable[[World], Bridge]]:
    """(through_config, world_factory, planner factory) for run_closed_loop with ClosedLoopConfig.through =
    "bench2drive": the checkpoint `planner` drives as the leaderboard agent through the bridge, its metric_info.json
    files under `save_path` (None: none; not part of the run's identity)."""
    if planner in cl.BUILTIN_PLANNERS:
        raise ValueError(f"--through {THROUGH}: --planner must be a checkpoint (the agent loads it), got {planner!r}")
    check_loadable(planner)
    bridge_cfg = BridgeConfig(agent_config=planner, image_width=image_width, save_path=save_path)
    through = {k: v for k, v in dataclasses.asdict(bridge_cfg).items() if k not in ("agent_config", "save_path")}
    through["agent"] = {
        k: v for k, v in dataclasses.asdict(AgentConfig()).items() if k not in ("checkpoint", "rescore", "save_path")
    }
    return through, lambda cfg: bridge_world(cfg, bridge_cfg), lambda world: world.ego_follower
