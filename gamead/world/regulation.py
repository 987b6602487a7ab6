"""Right of way at a junction: highway-env's RegulatedRoad rules, with who-yields decided so that no cycle can form.

highway-env's RegulatedRoad (every 0.5 s) finds pairs of vehicles whose constant-speed predictions over 3 s overlap
and makes one of them yield (target speed 0 until the next check): the one on the lower-priority lane, or on equal
priority the one behind. That choice ignores where the two are. A car turning left inside the junction yields to the
oncoming car, which is stuck behind it because the turner stands in its lane (the turner is its IDM leader): neither
moves again until the constant-speed predictions happen to stop overlapping, and the pair, stopping and creeping,
blocks the junction for everyone else (the city family's time-outs, seed 20014); a car that has entered the junction
stops in it for one still outside. Here the yielding vehicle of a conflicting pair is, by the first rule that applies:

1. the other one, when exactly one of the two stands in the other's way (part of its box on the other's lane, up to
   IN_THE_WAY_REACH m ahead of it): it must clear the way; made to stop there it is a deadlock (the other is stuck
   behind it) or a crash (highway-env's IDM sees a leader by its centre only);
2. the one that is not committed, when the other is: a vehicle is committed when it is inside the junction, or so
   close to it that it cannot stop before it at COMMIT_DECELERATION (a vehicle that has entered clears the junction;
   one that cannot stop short of it is not asked to stop inside it);
3. the later one to become committed, when both are (first in, first out);
4. highway-env's own choice (lane priority, then the one behind).

Releasing is highway-env's (YIELD_DURATION 0: a yielding vehicle gets its lane's speed limit back at the next check,
and yields again if the conflict persists). Only highway-env ControlledVehicles yield; the ego never does (it is
scripted), but rule 2 makes traffic that can still stop outside the junction yield to an ego inside it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
from highway_env import utils
from highway_env.road.regulation import RegulatedRoad
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle

IN_THE_WAY_REACH = 15.0
"""Metres ahead of a vehicle on its lane within which another vehicle's box is in its way (rule 1)."""
COMMIT_DECELERATION = 3.0
"""m/s^2: a vehicle that cannot stop before the junction braking at this (the intersection traffic's comfortable
deceleration, highway-env's COMFORT_ACC_MIN there) is committed to it."""


@dataclasses.dataclass(frozen=True)
class JunctionRules:
    """The right-of-way check of a RegulatedRoad (call it with the road in place of road.enforce_road_rules()).

    Attributes:
        inside: lane index -> whether the lane lies inside the junction (the family says; Family.inside_junction).
    """

    inside: Callable[[tuple], bool]

    def __call__(self, road) -> None:
        release(road)
        self.stamp(road)
        vehicles = road.vehicles
        predictions = Predictions()
        for i in range(len(vehicles) - 1):
            for j in range(i + 1, len(vehicles)):
                if conflict_possible(vehicles[i], vehicles[j], predictions):
                    make_yield(self.yielder(road, vehicles[i], vehicles[j]))
                    predictions.clear()  # a yielding vehicle predicts another path (and may change its neighbours')

    def stamp(self, road) -> None:
        """Give each committed vehicle the check count at which it became committed (`committed_at`; None when it is
        not committed)."""
        for v in road.vehicles:
            if not self.committed(road, v):
                v.committed_at = None
            elif getattr(v, "committed_at", None) is None:
                v.committed_at = road.steps

    def yielder(self, road, a, b):
        """Which of two conflicting vehicles yields (rules 1-4 of the module docstring)."""
        a_blocks, b_blocks = in_the_way(a, b), in_the_way(b, a)
        if a_blocks != b_blocks:
            return b if a_blocks else a
        at_a, at_b = getattr(a, "committed_at", None), getattr(b, "committed_at", None)
        if (at_a is None) != (at_b is None):
            return a if at_a is None else b
        if at_a is not None and at_a != at_b:
            return a if at_a > at_b else b
        return RegulatedRoad.respect_priorities(a, b)

    def committed(self, road, vehicle) -> bool:
        """Inside the junction, or on a lane into it with its front closer to the junction than its stopping
        distance v^2 / (2 COMMIT_DECELERATION)."""
        lane_index = getattr(vehicle, "lane_index", None)
        if not lane_index:
            return False
        if self.inside(lane_index):
            return True
        following = next_on_route(road.network, lane_index, getattr(vehicle, "route", None), vehicle.position)
        if following is None or not self.inside(following):
            return False
        lane = road.network.get_lane(lane_index)
        to_junction = lane.length - lane.local_coordinates(vehicle.position)[0] - vehicle.LENGTH / 2
        return to_junction < max(float(vehicle.speed), 0.0) ** 2 / (2.0 * COMMIT_DECELERATION)


