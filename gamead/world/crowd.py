"""The crowd of a world (issue 15): parked vehicles, work zones, pedestrians and riders, scaled by WorldConfig.density.

Everything here lives in highway-env's frame (x right, y down, + lateral = right of travel) and is added to the road
as `CrowdBody` objects (highway-env RoadObjects, so the ego's collisions with them are highway-env's own test and the
expert's roll-outs see them), never as IDM vehicles: the crowd is static or simply scripted, which keeps it cheap.

Where it goes. Every straight lane whose right edge is a road edge (a continuous line) gives a `Kerb`: beyond its
edge lie a parking band (PARKING_BAND m, road surface) and a sidewalk (SIDEWALK_WIDTH m); only kerb stretches within
CROWD_REACH m of the ego's route are populated. Per 100 m of kerb at density 1 a family's `CrowdMix` says how many of
each kind appear (Poisson counts, from the crowd's own random stream, so the traffic of a seed is the same at every
density); density 0 adds nothing at all, and the world is then exactly the one without a crowd.

- Parked vehicles: car, truck, bus, trailer or construction vehicle at nuScenes' mean sizes (CLASS_SIZE, +-5 %),
  parallel to the kerb in the parking band; a share (`partly_in_lane`) stands 0.3-0.7 m into the lane (the ego must
  nudge around; a centred IDM car or truck still passes). None within 6 m of a crossing or 8 m of a kerb's ends.
  Parked two-wheelers (bicycle, motorcycle) stand on the sidewalk.
- Roadside works: rows of 4-8 barriers end to end along the outer edge of the parking band, with cones in front
  of every other one (a site behind the kerb, or barriers stored at the roadside, as nuScenes' streets are lined
  with them). They stand off the lane, so nobody has to avoid them, and keep the parked vehicles out of their
  stretch; they are what makes barriers and cones a large share of a street's boxes.
- Work zones: on one-lane roads cones stand 0.3-0.6 m into the lane along 12-18 m of kerb, with barriers beside them
  (the ego nudges); on multi-lane roads a barrier and a line of cones close one whole lane for 30-45 m (the ego and
  the traffic change lane, or stop).
- Pedestrians: walkers on the sidewalks (1.0-1.5 m/s, turning at a kerb's end; a quarter stand still) and crossers
  at crosswalks (one at each junction approach, plus mid-block ones). A crosser waits at the kerb, then crosses when
  no vehicle (the ego included) would reach the crosswalk within its accepted gap (straight on, or heading for it
  at its speed, which catches a car turning towards it), none stands on it and none waits
  for it (waits_for: that vehicle goes first): a careful crosser (85 %) wants CAREFUL_GAP s, a careless one (15 %)
  only CARELESS_GAP s; once on the road it walks on at its pace, stopping while a vehicle's box (grown by
  BLOCK_MARGIN) covers its next step and walking around that vehicle once it has stood still for DETOUR_AFTER s
  (detour_around), and on the far side it waits again (8-25 s) before crossing back. That is how pedestrians react
  to the ego: through the gap rule; sidewalk walkers ignore it.
- Riders: bicycles (3-5 m/s) and motorcycles (5-8 m/s) along the lane's right edge (inside the lane, clear of a
  centred car), stopping for a crosser ahead of them, leaving at the kerb's end; new ones enter at kerb starts.

IDM traffic sees a crowd body as a leader only where it would block a centred car (`traffic_sees`: crossing
pedestrians, cones closing a lane); it never crashes into the crowd (speedups.physics_step checks crowd collisions
for the ego only), which keeps IDM's own pile-ups out of it.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from highway_env.road.lane import LineType, StraightLane
from highway_env.vehicle.objects import RoadObject

from gamead.types import AGENT_CLASSES

if TYPE_CHECKING:
    from gamead.world.world import World

_C = {name: i for i, name in enumerate(AGENT_CLASSES)}
CLASS_SIZE: dict[int, tuple[float, float, float]] = {
    _C["car"]: (4.63, 1.97, 1.74),
    _C["truck"]: (6.93, 2.51, 2.84),
    _C["construction_vehicle"]: (6.37, 2.85, 3.19),
    _C["bus"]: (10.5, 2.94, 3.47),
    _C["trailer"]: (12.29, 2.90, 3.87),
    _C["barrier"]: (0.50, 2.53, 0.98),
    _C["motorcycle"]: (2.11, 0.77, 1.47),
    _C["bicycle"]: (1.70, 0.60, 1.28),
    _C["pedestrian"]: (0.73, 0.67, 1.77),
    _C["traffic_cone"]: (0.41, 0.41, 1.07),
}
"""(length, width, height) in metres per class: about nuScenes' mean annotated box sizes (length along the heading;
a barrier is long across its heading)."""
PARKED_MIX = ((_C["car"], 0.74), (_C["truck"], 0.09), (_C["bus"], 0.06), (_C["trailer"], 0.05),
              (_C["construction_vehicle"], 0.06))  # fmt: skip
"""Classes of parked vehicles and their shares."""
PARKING_BAND = 2.6
"""Metres of parking band between a lane's right edge and the sidewalk."""
SIDEWALK_WIDTH = 2.4
"""Metres of sidewalk beyond the parking band."""
BARRIER_OFFSET = PARKING_BAND - 0.4
"""Metres beyond the lane edge of a roadside barrier row's centre line (the parking band's outer edge)."""
CONE_OFFSET = 0.7
"""Metres beyond the lane edge of the cones in front of a roadside barrier row (off the lane)."""
CROWD_REACH = 130.0
"""Kerb stretches farther than this from every route point stay empty (metres)."""
CAREFUL_GAP = 4.0
"""Seconds a careful crosser wants before any vehicle reaches the crosswalk."""
CARELESS_GAP = 1.5
"""Seconds a careless crosser accepts."""
CARELESS_SHARE = 0.15
"""Share of crossers that are careless."""
CROSSWALK_WIDTH = 3.0
"""Metres of crosswalk along the road."""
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


