"""A small dataset in the exact nuScenes v1.0 on-disk format, generated from a scripted drive.

nuScenes cannot be downloaded here, so the converter (gamead/data/nuscenes.py) and the devkit evaluation
(gamead/metrics/detection.py) are tested on this generated dataset instead. Everything is produced by code from one
scripted world: a four-way intersection (a four-lane east-west road crossing a two-lane north-south road), an ego car
that drives straight through it in one scene and turns left in the other, and a handful of scripted agents.

What is written under `root` (the layout of the real dataset):

- `<version>/*.json`: all 13 tables (category, attribute, visibility, instance, sensor, calibrated_sensor, ego_pose,
  log, scene, sample, sample_data, sample_annotation, map) and `splits.json` (a custom split, for the devkit's
  evaluation) naming both scenes.
- `samples/CAM_*/...jpg`: 6 cameras per keyframe, rendered with the calibration stored in the tables (flat sky and
  ground, every agent box filled in a colour per class), so projections can be checked against pixels.
- `samples/LIDAR_TOP/...pcd.bin`: float32 (x, y, z, intensity, ring) points in the LIDAR_TOP frame, sampled inside the
  agent boxes and on the ground; `num_lidar_pts` of each annotation is counted from exactly these points.
- `can_bus/scene-0001_{pose,steeranglefeedback}.json`: CAN bus for the first scene only (the second has none).
- `maps/<token>.png` (the semantic-prior mask the `map` table names), `maps/basemap/<location>.png` and
  `maps/expansion/<location>.json` (map expansion v1.3: nodes, lines, polygons, drivable area, road segments,
  road blocks, lanes, lane connectors, lane and road dividers, pedestrian crossings, arcline paths, connectivity).

nuScenes conventions used (from the devkit's documentation): global frame x east, y north, z up in metres, equal to
the map frame of the location; ego frame x forward, y left, z up; LIDAR_TOP frame x right, y forward, z up; camera
frame x right, y down, z forward; quaternions (w, x, y, z); box `size` = (width, length, height), the box's x axis
along its length; timestamps in microseconds; keyframes at 2 Hz.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from gamead.data.nuscenes_poses import flat_transform, matrix_quaternion, quaternion_matrix, yaw_quaternion
from gamead.io import write_json

LOCATION = "boston-seaport"
"""The devkit only accepts its four location names; the fixture's map lives under this one."""
CANVAS = (300.0, 300.0)
"""Map extent in metres (x, y); global coordinates are map coordinates."""
LANE_WIDTH = 3.5
CENTER = (150.0, 150.0)
"""Intersection centre."""
EW_LANES = 2
"""Lanes per direction on the east-west road (the north-south road has 1)."""
KEYFRAME_US = 500_000
"""Microseconds between keyframes (2 Hz)."""
LIDAR_TRANSLATION = (0.943, 0.0, 1.84)
"""LIDAR_TOP mounting point in the ego frame (metres), close to the real rig's."""
LIDAR_ROTATION = (math.cos(-math.pi / 4), 0.0, 0.0, math.sin(-math.pi / 4))
"""LIDAR_TOP -> ego rotation: -90 degrees about z, so lidar x points to the ego's right and lidar y forward."""
CAN_SCENE = "scene-0001"
"""The only scene with CAN bus files."""

CAMERA_RIG: tuple[tuple[str, tuple[float, float, float], float, float], ...] = (
    ("CAM_FRONT", (1.70, 0.00, 1.51), 0.0, 70.0),
    ("CAM_FRONT_RIGHT", (1.55, -0.49, 1.50), -55.0, 70.0),
    ("CAM_FRONT_LEFT", (1.52, 0.49, 1.51), 55.0, 70.0),
    ("CAM_BACK", (0.03, 0.00, 1.57), 180.0, 110.0),
    ("CAM_BACK_LEFT", (1.04, 0.48, 1.56), 110.0, 70.0),
    ("CAM_BACK_RIGHT", (1.03, -0.48, 1.55), -110.0, 70.0),
)
"""(channel, position in the ego frame, yaw in degrees, horizontal field of view in degrees)."""
CAMERA_OFFSET_US = 8_000
"""Each camera fires this much later than the previous one after the LiDAR (the real rig's sweep, roughly)."""

CLASS_COLOURS: dict[str, tuple[int, int, int]] = {
    "vehicle.car": (255, 0, 0),
    "vehicle.truck": (0, 0, 255),
    "vehicle.bus.rigid": (255, 255, 0),
    "vehicle.motorcycle": (255, 0, 255),
    "vehicle.bicycle": (0, 255, 255),
    "human.pedestrian.adult": (255, 128, 0),
    "movable_object.barrier": (128, 0, 255),
    "movable_object.trafficcone": (0, 255, 0),
    "animal": (128, 64, 0),
}
"""RGB fill colour of each category in the rendered images."""

ATTRIBUTES = (
    "vehicle.moving",
    "vehicle.stopped",
    "vehicle.parked",
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "pedestrian.moving",
)
VISIBILITY_LEVELS = ("v0-40", "v40-60", "v60-80", "v80-100")
"""Visibility tokens are "1" ... "4" for these levels, as in nuScenes."""


@dataclasses.dataclass(frozen=True)
class FixtureConfig:
    """How big the generated dataset is.

    Attributes:
        version: table folder name (the devkit checks split names against its suffix: "mini", "trainval", "test").
        image_size: (width, height) of the JPEGs; 16:9 like nuScenes' 1600 x 900.
        ground_points: LiDAR points sampled on the ground per sweep.
        max_box_points: LiDAR points sampled inside the nearest boxes (fewer with distance).
        seed: random seed for the LiDAR points.
    """

    version: str = "v1.0-mini"
    image_size: tuple[int, int] = (800, 450)
    ground_points: int = 200
    max_box_points: int = 60
    seed: int = 0


