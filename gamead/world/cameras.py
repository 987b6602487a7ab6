"""Level pinhole cameras on the ego (the nuScenes-like six-camera rig of Bench2Drive's agents) and the projection
helpers the renderer draws with.

Cameras are level (yaw only), with OpenCV camera axes: x right, y down, z forward (`CameraSpec.sensor2ego`). Pixels:
pixel (row i, column j) covers [j, j + 1) x [i, i + 1) in image coordinates, so its centre is (j + 0.5, i + 0.5) and the
principal point of a W x H camera is (W / 2, H / 2). The rig's poses and fields of view, as Bench2Drive's agents
declare them in CARLA's frame (y right, yaw clockwise), are converted to the canonical ego frame (x forward, y left,
yaw counter-clockwise).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gamead import geometry
from gamead.types import CAMERA_NAMES

NEAR = 0.05
"""Near clipping plane in metres (camera z)."""
FIXED_SHIFT = 4
"""Fractional bits of the fixed-point coordinates passed to cv2.fillPoly."""
FIXED_SCALE = float(1 << FIXED_SHIFT)


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """A level pinhole camera on the ego vehicle.

    Attributes:
        name: camera name (CAMERA_NAMES for the nuScenes rig).
        x: mounting position, metres, canonical ego frame (x forward).
        y: metres, canonical ego frame (y left).
        z: metres above the ground (z up); must be > 0.
        yaw: viewing direction in radians, counter-clockwise about z; 0 looks forward, +pi/2 looks left.
        fov: horizontal field of view in degrees, in (0, 180).
        width: image width in pixels.
        height: image height in pixels.
    """

    name: str
    x: float
    y: float
    z: float
    yaw: float
    fov: float
    width: int = 352
    height: int = 128

    def __post_init__(self) -> None:
        if not 0.0 < self.fov < 180.0:
            raise ValueError(f"CameraSpec {self.name}: fov must be in (0, 180) degrees, got {self.fov}")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"CameraSpec {self.name}: width and height must be >= 1, got {self.width}x{self.height}")
        if not self.z > 0.0:
            raise ValueError(f"CameraSpec {self.name}: z (height above the ground) must be > 0, got {self.z}")

    @property
    def focal(self) -> float:
        """Focal length in pixels (square pixels): (width / 2) / tan(fov / 2)."""
        return 0.5 * self.width / math.tan(math.radians(self.fov) / 2)

    def intrinsics(self) -> np.ndarray:
        """(3, 3) pinhole matrix; principal point at the image centre (W / 2, H / 2), pixel-edge convention."""
        f = self.focal
        return np.array([[f, 0.0, self.width / 2], [0.0, f, self.height / 2], [0.0, 0.0, 1.0]])

    def rotation(self) -> np.ndarray:
        """(3, 3) camera-to-ego rotation; columns are the camera's x (right), y (down), z (forward) axes in ego."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])

    def sensor2ego(self) -> np.ndarray:
        """(4, 4) camera-to-ego transform, camera axes OpenCV style (x right, y down, z forward)."""
        out = np.eye(4)
        out[:3, :3] = self.rotation()
        out[:3, 3] = (self.x, self.y, self.z)
        return out


CAMERA_HEIGHT = 1.6
"""Metres; every camera of the rig is mounted at this height (as on Bench2Drive's agents)."""

# Bench2Drive's sensors() give (x, y_right, yaw_clockwise, fov); canonical is (x, y_left, yaw_ccw): negate y and yaw.
_RIG_CARLA: dict[str, tuple[float, float, float, float]] = {
    "CAM_FRONT": (0.80, 0.0, 0.0, 70.0),
    "CAM_FRONT_RIGHT": (0.27, 0.55, 55.0, 70.0),
    "CAM_FRONT_LEFT": (0.27, -0.55, -55.0, 70.0),
    "CAM_BACK": (-2.0, 0.0, 180.0, 110.0),
    "CAM_BACK_LEFT": (-0.32, -0.55, -110.0, 70.0),
    "CAM_BACK_RIGHT": (-0.32, 0.55, 110.0, 70.0),
}


