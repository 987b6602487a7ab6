"""K-means anchors for the detection, map, motion and planning queries, as SparseDrive seeds them.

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
from collections.abc import Iterable
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from tqdm import tqdm

from gamead import io
from gamead.geometry import resample_polyline, to_frame
from gamead.types import AGENT_CLASSES, KEYFRAME_DT, MAP_POINTS, MOTION_STEPS, PLAN_STEPS, BoxIndex, Command, Frame

DETECTION_RANGE = 55.0
"""Box centres farther than this (metres, in x-y) from the ego are left out of the detection anchors."""
PP_SAMPLES_PER_CLUSTER = 20
"""k-means++ seeds on at most this many samples per cluster (a random subset); Lloyd's uses all samples."""
MAP_HALF_X = 30.0
"""Half the map patch along x (SparseDrive's 60 m longitudinal patch), for the default map anchors."""
MAP_HALF_Y = 15.0
"""Half the map patch along y (30 m lateral)."""
DUPLICATE_NOISE = 1e-3
"""Standard deviation (in the data's units) of the noise on duplicated centres when samples are fewer than clusters."""


class TrajectoryAnchors(Protocol):
    """What a planner is built from: the motion and planning anchor trajectories. An `Anchors` record is one (and
    also carries the perception's detection centres and map polylines); so are the arrays a checkpoint holds."""

    @property
    def motion(self) -> np.ndarray: ...

    @property
    def planning(self) -> np.ndarray: ...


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


def _nearest(x: torch.Tensor, c: torch.Tensor, chunk: int = 8192) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest centre of each sample: (squared distance (S,), index (S,)); x (S, D), c (K, D), chunked over S.

    Uses |x - c|^2 = |x|^2 - 2 x.c + |c|^2 with one fused addmm per chunk; |x|^2 does not change the argmin.
    """
    c2 = (c * c).sum(-1)  # (K,)
    dists, idx = [], []
    for start in range(0, x.shape[0], chunk):
        xs = x[start : start + chunk]
        m, i = torch.addmm(c2, xs, c.T, alpha=-2.0).min(-1)  # (S, K) -> (S,)
        dists.append((m + (xs * xs).sum(-1)).clamp_min(0))
        idx.append(i)
    return torch.cat(dists), torch.cat(idx)


def _kmeans_pp(x: torch.Tensor, k: int, gen: torch.Generator) -> torch.Tensor:
    """k-means++ seeding: each next centre drawn with probability proportional to squared distance. (K, D)."""
    s = x.shape[0]
    cols = x.T.contiguous()  # (D, S): one contiguous row per coordinate keeps the per-centre update cheap
    chosen = [int(torch.randint(s, (1,), generator=gen))]
    best = ((cols - cols[:, chosen[0], None]) ** 2).sum(0)  # (S,)
    for _ in range(1, k):
        total = best.sum()
        if total <= 0:  # every sample already sits on a centre (many duplicates): pick uniformly
            i = int(torch.randint(s, (1,), generator=gen))
        else:
            i = int(torch.multinomial(best / total, 1, generator=gen))
        chosen.append(i)
        torch.minimum(best, ((cols - cols[:, i, None]) ** 2).sum(0), out=best)
    return x[chosen].clone()  # (K, D)


def kmeans(
    samples: np.ndarray,
    k: int,
    seed: int = 0,
    iterations: int = 50,
    tol: float = 1e-5,
    name: str = "samples",
    progress: bool = False,
) -> np.ndarray:
    """Cluster samples (S, D) into k centres (k, D) with seeded k-means++ and Lloyd's iterations.

    Distances are computed in float32, centre means in float64. Stops when the assignment no longer changes or no
    centre moves more than `tol` times the samples' standard deviation. Empty clusters are re-seeded at the samples
    farthest from their centre. With S < k all samples are kept and the remaining k - S centres are duplicates plus
    noise of DUPLICATE_NOISE (a warning says so). S = 0 is an error.
    """
    x64 = np.asarray(samples, dtype=np.float64)
    if x64.ndim != 2:
        raise ValueError(f"kmeans({name}): expected samples of shape (S, D), got {tuple(x64.shape)}")
    if k < 1:
        raise ValueError(f"kmeans({name}): expected k >= 1, got {k}")
    s = x64.shape[0]
    if s == 0:
        raise ValueError(f"kmeans({name}): no samples to cluster")
    gen = torch.Generator().manual_seed(seed)
    if s < k:
        warnings.warn(
            f"kmeans({name}): {s} samples for {k} clusters; keeping every sample and duplicating with noise",
            stacklevel=2,
        )
        extra = x64[torch.randint(s, (k - s,), generator=gen).numpy()]
        noise = DUPLICATE_NOISE * torch.randn(extra.shape, generator=gen, dtype=torch.float64).numpy()
        return np.concatenate([x64, extra + noise])
    x = torch.as_tensor(x64, dtype=torch.float32)
    # Seed on a subset (k-means++ costs k passes over the samples); Lloyd's then runs on every sample.
    pp_set = x if s <= PP_SAMPLES_PER_CLUSTER * k else x[torch.randperm(s, generator=gen)[: PP_SAMPLES_PER_CLUSTER * k]]
    centres = _kmeans_pp(pp_set, k, gen).double()
    steps = tqdm(range(iterations), desc=f"k-means {name}", unit="it", leave=False, disable=not progress)
    return _lloyd(torch.as_tensor(x64), x, centres, steps, tol * (float(x.std()) if s > 1 else 1.0)).numpy()


def _lloyd(x64: torch.Tensor, x: torch.Tensor, centres: torch.Tensor, steps: Iterable, tol: float) -> torch.Tensor:
    """Lloyd's iterations: distances in float32 (x), centre means in float64 (x64). Returns centres (K, D) float64."""
    k = centres.shape[0]
    assign = None
    for _ in steps:
        dist, new_assign = _nearest(x, centres.float())
        if assign is not None and torch.equal(assign, new_assign):
            break
        assign = new_assign
        counts = torch.bincount(assign, minlength=k)  # (K,)
        sums = torch.zeros_like(centres).index_add_(0, assign, x64)  # (K, D)
        new = torch.where(counts[:, None] > 0, sums / counts.clamp_min(1)[:, None], centres)
        empty = torch.nonzero(counts == 0).flatten()
        if empty.numel():  # re-seed empty clusters at the samples farthest from their centres
            new[empty] = x64[torch.argsort(dist, descending=True)[: empty.numel()]]
        shift = float((new - centres).norm(dim=-1).max())
        centres = new
        if shift <= tol and not empty.numel():
            break
    return centres


