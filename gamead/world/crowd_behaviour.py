"""How the crowd (crowd.py) moves and reacts: its bodies, their scripted motions and the pedestrians' rules.

Everything here lives in highway-env's frame (x right, y down, + lateral = right of travel). A `CrowdBody` is a
highway-env RoadObject (so the ego's collisions with it are highway-env's own test and the expert's roll-outs see
it), never an IDM vehicle; its `motion` is None (it stands) or one of three scripts, stepped at the simulation rate
with what it reads of the episode around it (`Surroundings`: the road's vehicles, the crowd's random stream, the
crossers).

- `Walker`: along the sidewalk at its speed, turning back at the ends of the kerb's populated stretch; it ignores
  traffic.
- `Crosser`: waits at one end of a crosswalk, then crosses when `gap_allows`: no vehicle (the ego included) would
  reach the crosswalk within its accepted gap (straight on at its speed, or heading for it at its speed,
  `heading_for`, which catches a car turning towards it), none stands on it and none waits for it (`waits_for`:
  that vehicle goes first); a careful crosser wants CAREFUL_GAP s, a careless one only CARELESS_GAP s. On the road
  it walks on at its pace, stopping while a vehicle's box grown by BLOCK_MARGIN covers its next step (`blocking`)
  and walking around that vehicle once it has stood still for DETOUR_AFTER s (`detour_around`); on the far side it
  waits again (8-25 s) before crossing back. That is how pedestrians react to the ego: through the gap rule.
- `Rider`: along the lane's right edge at its speed, stopping for a crosser within 6 m ahead, done at the kerb's end.

IDM traffic sees a crowd body as a leader only where it would block a centred car (`traffic_sees`: crossing
pedestrians, cones closing a lane); it never crashes into the crowd (speedups.physics_step checks crowd collisions
for the ego only), which keeps IDM's own pile-ups out of it.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Sequence
from typing import Protocol

import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.objects import RoadObject

from gamead.world.kerbs import Kerb

CAREFUL_GAP = 4.0
"""Seconds a careful crosser wants before any vehicle reaches the crosswalk."""
CARELESS_GAP = 1.5
"""Seconds a careless crosser accepts."""
BLOCK_MARGIN = 0.8
"""A crosser does not step within this many metres of a vehicle's box."""
STANDING_SPEED = 0.1
"""A vehicle slower than this (m/s) stands still (for the crosser's detour and the waiting rule)."""
DETOUR_AFTER = 1.0
"""Seconds a crosser waits for a vehicle that stands still in its way before it walks around it."""
DETOUR_MARGIN = 1.1
"""Metres between a vehicle's box and a crosser walking around it."""
FRONT_DETOUR_COST = 5.0
"""Extra metres a way round in front of a vehicle counts (detour_around)."""
TOWARDS_ANGLE = math.radians(60.0)
"""A vehicle whose velocity points within this angle of the way to a crosswalk heads for it (heading_for)."""
WAITING_SPEED = 3.0
"""A vehicle slower than this (m/s) that faces a crosswalk close by waits for it (waits_for)."""
WAITING_REACH = 8.0
"""Metres from a waiting vehicle's front to the crosswalk line within which crossers let it go first."""


class CrowdBody(RoadObject):
    """A crowd member: a highway-env RoadObject with a class, a 3-D size and an optional scripted motion.

    Attributes (besides RoadObject's): agent_class (AGENT_CLASSES index), HEIGHT (m), parked (a parked vehicle: an
    occluder for agent_num_points), traffic_sees (IDM traffic treats it as a leader), motion (None for a static body).
    """

    crowd = True

    def __init__(self, road, position, heading: float, agent_class: int, size, traffic_sees: bool = False):
        super().__init__(road, position, heading, 0.0)
        self.LENGTH, self.WIDTH, self.HEIGHT = (float(v) for v in size)
        self.diagonal = math.hypot(self.LENGTH, self.WIDTH)
        self.agent_class = int(agent_class)
        self.parked = False
        self.traffic_sees = traffic_sees
        self.motion: Walker | Crosser | Rider | None = None


class Surroundings(Protocol):
    """What a motion reads of the episode around its body (the Crowd is one).

    Attributes:
        road: the highway-env road; its `vehicles` are the traffic and the ego, whom crossers and riders watch.
        rng: the crowd's random stream (a crosser's waits).
        crossers: the crowd's crossing pedestrians (riders stop for them).
    """

    road: Road
    rng: np.random.Generator

    @property
    def crossers(self) -> list[CrowdBody]: ...


# --- motions ------------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Walker:
    """Walks along a sidewalk line at `speed`, turning back at its ends."""

    kerb: Kerb
    s: float
    off: float
    speed: float
    sign: float

    def step(self, body: CrowdBody, around: Surroundings, dt: float) -> None:
        lo, hi = self.kerb.populated
        self.s += self.sign * self.speed * dt
        if self.s > hi or self.s < lo:
            self.sign = -self.sign
            self.s = float(np.clip(self.s, lo, hi))
        body.position = self.kerb.point(self.s, self.off)
        body.heading = self.kerb.heading if self.sign > 0 else self.kerb.heading + math.pi
        body.speed = self.speed


