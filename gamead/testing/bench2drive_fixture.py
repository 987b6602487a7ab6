"""A small dataset in the on-disk layout of Bench2Drive's released clips, generated from scripted drives.

Bench2Drive cannot be downloaded here, so the converter (gamead/data/bench2drive.py) is tested on this instead. The
layout and the field names follow Bench2Drive's docs/anno.md and tools/data_collect.py (Thinklab-SJTU/Bench2Drive);
docs/bench2drive_dataset.md lists what was taken from where. Written under `root`:

- `<clip>/anno/<frame:05d>.json.gz`: one gzip-compressed JSON annotation per 10 Hz simulator tick, with the ego
  state (x, y, theta, speed, throttle, steer, brake, commands, acceleration, angular_velocity, ...), the sensor
  calibration (`sensors`: CAM_* with location, rotation, intrinsic, world2cam, cam2ego, fov, image size; LIDAR_TOP
  with location, rotation, world2lidar, lidar2ego) and `bounding_boxes` (the ego vehicle first, then vehicles,
  a parked vehicle, a walker, a construction cone and a traffic light);
- `<clip>/camera/rgb_{front,front_left,front_right,back,back_left,back_right}/<frame:05d>.jpg`: small JPEGs (flat
  colours and a frame-dependent band, not renderings of the scene);
- `maps/<town>_HD_map.npz`: lane markings of the town in the layout of Bench2Drive's tools/gen_hdmap.py (road id ->
  lane id -> list of {Points, Type, Color, Topology}, plus Trigger_Volumes), stored under key `arr`.

Everything is written in CARLA's convention: a left-handed world (x forward/east, y right/south, z up, metres),
rotations `[pitch, roll, yaw]` in degrees with yaw turning x towards +y, `extent` = half the box size along the
actor's x (length), y (width) and z (height), compass `theta` = yaw + 90 degrees in radians, camera matrices in
Unreal's camera axes (x forward, y right, z up). The scripts below are written in a right-handed world (y = -y_carla,
yaw = -yaw_carla) and converted when the files are written, so that tests can check the converter against values that
were not produced by its own code path.

Clips (names follow the released `<Scenario>_<Town>_Route<id>_Weather<id>` pattern):
- `Accident_Town03_Route101_Weather23`: straight drive at a 30 degree heading, route command LANEFOLLOW;
- `SignalizedJunctionLeftTurn_Town03_Route102_Weather20`: 2 s straight, then a left arc; route command LEFT;
- `ParkedObstacle_Town03_Route103_Weather1` (`missing_frame`): the tick MISSING_TICK (a keyframe: its annotation and
  its six images) and the non-keyframe tick MISSING_MINOR_TICK (annotation only) are deleted;
- `HardBreakRoute_Town03_Route104_Weather2` (`corrupt`): the annotation of tick CORRUPT_TICK is truncated gzip.
"""

from __future__ import annotations

import dataclasses
import gzip
import json
import math
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

TOWN = "Town03"
FRAME_RATE = 10.0
"""Annotation ticks per second (Bench2Drive records at 10 Hz)."""
EGO_Z = 0.0
"""Height of the ego actor's origin (the road is flat at z = 0)."""
EGO_EXTENT = (2.44, 1.06, 0.76)
"""Half length, width, height of the ego (a Lincoln MKZ 2020 in CARLA, roughly)."""
LIDAR_POSITION = (-0.39, 0.0, 1.84)
"""LIDAR_TOP in the (CARLA) ego frame, as in Bench2Drive's data_collect.py."""
CAMERA_RIG: tuple[tuple[str, str, tuple[float, float, float], float, float], ...] = (
    ("CAM_FRONT", "rgb_front", (0.80, 0.0, 1.60), 0.0, 70.0),
    ("CAM_FRONT_LEFT", "rgb_front_left", (0.27, -0.55, 1.60), -55.0, 70.0),
    ("CAM_FRONT_RIGHT", "rgb_front_right", (0.27, 0.55, 1.60), 55.0, 70.0),
    ("CAM_BACK", "rgb_back", (-2.0, 0.0, 1.60), 180.0, 110.0),
    ("CAM_BACK_LEFT", "rgb_back_left", (-0.32, -0.55, 1.60), -110.0, 70.0),
    ("CAM_BACK_RIGHT", "rgb_back_right", (-0.32, 0.55, 1.60), 110.0, 70.0),
)
"""(sensor id, image folder, CARLA ego-frame position, CARLA yaw in degrees, horizontal fov), from data_collect.py."""