def token(*parts: object) -> str:
    """A deterministic 32-hex-digit token (nuScenes tokens look like this) for a name."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


# --- the scripted world -------------------------------------------------------------------------------------------


class Path2D:
    """A polyline with arc-length lookup: position and heading at a distance along it."""

    def __init__(self, points: Sequence[Sequence[float]]):
        pts = np.asarray(points, dtype=np.float64)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9])
        self.points = pts[keep]  # consecutive duplicates dropped
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, dist: float) -> tuple[float, float, float]:
        """(x, y, yaw) at arc length `dist` (clamped to the path; the last segment extends beyond the end)."""
        i = int(np.clip(np.searchsorted(self.s, dist, side="right") - 1, 0, len(self.s) - 2))
        a, b = self.points[i], self.points[i + 1]
        frac = (dist - self.s[i]) / max(self.s[i + 1] - self.s[i], 1e-12)
        p = a + frac * (b - a)
        return float(p[0]), float(p[1]), math.atan2(b[1] - a[1], b[0] - a[0])


def left_turn_path(start_x: float, lane_y: float, exit_x: float, end_y: float, radius: float) -> Path2D:
    """East along y = lane_y, a quarter circle to the left, then north along x = exit_x."""
    cx, cy = exit_x - radius, lane_y + radius
    arc = [(cx + radius * math.sin(a), cy - radius * math.cos(a)) for a in np.linspace(0, math.pi / 2, 46)]
    return Path2D([(start_x, lane_y), *arc, (exit_x, end_y)])


@dataclasses.dataclass(frozen=True)
class AgentScript:
    """One scripted agent: it moves along `path` at `speed` from arc length `start`, seen in frames [first, last].

    Attributes:
        name: unique name within the scene (becomes the instance token's seed).
        category: nuScenes category name.
        size: (width, length, height) in metres (nuScenes order).
        path: where it drives.
        start: arc length at the scene's first keyframe.
        speed: m/s along the path (0: static).
        first: first keyframe index in which it is annotated.
        last: last keyframe index in which it is annotated (inclusive).
        attribute: attribute name or "" for none.
        visibility: visibility token "1" ... "4".
        occluded: if True no LiDAR point hits it (num_lidar_pts = 0, as for real occluded annotations).
    """

    name: str
    category: str
    size: tuple[float, float, float]
    path: Path2D
    start: float
    speed: float
    first: int
    last: int
    attribute: str = ""
    visibility: str = "4"
    occluded: bool = False

    def pose(self, t: float) -> tuple[float, float, float]:
        """Global (x, y, yaw) at t seconds after the scene's first keyframe."""
        return self.path.at(self.start + self.speed * t)


@dataclasses.dataclass(frozen=True)
class SceneScript:
    """One scripted scene: the ego's path and speed, its length in keyframes and its agents.

    Attributes:
        name: "scene-%04d" (the CAN bus API requires this form).
        ego_path: the ego's route.
        ego_start: arc length at the first keyframe.
        ego_speed: m/s.
        num_samples: keyframes in the scene.
        agents: the scripted agents.
        t0_us: timestamp of the first keyframe in microseconds.
    """

    name: str
    ego_path: Path2D
    ego_start: float
    ego_speed: float
    num_samples: int
    agents: tuple[AgentScript, ...]
    t0_us: int

    def ego(self, t: float) -> tuple[float, float, float]:
        return self.ego_path.at(self.ego_start + self.ego_speed * t)


def lane_y(direction: int, index: int) -> float:
    """Centre y of east-west lane `index` (0 = next to the centre line); direction +1 eastbound, -1 westbound."""
    return CENTER[1] - direction * LANE_WIDTH * (index + 0.5)


def lane_x(direction: int) -> float:
    """Centre x of the north-south lane; direction +1 northbound (east side), -1 southbound."""
    return CENTER[0] + direction * LANE_WIDTH * 0.5


# --- the two scenes, as data ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class AgentRecord:
    """One agent of a scene table: AgentScript's fields, with its path given by name or as a parked pose.

    Attributes:
        name, category, size, start, speed, first, last, attribute, visibility, occluded: as in AgentScript.
        path: a name of `named_paths()` to drive along, or a parked pose (x, y, yaw) (global frame, metres, radians).
    """

    name: str
    category: str
    size: tuple[float, float, float]
    path: str | tuple[float, float, float]
    start: float
    speed: float
    first: int
    last: int
    attribute: str = ""
    visibility: str = "4"
    occluded: bool = False

    def script(self, paths: dict[str, Path2D]) -> AgentScript:
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        fields["path"] = paths[self.path] if isinstance(self.path, str) else parked(*self.path)
        return AgentScript(**fields)


@dataclasses.dataclass(frozen=True)
class SceneRecord:
    """One scene of the table: SceneScript's fields, with the ego's path given by name (`named_paths()`)."""

    name: str
    ego_path: str
    ego_start: float
    ego_speed: float
    num_samples: int
    t0_us: int
    agents: tuple[AgentRecord, ...]

    def script(self, paths: dict[str, Path2D]) -> SceneScript:
        agents = tuple(a.script(paths) for a in self.agents)
        return SceneScript(
            self.name, paths[self.ego_path], self.ego_start, self.ego_speed, self.num_samples, agents, self.t0_us
        )


PI = math.pi
SCENES: tuple[SceneRecord, ...] = (
    SceneRecord("scene-0001", "east_inner", 110.0, 8.0, 16, 1_533_151_603_547_590, (
        AgentRecord("lead_car", "vehicle.car", (1.9, 4.6, 1.6), "east_outer", 122.0, 7.0, 0, 15, "vehicle.moving"),
        AgentRecord("oncoming", "vehicle.car", (1.8, 4.4, 1.5), "west_inner", 105.0, 9.0, 0, 10, "vehicle.moving"),
        AgentRecord("truck", "vehicle.truck", (2.5, 7.0, 3.0), (130.0, 159.5, PI), 0.0, 0.0, 0, 15, "vehicle.parked"),
        AgentRecord("walker", "human.pedestrian.adult", (0.6, 0.7, 1.75), "crossing", 0.0, 1.3, 2, 15,
                    "pedestrian.moving", "3"),
        AgentRecord("barrier", "movable_object.barrier", (2.0, 0.5, 1.0), (125.0, 141.5, 0.0), 0.0, 0.0, 0, 15),
        AgentRecord("cone", "movable_object.trafficcone", (0.4, 0.4, 0.7), (138.0, 142.0, 0.0), 0.0, 0.0, 0, 15),
        AgentRecord("cyclist", "vehicle.bicycle", (0.6, 1.8, 1.7), "east_outer", 108.0, 4.0, 0, 15, "cycle.with_rider"),
        AgentRecord("hidden_car", "vehicle.car", (1.9, 4.5, 1.5), (175.0, 159.5, PI), 0.0, 0.0, 0, 15,
                    "vehicle.parked", "1", occluded=True),
        AgentRecord("dog", "animal", (0.4, 0.9, 0.6), (135.0, 161.0, 0.3), 0.0, 0.0, 0, 15),
    )),
    SceneRecord("scene-0002", "left_turn", 28.0, 6.0, 12, 1_533_152_003_547_590, (
        AgentRecord("south_car", "vehicle.car", (1.9, 4.7, 1.6), "south", 110.0, 8.0, 0, 11, "vehicle.moving"),
        AgentRecord("bus", "vehicle.bus.rigid", (2.9, 11.0, 3.4), (120.0, 159.5, PI), 0.0, 0.0, 0, 11,
                    "vehicle.stopped"),
        AgentRecord("moto", "vehicle.motorcycle", (0.8, 2.1, 1.5), "east_outer", 118.0, 6.5, 0, 11, "cycle.with_rider"),
        AgentRecord("stander", "human.pedestrian.adult", (0.6, 0.6, 1.7), (145.0, 159.8, 0.0), 0.0, 0.0, 3, 11,
                    "pedestrian.standing"),
        # annotated in one keyframe only: the devkit's velocity is NaN
        AgentRecord("glimpse", "human.pedestrian.adult", (0.6, 0.6, 1.7), (160.0, 140.0, 1.0), 0.0, 0.0, 4, 4,
                    "pedestrian.standing", "2"),
    )),
)  # fmt: skip
"""The two scripted scenes: straight through the intersection (with CAN bus) and a left turn (without)."""


def parked(x: float, y: float, yaw: float) -> Path2D:
    """A standing agent's path: one metre from (x, y) along yaw (it only sets the heading)."""
    return Path2D([(x, y), (x + math.cos(yaw), y + math.sin(yaw))])


def named_paths() -> dict[str, Path2D]:
    """The lanes the scenes drive along, by name (east-west lanes, the southbound lane, a crossing, the left turn)."""
    return {
        "east_inner": Path2D([(0, lane_y(1, 0)), (CANVAS[0], lane_y(1, 0))]),
        "east_outer": Path2D([(0, lane_y(1, 1)), (CANVAS[0], lane_y(1, 1))]),
        "west_inner": Path2D([(CANVAS[0], lane_y(-1, 0)), (0, lane_y(-1, 0))]),
        "south": Path2D([(lane_x(-1), CANVAS[1]), (lane_x(-1), 0)]),
        "crossing": Path2D([(143.75, 161.0), (143.75, 139.0)]),
        "left_turn": left_turn_path(100.0, lane_y(1, 0), lane_x(1), CANVAS[1], radius=10.0),
    }


def default_scenes() -> tuple[SceneScript, ...]:
    """SCENES as SceneScripts."""
    paths = named_paths()
    return tuple(record.script(paths) for record in SCENES)


# --- the map expansion -------------------------------------------------------------------------------------------


class MapBuilder:
    """Collects map-expansion records (v1.3 schema) while the layout is described with plain shapes."""

    def __init__(self) -> None:
        self.layers: dict[str, list] = {
            name: []
            for name in (
                "node",
                "line",
                "polygon",
                "drivable_area",
                "road_segment",
                "road_block",
                "lane",
                "ped_crossing",
                "walkway",
                "stop_line",
                "carpark_area",
                "road_divider",
                "lane_divider",
                "traffic_light",
                "lane_connector",
            )
        }
        self.arcline_path_3: dict[str, list] = {}
        self.connectivity: dict[str, dict] = {}

    def nodes(self, name: str, points: Sequence[Sequence[float]]) -> list[str]:
        tokens = []
        for i, (x, y) in enumerate(points):
            tok = token("node", name, i)
            self.layers["node"].append({"token": tok, "x": float(x), "y": float(y)})
            tokens.append(tok)
        return tokens

    def line(self, name: str, points: Sequence[Sequence[float]]) -> str:
        tok = token("line", name)
        self.layers["line"].append({"token": tok, "node_tokens": self.nodes(f"line/{name}", points)})
        return tok

    def polygon(self, name: str, points: Sequence[Sequence[float]]) -> str:
        tok = token("polygon", name)
        exterior = self.nodes(f"polygon/{name}", points)
        self.layers["polygon"].append({"token": tok, "exterior_node_tokens": exterior, "holes": []})
        return tok

    def record(self, layer: str, name: str, **fields: object) -> str:
        tok = token(layer, name)
        self.layers[layer].append({"token": tok, **fields})
        return tok

    def to_json(self) -> dict:
        return {
            "version": "1.3",
            "canvas_edge": list(CANVAS),
            **self.layers,
            "arcline_path_3": self.arcline_path_3,
            "connectivity": self.connectivity,
        }


def rect(x0: float, y0: float, x1: float, y1: float) -> list[tuple[float, float]]:
    """Counter-clockwise rectangle corners."""
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


def straight_arcline(start: tuple[float, float], end: tuple[float, float]) -> dict:
    """An arcline path record for a straight piece (shape LSL with zero-length arcs)."""
    yaw = math.atan2(end[1] - start[1], end[0] - start[0])
    length = math.hypot(end[0] - start[0], end[1] - start[1])
    return {
        "start_pose": [start[0], start[1], yaw],
        "end_pose": [end[0], end[1], yaw],
        "shape": "LSL",
        "radius": 999.0,
        "segment_length": [0.0, length, 0.0],
    }


def build_map() -> tuple[dict, dict[str, str]]:
    """The intersection's map expansion JSON and the tokens of named records (for tests: "east_inner_w", ...)."""
    m = MapBuilder()
    cx, cy = CENTER
    half_ew, half_ns = EW_LANES * LANE_WIDTH, LANE_WIDTH
    x_w, x_e, y_s, y_n = cx - half_ns, cx + half_ns, cy - half_ew, cy + half_ew
    named: dict[str, str] = {}
    arms = {
        "w": rect(0.0, y_s, x_w, y_n),
        "e": rect(x_e, y_s, CANVAS[0], y_n),
        "s": rect(x_w, 0.0, x_e, y_s),
        "n": rect(x_w, y_n, x_e, CANVAS[1]),
        "x": rect(x_w, y_s, x_e, y_n),
    }
    drivable = token("drivable_area", "all")
    polygons = []
    for arm, corners in arms.items():
        poly = m.polygon(f"segment/{arm}", corners)
        polygons.append(poly)
        named[f"segment_{arm}"] = m.record(
            "road_segment", arm, polygon_token=poly, is_intersection=arm == "x", drivable_area_token=drivable
        )
        if arm != "x":
            m.record(
                "road_block",
                arm,
                polygon_token=m.polygon(f"block/{arm}", corners),
                from_edge_line_token=m.line(f"block/{arm}/from", corners[:2]),
                to_edge_line_token=m.line(f"block/{arm}/to", corners[2:]),
                road_segment_token=named[f"segment_{arm}"],
            )
    m.layers["drivable_area"].append({"token": drivable, "polygon_tokens": polygons})

    # Dividers: the road divider on the centre line of each arm, lane dividers between same-direction lanes.
    for arm, (a, b) in {
        "w": ((0.0, cy), (x_w, cy)),
        "e": ((x_e, cy), (CANVAS[0], cy)),
        "s": ((cx, 0.0), (cx, y_s)),
        "n": ((cx, y_n), (cx, CANVAS[1])),
    }.items():
        named[f"road_divider_{arm}"] = m.record(
            "road_divider",
            arm,
            line_token=m.line(f"road_divider/{arm}", [a, b]),
            road_segment_token=named[f"segment_{arm}"],
        )
    for arm, (x0, x1) in {"w": (0.0, x_w), "e": (x_e, CANVAS[0])}.items():
        for side in (1, -1):
            y = cy - side * LANE_WIDTH
            pts = [(x0, y), ((x0 + x1) / 2, y), (x1, y)]
            line = m.line(f"lane_divider/{arm}/{side}", pts)
            nodes = m.layers["line"][-1]["node_tokens"]
            named[f"lane_divider_{arm}_{side}"] = m.record(
                "lane_divider",
                f"{arm}/{side}",
                line_token=line,
                lane_divider_segments=[{"node_token": n, "segment_type": "DOUBLE_DASHED_WHITE"} for n in nodes],
            )

    _add_lanes(m, named, x_w, x_e, y_s, y_n)

    # Pedestrian crossings: one across each east-west arm, and two overlapping halves across the south arm (merged by
    # the converter into one element).
    crossings = {
        "w": rect(x_w - 4.5, y_s, x_w - 1.0, y_n),
        "e": rect(x_e + 1.0, y_s, x_e + 4.5, y_n),
        "s_left": rect(x_w, y_s - 4.5, cx + 0.2, y_s - 1.0),
        "s_right": rect(cx - 0.2, y_s - 4.5, x_e, y_s - 1.0),
    }
    for name, corners in crossings.items():
        arm = name[0]
        named[f"ped_crossing_{name}"] = m.record(
            "ped_crossing",
            name,
            polygon_token=m.polygon(f"ped/{name}", corners),
            road_segment_token=named[f"segment_{arm}"],
        )
    return m.to_json(), named


def _add_lanes(m: MapBuilder, named: dict[str, str], x_w: float, x_e: float, y_s: float, y_n: float) -> None:
    """Lane polygons with arcline paths on every arm, and lane connectors (straight and one left turn) across."""
    lanes: dict[str, tuple[tuple[float, float], tuple[float, float], float]] = {}
    for i in range(EW_LANES):
        for d, tag in ((1, "east"), (-1, "west")):
            y = lane_y(d, i)
            kind = "inner" if i == 0 else "outer"
            lanes[f"{tag}_{kind}_w"] = ((0.0, y) if d > 0 else (x_w, y), (x_w, y) if d > 0 else (0.0, y), LANE_WIDTH)
            lanes[f"{tag}_{kind}_e"] = (
                (x_e, y) if d > 0 else (CANVAS[0], y),
                (CANVAS[0], y) if d > 0 else (x_e, y),
                LANE_WIDTH,
            )
    for d, tag in ((1, "north"), (-1, "south")):
        x = lane_x(d)
        lanes[f"{tag}_s"] = ((x, 0.0) if d > 0 else (x, y_s), (x, y_s) if d > 0 else (x, 0.0), LANE_WIDTH)
        lanes[f"{tag}_n"] = ((x, y_n) if d > 0 else (x, CANVAS[1]), (x, CANVAS[1]) if d > 0 else (x, y_n), LANE_WIDTH)
    for name, (a, b, width) in lanes.items():
        corners = _lane_corners(a, b, width)
        named[f"lane_{name}"] = m.record(
            "lane",
            name,
            polygon_token=m.polygon(f"lane/{name}", corners),
            lane_type="CAR",
            from_edge_line_token=m.line(f"lane/{name}/from", [corners[0], corners[3]]),
            to_edge_line_token=m.line(f"lane/{name}/to", [corners[1], corners[2]]),
            left_lane_divider_segments=[
                {"node_token": n, "segment_type": "DOUBLE_SOLID_YELLOW"}
                for n in m.nodes(f"lane/{name}/left", corners[2:])
            ],
            right_lane_divider_segments=[
                {"node_token": n, "segment_type": "SINGLE_SOLID_WHITE"}
                for n in m.nodes(f"lane/{name}/right", corners[:2])
            ],
        )
        m.arcline_path_3[named[f"lane_{name}"]] = [straight_arcline(a, b)]
    connectors = {
        "east_inner_straight": ("east_inner_w", "east_inner_e"),
        "east_outer_straight": ("east_outer_w", "east_outer_e"),
        "west_inner_straight": ("west_inner_e", "west_inner_w"),
        "north_straight": ("north_s", "north_n"),
        "east_inner_left": ("east_inner_w", "north_n"),
    }
    for name, (src, dst) in connectors.items():
        a, b = lanes[src][1], lanes[dst][0]
        if name.endswith("left"):
            radius = b[0] - a[0]
            path = {
                "start_pose": [a[0], a[1], 0.0],
                "end_pose": [b[0], b[1], math.pi / 2],
                "shape": "LSL",
                "radius": radius,
                "segment_length": [radius * math.pi / 2, b[1] - a[1] - radius, 0.0],  # arc, then straight north
            }
            centre = left_turn_path(a[0], a[1], b[0], b[1], radius).points
            corners = [tuple(p) for p in _offset(centre, -LANE_WIDTH / 2)] + [
                tuple(p) for p in _offset(centre, LANE_WIDTH / 2)[::-1]
            ]
        else:
            path = straight_arcline(a, b)
            corners = _lane_corners(a, b, LANE_WIDTH)
        tok = m.record("lane_connector", name, polygon_token=m.polygon(f"connector/{name}", corners))
        named[f"connector_{name}"] = tok
        m.arcline_path_3[tok] = [path]
        src_tok, dst_tok = named[f"lane_{src}"], named[f"lane_{dst}"]
        m.connectivity.setdefault(tok, {"incoming": [], "outgoing": []})
        m.connectivity[tok]["incoming"].append(src_tok)
        m.connectivity[tok]["outgoing"].append(dst_tok)
        m.connectivity.setdefault(src_tok, {"incoming": [], "outgoing": []})["outgoing"].append(tok)
        m.connectivity.setdefault(dst_tok, {"incoming": [], "outgoing": []})["incoming"].append(tok)
    for name in lanes:
        m.connectivity.setdefault(named[f"lane_{name}"], {"incoming": [], "outgoing": []})


def _lane_corners(a: tuple[float, float], b: tuple[float, float], width: float) -> list[tuple[float, float]]:
    """Rectangle around the centre line a -> b: right start, right end, left end, left start."""
    d = np.subtract(b, a) / max(math.dist(a, b), 1e-12)
    left = np.array([-d[1], d[0]]) * width / 2
    return [tuple(np.add(a, -left)), tuple(np.add(b, -left)), tuple(np.add(b, left)), tuple(np.add(a, left))]


def _offset(points: np.ndarray, dist: float) -> np.ndarray:
    """Offset a polyline (L, 2) sideways by `dist` (positive: to the left of the direction of travel)."""
    d = np.gradient(points, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return points + dist * np.stack([-d[:, 1], d[:, 0]], -1)


def rasterize_map(map_json: dict, resolution: float) -> np.ndarray:
    """A uint8 mask (255 = drivable) of the drivable area at `resolution` m/px, row 0 at the map's top (max y)."""
    h, w = round(CANVAS[1] / resolution), round(CANVAS[0] / resolution)
    mask = np.zeros((h, w), dtype=np.uint8)
    nodes = {n["token"]: (n["x"], n["y"]) for n in map_json["node"]}
    polys = {p["token"]: p for p in map_json["polygon"]}
    for area in map_json["drivable_area"]:
        for tok in area["polygon_tokens"]:
            pts = np.array([nodes[n] for n in polys[tok]["exterior_node_tokens"]])
            px = np.stack([pts[:, 0] / resolution, h - pts[:, 1] / resolution], -1)
            cv2.fillPoly(mask, [np.round(px).astype(np.int32)], (255,))  # the Scalar cv2 makes of 255, as typed
    return mask


# --- sensors and tables ------------------------------------------------------------------------------------------


def camera_rotation(yaw_deg: float) -> np.ndarray:
    """(3, 3) camera -> ego rotation of a level camera looking along `yaw_deg` (camera x right, y down, z forward)."""
    yaw = math.radians(yaw_deg)
    forward = [math.cos(yaw), math.sin(yaw), 0.0]
    right = [math.sin(yaw), -math.cos(yaw), 0.0]
    down = [0.0, 0.0, -1.0]
    return np.array([right, down, forward]).T  # columns = camera axes in the ego frame


def camera_intrinsic(fov_deg: float, size: tuple[int, int]) -> np.ndarray:
    """(3, 3) pinhole matrix with the principal point at the image centre."""
    w, h = size
    f = (w / 2) / math.tan(math.radians(fov_deg) / 2)
    return np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])


