"""nuScenes -> Frame records through nuscenes-devkit, as SparseDrive converts them.

The canonical ego frame of a keyframe (x forward, y left, z up) is built from its LIDAR_TOP sample_data,
as peers use the LIDAR_TOP frame: the origin is the LiDAR's mounting point projected to the ego's ground level (x, y
of the LiDAR in global coordinates, z of the ego pose), the axes are the ego pose's heading (flat: yaw only). For a
perfectly mounted LiDAR this is the LIDAR_TOP frame (x right, y forward) turned by +90 degrees about z, so positions
and trajectories match peers' up to that rotation, and the collision convention "ego box centre 0.5 m ahead of the
waypoint" means the same thing. `Frame.ego_pose` is this frame's (x, y, yaw) in the global (map) frame.

Per keyframe (one `Frame`):
- agents: annotations of the 10 detection classes (devkit mapping `category_to_detection_name`), boxes (centre,
  length along the heading, width, height, yaw), velocity from `NuScenes.box_velocity` (NaN -> 0), track id = the
  instance's index in the instance table, LiDAR point count, 12-step future centres with a mask (no annotation in
  that future keyframe -> masked);
- ego: 4 past and 6 future positions of the canonical origin with masks (at the scene end the last valid position is
  repeated, mask False), the command (`command_from_future`), the 10-d status from the CAN bus (`pose` accel,
  rotation_rate, vel and `steeranglefeedback` value of the last message at or before the keyframe) or zeros with one
  warning per scene without CAN data;
- future_boxes: every annotation (any category) with >= 1 LiDAR point in each of the 6 future keyframes, BEV in this
  frame, for the collision metric;
- map: in the 60 m (x) x 30 m (y) patch around the origin, dividers (road and lane dividers), pedestrian crossings
  (overlapping ones merged, their outlines) and boundaries (outlines of the union of road segments and lanes), each
  clipped to the patch and resampled to MAP_POINTS points;
- cameras: the 6 images resized by width and bottom-cropped (SparseDrive: 1600 x 900 -> x0.44 -> 704 x 396 -> bottom 256
  rows; by default x0.22 -> 352 x 128), intrinsics adjusted to match, camera -> canonical transforms through the global
  frame (each camera has its own timestamp and ego pose);
- depth (with cameras, `ConvertConfig.lidar_depth`): the keyframe's LIDAR_TOP sweep projected into each stored image
  through the devkit's chain (lidar -> ego at the LiDAR's timestamp -> global -> ego at the camera's timestamp ->
  camera, as `NuScenes.explorer.map_pointcloud_to_image`), points >= MIN_LIDAR_DEPTH ahead kept, each pixel holding
  its nearest point's depth along the camera axis, 0 where no point lands (SparseDrive's dense depth target).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import warnings
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gamead.data.nuscenes_poses import canonical_from_lidar, global_box_to_canonical, pose2d, rotate_velocity
from gamead.data.nuscenes_sensors import (
    LIDAR,
    ego_status_series,
    load_cameras,
    load_lidar,
    open_can_bus,
)
from gamead.data.tracks import agent_arrays, ego_track, future_box_arrays, future_track
from gamead.geometry import resample_polyline
from gamead.types import (
    AGENT_CLASSES,
    EGO_STATUS_DIM,
    HISTORY_STEPS,
    MAP_CLASSES,
    MAP_POINTS,
    PLAN_STEPS,
    BoxIndex,
    CameraSet,
    Frame,
    command_from_future,
)
from gamead.workers import holds_lock, worker_pool

SOURCE = "nuscenes"


def check_convert_config(image_size: tuple[int, int] | None, map_patch: tuple[float, float], workers: int) -> None:
    """The checks every converter's ConvertConfig shares: image size, map patch and worker count."""
    if image_size is not None and (len(image_size) != 2 or min(image_size) < 1):
        raise ValueError(f"ConvertConfig.image_size: expected (width, height) >= 1 or None, got {image_size}")
    if len(map_patch) != 2 or min(map_patch) <= 0:
        raise ValueError(f"ConvertConfig.map_patch: expected (length, width) > 0 metres, got {map_patch}")
    if workers < 1:
        raise ValueError(f"ConvertConfig.workers: expected >= 1, got {workers}")


