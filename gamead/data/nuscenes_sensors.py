"""nuScenes' sensors for the converter (gamead/data/nuscenes.py): the CAN bus's ego status, the six camera images
resized and cropped with their calibration, and the LIDAR_TOP sweep projected into each image as a sparse depth map
(SparseDrive's dense depth target)."""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gamead.data.nuscenes_poses import transform
from gamead.types import CAMERA_NAMES, EGO_STATUS_DIM, CameraSet, EgoStatusIndex

LIDAR = "LIDAR_TOP"
LIDAR_FIELDS = 5
"""float32 values per point in a nuScenes .pcd.bin: x, y, z (sensor frame, metres), intensity, ring index."""
MIN_LIDAR_DEPTH = 1.0
"""Metres along the camera axis below which LiDAR points are dropped (the devkit's map_pointcloud_to_image min_dist)."""


class CanBusMissingWarning(UserWarning):
    """A scene has no CAN bus data; its ego status is zeros."""


# --- CAN bus ------------------------------------------------------------------------------------------------------


def ego_status_series(can_bus: Any, scene_name: str, timestamps_us: Sequence[int]) -> np.ndarray | None:
    """(T, 10) EgoStatusIndex rows from the CAN bus at each keyframe timestamp, or None if the scene has none.

    Each row uses the last `pose` / `steeranglefeedback` message at or before the keyframe (the first message if
    none is earlier). Values are in the ego frame, which has the canonical axes.
    """
    if can_bus is None:
        warnings.warn(
            f"{scene_name}: no CAN bus directory; ego status set to zeros", CanBusMissingWarning, stacklevel=2
        )
        return None
    try:
        pose = can_bus.get_messages(scene_name, "pose", print_warnings=False)
        steer = can_bus.get_messages(scene_name, "steeranglefeedback", print_warnings=False)
    except Exception as err:  # the devkit raises a bare Exception for scenes known to lack CAN data
        warnings.warn(
            f"{scene_name}: no CAN bus data ({err}); ego status set to zeros", CanBusMissingWarning, stacklevel=2
        )
        return None
    if not pose or not steer:
        warnings.warn(
            f"{scene_name}: empty CAN bus messages; ego status set to zeros", CanBusMissingWarning, stacklevel=2
        )
        return None
    pose_t = np.array([m["utime"] for m in pose])
    steer_t = np.array([m["utime"] for m in steer])
    out = np.zeros((len(timestamps_us), EGO_STATUS_DIM))
    for i, t in enumerate(timestamps_us):
        p = pose[max(int(np.searchsorted(pose_t, t, side="right")) - 1, 0)]
        s = steer[max(int(np.searchsorted(steer_t, t, side="right")) - 1, 0)]
        out[i, EgoStatusIndex.ACC_X : EgoStatusIndex.ACC_Z + 1] = p["accel"]
        out[i, EgoStatusIndex.RATE_X : EgoStatusIndex.RATE_Z + 1] = p["rotation_rate"]
        out[i, EgoStatusIndex.VEL_X : EgoStatusIndex.VEL_Z + 1] = p["vel"]
        out[i, EgoStatusIndex.STEERING] = s["value"]
    return out


def open_can_bus(dataroot: str | os.PathLike) -> Any:
    """NuScenesCanBus for the dataroot, or None when dataroot/can_bus does not exist (each scene then warns)."""
    from nuscenes.can_bus.can_bus_api import NuScenesCanBus

    if not (Path(dataroot) / "can_bus").is_dir():
        return None
    return NuScenesCanBus(dataroot=str(dataroot))


# --- cameras ------------------------------------------------------------------------------------------------------