# --- samples from frames ------------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Samples:
    """Anchor training samples gathered from frames, as lists of arrays to concatenate."""

    detection: list[np.ndarray] = dataclasses.field(default_factory=list)
    map: list[np.ndarray] = dataclasses.field(default_factory=list)
    motion: list[list[np.ndarray]] = dataclasses.field(default_factory=lambda: [[] for _ in AGENT_CLASSES])
    planning: list[list[np.ndarray]] = dataclasses.field(default_factory=lambda: [[] for _ in Command])

    def add(self, frame: Frame) -> None:
        """Collect one frame's box centres, polylines, agent-frame futures and (fully valid) ego future."""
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


@dataclasses.dataclass(frozen=True)
class _Clusterer:
    """k-means settings shared by every anchor group.

    Attributes:
        seed: seeds the subsampling and k-means.
        max_samples: each k-means runs on at most this many samples (a seeded random subset).
        progress: show a tqdm bar per k-means.
    """

    seed: int
    max_samples: int
    progress: bool

    def __call__(self, x: np.ndarray, k: int, name: str) -> np.ndarray:
        """k-means of samples (S, ...) flattened to vectors; returns (k, ...)."""
        if x.shape[0] > self.max_samples:
            rng = np.random.default_rng(self.seed)
            x = x[np.sort(rng.choice(x.shape[0], self.max_samples, replace=False))]
        flat = x.reshape(x.shape[0], -1)  # (S, D)
        centres = kmeans(flat, k, seed=self.seed, name=name, progress=self.progress)
        return centres.reshape(k, *x.shape[1:])  # (k, ...)


