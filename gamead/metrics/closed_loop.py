"""Closed-loop scores per episode and their bootstrap aggregates (Bench2Drive's, adapted to the world).

Per episode (one seeded drive in the world):

- route completion RC (%): share of the route goal driven.
- infractions and their penalties (Bench2Drive weights): collision with a pedestrian x0.5, a vehicle x0.6 (parked
  ones, bicycles and motorcycles included), a static object (barrier, traffic cone) x0.65 (infraction_class);
  time-out (the episode ran out of keyframes before the route was completed; Bench2Drive's scenario
  time-out) x0.7; off-road driving x (1 - off-road % / 100), where off-road % is the share of the driven distance
  spent off every lane (the World's `off_road` flag, our stand-in for Bench2Drive's off-route share). The world has no
  red lights, stop signs or emergency vehicles, so those penalties never apply. An episode ends at its first
  collision (the World stops there), so at most one collision penalty applies.
- driving score DS = RC x product of penalties (Bench2Drive; the benchmark DS is the mean over episodes).
- success: the route was completed with no infraction (no collision, no time-out, never off-road).
- efficiency (%): mean over keyframes of ego speed / mean speed of the moving vehicles within `efficiency_radius`
  x 100 (keyframes with no such vehicle, or one slower than `min_traffic_speed`, are skipped; NaN if none is left).
- comfort (%): share of `comfort_window`-second segments of the ego's sim-rate drive whose Savitzky-Golay smoothed
  longitudinal acceleration, lateral acceleration, longitudinal jerk, jerk magnitude, yaw rate and yaw acceleration
  all stay inside nuPlan's comfort bounds (which Bench2Drive adopts): lon. acc. in [-4.05, 2.40] m/s^2,
  |lat. acc.| <= 4.89 m/s^2, |lon. jerk| <= 4.13 m/s^3, |jerk| <= 8.37 m/s^3, |yaw rate| <= 0.95 rad/s,
  |yaw acc.| <= 1.93 rad/s^2. Bench2Drive uses 20-frame (1 s at 20 Hz) segments; we use 1 s at the world's sim rate.
- minimum TTC (s): min over keyframes and agents in range of geometry.time_to_collision (centre points, capped 8 s).
- PRE (%): the open-loop PRE (metrics.planning.risk_exposure, paper eq. Phi) evaluated on the DRIVEN path: at each
  keyframe, the ego's next 6 actual positions against the agents' actual future boxes, averaged over valid steps.

The per-keyframe risk figures come from the world's log (gamead.world.labels.Snapshot): `min_ttc` (centre points),
`box_ttc` (boxes at constant velocity, nuPlan-style), `driven_risk` (PRE's Phi along the driven path) and
`traffic_speed` (the efficiency reference).

Aggregates: mean over episodes with a seeded percentile-bootstrap 95 % confidence interval (episodes resampled with
replacement); rates (collision, success, ...) are means of 0/1 values in %. Paired comparisons of two planners on the
same episodes are gamead.metrics.paired's.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from scipy.signal import savgol_filter

from gamead import geometry
from gamead.metrics.planning import PlanningMetricParams, risk_exposure
from gamead.types import AGENT_CLASSES, EGO_LENGTH, EGO_WIDTH, PLAN_STEPS
from gamead.world.labels import EgoIndex, Snapshot

PENALTIES: dict[str, float] = {"pedestrian": 0.5, "vehicle": 0.6, "static": 0.65, "timeout": 0.7}
"""Bench2Drive's multiplicative penalties per infraction (the ones the world can produce)."""
STATIC_CLASSES = frozenset({AGENT_CLASSES.index("barrier"), AGENT_CLASSES.index("traffic_cone")})
"""Agent classes that do not move (left out of the traffic speed; a collision with one is a "static" infraction)."""
TRAFFIC_CLASSES = frozenset(
    AGENT_CLASSES.index(c) for c in ("car", "truck", "construction_vehicle", "bus", "trailer", "motorcycle")
)
"""Motor-vehicle classes: when not parked, the surrounding traffic whose speed efficiency compares the ego's with."""
PEDESTRIAN_CLASSES = frozenset({AGENT_CLASSES.index("pedestrian")})
"""A collision with one of these is a "pedestrian" infraction; every other class is a "vehicle" one (parked vehicles,
bicycles and motorcycles included, as Bench2Drive counts them)."""