@dataclasses.dataclass(frozen=True)
class ConvertConfig:
    """How nuScenes keyframes become records.

    Attributes:
        image_size: (width, height) of the stored images after resize (by width) and bottom crop; None: no cameras.
        map_patch: (longitudinal, lateral) size in metres of the map patch centred on the ego (x, y extents).
        min_future_points: LiDAR points an annotation needs to count as a future box (collision metric).
        workers: scene-level worker processes (1: in this process).
        lidar_depth: with cameras, also store each frame's (V, H, W) float32 depth maps: the keyframe's LIDAR_TOP
            points projected into each stored image, per pixel the nearest point's depth in metres along the camera
            axis, 0 where no point lands (module docstring); False: no depth maps. Changes nothing without cameras.
    """

    image_size: tuple[int, int] | None = (352, 128)
    map_patch: tuple[float, float] = (60.0, 30.0)
    min_future_points: int = 1
    workers: int = 1
    lidar_depth: bool = True

    def __post_init__(self) -> None:
        check_convert_config(self.image_size, self.map_patch, self.workers)

    def meta(self) -> dict[str, Any]:
        """The settings that define the records (stored in dataset.json, checked on resume); lidar_depth is null
        without cameras (it changes nothing then)."""
        return {
            "image_size": None if self.image_size is None else list(self.image_size),
            "map_patch": list(self.map_patch),
            "min_future_points": self.min_future_points,
            "lidar_depth": None if self.image_size is None else self.lidar_depth,
        }


def recorded_meta(converter: dict[str, Any]) -> dict[str, Any]:
    """A dataset.json "converter" entry completed for a store of an older gamead (no "lidar_depth" key): it was
    converted without depth maps, so it counts as lidar_depth False with cameras and null without."""
    if "lidar_depth" in converter:
        return converter
    return {**converter, "lidar_depth": None if converter.get("image_size") is None else False}


# --- poses and boxes (the quaternion and transform helpers are in nuscenes_poses.py) ------------------------


def canonical_pose(nusc: Any, sample_token: str) -> np.ndarray:
    """(4, 4) canonical -> global transform of a sample (from its LIDAR_TOP sample_data)."""
    sample = nusc.get("sample", sample_token)
    if LIDAR not in sample["data"]:
        raise ValueError(f"sample {sample_token}: data: expected a {LIDAR} sample_data, got {sorted(sample['data'])}")
    sd = nusc.get("sample_data", sample["data"][LIDAR])
    return canonical_from_lidar(
        nusc.get("ego_pose", sd["ego_pose_token"]), nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    )


def detection_class(category_name: str) -> int | None:
    """Index into AGENT_CLASSES of a nuScenes category (devkit mapping), None for classes outside detection."""
    from nuscenes.eval.detection.utils import category_to_detection_name

    name = category_to_detection_name(category_name)
    return None if name is None else AGENT_CLASSES.index(name)


def scene_samples(nusc: Any, scene_name: str) -> list[dict]:
    """The sample records of a scene, in time order."""
    scene = next((s for s in nusc.scene if s["name"] == scene_name), None)
    if scene is None:
        raise ValueError(f"scene: no scene named {scene_name!r} in {nusc.dataroot}/{nusc.version}")
    samples, tok = [], scene["first_sample_token"]
    while tok:
        sample = nusc.get("sample", tok)
        samples.append(sample)
        tok = sample["next"]
    return samples


# --- map polylines ------------------------------------------------------------------------------------------------


class MapGeometry:
    """The shapes of one map-expansion location, indexed once for patch queries (shapely STRtree).

    dividers: road_divider and lane_divider lines; crossings: ped_crossing polygons; drivable: road_segment and lane
    polygons (their union's outlines are the boundaries).
    """

    def __init__(self, nusc_map: Any):
        from shapely import STRtree

        explorer = nusc_map.explorer
        lines = [nusc_map.get("line", r["line_token"]) for r in (*nusc_map.road_divider, *nusc_map.lane_divider)]
        self.dividers = [explorer.extract_line(r["token"]) for r in lines if len(r["node_tokens"]) >= 2]
        self.crossings = _polygons(nusc_map, nusc_map.ped_crossing)
        self.drivable = _polygons(nusc_map, (*nusc_map.road_segment, *nusc_map.lane))
        self.trees = {name: STRtree(getattr(self, name)) for name in ("dividers", "crossings", "drivable")}

    def query(self, name: str, patch: Any) -> list[Any]:
        """Geometries of layer `name` whose bounding box meets the (global) patch polygon."""
        geoms = getattr(self, name)
        return [geoms[i] for i in sorted(self.trees[name].query(patch))]