ROAD_OPTION = {"VOID": -1, "LEFT": 1, "RIGHT": 2, "STRAIGHT": 3, "LANEFOLLOW": 4, "CHANGELANELEFT": 5,
               "CHANGELANERIGHT": 6}  # fmt: skip
"""CARLA's RoadOption values, as stored in `command_near` / `command_far`."""

STRAIGHT_CLIP = "Accident_Town03_Route101_Weather23"
TURN_CLIP = "SignalizedJunctionLeftTurn_Town03_Route102_Weather20"
MISSING_CLIP = "ParkedObstacle_Town03_Route103_Weather1"
CORRUPT_CLIP = "HardBreakRoute_Town03_Route104_Weather2"
MISSING_TICK = 25
"""Tick deleted (annotation and images) from MISSING_CLIP: a keyframe (a multiple of 5)."""
MISSING_MINOR_TICK = 33
"""Tick whose annotation alone is deleted from MISSING_CLIP: not a keyframe."""
CORRUPT_TICK = 20
"""Tick whose annotation is truncated in CORRUPT_CLIP."""
LEAD_ID = 101
PARKED_ID = 102
FAR_ID = 103
WALKER_ID = 201
CONE_ID = 301
LIGHT_ID = 401


@dataclasses.dataclass(frozen=True)
class FixtureConfig:
    """How big the generated dataset is, and which faults it holds.

    Attributes:
        num_ticks: annotation ticks per clip (10 Hz; 60 = 6 s = 12 keyframes at 2 Hz).
        image_size: (width, height) of the JPEGs; 16:9 like the real 1600 x 900.
        missing_frame: write MISSING_CLIP (with a deleted keyframe and a deleted non-keyframe annotation).
        corrupt: write CORRUPT_CLIP (with a truncated annotation).
        with_map: write maps/<town>_HD_map.npz.
    """

    num_ticks: int = 60
    image_size: tuple[int, int] = (160, 90)
    missing_frame: bool = True
    corrupt: bool = True
    with_map: bool = True


@dataclasses.dataclass
class FixtureInfo:
    """What was written: the dataroot, every clip directory name, and the faulty ones."""

    root: Path
    clips: list[str]
    missing_clip: str | None
    corrupt_clip: str | None
    corrupt_file: Path | None
    map_file: Path | None


# --- the scripted drives (right-handed world: x east, y north, yaw counter-clockwise, radians) --------------------

Pose = tuple[float, float, float]


def straight_ego(t: float) -> tuple[Pose, float, float]:
    """Pose (x, y, yaw), speed (m/s) and yaw rate (rad/s) of the ego at time t (s): 5 m/s at a 30 degree heading."""
    yaw = math.radians(30.0)
    d = 5.0 * t
    return (100.0 + d * math.cos(yaw), 50.0 + d * math.sin(yaw), yaw), 5.0, 0.0


TURN_RADIUS = 15.0
TURN_START = 2.0


def turn_ego(t: float) -> tuple[Pose, float, float]:
    """5 m/s east for TURN_START seconds, then a left (counter-clockwise) arc of TURN_RADIUS metres."""
    v = 5.0
    if t <= TURN_START:
        return (100.0 + v * t, 50.0, 0.0), v, 0.0
    ang = v * (t - TURN_START) / TURN_RADIUS
    x0, y0 = 100.0 + v * TURN_START, 50.0
    return (x0 + TURN_RADIUS * math.sin(ang), y0 + TURN_RADIUS * (1 - math.cos(ang)), ang), v, v / TURN_RADIUS


def _ahead(pose: Pose, forward: float, left: float) -> tuple[float, float]:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return pose[0] + c * forward - s * left, pose[1] + s * forward + c * left


