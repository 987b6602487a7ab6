"""Open-loop planning metrics: L2, collision, Planning Risk Exposure (PRE) and temporal consistency (TPC).

Conventions follow what the papers report (docs/metrics.md) and the GameAD paper's PRE equations:

- L2 at step t: distance between predicted and GT waypoint.
- Collision (SparseDrive): an ego box 4.084 m x 1.85 m whose centre sits 0.5 m ahead of the waypoint along the
  heading; heading from central differences of the trajectory with the origin prepended (last step: backward
  difference); when the first and the last waypoint are less than 0.5 m apart (the origin not counted, not the path
  length: SparseDrive's get_yaw) the heading is straight ahead at every step. A step collides when that box
  intersects any GT box of that future step (touching counts). A step where the GT trajectory itself collides is not
  counted for the prediction.
- PRE (paper, "Evaluation Metrics"): Phi(t) = max_k exp(-TTC_kt / tau) exp(-d_kt / sigma), PRE = mean of Phi; d is the
  distance from the ego waypoint to the box centre, ego velocity the finite difference of the plan (origin prepended)
  over 0.5 s, agent velocity as given. Same kernel as MRSA's risk matrix (geometry.pairwise_risk).
- TPC "legacy" (MomAD's code): the previous evaluated sample's plan, index by index, zeros before the first sample, no
  reset at scene changes. TPC "aligned": the previous plan of the same scene moved into the current ego frame with the
  global ego poses and shifted by the timestamp gap in 0.5 s steps (its step t+k meets the current step t).

Two ways to fill the 1s/2s/3s columns (steps 2/4/6 at 0.5 s):
- "cumulative" (SparseDrive/VAD/ST-P3, default): only samples whose GT steps are all valid; column t is the mean over
  steps 1..t.
- "at-step" (UniAD): column t is the value at step t, over the samples whose GT step t is valid.
"avg" is the mean of the three columns. Collision, PRE and GT collision are in %, L2 and TPC in metres.
"""

from __future__ import annotations

import dataclasses
import math
import time
import zipfile
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from gamead import geometry
from gamead.io import write_json as _write_json
from gamead.types import EGO_LENGTH, EGO_WIDTH, KEYFRAME_DT

Convention = Literal["cumulative", "at-step"]
CONVENTIONS: tuple[str, ...] = ("cumulative", "at-step")
COLUMNS: tuple[str, ...] = ("1s", "2s", "3s")
METRICS: tuple[str, ...] = ("L2", "col", "PRE", "TPC", "TPC_aligned", "gt_col")
_PERCENT = {"col", "PRE", "gt_col"}


@dataclasses.dataclass(frozen=True)
class PlanningMetricParams:
    """Parameters of the planning metrics; printed and stored with every result.

    Attributes:
        tau: PRE TTC decay in seconds (the paper leaves it open; default 2.0).
        sigma: PRE distance decay in metres (default 5.0).
        eps: added to the closing speed in the TTC denominator (paper 1e-3).
        ttc_max: TTC cap in seconds (paper 8.0).
        dt: seconds between plan steps.
        ego_length: ego box length in metres for collision (SparseDrive 4.084).
        ego_width: ego box width in metres for collision (SparseDrive 1.85).
        ego_forward_offset: the ego box centre sits this far ahead of the waypoint along the heading (0.5 m).
        static_motion: a trajectory whose first and last waypoints are closer than this (metres) heads straight
            ahead at every step (SparseDrive's get_yaw: norm(traj[-1] - traj[0]) < 0.5).
    """

    tau: float = geometry.RISK_TAU
    sigma: float = geometry.RISK_SIGMA
    eps: float = geometry.TTC_EPS
    ttc_max: float = geometry.TTC_MAX
    dt: float = KEYFRAME_DT
    ego_length: float = EGO_LENGTH
    ego_width: float = EGO_WIDTH
    ego_forward_offset: float = 0.5
    static_motion: float = geometry.STATIC_MOTION

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"{field.name}: expected a finite number, got {value!r}")
        for name in ("tau", "sigma", "eps", "ttc_max", "dt", "ego_length", "ego_width"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}: expected a number > 0, got {getattr(self, name)!r}")
        if self.static_motion < 0:
            raise ValueError(f"static_motion: expected a number >= 0, got {self.static_motion!r}")