def box_corners_3d(x: float, y: float, z: float, size: Sequence[float], yaw: float) -> np.ndarray:
    """(8, 3) corners of a box with centre (x, y, z), nuScenes size (w, l, h) and heading yaw."""
    width, length, height = size
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    local = signs * np.array([length, width, height]) / 2
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return local @ rot.T + np.array([x, y, z])


def render_camera(
    agents: Sequence[tuple[str, np.ndarray]], global_to_cam: np.ndarray, intrinsic: np.ndarray, size: tuple[int, int]
) -> np.ndarray:
    """(H, W, 3) uint8 RGB image: sky above the horizon, ground below, each box (category, (8, 3) global corners)
    in front of the camera filled with its category colour, far boxes first."""
    w, h = size
    image = np.empty((h, w, 3), dtype=np.uint8)
    horizon = round(float(intrinsic[1, 2]))
    image[:horizon] = (135, 206, 235)
    image[horizon:] = (90, 90, 90)
    drawn = []
    for category, corners in agents:
        cam = (global_to_cam[:3, :3] @ corners.T).T + global_to_cam[:3, 3]  # (8, 3)
        if (cam[:, 2] < 0.5).any():
            continue
        pix = (intrinsic @ cam.T).T
        pix = pix[:, :2] / pix[:, 2:3]
        drawn.append((float(cam[:, 2].mean()), category, pix))
    for _, category, pix in sorted(drawn, key=lambda d: -d[0]):
        pix = np.clip(pix, -4 * w, 4 * w)
        hull = cv2.convexHull(np.round(pix).astype(np.int32))
        cv2.fillConvexPoly(image, hull, CLASS_COLOURS.get(category, (255, 255, 255)))
    return image


