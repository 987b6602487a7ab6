"""The on-disk record store: one directory per scene, written atomically and read back losslessly.

Layout (docs/store.md has the full description), `STORE_VERSION` 1:

    root/dataset.json                      {"version": 1, ...free metadata}
    root/<scene_id>/scene.json             version, scene id, frame count, sources, camera description, field dtypes
    root/<scene_id>/frames.npz             every array field of every frame: fixed-size fields stacked (T, ...),
                                           variable-size fields concatenated along their variable axis with offsets
    root/<scene_id>/images/<t>_<v>.jpg     camera v of the t-th stored frame (JPEG or PNG, RGB)
    root/<scene_id>/depth/<t>.npz          optional (V, H, W) float32 depth of the t-th frame (lossless)

Arrays are stored losslessly; only JPEG images are lossy (PNG is exact). A scene is written into a temporary directory
under root, every file and directory in it fsynced, and renamed into place (then root is fsynced), so `list_scenes`
never reports a half-written scene, even after a power loss. A writer killed mid-scene leaves a `.tmp-*` directory;
`remove_stale_temporaries` deletes those once they are old enough not to belong to a live writer.

Training reads a store through gamead.data.loader (the frame Dataset and the streaming sequence sampler).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile
import time
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gamead import io
from gamead.types import CameraSet, Command, Frame, ValidationError

STORE_VERSION: int = 1
"""Version of the on-disk layout; readers refuse any other."""

DATASET_META = "dataset.json"
SCENE_META = "scene.json"
FRAMES_FILE = "frames.npz"
IMAGE_DIR = "images"
DEPTH_DIR = "depth"
IMAGE_FORMATS = ("jpg", "png")

_SCENE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.:+\-]*$")

# Variable-size field groups: the group's length per frame and the axis of each field that has that length.
_GROUPS: dict[str, dict[str, int]] = {
    "agents": {
        "agent_boxes": 0,
        "agent_velocity": 0,
        "agent_class": 0,
        "agent_track_id": 0,
        "agent_num_points": 0,
        "agent_future": 0,
        "agent_future_mask": 0,
    },
    "future_boxes": {"future_boxes": 1, "future_box_mask": 1, "future_box_velocity": 1},
    "map": {"map_polylines": 0, "map_class": 0},
}
_FIXED = ("ego_pose", "ego_status", "ego_history", "ego_history_mask", "ego_future", "ego_future_mask")
_SCALARS = {"frame_index": np.int64, "timestamp": np.float64, "command": np.int64}
_CAMERA_ARRAYS = {"camera_intrinsics": "intrinsics", "camera_sensor2ego": "sensor2ego"}


class StoreError(ValueError):
    """A store file is missing, of another version, or has a field of the wrong shape or type; names file and field."""


# --- writing ------------------------------------------------------------------------------------------------------


def check_scene_id(scene_id: str) -> None:
    if not isinstance(scene_id, str) or not _SCENE_ID.match(scene_id):
        raise StoreError(
            f"scene_id: expected a directory-safe name (letters, digits, _ . : + -, not starting with '.' or '-'),"
            f" got {scene_id!r}"
        )


def _validate_frames(scene_id: str, frames: Sequence[Frame]) -> None:
    """Frame.validate() every frame, and check that they belong together (same scene, time order, same cameras)."""
    if len(frames) == 0:
        raise StoreError(f"scene {scene_id}: expected at least one frame, got none")
    for i, frame in enumerate(frames):
        try:
            frame.validate()
        except ValidationError as err:
            raise StoreError(f"scene {scene_id}, frame {i}: {err}") from err
        if frame.scene_id != scene_id:
            raise StoreError(f"scene {scene_id}, frame {i}: scene_id: expected {scene_id!r}, got {frame.scene_id!r}")
    indices = np.array([f.frame_index for f in frames])
    if np.any(np.diff(indices) <= 0):
        raise StoreError(f"scene {scene_id}: frame_index: expected strictly increasing, got {indices.tolist()}")
    times = np.array([f.timestamp for f in frames], dtype=np.float64)
    if np.any(np.diff(times) < 0):
        raise StoreError(f"scene {scene_id}: timestamp: expected non-decreasing (time order), got {times.tolist()}")
    has_cameras = {f.cameras is not None for f in frames}
    if len(has_cameras) > 1:
        raise StoreError(f"scene {scene_id}: cameras: expected on every frame or on none, got a mix")
    cameras = [f.cameras for f in frames if f.cameras is not None]  # all or none (checked above)
    if cameras:
        first = cameras[0]
        for i, cams in enumerate(cameras):
            if cams.images.shape != first.images.shape or tuple(cams.names) != tuple(first.names):
                raise StoreError(
                    f"scene {scene_id}, frame {i}: cameras: expected the scene's rig {tuple(first.names)} at"
                    f" {first.images.shape}, got {tuple(cams.names)} at {cams.images.shape}"
                )
            if (cams.depth is None) != (first.depth is None):
                raise StoreError(f"scene {scene_id}, frame {i}: cameras.depth: expected on every frame or on none")


def _pack_arrays(frames: Sequence[Frame]) -> dict[str, np.ndarray]:
    """Stack the fixed fields (T, ...) and concatenate the variable ones along their variable axis, with offsets."""
    arrays: dict[str, np.ndarray] = {}
    for name, dtype in _SCALARS.items():
        arrays[name] = np.array([int(getattr(f, name)) if dtype is np.int64 else getattr(f, name) for f in frames])
        arrays[name] = arrays[name].astype(dtype)
    for name in _FIXED:
        arrays[name] = np.stack([getattr(f, name) for f in frames])  # (T, ...)
    for group, fields in _GROUPS.items():
        first_field, first_axis = next(iter(fields.items()))
        sizes = [getattr(f, first_field).shape[first_axis] for f in frames]
        arrays[f"{group}__offsets"] = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)  # (T + 1,)
        for name, axis in fields.items():
            parts = [np.moveaxis(getattr(f, name), axis, 0) for f in frames]  # variable axis first: (N|F|K, ...)
            arrays[name] = np.concatenate(parts, axis=0)  # (sum of sizes, ...)
    if frames[0].cameras is not None:
        for key, attr in _CAMERA_ARRAYS.items():
            arrays[key] = np.stack([getattr(f.cameras, attr) for f in frames])  # (T, V, ...)
    return arrays


def _encode_image(image: np.ndarray, fmt: str, jpeg_quality: int) -> bytes:
    bgr = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if fmt == "jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    ok, buf = cv2.imencode(f".{fmt}", bgr, params)
    if not ok:
        raise StoreError(f"cameras.images: OpenCV could not encode a {image.shape} image as {fmt}")
    return buf.tobytes()


def _write_synced(path: Path, data: bytes | None = None, /, **arrays: np.ndarray) -> None:
    """Write `data`, or `arrays` as a compressed .npz, to a new file and fsync it before returning."""
    with open(path, "xb") as handle:
        if data is not None:
            handle.write(data)
        else:
            np.savez_compressed(handle, **arrays)
        handle.flush()
        os.fsync(handle.fileno())


def _write_cameras(scene_dir: Path, frames: Sequence[Frame], fmt: str, jpeg_quality: int) -> None:
    """Write every camera image (and depth map) of the frames, each file fsynced, then their directories."""
    (scene_dir / IMAGE_DIR).mkdir()
    cameras = [frame.cameras for frame in frames if frame.cameras is not None]  # every frame's (checked)
    with_depth = cameras[0].depth is not None
    if with_depth:
        (scene_dir / DEPTH_DIR).mkdir()
    for t, cams in enumerate(cameras):
        for v, image in enumerate(cams.images):
            _write_synced(scene_dir / IMAGE_DIR / f"{t:06d}_{v}.{fmt}", _encode_image(image, fmt, jpeg_quality))
        if cams.depth is not None:
            _write_synced(scene_dir / DEPTH_DIR / f"{t:06d}.npz", depth=cams.depth)
    _fsync_dir(scene_dir / IMAGE_DIR)
    if with_depth:
        _fsync_dir(scene_dir / DEPTH_DIR)


def _scene_meta(
    scene_id: str, frames: Sequence[Frame], arrays: dict[str, np.ndarray], fmt: str, generation: Mapping | None
) -> dict[str, Any]:
    cams = frames[0].cameras
    return {
        "version": STORE_VERSION,
        "scene_id": scene_id,
        "generation": None if generation is None else dict(generation),
        "num_frames": len(frames),
        "frame_index": [int(f.frame_index) for f in frames],
        "sources": [f.source for f in frames],
        "fields": {name: {"dtype": a.dtype.str, "shape": list(a.shape)} for name, a in arrays.items()},
        "frame_dtypes": _mixed_dtypes(frames),
        "cameras": None
        if cams is None
        else {
            "names": list(cams.names),
            "num": int(cams.images.shape[0]),
            "height": int(cams.images.shape[1]),
            "width": int(cams.images.shape[2]),
            "image_format": fmt,
            "depth": cams.depth is not None,
        },
    }


def _mixed_dtypes(frames: Sequence[Frame]) -> dict[str, list[str]]:
    """Per-frame dtypes of the array fields whose dtype varies within the scene (restored on read, so lossless)."""
    columns = {name: [getattr(f, name) for f in frames] for name in _FIXED}
    columns |= {name: [getattr(f, name) for f in frames] for fields in _GROUPS.values() for name in fields}
    if frames[0].cameras is not None:
        columns |= {key: [getattr(f.cameras, attr) for f in frames] for key, attr in _CAMERA_ARRAYS.items()}
    out = {}
    for name, values in columns.items():
        dtypes = [v.dtype.str for v in values]
        if len(set(dtypes)) > 1:
            out[name] = dtypes
    return out


def _ensure_dataset_meta(root: Path) -> None:
    """Create root/dataset.json with the version if it does not exist; never overwrite one (race-free via link)."""
    path = root / DATASET_META
    if path.exists():
        return
    fd, tmp = tempfile.mkstemp(prefix=".dataset.", suffix=".tmp", dir=root)
    try:
        with os.fdopen(fd, "w") as handle:
            json.dump({"version": STORE_VERSION}, handle, indent=2)
            handle.write("\n")
        with contextlib.suppress(FileExistsError):
            os.link(tmp, path)
    finally:
        os.unlink(tmp)


def write_scene(
    root: str | os.PathLike,
    scene_id: str,
    frames: Sequence[Frame],
    image_format: str = "jpg",
    jpeg_quality: int = 95,
    generation: Mapping | None = None,
) -> Path:
    """Validate `frames` (one scene, time order) and write them to root/<scene_id>/ atomically. Returns that path.

    The scene is written into a temporary directory under root, every file and directory in it fsynced, and renamed
    into place, then root is fsynced; an existing scene of the same id is replaced. Images are JPEG (`jpeg_quality`)
    or PNG (`image_format="png"`, lossless). `generation` (JSON-serialisable) is stored as scene.json's "generation":
    the parameters that produced the scene (the recorder's seed, cameras, ...; see read_scene_meta). Creates
    root/dataset.json with the version when it does not exist yet.
    """
    if image_format not in IMAGE_FORMATS:
        raise StoreError(f"image_format: expected one of {IMAGE_FORMATS}, got {image_format!r}")
    check_scene_id(scene_id)
    frames = list(frames)
    _validate_frames(scene_id, frames)
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    _ensure_dataset_meta(root)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{scene_id}-", dir=root))
    try:
        arrays = _pack_arrays(frames)
        _write_synced(tmp / FRAMES_FILE, **arrays)
        if frames[0].cameras is not None:
            _write_cameras(tmp, frames, image_format, jpeg_quality)
        io.write_json(_scene_meta(scene_id, frames, arrays, image_format, generation), tmp / SCENE_META)  # fsynced
        _fsync_dir(tmp)
        _replace_dir(tmp, root / scene_id)
        _fsync_dir(root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root / scene_id


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _replace_dir(src: Path, dst: Path) -> None:
    """Rename src to dst; an existing dst is first renamed aside (still atomic for readers), then removed."""
    old = None
    if dst.exists():
        old = Path(tempfile.mkdtemp(prefix=f".old-{dst.name}-", dir=dst.parent))
        os.rename(dst, old / dst.name)
    os.rename(src, dst)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


# --- metadata -----------------------------------------------------------------------------------------------------


def write_dataset_meta(root: str | os.PathLike, meta: dict) -> None:
    """Write root/dataset.json atomically: `meta` plus "version" (STORE_VERSION)."""
    if "version" in meta and meta["version"] != STORE_VERSION:
        raise StoreError(f"{DATASET_META}: version: expected {STORE_VERSION}, got {meta['version']!r}")
    Path(root).mkdir(parents=True, exist_ok=True)
    io.write_json({**meta, "version": STORE_VERSION}, Path(root) / DATASET_META)


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise StoreError(f"{path}: file not found")
    try:
        obj = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise StoreError(f"{path}: not readable JSON ({err})") from err
    if not isinstance(obj, dict):
        raise StoreError(f"{path}: expected a JSON object, got {type(obj).__name__}")
    if obj.get("version") != STORE_VERSION:
        raise StoreError(f"{path}: version: expected {STORE_VERSION}, got {obj.get('version')!r}")
    return obj


def read_dataset_meta(root: str | os.PathLike) -> dict:
    """Read root/dataset.json and check its version."""
    return _read_json(Path(root) / DATASET_META)


def scene_complete(root: str | os.PathLike, scene_id: str) -> bool:
    """True when root/<scene_id>/ was written completely (its scene.json exists; it is written last)."""
    return (Path(root) / scene_id / SCENE_META).is_file()


def list_scenes(root: str | os.PathLike) -> list[str]:
    """Ids of the complete scenes under root, sorted (temporary and half-written directories are skipped)."""
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if not p.name.startswith(".") and (p / SCENE_META).is_file())


def remove_stale_temporaries(root: str | os.PathLike, older_than_s: float = 3600.0) -> list[Path]:
    """Delete temporary scene directories (left by a killed writer) not modified for `older_than_s` seconds.

    The recorder and the nuScenes converter call this when they (re)start, before their own workers write anything.
    The age threshold keeps the directories that live writers still fill: another process recording into the same
    root at the same time (a scene takes seconds to write, far below the default hour). Returns the removed paths.
    """
    root = Path(root)
    if not root.is_dir():
        return []
    now = time.time()
    removed = []
    for path in root.iterdir():
        if path.is_dir() and path.name.startswith((".tmp-", ".old-")) and now - path.stat().st_mtime >= older_than_s:
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return sorted(removed)


# --- reading ------------------------------------------------------------------------------------------------------


class SceneArrays:
    """The validated contents of one scene's scene.json and frames.npz (no images)."""

    def __init__(self, scene_dir: Path) -> None:
        self.dir = scene_dir
        self.meta = read_scene_meta(scene_dir)
        self.num_frames = int(self.meta["num_frames"])
        path = scene_dir / FRAMES_FILE
        if not path.is_file():
            raise StoreError(f"{path}: file not found")
        try:
            with np.load(path, allow_pickle=False) as npz:
                self.arrays = {key: npz[key] for key in npz.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
            raise StoreError(f"{path}: not a readable npz ({err})") from err
        self._check(path)

    def _check(self, path: Path) -> None:
        t = self.num_frames
        expected = [*_SCALARS, *_FIXED, *(f"{g}__offsets" for g in _GROUPS)]
        expected += [name for fields in _GROUPS.values() for name in fields]
        if self.meta["cameras"] is not None:
            expected += list(_CAMERA_ARRAYS)
        for name in expected:
            if name not in self.arrays:
                raise StoreError(f"{path}: {name}: field missing")
        for name in (*_SCALARS, *_FIXED):
            if self.arrays[name].shape[:1] != (t,):
                raise StoreError(f"{path}: {name}: expected {t} frames, got shape {self.arrays[name].shape}")
        if self.arrays["frame_index"].tolist() != self.meta["frame_index"]:
            raise StoreError(f"{path}: frame_index: expected {self.meta['frame_index']} (from {SCENE_META})")
        bad = sorted(set(self.arrays["command"].tolist()) - {int(c) for c in Command})
        if bad:
            raise StoreError(f"{path}: command: expected values in {[int(c) for c in Command]}, got {bad}")
        for group, fields in _GROUPS.items():
            offsets = self.arrays[f"{group}__offsets"]
            if offsets.shape != (t + 1,) or offsets[0] != 0 or np.any(np.diff(offsets) < 0):
                raise StoreError(f"{path}: {group}__offsets: expected {t + 1} non-decreasing offsets from 0")
            for name in fields:
                if self.arrays[name].shape[0] != offsets[-1]:
                    raise StoreError(
                        f"{path}: {name}: expected {offsets[-1]} rows (from {group}__offsets), "
                        f"got {self.arrays[name].shape[0]}"
                    )
        for name in _CAMERA_ARRAYS if self.meta["cameras"] is not None else ():
            if self.arrays[name].shape[:2] != (t, self.meta["cameras"]["num"]):
                raise StoreError(f"{path}: {name}: expected ({t}, {self.meta['cameras']['num']}, ...)")

    def frame(self, t: int, cameras: bool) -> Frame:
        """The t-th stored frame (position within the scene), validated."""
        a = self.arrays
        fields: dict[str, Any] = {name: a[name][t].copy() for name in _FIXED}  # copies: callers may edit
        for group, group_fields in _GROUPS.items():
            start, stop = a[f"{group}__offsets"][t : t + 2]
            for name, axis in group_fields.items():
                fields[name] = np.moveaxis(a[name][start:stop], 0, axis).copy()  # back to the Frame's axis order
        for name, dtypes in self.meta.get("frame_dtypes", {}).items():
            if name in fields:
                fields[name] = fields[name].astype(np.dtype(dtypes[t]))
        frame = Frame(
            scene_id=self.meta["scene_id"],
            frame_index=int(a["frame_index"][t]),
            timestamp=float(a["timestamp"][t]),
            command=Command(int(a["command"][t])),
            source=self.meta["sources"][t],
            cameras=self._cameras(t) if cameras and self.meta["cameras"] is not None else None,
            **fields,
        )
        try:
            return frame.validate()
        except ValidationError as err:
            raise StoreError(f"{self.dir / FRAMES_FILE}: frame {t}: {err}") from err

    def _column(self, name: str, t: int) -> np.ndarray:
        """A copy of frame t's row of a stacked array, in that frame's original dtype."""
        dtypes = self.meta.get("frame_dtypes", {}).get(name)
        row = self.arrays[name][t]
        return row.astype(np.dtype(dtypes[t])) if dtypes else row.copy()

    def _cameras(self, t: int) -> CameraSet:
        cam = self.meta["cameras"]
        images = np.stack(
            [_read_image(self.dir / IMAGE_DIR / f"{t:06d}_{v}.{cam['image_format']}", cam) for v in range(cam["num"])]
        )  # (V, H, W, 3)
        depth = None
        if cam["depth"]:
            depth = _read_depth(self.dir / DEPTH_DIR / f"{t:06d}.npz", (cam["num"], cam["height"], cam["width"]))
        return CameraSet(
            images=images,
            intrinsics=self._column("camera_intrinsics", t),
            sensor2ego=self._column("camera_sensor2ego", t),
            names=tuple(cam["names"]),
            depth=depth,
        )


def _read_image(path: Path, cam: dict) -> np.ndarray:
    if not path.is_file():
        raise StoreError(f"{path}: image file not found")
    bgr = cv2.imdecode(np.frombuffer(path.read_bytes(), dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise StoreError(f"{path}: not a decodable {cam['image_format']} image")
    if bgr.shape != (cam["height"], cam["width"], 3):
        raise StoreError(f"{path}: expected an image of {cam['height']}x{cam['width']}, got {bgr.shape[:2]}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _read_depth(path: Path, shape: tuple[int, int, int]) -> np.ndarray:
    if not path.is_file():
        raise StoreError(f"{path}: depth file not found")
    try:
        with np.load(path, allow_pickle=False) as npz:
            depth = npz["depth"]
    except (OSError, ValueError, KeyError) as err:
        raise StoreError(f"{path}: depth: not a readable npz with a 'depth' array ({err})") from err
    if depth.shape != shape:
        raise StoreError(f"{path}: depth: expected shape {shape}, got {depth.shape}")
    return depth


def read_scene_meta(scene_dir: str | os.PathLike) -> dict:
    """Read and check root/<scene_id>/scene.json (version, frame count, camera description).

    "generation" is the object given to write_scene (the parameters that produced the scene), or null / absent (a
    scene written without it, or by an older gamead).
    """
    path = Path(scene_dir) / SCENE_META
    meta = _read_json(path)
    for key, kind in (("scene_id", str), ("num_frames", int), ("frame_index", list), ("sources", list)):
        if not isinstance(meta.get(key), kind):
            raise StoreError(f"{path}: {key}: expected a {kind.__name__}, got {meta.get(key)!r}")
    n = meta["num_frames"]
    if n < 1 or len(meta["frame_index"]) != n or len(meta["sources"]) != n:
        raise StoreError(f"{path}: num_frames: expected >= 1 and matching frame_index and sources, got {n}")
    for name, dtypes in meta.get("frame_dtypes", {}).items():
        if not isinstance(dtypes, list) or len(dtypes) != n:
            raise StoreError(f"{path}: frame_dtypes.{name}: expected {n} dtype strings")
        try:
            [np.dtype(d) for d in dtypes]
        except TypeError as err:
            raise StoreError(f"{path}: frame_dtypes.{name}: not a numpy dtype ({err})") from err
    if not isinstance(meta.get("generation"), dict | None):
        raise StoreError(f"{path}: generation: expected an object or null, got {meta['generation']!r}")
    cam = meta.get("cameras", "missing")
    if cam == "missing":
        raise StoreError(f"{path}: cameras: field missing (null when the scene has no cameras)")
    if cam is not None:
        for key in ("names", "num", "height", "width", "image_format", "depth"):
            if key not in cam:
                raise StoreError(f"{path}: cameras.{key}: field missing")
        if cam["image_format"] not in IMAGE_FORMATS:
            raise StoreError(
                f"{path}: cameras.image_format: expected one of {IMAGE_FORMATS}, got {cam['image_format']!r}"
            )
    return meta


def load_scene(root: Path, scene_id: str) -> SceneArrays:
    check_scene_id(scene_id)
    scene_dir = root / scene_id
    if not scene_complete(root, scene_id):
        raise StoreError(f"{scene_dir}: not a complete scene (no {SCENE_META})")
    arrays = SceneArrays(scene_dir)
    if arrays.meta["scene_id"] != scene_id:
        raise StoreError(f"{scene_dir / SCENE_META}: scene_id: expected {scene_id!r}, got {arrays.meta['scene_id']!r}")
    return arrays


def read_scene(root: str | os.PathLike, scene_id: str, cameras: bool = True) -> list[Frame]:
    """Read every frame of root/<scene_id>/ in time order, validated; `cameras=False` skips the images."""
    scene = load_scene(Path(root), scene_id)
    return [scene.frame(t, cameras) for t in range(scene.num_frames)]