def _polygons(nusc_map: Any, records: Sequence[dict]) -> list[Any]:
    """Valid shapely polygons of records with a polygon_token (degenerate ones skipped, invalid ones repaired)."""
    out = []
    for r in records:
        if len(nusc_map.get("polygon", r["polygon_token"])["exterior_node_tokens"]) < 3:
            continue
        poly = nusc_map.explorer.extract_polygon(r["polygon_token"])
        poly = poly if poly.is_valid else poly.buffer(0)
        if not poly.is_empty:
            out.append(poly)
    return out


def _patch(pose: np.ndarray, size: tuple[float, float]) -> tuple[Any, Any, list[float]]:
    """(global patch polygon, canonical patch polygon, shapely affine global -> canonical) around `pose` (3,)."""
    from shapely import affinity, box

    length, width = size
    local = box(-length / 2, -width / 2, length / 2, width / 2)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    to_local = [c, s, -s, c, -(c * pose[0] + s * pose[1]), s * pose[0] - c * pose[1]]
    to_global = [c, -s, s, c, pose[0], pose[1]]
    return affinity.affine_transform(local, to_global), local, to_local


def _pieces(geom: Any) -> Iterator[np.ndarray]:
    """(L, 2) coordinate arrays of every line piece in a clipped geometry (empty, points and zero lengths skipped)."""
    from shapely.ops import linemerge

    if geom.is_empty:
        return
    if geom.geom_type == "MultiLineString":
        geom = linemerge(geom)
    parts = getattr(geom, "geoms", [geom])
    for part in parts:
        if part.geom_type == "LineString" and part.length > 1e-6:
            yield np.asarray(part.coords)[:, :2]
        elif part.geom_type in ("MultiLineString", "GeometryCollection"):
            yield from _pieces(part)


def _outlines(polygons: Any) -> Iterator[Any]:
    """Exterior and interior rings (as LineStrings) of a Polygon or MultiPolygon."""
    from shapely.geometry import LineString

    for poly in getattr(polygons, "geoms", [polygons]):
        if poly.geom_type != "Polygon" or poly.is_empty:
            continue
        yield LineString(poly.exterior.coords)
        for ring in poly.interiors:
            yield LineString(ring.coords)


def map_polylines(
    geometry: MapGeometry, pose: np.ndarray, size: tuple[float, float] = (60.0, 30.0)
) -> tuple[np.ndarray, np.ndarray]:
    """Map elements in the patch around `pose` (3,) (global x, y, yaw of the canonical frame), in that frame.

    Returns polylines (K, MAP_POINTS, 2) and classes (K,) indexing MAP_CLASSES, ordered divider, ped_crossing,
    boundary, each clipped to the patch and resampled by arc length.
    """
    from shapely import affinity
    from shapely.ops import unary_union

    patch_global, patch_local, to_local = _patch(pose, size)
    lines: list[np.ndarray] = []
    classes: list[int] = []

    def add(geom: Any, cls: str) -> None:
        clipped = affinity.affine_transform(geom, to_local).intersection(patch_local)
        for piece in _pieces(clipped):
            lines.append(resample_polyline(piece, MAP_POINTS))
            classes.append(MAP_CLASSES.index(cls))

    for line in geometry.query("dividers", patch_global):
        add(line, "divider")
    for ring in _outlines(unary_union(geometry.query("crossings", patch_global))):
        add(ring, "ped_crossing")
    for ring in _outlines(unary_union(geometry.query("drivable", patch_global))):
        add(ring, "boundary")
    if not lines:
        return np.zeros((0, MAP_POINTS, 2)), np.zeros(0, dtype=np.int64)
    return np.stack(lines), np.asarray(classes, dtype=np.int64)


# --- scenes -------------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class _SceneIndex:
    """Per-scene lookups: samples, canonical transforms, annotations by keyframe and by instance."""

    samples: list[dict]
    c2g: list[np.ndarray]
    poses: np.ndarray  # (T, 3)
    anns: list[list[dict]]
    by_instance: dict[str, dict[int, dict]]


def _index_scene(nusc: Any, scene_name: str) -> _SceneIndex:
    samples = scene_samples(nusc, scene_name)
    c2g = [canonical_pose(nusc, s["token"]) for s in samples]
    anns = [[nusc.get("sample_annotation", a) for a in s["anns"]] for s in samples]
    by_instance: dict[str, dict[int, dict]] = {}
    for k, records in enumerate(anns):
        for ann in records:
            by_instance.setdefault(ann["instance_token"], {})[k] = ann
    return _SceneIndex(samples, c2g, np.stack([pose2d(m) for m in c2g]), anns, by_instance)