def compute_anchors(
    root: str | os.PathLike,
    num_detection: int = 900,
    num_map: int = 100,
    num_motion: int = 6,
    num_planning: int = 6,
    seed: int = 0,
    max_frames: int | None = None,
    max_samples: int = 100_000,
    min_class_samples: int | None = None,
    progress: bool = True,
) -> Anchors:
    """K-means anchors from the store at `root` (see the module docstring).

    `max_frames` takes that many frames evenly spread over the dataset; `max_samples` caps each k-means (a seeded
    random subset). Motion classes with fewer than `min_class_samples` (default: 10 * num_motion) fully valid futures
    use the all-class clusters; a group with no samples at all falls back to `default_anchors` (with a warning).
    """
    from gamead.data.loader import FrameDataset

    dataset = FrameDataset(root, cameras=False)
    if len(dataset) == 0:
        raise ValueError(f"compute_anchors: {root}: no complete scenes")
    picks = range(len(dataset))
    if max_frames is not None and max_frames < len(dataset):
        picks = np.unique(np.linspace(0, len(dataset) - 1, max(1, max_frames)).round().astype(int)).tolist()
    samples = _Samples()
    for i in tqdm(picks, desc="anchors: reading frames", unit="frame", disable=not progress):
        samples.add(dataset[i])
    cluster = _Clusterer(seed, max_samples, progress)
    fallback = default_anchors(num_detection, num_map, num_motion, num_planning)
    min_class = 10 * num_motion if min_class_samples is None else min_class_samples
    return Anchors(
        detection=_group(cluster, _cat(samples.detection, (3,)), num_detection, "detection", fallback.detection),
        map=_group(cluster, _cat(samples.map, (MAP_POINTS, 2)), num_map, "map", fallback.map),
        motion=_motion_anchors(cluster, samples, num_motion, min_class, fallback.motion),
        planning=np.stack(
            [
                _group(
                    cluster, _cat(p, (PLAN_STEPS, 2)), num_planning, f"planning {Command(c).name}", fallback.planning[c]
                )
                for c, p in enumerate(samples.planning)
            ]
        ),  # (commands, P, T, 2)
    ).validate()


def _group(cluster: _Clusterer, x: np.ndarray, k: int, name: str, fallback: np.ndarray) -> np.ndarray:
    """Cluster one anchor group, or warn and return `fallback` when it has no samples."""
    if len(x):
        return cluster(x, k, name)
    warnings.warn(f"compute_anchors: no samples for the {name} anchors; using default_anchors()", stacklevel=3)
    return fallback


def _motion_anchors(cluster: _Clusterer, samples: _Samples, k: int, min_class: int, fallback: np.ndarray) -> np.ndarray:
    """Per-class motion clusters (classes, A, T, 2); rare classes share the all-class clusters, no data: defaults."""
    per_class = [_cat(m, (MOTION_STEPS, 2)) for m in samples.motion]
    everything = np.concatenate(per_class)
    if not len(everything):
        return _group(cluster, everything, k, "motion", fallback)
    shared = cluster(everything, k, "motion all classes")
    return np.stack(
        [
            cluster(x, k, f"motion {AGENT_CLASSES[c]}") if len(x) >= min_class else shared
            for c, x in enumerate(per_class)
        ]
    )  # (classes, A, T, 2)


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
    """Deterministic anchors without data.

    A sunflower disc of detection points within 55 m at z = 0.8 m; straight map segments tiling the 60 x 30 m map
    patch; per-class motion arcs (standing, slow to fast straight, left and right turns); per-command planning arcs at
    several speeds (turns sweep 90 degrees over 3 s, well past the 2 m command threshold).
    """
    k = np.arange(num_detection) + 0.5
    radius = DETECTION_RANGE * np.sqrt(k / num_detection)
    angle = k * math.pi * (3 - math.sqrt(5))  # golden angle
    detection = np.stack([radius * np.cos(angle), radius * np.sin(angle), np.full_like(k, 0.8)], axis=-1)

    cols = math.ceil(math.sqrt(num_map))
    rows = math.ceil(num_map / cols)
    centres = [
        (MAP_HALF_X * (2 * (i % cols + 0.5) / cols - 1), MAP_HALF_Y * (2 * (i // cols + 0.5) / rows - 1))
        for i in range(num_map)
    ]
    along = np.linspace(-MAP_HALF_X / cols, MAP_HALF_X / cols, MAP_POINTS)  # each segment spans its grid cell
    map_anchors = np.array([[(cx + a, cy) for a in along] for cx, cy in centres]).reshape(
        num_map, MAP_POINTS, 2
    )  # (K, L, 2)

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
