"""K-means anchors for the detection, map, motion and planning queries (REFERENCE section 1, "K-means anchors").

Anchors only seed the queries (the heads predict offsets from them). From a store:

- detection: k-means of GT box centres x, y, z within 55 m of the ego (canonical ego frame), (Q, 3);
- map: k-means of map polylines, each resampled to MAP_POINTS points and clustered as one 2 * MAP_POINTS vector;
- motion: per agent class, k-means of fully valid 12-step futures in the agent's own frame (origin at its centre,
  x along its heading); a class with fewer samples than `min_class_samples` uses the all-class clusters;
- planning: per Command, k-means of fully valid 6-step GT ego futures (ego frame).

K-means is Lloyd's algorithm with k-means++ seeding, vectorised in torch, seeded. With fewer samples than clusters
every sample is kept and the rest are duplicates with tiny noise (and a warning). `default_anchors()` is a
deterministic, data-free fallback: a disc of detection points, straight map segments, and arcs at several speeds.
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
from pathlib import Path

import numpy as np
import torch

from gamead import io
from gamead.geometry import resample_polyline, to_frame
from gamead.types import AGENT_CLASSES, KEYFRAME_DT, MAP_POINTS, MOTION_STEPS, PLAN_STEPS, BoxIndex, Command

DETECTION_RANGE = 55.0
"""Box centres farther than this (metres, in x-y) from the ego are left out of the detection anchors."""
DUPLICATE_NOISE = 1e-3
"""Standard deviation (in the data's units) of the noise on duplicated centres when samples are fewer than clusters."""


@dataclasses.dataclass
class Anchors:
    """Query anchors, all in metres.

    Attributes:
        detection: (Q, 3) box centres x, y, z in the canonical ego frame.
        map: (K, MAP_POINTS, 2) polylines in the ego frame.
        motion: (len(AGENT_CLASSES), A, MOTION_STEPS, 2) per class, future positions in the agent's own frame.
        planning: (len(Command), P, PLAN_STEPS, 2) per Command (RIGHT, LEFT, STRAIGHT), ego positions, ego frame.
    """

    detection: np.ndarray
    map: np.ndarray
    motion: np.ndarray
    planning: np.ndarray

    def validate(self, where: str = "anchors") -> Anchors:
        """Check shapes, dtypes and finiteness; raise ValueError naming `where` and the field. Returns self."""
        expected = {
            "detection": (None, 3),
            "map": (None, MAP_POINTS, 2),
            "motion": (len(AGENT_CLASSES), None, MOTION_STEPS, 2),
            "planning": (len(Command), None, PLAN_STEPS, 2),
        }
        for name, shape in expected.items():
            value = getattr(self, name)
            if not isinstance(value, np.ndarray) or value.dtype.kind != "f":
                raise ValueError(f"{where}: {name}: expected a float numpy array, got {type(value).__name__}")
            if value.ndim != len(shape) or any(s is not None and s != v for s, v in zip(shape, value.shape)):
                shape_text = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
                raise ValueError(f"{where}: {name}: expected shape {shape_text}, got {tuple(value.shape)}")
            if value.shape[0] == 0 or (value.ndim == 4 and value.shape[1] == 0):
                raise ValueError(f"{where}: {name}: expected at least one anchor, got shape {tuple(value.shape)}")
            if not np.isfinite(value).all():
                raise ValueError(f"{where}: {name}: contains NaN or infinite values")
        return self


# --- k-means ------------------------------------------------------------------------------------------------------


def _sq_dist(x: torch.Tensor, c: torch.Tensor, chunk: int = 16384) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest centre of each sample: (min squared distance (S,), index (S,)); x (S, D), c (K, D), chunked over S."""
    c2 = (c * c).sum(-1)  # (K,)
    dists, idx = [], []
    for start in range(0, x.shape[0], chunk):
        xs = x[start : start + chunk]
        d = (xs * xs).sum(-1, keepdim=True) - 2 * xs @ c.T + c2  # (S, K)
        m, i = d.min(-1)
        dists.append(m.clamp_min(0))
        idx.append(i)
    return torch.cat(dists), torch.cat(idx)


def _kmeans_pp(x: torch.Tensor, k: int, gen: torch.Generator) -> torch.Tensor:
    """k-means++ seeding: each next centre drawn with probability proportional to squared distance. (K, D)."""
    s = x.shape[0]
    centres = [x[torch.randint(s, (1,), generator=gen)][0]]
    best = ((x - centres[0]) ** 2).sum(-1)  # (S,)
    for _ in range(1, k):
        total = best.sum()
        if total <= 0:  # every sample already sits on a centre (many duplicates): pick uniformly
            i = torch.randint(s, (1,), generator=gen)
        else:
            i = torch.multinomial(best / total, 1, generator=gen)
        centres.append(x[i][0])
        best = torch.minimum(best, ((x - centres[-1]) ** 2).sum(-1))
    return torch.stack(centres)  # (K, D)


def kmeans(
    samples: np.ndarray, k: int, seed: int = 0, iterations: int = 100, tol: float = 1e-6, name: str = "samples"
) -> np.ndarray:
    """Cluster samples (S, D) into k centres (k, D) with seeded k-means++ and Lloyd's iterations.

    Empty clusters are re-seeded at the samples farthest from their centre. With S < k all samples are kept and the
    remaining k - S centres are duplicates plus noise of DUPLICATE_NOISE (a warning says so). S = 0 is an error.
    """
    x = torch.as_tensor(np.asarray(samples, dtype=np.float64))
    if x.ndim != 2:
        raise ValueError(f"kmeans({name}): expected samples of shape (S, D), got {tuple(x.shape)}")
    if k < 1:
        raise ValueError(f"kmeans({name}): expected k >= 1, got {k}")
    if x.shape[0] == 0:
        raise ValueError(f"kmeans({name}): no samples to cluster")
    gen = torch.Generator().manual_seed(seed)
    s = x.shape[0]
    if s < k:
        warnings.warn(
            f"kmeans({name}): {s} samples for {k} clusters; keeping every sample and duplicating with noise",
            stacklevel=2,
        )
        extra = x[torch.randint(s, (k - s,), generator=gen)]
        noise = DUPLICATE_NOISE * torch.randn(extra.shape, generator=gen, dtype=x.dtype)
        return torch.cat([x, extra + noise]).numpy()
    centres = _kmeans_pp(x, k, gen)
    for _ in range(iterations):
        dist, assign = _sq_dist(x, centres)
        counts = torch.bincount(assign, minlength=k)  # (K,)
        sums = torch.zeros_like(centres).index_add_(0, assign, x)  # (K, D)
        new = torch.where(counts[:, None] > 0, sums / counts.clamp_min(1)[:, None], centres)
        empty = torch.nonzero(counts == 0).flatten()
        if empty.numel():
            far = torch.argsort(dist, descending=True)[: empty.numel()]
            new[empty] = x[far]
        shift = (new - centres).norm(dim=-1).max()
        centres = new
        if shift <= tol and not empty.numel():
            break
    return centres.numpy()


# --- samples from frames ------------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Samples:
    """Anchor training samples gathered from frames, as lists of arrays to concatenate."""

    detection: list[np.ndarray] = dataclasses.field(default_factory=list)
    map: list[np.ndarray] = dataclasses.field(default_factory=list)
    motion: list[list[np.ndarray]] = dataclasses.field(default_factory=lambda: [[] for _ in AGENT_CLASSES])
    planning: list[list[np.ndarray]] = dataclasses.field(default_factory=lambda: [[] for _ in Command])

    def add(self, frame) -> None:
        boxes = frame.agent_boxes
        centres = boxes[:, : BoxIndex.Z + 1]  # (N, 3)
        near = np.hypot(centres[:, 0], centres[:, 1]) < DETECTION_RANGE
        self.detection.append(centres[near])
        if frame.num_map:
            self.map.append(np.stack([resample_polyline(p, MAP_POINTS) for p in frame.map_polylines]))
        full = frame.agent_future_mask.all(axis=1)  # (N,)
        if full.any():
            pose = boxes[full][:, [BoxIndex.X, BoxIndex.Y, BoxIndex.YAW]]  # (M, 3)
            local = to_frame(frame.agent_future[full], pose[:, None, :])  # (M, T, 2)
            for cls, traj in zip(frame.agent_class[full], local):
                self.motion[int(cls)].append(traj[None])
        if frame.ego_future_mask.all():
            self.planning[int(frame.command)].append(frame.ego_future[None])


def _cat(arrays: list[np.ndarray], tail: tuple[int, ...]) -> np.ndarray:
    return np.concatenate(arrays) if arrays else np.zeros((0, *tail))


def _subsample(x: np.ndarray, max_samples: int, rng: np.random.Generator) -> np.ndarray:
    if x.shape[0] <= max_samples:
        return x
    return x[np.sort(rng.choice(x.shape[0], max_samples, replace=False))]


def _cluster(x: np.ndarray, k: int, seed: int, max_samples: int, name: str) -> np.ndarray:
    """k-means of samples (S, ...) flattened to vectors; returns (k, ...)."""
    x = _subsample(x, max_samples, np.random.default_rng(seed))
    flat = x.reshape(x.shape[0], -1)  # (S, D)
    return kmeans(flat, k, seed=seed, name=name).reshape(k, *x.shape[1:])  # (k, ...)


def compute_anchors(
    root: str | os.PathLike,
    num_detection: int = 900,
    num_map: int = 100,
    num_motion: int = 6,
    num_planning: int = 6,
    seed: int = 0,
    max_frames: int | None = None,
    max_samples: int = 200_000,
    min_class_samples: int | None = None,
    progress: bool = True,
) -> Anchors:
    """K-means anchors from the store at `root` (see the module docstring).

    `max_frames` takes that many frames evenly spread over the dataset; `max_samples` caps each k-means (a seeded
    random subset). Motion classes with fewer than `min_class_samples` (default: 10 * num_motion) fully valid futures
    use the all-class clusters; a group with no samples at all falls back to `default_anchors` (with a warning).
    """
    from tqdm import tqdm

    from gamead.data.store import FrameDataset

    dataset = FrameDataset(root, cameras=False)
    if len(dataset) == 0:
        raise ValueError(f"compute_anchors: {root}: no complete scenes")
    picks = range(len(dataset))
    if max_frames is not None and max_frames < len(dataset):
        picks = np.unique(np.linspace(0, len(dataset) - 1, max(1, max_frames)).round().astype(int)).tolist()
    samples = _Samples()
    for i in tqdm(picks, desc="anchors: reading frames", unit="frame", disable=not progress):
        samples.add(dataset[i])
    return _anchors_from_samples(
        samples,
        num_detection,
        num_map,
        num_motion,
        num_planning,
        seed,
        max_samples,
        10 * num_motion if min_class_samples is None else min_class_samples,
    )


def _anchors_from_samples(
    samples: _Samples, nd: int, nm: int, na: int, np_: int, seed: int, max_samples: int, min_class: int
) -> Anchors:
    fallback = default_anchors(nd, nm, na, np_)
    det = _cat(samples.detection, (3,))
    polylines = _cat(samples.map, (MAP_POINTS, 2))
    detection = _cluster(det, nd, seed, max_samples, "detection") if len(det) else _fallback("detection", fallback)
    map_anchors = _cluster(polylines, nm, seed, max_samples, "map") if len(polylines) else _fallback("map", fallback)

    motion = _motion_anchors(samples, na, seed, max_samples, min_class, fallback)
    planning = np.stack(
        [
            _cluster(_cat(p, (PLAN_STEPS, 2)), np_, seed, max_samples, f"planning ({Command(c).name})")
            if p
            else _fallback(f"planning ({Command(c).name})", fallback)[c]
            for c, p in enumerate(samples.planning)
        ]
    )  # (commands, P, T, 2)
    return Anchors(detection=detection, map=map_anchors, motion=motion, planning=planning).validate()


def _motion_anchors(
    samples: _Samples, na: int, seed: int, max_samples: int, min_class: int, fallback: Anchors
) -> np.ndarray:
    """Per-class motion clusters (classes, A, T, 2); rare classes share the all-class clusters, no data: defaults."""
    per_class = [_cat(m, (MOTION_STEPS, 2)) for m in samples.motion]
    everything = np.concatenate(per_class)
    if not len(everything):
        return _fallback("motion", fallback)
    shared = _cluster(everything, na, seed, max_samples, "motion (all classes)")
    return np.stack(
        [
            _cluster(x, na, seed, max_samples, f"motion ({AGENT_CLASSES[c]})") if len(x) >= min_class else shared
            for c, x in enumerate(per_class)
        ]
    )  # (classes, A, T, 2)


def _fallback(name: str, fallback: Anchors) -> np.ndarray:
    warnings.warn(f"compute_anchors: no samples for the {name} anchors; using default_anchors()", stacklevel=3)
    field = name.split(" ")[0]
    return getattr(fallback, field)


# --- data-free defaults -------------------------------------------------------------------------------------------


def _arc(speed: float, yaw_rate: float, steps: int, dt: float = KEYFRAME_DT) -> np.ndarray:
    """Positions (steps, 2) of a constant speed and yaw-rate drive from the origin along +x, at dt, 2 dt, ..."""
    t = dt * np.arange(1, steps + 1)
    if abs(yaw_rate) < 1e-9:
        return np.stack([speed * t, np.zeros_like(t)], axis=-1)
    r = speed / yaw_rate
    return np.stack([r * np.sin(yaw_rate * t), r * (1 - np.cos(yaw_rate * t))], axis=-1)


_CLASS_SPEED = {"pedestrian": 1.4, "bicycle": 4.0, "barrier": 0.2, "traffic_cone": 0.2, "trailer": 6.0}
"""Typical speeds in m/s for the default motion anchors; classes not listed use 8 m/s."""


def default_anchors(
    num_detection: int = 900, num_map: int = 100, num_motion: int = 6, num_planning: int = 6
) -> Anchors:
    """Deterministic anchors without data: a sunflower disc of detection points within 55 m at z = 0.8 m, straight
    20 m map segments on a grid, per-class motion arcs (standing, slow to fast straight, left and right turns) and
    per-command planning arcs at several speeds (turns sweep 90 degrees over 3 s, well past the 2 m command threshold).
    """
    k = np.arange(num_detection) + 0.5
    radius = DETECTION_RANGE * np.sqrt(k / num_detection)
    angle = k * math.pi * (3 - math.sqrt(5))  # golden angle
    detection = np.stack([radius * np.cos(angle), radius * np.sin(angle), np.full_like(k, 0.8)], axis=-1)

    cols = math.ceil(math.sqrt(num_map))
    centres = [
        (-30 + 60 * (i % cols + 0.5) / cols, -15 + 30 * (i // cols + 0.5) / math.ceil(num_map / cols))
        for i in range(num_map)
    ]
    along = np.linspace(-10.0, 10.0, MAP_POINTS)
    map_anchors = np.array([[(cx + a, cy) for a in along] for cx, cy in centres]).reshape(num_map, MAP_POINTS, 2)

    motion = np.stack([_mode_fan(_CLASS_SPEED.get(name, 8.0), num_motion, MOTION_STEPS) for name in AGENT_CLASSES])
    turn_rate = (math.pi / 2) / (PLAN_STEPS * KEYFRAME_DT)  # 90 degrees over the plan horizon
    speeds = np.linspace(2.0, 12.0, num_planning)
    planning = np.stack(
        [
            np.stack([_arc(v, -turn_rate, PLAN_STEPS) for v in speeds]),  # Command.RIGHT
            np.stack([_arc(v, turn_rate, PLAN_STEPS) for v in speeds]),  # Command.LEFT
            np.stack([_arc(v, 0.0, PLAN_STEPS) for v in speeds]),  # Command.STRAIGHT
        ]
    )  # (commands, P, T, 2)
    return Anchors(detection=detection, map=map_anchors, motion=motion, planning=planning).validate()


def _mode_fan(speed: float, num: int, steps: int) -> np.ndarray:
    """`num` agent-frame modes (num, steps, 2): standing, straight at 0.5/1/1.5 x speed, then left/right turns."""
    base = [(0.0, 0.0), (0.5, 0.0), (1.0, 0.0), (1.5, 0.0), (1.0, 0.15), (1.0, -0.15)]
    extra = [(1.0 + 0.25 * i, 0.3 * (-1) ** i) for i in range(max(0, num - len(base)))]
    return np.stack([_arc(f * speed, w, steps) for f, w in (base + extra)[:num]])


# --- files --------------------------------------------------------------------------------------------------------


def save_anchors(anchors: Anchors, path: str | os.PathLike) -> None:
    """Write anchors to an .npz atomically (validated first)."""
    anchors.validate()
    io.write_npz(path, **{f.name: getattr(anchors, f.name) for f in dataclasses.fields(Anchors)})


def load_anchors(path: str | os.PathLike) -> Anchors:
    """Read anchors from an .npz written by save_anchors; shapes are validated, errors name the file and field."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: anchors file not found")
    with np.load(path, allow_pickle=False) as npz:
        missing = [f.name for f in dataclasses.fields(Anchors) if f.name not in npz.files]
        if missing:
            raise ValueError(
                f"{path}: {missing[0]}: field missing (expected {[f.name for f in dataclasses.fields(Anchors)]})"
            )
        arrays = {f.name: npz[f.name] for f in dataclasses.fields(Anchors)}
    return Anchors(**arrays).validate(str(path))