def nuscenes_rig(width: int = 352, height: int = 128) -> tuple[CameraSpec, ...]:
    """The 6-camera rig (Bench2Drive's poses and fields of view) in the canonical ego frame, in types.CAMERA_NAMES
    order."""
    rig = []
    for name in CAMERA_NAMES:
        x, y_right, yaw_cw, fov = _RIG_CARLA[name]
        yaw = geometry.wrap_angle(-math.radians(yaw_cw))
        if name == "CAM_BACK":
            yaw = math.pi  # keep the documented +180 deg rather than wrap_angle's -180
        rig.append(CameraSpec(name, x, -y_right, CAMERA_HEIGHT, float(yaw), fov, width, height))
    return tuple(rig)


# --- projection helpers -------------------------------------------------------------------------------------------


def to_camera(points: np.ndarray, cam: CameraSpec) -> np.ndarray:
    """Ego points (..., 3) -> camera frame (..., 3): R^T (p - t), OpenCV axes."""
    return (points - np.array([cam.x, cam.y, cam.z])) @ cam.rotation()


def project(points_cam: np.ndarray, cam: CameraSpec) -> np.ndarray:
    """Camera points (..., 3) with z > 0 -> continuous pixel coordinates (..., 2) (pixel-edge convention)."""
    f = cam.focal
    z = np.maximum(points_cam[..., 2], NEAR)
    u = f * points_cam[..., 0] / z + cam.width / 2
    v = f * points_cam[..., 1] / z + cam.height / 2
    return np.stack([u, v], -1)


def fixed_point(pixels: np.ndarray, origin: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Continuous pixel coordinates (..., 2) -> cv2.fillPoly fixed-point int32 (OpenCV puts pixel centres at
    integers, hence the half-pixel shift)."""
    shifted = pixels - 0.5 - np.asarray(origin, dtype=np.float64)
    return np.round(shifted * FIXED_SCALE).astype(np.int32)


def clip_near(polygon: np.ndarray, near: float = NEAR) -> np.ndarray:
    """Clip a planar polygon (L, 3) in camera coordinates against z >= near (one Sutherland-Hodgman pass).

    Returns the clipped polygon (M, 3), M = 0 when it lies entirely behind the plane. Works for concave polygons
    (the fill is then still correct, though the result may have edges along the clip line).
    """
    nxt = np.arange(1, len(polygon) + 1) % len(polygon)
    z = polygon[:, 2]
    inside = z >= near
    cross = inside != inside[nxt]
    t = (near - z) / np.where(cross, z[nxt] - z, 1.0)
    inter = polygon + t[:, None] * (polygon[nxt] - polygon)
    stacked = np.concatenate([polygon[:, None], inter[:, None]], 1)  # (L, 2, 3): vertex, then its edge's crossing
    keep = np.concatenate([inside[:, None], cross[:, None]], 1)  # (L, 2)
    return stacked[keep]


def outside_planes(points_cam: np.ndarray, cam: CameraSpec) -> np.ndarray:
    """(..., 3) camera points -> (..., 5) bool: behind the near plane, right of, left of, below, above the frustum."""
    f = cam.focal
    x, y, z = points_cam[..., 0], points_cam[..., 1], points_cam[..., 2]
    half_w, half_h = cam.width / 2, cam.height / 2
    return np.stack([z < NEAR, f * x > half_w * z, -f * x > half_w * z, f * y > half_h * z, -f * y > half_h * z], -1)


def frustum_outside(points_cam: np.ndarray, cam: CameraSpec) -> np.ndarray:
    """(..., P, 3) camera points -> (...) True where all P points lie outside one frustum plane (so the convex
    hull of the points cannot be visible)."""
    return outside_planes(points_cam, cam).all(-2).any(-1)