@dataclasses.dataclass(frozen=True)
class CrowdMix:
    """How many of each kind per 100 m of populated kerb at density 1 (Poisson means), and work zones per episode.

    Attributes:
        parked: parked vehicles.
        partly_in_lane: share of parked vehicles standing partly in the lane.
        two_wheelers: parked bicycles and motorcycles on the sidewalk.
        walkers: pedestrians on the sidewalk.
        crossers: pedestrians per crosswalk.
        mid_block: mid-block crosswalks per 100 m of kerb of a straight road.
        junction_crossings: a crosswalk at the end of each approach (a kerb whose lane ends at a junction).
        riders: bicycles and motorcycles riding at the lane edge (and the chance per keyframe and kerb / 10 that
            a new one enters).
        work_zones: work zones per episode.
        roadside_works: rows of barriers (with cones) along the parking band's outer edge.
    """

    parked: float = 0.0
    partly_in_lane: float = 0.0
    two_wheelers: float = 0.0
    walkers: float = 0.0
    crossers: float = 0.0
    mid_block: float = 0.0
    junction_crossings: bool = False
    riders: float = 0.0
    work_zones: float = 0.0
    roadside_works: float = 0.0


URBAN = CrowdMix(parked=7.0, partly_in_lane=0.15, two_wheelers=1.0, walkers=1.1, crossers=1.2, mid_block=0.25,
                 junction_crossings=True, riders=0.5, work_zones=1.0, roadside_works=0.5)  # fmt: skip
"""Streets: the full mix."""
MOTORWAY = CrowdMix(parked=0.15, work_zones=1.0)
"""Motorways: a broken-down vehicle on the shoulder now and then, and a lane closure; nobody on foot."""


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


@dataclasses.dataclass
class Kerb:
    """The right edge of a straight lane that borders the road side (highway-env frame).

    Attributes:
        lane_index: the lane.
        start: (2,) the edge point at the lane's start.
        direction: (2,) unit vector along the lane.
        outward: (2,) unit vector off the road (the lane's + lateral).
        length: metres.
        half_width: half the lane width.
        populated: (lo, hi) arc lengths within CROWD_REACH of the route (lo > hi when none).
    """

    lane_index: tuple
    start: np.ndarray
    direction: np.ndarray
    outward: np.ndarray
    length: float
    half_width: float
    populated: tuple[float, float]

    def point(self, s: float, off: float) -> np.ndarray:
        """The point at arc length s and `off` metres beyond the lane edge (negative: into the lane)."""
        return self.start + s * self.direction + off * self.outward

    @property
    def heading(self) -> float:
        return math.atan2(self.direction[1], self.direction[0])