def infraction_class(agent_class: int | None) -> str:
    """Bench2Drive's infraction class of a collision with an agent of `agent_class` (None: a vehicle)."""
    if agent_class in STATIC_CLASSES:
        return "static"
    if agent_class in PEDESTRIAN_CLASSES:
        return "pedestrian"
    return "vehicle"


@dataclasses.dataclass(frozen=True)
class ComfortBounds:
    """nuPlan's comfort bounds (adopted by Bench2Drive) and how the drive is smoothed and cut into segments.

    Attributes:
        min_lon_accel: m/s^2 (nuPlan -4.05).
        max_lon_accel: m/s^2 (nuPlan 2.40).
        max_abs_lat_accel: m/s^2 (nuPlan 4.89).
        max_abs_lon_jerk: m/s^3 (nuPlan 4.13).
        max_abs_mag_jerk: m/s^3 (nuPlan 8.37).
        max_abs_yaw_rate: rad/s (nuPlan 0.95).
        max_abs_yaw_accel: rad/s^2 (nuPlan 1.93).
        window: Savitzky-Golay window in samples (odd; shrunk to the series length), polynomial order 2.
        segment: seconds per comfort segment (Bench2Drive: 20 frames at 20 Hz = 1 s).
    """

    min_lon_accel: float = -4.05
    max_lon_accel: float = 2.40
    max_abs_lat_accel: float = 4.89
    max_abs_lon_jerk: float = 4.13
    max_abs_mag_jerk: float = 8.37
    max_abs_yaw_rate: float = 0.95
    max_abs_yaw_accel: float = 1.93
    window: int = 7
    segment: float = 1.0


@dataclasses.dataclass(frozen=True)
class ScoreConfig:
    """Parameters of the per-episode scores; stored with every summary.

    Attributes:
        comfort: comfort bounds and smoothing.
        efficiency_radius: vehicles within this many metres of the ego count as surrounding traffic.
        min_traffic_speed: keyframes whose surrounding traffic is slower than this (m/s) are skipped for efficiency.
        completion_tolerance: a route with RC >= 100 - this (%) counts as completed.
    """

    comfort: ComfortBounds = ComfortBounds()
    efficiency_radius: float = 30.0
    min_traffic_speed: float = 0.5
    completion_tolerance: float = 1e-6


@dataclasses.dataclass
class EpisodeTrace:
    """What a closed-loop episode leaves behind, the input of `score_episode` (canonical global frame).

    Attributes:
        route_completion: fraction of the route goal driven, [0, 1].
        collided_with: None, or the infraction class of the first collision ("vehicle", "static", "pedestrian").
        timed_out: the episode ran out of keyframes before completing the route.
        ego_states: (S, 4) x, y, yaw, speed at the sim rate, the start included (controller.StateIndex layout).
        sim_dt: seconds between ego_states rows.
        keyframe_speed: (K,) ego speed at each keyframe.
        traffic_speed: (K,) mean speed of the surrounding vehicles at each keyframe, NaN where there is none.
        off_road: (K,) whether the ego was off every lane at each keyframe.
        step_distance: (K,) metres driven in the keyframe interval ending at each keyframe (0 for the first).
        min_ttc: (K,) min TTC over agents in range at each keyframe (TTC_MAX where there is none).
        box_ttc: (K,) constant-velocity box-projection TTC at each keyframe (TTC_MAX where nothing meets).
        risk: (K, T) PRE's Phi along the driven path at each keyframe's next T steps.
        risk_mask: (K, T) bool, valid Phi entries.
    """

    route_completion: float
    collided_with: str | None
    timed_out: bool
    ego_states: np.ndarray
    sim_dt: float
    keyframe_speed: np.ndarray
    traffic_speed: np.ndarray
    off_road: np.ndarray
    step_distance: np.ndarray
    min_ttc: np.ndarray
    box_ttc: np.ndarray
    risk: np.ndarray
    risk_mask: np.ndarray

    def validate(self) -> EpisodeTrace:
        """Check shapes and values; raise ValueError naming the field."""
        if not 0.0 <= self.route_completion <= 1.0 + 1e-9:
            raise ValueError(
                f"EpisodeTrace.route_completion: expected a fraction in [0, 1], got {self.route_completion}"
            )
        if self.collided_with is not None and self.collided_with not in PENALTIES:
            raise ValueError(
                f"EpisodeTrace.collided_with: expected None or one of {list(PENALTIES)}, got {self.collided_with!r}"
            )
        if self.ego_states.ndim != 2 or self.ego_states.shape[1] != 4:
            raise ValueError(f"EpisodeTrace.ego_states: expected (S, 4), got {self.ego_states.shape}")
        k = len(self.keyframe_speed)
        for name in ("traffic_speed", "off_road", "step_distance", "min_ttc", "box_ttc"):
            if len(getattr(self, name)) != k:
                raise ValueError(
                    f"EpisodeTrace.{name}: expected length {k} (keyframes), got {len(getattr(self, name))}"
                )
        if self.risk.shape != self.risk_mask.shape or (self.risk.size and self.risk.shape[0] != k):
            raise ValueError(f"EpisodeTrace.risk/risk_mask: expected (K={k}, T) each, got {self.risk.shape}")
        return self


