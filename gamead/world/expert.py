"""The privileged look-ahead expert that drives the world's ego; its drive is the imitation label.

At every keyframe the expert builds candidate ego trajectories: for each lane path it may follow (its route, and on
multi-lane roads the neighbouring lanes, reached by a smooth lane change) and each target speed, a speed profile that
respects comfort limits, curvature (lateral acceleration), the path's end and an IDM gap to the leader; plus an
emergency stop and the previous decision's trajectory continued. Each candidate is rolled forward on a copy of the
nearby traffic in which the ego is a scripted ghost, so the other vehicles react to it through their own IDM/MOBIL
models (privileged: it reads their routes, targets and timers); while some vehicle yields at an intersection, both of
its choices are rolled out and the worse counts. A candidate's cost adds

    collision (box overlap, earliest first), the worst clearance shortfall (geometry.box_gap under 1 m), the maximum
    ego-agent risk exp(-TTC / tau) exp(-d / sigma) (geometry.pairwise_risk, the kernel of the paper's PRE), stalling
    inside a conflict zone (a crossing or merging lane, or a crosswalk: a car standing on it blocks its pedestrians,
    whom the traffic ahead may be waiting for), minus progress, plus comfort (acceleration and its change) and a
    lane-change cost.

Candidates are rolled out cheapest-bound first and pruned once their roll-out-free cost cannot win (branch and
bound, same choice as scoring all). The cheapest candidate's first 3 s become the plan (PLAN_STEPS waypoints in the
ego frame) that `World.step` executes.

`gamead closed-loop --planner expert --family F` drives and scores it like any planner; `run_episode` is the drive of
`gamead record` (its statistics are each recorded scene's expert log).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence

import numpy as np

from gamead.types import EGO_WIDTH
from gamead.world.expert_config import ExpertConfig
from gamead.world.expert_geometry import (
    body_extents,
    conflict_zones,
    crosswalk_zones,
    headings,
    idm_gap_acc,
    interaction,
    lateral_profile,
    plan_from_states,
    record_boxes,
    release_yielding,
    stall_fraction,
)
from gamead.world.families import FAMILIES
from gamead.world.highway import ScriptedVehicle, deep_copy_road
from gamead.world.routes import Route
from gamead.world.world import World


@dataclasses.dataclass
class Candidate:
    """One candidate ego trajectory at roll-out resolution (highway-env frame).

    Attributes:
        path: index into world.paths of the lane it ends on.
        states: (T+1, 4) x, y, heading, speed at t = 0, dt, ..., horizon.
        progress: metres driven along the path.
        first_acc: acceleration over the first roll-out step, m/s^2.
        stall_in_conflict: fraction of the steps on which the ego stalls with its box in a conflict zone.
        cost: total cost, filled in by scoring.
        offset: the nudge, metres to the left of the path (0 for none).
    """

    path: int
    states: np.ndarray
    progress: float
    first_acc: float
    stall_in_conflict: float = 0.0
    cost: float = 0.0
    offset: float = 0.0


class Expert:
    """Drives a World with look-ahead roll-outs. Keeps only the lane it aims for and its last acceleration."""

    def __init__(self, config: ExpertConfig | None = None):
        self.config = config or ExpertConfig()
        self.target_path = 0
        self.prev_acc = 0.0
        self.decisions = 0
        self.seconds = 0.0
        self._caps: dict[int, np.ndarray] = {}
        self._conflicts: dict[int, np.ndarray] = {}
        self.previous: Candidate | None = None

    def reset(self, world: World) -> None:
        """Start an episode: aim for the lane path the ego starts on."""
        self.target_path = 0
        self.prev_acc = 0.0
        self.previous = None
        self._caps = {}
        self._conflicts = {}

    def plan(self, world: World) -> np.ndarray:
        """The plan (PLAN_STEPS, 2) in the current ego frame: the cheapest candidate's positions at 0.5 ... 3 s."""
        start = time.perf_counter()
        best = self.choose(world, self.candidates(world))
        self.target_path = best.path
        self.prev_acc = best.first_acc
        self.previous = best
        self.decisions += 1
        self.seconds += time.perf_counter() - start
        return plan_from_states(best.states, world.ego_pose(), self.config.per_keyframe)

    def choose(self, world: World, candidates: list[Candidate]) -> Candidate:
        """The cheapest candidate, by branch and bound: roll-outs only add cost (collision, margin, risk >= 0), so
        candidates are rolled out from the best optimistic cost up, and stop once no optimistic cost can win."""
        bounds = [self.optimistic_cost(c) for c in candidates]
        best, best_cost = None, math.inf
        for i in np.argsort(bounds, kind="stable"):
            if bounds[i] >= best_cost:
                break
            cand = candidates[i]
            cand.cost = self.score(world, cand)
            if cand.cost < best_cost:
                best, best_cost = cand, cand.cost
        if best is None:
            raise ValueError(f"expert: none of {len(candidates)} candidates has a finite optimistic cost")
        return best

    # - candidates -

    def candidates(self, world: World) -> list[Candidate]:
        """Every (lane path, target speed) candidate, plus an emergency stop on the current target lane."""
        cfg = self.config
        ego = world.ego
        v0 = max(float(ego.speed), 0.0)
        limit = world.config.ego_speed_limit
        targets = sorted({f * limit for f in cfg.speed_fractions} | {min(v0, limit)})
        current = self._current_path(world)
        leader_now = self._leader(world, current)
        out = []
        for index in self._reachable_paths(world):
            for offset in self._offsets(world, index):
                leader = self._leader(world, index, offset)
                if index != current and leader_now is not None and (leader is None or leader_now[0] < leader[0]):
                    leader = leader_now  # while changing lane, also keep behind the current lane's leader
                for v_target in targets if offset == 0.0 else targets[-3:]:  # nudges: the three fastest only
                    out.append(self._candidate(world, index, v0, v_target, cfg.comfort_dec, leader, offset))
        out.append(self._candidate(world, current, v0, 0.0, cfg.max_dec, None))
        if self.previous is not None:
            out.append(self._continuation(world, self.previous))
        return out

    def _continuation(self, world: World, previous: Candidate) -> Candidate:
        """The previous decision's trajectory from where the ego is now (one keyframe later), ending with a stop.

        The roll-outs are exact for the ego that follows a candidate, so this keeps a plan that was safe for the
        whole horizon available; without it every candidate of the next decision may start too late to be safe.
        An ego that does not follow its plan exactly (the PID ego lags or runs ahead by up to 2 m) is where it is,
        not where the plan put it: the remaining trajectory is moved to start at the ego's position and speed, or it
        would be judged from a place the ego is not (a continuation 2 m behind the ego looks clear of the car the
        ego is about to hit).
        """
        cfg = self.config
        k = cfg.per_keyframe
        tail = previous.states[k:].copy()
        tail[:, :2] += world.ego.position - tail[0, :2]
        tail[0, 3] = max(float(world.ego.speed), 0.0)
        x, y, heading, speed = tail[-1]
        extra = []
        for _ in range(k):
            new_speed = max(speed - cfg.comfort_dec * cfg.rollout_dt, 0.0)
            step = 0.5 * (speed + new_speed) * cfg.rollout_dt
            x, y, speed = x + step * math.cos(heading), y + step * math.sin(heading), new_speed
            extra.append((x, y, heading, speed))
        states = np.concatenate([tail, np.array(extra)]) if extra else tail
        path = world.paths[previous.path]
        s0 = path.project(states[0, :2])[0]
        s = np.array([path.project(p)[0] for p in states[:, :2]])
        conflict = np.interp(s, path.s, self._conflict(world, previous.path)) > 0.5
        return Candidate(
            path=previous.path,
            states=states,
            progress=float(s[-1] - s0),
            first_acc=float(states[1, 3] - states[0, 3]) / cfg.rollout_dt,
            stall_in_conflict=stall_fraction(conflict, states[:, 3], cfg),
            offset=previous.offset,
        )

    def _offsets(self, world: World, index: int) -> tuple[float, ...]:
        """Lateral offsets to try on a path: 0, plus the nudges to the left while a crowd body stands within
        nudge_look m ahead with its near edge within the ego's half width + clearance of the path's centre."""
        cfg = self.config
        path = world.paths[index]
        s0, _, _ = path.project(world.ego.position)
        for v in world.road.objects:
            if not getattr(v, "crowd", False) or np.linalg.norm(v.position - world.ego.position) > cfg.nudge_look + 5:
                continue
            s, lateral, _ = path.project(v.position)
            half_lat, _ = body_extents(v, path, s)
            if 0.0 < s - s0 < cfg.nudge_look and abs(lateral) - half_lat < EGO_WIDTH / 2 + cfg.clearance:
                return (0.0, *(-n for n in cfg.nudges))
        return (0.0,)

    def _leader(self, world: World, index: int, offset: float = 0.0) -> tuple[float, float] | None:
        """(bumper gap in m, speed along the path) of the nearest road user ahead on a lane path, if any.

        Traffic counts when its centre is within 2.2 m of the path; a crowd body (crowd.py) when its box reaches
        within EGO_WIDTH / 2 + 0.2 m of the ego's corridor at lateral `offset` (so a nudge passes it)."""
        path = world.paths[index]
        s0, _, i0 = path.project(world.ego.position)
        window = path.points[i0 : i0 + int(self.config.radius) + 1]
        if len(window) < 2:
            return None
        best = None
        for v in world.road.vehicles + world.road.objects:
            if v is world.ego or np.linalg.norm(v.position - world.ego.position) > self.config.radius:
                continue
            d = np.linalg.norm(window - v.position, axis=1)
            j = int(np.argmin(d))
            if j == 0:
                continue
            half_lon = 0.5 * v.LENGTH
            if getattr(v, "crowd", False):
                s_j = np.array(path.s[i0 + j])
                t = path.tangent(s_j)
                lateral = float(np.dot(v.position - window[j], np.array([-t[1], t[0]])))
                half_lat, half_lon = body_extents(v, path, s_j)
                if abs(lateral - offset) - half_lat > EGO_WIDTH / 2 + 0.2:
                    continue
            elif d[j] > 2.2:
                continue
            gap = path.s[i0 + j] - s0 - half_lon - 0.5 * ScriptedVehicle.LENGTH
            tangent = path.tangent(np.array(path.s[i0 + j]))
            speed = float(np.dot(v.velocity, tangent)) if hasattr(v, "velocity") else 0.0
            if best is None or gap < best[0]:
                best = (float(gap), speed)
        return best

    def _current_path(self, world: World) -> int:
        if self.target_path < len(world.paths) and self._on_path(world, world.paths[self.target_path], 3.0):
            return self.target_path
        offsets = [abs(p.project(world.ego.position)[1]) for p in world.paths]
        return int(np.argmin(offsets))

    def _on_path(self, world: World, path: Route, max_lateral: float) -> bool:
        s, lateral, _ = path.project(world.ego.position)
        heading = np.array([math.cos(world.ego.heading), math.sin(world.ego.heading)])
        aligned = float(np.dot(path.tangent(np.array(s)), heading)) > 0.8
        return abs(lateral) <= max_lateral and 1.0 < s < path.length - 10.0 and aligned

    def _reachable_paths(self, world: World) -> list[int]:
        current = self._current_path(world)
        out = [current]
        for i, path in enumerate(world.paths):
            if i != current and self._on_path(world, path, 6.0):
                out.append(i)
        return out

    def _cap(self, world: World, index: int) -> np.ndarray:
        """Speed cap (S,) along a path: curvature, the family's limit, and a stop 4 m before the path's end."""
        if index not in self._caps:
            path = world.paths[index]
            cfg = self.config
            cap = np.sqrt(cfg.lateral_acc / np.maximum(path.curvature(), 1e-6))
            cap = np.minimum(cap, world.config.ego_speed_limit)
            cap[path.s > path.length - 4.0] = 0.0
            ds = np.diff(path.s)
            for i in range(len(cap) - 2, -1, -1):  # decelerate into curves and the end in time
                cap[i] = min(cap[i], math.sqrt(cap[i + 1] ** 2 + 2.0 * cfg.comfort_dec * ds[i]))
            self._caps[index] = cap
        return self._caps[index]

    def _candidate(
        self,
        world: World,
        index: int,
        v0: float,
        v_target: float,
        dec: float,
        leader: tuple[float, float] | None,
        offset: float = 0.0,
    ) -> Candidate:
        """Drive along path `index` towards v_target, keeping an IDM gap to `leader` (assumed at constant speed),
        blending to `offset` m right of the path (negative: left; a nudge)."""
        cfg = self.config
        path = world.paths[index]
        cap = self._cap(world, index)
        s0, lateral0, _ = path.project(world.ego.position)
        dt = cfg.rollout_dt
        s = np.zeros(cfg.steps + 1)
        v = np.zeros(cfg.steps + 1)
        s[0], v[0] = s0, v0
        for t in range(cfg.steps):
            acc = float(np.clip(v_target - v[t], -dec, cfg.max_acc))
            if leader is not None:
                gap = leader[0] + leader[1] * t * dt - (s[t] - s0)
                acc = max(acc + idm_gap_acc(v[t], leader[1], gap, cfg), -cfg.max_dec)
            ahead = float(np.interp(s[t] + v[t] * dt, path.s, cap))
            v[t + 1] = float(np.clip(v[t] + acc * dt, max(v[t] - cfg.max_dec * dt, 0.0), max(ahead, 0.0)))
            v[t + 1] = min(v[t + 1], max(v[t] + cfg.max_acc * dt, 0.0))
            s[t + 1] = s[t] + 0.5 * (v[t] + v[t + 1]) * dt
        lateral = offset + lateral_profile(s - s0, lateral0 - offset, self._lateral_slope(world, path, s0), v0, cfg)
        centre = path.interpolate(s)
        tangent = path.tangent(s)
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], -1)
        xy = centre + lateral[:, None] * normal
        heading = headings(xy, float(world.ego.heading))
        states = np.concatenate([xy, heading[:, None], v[:, None]], 1)
        conflict = np.interp(s, path.s, self._conflict(world, index)) > 0.5
        return Candidate(
            path=index,
            states=states,
            progress=float(s[-1] - s0),
            first_acc=(v[1] - v[0]) / dt,
            stall_in_conflict=stall_fraction(conflict, v, cfg),
            offset=offset,
        )

    def _conflict(self, world: World, index: int) -> np.ndarray:
        """(S,) 1.0 where the ego's box, centred on the path there, overlaps a lane of another road or a crosswalk
        (cached: the crosswalks of an episode do not move)."""
        if index not in self._conflicts:
            path = world.paths[index]
            walks = [c.outline for c in world.crowd.crosswalks]
            zones = conflict_zones(world.road.network, path) | crosswalk_zones(path, walks)
            self._conflicts[index] = zones.astype(np.float64)
        return self._conflicts[index]

    def _lateral_slope(self, world: World, path: Route, s0: float) -> float:
        """d(lateral offset)/d(arc length) of the ego relative to a path now (highway-env sign: + is right)."""
        tangent = path.tangent(np.array(s0))
        relative = world.ego.heading - math.atan2(tangent[1], tangent[0])
        return float(np.clip(math.sin(relative), -0.5, 0.5))

    # - roll-out and cost -

    def rollout(self, world: World, cand: Candidate, release: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Others' BEV boxes (T+1, N, 5) and velocities (T+1, N, 2), highway-env frame, with the ego as a ghost.

        The roll-out does not re-run highway-env's right-of-way rules (RegulatedRoad); vehicles yielding now either
        resume at once (`release`, what YIELD_DURATION = 0 does unless the conflict persists) or keep yielding.
        """
        cfg = self.config
        road = world.road
        near = [
            v
            for v in road.vehicles
            if v is not world.ego and np.linalg.norm(v.position - world.ego.position) < cfg.radius
        ]
        clone, _ = deep_copy_road(road, near)
        ghost = ScriptedVehicle(clone, world.ego.position.copy(), float(world.ego.heading), float(world.ego.speed))
        ghost.set_script(cand.states[1:])
        clone.vehicles.append(ghost)
        others = clone.vehicles[:-1] + [o for o in clone.objects]
        boxes = np.zeros((cfg.steps + 1, len(others), 5))
        vels = np.zeros((cfg.steps + 1, len(others), 2))
        record_boxes(others, boxes[0], vels[0])
        moving = np.array([getattr(o, "crowd", False) and o.speed > 0.0 for o in others], dtype=bool)
        if release:
            release_yielding(clone.vehicles)
        movers = len(clone.vehicles) - 1  # the others' vehicles come first; objects are not stepped here
        boxes[1:, movers:], vels[1:, movers:] = boxes[0, movers:], vels[0, movers:]
        for t in range(cfg.steps):
            for v in clone.vehicles:
                v.act()
            for v in clone.vehicles:
                v.step(cfg.rollout_dt)
            clone.tick += 1
            record_boxes(others[:movers], boxes[t + 1, :movers], vels[t + 1, :movers])
        if moving.any():  # scripted crowd bodies are not stepped here: they go on at constant velocity
            steps = cfg.rollout_dt * np.arange(cfg.steps + 1)[:, None, None]  # (T+1, 1, 1)
            boxes[:, moving, :2] += steps * vels[0][moving][None]
        return boxes, vels

    def optimistic_cost(self, cand: Candidate) -> float:
        """The part of the cost known without a roll-out: -progress, comfort, lane change (a lower bound)."""
        cfg = self.config
        cost = -cfg.w_progress * cand.progress
        cost += cfg.w_acc * cand.first_acc**2 + cfg.w_jerk * (cand.first_acc - self.prev_acc) ** 2
        if cand.path != self.target_path:
            cost += cfg.w_lane_change
        cost += cfg.w_conflict * cand.stall_in_conflict
        cost += cfg.w_nudge * abs(cand.offset)
        return cost

    def score(self, world: World, cand: Candidate) -> float:
        """The candidate's cost (lower is better); see the module docstring.

        While some nearby vehicle is yielding, both of its choices (resume now, keep yielding) are rolled out and the
        worse outcome counts: a yielding car may stop in the ego's path or drive on into it.
        """
        hypotheses = [True]
        if any(getattr(v, "is_yielding", False) for v in world.road.vehicles):
            hypotheses.append(False)
        return self.optimistic_cost(cand) + max(self._interaction_cost(world, cand, h) for h in hypotheses)

    def _interaction_cost(self, world: World, cand: Candidate, release: bool) -> float:
        cfg = self.config
        boxes, vels = self.rollout(world, cand, release)
        if boxes.shape[1] == 0:
            return 0.0
        hit, shortfall, risk = interaction(cand.states, boxes, vels, cfg)
        cost = cfg.w_collision * (2.0 - hit / cfg.steps) if hit is not None else 0.0
        return cost + cfg.w_clearance * shortfall + cfg.w_risk * risk


# --- recorded episodes and their statistics (gamead record) -------------------------------------------------------


@dataclasses.dataclass
class EpisodeResult:
    """What one expert episode did.

    Attributes:
        family: scenario family.
        seed: the world seed.
        collided: the ego touched another road user.
        off_road: the ego left the lanes at some keyframe.
        completion: fraction of the route goal driven, [0, 1].
        keyframes: keyframes driven.
        decisions: expert decisions made.
        seconds: wall seconds the expert spent deciding.
    """

    family: str
    seed: int
    collided: bool
    off_road: bool
    completion: float
    keyframes: int
    decisions: int
    seconds: float


def run_episode(world: World, expert: Expert, seed: int) -> EpisodeResult:
    """Reset the world with `seed` and let the expert drive until the episode is done: the drive `gamead record`
    stores (closed-loop scores of the expert: gamead.sim.closed_loop with the expert planner)."""
    world.reset(seed)
    expert.reset(world)
    decisions, seconds = expert.decisions, expert.seconds
    off_road = False
    while not world.done:
        world.step(expert.plan(world))
        off_road = off_road or world.off_road
    return EpisodeResult(
        family=world.config.family,
        seed=seed,
        collided=world.collided,
        off_road=off_road,
        completion=world.route_completion,
        keyframes=world.keyframe,
        decisions=expert.decisions - decisions,
        seconds=expert.seconds - seconds,
    )


def summarize(results: Sequence[EpisodeResult]) -> dict:
    """Per-family statistics: episodes, collision %, mean route completion %, completed %, decisions/s."""
    out = {}
    for family in dict.fromkeys(r.family for r in results):
        rs = [r for r in results if r.family == family]
        seconds = sum(r.seconds for r in rs)
        out[family] = {
            "episodes": len(rs),
            "collision_pct": 100.0 * float(np.mean([r.collided for r in rs])),
            "completion_pct": 100.0 * float(np.mean([r.completion for r in rs])),
            "completed_pct": 100.0 * float(np.mean([r.completion >= 0.999 for r in rs])),
            "off_road_pct": 100.0 * float(np.mean([r.off_road for r in rs])),
            "mean_keyframes": float(np.mean([r.keyframes for r in rs])),
            "decisions_per_s": float(sum(r.decisions for r in rs) / seconds) if seconds > 0 else float("nan"),
            "collided_seeds": [r.seed for r in rs if r.collided],
        }
    return out


def format_stats(stats: dict) -> str:
    """A markdown table of summarize()'s output."""
    lines = [
        "| family | episodes | collision % | route completion % | completed % | off-road % | decisions/s |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for family, s in stats.items():
        lines.append(
            f"| {family} | {s['episodes']} | {s['collision_pct']:.1f} | {s['completion_pct']:.1f} | "
            f"{s['completed_pct']:.1f} | {s['off_road_pct']:.1f} | {s['decisions_per_s']:.1f} |"
        )
    return "\n".join(lines)


def episode_seed(seed: int, family: str, index: int) -> int:
    """The world seed of episode `index` of a family (recording and evaluation share it)."""
    family_id = FAMILIES.index(family)
    return int(np.random.SeedSequence([seed, family_id, index]).generate_state(1)[0])