@dataclasses.dataclass
class FixtureInfo:
    """What was generated, for tests and examples.

    Attributes:
        root: the dataroot to pass to NuScenes(...) and NuScenesMap(...).
        version: the table folder name.
        scenes: scene names in order.
        location: the map name.
        map_tokens: tokens of named map records ("lane_east_inner_w", "road_divider_w", ...).
        split: the custom split name in splits.json that holds every scene.
    """

    root: Path
    version: str
    scenes: tuple[str, ...]
    location: str
    map_tokens: dict[str, str]
    split: str = "fixture"


class _Tables:
    """The 13 nuScenes tables being filled."""

    NAMES = (
        "category",
        "attribute",
        "visibility",
        "instance",
        "sensor",
        "calibrated_sensor",
        "ego_pose",
        "log",
        "scene",
        "sample",
        "sample_data",
        "sample_annotation",
        "map",
    )

    def __init__(self) -> None:
        self.t: dict[str, list[dict]] = {name: [] for name in self.NAMES}

    def add(self, table: str, **record: object) -> str:
        self.t[table].append(record)
        return str(record["token"])


def make_nuscenes_fixture(
    root: str | Path, config: FixtureConfig = FixtureConfig(), scenes: Sequence[SceneScript] | None = None
) -> FixtureInfo:
    """Generate the dataset under `root` (see the module docstring) and return what was made."""
    root = Path(root)
    scenes = tuple(default_scenes() if scenes is None else scenes)
    rng = np.random.default_rng(config.seed)
    tables = _Tables()
    _static_tables(tables, scenes, config)
    map_json, named = build_map()
    log_tokens = [token("log", s.name) for s in scenes]
    for scene, log_tok in zip(scenes, log_tokens, strict=True):
        tables.add(
            "log",
            token=log_tok,
            logfile=f"fixture-{scene.name}",
            vehicle="n015",
            date_captured="2018-08-01",
            location=LOCATION,
        )
        _write_scene(root, tables, scene, log_tok, config, rng)
    prior = f"maps/{token('map', LOCATION)}.png"
    tables.add("map", token=token("map", LOCATION), log_tokens=log_tokens, category="semantic_prior", filename=prior)
    table_dir = root / config.version
    for name, records in tables.t.items():
        write_json(records, table_dir / f"{name}.json")
    write_json({"fixture": [s.name for s in scenes], "fixture_first": [scenes[0].name]}, table_dir / "splits.json")
    write_json(map_json, root / "maps" / "expansion" / f"{LOCATION}.json")
    (root / "maps" / "basemap").mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(root / prior), rasterize_map(map_json, 0.1))
    cv2.imwrite(str(root / "maps" / "basemap" / f"{LOCATION}.png"), rasterize_map(map_json, 1.0))
    can_scene = next((s for s in scenes if s.name == CAN_SCENE), None)
    if can_scene is not None:
        _write_can_bus(root, can_scene)
    return FixtureInfo(root, config.version, tuple(s.name for s in scenes), LOCATION, named)