def resize_crop(image: np.ndarray, intrinsic: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Resize an (H, W, 3) image by width to size[0], keep the bottom size[1] rows; adjust the (3, 3) intrinsics."""
    out_w, out_h = size
    h, w = image.shape[:2]
    scale = out_w / w
    resized_h = round(h * scale)
    if resized_h < out_h:
        raise ValueError(f"--image-size {out_w} {out_h} (width height): a {w} x {h} (width x height) camera image "
                         f"resized to width {out_w} has {resized_h} rows, fewer than the {out_h} asked for; ask for at "
                         f"most {resized_h} rows at this width")  # fmt: skip
    resized = cv2.resize(image, (out_w, resized_h), interpolation=cv2.INTER_AREA)
    top = resized_h - out_h
    k = np.asarray(intrinsic, dtype=np.float64).copy()
    k[:2] *= scale
    k[1, 2] -= top
    return np.ascontiguousarray(resized[top:]), k


def load_cameras(
    nusc: Any, sample: dict, c2g: np.ndarray, size: tuple[int, int], points: np.ndarray | None = None
) -> CameraSet:
    """The 6 cameras of a sample: RGB images at `size`, intrinsics, camera -> canonical (through the global frame),
    and with `points` (P, 3) (global LiDAR points, `load_lidar`) each camera's sparse depth map (`sparse_depth`)."""
    g2c = np.linalg.inv(c2g)
    images, intrinsics, sensor2ego, depth = [], [], [], []
    for name in CAMERA_NAMES:
        image, k, cam2global = _load_camera(nusc, sample, name, size)
        images.append(image)
        intrinsics.append(k)
        sensor2ego.append(g2c @ cam2global)
        if points is not None:
            depth.append(sparse_depth(apply_transform(np.linalg.inv(cam2global), points), k, size))
    depth_maps = np.stack(depth) if points is not None else None  # (V, H, W)
    return CameraSet(np.stack(images), np.stack(intrinsics), np.stack(sensor2ego), CAMERA_NAMES, depth_maps)


def _load_camera(
    nusc: Any, sample: dict, name: str, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One camera of a sample: (H, W, 3) RGB image at `size`, its (3, 3) intrinsics, (4, 4) camera -> global."""
    if name not in sample["data"]:
        raise ValueError(f"sample {sample['token']}: data: expected camera {name}, got {sorted(sample['data'])}")
    sd = nusc.get("sample_data", sample["data"][name])
    calib = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    ego = nusc.get("ego_pose", sd["ego_pose_token"])
    path = Path(nusc.dataroot) / sd["filename"]
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(f"{path}: camera image missing or unreadable (sample_data {sd['token']})")
    image, k = resize_crop(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), np.asarray(calib["camera_intrinsic"]), size)
    cam2global = transform(ego["translation"], ego["rotation"]) @ transform(calib["translation"], calib["rotation"])
    return image, k, cam2global


# --- LiDAR depth --------------------------------------------------------------------------------------------------


def read_lidar_file(path: str | os.PathLike) -> np.ndarray:
    """(P, 3) float64 x, y, z (sensor frame, metres) of a nuScenes .pcd.bin (LIDAR_FIELDS float32 per point)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: LiDAR sweep missing")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % LIDAR_FIELDS:
        raise ValueError(
            f"{path}: expected float32 points of {LIDAR_FIELDS} values (x, y, z, intensity, ring), got {raw.size}"
            f" values, not a multiple of {LIDAR_FIELDS}"
        )
    return raw.reshape(-1, LIDAR_FIELDS)[:, :3].astype(np.float64)  # (P, 3)


def load_lidar(nusc: Any, sample: dict) -> np.ndarray:
    """(P, 3) global coordinates of a sample's LIDAR_TOP points: lidar -> ego (pose at the LiDAR's timestamp) ->
    global."""
    if LIDAR not in sample["data"]:
        raise ValueError(
            f"sample {sample['token']}: data: expected a {LIDAR} sample_data, got {sorted(sample['data'])}"
        )
    sd = nusc.get("sample_data", sample["data"][LIDAR])
    calib = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    ego = nusc.get("ego_pose", sd["ego_pose_token"])
    try:
        points = read_lidar_file(Path(nusc.dataroot) / sd["filename"])
    except FileNotFoundError as err:
        raise FileNotFoundError(f"{err} (sample_data {sd['token']} of sample {sample['token']})") from err
    lidar2global = transform(ego["translation"], ego["rotation"]) @ transform(calib["translation"], calib["rotation"])
    return apply_transform(lidar2global, points)


def apply_transform(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(P, 3) points through a (4, 4) rigid transform."""
    return points @ matrix[:3, :3].T + matrix[:3, 3]  # (P, 3)


def sparse_depth(
    points: np.ndarray, intrinsic: np.ndarray, size: tuple[int, int], min_depth: float = MIN_LIDAR_DEPTH
) -> np.ndarray:
    """(H, W) float32 depth map of camera-frame points (P, 3) (x right, y down, z forward) for a (W, H) image.

    Points with z >= min_depth are projected with the (3, 3) intrinsics; a point at (u, v) lands on pixel
    (floor(v), floor(u)) (the renderer's convention: pixel (i, j) covers [j, j + 1) x [i, i + 1)); each pixel holds the
    smallest z among its points, 0 where none lands.
    """
    width, height = size
    ahead = points[points[:, 2] >= min_depth]  # (P', 3)
    uvz = ahead @ np.asarray(intrinsic, dtype=np.float64).T  # (P', 3): u z, v z, z
    col = np.floor(uvz[:, 0] / uvz[:, 2])
    row = np.floor(uvz[:, 1] / uvz[:, 2])
    inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
    pixel = row[inside].astype(np.int64) * width + col[inside].astype(np.int64)  # (M,) flat index
    z = ahead[inside, 2]
    order = np.lexsort((z, pixel))  # by pixel, nearest first within a pixel
    pixel, z = pixel[order], z[order]
    nearest = np.ones(len(pixel), dtype=bool)
    nearest[1:] = pixel[1:] != pixel[:-1]
    out = np.zeros(height * width, dtype=np.float32)
    out[pixel[nearest]] = z[nearest]
    return out.reshape(height, width)