@dataclasses.dataclass
class Crosser:
    """Waits at one end of a crosswalk, crosses when the gap rule allows (see the module docstring), waits again.

    On the road it waits on the spot while a vehicle's grown box (BLOCK_MARGIN) covers its next step; once that
    vehicle has stood still for DETOUR_AFTER s, it walks around it (`detour` waypoints, detour_around).
    """

    ends: tuple[np.ndarray, np.ndarray]
    gap: float
    speed: float
    wait: float
    crossing: bool = False
    at: int = 0
    stuck: float = 0.0
    detour: list[np.ndarray] = dataclasses.field(default_factory=list)

    def step(self, body: CrowdBody, around: Surroundings, dt: float) -> None:
        if not self.crossing:
            body.speed = 0.0
            self.wait -= dt
            if self.wait <= 0.0 and gap_allows(self.ends, around.road.vehicles, self.gap):
                self.crossing = True
            return
        goal = self.ends[1 - self.at]
        target = self.detour[0] if self.detour else goal
        delta = target - body.position
        dist = float(np.linalg.norm(delta))
        body.heading = math.atan2(delta[1], delta[0])
        if dist <= self.speed * dt:
            body.position, body.speed = target.copy(), self.speed
            if self.detour:
                self.detour.pop(0)
                return
            body.speed, self.crossing, self.at = 0.0, False, 1 - self.at
            self.wait = float(around.rng.uniform(8.0, 25.0))
            return
        step = body.position + delta / dist * self.speed * dt
        blocker = blocking(step, around.road.vehicles, origin=body.position)
        if blocker is None:
            body.position, body.speed, self.stuck = step, self.speed, 0.0
            return
        body.speed = 0.0  # a vehicle right ahead: wait on the spot rather than walk into it ...
        standing = abs(float(getattr(blocker, "speed", 0.0))) < STANDING_SPEED
        self.stuck = self.stuck + dt if standing else 0.0
        if self.stuck >= DETOUR_AFTER:  # ... unless it stands still: then walk around it
            self.detour, self.stuck = detour_around(blocker, body.position, goal), 0.0


@dataclasses.dataclass
class Rider:
    """Rides along a kerb at the lane edge; stops for a crosser within 6 m ahead; leaves at the kerb's end."""

    kerb: Kerb
    s: float
    off: float
    speed: float
    done: bool = False

    def step(self, body: CrowdBody, around: Surroundings, dt: float) -> None:
        ahead = [
            c.position
            for c in around.crossers
            if getattr(c.motion, "crossing", False)
            and 0.0 < float(np.dot(c.position - body.position, self.kerb.direction)) < 6.0 + body.LENGTH / 2
            and abs(float(np.dot(c.position - body.position, self.kerb.outward))) < 1.5
        ]
        body.speed = 0.0 if ahead else self.speed
        self.s += body.speed * dt
        self.done = self.s > self.kerb.length - 1.0
        body.position = self.kerb.point(self.s, self.off)
        body.heading = self.kerb.heading


# --- the pedestrians' rules ---------------------------------------------------------------------------------------


def blocking(point: np.ndarray, vehicles: Sequence, margin: float = BLOCK_MARGIN, origin: np.ndarray | None = None):
    """The first vehicle whose box, grown by `margin` m, contains `point` (highway-env frame), or None.

    A step from `origin` that is already inside a vehicle's grown box (the vehicle drove up to the walker) is
    blocked by that vehicle only if it does not lead out of the box (its clearance does not grow).
    """
    for v in vehicles:
        depth = _clearance(v, point)
        if depth < margin and (origin is None or depth <= _clearance(v, origin)):
            return v
    return None


def _clearance(vehicle, point: np.ndarray) -> float:
    """How far (m) a point lies outside a vehicle's box along the box's axes: max(|along| - L/2, |across| - W/2)."""
    along, across = _local(vehicle, point)
    return max(abs(along) - vehicle.LENGTH / 2, abs(across) - vehicle.WIDTH / 2)


def _local(vehicle, point: np.ndarray) -> tuple[float, float]:
    """(along, across) of a point in a vehicle's box frame (along its heading; highway-env frame)."""
    rel = point - vehicle.position
    c, s = math.cos(vehicle.heading), math.sin(vehicle.heading)
    return float(rel[0] * c + rel[1] * s), float(-rel[0] * s + rel[1] * c)