@dataclasses.dataclass
class PlanningInputs:
    """What the planning metrics read: one row per evaluated sample, all in each sample's canonical ego frame.

    Attributes:
        pred: (S, T, 2) predicted waypoints.
        gt: (S, T, 2) GT waypoints.
        gt_mask: (S, T) bool, valid GT steps.
        boxes: (S, T, N, 5) x, y, length, width, yaw of every GT box present at future step t (padded).
        box_mask: (S, T, N) bool, real boxes.
        box_vel: (S, T, N, 2) box velocities in m/s.
        scene: optional (S,) scene ids (any dtype); needed for TPC aligned.
        timestamp: optional (S,) seconds; needed for TPC aligned.
        ego_pose: optional (S, 3) global x, y, yaw of the ego; needed for TPC aligned.
        source: where the inputs come from (the results file), for error messages.
    """

    pred: np.ndarray
    gt: np.ndarray
    gt_mask: np.ndarray
    boxes: np.ndarray
    box_mask: np.ndarray
    box_vel: np.ndarray
    scene: np.ndarray | None = None
    timestamp: np.ndarray | None = None
    ego_pose: np.ndarray | None = None
    source: str = "inputs"

    @property
    def has_poses(self) -> bool:
        return self.scene is not None and self.timestamp is not None and self.ego_pose is not None

    def validate(self, source: str | None = None) -> PlanningInputs:
        """Check shapes and values; raise ValueError naming `source` (default self.source) and the field.

        Valid entries (gt where gt_mask, boxes and box_vel where box_mask, pred, timestamp and ego_pose everywhere)
        must be finite and at most MAX_ABS in magnitude, so that every squared distance stays finite; invalid
        entries may hold anything (NaN padding). Returns self.
        """
        source = self.source if source is None else source
        if self.pred.ndim != 3 or self.pred.shape[-1] != 2:
            raise ValueError(f"{source}: pred: expected shape (S, T, 2), got {self.pred.shape}")
        s, t = self.pred.shape[:2]
        if t < 6:
            raise ValueError(f"{source}: pred: expected at least 6 steps (3 s at 0.5 s), got T = {t}")
        n = self.boxes.shape[2] if self.boxes.ndim == 4 else None
        expected = {
            "gt": (s, t, 2),
            "gt_mask": (s, t),
            "boxes": (s, t, n, 5),
            "box_mask": (s, t, n),
            "box_vel": (s, t, n, 2),
        }
        for name, shape in expected.items():
            value = getattr(self, name)
            if value.shape != shape:
                raise ValueError(f"{source}: {name}: expected shape {_fmt(shape)} (S={s}, T={t}), got {value.shape}")
        for name, shape in {"scene": (s,), "timestamp": (s,), "ego_pose": (s, 3)}.items():
            value = getattr(self, name)
            if value is not None and value.shape != shape:
                raise ValueError(f"{source}: {name}: expected shape {shape}, got {value.shape}")
        _check_values(source, "pred", self.pred, None)
        _check_values(source, "gt", self.gt, self.gt_mask)
        _check_values(source, "boxes", self.boxes, self.box_mask)
        _check_values(source, "box_vel", self.box_vel, self.box_mask)
        for name in ("timestamp", "ego_pose"):
            if getattr(self, name) is not None:
                _check_values(source, name, getattr(self, name), None)
        return self


def _fmt(shape: tuple) -> str:
    return "(" + ", ".join("N" if v is None else str(v) for v in shape) + ")"


MAX_ABS = math.sqrt(np.finfo(np.float64).max) / 4
"""Largest accepted magnitude of an input value (about 3.3e153): a difference of two such values squared, summed over
x and y, stays below the float64 maximum, so distances, speeds and TTCs are finite."""


def _bad_entries(value: np.ndarray, mask: np.ndarray | None, test) -> np.ndarray:
    """Where `test(value)` holds for some component of an entry and `mask` (a prefix of its shape) is True."""
    bad = test(value)
    if mask is not None:
        bad = bad.reshape(*mask.shape, math.prod(value.shape[mask.ndim :])).any(-1) & mask
    return bad