def _agents(nusc: Any, index: _SceneIndex, k: int) -> dict[str, np.ndarray]:
    """Agent fields of keyframe k (detection classes only)."""
    c2g, pose = index.c2g[k], index.poses[k]
    boxes, vel, cls, track, points, future, fmask = [], [], [], [], [], [], []
    for ann in index.anns[k]:
        label = detection_class(ann["category_name"])
        if label is None:
            continue
        boxes.append(global_box_to_canonical(ann["translation"], ann["size"], ann["rotation"], c2g))
        v = np.nan_to_num(nusc.box_velocity(ann["token"])[:2], nan=0.0)
        vel.append(rotate_velocity(v, pose[2]))
        cls.append(label)
        track.append(nusc.getind("instance", ann["instance_token"]))
        points.append(ann["num_lidar_pts"])
        seen = index.by_instance[ann["instance_token"]]
        traj, mask = future_track(functools.partial(_later_translation, seen, k), pose)
        future.append(traj)
        fmask.append(mask)
    return agent_arrays(boxes, vel, cls, track, points, future, fmask)


def _later_translation(seen: Mapping[int, dict], k: int, j: int) -> np.ndarray | None:
    """The instance's global centre at keyframe k + j + 1 (None where it is not annotated)."""
    return _translation(seen.get(k + j + 1))


def _translation(ann: dict | None) -> np.ndarray | None:
    return None if ann is None else np.asarray(ann["translation"][:2], dtype=np.float64)


def _future_boxes(nusc: Any, index: _SceneIndex, k: int, min_points: int) -> dict[str, np.ndarray]:
    """BEV boxes (in frame k) of every annotation with >= min_points LiDAR points at keyframes k+1 ... k+6."""
    pose, c2g = index.poses[k], index.c2g[k]
    steps: list[tuple[list[np.ndarray], list[np.ndarray]]] = []
    for t in range(1, PLAN_STEPS + 1):
        bev, vel = [], []
        if k + t < len(index.samples):
            for ann in index.anns[k + t]:
                if ann["num_lidar_pts"] < min_points:
                    continue
                box = global_box_to_canonical(ann["translation"], ann["size"], ann["rotation"], c2g)
                bev.append(box[[BoxIndex.X, BoxIndex.Y, BoxIndex.LENGTH, BoxIndex.WIDTH, BoxIndex.YAW]])
                v = np.nan_to_num(nusc.box_velocity(ann["token"])[:2], nan=0.0)
                vel.append(rotate_velocity(v, pose[2]))
        steps.append((bev, vel))
    return future_box_arrays(steps)


def _cameras(nusc: Any, sample: dict, c2g: np.ndarray, config: ConvertConfig) -> CameraSet | None:
    """The sample's cameras as the config asks: None without image_size, depth maps with lidar_depth."""
    if config.image_size is None:
        return None
    points = load_lidar(nusc, sample) if config.lidar_depth else None
    return load_cameras(nusc, sample, c2g, config.image_size, points)


def convert_scene(
    nusc: Any,
    scene_name: str,
    geometry: MapGeometry | None,
    can_bus: Any,
    config: ConvertConfig = ConvertConfig(),
) -> list[Frame]:
    """Every keyframe of a scene as a validated Frame (module docstring). `geometry` None: no map elements."""
    index = _index_scene(nusc, scene_name)
    status = ego_status_series(can_bus, scene_name, [s["timestamp"] for s in index.samples])
    frames = []
    for k, sample in enumerate(index.samples):
        future, future_mask = ego_track(index.poses, k, range(1, PLAN_STEPS + 1))
        history, history_mask = ego_track(index.poses, k, range(-HISTORY_STEPS, 0))
        if geometry is None:
            polylines, map_class = np.zeros((0, MAP_POINTS, 2)), np.zeros(0, dtype=np.int64)
        else:
            polylines, map_class = map_polylines(geometry, index.poses[k], config.map_patch)
        frame = Frame(
            scene_id=scene_name,
            frame_index=k,
            timestamp=sample["timestamp"] / 1e6,
            ego_pose=index.poses[k].copy(),
            ego_status=np.zeros(EGO_STATUS_DIM) if status is None else status[k],
            ego_history=history,
            ego_history_mask=history_mask,
            ego_future=future,
            ego_future_mask=future_mask,
            command=command_from_future(future, future_mask),
            map_polylines=polylines,
            map_class=map_class,
            cameras=_cameras(nusc, sample, index.c2g[k], config),
            source=SOURCE,
            **_agents(nusc, index, k),
            **_future_boxes(nusc, index, k, config.min_future_points),
        )
        frames.append(frame.validate())
    return frames


