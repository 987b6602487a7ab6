"""Speed-ups of highway-env that keep its outcomes, installed per road (highway-env's classes stay untouched).

- a spatial lane index (LaneGrid) behind RoadNetwork.get_closest_lane_index;
- an IDM leader / follower search limited to NEIGHBOUR_RANGE metres (fast_neighbour_vehicles);
- Road.step with its pairwise collision scan pre-filtered by the same spherical test highway-env starts with
  (physics_step).

Three rules of the crowd (crowd.py) live here too: IDM leader search skips bodies with traffic_sees False, counts the
others only where their box reaches into the lane (not highway-env's 1 m margin beyond it), and crowd bodies collide
with the ego (hits_crowd) only.
"""

from __future__ import annotations

import math
import types

import numpy as np
from highway_env.road.lane import StraightLane


class LaneGrid:
    """A spatial index that makes RoadNetwork.get_closest_lane_index search only the lanes near a position.

    highway-env scans every lane of the network for every vehicle at every step; that scan dominates the expert's
    roll-outs. Cells are `cell` metres wide; a cell lists each lane with a centreline sample within `reach` metres of
    the cell centre. The result equals the full scan whenever the closest lane is nearer than reach - cell / sqrt(2)
    (a lane farther away cannot win: its distance is at least its Euclidean distance); otherwise the full scan runs.
    """

    def __init__(self, network, cell: float = 10.0, reach: float = 25.0, max_length: float = 2000.0):
        self.network = network
        self.cell = cell
        self.safe = reach - cell / math.sqrt(2.0)
        self.full = network.get_closest_lane_index
        samples, owners = [], []
        self.indices: list[tuple] = []
        for _from, to_dict in network.graph.items():
            for _to, lanes in to_dict.items():
                for _id, lane in enumerate(lanes):
                    s = np.arange(0.0, min(float(lane.length), max_length) + 2.0, 2.0)
                    samples.append(np.array([lane.position(v, 0.0) for v in s]))
                    owners.append(np.full(len(s), len(self.indices)))
                    self.indices.append((_from, _to, _id))
        self.points = np.concatenate(samples)
        self.owner = np.concatenate(owners)
        self.reach = reach
        self.cells: dict[tuple[int, int], list[int]] = {}

    def _lanes(self, key: tuple[int, int]) -> list[int]:
        if key not in self.cells:
            centre = (np.array(key) + 0.5) * self.cell
            near = np.linalg.norm(self.points - centre, axis=1) <= self.reach
            self.cells[key] = sorted(set(self.owner[near].tolist()))
        return self.cells[key]

    def closest(self, position: np.ndarray, heading: float | None = None) -> tuple:
        """Same contract as RoadNetwork.get_closest_lane_index."""
        key = (math.floor(position[0] / self.cell), math.floor(position[1] / self.cell))
        best, best_d = None, math.inf
        for i in self._lanes(key):
            index = self.indices[i]
            d = self.network.graph[index[0]][index[1]][index[2]].distance_with_heading(position, heading)
            if d < best_d:
                best, best_d = index, d
        if best is None or best_d >= self.safe:
            return self.full(position, heading)
        return best


NEIGHBOUR_RANGE = 150.0
"""Road users farther than this (m) are not searched as IDM leaders / followers (see fast_neighbour_vehicles)."""


def _positions(road) -> tuple[list, np.ndarray]:
    """(road users IDM traffic sees, their positions (N, 2)), cached until the road's tick changes (positions only
    change in steps). Crowd bodies with traffic_sees False are left out (fast_neighbour_vehicles skips them anyway)."""
    tick = getattr(road, "tick", 0)
    cache = getattr(road, "_position_cache", None)
    if cache is None or cache[0] != tick or cache[1] != len(road.vehicles) + len(road.objects):
        users = road.vehicles + [o for o in road.objects if getattr(o, "traffic_sees", True)]
        pos = np.array([u.position for u in users]).reshape(len(users), 2)
        cache = (tick, len(users), users, pos)
        road._position_cache = cache
    return cache[2], cache[3]


