"""Bench2Drive clips -> Frame records (docs/bench2drive_dataset.md describes the layout, the fields and the choices).

A clip directory (`<Scenario>_<Town>_Route<id>_Weather<id>/`) holds one gzip JSON annotation per 10 Hz CARLA tick
(`anno/<tick:05d>.json.gz`) and the six RGB cameras (`camera/rgb_<view>/<tick:05d>.jpg`). Keyframes are every
KEYFRAME_STRIDE-th tick from the clip's first tick (2 Hz, KEYFRAME_DT apart), as Bench2DriveZoo samples them.

CARLA's world is left-handed (x forward, y right, z up; yaw in degrees, turning x towards +y). Every position is
mirrored at the boundary (y -> -y, yaw -> -yaw) into a right-handed global frame, and then put into the same canonical
ego frame as the nuScenes converter: origin at LIDAR_TOP's world (x, y) with the ego actor's z (ground level), axes
along the ego heading (yaw only, flat), x forward, y left, z up. `Frame.ego_pose` is that frame's (x, y, yaw) in the
mirrored world.

Missing ticks: only keyframes are read. A keyframe whose annotation or one of whose six images is missing ends a
part of the clip; the keyframes on either side become separate scenes (`<clip>.p0`, `<clip>.p1`, ...; a clip without
gaps is the single scene `<clip>`), so no history, future or temporal memory crosses the gap. A file that exists
but cannot be read (corrupt gzip or JSON, a missing field, an undecodable image) fails the whole clip with an error
naming the file; the other clips convert.
"""

from __future__ import annotations

import dataclasses
import functools
import glob
import json
import math
import os
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gamead.data.bench2drive_clips import (
    CAMERA_FOLDERS,
    FRAME_RATE,
    Bench2DriveError,
    clip_parts,
    clip_town,
    find_clips,
    read_annotation,
    scene_ids,
)
from gamead.data.nuscenes import _patch, _pieces, check_convert_config
from gamead.data.nuscenes_poses import flat_transform, pose2d, rotate_velocity
from gamead.data.nuscenes_sensors import resize_crop
from gamead.data.tracks import agent_arrays, ego_track, future_box_arrays, future_track
from gamead.errors import GameadError
from gamead.geometry import resample_polyline, wrap_angle
from gamead.types import (
    AGENT_CLASSES,
    CAMERA_NAMES,
    EGO_STATUS_DIM,
    HISTORY_STEPS,
    KEYFRAME_DT,
    MAP_CLASSES,
    MAP_POINTS,
    PLAN_STEPS,
    BoxIndex,
    CameraSet,
    Command,
    EgoStatusIndex,
    Frame,
    command_from_future,
)
from gamead.workers import holds_lock, worker_pool