def _static_tables(tables: _Tables, scenes: Sequence[SceneScript], config: FixtureConfig) -> None:
    """category, attribute, visibility, sensor and calibrated_sensor."""
    categories = sorted({a.category for s in scenes for a in s.agents})
    for i, name in enumerate(categories):
        tables.add("category", token=token("category", name), name=name, description=f"fixture {name}", index=i)
    for name in ATTRIBUTES:
        tables.add("attribute", token=token("attribute", name), name=name, description=f"fixture {name}")
    for i, level in enumerate(VISIBILITY_LEVELS):
        tables.add("visibility", token=str(i + 1), level=level, description=f"visibility {level}")
    for channel, position, yaw, fov in CAMERA_RIG:
        sensor = tables.add("sensor", token=token("sensor", channel), channel=channel, modality="camera")
        tables.add(
            "calibrated_sensor",
            token=token("calibrated_sensor", channel),
            sensor_token=sensor,
            translation=list(position),
            rotation=matrix_quaternion(camera_rotation(yaw)),
            camera_intrinsic=camera_intrinsic(fov, config.image_size).tolist(),
        )
    sensor = tables.add("sensor", token=token("sensor", "LIDAR_TOP"), channel="LIDAR_TOP", modality="lidar")
    tables.add(
        "calibrated_sensor",
        token=token("calibrated_sensor", "LIDAR_TOP"),
        sensor_token=sensor,
        translation=list(LIDAR_TRANSLATION),
        rotation=list(LIDAR_ROTATION),
        camera_intrinsic=[],
    )