CONFLICT_TIMES = np.arange(0.25, 3.0, 0.25)
"""Seconds ahead at which two vehicles' constant-speed predictions are compared (RegulatedRoad.is_conflict_possible's
horizon 3 s and step 0.25 s)."""


class Predictions:
    """Each vehicle's constant-speed prediction over CONFLICT_TIMES, made once per right-of-way check instead of once
    per pair (highway-env deep-copies the whole road for every prediction). A prediction reads only the road's
    current state, which nothing changes between two yields: `clear()` after each one keeps every result exact."""

    def __init__(self) -> None:
        self._made: dict[int, tuple[list[np.ndarray], list[float]]] = {}

    def __call__(self, vehicle) -> tuple[list[np.ndarray], list[float]]:
        key = id(vehicle)
        if key not in self._made:
            self._made[key] = vehicle.predict_trajectory_constant_speed(CONFLICT_TIMES)
        return self._made[key]

    def clear(self) -> None:
        self._made.clear()


def conflict_possible(v1, v2, predictions: Predictions) -> bool:
    """RegulatedRoad.is_conflict_possible on cached predictions: whether the two boxes, lengthened 1.5x and narrowed
    to 0.9x, overlap at some predicted time."""
    positions_1, headings_1 = predictions(v1)
    positions_2, headings_2 = predictions(v2)
    for position_1, heading_1, position_2, heading_2 in zip(positions_1, headings_1, positions_2, headings_2):
        if np.linalg.norm(position_2 - position_1) > v1.LENGTH:  # highway-env's spherical pre-check
            continue
        if utils.rotated_rectangles_intersect(
            (position_1, 1.5 * v1.LENGTH, 0.9 * v1.WIDTH, heading_1),
            (position_2, 1.5 * v2.LENGTH, 0.9 * v2.WIDTH, heading_2),
        ):
            return True
    return False


def in_the_way(vehicle, other, reach: float = IN_THE_WAY_REACH) -> bool:
    """Whether some part of `vehicle`'s box (a corner or its centre) lies on `other`'s lane, within `reach` m ahead
    of `other`: `other` would drive into it. (highway-env's IDM sees a leader by its centre only, so a car whose
    rear sticks into a lane is not braked for; it must not be the one that stops.)"""
    lane = getattr(other, "lane", None)
    if lane is None:
        return False
    s_other = lane.local_coordinates(other.position)[0]
    c, si = math.cos(vehicle.heading), math.sin(vehicle.heading)
    along, across = np.array([c, si]) * vehicle.LENGTH / 2, np.array([-si, c]) * vehicle.WIDTH / 2
    for point in (vehicle.position, *(vehicle.position + i * along + j * across for i in (-1, 1) for j in (-1, 1))):
        s, lateral = lane.local_coordinates(point)
        if abs(lateral) < lane.width_at(s) / 2 and 0.0 < s - s_other < reach:
            return True
    return False


def release(road) -> None:
    """highway-env's release with YIELD_DURATION 0: every yielding vehicle gets its lane's speed limit back."""
    for v in road.vehicles:
        if getattr(v, "is_yielding", False):
            v.target_speed = v.lane.speed_limit
            v.is_yielding = False


def make_yield(vehicle) -> None:
    """Stop a highway-env ControlledVehicle until the next check (others, e.g. the scripted ego, do not yield)."""
    if isinstance(vehicle, ControlledVehicle) and not isinstance(vehicle, MDPVehicle):
        vehicle.target_speed = 0
        vehicle.is_yielding = True
        vehicle.yield_timer = 0


def install_junction_rules(road, inside: Callable[[tuple], bool]) -> None:
    """Make physics_step enforce JunctionRules on a RegulatedRoad (other roads have no right-of-way check)."""
    if isinstance(road, RegulatedRoad):
        road.junction_rules = JunctionRules(inside)


def next_on_route(network, lane_index: tuple, route, position: np.ndarray) -> tuple | None:
    """The lane a vehicle takes after `lane_index` (RoadNetwork.next_lane on a copy of its route, which next_lane
    would shorten), or None when the route does not go on from that lane (the vehicle is off its route's lanes,
    e.g. its closest lane is a neighbouring junction lane; next_lane would log a warning)."""
    route = list(route or [])
    if route and route[0][:2] == lane_index[:2]:
        route.pop(0)
    if route and route[0][0] != lane_index[1]:
        return None
    return network.next_lane(lane_index, route=route, position=position)
