"""Bench2Drive's sensor rig as the leaderboard wants it (`sensors()`), and the camera calibration computed from it.

The rig (Bench2Drive's UniAD / VAD agents): six 1600 x 900 RGB cameras at z 1.60 m (the poses and
fields of view of gamead.world.cameras, which the world already renders), an IMU and a GNSS at x -1.4 m and the
speedometer pseudo-sensor, all read at 20 Hz. Poses are stated as the leaderboard states them: CARLA's left-handed
vehicle frame (x forward, y RIGHT, z up), angles in degrees, yaw clockwise seen from above (positive yaw looks right).

Calibration is never typed in: intrinsics come from an image's width, height and horizontal fov (square pixels,
principal point at the image centre, pixel-edge convention as in gamead.world.cameras), extrinsics from the spec's
x, y, z, roll, pitch, yaw through CARLA's rotation convention (`carla_rotation`, as carla.Transform.get_matrix builds
it), mirrored into the canonical ego frame (x forward, y LEFT, z up) and composed with the OpenCV camera axes (x right,
y down, z forward). Peers type these matrices in; a Bench2Drive issue thread shows their CAM_BACK lidar2img without the
intrinsics. `tests/bench2drive/test_rig.py` projects a point on every optical axis onto its image centre.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from gamead.types import CAMERA_NAMES, CameraSet
from gamead.world.cameras import _RIG_CARLA as RIG_CARLA  # (x, y_right, yaw_cw deg, fov deg) per camera
from gamead.world.cameras import CAMERA_HEIGHT

CAMERA_WIDTH = 1600
"""Pixels; Bench2Drive's camera width."""
CAMERA_HEIGHT_PX = 900
"""Pixels; Bench2Drive's camera height."""
SENSOR_HZ = 20
"""Bench2Drive's simulation and sensor rate (ticks per second)."""
IMU_ID, GNSS_ID, SPEED_ID = "IMU", "GPS", "SPEED"
"""Sensor ids of the IMU, the GNSS and the speedometer (the ids Bench2Drive's agents use)."""
NAV_X = -1.4
"""Metres (CARLA x) of the IMU and the GNSS on the vehicle."""

OPENCV_TO_CARLA_SENSOR = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""Columns: the OpenCV camera axes (x right, y down, z forward) in CARLA's sensor frame (x forward, y right, z up)."""
MIRROR_Y = np.diag([1.0, -1.0, 1.0])
"""CARLA's left-handed frame (y right) <-> the canonical right-handed one (y left)."""


def sensors() -> list[dict[str, Any]]:
    """The leaderboard sensor specs (list of dicts, its format): 6 cameras in CAMERA_NAMES order, IMU, GNSS, speed."""
    out: list[dict[str, Any]] = []
    for name in CAMERA_NAMES:
        x, y_right, yaw_cw, fov = RIG_CARLA[name]
        out.append({
            "type": "sensor.camera.rgb", "x": x, "y": y_right, "z": CAMERA_HEIGHT,
            "roll": 0.0, "pitch": 0.0, "yaw": yaw_cw,
            "width": CAMERA_WIDTH, "height": CAMERA_HEIGHT_PX, "fov": fov, "id": name,
        })  # fmt: skip
    for kind, sensor_id in (("sensor.other.imu", IMU_ID), ("sensor.other.gnss", GNSS_ID)):
        out.append({
            "type": kind, "x": NAV_X, "y": 0.0, "z": 0.0, "roll": 0.0, "pitch": 0.0, "yaw": 0.0,
            "sensor_tick": 1.0 / SENSOR_HZ, "id": sensor_id,
        })  # fmt: skip
    out.append({"type": "sensor.speedometer", "reading_frequency": SENSOR_HZ, "id": SPEED_ID})
    return out


def camera_specs(specs: Sequence[Mapping[str, Any]] | None = None) -> dict[str, Mapping[str, Any]]:
    """{camera id: its spec} of the RGB cameras of a sensor list (default: `sensors()`)."""
    specs = sensors() if specs is None else specs
    return {s["id"]: s for s in specs if s["type"] == "sensor.camera.rgb"}