def fast_neighbour_vehicles(road, vehicle, lane_index=None):
    """highway-env's Road.neighbour_vehicles (connected-lane search off), searching only road users within
    NEIGHBOUR_RANGE metres. Leaders farther away change an IDM acceleration by under (s* / 150 m)^2 of its scale."""
    from highway_env.vehicle.objects import Landmark

    lane_index = lane_index or vehicle.lane_index
    if not lane_index:
        return None, None
    lane = road.network.get_lane(lane_index)
    s = lane.local_coordinates(vehicle.position)[0]
    s_front = s_rear = v_front = v_rear = None
    users, pos = _positions(road)
    if not users:
        return None, None
    near = np.flatnonzero(np.abs(pos - vehicle.position).max(axis=1) <= NEIGHBOUR_RANGE)
    if type(lane) is StraightLane:  # the same projection and on_lane test, vectorised
        rel = pos[near] - lane.start
        s_all, lat_all = rel @ lane.direction, rel @ lane.direction_lateral
        on = (np.abs(lat_all) <= lane.width / 2 + 1) & (s_all >= -lane.VEHICLE_LENGTH)
        on &= s_all < lane.length + lane.VEHICLE_LENGTH
        near, s_near = near[on], s_all[on]
    else:
        s_near = None
    for k, i in enumerate(near):
        v = users[i]
        if v is vehicle or isinstance(v, Landmark) or not getattr(v, "traffic_sees", True):
            continue
        if s_near is not None:
            s_v = float(s_near[k])
        else:
            s_v, lat_v = lane.local_coordinates(v.position)
            if not lane.on_lane(v.position, s_v, lat_v, margin=1):
                continue
        if getattr(v, "crowd", False):  # a crowd body counts only where its box reaches into the lane itself
            s_v, lat_v = lane.local_coordinates(v.position)
            if abs(lat_v) - max(v.LENGTH, v.WIDTH) / 2 >= lane.width_at(s_v) / 2:
                continue
        if s <= s_v and (s_front is None or s_v <= s_front):
            s_front, v_front = s_v, v
        if s_v < s and (s_rear is None or s_v > s_rear):
            s_rear, v_rear = s_v, v
    return v_front, v_rear


def install_fast_road(road) -> None:
    """Make a road use fast_neighbour_vehicles (an instance attribute; highway-env's classes are untouched)."""
    road.neighbour_vehicles = types.MethodType(fast_neighbour_vehicles, road)
    road.tick = getattr(road, "tick", 0)


def physics_step(road, dt: float) -> None:
    """Road.step (and RegulatedRoad's rule enforcement) with the pairwise collision scan pre-filtered.

    Pairs are checked in highway-env's order, and only those that pass the same spherical test RoadObject._is_colliding
    starts with (centre distance <= mean diagonal + own speed * dt), so the outcome is the same as Road.step's. A road
    with `junction_rules` (regulation.install_junction_rules) enforces those instead of RegulatedRoad's own.
    """
    from highway_env.road.regulation import RegulatedRoad

    if isinstance(road, RegulatedRoad):
        road.steps += 1
        if road.steps % int(1 / dt / road.REGULATION_FREQUENCY) == 0:
            rules = getattr(road, "junction_rules", None)
            if rules is not None:
                rules(road)
            else:
                road.enforce_road_rules()
    for vehicle in road.vehicles:
        vehicle.step(dt)
    road.tick = getattr(road, "tick", 0) + 1
    vehicles, objects = road.vehicles, road.objects
    if not vehicles:
        return
    pos = np.array([v.position for v in vehicles])  # (N, 2)
    diag = np.array([v.diagonal for v in vehicles])
    reach = diag / 2 + np.array([v.speed for v in vehicles]) * dt
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)  # (N, N)
    close = dist <= reach[:, None] + diag[None] / 2
    obj_close = np.zeros((len(vehicles), len(objects)), dtype=bool)
    if objects:
        opos = np.array([o.position for o in objects])
        odiag = np.array([o.diagonal for o in objects])
        obj_close = np.linalg.norm(pos[:, None] - opos[None], axis=-1) <= reach[:, None] + odiag[None] / 2
        crowd = np.array([getattr(o, "crowd", False) for o in objects])  # crowd bodies collide with the ego only
        obj_close &= ~(crowd[None] & ~np.array([getattr(v, "hits_crowd", False) for v in vehicles])[:, None])
    for i, vehicle in enumerate(vehicles):
        for j in np.flatnonzero(close[i, i + 1 :]) + i + 1:
            vehicle.handle_collisions(vehicles[j], dt)
        for j in np.flatnonzero(obj_close[i]):
            vehicle.handle_collisions(objects[j], dt)


def install_lane_grid(network) -> LaneGrid:
    """Route `network.get_closest_lane_index` through a LaneGrid (an instance attribute; the class is untouched)."""
    grid = LaneGrid(network)
    network.get_closest_lane_index = grid.closest
    return grid
