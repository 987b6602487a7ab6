"""The five scenario families, one small definition each, and the WorldConfig they fill in.

Families, built from highway-env's road networks and its IDM/MOBIL traffic: intersection =
highway-env's 4-way junction with its right-of-way rules, 14 initial vehicles and spawning, ego from the south to a
random exit; roundabout = the 2-lane generic roundabout (ring limited to 10 m/s), 10 vehicles plus entries, ego from
the south entry to a random exit; merge = the ego on the on-ramp of a 2-lane road with IDM traffic at 25-45 m gaps;
highway = 4 lanes, 60 vehicles (>= 40 within 250 m of the ego). About 15 % of traffic are trucks (7.5-10 m boxes).
Traffic wrecks are cleared after 4 keyframes. city = the intersection with the crowd of crowd.py at
density 1 (parked vehicles, pedestrians, riders, a work zone); every family takes WorldConfig.density (default 0,
no crowd: streets get crowd.URBAN, merge and highway crowd.MOTORWAY).

A `Family` says what differs between them: WorldConfig defaults, the highway-env environment and its traffic class,
where the ego starts, the lanes progress is measured along, the lane routes the expert may follow, and how traffic
enters and leaves. The World (world.py) asks its family and never branches on the family's name; a family sees
the episode only through a `FamilyContext` (config, env, road, random stream) and, for its traffic updates, the ego
and its route.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.road.lane import SineLane, StraightLane
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from gamead.types import KEYFRAME_DT
from gamead.world.crowd import MOTORWAY, URBAN, CrowdMix
from gamead.world.highway import IntersectionIDM, TrafficIDM
from gamead.world.routes import Route, build_route, resolve_lanes


@dataclasses.dataclass(frozen=True)
class WorldConfig:
    """One scenario family's world. Build with `family_config(name, **overrides)` (the family's defaults).

    Attributes:
        family: one of FAMILIES.
        sim_hz: simulation steps per second (>= 10; KEYFRAME_DT * sim_hz must be an integer).
        episode_keyframes: keyframes after the first before the episode stops (40 = 20 s).
        route_length: metres of route the ego must drive to complete the episode (capped by the route's length).
        traffic: vehicles placed at reset (the family decides where).
        spawn_probability: per keyframe and entry, the chance that a new vehicle enters (0 for none).
        truck_fraction: share of spawned vehicles that are trucks (longer, wider, taller boxes).
        ego_speed_limit: the ego's maximum speed in m/s (the expert's top target speed).
        perception_range: agents with |x| and |y| (ego frame) within this many metres get num_points >= 1 (in camera
            recordings only those seen: min_visible_pixels) and count for the GT future boxes.
        map_x: (min, max) longitudinal crop of map elements in the ego frame, metres.
        map_y: (min, max) lateral crop of map elements in the ego frame, metres.
        map_piece_length: longest stored map polyline in metres; longer runs are cut into pieces.
        render_radius: lanes and boxes within this many metres of the ego go into a rendered scene.
        lanes: lanes of the straight roads (highway, merge).
        wreck_keyframes: crashed traffic vehicles are removed after this many keyframes.
        density: how crowded the streets are (crowd.py): the family's CrowdMix counts are multiplied by it; 0 adds
            no crowd at all (the four highway-env families' world before the crowd existed, exactly); 1 is the city
            family's nuScenes-like density.
        min_visible_pixels: in frames recorded with cameras (World.frames), an agent with fewer pixels than this
            over all cameras (the renderer's depth-tested id buffer: hidden behind nearer boxes, out of view or not
            drawn) gets agent_num_points 0, so the camera detector neither learns nor is scored on it; the others
            keep the LiDAR-points proxy. 4 pixels is a few pixels at the 176 x 64 and 352 x 128 rigs.
    """

    family: str
    sim_hz: int = 10
    episode_keyframes: int = 40
    route_length: float = 100.0
    traffic: int = 12
    spawn_probability: float = 0.3
    truck_fraction: float = 0.15
    ego_speed_limit: float = 10.0
    perception_range: float = 50.0
    map_x: tuple[float, float] = (-30.0, 30.0)
    map_y: tuple[float, float] = (-15.0, 15.0)
    map_piece_length: float = 30.0
    render_radius: float = 80.0
    lanes: int = 3
    wreck_keyframes: int = 4
    density: float = 0.0
    min_visible_pixels: int = 4

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"WorldConfig.family: expected one of {FAMILIES}, got {self.family!r}")
        if self.sim_hz < 10 or abs(self.sim_hz * KEYFRAME_DT - round(self.sim_hz * KEYFRAME_DT)) > 1e-9:
            raise ValueError(
                f"WorldConfig.sim_hz: expected >= 10 with sim_hz * {KEYFRAME_DT} integral, got {self.sim_hz}"
            )
        if not self.density >= 0.0:
            raise ValueError(f"WorldConfig.density: expected >= 0, got {self.density}")
        if self.min_visible_pixels < 0:
            raise ValueError(f"WorldConfig.min_visible_pixels: expected >= 0, got {self.min_visible_pixels}")
        if self.episode_keyframes < 1:
            raise ValueError(f"WorldConfig.episode_keyframes: expected >= 1, got {self.episode_keyframes}")

    @property
    def substeps(self) -> int:
        """Simulation steps per keyframe."""
        return round(self.sim_hz * KEYFRAME_DT)


# --- family definitions -------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class EgoStart:
    """Where a family puts the ego at reset (highway-env frame) and the lanes it is routed along.

    Attributes:
        position: (2,) highway-env position.
        heading: highway-env heading (clockwise on screen).
        speed: m/s.
        nodes: the road-network nodes of the ego's route, in order.
        lane_id: the lane the route starts on.
    """

    position: np.ndarray
    heading: float
    speed: float
    nodes: Sequence[str]
    lane_id: int


@dataclasses.dataclass(frozen=True)
class FamilyContext:
    """What a family reads and changes of the episode it runs: the World builds one at every reset.

    Attributes:
        config: the episode's WorldConfig.
        env: the highway-env environment, reset with the episode's seed (its spawner, its own ego).
        road: env.road: the network and the road users a family arranges, adds and removes.
        rng: the episode's random stream (shared with the World: traffic, routes, trucks).
    """

    config: WorldConfig
    env: AbstractEnv
    road: Road
    rng: np.random.Generator


class Family:
    """One scenario family: its WorldConfig defaults, its highway-env environment, where the ego starts, how traffic
    enters and leaves, and which lane routes the expert may follow. A family overrides only what differs."""

    name: ClassVar[str] = ""
    defaults: ClassVar[Mapping[str, Any]] = {}
    """WorldConfig fields that differ from the dataclass defaults."""
    traffic_class: ClassVar[type[IDMVehicle]] = TrafficIDM
    """The class highway-env spawns its traffic as."""
    crowd: ClassVar[CrowdMix] = URBAN
    """What the crowd is made of at density 1 (crowd.py)."""

    def make_env(self, cfg: WorldConfig, common: dict[str, Any]):
        """The highway-env environment of the family (not reset yet); `common` holds the shared env settings."""
        raise NotImplementedError

    def start(self, ctx: FamilyContext) -> EgoStart:
        """Take highway-env's own ego out of `ctx.road`, arrange the initial traffic and say where the ego starts."""
        raise NotImplementedError

    def route_lanes(self, ctx: FamilyContext, start: EgoStart) -> list[tuple]:
        """The lanes along which route progress is measured: by default the ego's route from its start lane."""
        return resolve_lanes(ctx.road.network, start.nodes, start.lane_id)

    def lane_routes(self, ctx: FamilyContext, start: EgoStart, route_lanes: list[tuple]) -> list[Route]:
        """Drivable lane routes the expert may follow or change into; the first is the one the ego starts on. By
        default the route itself."""
        return [build_route(ctx.road.network, route_lanes)]

    def update_traffic(self, ctx: FamilyContext, ego: Vehicle, route: Route) -> None:
        """Entries and exits of traffic after each keyframe, given the ego and its route (by default none)."""

    def inside_junction(self, lane_index: tuple) -> bool:
        """Whether a lane lies inside a junction with right-of-way rules (regulation.py; by default none does)."""
        return False


def _take_env_ego(ctx: FamilyContext) -> tuple[np.ndarray, float, float]:
    """Remove highway-env's own controlled vehicle; return its position, heading and speed."""
    ego = ctx.env.vehicle
    ctx.road.vehicles.remove(ego)
    return ego.position.copy(), float(ego.heading), float(ego.speed)


class Intersection(Family):
    """highway-env's 4-way junction with its right-of-way rules, its own initial traffic and spawning; the ego from
    the south to a random exit."""

    name = "intersection"
    defaults: ClassVar[Mapping[str, Any]] = {
        "route_length": 85.0,
        "traffic": 14,
        "spawn_probability": 0.6,
        "ego_speed_limit": 10.0,
    }
    traffic_class = IntersectionIDM

    def make_env(self, cfg: WorldConfig, common: dict[str, Any]):
        from highway_env.envs.intersection_env import IntersectionEnv

        return IntersectionEnv(config={**common, "initial_vehicle_count": cfg.traffic, "destination": None})

    def start(self, ctx: FamilyContext) -> EgoStart:
        ego = ctx.env.vehicle
        destination = ego.route[-1][1] if ego.route else "o1"
        position, heading, speed = _take_env_ego(ctx)
        nodes = ctx.road.network.shortest_path("o0", destination)
        return EgoStart(position, heading, speed, nodes, 0)

    def update_traffic(self, ctx: FamilyContext, ego: Vehicle, route: Route) -> None:
        ctx.env._clear_vehicles()
        ctx.env._spawn_vehicle(spawn_probability=ctx.config.spawn_probability)

    def inside_junction(self, lane_index: tuple) -> bool:
        """highway-env's junction lanes run from an inner entry node ("ir<i>") to an inner exit node ("il<j>")."""
        return bool(lane_index) and lane_index[0].startswith("ir") and lane_index[1].startswith("il")


RING_SPEED_LIMIT = 10.0
"""Speed limit (m/s) of the roundabout's ring and curved entries and exits."""


class Roundabout(Family):
    """The 2-lane generic roundabout (ring limited to RING_SPEED_LIMIT), initial vehicles plus entries; the ego from
    the south entry to a random exit."""

    name = "roundabout"
    defaults: ClassVar[Mapping[str, Any]] = {
        "route_length": 110.0,
        "traffic": 10,
        "spawn_probability": 0.06,
        "ego_speed_limit": 11.0,
    }

    def make_env(self, cfg: WorldConfig, common: dict[str, Any]):
        from highway_env.envs.roundabout_env import RoundaboutGenericEnv

        return RoundaboutGenericEnv(config={**common, "vehicles_count": cfg.traffic})

    def start(self, ctx: FamilyContext) -> EgoStart:
        """Ego at the south entry, bound for a random exit. The ring and its entry/exit curves get a 10 m/s limit
        (highway-env leaves them at 20 m/s: IDM traffic then laps a 20 m ring at 14-18 m/s and rarely leaves a gap)."""
        for lane in ctx.road.network.lanes_list():
            if not isinstance(lane, StraightLane) or isinstance(lane, SineLane):
                lane.speed_limit = RING_SPEED_LIMIT
        for v in ctx.road.vehicles:
            v.target_speed = min(getattr(v, "target_speed", RING_SPEED_LIMIT), RING_SPEED_LIMIT)
        position, heading, speed = _take_env_ego(ctx)
        exit_node = ["exr", "nxr", "wxr"][int(ctx.rng.integers(3))]
        nodes = ctx.road.network.shortest_path("ser", exit_node)
        return EgoStart(position, heading, speed, nodes, 0)

    def update_traffic(self, ctx: FamilyContext, ego: Vehicle, route: Route) -> None:
        road = ctx.road
        road.vehicles = [v for v in road.vehicles if v is ego or np.linalg.norm(v.position) < 160.0]
        for entry in ("ser", "eer", "ner", "wer"):
            if ctx.rng.uniform() >= ctx.config.spawn_probability:
                continue
            lane_index = (entry, entry[0] + "es", 0)
            v = TrafficIDM.make_on_lane(road, lane_index, longitudinal=float(ctx.rng.uniform(0.0, 30.0)), speed=12.0)
            if any(np.linalg.norm(o.position - v.position) < 20.0 for o in road.vehicles):
                continue
            v.plan_route_to(["exr", "sxr", "nxr", "wxr"][int(ctx.rng.integers(4))])
            v.randomize_behavior()
            road.vehicles.append(v)


class Merge(Family):
    """The ego on the on-ramp of a `lanes`-lane road with IDM traffic at 25-45 m gaps, and ramp traffic."""

    name = "merge"
    crowd = MOTORWAY
    defaults: ClassVar[Mapping[str, Any]] = {
        "route_length": 330.0,
        "traffic": 24,
        "spawn_probability": 0.5,
        "ego_speed_limit": 28.0,
        "lanes": 2,
    }

    def make_env(self, cfg: WorldConfig, common: dict[str, Any]):
        from highway_env.envs.merge_env import MergeGenericEnv

        return MergeGenericEnv(
            config={**common, "vehicles_count": cfg.traffic, "lanes_count": cfg.lanes, "after_merge_length": 400}
        )

    def start(self, ctx: FamilyContext) -> EgoStart:
        """Ego on the on-ramp; main-road lanes filled with IDM traffic at 25-45 m gaps (highway-env's own 15 m gaps at
        30 m/s make IDM pile up), plus ramp traffic ahead of and behind the ego."""
        _take_env_ego(ctx)
        road = ctx.road
        road.vehicles = []
        lane = road.network.get_lane(("j", "k", 0))
        s = float(ctx.rng.uniform(40.0, 70.0))
        placed = 0
        for lane_id in range(ctx.config.lanes):
            x = float(ctx.rng.uniform(0.0, 20.0))
            while x < 600.0 and placed < ctx.config.traffic:
                section = ("a", "b") if x < 230.0 else ("b", "c") if x < 310.0 else ("c", "d")
                start = road.network.get_lane((*section, lane_id)).start[0]
                v = TrafficIDM.make_on_lane(
                    road, (*section, lane_id), longitudinal=x - start, speed=float(ctx.rng.uniform(21.0, 25.0))
                )
                v.randomize_behavior()
                road.vehicles.append(v)
                placed += 1
                x += float(ctx.rng.uniform(25.0, 45.0))
        _spawn_ramp(ctx.road, s + 35.0)
        _spawn_ramp(ctx.road, s - 30.0)
        return EgoStart(lane.position(s, 0.0), float(lane.heading_at(s)), 22.0, ["j", "k", "b", "c", "d"], 0)

    def route_lanes(self, ctx: FamilyContext, start: EgoStart) -> list[tuple]:
        """Progress is measured along the main road's merge-side lane."""
        return [(a, b, ctx.config.lanes - 1) for a, b in (("a", "b"), ("b", "c"), ("c", "d"))]

    def lane_routes(self, ctx: FamilyContext, start: EgoStart, route_lanes: list[tuple]) -> list[Route]:
        """The on-ramp (it ends at an obstacle) and every main-road lane from the merge section on."""
        net = ctx.road.network
        ramp = [("j", "k", 0), ("k", "b", 0), ("b", "c", ctx.config.lanes)]
        mains = [[("b", "c", i), ("c", "d", i)] for i in range(ctx.config.lanes)]
        return [build_route(net, ramp)] + [build_route(net, lanes) for lanes in mains]

    def update_traffic(self, ctx: FamilyContext, ego: Vehicle, route: Route) -> None:
        """Vehicles 50 m past the route's end leave; new ones enter at the road's start and now and then the ramp."""
        road = ctx.road
        end = route.points[:, 0].max()
        road.vehicles = [v for v in road.vehicles if v is ego or v.position[0] < end + 50.0]
        for lane_id in range(ctx.config.lanes):
            if ctx.rng.uniform() >= ctx.config.spawn_probability:
                continue
            speed = float(ctx.rng.uniform(22, 26))
            v = TrafficIDM.make_on_lane(road, ("a", "b", lane_id), longitudinal=0.0, speed=speed)
            if any(np.linalg.norm(o.position - v.position) < 25.0 for o in road.vehicles):
                continue
            v.randomize_behavior()
            road.vehicles.append(v)
        if ctx.rng.uniform() < ctx.config.spawn_probability * 0.3:
            _spawn_ramp(road, 0.0)


def _spawn_ramp(road: Road, s: float) -> None:
    """A vehicle on the on-ramp `s` m from its start, unless another stands within 15 m."""
    lane_index = ("j", "k", 0)
    v = TrafficIDM.make_on_lane(road, lane_index, longitudinal=s, speed=20.0)
    if any(np.linalg.norm(o.position - v.position) < 15.0 for o in road.vehicles):
        return
    v.target_speed = 25.0
    road.vehicles.append(v)


class Highway(Family):
    """`lanes` lanes of dense traffic, all placed at reset (nothing enters or leaves); the ego replaces a vehicle
    40 % of the way along the queue."""

    name = "highway"
    crowd = MOTORWAY
    defaults: ClassVar[Mapping[str, Any]] = {
        "route_length": 300.0,
        "traffic": 60,
        "spawn_probability": 0.0,
        "ego_speed_limit": 28.0,
        "lanes": 4,
    }

    def make_env(self, cfg: WorldConfig, common: dict[str, Any]):
        from highway_env.envs.highway_env import HighwayEnv

        return HighwayEnv(
            config={**common, "vehicles_count": cfg.traffic, "lanes_count": cfg.lanes, "vehicles_density": 2.0}
        )

    def start(self, ctx: FamilyContext) -> EgoStart:
        _take_env_ego(ctx)
        vehicles = sorted(ctx.road.vehicles, key=lambda v: v.position[0])
        pick = vehicles[int(len(vehicles) * 0.4)]
        ctx.road.vehicles.remove(pick)
        return EgoStart(pick.position.copy(), float(pick.heading), float(pick.speed), ["0", "1"], pick.lane_index[2])

    def lane_routes(self, ctx: FamilyContext, start: EgoStart, route_lanes: list[tuple]) -> list[Route]:
        """The route, then every other lane of the road."""
        net = ctx.road.network
        routes = [build_route(net, route_lanes)]
        for lane_id in range(ctx.config.lanes):
            lanes = [(a, b, lane_id) for a, b in itertools.pairwise(start.nodes)]
            if lanes != route_lanes:
                routes.append(build_route(net, lanes))
        return routes


class City(Intersection):
    """An urban intersection with the full crowd at nuScenes density: the intersection family's junction,
    traffic and ego, with parked vehicles, pedestrians on sidewalks and crosswalks, riders and a work zone
    (crowd.URBAN at density 1, about 35 boxes within 50 m of the ego per keyframe)."""

    name = "city"
    defaults: ClassVar[Mapping[str, Any]] = {**Intersection.defaults, "density": 1.0}


DEFINITIONS: dict[str, Family] = {f.name: f for f in (Intersection(), Roundabout(), Merge(), Highway(), City())}
"""Each family's definition by name."""
FAMILIES: tuple[str, ...] = tuple(DEFINITIONS)
"""The scenario families, in the order `--family all` records them: intersection, roundabout, merge, highway, city."""


def definition(family: str) -> Family:
    """The Family of a name (ValueError naming the families otherwise)."""
    if family not in DEFINITIONS:
        raise ValueError(f"family: expected one of {FAMILIES}, got {family!r}")
    return DEFINITIONS[family]


def family_config(family: str, **overrides) -> WorldConfig:
    """The default `WorldConfig` of a family, with fields replaced by `overrides` (e.g. shorter tests)."""
    return WorldConfig(family=family, **{**definition(family).defaults, **overrides})


def make_env(cfg: WorldConfig, seed: int):
    """A highway-env environment of the family, reset with `seed` (we use its road, traffic models and spawner)."""
    cls = definition(cfg.family).traffic_class
    common = {
        "simulation_frequency": cfg.sim_hz,
        "policy_frequency": 2,
        "neighbour_vehicles_connected_lanes": False,
        "other_vehicles_type": f"{cls.__module__}.{cls.__name__}",
    }
    env = definition(cfg.family).make_env(cfg, common)
    env.reset(seed=int(seed))
    return env