def intrinsics(width: int, height: int, fov: float) -> np.ndarray:
    """(3, 3) pinhole matrix of a width x height image with horizontal field of view `fov` degrees: focal
    (width / 2) / tan(fov / 2) (square pixels), principal point (width / 2, height / 2), pixel-edge convention."""
    if not 0.0 < fov < 180.0 or width < 1 or height < 1:
        raise ValueError(
            f"intrinsics: expected width, height >= 1 and fov in (0, 180) deg, got {width}, {height}, {fov}"
        )
    f = 0.5 * width / math.tan(math.radians(fov) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def carla_rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """(3, 3) rotation of a CARLA Rotation (degrees) in CARLA's left-handed frame, columns = the rotated x, y, z axes
    (the rotation block of carla.Transform.get_matrix: yaw about z, then pitch nose-up, then roll)."""
    cr, sr = math.cos(math.radians(roll)), math.sin(math.radians(roll))
    cp, sp = math.cos(math.radians(pitch)), math.sin(math.radians(pitch))
    cy, sy = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    return np.array([
        [cp * cy, cy * sp * sr - sy * cr, -cy * sp * cr - sy * sr],
        [cp * sy, sy * sp * sr + cy * cr, -sy * sp * cr + cy * sr],
        [sp, -cp * sr, cp * cr],
    ])  # fmt: skip


def sensor2ego(spec: Mapping[str, Any]) -> np.ndarray:
    """(4, 4) camera-to-ego transform of a camera spec: OpenCV camera axes into the canonical ego frame.

    R = MIRROR_Y @ R_carla @ OPENCV_TO_CARLA_SENSOR, t = (x, -y, z): the camera's axes are expressed in CARLA's sensor
    frame, rotated into the vehicle frame, and the vehicle frame is mirrored into the canonical one.
    """
    rot = carla_rotation(float(spec.get("roll", 0.0)), float(spec.get("pitch", 0.0)), float(spec.get("yaw", 0.0)))
    out = np.eye(4)
    out[:3, :3] = MIRROR_Y @ rot @ OPENCV_TO_CARLA_SENSOR
    out[:3, 3] = MIRROR_Y @ np.array([spec["x"], spec["y"], spec["z"]], dtype=np.float64)
    return out


def lidar2img(k: np.ndarray, cam2ego: np.ndarray) -> np.ndarray:
    """(4, 4) ego-to-pixel projection of one camera: [K 0; 0 1] @ inv(sensor2ego) (the ego frame plays the LiDAR)."""
    kk = np.eye(4)
    kk[:3, :3] = k
    return kk @ np.linalg.inv(cam2ego)


def project(points: np.ndarray, ego2img: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Ego points (..., 3) through a lidar2img (4, 4): pixels (..., 2) and (...) True where the point lies in front
    of the camera (depth > 0.05 m) and inside the width x height image."""
    homo = np.concatenate([points, np.ones((*points.shape[:-1], 1))], -1) @ ego2img.T  # (..., 4)
    depth = homo[..., 2]
    pixels = homo[..., :2] / np.where(np.abs(depth) > 1e-9, depth, 1e-9)[..., None]
    inside = (pixels[..., 0] >= 0) & (pixels[..., 0] <= width) & (pixels[..., 1] >= 0) & (pixels[..., 1] <= height)
    return pixels, (depth > 0.05) & inside


def calibration(width: int, height: int, specs: Sequence[Mapping[str, Any]] | None = None) -> tuple[np.ndarray, ...]:
    """Intrinsics (V, 3, 3) and sensor2ego (V, 4, 4), CAMERA_NAMES order, of the rig's cameras delivering width x
    height images (same fov: the whole 1600 x 900 field of view, scaled)."""
    cams = camera_specs(specs)
    k = np.stack([intrinsics(width, height, float(cams[n]["fov"])) for n in CAMERA_NAMES])
    e = np.stack([sensor2ego(cams[n]) for n in CAMERA_NAMES])
    return k, e


def camera_set(images: np.ndarray, k: np.ndarray, cam2ego: np.ndarray) -> CameraSet:
    """A CameraSet of RGB images (V, H, W, 3) uint8 with their calibration, CAMERA_NAMES order."""
    return CameraSet(images=images, intrinsics=k.astype(np.float64), sensor2ego=cam2ego.astype(np.float64))


def fit_images(
    images: Mapping[str, np.ndarray], width: int, height: int, specs: Sequence[Mapping[str, Any]] | None = None
) -> CameraSet:
    """The rig's BGRA camera images (the leaderboard's (H0, W0, 4) uint8 per camera id) as the model's CameraSet:
    RGB, scaled by s = max(width / W0, height / H0) (cv2 INTER_AREA), centre-cropped to width x height, with the
    intrinsics of that crop computed from the spec's fov (the principal point moves by the crop offset).

    CARLA's 1600 x 900 images become 352 x 198 and lose 35 rows top and bottom for a 352 x 128 model: the same
    pixels the world renders for nuscenes_rig(352, 128). Images of any size with the rig's fov are accepted (the
    bridge renders them small), so the calibration always follows the pixels actually delivered.
    """
    import cv2

    cams = camera_specs(specs)
    rgb, ks = [], []
    for name in CAMERA_NAMES:
        if name not in images:
            raise ValueError(f"input_data: no image from camera {name!r} (sensors() asks for {list(cams)})")
        image = np.asarray(images[name])
        if image.ndim != 3 or image.shape[2] < 3 or image.dtype != np.uint8:
            raise ValueError(f"input_data[{name!r}]: expected an (H, W, 4) uint8 BGRA image, got {image.dtype} "
                             f"{image.shape}")  # fmt: skip
        h0, w0 = image.shape[:2]
        scale = max(width / w0, height / h0)
        w1, h1 = max(width, round(w0 * scale)), max(height, round(h0 * scale))
        if (w1, h1) != (w0, h0):
            image = cv2.resize(
                image[..., :3], (w1, h1), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
            )
        ox, oy = (w1 - width) // 2, (h1 - height) // 2
        k = intrinsics(w1, h1, float(cams[name]["fov"]))
        k[0, 2] -= ox
        k[1, 2] -= oy
        rgb.append(np.ascontiguousarray(image[oy : oy + height, ox : ox + width, 2::-1]))  # BGR(A) -> RGB
        ks.append(k)
    extrinsics = np.stack([sensor2ego(cams[n]) for n in CAMERA_NAMES])
    return camera_set(np.stack(rgb), np.stack(ks), extrinsics)