def _link(records: list[dict]) -> None:
    """Fill prev / next tokens of records in order."""
    for i, rec in enumerate(records):
        rec["prev"] = records[i - 1]["token"] if i > 0 else ""
        rec["next"] = records[i + 1]["token"] if i + 1 < len(records) else ""


def _write_scene(
    root: Path, tables: _Tables, scene: SceneScript, log_tok: str, config: FixtureConfig, rng: np.random.Generator
) -> None:
    """Samples, sample_data (LiDAR + 6 cameras with their files), ego poses, instances and annotations of a scene."""
    samples = [
        {
            "token": token("sample", scene.name, k),
            "timestamp": scene.t0_us + k * KEYFRAME_US,
            "scene_token": token("scene", scene.name),
        }
        for k in range(scene.num_samples)
    ]
    _link(samples)
    tables.t["sample"].extend(samples)
    tables.add(
        "scene",
        token=token("scene", scene.name),
        log_token=log_tok,
        nbr_samples=scene.num_samples,
        first_sample_token=samples[0]["token"],
        last_sample_token=samples[-1]["token"],
        name=scene.name,
        description=f"fixture {scene.name}",
    )
    per_channel: dict[str, list[dict]] = {ch: [] for ch, *_ in CAMERA_RIG}
    per_channel["LIDAR_TOP"] = []
    annotations: dict[str, list[dict]] = {a.name: [] for a in scene.agents}
    for k, sample in enumerate(samples):
        t = k * KEYFRAME_US / 1e6
        live = [a for a in scene.agents if a.first <= k <= a.last]
        counts = _write_lidar(root, tables, scene, sample, t, live, config, rng, per_channel["LIDAR_TOP"])
        for a in live:
            x, y, yaw = a.pose(t)
            annotations[a.name].append(
                {
                    "token": token("sample_annotation", scene.name, a.name, k),
                    "sample_token": sample["token"],
                    "instance_token": token("instance", scene.name, a.name),
                    "visibility_token": a.visibility,
                    "attribute_tokens": [token("attribute", a.attribute)] if a.attribute else [],
                    "translation": [x, y, a.size[2] / 2],
                    "size": list(a.size),
                    "rotation": yaw_quaternion(yaw),
                    "num_lidar_pts": counts[a.name],
                    "num_radar_pts": 0,
                }
            )
        for c, (channel, *_) in enumerate(CAMERA_RIG):
            _write_camera(root, tables, scene, sample, t, c, live, config, per_channel[channel])
    for records in per_channel.values():
        _link(records)
        tables.t["sample_data"].extend(records)
    for a in scene.agents:
        anns = annotations[a.name]
        if not anns:
            continue
        _link(anns)
        tables.t["sample_annotation"].extend(anns)
        tables.add(
            "instance",
            token=token("instance", scene.name, a.name),
            category_token=token("category", a.category),
            nbr_annotations=len(anns),
            first_annotation_token=anns[0]["token"],
            last_annotation_token=anns[-1]["token"],
        )