@dataclasses.dataclass(frozen=True)
class ScriptedActor:
    """One annotated actor: its box half-sizes and its right-handed pose and forward speed over time."""

    actor_id: int
    kind: str  # "vehicle", "static_vehicle", "walker", "cone", "light"
    type_id: str
    base_type: str | None
    extent: tuple[float, float, float]
    motion: Callable[[float], tuple[Pose, float]]


def scripted_actors(start: Pose) -> list[ScriptedActor]:
    """The actors of a clip, placed relative to the ego's start pose (right-handed)."""
    yaw0 = start[2]

    def lead(t: float) -> tuple[Pose, float]:
        x, y = _ahead(start, 15.0 + 4.0 * t, 0.0)
        return (x, y, yaw0), 4.0

    def parked(t: float) -> tuple[Pose, float]:
        x, y = _ahead(start, 20.0, -3.5)  # 3.5 m to the right of the ego's start line
        return (x, y, yaw0 + math.radians(5.0)), 0.0

    def far(t: float) -> tuple[Pose, float]:
        x, y = _ahead(start, 120.0, 0.0)
        return (x, y, yaw0), 0.0

    def walker(t: float) -> tuple[Pose, float]:
        x, y = _ahead(start, 25.0, -6.0 + 1.2 * t)  # crossing from right to left
        return (x, y, yaw0 + math.pi / 2), 1.2

    def cone(t: float) -> tuple[Pose, float]:
        x, y = _ahead(start, 12.0, 2.5)
        return (x, y, 0.0), 0.0

    def light(t: float) -> tuple[Pose, float]:
        x, y = _ahead(start, 30.0, 5.0)
        return (x, y, yaw0 + math.pi), 0.0

    mesh = "/Game/Carla/Static/Car/4Wheeled/ParkedVehicles/TeslaM3/SM_TeslaM3_parked.SM_TeslaM3_parked"
    return [
        ScriptedActor(LEAD_ID, "vehicle", "vehicle.lincoln.mkz_2020", "car", (2.44, 1.06, 0.76), lead),
        ScriptedActor(PARKED_ID, "static_vehicle", mesh, None, (2.35, 1.05, 0.72), parked),
        ScriptedActor(FAR_ID, "vehicle", "vehicle.carlamotors.firetruck", "truck", (4.2, 1.4, 1.9), far),
        ScriptedActor(WALKER_ID, "walker", "walker.pedestrian.0001", None, (0.25, 0.25, 0.9), walker),
        ScriptedActor(CONE_ID, "cone", "static.prop.constructioncone", None, (0.2, 0.2, 0.35), cone),
        ScriptedActor(LIGHT_ID, "light", "traffic.traffic_light", None, (0.3, 0.3, 2.5), light),
    ]


# --- CARLA conventions -------------------------------------------------------------------------------------------


def to_carla(pose: Pose) -> tuple[float, float, float]:
    """Right-handed (x, y, yaw radians) -> CARLA (x, y, yaw degrees)."""
    return pose[0], -pose[1], -math.degrees(pose[2])


def carla_matrix(location: tuple[float, float, float], yaw_deg: float) -> np.ndarray:
    """(4, 4) CARLA Transform.get_matrix() of a transform with zero pitch and roll."""
    yaw = math.radians(yaw_deg)
    c, s = math.cos(yaw), math.sin(yaw)
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    out[:3, 3] = location
    return out


def intrinsic(width: int, height: int, fov_deg: float) -> np.ndarray:
    """(3, 3) pinhole matrix as CARLA's camera builds it from the image size and horizontal fov."""
    f = width / (2.0 * math.tan(math.radians(fov_deg) / 2.0))
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def _verts(transform: np.ndarray, centre_local: np.ndarray, extent: tuple[float, float, float]) -> list[list[float]]:
    ex, ey, ez = extent
    corners = [[sx * ex, sy * ey, sz * ez] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)]
    pts = np.asarray(corners) + centre_local
    return (pts @ transform[:3, :3].T + transform[:3, 3]).tolist()


# --- annotation records ------------------------------------------------------------------------------------------


