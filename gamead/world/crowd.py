"""The crowd of a world: parked vehicles, roadside works, work zones, pedestrians and riders, and where they go.

The crowd is scaled by WorldConfig.density and lives in highway-env's frame (x right, y down, + lateral = right of
travel); its members are `CrowdBody` road objects, static or simply scripted (how they move and react to traffic:
crowd_behaviour.py), never IDM vehicles, which keeps it cheap.

Where it goes. Every kerb of the road network (kerbs.py: a straight lane's right edge that borders the road side)
has a parking band (PARKING_BAND m, road surface) and a sidewalk (SIDEWALK_WIDTH m) beyond it; only kerb stretches
within kerbs.CROWD_REACH m of the ego's route are populated. Per 100 m of kerb at density 1 a family's `CrowdMix`
says how many of each kind appear (Poisson counts, from the crowd's own random stream, so the traffic of a seed is
the same at every density); density 0 adds nothing at all, and the world is then exactly the one without a crowd.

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
- Pedestrians: walkers on the sidewalks (a quarter stand still) and crossers at crosswalks (one at each junction
  approach, plus mid-block ones), careful (85 %) or careless (CARELESS_SHARE).
- Riders: bicycles and motorcycles along the lane's right edge (inside the lane, clear of a centred car); new ones
  enter at kerb starts, and they leave at a kerb's end.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.road.road import Road
from highway_env.vehicle.kinematics import Vehicle

from gamead.types import AGENT_CLASSES
from gamead.world.crowd_behaviour import CAREFUL_GAP, CARELESS_GAP, Crosser, CrowdBody, Rider, Walker
from gamead.world.kerbs import Kerb, ends_at_junction, far_edge, kerbs_of, lanes_beside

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
CARELESS_SHARE = 0.15
"""Share of crossers that are careless."""
CROSSWALK_WIDTH = 3.0
"""Metres of crosswalk along the road."""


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


# --- the crowd ----------------------------------------------------------------------------------------------------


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
    """The crowd bodies of one episode on its road: placed once (`populate`), moved every simulation step (`step`:
    their crowd_behaviour motions, to which the Crowd is the Surroundings: its road, random stream and crossers),
    riders coming and going at keyframes (`keyframe`); and what the renderer and the map need of it (sidewalks,
    parking bands, crosswalks, in highway-env's frame)."""

    def __init__(self, road: Road, density: float, mix: CrowdMix, seed: int):
        self.road = road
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
        """The bodies that cross at crosswalks (Crosser motions), waiting or on the road."""
        return [b for b in self.bodies if isinstance(b.motion, Crosser)]

    def populate(self, route_points: np.ndarray, ego: Vehicle) -> None:
        """Place the episode's crowd on the kerbs within reach of the ego's route, `route_points` (P, 2) in
        highway-env's frame: nothing within 10 m of the ego, nothing at all at density 0."""
        if self.density <= 0.0:
            return
        self.kerbs = [k for k in kerbs_of(self.road.network, route_points) if k.populated[0] < k.populated[1]]
        self._crosswalks()
        for kerb in self.kerbs:
            self._surfaces(kerb)
            self._roadside_works(kerb)
            self._parked(kerb)
            self._pedestrians(kerb)
        self._work_zones(ego)
        for kerb in self.kerbs:
            self._riders(kerb, initial=True)
        self.bodies = [b for b in self.bodies if np.linalg.norm(b.position - ego.position) > 10.0]
        self.road.objects.extend(self.bodies)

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
            self.road.objects.remove(b)
        before = len(self.bodies)
        for kerb in self.kerbs:
            if self.rng.uniform() < 0.1 * self.mix.riders * self.density:
                self._riders(kerb, initial=False)
        self.road.objects.extend(self.bodies[before:])

    # - placement -

    def _count(self, rate: float, length: float) -> int:
        return int(self.rng.poisson(max(rate * self.density * length / 100.0, 0.0)))

    def _add(self, position, heading: float, cls: int, traffic_sees: bool = False) -> CrowdBody:
        size = np.asarray(CLASS_SIZE[cls]) * self.rng.uniform(0.95, 1.05)
        body = CrowdBody(self.road, position, heading, cls, size, traffic_sees)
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
            if self.mix.junction_crossings and hi >= kerb.length - 1.0 and ends_at_junction(self.road.network, kerb):
                spots.append(kerb.length - CROSSWALK_WIDTH / 2.0 - 0.5)
            spots += list(
                self.rng.uniform(max(lo, 15.0), min(hi, kerb.length - 15.0), self._count(self.mix.mid_block, hi - lo))
            )
            for s in spots:
                self._crosswalk(kerb, float(s))

    def _crosswalk(self, kerb: Kerb, s: float) -> None:
        near = kerb.point(s, 0.0)
        far = far_edge(self.kerbs, kerb, near)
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

    def _work_zones(self, ego: Vehicle) -> None:
        """floor(work_zones x density) zones, plus one more with the fractional part as its chance."""
        expected = self.mix.work_zones * self.density
        for _ in range(int(expected) + int(self.rng.uniform() < expected - int(expected))):
            multi = [k for k in self.kerbs if lanes_beside(self.road.network, k) > 1]
            if multi:
                self._lane_closure(ego)
            elif self.kerbs:
                self._kerb_zone(self.kerbs[int(self.rng.integers(len(self.kerbs)))])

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

    def _lane_closure(self, ego: Vehicle) -> None:
        """A barrier across one lane and cones along its centre for 30-45 m, 70-150 m ahead of the ego on its road."""
        road = self.road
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