def _add_ego_pose(tables: _Tables, scene: SceneScript, timestamp: int) -> tuple[str, np.ndarray]:
    """An ego_pose record at `timestamp` (ego on the ground, z = 0) and its ego -> global matrix."""
    x, y, yaw = scene.ego((timestamp - scene.t0_us) / 1e6)
    tok = tables.add(
        "ego_pose",
        token=token("ego_pose", scene.name, timestamp),
        timestamp=timestamp,
        rotation=yaw_quaternion(yaw),
        translation=[x, y, 0.0],
    )
    return tok, flat_transform(x, y, yaw)


def _write_lidar(
    root: Path,
    tables: _Tables,
    scene: SceneScript,
    sample: dict,
    t: float,
    live: Sequence[AgentScript],
    config: FixtureConfig,
    rng: np.random.Generator,
    records: list[dict],
) -> dict[str, int]:
    """Write the LIDAR_TOP sweep of a keyframe; return the number of points in each live agent's box."""
    from nuscenes.utils.data_classes import Box
    from nuscenes.utils.geometry_utils import points_in_box
    from pyquaternion import Quaternion

    timestamp = sample["timestamp"]
    ego_tok, ego2global = _add_ego_pose(tables, scene, timestamp)
    lidar2ego = np.eye(4)
    lidar2ego[:3, :3] = quaternion_matrix(LIDAR_ROTATION)
    lidar2ego[:3, 3] = LIDAR_TRANSLATION
    ex, ey = ego2global[0, 3], ego2global[1, 3]
    r = rng.uniform(3.0, 40.0, config.ground_points)
    phi = rng.uniform(-math.pi, math.pi, config.ground_points)
    pts = [np.stack([ex + r * np.cos(phi), ey + r * np.sin(phi), np.full_like(r, -0.05)], -1)]
    boxes = {}
    for a in live:
        x, y, yaw = a.pose(t)
        boxes[a.name] = Box([x, y, a.size[2] / 2], list(a.size), Quaternion(yaw_quaternion(yaw)))
        dist = math.hypot(x - ex, y - ey)
        if a.occluded or dist > 60.0:
            continue
        n = int(np.clip(config.max_box_points * 10.0 / max(dist, 10.0), 2, config.max_box_points))
        local = rng.uniform(-0.45, 0.45, (n, 3)) * np.array([a.size[1], a.size[0], a.size[2]])
        pts.append(_rotate_local(local, x, y, a.size[2] / 2, yaw))
    world = np.concatenate(pts)  # (P, 3) global
    counts = {name: int(points_in_box(box, world.T).sum()) for name, box in boxes.items()}
    global2lidar = np.linalg.inv(ego2global @ lidar2ego)
    local = world @ global2lidar[:3, :3].T + global2lidar[:3, 3]
    cloud = np.zeros((len(local), 5), dtype=np.float32)
    cloud[:, :3] = local
    cloud[:, 3] = rng.uniform(0, 255, len(local))
    cloud[:, 4] = rng.integers(0, 32, len(local))
    filename = f"samples/LIDAR_TOP/{scene.name}__LIDAR_TOP__{timestamp}.pcd.bin"
    (root / filename).parent.mkdir(parents=True, exist_ok=True)
    cloud.tofile(root / filename)
    records.append(
        {
            "token": token("sample_data", scene.name, "LIDAR_TOP", timestamp),
            "sample_token": sample["token"],
            "ego_pose_token": ego_tok,
            "calibrated_sensor_token": token("calibrated_sensor", "LIDAR_TOP"),
            "timestamp": timestamp,
            "fileformat": "pcd",
            "is_key_frame": True,
            "height": 0,
            "width": 0,
            "filename": filename,
        }
    )
    return counts