def _box_record(actor: ScriptedActor, pose: Pose, speed: float, ego_xy: tuple[float, float]) -> dict:
    """One `bounding_boxes` entry (CARLA convention) of a scripted actor."""
    x, y, yaw = to_carla(pose)
    loc = [x, y, 0.0]
    m = carla_matrix((x, y, 0.0), yaw)
    bbx_loc = np.array([0.0, 0.0, actor.extent[2]])  # the box sits on the ground
    centre = (m[:3, :3] @ bbx_loc + m[:3, 3]).tolist()
    distance = math.hypot(x - ego_xy[0], y - ego_xy[1])
    rec: dict = {
        "class": "vehicle",
        "id": str(actor.actor_id),
        "location": loc,
        "rotation": [0.0, 0.0, yaw],
        "bbx_loc": bbx_loc.tolist(),
        "center": centre,
        "extent": list(actor.extent),
        "world_cord": _verts(m, bbx_loc, actor.extent),
        "semantic_tags": [14],
        "type_id": actor.type_id,
        "distance": distance,
    }
    points = max(0, int(300 - 5 * distance))
    if actor.kind in ("vehicle", "static_vehicle"):
        rec |= {
            "state": "dynamic" if actor.kind == "vehicle" else "static",
            "num_points": points,
            "speed": speed,
            "brake": 0.0 if speed > 0 else 1.0,
            "light_state": "NONE",
            "road_id": 1,
            "lane_id": -1,
            "section_id": 0,
            "world2vehicle": np.linalg.inv(m).tolist(),
        }
        if actor.base_type is not None:
            rec |= {"base_type": actor.base_type, "color": "255,255,255"}
    elif actor.kind == "walker":
        rec |= {
            "class": "walker",
            "semantic_tags": [12],
            "gender": "female",
            "age": "adult",
            "num_points": points,
            "speed": 0.0,  # Bench2Drive's docs: the recorded speed of every pedestrian is 0
            "bone": [],
            "road_id": 1,
            "lane_id": -1,
            "section_id": 0,
            "world2ped": np.linalg.inv(m).tolist(),
        }
    elif actor.kind == "cone":
        rec |= {"class": "traffic_sign", "semantic_tags": [20], "affects_ego": False, "road_id": 1, "lane_id": 1,
                "section_id": 0, "world2sign": np.linalg.inv(m).tolist()}  # fmt: skip
    else:
        rec |= {"class": "traffic_light", "semantic_tags": [18], "state": "red", "affects_ego": True,
                "trigger_volume_location": loc, "trigger_volume_rotation": [0.0, 0.0, yaw],
                "trigger_volume_extent": [1.0, 3.0, 1.0], "road_id": 1, "lane_id": 1, "section_id": 0}  # fmt: skip
    return rec


def _sensors(ego2world: np.ndarray, image_size: tuple[int, int]) -> dict:
    """The `sensors` entry: six cameras and LIDAR_TOP (CARLA matrices; cameras in Unreal camera axes)."""
    w, h = image_size
    out = {}
    for name, _, pos, yaw, fov in CAMERA_RIG:
        cam2ego = carla_matrix(pos, yaw)
        cam2world = ego2world @ cam2ego
        out[name] = {
            "location": cam2world[:3, 3].tolist(),
            "rotation": [0.0, 0.0, math.degrees(math.atan2(cam2world[1, 0], cam2world[0, 0]))],
            "intrinsic": intrinsic(w, h, fov).tolist(),
            "world2cam": np.linalg.inv(cam2world).tolist(),
            "cam2ego": cam2ego.tolist(),
            "fov": fov,
            "image_size_x": w,
            "image_size_y": h,
        }
    lidar2ego = carla_matrix(LIDAR_POSITION, 0.0)
    lidar2world = ego2world @ lidar2ego
    out["LIDAR_TOP"] = {
        "location": lidar2world[:3, 3].tolist(),
        "rotation": [0.0, 0.0, math.degrees(math.atan2(lidar2world[1, 0], lidar2world[0, 0]))],
        "world2lidar": np.linalg.inv(lidar2world).tolist(),
        "lidar2ego": lidar2ego.tolist(),
    }
    return out


