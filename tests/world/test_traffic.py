"""The world's traffic: IDM vehicles that never reverse or creep while yielding (highway.ForwardIDM), and right of way
at the junction that cannot deadlock (regulation.py)."""

from __future__ import annotations

import numpy as np
import pytest
from highway_env.road.lane import StraightLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from gamead.world import regulation
from gamead.world.families import definition, family_config
from gamead.world.highway import IntersectionIDM, TrafficIDM
from gamead.world.speedups import physics_step
from gamead.world.world import World


def _straight_road() -> Road:
    network = RoadNetwork()
    network.add_lane("a", "b", StraightLane([0.0, 0.0], [500.0, 0.0], speed_limit=30.0))
    return Road(network=network, np_random=np.random.RandomState(0))


def _drive(road: Road, vehicle, steps: int, dt: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Step the road; the vehicle's (speeds, x positions) after each step."""
    speeds, xs = [], []
    for _ in range(steps):
        road.act()
        road.step(dt)
        speeds.append(vehicle.speed)
        xs.append(vehicle.position[0])
    return np.array(speeds), np.array(xs)


def _behind_a_standing_car(cls) -> tuple[Road, IDMVehicle]:
    """A car of class `cls` at 10 m/s, 17 m (bumper to bumper) behind a standing car: it stops inside its jam gap."""
    road = _straight_road()
    follower = cls(road, [0.0, 0.0], 0.0, 10.0, target_speed=20.0)
    road.vehicles = [follower, Vehicle(road, [22.0, 0.0], 0.0, 0.0)]
    return road, follower


def test_an_idm_vehicle_that_stops_inside_its_jam_gap_never_drives_backwards():
    road, car = _behind_a_standing_car(TrafficIDM)
    speeds, xs = _drive(road, car, 60)
    assert speeds.min() >= 0.0 and speeds[-1] == pytest.approx(0.0, abs=1e-9)
    assert np.all(np.diff(xs) >= 0.0) and not car.crashed
    # highway-env's own IDM vehicle, same scene: it reverses (the defect ForwardIDM removes)
    road, car = _behind_a_standing_car(IDMVehicle)
    speeds, xs = _drive(road, car, 60)
    assert speeds.min() < -0.1 and np.any(np.diff(xs) < 0.0)


@pytest.mark.parametrize("cls", [TrafficIDM, IntersectionIDM])
def test_a_yielding_vehicle_at_rest_stays_at_rest(cls):
    road = _straight_road()
    car = cls(road, [50.0, 0.0], 0.0, 0.0)
    car.target_speed = 0.0  # what RegulatedRoad does to a vehicle that yields
    road.vehicles = [car]
    speeds, xs = _drive(road, car, 30)
    assert np.all(speeds == 0.0) and np.all(xs == 50.0)
    # highway-env's own IDM vehicle jitters back and forth (IDM's free-road term is +a at zero speed)
    plain = IDMVehicle(road, [50.0, 0.0], 0.0, 0.0)
    plain.target_speed = 0.0
    road.vehicles = [plain]
    speeds, _ = _drive(road, plain, 30)
    assert speeds.min() < 0.0 < speeds.max()


def test_a_yielding_vehicle_brakes_to_a_stop_without_reversing():
    road = _straight_road()
    car = TrafficIDM(road, [50.0, 0.0], 0.0, 8.0)
    car.target_speed = 0.0
    road.vehicles = [car]
    speeds, xs = _drive(road, car, 40)
    assert speeds.min() >= 0.0 and speeds[-1] == 0.0 and np.all(np.diff(xs) >= 0.0)


# --- the junction ---------------------------------------------------------------------------------------------------


@pytest.fixture()
def junction() -> World:
    """The intersection family's junction, its traffic taken out (the ego stays on its approach, 35+ m out)."""
    world = World(family_config("intersection", spawn_probability=0.0, episode_keyframes=4))
    world.reset(21001)
    world.road.vehicles = [world.ego]
    return world


def _car(world: World, lane: tuple, s: float, speed: float, destination: str) -> IntersectionIDM:
    """An intersection car on `lane` at arc length s, bound for `destination`, wanting the lanes' 10 m/s."""
    car = IntersectionIDM.make_on_lane(world.road, lane, longitudinal=s, speed=speed)
    car.plan_route_to(destination)
    car.target_speed = 10.0
    world.road.vehicles.append(car)
    return car


def _rules(world: World) -> regulation.JunctionRules:
    rules = world.road.junction_rules
    assert isinstance(world.road, RegulatedRoad) and isinstance(rules, regulation.JunctionRules)
    return rules


def test_the_intersection_family_says_which_lanes_are_inside_its_junction():
    family = definition("intersection")
    assert family.inside_junction(("ir0", "il1", 0)) and family.inside_junction(("ir2", "il0", 0))
    assert not family.inside_junction(("o0", "ir0", 0)) and not family.inside_junction(("il1", "o1", 0))
    assert not definition("highway").inside_junction(("0", "1", 0))


def test_a_vehicle_inside_the_junction_does_not_stop_for_one_that_can_still_stop_outside(junction):
    rules = _rules(junction)
    inside = _car(junction, ("ir0", "il1", 0), 2.0, 4.0, "o1")  # turning left (priority 0), just in
    outside = _car(junction, ("o2", "ir2", 0), 90.0, 6.0, "o0")  # oncoming, 7.5 m out at 6 m/s: it can stop
    assert RegulatedRoad.is_conflict_possible(inside, outside)
    assert not regulation.in_the_way(inside, outside) and not regulation.in_the_way(outside, inside)
    assert RegulatedRoad.respect_priorities(inside, outside) is inside  # highway-env: the car inside stops
    junction.road.steps = 5
    rules(junction.road)
    assert outside.is_yielding and not getattr(inside, "is_yielding", False)


def test_a_vehicle_that_cannot_stop_before_the_junction_is_committed(junction):
    rules = _rules(junction)
    fast = _car(junction, ("o3", "ir3", 0), 90.0, 9.0, "o1")  # 7.5 m out: it needs 13.5 m at 3 m/s^2
    slow = _car(junction, ("o1", "ir1", 0), 90.0, 4.0, "o3")  # 7.5 m out: it needs 2.7 m
    leaving = _car(junction, ("il1", "o1", 0), 5.0, 9.0, "o1")  # on an exit
    assert rules.committed(junction.road, fast) and not rules.committed(junction.road, slow)
    assert not rules.committed(junction.road, leaving)
    assert rules.committed(junction.road, _car(junction, ("ir2", "il0", 0), 10.0, 0.0, "o0"))


def _turner_in_the_oncoming_lane(junction: World) -> tuple[IntersectionIDM, IntersectionIDM]:
    """City seed 20014's deadlock: a left-turner standing in the lane of the oncoming car 10 m behind it."""
    turner = _car(junction, ("ir0", "il1", 0), 10.0, 0.0, "o1")
    oncoming = _car(junction, ("ir2", "il0", 0), 3.0, 3.0, "o0")
    assert regulation.in_the_way(turner, oncoming) and not regulation.in_the_way(oncoming, turner)
    assert junction.road.neighbour_vehicles(oncoming, oncoming.lane_index)[0] is turner  # its IDM leader
    assert RegulatedRoad.is_conflict_possible(turner, oncoming)
    return turner, oncoming


def test_a_car_in_another_cars_way_is_not_made_to_yield_to_that_car(junction):
    """highway-env makes the turner yield (lower priority): it stays in the oncoming car's way, which cannot pass."""
    rules = _rules(junction)
    turner, oncoming = _turner_in_the_oncoming_lane(junction)
    assert RegulatedRoad.respect_priorities(turner, oncoming) is turner
    turner.committed_at, oncoming.committed_at = 9, 3  # the oncoming car entered first: rule 1 still decides
    assert rules.yielder(junction.road, turner, oncoming) is oncoming
    assert rules.yielder(junction.road, oncoming, turner) is oncoming
    junction.road.steps = 5
    rules(junction.road)
    assert oncoming.is_yielding and not getattr(turner, "is_yielding", False)


def test_the_turner_and_the_oncoming_car_both_clear_the_junction(junction):
    turner, oncoming = _turner_in_the_oncoming_lane(junction)
    junction.road.vehicles.remove(junction.ego)
    dt = 1.0 / junction.config.sim_hz
    for _ in range(60):
        junction.road.act()
        physics_step(junction.road, dt)
        assert turner.speed >= 0.0 and oncoming.speed >= 0.0
    assert not turner.crashed and not oncoming.crashed
    assert not any(junction.family.inside_junction(c.lane_index) for c in (turner, oncoming))


def test_of_two_committed_vehicles_the_later_one_yields(junction):
    rules = _rules(junction)
    first = _car(junction, ("ir0", "il1", 0), 6.0, 5.0, "o1")  # left turn, priority 0
    later = _car(junction, ("ir3", "il1", 0), 6.0, 5.0, "o1")  # straight on the priority road, the same exit
    assert RegulatedRoad.is_conflict_possible(first, later)
    assert not regulation.in_the_way(first, later) and not regulation.in_the_way(later, first)
    assert RegulatedRoad.respect_priorities(first, later) is first
    junction.road.steps = 5
    rules.stamp(junction.road)
    later.committed_at = 10
    assert first.committed_at == 5
    assert rules.yielder(junction.road, first, later) is later
    assert rules.yielder(junction.road, later, first) is later


@pytest.mark.parametrize("family", ["city", "intersection"])
def test_cached_predictions_give_highway_envs_conflicts_pair_by_pair(family):
    """Predictions made once per check give the pairs highway-env's own is_conflict_possible gives (it predicts both
    vehicles again for every pair), keyframe by keyframe while the traffic crosses the junction."""
    world = World(family_config(family))
    world.reset(40003)
    conflicts = 0
    for _ in range(20):
        world.step(np.zeros((6, 2)))  # the ego stands; traffic crosses the junction
        vehicles = world.road.vehicles
        predictions = regulation.Predictions()
        pairs = [(a, b) for i, a in enumerate(vehicles) for b in vehicles[i + 1 :]]
        cached = [regulation.conflict_possible(a, b, predictions) for a, b in pairs]
        assert cached == [bool(RegulatedRoad.is_conflict_possible(a, b)) for a, b in pairs]  # it returns None for no
        assert len(predictions._made) == len(vehicles)
        conflicts += sum(cached)
    assert conflicts > 0