# --- per-episode scores -------------------------------------------------------------------------------------------


def off_road_percent(trace: EpisodeTrace) -> float:
    """Share (%) of the driven distance spent off-road; a keyframe interval counts as off-road when it ends off-road."""
    total = float(np.sum(trace.step_distance))
    if total <= 1e-9:
        return 100.0 * float(np.mean(trace.off_road)) if len(trace.off_road) else 0.0
    return 100.0 * float(np.sum(trace.step_distance * trace.off_road)) / total


def driving_score(
    route_completion_pct: float, collided_with: str | None, timed_out: bool, off_road_pct: float
) -> float:
    """DS = RC x product of penalties (Bench2Drive, adapted: see the module docstring)."""
    penalty = 1.0
    if collided_with is not None:
        penalty *= PENALTIES[collided_with]
    if timed_out:
        penalty *= PENALTIES["timeout"]
    penalty *= 1.0 - off_road_pct / 100.0
    return route_completion_pct * penalty


def efficiency(trace: EpisodeTrace, cfg: ScoreConfig) -> float:
    """Mean ego speed / surrounding traffic speed x 100 over keyframes with moving traffic; NaN if there is none."""
    traffic = np.asarray(trace.traffic_speed, dtype=np.float64)
    valid = np.isfinite(traffic) & (traffic >= cfg.min_traffic_speed)
    if not valid.any():
        return math.nan
    return 100.0 * float(np.mean(np.asarray(trace.keyframe_speed)[valid] / traffic[valid]))


def comfort_signals(states: np.ndarray, dt: float, window: int) -> dict[str, np.ndarray]:
    """Smoothed lon./lat. acceleration, lon. jerk, jerk magnitude, yaw rate, yaw acceleration (each (S,)).

    Savitzky-Golay (order 2) derivatives: of the speed (lon. acceleration and jerk), of the unwrapped yaw (yaw rate and
    acceleration; lateral acceleration = speed x yaw rate) and of the velocity vector (jerk magnitude). Needs S >= 3.
    """
    n = len(states)
    win = min(window if window % 2 else window + 1, n if n % 2 else n - 1)
    yaw, speed = np.unwrap(states[:, 2]), states[:, 3]
    velocity = np.stack([np.cos(yaw), np.sin(yaw)], -1) * speed[:, None]  # (S, 2)
    smooth = lambda x, d: savgol_filter(x, win, 2, deriv=d, delta=dt, axis=0, mode="interp")  # noqa: E731
    yaw_rate = smooth(yaw, 1)
    return {
        "lon_accel": smooth(speed, 1),
        "lat_accel": speed * yaw_rate,
        "lon_jerk": smooth(speed, 2),
        "mag_jerk": np.linalg.norm(smooth(velocity, 2), axis=-1),
        "yaw_rate": yaw_rate,
        "yaw_accel": smooth(yaw, 2),
    }