def _rotate_local(local: np.ndarray, x: float, y: float, z: float, yaw: float) -> np.ndarray:
    """Box-frame points (P, 3) (x along the length) -> global."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1], z + local[:, 2]], -1)


def _write_camera(
    root: Path,
    tables: _Tables,
    scene: SceneScript,
    sample: dict,
    t: float,
    index: int,
    live: Sequence[AgentScript],
    config: FixtureConfig,
    records: list[dict],
) -> None:
    """Render and write one camera image of a keyframe, fired a little after the LiDAR, with its ego pose."""
    channel, position, cam_yaw, fov = CAMERA_RIG[index]
    offset = (index + 1) * CAMERA_OFFSET_US
    timestamp = sample["timestamp"] + offset
    ego_tok, ego2global = _add_ego_pose(tables, scene, timestamp)
    cam2ego = np.eye(4)
    cam2ego[:3, :3] = camera_rotation(cam_yaw)
    cam2ego[:3, 3] = position
    global2cam = np.linalg.inv(ego2global @ cam2ego)
    tc = t + offset / 1e6
    corners = []
    for a in live:
        x, y, yaw = a.pose(tc)
        corners.append((a.category, box_corners_3d(x, y, a.size[2] / 2, a.size, yaw)))
    intrinsic = camera_intrinsic(fov, config.image_size)
    image = render_camera(corners, global2cam, intrinsic, config.image_size)
    filename = f"samples/{channel}/{scene.name}__{channel}__{timestamp}.jpg"
    (root / filename).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(root / filename), cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
    records.append(
        {
            "token": token("sample_data", scene.name, channel, timestamp),
            "sample_token": sample["token"],
            "ego_pose_token": ego_tok,
            "calibrated_sensor_token": token("calibrated_sensor", channel),
            "timestamp": timestamp,
            "fileformat": "jpg",
            "is_key_frame": True,
            "height": config.image_size[1],
            "width": config.image_size[0],
            "filename": filename,
        }
    )


def _write_can_bus(root: Path, scene: SceneScript) -> None:
    """CAN bus `pose` (50 Hz) and `steeranglefeedback` (100 Hz) messages of a scene, ego-frame values."""
    start = scene.t0_us - KEYFRAME_US
    end = scene.t0_us + scene.num_samples * KEYFRAME_US
    pose = []
    for utime in range(start, end, 20_000):
        t = (utime - scene.t0_us) / 1e6
        x, y, yaw = scene.ego(t)
        yaw2 = scene.ego(t + 0.02)[2]
        pose.append(
            {
                "utime": utime,
                "pos": [x, y, 0.0],
                "orientation": yaw_quaternion(yaw),
                "accel": [0.0, 0.0, 9.81],
                "rotation_rate": [0.0, 0.0, (yaw2 - yaw) / 0.02],
                "vel": [scene.ego_speed, 0.0, 0.0],
            }
        )
    steer = [{"utime": u, "value": 0.0} for u in range(start, end, 10_000)]
    write_json(pose, root / "can_bus" / f"{scene.name}_pose.json")
    write_json(steer, root / "can_bus" / f"{scene.name}_steeranglefeedback.json")