SOURCE = "bench2drive"
MIRROR = np.diag([1.0, -1.0, 1.0, 1.0])
"""CARLA (left-handed) <-> right-handed: y -> -y. M' = MIRROR @ M @ MIRROR for a transform between such frames."""
CV_TO_UNREAL = np.array([[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
"""OpenCV camera axes (x right, y down, z forward) -> Unreal camera axes (x forward, y right, z up)."""

ROAD_OPTION_COMMAND: dict[int, Command] = {
    -1: Command.STRAIGHT,  # VOID
    1: Command.LEFT,
    2: Command.RIGHT,
    3: Command.STRAIGHT,
    4: Command.STRAIGHT,  # LANEFOLLOW
    5: Command.LEFT,  # CHANGELANELEFT
    6: Command.RIGHT,  # CHANGELANERIGHT
}
"""CARLA RoadOption value of `command_near` -> our three commands."""

VEHICLE_BASE_TYPES: dict[str, str] = {
    "car": "car",
    "van": "car",
    "truck": "truck",
    "bus": "bus",
    "motorcycle": "motorcycle",
    "bicycle": "bicycle",
}
"""CARLA blueprint `base_type` of a vehicle -> AGENT_CLASSES name."""
TYPE_ID_CLASSES: dict[str, str] = {
    "vehicle.carlamotors.firetruck": "truck",
    "vehicle.carlamotors.carlacola": "truck",
    "vehicle.carlamotors.european_hgv": "truck",
    "vehicle.tesla.cybertruck": "truck",
    "vehicle.mitsubishi.fusorosa": "bus",
    "vehicle.harley-davidson.low_rider": "motorcycle",
    "vehicle.kawasaki.ninja": "motorcycle",
    "vehicle.vespa.zx125": "motorcycle",
    "vehicle.yamaha.yzf": "motorcycle",
    "vehicle.bh.crossbike": "bicycle",
    "vehicle.diamondback.century": "bicycle",
    "vehicle.gazelle.omafiets": "bicycle",
    "static.prop.constructioncone": "traffic_cone",
    "static.prop.trafficwarning": "barrier",
    "static.prop.warningconstruction": "barrier",
    "static.prop.warningaccident": "barrier",
}
"""`type_id` -> AGENT_CLASSES name where `base_type` is absent or not enough (static props, parked meshes)."""
LANE_MARKING_TYPES = ("Broken", "Solid", "SolidSolid", "SolidBroken", "BrokenSolid", "BrokenBroken", "BottsDots")
"""Lane-marking `Type`s of the HD map that become dividers (Center lines, NONE, Other and trigger volumes do not)."""


class ClipsFailed(GameadError):
    """A conversion finished, but some clips failed (their errors are named); the others were written. Exit code 3."""

    exit_code = 3


@dataclasses.dataclass(frozen=True)
class ConvertConfig:
    """How Bench2Drive keyframes become records.

    Attributes:
        image_size: (width, height) of the stored images after resize (by width) and bottom crop; None: no cameras.
        map_patch: (longitudinal, lateral) metres of the map patch centred on the ego.
        max_distance: boxes farther than this (the annotation's 2D `distance` to the ego, metres) are dropped.
        max_height: boxes whose centre is more than this many metres above or below the ego's are dropped.
        min_future_points: LiDAR points (`num_points`; unknown counts as 1) a box needs to count as a future box.
        command: "route" (the annotated `command_near`, what a CARLA agent is given) or "future" (from the GT ego
            future, as for nuScenes).
        workers: clip-level worker processes (1: in this process).
    """

    image_size: tuple[int, int] | None = (352, 128)
    map_patch: tuple[float, float] = (60.0, 30.0)
    max_distance: float = 75.0
    max_height: float = 10.0
    min_future_points: int = 1
    command: str = "route"
    workers: int = 1

    def __post_init__(self) -> None:
        check_convert_config(self.image_size, self.map_patch, self.workers)
        if self.command not in ("route", "future"):
            raise ValueError(f"ConvertConfig.command: expected 'route' or 'future', got {self.command!r}")

    def meta(self) -> dict[str, Any]:
        """The settings that define the records (stored in dataset.json, checked on resume)."""
        return {
            "image_size": None if self.image_size is None else list(self.image_size),
            "map_patch": list(self.map_patch),
            "max_distance": self.max_distance,
            "max_height": self.max_height,
            "min_future_points": self.min_future_points,
            "command": self.command,
        }


# --- annotations --------------------------------------------------------------------------------------------------


def canonical_pose(anno: dict) -> np.ndarray:
    """(4, 4) canonical -> mirrored-world transform: LIDAR_TOP's (x, y), the ego's z, the ego's yaw (flat)."""
    ego = anno["bounding_boxes"][0]
    lx, ly = anno["sensors"]["LIDAR_TOP"]["location"][:2]
    yaw = -math.radians(float(ego["rotation"][2]))
    return flat_transform(float(lx), -float(ly), yaw, float(ego["location"][2]))


def agent_class(box: dict) -> int | None:
    """Index into AGENT_CLASSES of an annotated actor, None for actors we do not detect (lights, signs, ego)."""
    kind = box["class"]
    type_id = str(box.get("type_id", ""))
    name: str | None
    if kind == "walker":
        name = "pedestrian"
    elif kind == "vehicle":
        name = TYPE_ID_CLASSES.get(type_id) or VEHICLE_BASE_TYPES.get(str(box.get("base_type", "")).lower(), "car")
    elif kind == "traffic_sign":
        name = TYPE_ID_CLASSES.get(type_id)
    else:
        return None
    return None if name is None else AGENT_CLASSES.index(name)


@dataclasses.dataclass
class _Box:
    """One kept actor of a keyframe, in the mirrored world: centre (3,), size (length, width, height), yaw, ..."""

    track: int
    label: int
    centre: np.ndarray
    size: tuple[float, float, float]
    yaw: float
    speed: float | None  # forward speed (m/s) where the annotation's is trustworthy (vehicles), else None
    points: int


def _boxes(anno: dict, config: ConvertConfig) -> dict[int, _Box]:
    """The kept actors of an annotation by track id (class mapped, within max_distance and max_height)."""
    ego = anno["bounding_boxes"][0]
    ego_z = float(ego["location"][2])
    out: dict[int, _Box] = {}
    for box in anno["bounding_boxes"][1:]:
        label = agent_class(box)
        if label is None:
            continue
        centre = np.asarray(box.get("center", box["location"]), dtype=np.float64) * [1.0, -1.0, 1.0]
        if float(box.get("distance", 0.0)) > config.max_distance or abs(centre[2] - ego_z) > config.max_height:
            continue
        ex, ey, ez = (2.0 * float(v) for v in box["extent"])  # extent is half the size
        points = int(box.get("num_points", -1))
        out[int(box["id"])] = _Box(
            track=int(box["id"]),
            label=label,
            centre=centre,
            size=(ex, ey, ez),
            yaw=-math.radians(float(box["rotation"][2])),
            speed=float(box["speed"]) if box["class"] == "vehicle" and "speed" in box else None,
            points=points if points >= 0 else 1,
        )
    return out


# --- HD map -------------------------------------------------------------------------------------------------------


class TownMap:
    """Lane markings of one town (maps/<town>_HD_map.npz), mirrored, indexed for patch queries (shapely STRtree)."""

    def __init__(self, path: Path):
        from shapely import STRtree
        from shapely.geometry import LineString

        try:
            with np.load(path, allow_pickle=True) as npz:
                arr = npz["arr"]
            roads = arr.item() if arr.ndim == 0 else dict(arr)
        except (OSError, ValueError, KeyError, TypeError, EOFError) as err:
            raise Bench2DriveError(f"{path}: not a readable Bench2Drive HD map (npz with 'arr') ({err})") from err
        self.lines = []
        for road in roads.values():
            for lane_id, entries in road.items():
                if lane_id == "Trigger_Volumes":
                    continue
                for entry in entries:
                    if entry.get("Type") not in LANE_MARKING_TYPES or len(entry["Points"]) < 2:
                        continue
                    xy = np.array([np.asarray(p[0], dtype=np.float64)[:2] for p in entry["Points"]]) * [1.0, -1.0]
                    self.lines.append(LineString(xy))
        self.tree = STRtree(self.lines)

    def polylines(self, pose: np.ndarray, size: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        """Dividers in the patch around `pose` (3,), in that frame: (K, MAP_POINTS, 2) and (K,) classes."""
        from shapely import affinity

        patch_global, patch_local, to_local = _patch(pose, size)
        lines: list[np.ndarray] = []
        for i in sorted(self.tree.query(patch_global)):
            clipped = affinity.affine_transform(self.lines[i], to_local).intersection(patch_local)
            lines.extend(resample_polyline(piece, MAP_POINTS) for piece in _pieces(clipped))
        if not lines:
            return _empty_map()
        return np.stack(lines), np.full(len(lines), MAP_CLASSES.index("divider"), dtype=np.int64)


def _empty_map() -> tuple[np.ndarray, np.ndarray]:
    return np.zeros((0, MAP_POINTS, 2)), np.zeros(0, dtype=np.int64)


def load_town_maps(dataroot: Path, towns: Sequence[str | None]) -> dict[str, TownMap | None]:
    """TownMap per town; None (with one warning per town) where maps/<town>_HD_map.npz is missing."""
    out: dict[str, TownMap | None] = {}
    for town in sorted({t for t in towns if t is not None}):
        path = dataroot / "maps" / f"{town}_HD_map.npz"
        if not path.is_file():
            warnings.warn(f"{path}: HD map missing; frames of {town} get no map elements", stacklevel=2)
            out[town] = None
            continue
        out[town] = TownMap(path)
    return out


# --- one clip -----------------------------------------------------------------------------------------------------


def _read_image(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise Bench2DriveError(f"{path}: camera image missing or not a decodable JPEG")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def load_cameras(clip_dir: Path, tick: int, anno: dict, c2g: np.ndarray, size: tuple[int, int]) -> CameraSet:
    """The six cameras of a tick: RGB at `size`, intrinsics adjusted, OpenCV camera -> canonical (via the world)."""
    g2c = np.linalg.inv(c2g)
    images, intrinsics, sensor2ego = [], [], []
    for name in CAMERA_NAMES:
        path = clip_dir / "camera" / CAMERA_FOLDERS[name] / f"{tick:05d}.jpg"
        try:
            sensor = anno["sensors"][name]
            k_raw = np.asarray(sensor["intrinsic"], dtype=np.float64)
            world2cam = np.asarray(sensor["world2cam"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as err:
            anno_path = clip_dir / "anno" / f"{tick:05d}.json.gz"
            raise Bench2DriveError(f"{anno_path}: sensors.{name}: intrinsic / world2cam missing ({err})") from err
        image, k = resize_crop(_read_image(path), k_raw, size)
        cam2world = MIRROR @ np.linalg.inv(world2cam) @ CV_TO_UNREAL  # OpenCV camera -> mirrored world
        images.append(image)
        intrinsics.append(k)
        sensor2ego.append(g2c @ cam2world)
    return CameraSet(np.stack(images), np.stack(intrinsics), np.stack(sensor2ego), CAMERA_NAMES)


def _ego_status(anno: dict) -> np.ndarray:
    """(10,) EgoStatusIndex row: IMU acceleration and angular velocity, forward speed, steer, mirrored to y left."""
    out = np.zeros(EGO_STATUS_DIM)
    acc = np.nan_to_num(np.asarray(anno.get("acceleration", [0.0, 0.0, 0.0]), dtype=np.float64))
    rate = np.nan_to_num(np.asarray(anno.get("angular_velocity", [0.0, 0.0, 0.0]), dtype=np.float64))
    out[EgoStatusIndex.ACC_X : EgoStatusIndex.ACC_Z + 1] = acc * [1.0, -1.0, 1.0]
    out[EgoStatusIndex.RATE_X : EgoStatusIndex.RATE_Z + 1] = rate * [-1.0, 1.0, -1.0]  # a pseudo-vector mirrors so
    speed = anno["speed"]
    out[EgoStatusIndex.VEL_X] = 0.0 if speed is None else float(np.nan_to_num(speed))  # Speedometer may give None
    out[EgoStatusIndex.STEERING] = -float(anno.get("steer", 0.0) or 0.0)  # CARLA steer > 0 is to the right
    return out


def _velocities(boxes: list[dict[int, _Box]], k: int) -> dict[int, np.ndarray]:
    """World (mirrored) velocity (2,) of each actor of keyframe k: forward speed along the heading for vehicles,
    otherwise the displacement to the neighbouring keyframes of the part (0 for an actor seen once)."""
    out = {}
    for track, box in boxes[k].items():
        if box.speed is not None:
            out[track] = box.speed * np.array([math.cos(box.yaw), math.sin(box.yaw)])
            continue
        prev = boxes[k - 1].get(track) if k > 0 else None
        nxt = boxes[k + 1].get(track) if k + 1 < len(boxes) else None
        if prev is not None and nxt is not None:
            out[track] = (nxt.centre[:2] - prev.centre[:2]) / (2 * KEYFRAME_DT)
        elif prev is not None:
            out[track] = (box.centre[:2] - prev.centre[:2]) / KEYFRAME_DT
        elif nxt is not None:
            out[track] = (nxt.centre[:2] - box.centre[:2]) / KEYFRAME_DT
        else:
            out[track] = np.zeros(2)
    return out


def _box_row(box: _Box, pose: np.ndarray, g2c: np.ndarray) -> np.ndarray:
    out = np.zeros(len(BoxIndex))
    out[[BoxIndex.X, BoxIndex.Y, BoxIndex.Z]] = g2c[:3, :3] @ box.centre + g2c[:3, 3]
    out[[BoxIndex.LENGTH, BoxIndex.WIDTH, BoxIndex.HEIGHT]] = box.size
    out[BoxIndex.YAW] = wrap_angle(box.yaw - pose[2])
    return out


def _agents(boxes: list[dict[int, _Box]], vel: list[dict[int, np.ndarray]], poses, c2g, k) -> dict[str, np.ndarray]:
    g2c = np.linalg.inv(c2g[k])
    rows, velocity, cls, track, points, future, fmask = [], [], [], [], [], [], []
    for tid, box in boxes[k].items():
        rows.append(_box_row(box, poses[k], g2c))
        velocity.append(rotate_velocity(vel[k][tid], poses[k][2]))
        cls.append(box.label)
        track.append(tid)
        points.append(box.points)
        traj, mask = future_track(functools.partial(_later_centre, boxes, k, tid), poses[k])
        future.append(traj)
        fmask.append(mask)
    return agent_arrays(rows, velocity, cls, track, points, future, fmask)


def _later_centre(boxes: list[dict[int, _Box]], k: int, tid: int, j: int) -> np.ndarray | None:
    """Track `tid`'s centre at keyframe k + j + 1 (None where it is not annotated)."""
    box = boxes[k + j + 1].get(tid) if k + j + 1 < len(boxes) else None
    return None if box is None else box.centre[:2]


def _future_boxes(boxes, vel, poses, c2g, k: int, min_points: int) -> dict[str, np.ndarray]:
    """BEV boxes (in frame k) of the kept actors with >= min_points points at keyframes k+1 ... k+PLAN_STEPS."""
    g2c = np.linalg.inv(c2g[k])
    steps = []
    for t in range(1, PLAN_STEPS + 1):
        bev, v = [], []
        if k + t < len(boxes):
            for tid, box in boxes[k + t].items():
                if box.points < min_points:
                    continue
                row = _box_row(box, poses[k], g2c)
                bev.append(row[[BoxIndex.X, BoxIndex.Y, BoxIndex.LENGTH, BoxIndex.WIDTH, BoxIndex.YAW]])
                v.append(rotate_velocity(vel[k + t][tid], poses[k][2]))
        steps.append((bev, v))
    return future_box_arrays(steps)


def _command(anno: dict, future: np.ndarray, mask: np.ndarray, config: ConvertConfig, path: Path) -> Command:
    if config.command == "future":
        return command_from_future(future, mask)
    value = anno["command_near"]
    if value not in ROAD_OPTION_COMMAND:
        raise Bench2DriveError(
            f"{path}: command_near: expected a CARLA RoadOption value {sorted(ROAD_OPTION_COMMAND)}, got {value!r}"
        )
    return ROAD_OPTION_COMMAND[value]


def convert_part(
    clip_dir: Path, scene_id: str, ticks: Sequence[int], town_map: TownMap | None, config: ConvertConfig
) -> list[Frame]:
    """The keyframes `ticks` (one part of a clip) as validated Frames of scene `scene_id` (module docstring)."""
    paths = [clip_dir / "anno" / f"{t:05d}.json.gz" for t in ticks]
    annos = [read_annotation(p) for p in paths]
    c2g = [canonical_pose(a) for a in annos]
    poses = np.stack([pose2d(m) for m in c2g])  # (T, 3)
    boxes = [_boxes(a, config) for a in annos]
    vel = [_velocities(boxes, k) for k in range(len(boxes))]
    frames = []
    for k, (tick, anno) in enumerate(zip(ticks, annos, strict=True)):
        future, future_mask = ego_track(poses, k, range(1, PLAN_STEPS + 1))
        history, history_mask = ego_track(poses, k, range(-HISTORY_STEPS, 0))
        polylines, map_class = _empty_map() if town_map is None else town_map.polylines(poses[k], config.map_patch)
        cameras = None
        if config.image_size is not None:
            cameras = load_cameras(clip_dir, tick, anno, c2g[k], config.image_size)
        frame = Frame(
            scene_id=scene_id,
            frame_index=k,
            timestamp=tick / FRAME_RATE,
            ego_pose=poses[k].copy(),
            ego_status=_ego_status(anno),
            ego_history=history,
            ego_history_mask=history_mask,
            ego_future=future,
            ego_future_mask=future_mask,
            command=_command(anno, future, future_mask, config, paths[k]),
            map_polylines=polylines,
            map_class=map_class,
            cameras=cameras,
            source=SOURCE,
            **_agents(boxes, vel, poses, c2g, k),
            **_future_boxes(boxes, vel, poses, c2g, k, config.min_future_points),
        )
        frames.append(frame.validate())
    return frames


# --- the whole dataset --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class ConvertResult:
    """What a conversion did: clips written (with their scene ids), clips skipped as complete, clips that failed."""

    converted: dict[str, list[str]] = dataclasses.field(default_factory=dict)
    skipped: list[str] = dataclasses.field(default_factory=list)
    failed: dict[str, str] = dataclasses.field(default_factory=dict)

    def summary(self) -> str:
        """One line naming the failed clips and why."""
        reasons = "; ".join(f"{clip}: {msg}" for clip, msg in sorted(self.failed.items()))
        total = len(self.converted) + len(self.skipped) + len(self.failed)
        return f"{len(self.failed)} of {total} clips failed ({reasons})".replace("\n", " ")


@dataclasses.dataclass
class _Job:
    """What a worker needs (inherited by fork)."""

    clips: dict[str, Path]
    maps: dict[str, TownMap | None]
    config: ConvertConfig
    out: Path


_JOB: _Job | None = None


def _convert_clip(clip: str) -> tuple[str, list[str], str | None]:
    """Convert and store every part of one clip; returns (clip, scene ids, error message or None)."""
    from gamead.data.store import write_scene

    job = _JOB
    assert job is not None, "_convert_clip: no conversion job set"
    clip_dir = job.clips[clip]
    try:
        parts = clip_parts(clip_dir, cameras=job.config.image_size is not None)
        ids = scene_ids(clip, parts)
        town = clip_town(clip)
        town_map = job.maps.get(town) if town is not None else None
        converted = [convert_part(clip_dir, sid, ticks, town_map, job.config) for sid, ticks in zip(ids, parts)]
        for sid, ticks, frames in zip(ids, parts, converted, strict=True):
            generation = {"clip": clip, "ticks": list(ticks), "town": town}
            write_scene(job.out, sid, frames, generation=generation)
        _remove_other_parts(job.out, clip, ids)
    except (ValueError, OSError, EOFError) as err:
        return clip, [], str(err).replace("\n", " ")
    return clip, ids, None


def _remove_other_parts(out: Path, clip: str, ids: Sequence[str]) -> None:
    """Remove the scenes an earlier conversion made of `clip` that this one did not (a clip split into .p0 / .p1 at a
    missing frame, converted whole once the frame is back, or the other way round): a clip's scenes are replaced as
    one, so the store never holds the same keyframes twice."""
    import shutil

    for path in [out / clip, *out.glob(f"{glob.escape(clip)}.p*")]:
        if path.name in ids or not path.is_dir():
            continue
        try:
            made_of = json.loads((path / "scene.json").read_text()).get("generation", {}).get("clip")
        except (OSError, json.JSONDecodeError, AttributeError):
            continue
        if made_of == clip:
            shutil.rmtree(path)


def _clip_complete(out: Path, clip_dir: Path, cameras: bool) -> bool:
    from gamead.data.store import scene_complete

    try:
        parts = clip_parts(clip_dir, cameras)
    except (ValueError, OSError):
        return False
    return all(scene_complete(out, sid) for sid in scene_ids(clip_dir.name, parts))


@holds_lock(lambda a: a["out"], "convert-bench2drive")
def convert_bench2drive(
    dataroot: str | os.PathLike,
    out: str | os.PathLike,
    config: ConvertConfig = ConvertConfig(),
    clips: Sequence[str] | None = None,
    progress: bool = True,
) -> ConvertResult:
    """Convert Bench2Drive clips under `dataroot` into the record store at `out`; resumable and parallel.

    Clips whose scenes are all complete are skipped; the others are converted in `config.workers` forked processes,
    each writing its scenes atomically. A clip whose files cannot be read is reported in `failed` (message naming the
    file) and the others still convert. `clips`: only these clip names (default: every clip found).
    """
    global _JOB
    from tqdm import tqdm

    from gamead.data.store import read_dataset_meta, remove_stale_temporaries, write_dataset_meta

    root = Path(dataroot)
    out = Path(out)
    found = find_clips(root)
    names = list(found) if clips is None else list(clips)
    unknown = [c for c in names if c not in found]
    if unknown:
        raise ValueError(f"--clips: not under --dataroot {root}: {', '.join(unknown)}")
    meta = {"source": SOURCE, "converter": config.meta()}
    if (out / "dataset.json").is_file():
        old = read_dataset_meta(out)
        if "converter" in old and (old.get("source") != SOURCE or old["converter"] != meta["converter"]):
            raise ValueError(
                f"{out}/dataset.json: converter settings: expected {meta['converter']} from {SOURCE} (this run), got"
                f" {old.get('converter')} from {old.get('source')}: use another --out or the same settings"
            )
    write_dataset_meta(out, meta)
    remove_stale_temporaries(out)
    cameras = config.image_size is not None
    result = ConvertResult()
    todo: list[str] = []
    for name in names:
        (result.skipped if _clip_complete(out, found[name], cameras) else todo).append(name)
    maps = load_town_maps(root, [clip_town(c) for c in todo])
    _JOB = _Job(found, maps, config, out)
    bar = tqdm(total=len(todo), desc="convert-bench2drive", unit="clip", disable=not progress)
    try:
        if config.workers <= 1 or len(todo) <= 1:
            outcomes: Iterator[tuple[str, list[str], str | None]] = map(_convert_clip, todo)
            for outcome in outcomes:
                _record(result, outcome)
                bar.update()
        else:
            with worker_pool(min(config.workers, len(todo)), context="fork") as pool:  # the workers read _JOB
                for outcome in pool.map(_convert_clip, todo):
                    _record(result, outcome)
                    bar.update()
    finally:
        bar.close()
        _JOB = None
    result.converted = dict(sorted(result.converted.items()))
    result.skipped.sort()
    return result


def _record(result: ConvertResult, outcome: tuple[str, list[str], str | None]) -> None:
    clip, ids, error = outcome
    if error is None:
        result.converted[clip] = ids
    else:
        result.failed[clip] = error