def detour_around(vehicle, start: np.ndarray, goal: np.ndarray, margin: float = DETOUR_MARGIN) -> list[np.ndarray]:
    """Waypoints (highway-env frame) from `start` around a vehicle's box grown by `margin` m, corner by corner, to
    the first corner from which `goal` is in sight (the straight walk to it misses the box grown by BLOCK_MARGIN).

    Of the two ways round, the shorter one, where a way that passes in front of the vehicle counts FRONT_DETOUR_COST
    m more (walking behind a stopped car is what people do: it may drive off).
    """
    a, b = vehicle.LENGTH / 2 + margin, vehicle.WIDTH / 2 + margin
    corners = [(a, b), (-a, b), (-a, -b), (a, -b)]  # (along, across), in order round the box
    c, s = math.cos(vehicle.heading), math.sin(vehicle.heading)
    world = lambda p: vehicle.position + p[0] * np.array([c, s]) + p[1] * np.array([-s, c])  # noqa: E731
    p, q = _local(vehicle, start), _local(vehicle, goal)
    angle = math.atan2(p[1] / b, p[0] / a)
    best, best_cost = [], math.inf
    for turn in (1, -1):
        k = _next_corner(angle, turn)
        way = [corners[k]]
        for _ in range(3):
            if _in_sight(vehicle, corners[k], q):
                break
            k = (k + turn) % 4
            way.append(corners[k])
        points = [p, *way, q]
        cost = sum(math.dist(u, v) for u, v in itertools.pairwise(points))
        cost += FRONT_DETOUR_COST * any(w[0] > 0.0 for w in way)
        if cost < best_cost:
            best, best_cost = [world(w) for w in way], cost
    return best


def _next_corner(angle: float, turn: int) -> int:
    """Index of the first corner (at angles pi/4, 3pi/4, -3pi/4, -pi/4 of the normalised box) met turning from
    `angle` counter-clockwise (turn 1) or clockwise (-1)."""
    marks = np.array([0.25, 0.75, 1.25, 1.75]) * math.pi
    rel = (turn * (marks - angle)) % (2.0 * math.pi)
    return int(np.argmin(np.where(rel < 1e-9, 2.0 * math.pi, rel)))


def _in_sight(vehicle, corner: tuple[float, float], goal: tuple[float, float], samples: int = 24) -> bool:
    """The straight walk from a corner to the goal (both in the box frame) stays out of the BLOCK_MARGIN box."""
    t = np.linspace(0.0, 1.0, samples + 1)[1:, None]
    pts = np.asarray(corner) + t * (np.asarray(goal) - np.asarray(corner))
    depth = np.maximum(np.abs(pts[:, 0]) - vehicle.LENGTH / 2, np.abs(pts[:, 1]) - vehicle.WIDTH / 2)
    return bool((depth >= BLOCK_MARGIN).all())


def gap_allows(ends: Sequence[np.ndarray], vehicles: Sequence, gap: float, reach: float = 60.0) -> bool:
    """True when no vehicle stands within 2 m of the crosswalk line, none waits for it (waits_for) and none would
    cross it within `gap` seconds (straight on at its speed, the line extended by 2 m at both ends; or heading for it,
    heading_for)."""
    a, b = ends
    mid = 0.5 * (a + b)
    along = b - a
    length = float(np.linalg.norm(along))
    u = along / max(length, 1e-9)
    n = np.array([-u[1], u[0]])
    for v in vehicles:
        rel = v.position - mid
        if float(np.linalg.norm(rel)) > reach:
            continue
        offset = float(np.dot(rel, n))
        t_along = abs(float(np.dot(rel, u)))
        if t_along < length / 2 + 2.0 and (abs(offset) < 2.0 + v.LENGTH / 2 or waits_for(v, offset, n)):
            return False
        if heading_for(v, -rel, length / 2.0, gap):
            return False
        closing = -float(np.dot(v.velocity, n)) * math.copysign(1.0, offset)
        if closing <= 0.1:
            continue
        t = (abs(offset) - v.LENGTH / 2) / closing
        hit = rel + t * v.velocity
        if t < gap and abs(float(np.dot(hit, u))) < length / 2 + 2.0:
            return False
    return True


def heading_for(vehicle, to_walk: np.ndarray, half_length: float, gap: float) -> bool:
    """A moving vehicle heads for the crosswalk (its velocity within TOWARDS_ANGLE of the way to the crosswalk's middle,
    `to_walk`) and would reach it within `gap` seconds at its speed, whichever way it then turns: a turning car,
    whose straight-on extrapolation misses the crosswalk, still keeps a careful crosser at the kerb."""
    speed = float(np.linalg.norm(vehicle.velocity))
    dist = float(np.linalg.norm(to_walk))
    if speed <= STANDING_SPEED or dist < 1e-9:
        return False
    towards = float(np.dot(vehicle.velocity, to_walk)) >= math.cos(TOWARDS_ANGLE) * speed * dist
    return towards and (dist - half_length - vehicle.LENGTH / 2.0) / speed < gap


def waits_for(vehicle, offset: float, normal: np.ndarray) -> bool:
    """A vehicle waits for a crosswalk: slower than WAITING_SPEED, facing the crosswalk line and its front within
    WAITING_REACH m of it (`offset`: its centre's signed distance from the line along `normal`). A crosser lets it
    go first, or a stream of crossers could hold a car, and the traffic behind it, for the whole episode."""
    if abs(float(getattr(vehicle, "speed", 0.0))) >= WAITING_SPEED:
        return False
    facing = -math.copysign(1.0, offset) * (
        math.cos(vehicle.heading) * normal[0] + math.sin(vehicle.heading) * normal[1]
    )
    return facing > 0.7 and abs(offset) - vehicle.LENGTH / 2 < WAITING_REACH