def kerbs_of(network, route_points: np.ndarray) -> list[Kerb]:
    """Every kerb of the network (straight lanes >= 15 m with a continuous right line), with its populated range."""
    out = []
    probe = route_points[:: max(1, len(route_points) // 200)]
    for a, to_dict in network.graph.items():
        for b, lanes in to_dict.items():
            for i, lane in enumerate(lanes):
                if type(lane) is not StraightLane or lane.length < 15.0:
                    continue
                if lane.line_types[1] not in (LineType.CONTINUOUS, LineType.CONTINUOUS_LINE):
                    continue
                half = lane.width / 2.0
                start = lane.start + half * lane.direction_lateral
                s = np.arange(0.0, min(lane.length, 2000.0), 5.0)
                pts = start + s[:, None] * lane.direction
                d = np.linalg.norm(pts[:, None] - probe[None], axis=-1).min(1)
                near = s[d <= CROWD_REACH]
                span = (float(near.min()), float(min(near.max() + 5.0, lane.length))) if len(near) else (1.0, 0.0)
                out.append(Kerb((a, b, i), start, lane.direction.copy(), lane.direction_lateral.copy(),
                                float(min(lane.length, 2000.0)), half, span))  # fmt: skip
    return out


# --- motions ------------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Walker:
    """Walks along a sidewalk line at `speed`, turning back at its ends."""

    kerb: Kerb
    s: float
    off: float
    speed: float
    sign: float

    def step(self, body: CrowdBody, crowd: Crowd, dt: float) -> None:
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

    def step(self, body: CrowdBody, crowd: Crowd, dt: float) -> None:
        if not self.crossing:
            body.speed = 0.0
            self.wait -= dt
            if self.wait <= 0.0 and gap_allows(self.ends, crowd.world.road.vehicles, self.gap):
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
            self.wait = float(crowd.rng.uniform(8.0, 25.0))
            return
        step = body.position + delta / dist * self.speed * dt
        blocker = blocking(step, crowd.world.road.vehicles, origin=body.position)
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

    def step(self, body: CrowdBody, crowd: Crowd, dt: float) -> None:
        ahead = [
            c.position
            for c in crowd.crossers
            if c.motion.crossing
            and 0.0 < float(np.dot(c.position - body.position, self.kerb.direction)) < 6.0 + body.LENGTH / 2
            and abs(float(np.dot(c.position - body.position, self.kerb.outward))) < 1.5
        ]
        body.speed = 0.0 if ahead else self.speed
        self.s += body.speed * dt
        self.done = self.s > self.kerb.length - 1.0
        body.position = self.kerb.point(self.s, self.off)
        body.heading = self.kerb.heading


def blocked(point: np.ndarray, vehicles: Sequence, margin: float = BLOCK_MARGIN) -> bool:
    """True when some vehicle's box, grown by `margin` m, contains `point` (highway-env frame)."""
    return blocking(point, vehicles, margin) is not None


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


# --- the crowd ------------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Crosswalk:
    """A crosswalk: its two waiting points (highway-env frame) and its outline (4, 2) on the road."""

    ends: tuple[np.ndarray, np.ndarray]
    outline: np.ndarray


STANDING_CLEARANCE = 8.0
"""Metres kept free of parked vehicles and roadside works at each end of a kerb (the junction mouths)."""


def _standing_span(kerb: Kerb) -> tuple[float, float] | None:
    """The part of the kerb's populated span where bodies may stand (parked vehicles, roadside works): the span less
    STANDING_CLEARANCE at each end of the kerb; None when nothing is left."""
    lo, hi = kerb.populated
    lo, hi = max(lo, STANDING_CLEARANCE), min(hi, kerb.length - STANDING_CLEARANCE)
    return (lo, hi) if hi > lo else None


class Crowd:
    """The crowd bodies of one episode and what the renderer and the map need of them (sidewalks, crosswalks)."""

    def __init__(self, world: World, density: float, mix: CrowdMix, seed: int):
        self.world = world
        self.density = density
        self.mix = mix
        self.rng = np.random.default_rng([int(seed), 15])
        self.bodies: list[CrowdBody] = []
        self.kerbs: list[Kerb] = []
        self.crosswalks: list[Crosswalk] = []
        self.sidewalks: list[np.ndarray] = []
        self.parking: list[np.ndarray] = []

    @property
    def crossers(self) -> list[CrowdBody]:
        return [b for b in self.bodies if isinstance(b.motion, Crosser)]

    def populate(self) -> None:
        """Place the episode's crowd (nothing at density 0)."""
        if self.density <= 0.0:
            return
        self.kerbs = [
            k for k in kerbs_of(self.world.road.network, self.world.route.points) if k.populated[0] < k.populated[1]
        ]
        self._crosswalks()
        for kerb in self.kerbs:
            self._surfaces(kerb)
            self._roadside_works(kerb)
            self._parked(kerb)
            self._pedestrians(kerb)
        self._work_zones()
        for kerb in self.kerbs:
            self._riders(kerb, initial=True)
        ego = self.world.ego.position
        self.bodies = [b for b in self.bodies if np.linalg.norm(b.position - ego) > 10.0]
        self.world.road.objects.extend(self.bodies)

    def step(self, dt: float) -> None:
        """Move the scripted bodies by one simulation step."""
        for body in self.bodies:
            if body.motion is not None:
                body.motion.step(body, self, dt)

    def keyframe(self) -> None:
        """After a keyframe: riders that reached their kerb's end leave, new riders may enter."""
        if self.density <= 0.0:
            return
        gone = [b for b in self.bodies if isinstance(b.motion, Rider) and b.motion.done]
        for b in gone:
            self.bodies.remove(b)
            self.world.road.objects.remove(b)
        before = len(self.bodies)
        for kerb in self.kerbs:
            if self.rng.uniform() < 0.1 * self.mix.riders * self.density:
                self._riders(kerb, initial=False)
        self.world.road.objects.extend(self.bodies[before:])

    # - placement -

    def _count(self, rate: float, length: float) -> int:
        return int(self.rng.poisson(max(rate * self.density * length / 100.0, 0.0)))

    def _add(self, position, heading: float, cls: int, traffic_sees: bool = False) -> CrowdBody:
        size = np.asarray(CLASS_SIZE[cls]) * self.rng.uniform(0.95, 1.05)
        body = CrowdBody(self.world.road, position, heading, cls, size, traffic_sees)
        self.bodies.append(body)
        return body

    def _free(self, position: np.ndarray, radius: float) -> bool:
        """No body and no crosswalk end within `radius` m of a position."""
        near_body = any(np.linalg.norm(b.position - position) < radius for b in self.bodies)
        near_walk = any(min(np.linalg.norm(e - position) for e in c.ends) < radius + 1.0 for c in self.crosswalks)
        return not (near_body or near_walk)

    def _surfaces(self, kerb: Kerb) -> None:
        lo, hi = 0.0, kerb.length
        band = [kerb.point(lo, 0.0), kerb.point(hi, 0.0), kerb.point(hi, PARKING_BAND), kerb.point(lo, PARKING_BAND)]
        outer = PARKING_BAND + SIDEWALK_WIDTH
        walk = [
            kerb.point(lo, PARKING_BAND),
            kerb.point(hi, PARKING_BAND),
            kerb.point(hi, outer),
            kerb.point(lo, outer),
        ]
        self.parking.append(np.array(band))
        self.sidewalks.append(np.array(walk))

    def _parked(self, kerb: Kerb) -> None:
        span = _standing_span(kerb)
        if span is None:
            return
        lo, hi = span
        classes, shares = zip(*PARKED_MIX, strict=True)
        for s in np.sort(self.rng.uniform(lo, hi, self._count(self.mix.parked, hi - lo))):
            cls = int(self.rng.choice(classes, p=np.asarray(shares) / sum(shares)))
            length, width, _ = CLASS_SIZE[cls]
            intrusion = float(self.rng.uniform(0.3, 0.7)) if self.rng.uniform() < self.mix.partly_in_lane else -0.3
            pos = kerb.point(float(s), width / 2.0 - intrusion)
            if self._free(pos, length / 2.0 + 2.5):
                body = self._add(pos, kerb.heading, cls)
                body.parked = True
        for s in self.rng.uniform(lo, hi, self._count(self.mix.two_wheelers, hi - lo)):
            cls = _C["bicycle"] if self.rng.uniform() < 0.6 else _C["motorcycle"]
            pos = kerb.point(float(s), PARKING_BAND + 0.5)
            if self._free(pos, 1.5):
                self._add(pos, kerb.heading + math.pi / 2, cls)

    def _roadside_works(self, kerb: Kerb) -> None:
        """Rows of barriers (long side along the kerb) at the parking band's outer edge, cones in front of every other
        one; a row that would touch another body or a crosswalk end is left out."""
        span = _standing_span(kerb)
        if span is None:
            return
        lo, hi = span
        pitch = CLASS_SIZE[_C["barrier"]][1] + 0.1
        for s0 in self.rng.uniform(lo, hi, self._count(self.mix.roadside_works, hi - lo)):
            row = float(s0) + pitch * np.arange(int(self.rng.integers(4, 9)))
            spots = [kerb.point(float(s), BARRIER_OFFSET) for s in row]
            if row[-1] > hi or not all(self._free(p, pitch) for p in spots):
                continue
            for k, (s, pos) in enumerate(zip(row, spots, strict=True)):
                self._add(pos, kerb.heading + math.pi / 2, _C["barrier"])
                if k % 2 == 0:
                    self._add(kerb.point(float(s), CONE_OFFSET), kerb.heading, _C["traffic_cone"])

    def _pedestrians(self, kerb: Kerb) -> None:
        lo, hi = kerb.populated
        for s in self.rng.uniform(lo, hi, self._count(self.mix.walkers, hi - lo)):
            off = PARKING_BAND + float(self.rng.uniform(0.5, SIDEWALK_WIDTH - 0.5))
            body = self._add(kerb.point(float(s), off), kerb.heading, _C["pedestrian"])
            if self.rng.uniform() >= 0.25:
                sign = float(self.rng.choice([-1, 1]))
                body.motion = Walker(kerb, float(s), off, float(self.rng.uniform(1.0, 1.5)), sign)
                body.speed, body.heading = body.motion.speed, kerb.heading + (0.0 if sign > 0 else math.pi)

    def _riders(self, kerb: Kerb, initial: bool) -> None:
        lo, hi = kerb.populated
        if any(b.motion is None and self._intrudes(b, kerb) for b in self.bodies):
            return
        starts = self.rng.uniform(lo, hi, self._count(self.mix.riders, hi - lo)) if initial else [0.0]
        for s in starts:
            bike = self.rng.uniform() < 0.6
            cls = _C["bicycle"] if bike else _C["motorcycle"]
            off = -0.4 if bike else -0.3
            pos = kerb.point(float(s), off)
            if not self._free(pos, 6.0) and not initial:
                continue
            body = self._add(pos, kerb.heading, cls)
            speed = float(self.rng.uniform(3.0, 5.0) if bike else self.rng.uniform(5.0, 8.0))
            body.motion = Rider(kerb, float(s), off, speed)
            body.speed = speed

    def _intrudes(self, body: CrowdBody, kerb: Kerb) -> bool:
        rel = body.position - kerb.start
        s, off = float(np.dot(rel, kerb.direction)), float(np.dot(rel, kerb.outward))
        return -1.0 < s < kerb.length + 1.0 and off - body.WIDTH / 2.0 < 0.0 and off > -kerb.half_width

    def _crosswalks(self) -> None:
        """One crosswalk at the end of each approach (junction_crossings) and Poisson mid-block ones per kerb."""
        if self.mix.crossers <= 0.0:
            return
        for kerb in self.kerbs:
            lo, hi = kerb.populated
            spots = []
            if self.mix.junction_crossings and hi >= kerb.length - 1.0 and self._ends_at_junction(kerb):
                spots.append(kerb.length - CROSSWALK_WIDTH / 2.0 - 0.5)
            spots += list(
                self.rng.uniform(max(lo, 15.0), min(hi, kerb.length - 15.0), self._count(self.mix.mid_block, hi - lo))
            )
            for s in spots:
                self._crosswalk(kerb, float(s))

    def _ends_at_junction(self, kerb: Kerb) -> bool:
        """The kerb's lane ends where roads branch or bend (not where one straight lane simply goes on)."""
        following = self.world.road.network.graph.get(kerb.lane_index[1], {})
        lanes = [lane for group in following.values() for lane in group]
        return len(following) > 1 or any(type(lane) is not StraightLane for lane in lanes)

    def _crosswalk(self, kerb: Kerb, s: float) -> None:
        near = kerb.point(s, 0.0)
        far = self._far_edge(kerb, near)
        if far is None:
            return
        mid = 0.5 * (near + far)
        if any(np.linalg.norm(0.5 * (c.ends[0] + c.ends[1]) - mid) < 8.0 for c in self.crosswalks):
            return
        across = (far - near) / np.linalg.norm(far - near)
        wait = (near - 1.3 * across, far + 1.3 * across)
        h = 0.5 * CROSSWALK_WIDTH * kerb.direction
        outline = np.array([near - h, near + h, far + h, far - h])
        walk = Crosswalk(wait, outline)
        self.crosswalks.append(walk)
        n = int(self.rng.poisson(self.mix.crossers * self.density))
        for _ in range(n):
            at = int(self.rng.integers(2))
            jitter = float(self.rng.uniform(-1.0, 1.0)) * kerb.direction
            ends = (wait[0] + jitter, wait[1] + jitter)
            body = self._add(ends[at].copy(), kerb.heading, _C["pedestrian"], traffic_sees=True)
            gap = CARELESS_GAP if self.rng.uniform() < CARELESS_SHARE else CAREFUL_GAP
            body.motion = Crosser(
                ends, gap, float(self.rng.uniform(1.0, 1.5)), float(self.rng.uniform(0.0, 6.0)), at=at
            )

    def _far_edge(self, kerb: Kerb, near: np.ndarray) -> np.ndarray | None:
        """The road's other edge straight across from `near` (the nearest other kerb 3-25 m away), if any."""
        best, best_t = None, math.inf
        for other in self.kerbs:
            if other is kerb or float(np.dot(other.outward, kerb.outward)) > -0.9:
                continue
            rel = near - other.start
            s = float(np.dot(rel, other.direction))
            t = float(np.dot(rel, other.outward))  # negative: near lies on the road side of `other`
            if 0.0 <= s <= other.length and 3.0 <= -t <= 25.0 and -t < best_t:
                best, best_t = other.point(s, 0.0), -t
        return best

    def _work_zones(self) -> None:
        """floor(work_zones x density) zones, plus one more with the fractional part as its chance."""
        expected = self.mix.work_zones * self.density
        for _ in range(int(expected) + int(self.rng.uniform() < expected - int(expected))):
            multi = [k for k in self.kerbs if self._lanes_beside(k) > 1]
            if multi:
                self._lane_closure()
            elif self.kerbs:
                self._kerb_zone(self.kerbs[int(self.rng.integers(len(self.kerbs)))])

    def _lanes_beside(self, kerb: Kerb) -> int:
        a, b, _ = kerb.lane_index
        return len(self.world.road.network.graph[a][b])

    def _kerb_zone(self, kerb: Kerb) -> None:
        lo, hi = kerb.populated
        lo, hi = max(lo, 10.0), min(hi, kerb.length - 25.0)
        if hi <= lo:
            return
        s0 = float(self.rng.uniform(lo, hi))
        intrusion = float(self.rng.uniform(0.3, 0.6))
        cone = CLASS_SIZE[_C["traffic_cone"]][1]
        for s in np.arange(s0, s0 + float(self.rng.uniform(12.0, 18.0)), 3.0):
            pos = kerb.point(float(s), cone / 2.0 - intrusion)
            if self._free(pos, 0.8):
                self._add(pos, kerb.heading, _C["traffic_cone"])
            if int((s - s0) / 3.0) % 2 == 0 and self._free(kerb.point(float(s), 0.8), 1.0):
                self._add(kerb.point(float(s), 0.8), kerb.heading + math.pi / 2, _C["barrier"])

    def _lane_closure(self) -> None:
        """A barrier across one lane and cones along its centre for 30-45 m, 70-150 m ahead of the ego on its road."""
        road = self.world.road
        ego = self.world.ego
        a, b, _ = road.network.get_closest_lane_index(ego.position, ego.heading)
        lanes = road.network.graph[a][b]
        if len(lanes) < 2:
            for _a, to in road.network.graph.items():  # the ego starts on a ramp: the first multi-lane road ahead
                for _b, ls in to.items():
                    if len(ls) > 1 and isinstance(ls[0], StraightLane):
                        a, b, lanes = _a, _b, ls
        i = int(self.rng.integers(len(lanes)))
        lane = lanes[i]
        s_ego = float(lane.local_coordinates(ego.position)[0])
        s0 = float(np.clip(s_ego + self.rng.uniform(70.0, 150.0), 20.0, lane.length - 60.0))
        barrier = self._add(lane.position(s0, 0.0), lane.heading_at(s0) + math.pi / 2, _C["barrier"], True)
        barrier.lane_index, barrier.lane = (a, b, i), lane
        for s in np.arange(s0 + 4.0, s0 + float(self.rng.uniform(30.0, 45.0)), 5.0):
            for lat in (-1.0, 1.0) if s == s0 + 4.0 else (0.0,):
                body = self._add(lane.position(float(s), lat), lane.heading_at(s), _C["traffic_cone"], True)
                body.lane_index, body.lane = (a, b, i), lane