def comfortable_samples(signals: Mapping[str, np.ndarray], bounds: ComfortBounds) -> np.ndarray:
    """(S,) bool: every smoothed signal inside its bound at that sample."""
    return (
        (signals["lon_accel"] >= bounds.min_lon_accel)
        & (signals["lon_accel"] <= bounds.max_lon_accel)
        & (np.abs(signals["lat_accel"]) <= bounds.max_abs_lat_accel)
        & (np.abs(signals["lon_jerk"]) <= bounds.max_abs_lon_jerk)
        & (signals["mag_jerk"] <= bounds.max_abs_mag_jerk)
        & (np.abs(signals["yaw_rate"]) <= bounds.max_abs_yaw_rate)
        & (np.abs(signals["yaw_accel"]) <= bounds.max_abs_yaw_accel)
    )


def comfort(states: np.ndarray, dt: float, bounds: ComfortBounds) -> float:
    """Share (%) of `bounds.segment`-second segments whose samples are all comfortable; NaN under 3 samples."""
    states = np.asarray(states, dtype=np.float64)
    if len(states) < 3:
        return math.nan
    ok = comfortable_samples(comfort_signals(states, dt, bounds.window), bounds)
    size = max(1, round(bounds.segment / dt))
    segments = [ok[i : i + size].all() for i in range(0, len(ok), size)]
    return 100.0 * float(np.mean(segments))


def pre_percent(trace: EpisodeTrace) -> float:
    """PRE (%) along the driven path: mean of the valid Phi entries (NaN if none)."""
    mask = np.asarray(trace.risk_mask, dtype=bool)
    return 100.0 * float(np.asarray(trace.risk)[mask].mean()) if mask.any() else math.nan


def score_episode(trace: EpisodeTrace, cfg: ScoreConfig = ScoreConfig()) -> dict[str, Any]:
    """Every per-episode score of a trace (see the module docstring), as a JSON-ready dict."""
    trace.validate()
    rc = 100.0 * float(np.clip(trace.route_completion, 0.0, 1.0))
    off_pct = off_road_percent(trace)
    completed = rc >= 100.0 - cfg.completion_tolerance
    infraction = trace.collided_with is not None or trace.timed_out or off_pct > 0.0
    return {
        "route_completion": rc,
        "driving_score": driving_score(rc, trace.collided_with, trace.timed_out, off_pct),
        "success": float(completed and not infraction),
        "collision": float(trace.collided_with is not None),
        "collided_with": trace.collided_with,
        "collision_vehicle": float(trace.collided_with == "vehicle"),
        "collision_static": float(trace.collided_with == "static"),
        "collision_pedestrian": float(trace.collided_with == "pedestrian"),
        "timeout": float(trace.timed_out),
        "off_road_pct": off_pct,
        "off_road": float(off_pct > 0.0),
        "efficiency": efficiency(trace, cfg),
        "comfort": comfort(trace.ego_states, trace.sim_dt, cfg.comfort),
        "min_ttc": float(np.min(trace.min_ttc)) if len(trace.min_ttc) else math.nan,
        "min_box_ttc": float(np.min(trace.box_ttc)) if len(trace.box_ttc) else math.nan,
        "pre": pre_percent(trace),
        "keyframes": len(trace.keyframe_speed),
    }


# --- risk figures along the drive, from the world's log -----------------------------------------------------------


def traffic_speed(snap: Snapshot, radius: float) -> float:
    """Mean speed of the traffic (TRAFFIC_CLASSES, not parked) within `radius` m of the ego; NaN if none."""
    ego_xy = snap.ego[[EgoIndex.X, EgoIndex.Y]]
    near = np.linalg.norm(snap.agent_pose[:, :2] - ego_xy, axis=1) <= radius
    moving = np.isin(snap.agent_class, list(TRAFFIC_CLASSES))
    if snap.parked is not None:
        moving &= ~snap.parked
    keep = near & moving
    return float(np.linalg.norm(snap.agent_velocity[keep], axis=1).mean()) if keep.any() else math.nan


def min_ttc(snap: Snapshot, rng: float) -> float:
    """Min over agents within the perception square of geometry.time_to_collision (centres); TTC_MAX if none."""
    pose = snap.ego[[EgoIndex.X, EgoIndex.Y, EgoIndex.YAW]]
    xy = geometry.to_frame(snap.agent_pose[:, :2], pose)
    keep = (np.abs(xy[:, 0]) <= rng) & (np.abs(xy[:, 1]) <= rng)
    if not keep.any():
        return geometry.TTC_MAX
    p_rel = torch.as_tensor(snap.agent_pose[keep, :2] - pose[:2])
    v_rel = torch.as_tensor(snap.agent_velocity[keep] - snap.ego[[EgoIndex.VX, EgoIndex.VY]])
    return float(geometry.time_to_collision(p_rel, v_rel).min())