def _check_values(source: str, name: str, value: np.ndarray, mask: np.ndarray | None) -> None:
    """Raise when `value` is non-finite or larger than MAX_ABS where `mask` is True (everywhere if None)."""
    checks = (
        (lambda v: ~np.isfinite(v), "NaN or infinite value"),
        (lambda v: np.isfinite(v) & (np.abs(v) > MAX_ABS), f"value too large (expected |value| <= {MAX_ABS:.3g})"),
    )
    for test, what in checks:
        bad = _bad_entries(value, mask, test)
        if bad.any():
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"{source}: {name}: {what} at index {where} (of {int(bad.sum())} bad entries)")


_REQUIRED = ("pred", "gt", "gt_mask", "boxes", "box_mask", "box_vel")
_OPTIONAL = ("scene", "timestamp", "ego_pose")


_EXPECTED = f"an .npz archive (np.savez) with arrays {list(_REQUIRED)} (+ optional {list(_OPTIONAL)})"
_READ_ERRORS = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error)


def load_results(path: str | Path) -> PlanningInputs:
    """Read a results .npz (README: "Planning results format"); errors name the file and the field.

    Every failure is a FileNotFoundError (no file) or a ValueError naming the file, the array where there is one, and
    what was expected: not a zip archive, a plain .npy, a truncated or corrupt archive, an object (pickled) array,
    a missing array, a wrong dtype, shape or value (PlanningInputs.validate).
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path}: a directory; expected a results file, {_EXPECTED}")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such results file")
    try:
        data = np.load(path, allow_pickle=False)
    except _READ_ERRORS as err:
        raise ValueError(f"{path}: not a readable .npz file ({err}); expected {_EXPECTED}") from err
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: a single {data.dtype} array of shape {data.shape} (.npy); expected {_EXPECTED}")
    with data:
        missing = [k for k in _REQUIRED if k not in data.files]
        if missing:
            raise ValueError(f"{path}: missing arrays {missing}; expected {_EXPECTED}")
        arrays = {k: _read_array(path, data, k) for k in _REQUIRED + _OPTIONAL if k in data.files}
    for name in ("gt_mask", "box_mask"):
        arrays[name] = _as_mask(path, name, arrays[name])
    for name in ("pred", "gt", "boxes", "box_vel", "timestamp", "ego_pose"):
        if name in arrays:
            if arrays[name].dtype.kind not in "fiu":
                raise ValueError(f"{path}: {name}: expected a numeric array, got dtype {arrays[name].dtype}")
            arrays[name] = arrays[name].astype(np.float64)
    return PlanningInputs(**arrays, source=str(path)).validate()


def _read_array(path: Path, data: np.lib.npyio.NpzFile, name: str) -> np.ndarray:
    """One array of the archive; a ValueError naming file and array when it is pickled, truncated or corrupt."""
    try:
        return data[name]
    except ValueError as err:
        if "allow_pickle" in str(err):
            raise ValueError(
                f"{path}: {name}: an object (pickled) array; expected a numeric array (gamead never loads pickles;"
                " store scene ids as strings or integers)"
            ) from err
        raise ValueError(f"{path}: {name}: not a readable array ({err}); the file is truncated or corrupt") from err
    except _READ_ERRORS as err:
        raise ValueError(f"{path}: {name}: not a readable array ({err}); the file is truncated or corrupt") from err


def _as_mask(path: Path, name: str, value: np.ndarray) -> np.ndarray:
    """A bool mask from bool, integer or float 0/1 values."""
    if value.dtype.kind == "b":
        return value
    if value.dtype.kind not in "fiu" or not np.isin(value, (0, 1)).all():
        raise ValueError(f"{path}: {name}: expected a bool array (or 0/1 values), got dtype {value.dtype}")
    return value.astype(bool)


def save_results(path: str | Path, inputs: PlanningInputs) -> None:
    """Write inputs as a results .npz (atomically)."""
    from gamead.io import write_npz

    arrays = {k: getattr(inputs, k) for k in _REQUIRED + _OPTIONAL if getattr(inputs, k) is not None}
    write_npz(path, **arrays)


# --- per-step metrics (torch, vectorised over samples, steps and boxes) ----------------------------------------------


def ego_boxes(traj: torch.Tensor, params: PlanningMetricParams, heading0: torch.Tensor | None = None) -> torch.Tensor:
    """Ego boxes (..., T, 5) along trajectories (..., T, 2) starting at the origin, SparseDrive's convention.

    heading0 (...,) is the frame's forward direction (0 in the canonical frame); it only matters for the static rule
    and exists so that the metrics can be checked under rigid motions.
    """
    yaw = geometry.difference_headings(traj)  # (..., T)
    forward = torch.zeros_like(yaw) if heading0 is None else heading0[..., None].expand_as(yaw)
    static = (geometry.first_to_last_distance(traj) < params.static_motion)[..., None]  # (..., 1)
    yaw = torch.where(static, forward, yaw)
    centre = traj + params.ego_forward_offset * torch.stack([yaw.cos(), yaw.sin()], -1)
    size = traj.new_tensor([params.ego_length, params.ego_width]).expand(*yaw.shape, 2)
    return torch.cat([centre, size, yaw[..., None]], -1)


def collisions(
    traj: torch.Tensor,
    boxes: torch.Tensor,
    box_mask: torch.Tensor,
    params: PlanningMetricParams,
    origin: torch.Tensor | None = None,
    heading0: torch.Tensor | None = None,
) -> torch.Tensor:
    """(S, T) bool: whether the ego box at each step of traj (S, T, 2) intersects a GT box (S, T, N, 5).

    Only pairs whose bounding circles overlap go through the separating-axis test. `origin` (S, 2) / `heading0` (S,)
    describe the ego frame when the inputs are not in the canonical frame (rigid-motion checks).
    """
    local = traj if origin is None else traj - origin[:, None]
    ego = ego_boxes(local, params, heading0)  # (S, T, 5)
    if origin is not None:
        ego = torch.cat([ego[..., :2] + origin[:, None], ego[..., 2:]], -1)
    ego_radius = 0.5 * float(np.hypot(params.ego_length, params.ego_width))
    radius = 0.5 * boxes[..., 2:4].norm(dim=-1)  # (S, T, N)
    dist = (boxes[..., :2] - ego[:, :, None, :2]).norm(dim=-1)  # (S, T, N)
    candidate = box_mask & (dist <= radius + ego_radius + 1e-6)
    s, t, n = candidate.nonzero(as_tuple=True)
    hit = geometry.boxes_intersect(ego[s, t], boxes[s, t, n])  # (num candidates,)
    out = torch.zeros(traj.shape[:2], dtype=torch.bool)
    out[s[hit], t[hit]] = True
    return out


def risk_exposure(
    traj: torch.Tensor,
    boxes: torch.Tensor,
    box_mask: torch.Tensor,
    box_vel: torch.Tensor,
    params: PlanningMetricParams,
    origin: torch.Tensor | None = None,
) -> torch.Tensor:
    """Phi (S, T) in [0, 1]: max over GT boxes of exp(-TTC/tau) exp(-d/sigma) at each plan step (paper eq. Phi)."""
    ego_vel = geometry.velocity_from_positions(traj, origin, params.dt)  # (S, T, 2)
    risk = geometry.pairwise_risk(
        traj[:, :, None],
        ego_vel[:, :, None],
        boxes[..., :2],
        box_vel,
        params.tau,
        params.sigma,
        params.eps,
        params.ttc_max,
    )  # (S, T, N)
    risk = torch.where(box_mask, risk, torch.zeros_like(risk))
    return risk.amax(-1) if risk.shape[-1] else torch.zeros(traj.shape[:2], dtype=traj.dtype)


def tpc_legacy(pred: torch.Tensor) -> torch.Tensor:
    """(S, T) distance between waypoint t of each plan and of the previous sample's plan (zeros before the first)."""
    prev = torch.cat([torch.zeros_like(pred[:1]), pred[:-1]], 0)
    return (pred - prev).norm(dim=-1)