# --- the whole dataset --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Job:
    """What a worker needs (inherited by fork, never pickled: a NuScenes object is large)."""

    nusc: Any
    maps: dict[str, MapGeometry | None]
    can_bus: Any
    config: ConvertConfig
    out: Path


_JOB: _Job | None = None


def _scene_location(nusc: Any, scene_name: str) -> str:
    scene = next(s for s in nusc.scene if s["name"] == scene_name)
    return nusc.get("log", scene["log_token"])["location"]


def _convert_one(scene_name: str) -> tuple[str, int]:
    """Convert and store one scene (in a worker or in this process)."""
    from gamead.data.store import write_scene

    job = _JOB
    assert job is not None, "_convert_one: no conversion job set"
    geometry = job.maps.get(_scene_location(job.nusc, scene_name))
    frames = convert_scene(job.nusc, scene_name, geometry, job.can_bus, job.config)
    write_scene(job.out, scene_name, frames)
    return scene_name, len(frames)


def load_maps(dataroot: str | os.PathLike, locations: Sequence[str]) -> dict[str, MapGeometry | None]:
    """MapGeometry per location; None (with a warning) where maps/expansion/<location>.json is missing."""
    from nuscenes.map_expansion.map_api import NuScenesMap

    out: dict[str, MapGeometry | None] = {}
    for loc in sorted(set(locations)):
        path = Path(dataroot) / "maps" / "expansion" / f"{loc}.json"
        if not path.is_file():
            warnings.warn(f"{path}: map expansion missing; frames of {loc} get no map elements", stacklevel=2)
            out[loc] = None
            continue
        out[loc] = MapGeometry(NuScenesMap(dataroot=str(dataroot), map_name=loc))
    return out


def split_scenes(nusc: Any, split: str | None) -> list[str]:
    """Scene names of a predefined devkit split (train, val, mini_train, ...), a custom one in
    <version>/splits.json, or every scene of the version (None), keeping only scenes present in the tables."""
    present = [s["name"] for s in nusc.scene]
    if split is None:
        return present
    from nuscenes.utils.splits import create_splits_scenes, get_scenes_of_custom_split, is_predefined_split

    names = create_splits_scenes()[split] if is_predefined_split(split) else get_scenes_of_custom_split(split, nusc)
    wanted = set(names)
    return [n for n in present if n in wanted]


@holds_lock(lambda a: a["out"], "convert-nuscenes")
def convert_nuscenes(
    dataroot: str | os.PathLike,
    version: str,
    out: str | os.PathLike,
    config: ConvertConfig = ConvertConfig(),
    split: str | None = None,
    progress: bool = True,
) -> list[str]:
    """Convert a nuScenes version to the record store at `out`; resumable (complete scenes are skipped).

    Scenes are converted in `config.workers` forked processes, each writing its scene atomically. Returns the
    names of the scenes converted in this call.
    """
    global _JOB
    from nuscenes.nuscenes import NuScenes
    from tqdm import tqdm

    from gamead.data.store import read_dataset_meta, remove_stale_temporaries, scene_complete, write_dataset_meta

    out = Path(out)
    meta = {"source": SOURCE, "nuscenes_version": version, "converter": config.meta()}
    if (out / "dataset.json").is_file():
        old = read_dataset_meta(out)
        if "converter" in old and (
            recorded_meta(old["converter"]) != meta["converter"] or old.get("nuscenes_version") != version
        ):
            raise ValueError(
                f"{out}/dataset.json: converter settings: expected {meta['converter']} for {version} (this run), got"
                f" {old.get('converter')} for {old.get('nuscenes_version')}: use another --out or the same settings"
            )
    write_dataset_meta(out, meta)
    remove_stale_temporaries(out)  # killed writers' .tmp-* scenes; the age guard spares a concurrent converter's
    nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    scenes = split_scenes(nusc, split)
    todo = [s for s in scenes if not scene_complete(out, s)]
    maps = load_maps(dataroot, [_scene_location(nusc, s) for s in todo])
    _JOB = _Job(nusc, maps, open_can_bus(dataroot), config, out)
    done = []
    bar = tqdm(total=len(todo), desc="convert-nuscenes", unit="scene", disable=not progress)
    try:
        if config.workers <= 1 or len(todo) <= 1:
            results: Iterator[tuple[str, int]] = map(_convert_one, todo)
            for name, _ in results:
                done.append(name)
                bar.update()
        else:
            with worker_pool(config.workers, context="fork") as pool:  # the workers read _JOB
                for name, _ in pool.map(_convert_one, todo):
                    done.append(name)
                    bar.update()
    finally:
        bar.close()
        _JOB = None
    return sorted(done)