def annotation(
    tick: int,
    ego: Callable[[float], tuple[Pose, float, float]],
    actors: list[ScriptedActor],
    command: int,
    image_size: tuple[int, int],
) -> dict:
    """The annotation dict of one tick (field names of Bench2Drive's anno/*.json.gz)."""
    t = tick / FRAME_RATE
    pose, speed, yaw_rate = ego(t)
    ex, ey, eyaw = to_carla(pose)
    ego2world = carla_matrix((ex, ey, EGO_Z), eyaw)
    centre = (ego2world[:3, :3] @ np.array([0.0, 0.0, EGO_EXTENT[2]]) + ego2world[:3, 3]).tolist()
    ego_box = {
        "class": "ego_vehicle",
        "id": "1",
        "type_id": "vehicle.lincoln.mkz_2020",
        "base_type": "car",
        "location": [ex, ey, EGO_Z],
        "rotation": [0.0, 0.0, eyaw],
        "bbx_loc": [0.0, 0.0, EGO_EXTENT[2]],
        "center": centre,
        "extent": list(EGO_EXTENT),
        "world_cord": _verts(ego2world, np.array([0.0, 0.0, EGO_EXTENT[2]]), EGO_EXTENT),
        "semantic_tags": [[14]],
        "color": "0,0,0",
        "speed": speed,
        "brake": 0.0,
        "road_id": 1,
        "lane_id": -1,
        "section_id": 0,
        "world2ego": np.linalg.inv(ego2world).tolist(),
    }
    boxes = [ego_box] + [_box_record(a, *a.motion(t), (ex, ey)) for a in actors]
    far_x, far_y = _ahead(pose, 40.0, 0.0)
    near_x, near_y = _ahead(pose, 10.0, 0.0)
    centripetal = speed * yaw_rate  # m/s^2 to the left (right-handed); CARLA's y points right
    return {
        "x": ex,
        "y": ey,
        "throttle": 0.5,
        "steer": -0.3 if yaw_rate > 0 else 0.0,  # CARLA steer > 0 turns right
        "brake": 0.0,
        "reverse": False,
        "theta": math.radians(eyaw) + math.pi / 2,  # compass: 0 = CARLA's -y ("north"), clockwise
        "speed": speed,
        "x_command_far": far_x,
        "y_command_far": -far_y,
        "command_far": command,
        "x_command_near": near_x,
        "y_command_near": -near_y,
        "command_near": command,
        "should_brake": 0,
        "only_ap_brake": False,
        "x_target": far_x,
        "y_target": -far_y,
        "next_command": command,
        "weather": {"cloudiness": 10.0, "precipitation": 0.0, "sun_altitude_angle": 45.0},
        "acceleration": [0.0, -centripetal, 9.81],
        "angular_velocity": [0.0, 0.0, -yaw_rate],
        "bounding_boxes": boxes,
        "sensors": _sensors(ego2world, image_size),
    }


# --- files -------------------------------------------------------------------------------------------------------


def _write_images(clip_dir: Path, tick: int, size: tuple[int, int]) -> None:
    w, h = size
    for v, (_, folder, _, _, _) in enumerate(CAMERA_RIG):
        image = np.full((h, w, 3), 40 + 30 * v, dtype=np.uint8)
        image[:, :, 1] = (tick * 4) % 256
        band = (tick * 3) % h
        image[band : band + 4] = 255
        path = clip_dir / "camera" / folder / f"{tick:05d}.jpg"
        path.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(path), image, [cv2.IMWRITE_JPEG_QUALITY, 90]):
            raise OSError(f"{path}: OpenCV could not write the image")


def _write_anno(clip_dir: Path, tick: int, anno: dict) -> Path:
    path = clip_dir / "anno" / f"{tick:05d}.json.gz"
    path.parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(path, "wt", encoding="utf-8") as handle:
        json.dump(anno, handle)
    return path


def write_clip(
    root: Path,
    name: str,
    ego: Callable[[float], tuple[Pose, float, float]],
    command: int,
    config: FixtureConfig,
) -> Path:
    """Write one clip (every tick's annotation and six images) under root/name; returns the clip directory."""
    clip_dir = root / name
    actors = scripted_actors(ego(0.0)[0])
    for tick in range(config.num_ticks):
        _write_anno(clip_dir, tick, annotation(tick, ego, actors, command, config.image_size))
        _write_images(clip_dir, tick, config.image_size)
    return clip_dir