def tpc_aligned(
    pred: torch.Tensor, scene: np.ndarray, timestamp: torch.Tensor, ego_pose: torch.Tensor, dt: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """(S, T) distances and validity: the previous plan of the same scene in the current frame, shifted in time.

    A previous plan made k = round(gap / dt) keyframes earlier is compared through its step t + k with the current
    step t; steps without a partner, the first sample of each scene and gaps k < 1 are invalid.
    """
    s, t = pred.shape[:2]
    if s == 0:
        return pred.new_zeros(0, t), torch.zeros(0, t, dtype=torch.bool)
    same_scene = torch.as_tensor(np.concatenate([[False], scene[1:] == scene[:-1]]))
    gap = torch.cat([timestamp.new_zeros(1), timestamp[1:] - timestamp[:-1]])
    shift = torch.round(gap / dt).long()  # (S,)
    prev_pose = torch.cat([ego_pose[:1], ego_pose[:-1]], 0)
    prev_plan = torch.cat([pred[:1], pred[:-1]], 0)  # (S, T, 2) in the previous ego frame
    moved = geometry.to_frame(geometry.from_frame(prev_plan, prev_pose[:, None]), ego_pose[:, None])  # (S, T, 2)
    index = torch.arange(t)[None] + shift[:, None]  # (S, T)
    valid = same_scene[:, None] & (shift[:, None] >= 1) & (index < t)
    partner = moved.gather(1, index.clamp(0, t - 1)[..., None].expand(s, t, 2))  # (S, T, 2)
    return (pred - partner).norm(dim=-1), valid


# --- aggregation ------------------------------------------------------------------------------------------------------


def column_steps(dt: float) -> tuple[int, ...]:
    """0-based step index of the 1 s, 2 s and 3 s columns."""
    return tuple(round(sec / dt) - 1 for sec in (1, 2, 3))


def summarize(values: torch.Tensor, valid: torch.Tensor, convention: Convention, dt: float) -> dict[str, float]:
    """Columns 1s/2s/3s/avg of per-step values (S, T) with validity (S, T) in the given convention.

    cumulative: mean over the valid (sample, step) entries of steps 1..t; at-step: mean over valid samples at step t.
    A column with nothing valid is NaN.
    """
    values = values.double()
    out = {}
    for name, step in zip(COLUMNS, column_steps(dt)):
        if convention == "cumulative":
            v, m = values[:, : step + 1], valid[:, : step + 1]
        else:
            v, m = values[:, step], valid[:, step]
        count = int(m.sum())
        out[name] = float(torch.where(m, v, 0.0).sum() / count) if count else float("nan")
    out["avg"] = float(np.mean([out[c] for c in COLUMNS]))
    return out


def evaluate_planning(
    inputs: PlanningInputs,
    convention: Convention = "cumulative",
    params: PlanningMetricParams | None = None,
) -> dict[str, float | int | str | list[str] | None]:
    """Every planning metric in one flat dict (the JSON of `gamead eval-planning`).

    Keys: L2_1s L2_2s L2_3s L2_avg, col_*, PRE_*, TPC_*, TPC_aligned_* (NaN without scene/timestamp/ego_pose),
    gt_col_*, num_samples (evaluated), num_samples_total, eval_seconds (the metric computation alone), convention,
    the parameters and warnings (a list of sentences, e.g. when no sample could be evaluated: every column NaN).
    Raises ValueError naming the source when an input value is not finite or too large (PlanningInputs.validate) or
    a metric comes out non-finite at a valid step.
    """
    if convention not in CONVENTIONS:
        raise ValueError(f"convention: expected one of {CONVENTIONS}, got {convention!r}")
    params = params or PlanningMetricParams()
    inputs.validate()
    start = time.perf_counter()
    gt_mask = torch.as_tensor(inputs.gt_mask)
    keep = gt_mask.all(1) if convention == "cumulative" else gt_mask.any(1)  # (S,)
    idx = keep.nonzero(as_tuple=True)[0]
    sel = lambda a, mask: torch.as_tensor(np.where(mask, a, 0.0), dtype=torch.float64)[idx]  # noqa: E731  invalid -> 0
    pred, gt = sel(inputs.pred, True), sel(inputs.gt, inputs.gt_mask[..., None])
    boxes, box_vel = sel(inputs.boxes, inputs.box_mask[..., None]), sel(inputs.box_vel, inputs.box_mask[..., None])
    box_mask, step_valid = torch.as_tensor(inputs.box_mask)[idx], gt_mask[idx]
    all_steps = torch.ones_like(step_valid)

    gt_col = collisions(gt, boxes, box_mask, params)
    per_step = {
        "L2": ((pred - gt).norm(dim=-1), step_valid),
        "col": ((collisions(pred, boxes, box_mask, params) & ~gt_col).double(), step_valid),
        "PRE": (risk_exposure(pred, boxes, box_mask, box_vel, params), step_valid),
        "TPC": (tpc_legacy(pred), all_steps),
        "gt_col": (gt_col.double(), step_valid),
    }
    if inputs.scene is not None and inputs.timestamp is not None and inputs.ego_pose is not None:  # has_poses
        ts, pose = torch.as_tensor(inputs.timestamp, dtype=torch.float64), torch.as_tensor(inputs.ego_pose)
        per_step["TPC_aligned"] = tpc_aligned(pred, inputs.scene[idx.numpy()], ts[idx], pose[idx].double(), params.dt)
    _check_finite(inputs.source, per_step, idx)
    result: dict[str, float | int | str | list[str] | None] = {}
    for metric in METRICS:
        if metric in per_step:
            cols = summarize(*per_step[metric], convention, params.dt)
        else:
            cols = dict.fromkeys((*COLUMNS, "avg"), float("nan"))
        scale = 100.0 if metric in _PERCENT else 1.0
        result.update({f"{metric}_{c}": v * scale for c, v in cols.items()})
    result["num_samples"] = len(idx)
    result["num_samples_total"] = len(inputs.pred)
    result["eval_seconds"] = time.perf_counter() - start
    result["convention"] = convention
    result.update(dataclasses.asdict(params))
    result["warnings"] = _warnings(inputs.source, len(idx), len(inputs.pred), convention)
    return result


_SOURCES = {"L2": "pred, gt", "col": "pred, gt, boxes", "PRE": "pred, boxes, box_vel", "TPC": "pred"}
_SOURCES |= {"TPC_aligned": "pred, timestamp, ego_pose", "gt_col": "gt, boxes"}


def _check_finite(source: str, per_step: Mapping[str, tuple[torch.Tensor, torch.Tensor]], idx: torch.Tensor) -> None:
    """Raise when a per-step metric is not finite at a valid step (a value no aggregate can honestly hold)."""
    for metric, (values, valid) in per_step.items():
        bad = valid & ~torch.isfinite(values)
        if bad.any():
            sample, step = (int(i) for i in bad.nonzero()[0])
            raise ValueError(
                f"{source}: {metric}: not finite at sample {int(idx[sample])}, step {step} (computed from"
                f" {_SOURCES[metric]}); expected finite inputs of moderate size"
            )


def _warnings(source: str, evaluated: int, total: int, convention: str) -> list[str]:
    if evaluated:
        return []
    need = "all GT steps valid" if convention == "cumulative" else "a valid GT step"
    return [f"{source}: no sample evaluated (0 of {total} have {need}); every column is n/a"]


def format_table(result: Mapping[str, Any]) -> str:
    """A plain-text table of a result dict from evaluate_planning."""
    header = f"{'metric':<22}" + "".join(f"{c:>9}" for c in (*COLUMNS, "avg"))
    units = {"L2": "L2 (m)", "col": "collision (%)", "PRE": "PRE (%)", "TPC": "TPC legacy (m)"}
    units |= {"TPC_aligned": "TPC aligned (m)", "gt_col": "GT collision (%)"}
    lines = [header, "-" * len(header)]
    for metric in METRICS:
        cells = "".join(_cell(result.get(f"{metric}_{c}")) for c in (*COLUMNS, "avg"))
        lines.append(f"{units[metric]:<22}{cells}")
    lines.append("-" * len(header))
    lines.append(
        f"convention={result['convention']}  samples={result['num_samples']}/{result['num_samples_total']}  "
        f"tau={result['tau']}s sigma={result['sigma']}m eps={result['eps']} ttc_max={result['ttc_max']}s  "
        f"eval {result['eval_seconds']:.3f}s"
    )
    return "\n".join(lines)


def _cell(value: float | int | str | None) -> str:
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return f"{'n/a':>9}"
    return f"{value:>9.3f}"


def write_json(result: Mapping, path: str | Path) -> None:
    """Write a result dict as JSON, atomically (NaN -> null)."""
    _write_json(dict(result), path)
