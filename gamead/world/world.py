"""The embedded driving world: highway-env 1.12.1 traffic around a plan-following ego, recorded as `Frame`s.

Five scenario families (families.py: intersection, roundabout, merge, highway, and the crowded city of crowd.py)
are built from highway-env's road networks and its IDM/MOBIL traffic. The ego is a `ScriptedVehicle`: its state is
set at every simulation step along the plan it was given, so any planner (the expert, a learned model) drives it
through the same `World.step(plan)` call; the traffic reacts to it through the simulator's own models. How the ego
turns a plan into simulation-rate states is the World's `ego_follower` (ego.py: exact by default; the PID controller
and bicycle of gamead.sim.controller in closed loop).

Frames: highway-env's screen frame and the canonical frames are converted in highway.py; everything stored is in the
canonical ego frame of its keyframe (labels.py). Timing: the simulation runs at `sim_hz` (10 Hz default); a keyframe
is every KEYFRAME_DT = 0.5 s (2 Hz). Speed-ups that keep highway-env's outcomes are in speedups.py.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from highway_env.vehicle.objects import Obstacle

from gamead import geometry
from gamead.types import AGENT_CLASSES, KEYFRAME_DT, Command, Frame, command_from_future
from gamead.world.cameras import nuscenes_rig
from gamead.world.crowd import Crowd
from gamead.world.ego import EgoAtKeyframe, EgoFollower, ExactFollower
from gamead.world.families import EgoStart, FamilyContext, WorldConfig, definition, make_env
from gamead.world.highway import (
    ScriptedVehicle,
    global_to_he,
    he_heading_to_yaw,
    he_to_global,
    yaw_to_he_heading,
)
from gamead.world.labels import Snapshot, build_frame
from gamead.world.maps import RoadGeometry, road_geometry
from gamead.world.regulation import install_junction_rules
from gamead.world.routes import Route, build_route
from gamead.world.scene import render_visible
from gamead.world.speedups import install_fast_road, install_lane_grid, physics_step

CAR, TRUCK, BARRIER = AGENT_CLASSES.index("car"), AGENT_CLASSES.index("truck"), AGENT_CLASSES.index("barrier")
CLASS_HEIGHT = {CAR: 1.5, TRUCK: 3.0, BARRIER: 1.0}
"""Box height in metres of the traffic classes (highway-env is 2-D; heights are ours); crowd bodies carry their own
(crowd.CLASS_SIZE)."""


def visible_num_points(num_points: np.ndarray, pixels: np.ndarray, min_pixels: int) -> np.ndarray:
    """(N,) agent_num_points with 0 where an agent owns fewer than min_pixels rendered pixels (N,), else unchanged."""
    return np.where(pixels >= min_pixels, num_points, 0).astype(num_points.dtype)


class World:
    """A seeded episode of one scenario family that any planner drives, one keyframe (0.5 s) at a time.

    `reset(seed)` -> Frame; `step(plan)` -> Frame, where plan is (PLAN_STEPS, 2) in the current ego frame; the
    returned observation frames know no future (future masks False). After the episode, `frames(scene_id)` turns the
    recorded keyframes into labelled Frames (futures = what actually happened). The expert (expert.py) reads the
    privileged simulator state through `road`, `ego`, `paths`, `route` and `crowd`. The family sees the episode only
    through `context` (families.FamilyContext: config, env, road, the random stream), the crowd only its road.

    `ego_follower` decides how the ego drives each plan (ego.EgoFollower; default ExactFollower). `sim_states` holds
    the ego's (x, y, yaw, speed) in the canonical global frame at every simulation step of the episode, the start
    included (the sim-rate drive that closed-loop comfort is scored on).
    """

    def __init__(self, config: WorldConfig, ego_follower: EgoFollower | None = None):
        self.config = config
        self.family = definition(config.family)
        self.ego_follower: EgoFollower = ego_follower if ego_follower is not None else ExactFollower()
        self.follower_state = None
        self.sim_states: list[np.ndarray] = []
        # The episode's state, set by reset(seed) (read before it, an AttributeError): highway-env's environment and
        # road, the ego, its route, the road geometry, the families' context and the crowd.
        self.env: Any
        self.road: Any
        self.ego: ScriptedVehicle
        self.route: Route
        self.geometry: RoadGeometry
        self.context: FamilyContext
        self.crowd: Crowd
        self.paths: list[Route] = []
        self.log: list[Snapshot] = []
        self.rng = np.random.default_rng(0)
        self.collided = False
        self.off_road = False
        self.keyframe = 0
        self._next_track = 0
        self._route_start = 0.0
        self._route_hint: int | None = None
        self.progress = 0.0

    # - public state -

    @property
    def route_goal(self) -> float:
        """Metres of route to drive for completion."""
        return max(1.0, min(self.config.route_length, self.route.length - self._route_start - 5.0))

    @property
    def route_completion(self) -> float:
        """Fraction of the route goal driven, in [0, 1]."""
        return float(np.clip(self.progress / self.route_goal, 0.0, 1.0))

    @property
    def done(self) -> bool:
        """The episode is over: collision, route completed or out of keyframes."""
        return self.collided or self.route_completion >= 1.0 or self.keyframe >= self.config.episode_keyframes

    @property
    def time(self) -> float:
        return self.keyframe * KEYFRAME_DT

    def ego_pose(self) -> np.ndarray:
        """(3,) canonical global x, y, yaw of the ego now."""
        xy = he_to_global(self.ego.position)
        return np.array([xy[0], xy[1], float(he_heading_to_yaw(self.ego.heading))])

    # - episode -

    def reset(self, seed: int) -> Frame:
        """Start a new seeded episode; returns the first observation."""
        self.rng = np.random.default_rng(seed)
        self.env = make_env(self.config, seed)
        self.road = self.env.road
        install_lane_grid(self.road.network)
        install_fast_road(self.road)
        install_junction_rules(self.road, self.family.inside_junction)
        self.context = FamilyContext(config=self.config, env=self.env, road=self.road, rng=self.rng)
        self._next_track = 0
        self._place_ego(self.family.start(self.context))
        self.geometry = road_geometry(self.road.network)
        self._populate(seed)
        self.collided = self.off_road = False
        self.keyframe = 0
        self.log = [self._snapshot()]
        self.follower_state = self.ego_follower.initial_state()
        self.sim_states = [self._ego_state()]
        return self.observation()

    def step(self, plan: np.ndarray) -> Frame:
        """Drive one keyframe (0.5 s) along `plan` (PLAN_STEPS, 2) in the current ego frame; returns the observation."""
        plan = np.asarray(plan, dtype=np.float64)
        if plan.ndim != 2 or plan.shape[1] != 2 or plan.shape[0] < 1 or not np.isfinite(plan).all():
            raise ValueError(f"World.step plan: expected a finite (T>=1, 2) array in the ego frame, got {plan.shape}")
        self.ego.set_script(self._ego_script(plan))
        dt = 1.0 / self.config.sim_hz
        for _ in range(self.config.substeps):
            self.crowd.step(dt)
            self.road.act()
            physics_step(self.road, dt)
            self.collided = self.collided or bool(self.ego.crashed)
        self.keyframe += 1
        self._traffic_update()
        self._update_route()
        self.log.append(self._snapshot())
        return self.observation()

    def observation(self) -> Frame:
        """The current keyframe as a Frame with no future known (closed-loop input); command from the route."""
        frame = build_frame(self.log, len(self.log) - 1, self.geometry, self.config, "live", len(self.log) - 1)
        frame.command = self.route_command()
        return frame

    def route_command(self, horizon: float = 3.0) -> Command:
        """The navigation command: the route point max(3 s x speed, 8 m) ahead, judged like command_from_future."""
        ahead = self._route_start + self.progress + max(horizon * float(self.ego.speed), 8.0)
        target = he_to_global(self.route.interpolate(np.array([ahead]))[0])
        return command_from_future(geometry.to_frame(target[None], self.ego_pose()))

    def frames(
        self, scene_id: str, cameras: bool = False, resolution: tuple[int, int] = (352, 128), depth: bool = True
    ) -> list[Frame]:
        """Every recorded keyframe as a labelled Frame (futures from the log, masked past the episode end).

        With cameras, each frame carries the nuScenes rig rendered at resolution (width, height), with depth unless
        depth=False, and the agents seen on fewer than config.min_visible_pixels pixels get agent_num_points 0
        (visible_num_points); without, the frames are labelled only.
        """
        last = len(self.log) - 1
        out = []
        rig = nuscenes_rig(*resolution) if cameras else None
        for k in range(len(self.log)):
            frame = build_frame(self.log, k, self.geometry, self.config, scene_id, last)
            if rig is not None:
                frame.cameras, pixels = render_visible(frame, self.geometry, self.config, rig, depth)
                frame.agent_num_points = visible_num_points(
                    frame.agent_num_points, pixels, self.config.min_visible_pixels
                )
            out.append(frame.validate())
        return out

    # - internals -

    def _place_ego(self, start: EgoStart) -> None:
        lanes = self.family.route_lanes(self.context, start)
        self.route = build_route(self.road.network, lanes)
        self.paths = self.family.lane_routes(self.context, start, lanes)
        self.ego = ScriptedVehicle(self.road, start.position, start.heading, start.speed, route=lanes)
        self.ego.track_id = -1
        self.road.vehicles.append(self.ego)
        self.env.controlled_vehicles = [self.ego]
        for v in list(self.road.vehicles):
            if v is not self.ego and np.linalg.norm(v.position - self.ego.position) < 12.0:
                self.road.vehicles.remove(v)
        self._route_start, _, self._route_hint = self.route.project(self.ego.position)
        self.progress = 0.0
        for v in self.road.vehicles + self.road.objects:
            self._register(v)

    def _populate(self, seed: int) -> None:
        """The episode's crowd (crowd.py; none at density 0), registered, and its surfaces in the road geometry."""
        self.crowd = Crowd(self.road, self.config.density, self.family.crowd, seed)
        self.crowd.populate(self.route.points, self.ego)
        for body in self.crowd.bodies:
            self._register(body)
        self.geometry.crossings = [he_to_global(c.outline) for c in self.crowd.crosswalks]
        self.geometry.sidewalks = [he_to_global(p) for p in self.crowd.sidewalks]
        self.geometry.parking = [he_to_global(p) for p in self.crowd.parking]

    def _register(self, vehicle) -> None:
        """Give a new road user a track id, a class and (for trucks) a bigger box (crowd bodies have their class)."""
        if hasattr(vehicle, "track_id"):
            return
        vehicle.track_id = self._next_track
        self._next_track += 1
        if hasattr(vehicle, "agent_class"):
            return
        if isinstance(vehicle, Obstacle):
            vehicle.agent_class = BARRIER
        elif self.rng.uniform() < self.config.truck_fraction:
            vehicle.agent_class = TRUCK
            vehicle.LENGTH = float(self.rng.uniform(7.5, 10.0))
            vehicle.WIDTH = 2.5
            vehicle.diagonal = float(np.hypot(vehicle.LENGTH, vehicle.WIDTH))
        else:
            vehicle.agent_class = CAR

    def _traffic_update(self) -> None:
        """The family's entries and exits, then wrecks are cleared: a traffic vehicle that has been crashed for
        `wreck_keyframes` keyframes leaves (highway-env's IDM traffic does crash into itself, e.g. at roundabout
        entries, and wrecks would otherwise block the road for the rest of the episode)."""
        self.family.update_traffic(self.context, self.ego, self.route)
        self.crowd.keyframe()
        for body in self.crowd.bodies:
            self._register(body)
        keep = []
        for v in self.road.vehicles:
            if v is not self.ego and v.crashed:
                v.crashed_keyframes = getattr(v, "crashed_keyframes", 0) + 1
                if v.crashed_keyframes > self.config.wreck_keyframes:
                    continue
            keep.append(v)
        self.road.vehicles = keep
        for v in self.road.vehicles:
            self._register(v)

    def _update_route(self) -> None:
        s, _, self._route_hint = self.route.project(self.ego.position, self._route_hint)
        self.progress = max(self.progress, s - self._route_start)
        lane = self.road.network.get_lane(self.road.network.get_closest_lane_index(self.ego.position))
        self.off_road = not lane.on_lane(self.ego.position, margin=0.5)

    def _ego_script(self, plan: np.ndarray) -> np.ndarray:
        """The ego follower's per-substep states for `plan`, as the ego's script (S, 4) in highway-env's frame;
        they are also appended to sim_states (converted back, so they are what the ego is set to)."""
        now = EgoAtKeyframe(
            pose=self.ego_pose(),
            velocity=he_to_global(self.ego.velocity),
            speed=float(self.ego.speed),
            sim_dt=1.0 / self.config.sim_hz,
            substeps=self.config.substeps,
        )
        states, self.follower_state = self.ego_follower.follow(plan, now, self.follower_state)
        xy, heading = global_to_he(states[:, :2]), yaw_to_he_heading(states[:, 2])
        script = np.concatenate([xy, heading[:, None], states[:, 3:4]], 1)
        yaw = he_heading_to_yaw(script[:, 2])
        self.sim_states.extend(np.concatenate([he_to_global(script[:, :2]), yaw[:, None], script[:, 3:4]], 1))
        return script

    def _ego_state(self) -> np.ndarray:
        """(4,) canonical global x, y, yaw, speed of the ego now."""
        pose = self.ego_pose()
        return np.array([pose[0], pose[1], pose[2], float(self.ego.speed)])

    def _snapshot(self) -> Snapshot:
        others = [v for v in self.road.vehicles + self.road.objects if v is not self.ego]
        pose = self.ego_pose()
        vel = he_to_global(self.ego.velocity)
        n = len(others)
        agent_pose = np.zeros((n, 3))
        agent_vel = np.zeros((n, 2))
        size = np.zeros((n, 3))
        for i, v in enumerate(others):
            agent_pose[i, :2] = he_to_global(v.position)
            agent_pose[i, 2] = he_heading_to_yaw(v.heading)
            agent_vel[i] = he_to_global(v.velocity) if not isinstance(v, Obstacle) else 0.0
            size[i] = (v.LENGTH, v.WIDTH, getattr(v, "HEIGHT", None) or CLASS_HEIGHT[v.agent_class])
        return Snapshot(
            time=self.time,
            ego=np.array([pose[0], pose[1], pose[2], vel[0], vel[1]]),
            crashed=self.collided,
            track_id=np.array([v.track_id for v in others], dtype=np.int64),
            agent_class=np.array([v.agent_class for v in others], dtype=np.int64),
            agent_pose=agent_pose,
            agent_velocity=agent_vel,
            agent_size=size,
            parked=np.array([bool(getattr(v, "parked", False)) for v in others], dtype=bool),
        )