def box_ttc(snap: Snapshot, rng: float, horizon: float = geometry.TTC_MAX, dt: float = 0.1) -> float:
    """First time (s) the ego box meets an agent box when both keep their velocity and heading (nuPlan-style TTC).

    Agents within the perception square of the ego; boxes EGO_LENGTH x EGO_WIDTH and the agents' sizes, tested with
    geometry.boxes_intersect every `dt` seconds up to `horizon` (returned when nothing meets; 0 if already touching).
    """
    pose = snap.ego[[EgoIndex.X, EgoIndex.Y, EgoIndex.YAW]]
    xy = geometry.to_frame(snap.agent_pose[:, :2], pose)
    keep = (np.abs(xy[:, 0]) <= rng) & (np.abs(xy[:, 1]) <= rng)
    if not keep.any():
        return horizon
    times = torch.arange(0.0, horizon + 1e-9, dt, dtype=torch.float64)  # (T,)
    f = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    ego_xy = f(snap.ego[[EgoIndex.X, EgoIndex.Y]]) + times[:, None] * f(snap.ego[[EgoIndex.VX, EgoIndex.VY]])
    ego = torch.cat([ego_xy, f([EGO_LENGTH, EGO_WIDTH, pose[2]]).expand(len(times), 3)], -1)  # (T, 5)
    agent_xy = f(snap.agent_pose[keep, :2])[None] + times[:, None, None] * f(snap.agent_velocity[keep])[None]
    size = f(snap.agent_size[keep, :2]).expand(len(times), -1, -1)
    yaw = f(snap.agent_pose[keep, 2:3]).expand(len(times), -1, -1)
    agents = torch.cat([agent_xy, size, yaw], -1)  # (T, N, 5)
    hit = geometry.boxes_intersect(ego[:, None], agents).any(-1)  # (T,)
    return float(times[hit.nonzero()[0, 0]]) if hit.any() else horizon


def driven_risk(log: Sequence[Snapshot], rng: float, params: PlanningMetricParams) -> tuple[np.ndarray, np.ndarray]:
    """PRE's Phi (K, T) along the driven path and its mask: at keyframe k, the ego's actual positions at k+1..k+T
    against every agent present then within the perception square of frame k (metrics.planning.risk_exposure)."""
    k_total = len(log)
    traj = np.zeros((k_total, PLAN_STEPS, 2))
    mask = np.zeros((k_total, PLAN_STEPS), dtype=bool)
    per_step: list[list[tuple[np.ndarray, np.ndarray]]] = [[] for _ in range(PLAN_STEPS)]
    for k in range(k_total):
        pose = log[k].ego[[EgoIndex.X, EgoIndex.Y, EgoIndex.YAW]]
        for t in range(PLAN_STEPS):
            j = min(k + 1 + t, k_total - 1)
            mask[k, t] = k + 1 + t < k_total
            traj[k, t] = geometry.to_frame(log[j].ego[[EgoIndex.X, EgoIndex.Y]], pose)
            xy = geometry.to_frame(log[j].agent_pose[:, :2], pose)
            keep = (np.abs(xy[:, 0]) <= rng) & (np.abs(xy[:, 1]) <= rng) & mask[k, t]
            per_step[t].append((xy[keep], geometry.rotate(log[j].agent_velocity[keep], -pose[2])))
    n = max((len(xy) for step in per_step for xy, _ in step), default=0)
    boxes = np.zeros((k_total, PLAN_STEPS, n, 2))
    vel = np.zeros((k_total, PLAN_STEPS, n, 2))
    box_mask = np.zeros((k_total, PLAN_STEPS, n), dtype=bool)
    for t, step in enumerate(per_step):
        for k, (xy, v) in enumerate(step):
            boxes[k, t, : len(xy)], vel[k, t, : len(xy)], box_mask[k, t, : len(xy)] = xy, v, True
    f = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    phi = risk_exposure(f(traj), f(boxes), torch.as_tensor(box_mask), f(vel), params)  # (K, T)
    return phi.numpy(), mask