def _lane_line(points_rh: np.ndarray, kind: str) -> dict:
    """A lane-marking entry: Points are ((x, y, z), (roll, pitch, yaw)) pairs in CARLA coordinates."""
    pts = [[[float(x), float(-y), 0.0], [0.0, 0.0, 0.0]] for x, y in points_rh]
    return {"Points": pts, "Type": kind, "Color": "White", "Topology": [[1, -1]]}


def write_map(root: Path, town: str = TOWN) -> Path:
    """maps/<town>_HD_map.npz with lane markings along the straight clip's road (right-handed script, CARLA file)."""
    (start, _, _) = straight_ego(0.0)
    s = np.linspace(-20.0, 80.0, 101)
    along = np.stack([start[0] + s * math.cos(start[2]), start[1] + s * math.sin(start[2])], -1)
    normal = np.array([-math.sin(start[2]), math.cos(start[2])])
    road = {
        -1: [
            _lane_line(along + 1.75 * normal, "Broken"),
            _lane_line(along - 1.75 * normal, "Solid"),
            {**_lane_line(along, "Center"), "TopologyType": "Normal", "Left": (1, -2), "Right": (None, None)},
        ],
        "Trigger_Volumes": [
            {
                "Points": [[float(x), float(-y), 0.0] for x, y in along[40:44]],
                "Type": "StopSign",
                "ParentActor_Location": [0.0, 0.0, 0.0],
            }
        ],
    }
    items = np.empty((1, 2), dtype=object)
    items[0, 0], items[0, 1] = 1, road
    path = root / "maps" / f"{town}_HD_map.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, arr=items)
    return path


def make_bench2drive_fixture(root: str | Path, config: FixtureConfig = FixtureConfig()) -> FixtureInfo:
    """Write the generated dataset under `root` (module docstring) and describe it. `root` must be new or empty: the
    dataset is built in a temporary folder beside it and renamed into place, so a killed run leaves no half dataset
    that would convert as if complete."""
    import os
    import shutil

    root = Path(root)
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise ValueError(f"--out {root}: expected a new or empty folder (the fixture is written whole, or not at all)")
    tmp = root.parent / f".{root.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        info = _write_fixture(tmp, config)
        if root.exists():
            root.rmdir()
        os.replace(tmp, root)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    moved = lambda p: None if p is None else root / Path(p).relative_to(tmp)  # noqa: E731
    return FixtureInfo(root, info.clips, info.missing_clip, info.corrupt_clip, moved(info.corrupt_file),
                       moved(info.map_file))  # fmt: skip


def _write_fixture(root: Path, config: FixtureConfig) -> FixtureInfo:
    root.mkdir(parents=True, exist_ok=True)
    lane, left = ROAD_OPTION["LANEFOLLOW"], ROAD_OPTION["LEFT"]
    write_clip(root, STRAIGHT_CLIP, straight_ego, lane, config)
    write_clip(root, TURN_CLIP, turn_ego, left, config)
    clips = [STRAIGHT_CLIP, TURN_CLIP]
    missing = corrupt = corrupt_file = None
    if config.missing_frame:
        clip_dir = write_clip(root, MISSING_CLIP, straight_ego, lane, config)
        (clip_dir / "anno" / f"{MISSING_TICK:05d}.json.gz").unlink()
        for _, folder, _, _, _ in CAMERA_RIG:
            (clip_dir / "camera" / folder / f"{MISSING_TICK:05d}.jpg").unlink()
        (clip_dir / "anno" / f"{MISSING_MINOR_TICK:05d}.json.gz").unlink()
        clips.append(MISSING_CLIP)
        missing = MISSING_CLIP
    if config.corrupt:
        clip_dir = write_clip(root, CORRUPT_CLIP, straight_ego, lane, config)
        corrupt_file = clip_dir / "anno" / f"{CORRUPT_TICK:05d}.json.gz"
        data = corrupt_file.read_bytes()
        corrupt_file.write_bytes(data[: len(data) // 2])
        clips.append(CORRUPT_CLIP)
        corrupt = CORRUPT_CLIP
    map_file = write_map(root) if config.with_map else None
    return FixtureInfo(root, sorted(clips), missing, corrupt, corrupt_file, map_file)