# --- aggregation --------------------------------------------------------------------------------------------------

SCORES: tuple[tuple[str, str, float], ...] = (
    ("driving_score", "DS", 1.0),
    ("route_completion", "RC %", 1.0),
    ("success", "SR %", 100.0),
    ("collision", "col %", 100.0),
    ("collision_vehicle", "veh. coll. %", 100.0),
    ("collision_static", "static coll. %", 100.0),
    ("collision_pedestrian", "ped. coll. %", 100.0),
    ("timeout", "time-out %", 100.0),
    ("off_road", "off-road ep. %", 100.0),
    ("off_road_pct", "off-road dist. %", 1.0),
    ("efficiency", "efficiency", 1.0),
    ("comfort", "comfort %", 1.0),
    ("min_ttc", "min TTC s", 1.0),
    ("min_box_ttc", "min box TTC s", 1.0),
    ("pre", "PRE %", 1.0),
    ("rescore_flags", "rescore flag %", 1.0),
    ("mode_flips", "mode flip %", 1.0),
)
"""(episode key, table label, scale) of every per-episode score, the one table the summaries (`aggregate`), the paired
comparisons (gamead.metrics.paired) and the reports read; 0/1 keys become rates in % (scale 100)."""


def bootstrap_ci(
    values: Sequence[float | None], resamples: int = 1000, seed: int = 0, level: float = 0.95
) -> tuple[float, float, float]:
    """(mean, low, high): percentile bootstrap of the mean over the finite values; NaNs when there are none."""
    x = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan, math.nan
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(resamples, x.size))].mean(1)  # (resamples,)
    alpha = (1.0 - level) / 2.0
    return float(x.mean()), float(np.quantile(means, alpha)), float(np.quantile(means, 1.0 - alpha))


FAILED_SCORE_ZERO: tuple[str, ...] = ("driving_score", "success")
"""Scores in which a failed episode (simulator or planner error) counts, as 0: Bench2Drive scores a crashed route as a
failed route. The other scores average the episodes that ran."""


def aggregate(episodes: Sequence[Mapping[str, Any]], resamples: int = 1000, seed: int = 0) -> dict[str, Any]:
    """Mean and bootstrap 95 % CI per score. `episodes` counts every record given, `failed` those whose status is not
    "ok"; a failed episode scores 0 in FAILED_SCORE_ZERO and is left out of the other scores."""
    ok = [e for e in episodes if e.get("status") == "ok"]
    out: dict[str, Any] = {"episodes": len(episodes), "failed": len(episodes) - len(ok),
                           "failed_score_zero": list(FAILED_SCORE_ZERO), "scores": {}}  # fmt: skip
    for key, label, scale in SCORES:
        rows = episodes if key in FAILED_SCORE_ZERO else ok
        values = [_value(e, key, scale) for e in rows]
        mean, low, high = bootstrap_ci(values, resamples, seed)
        n = sum(v is not None and np.isfinite(v) for v in values)
        out["scores"][key] = {"label": label, "mean": mean, "ci_low": low, "ci_high": high, "n": n}
    return out


def _value(episode: Mapping[str, Any], key: str, scale: float) -> float | None:
    if episode.get("status") != "ok":
        return 0.0
    return None if episode.get(key) is None else float(episode[key]) * scale


def format_summary(summary: Mapping[str, Any], title: str = "") -> str:
    """A plain-text table: one row per score with its mean and 95 % CI."""
    lines = [title] if title else []
    failed = summary["failed"]
    note = f" (failed {failed}: scored 0 in DS and success)" if failed else " (failed 0)"
    lines.append(f"episodes {summary['episodes']}{note}")
    lines.append(f"{'score':<18}{'mean':>9}  {'95 % CI':>19}  {'n':>4}")
    for _, row in summary["scores"].items():
        if row["n"] == 0:
            lines.append(f"{row['label']:<18}{'-':>9}  {'-':>19}  {0:>4}")
            continue
        ci = f"[{row['ci_low']:.2f}, {row['ci_high']:.2f}]"
        lines.append(f"{row['label']:<18}{row['mean']:>9.2f}  {ci:>19}  {row['n']:>4}")
    return "\n".join(lines)
