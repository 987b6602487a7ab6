"""The crowd of the world (issue 15): each kind's behaviour, labels through the store, the expert around it."""

from __future__ import annotations

import itertools
import math
from types import SimpleNamespace

import numpy as np
import pytest

from gamead.data.store import read_scene, write_scene
from gamead.metrics import closed_loop as scores
from gamead.types import AGENT_CLASSES, MAP_CLASSES
from gamead.world import crowd as crowd_lib
from gamead.world import crowd_behaviour as behaviour
from gamead.world import expert as E
from gamead.world.families import family_config
from gamead.world.highway import TrafficIDM
from gamead.world.labels import _num_points
from gamead.world.scene import class_colors
from gamead.world.world import World

PED, CONE = AGENT_CLASSES.index("pedestrian"), AGENT_CLASSES.index("traffic_cone")


def _vehicle(x: float, y: float, vx: float, vy: float) -> SimpleNamespace:
    return SimpleNamespace(position=np.array([x, y]), velocity=np.array([vx, vy]), heading=0.0, LENGTH=4.0, WIDTH=1.8)


def _crosser(gap: float) -> tuple[behaviour.Crosser, SimpleNamespace, SimpleNamespace]:
    """A crosser at (0, 0) bound for (10, 0) across a road running along y; a body and a crowd stub around it."""
    ends = (np.array([0.0, 0.0]), np.array([10.0, 0.0]))
    motion = behaviour.Crosser(ends, gap=gap, speed=1.2, wait=0.0)
    body = SimpleNamespace(position=ends[0].copy(), heading=0.0, speed=0.0)
    stub = SimpleNamespace(road=SimpleNamespace(vehicles=[]), rng=np.random.default_rng(0))
    return motion, body, stub


def test_a_pedestrian_waits_at_the_kerb_while_the_ego_is_close_and_crosses_once_it_is_far():
    motion, body, stub = _crosser(behaviour.CAREFUL_GAP)
    stub.road.vehicles = [_vehicle(5.0, -15.0, 0.0, 8.0)]  # 15 m away at 8 m/s: there in under 2 s
    for _ in range(20):
        motion.step(body, stub, 0.1)
    assert not motion.crossing and np.allclose(body.position, 0.0)
    stub.road.vehicles = [_vehicle(5.0, -60.0, 0.0, 8.0)]  # 60 m away: 7 s
    motion.step(body, stub, 0.1)
    assert motion.crossing
    for _ in range(5):
        motion.step(body, stub, 0.1)
    assert body.position[0] == pytest.approx(0.6) and body.speed == pytest.approx(1.2)


def test_a_careful_pedestrian_waits_for_a_car_turning_towards_its_crosswalk():
    # city seeds 20007, 20046: the ego turned into the exit road while a careful crosser stepped out, because the
    # ego's straight-on extrapolation passed beside the crosswalk
    motion, body, stub = _crosser(behaviour.CAREFUL_GAP)
    turning = _vehicle(-12.0, -8.0, 5.8, 3.9)  # 19 m away, heading for the crosswalk's middle at 7 m/s
    assert behaviour.gap_allows((np.zeros(2), np.array([10.0, 0.0])), [turning], 0.0)  # no gap asked: it may go
    stub.road.vehicles = [turning]
    motion.step(body, stub, 0.1)
    assert not motion.crossing
    away = _vehicle(-12.0, -8.0, -5.8, -3.9)  # the same car driving away
    slow_far = _vehicle(-40.0, -26.0, 5.8, 3.9)  # heading for it, 48 m away: 6 s
    for other in (away, slow_far):
        stub.road.vehicles = [other]
        motion.step(body, stub, 0.1)
        assert motion.crossing
        motion.crossing = False


def _across_the_crosswalk(speed: float) -> SimpleNamespace:
    """A car across the crossing of _crosser, 3 m from its start, pointing along the road (+y)."""
    return SimpleNamespace(position=np.array([3.0, 0.0]), heading=math.pi / 2, LENGTH=4.0, WIDTH=1.8, speed=speed)


def test_a_crossing_pedestrian_waits_for_a_moving_vehicle_rather_than_walk_into_it():
    motion, body, stub = _crosser(behaviour.CAREFUL_GAP)
    motion.crossing = True
    stub.road.vehicles = [_across_the_crosswalk(speed=0.5)]  # creeping: the crosser waits
    for _ in range(40):
        motion.step(body, stub, 0.1)
    assert body.position[0] < 3.0 - 0.9 - 0.8 + 0.2 and body.speed == 0.0 and not motion.detour
    stub.road.vehicles = []
    motion.step(body, stub, 0.1)
    assert body.speed == pytest.approx(1.2)


def test_a_crossing_pedestrian_walks_around_a_vehicle_that_stands_in_its_way():
    """A car standing still on the crosswalk (city seeds 20036, 21002: the ego, waiting for the junction, with its
    rear on the crosswalk): the crosser waits DETOUR_AFTER s, then walks round behind it, never closer than
    BLOCK_MARGIN to its box, and reaches the far side."""
    motion, body, stub = _crosser(behaviour.CAREFUL_GAP)
    motion.crossing = True
    car = _across_the_crosswalk(speed=0.0)
    stub.road.vehicles = [car]
    path = []
    for _ in range(200):
        motion.step(body, stub, 0.1)
        path.append(body.position.copy())
        if not motion.crossing:
            break
    assert not motion.crossing and np.allclose(body.position, motion.ends[1])  # arrived, waiting to cross back
    clearance = [behaviour._clearance(car, p) for p in path]
    assert min(clearance) >= behaviour.BLOCK_MARGIN - 1e-9
    along = [behaviour._local(car, p)[0] for p in path]
    assert min(along) < -car.LENGTH / 2  # behind the car (it may drive off forwards)
    stalled = sum(np.allclose(a, b) for a, b in itertools.pairwise(path))
    assert behaviour.DETOUR_AFTER / 0.1 - 1 <= stalled <= behaviour.DETOUR_AFTER / 0.1 + 1
    # without the detour the crosser would wait as long as the car stands (the deadlock of those seeds)
    motion, body, stub = _crosser(behaviour.CAREFUL_GAP)
    motion.crossing = True
    stub.road.vehicles = [car]
    for _ in range(200):
        if behaviour.blocking(body.position + np.array([0.12, 0.0]), [car]) is not None:
            break
        motion.step(body, stub, 0.1)
    assert body.position[0] < 3.0 - 0.9 - 0.8 + 0.2


def test_a_crosser_a_vehicle_drove_up_to_steps_out_of_its_box():
    """A car stopped with its grown box over the crosser (IDM traffic does not collide with the crowd): steps that
    lead out of the box are allowed, steps deeper into it are not."""
    car = _across_the_crosswalk(speed=0.0)
    inside = np.array([3.0 - 0.9 - 0.4, 0.0])  # 0.4 m from the box, inside its 0.8 m margin
    assert behaviour.blocking(inside + np.array([0.1, 0.0]), [car], origin=inside) is car  # deeper
    assert behaviour.blocking(inside - np.array([0.1, 0.0]), [car], origin=inside) is None  # out
    assert behaviour.blocking(inside - np.array([0.1, 0.0]), [car]) is car  # without an origin: blocked


def test_crossers_let_a_vehicle_waiting_for_the_crosswalk_go_first():
    """A stream of crossers could hold a car (and everyone behind it) for a whole episode (city seeds 21001, 21005):
    a car standing (slower than WAITING_SPEED) before the crosswalk and facing it goes first."""
    ends = (np.array([0.0, 0.0]), np.array([10.0, 0.0]))

    def car(y: float, heading: float, speed: float) -> SimpleNamespace:
        return SimpleNamespace(position=np.array([5.0, y]), velocity=np.array([0.0, speed * math.sin(heading)]),
                               heading=heading, LENGTH=4.0, WIDTH=1.8, speed=speed)  # fmt: skip

    assert not behaviour.gap_allows(ends, [car(-7.0, math.pi / 2, 0.0)], behaviour.CARELESS_GAP)  # waiting
    assert not behaviour.gap_allows(ends, [car(-7.0, math.pi / 2, 2.0)], behaviour.CARELESS_GAP)  # creeping up
    assert behaviour.gap_allows(ends, [car(-7.0, -math.pi / 2, 0.0)], behaviour.CARELESS_GAP)  # facing away
    assert behaviour.gap_allows(ends, [car(-13.0, math.pi / 2, 0.0)], behaviour.CARELESS_GAP)  # 11 m off


def test_a_careless_pedestrian_accepts_a_gap_a_careful_one_does_not():
    vehicles = [_vehicle(5.0, -25.0, 0.0, 8.0)]  # 25 m at 8 m/s: about 2.9 s
    ends = (np.array([0.0, 0.0]), np.array([10.0, 0.0]))
    assert not behaviour.gap_allows(ends, vehicles, behaviour.CAREFUL_GAP)
    assert behaviour.gap_allows(ends, vehicles, behaviour.CARELESS_GAP)
    assert behaviour.gap_allows(ends, [_vehicle(5.0, 25.0, 0.0, 8.0)], behaviour.CAREFUL_GAP)  # driving away
    assert not behaviour.gap_allows(ends, [_vehicle(5.0, 1.0, 0.0, 0.0)], behaviour.CAREFUL_GAP)  # on the crossing


@pytest.fixture(scope="module")
def city() -> World:
    world = World(family_config("city", episode_keyframes=3))
    world.reset(3)
    return world


def test_density_zero_adds_nothing_and_the_city_is_crowded(city):
    plain = World(family_config("intersection", episode_keyframes=2))
    frame = plain.reset(3)
    assert plain.crowd.bodies == [] and not any(getattr(o, "crowd", False) for o in plain.road.objects)
    assert set(frame.agent_class.tolist()) <= {AGENT_CLASSES.index("car"), AGENT_CLASSES.index("truck")}
    assert MAP_CLASSES.index("ped_crossing") not in frame.map_class
    kinds = {b.agent_class for b in city.crowd.bodies}
    assert {PED, AGENT_CLASSES.index("car"), CONE} <= kinds
    assert len(city.crowd.crosswalks) >= 4 and len(city.crowd.bodies) >= 20


def test_every_crowd_class_has_its_nuscenes_size_and_a_height(city):
    for body in city.crowd.bodies:
        length, width, height = crowd_lib.CLASS_SIZE[body.agent_class]
        assert body.LENGTH == pytest.approx(length, rel=0.06) and body.WIDTH == pytest.approx(width, rel=0.06)
        assert body.HEIGHT == pytest.approx(height, rel=0.06)


def test_class_labels_sizes_and_velocities_round_trip_through_the_store(city, tmp_path):
    world = World(family_config("city", episode_keyframes=2))
    world.reset(5)
    world.step(np.stack([np.arange(1, 7) * 2.0, np.zeros(6)], 1))
    frames = world.frames("city-0")
    frame = frames[0]
    assert len(set(frame.agent_class.tolist())) >= 4
    walkers = [b for b in world.crowd.bodies if isinstance(b.motion, behaviour.Walker)]
    assert walkers and np.abs(frame.agent_velocity[frame.agent_class == PED]).max() > 0.9
    write_scene(tmp_path, "city-0", frames)
    back = read_scene(tmp_path, "city-0")
    for a, b in zip(frames, back, strict=True):
        np.testing.assert_array_equal(a.agent_class, b.agent_class)
        np.testing.assert_allclose(a.agent_boxes, b.agent_boxes, atol=1e-5)
        np.testing.assert_allclose(a.agent_velocity, b.agent_velocity, atol=1e-5)
        np.testing.assert_array_equal(a.map_class, b.map_class)


def test_cones_closing_a_lane_block_it_for_traffic_and_the_expert():
    world = World(family_config("highway", density=1.0, episode_keyframes=2))
    world.reset(1)
    cones = [b for b in world.crowd.bodies if b.agent_class == CONE and b.traffic_sees]
    assert len(cones) >= 5
    lane_index = cones[0].lane_index
    lane = world.road.network.get_lane(lane_index)
    s_cone = min(lane.local_coordinates(c.position)[0] for c in cones)
    car = TrafficIDM.make_on_lane(world.road, lane_index, longitudinal=s_cone - 30.0, speed=20.0)
    world.road.vehicles = [world.ego, car]
    front, _ = world.road.neighbour_vehicles(car, lane_index)
    assert getattr(front, "crowd", False)  # traffic sees the closure as its leader
    other = (
        lane_index[0],
        lane_index[1],
        (lane_index[2] + 1) % len(world.road.network.graph[lane_index[0]][lane_index[1]]),
    )
    front, _ = world.road.neighbour_vehicles(car, other)
    assert not getattr(front, "crowd", False)  # the lane beside is open
    expert = E.Expert()
    expert.reset(world)
    closed = [i for i, p in enumerate(world.paths) if p.lanes[0][2] == lane_index[2]]
    if closed:
        world.ego.position = np.asarray(lane.position(s_cone - 20.0, 0.0), dtype=np.float64)
        leader = expert._leader(world, closed[0])
        assert leader is not None and leader[0] < 20.0 and abs(leader[1]) < 1e-6


def test_kerb_cones_and_parked_cars_are_invisible_to_idm_traffic_but_collide_with_the_ego(city):
    static = [b for b in city.crowd.bodies if b.motion is None]
    assert static and not any(b.traffic_sees for b in static)
    body = static[0]
    ego = city.ego
    saved = ego.position.copy(), ego.crashed
    ego.position = body.position.copy()
    ego.handle_collisions(body, 0.1)
    assert ego.crashed and body.crashed
    ego.position, ego.crashed, body.crashed = saved[0], saved[1], False


def test_a_parked_vehicle_hides_a_pedestrian_behind_it():
    xy = np.array([[10.0, 0.0], [20.0, 0.0], [20.0, 8.0]])
    size = np.array([[4.6, 2.0, 1.7], [0.7, 0.7, 1.8], [0.7, 0.7, 1.8]])
    yaw = np.zeros(3)
    parked = np.array([True, False, False])
    hidden = _num_points(xy, size, 50.0, yaw, parked)
    seen = _num_points(xy, size, 50.0, yaw, np.zeros(3, dtype=bool))
    assert hidden[1] == 0 and seen[1] >= 1  # straight behind the car
    assert hidden[2] == seen[2] >= 1 and hidden[0] == seen[0]  # off to the side; the car itself


def test_classes_are_drawn_distinguishably():
    classes = np.array([AGENT_CLASSES.index(c) for c in AGENT_CLASSES])
    colors = class_colors(classes, np.zeros(len(classes), dtype=np.int64))
    others = [tuple(c) for i, c in enumerate(colors) if AGENT_CLASSES[i] not in ("car", "truck")]
    assert len(set(others)) == len(others)
    assert tuple(colors[PED]) != tuple(colors[AGENT_CLASSES.index("car")])


def test_collisions_are_scored_by_class():
    assert scores.infraction_class(PED) == "pedestrian"
    assert scores.infraction_class(CONE) == "static"
    assert scores.infraction_class(AGENT_CLASSES.index("bicycle")) == "vehicle"
    assert scores.driving_score(100.0, "pedestrian", False, 0.0) == pytest.approx(50.0)
    assert scores.driving_score(100.0, "static", False, 0.0) == pytest.approx(65.0)


def _crossing_world(seed: int = 2) -> tuple[World, behaviour.CrowdBody]:
    """An empty city junction (no traffic, no crowd) with one pedestrian stepping into the ego's lane 18 m ahead."""
    world = World(family_config("city", density=0.0, spawn_probability=0.0, episode_keyframes=8))
    world.reset(seed)
    world.road.vehicles = [world.ego]
    world.ego.speed = 8.0
    path = world.route
    s0, _, _ = path.project(world.ego.position)
    centre = path.interpolate(np.array(s0 + 18.0))
    tangent = path.tangent(np.array(s0 + 18.0))
    normal = np.array([-tangent[1], tangent[0]])
    ends = (centre + 3.5 * normal, centre - 6.0 * normal)  # from the right kerb across the lane
    body = behaviour.CrowdBody(world.road, ends[0], math.atan2(-normal[1], -normal[0]), PED, (0.73, 0.67, 1.77))
    body.motion = behaviour.Crosser(ends, gap=0.0, speed=1.4, wait=0.0, crossing=True)
    body.speed = 1.4
    world.crowd.bodies.append(body)
    world.road.objects.append(body)
    world._register(body)
    return world, body


def test_the_expert_yields_to_a_crossing_pedestrian():
    world, _ = _crossing_world()
    expert = E.Expert()
    expert.reset(world)
    for _ in range(6):
        world.step(expert.plan(world))
    assert not world.collided
    # the same pedestrian, an ego that keeps 8 m/s straight on: it is hit (so the scene tests yielding)
    world, _ = _crossing_world()
    straight = np.stack([8.0 * 0.5 * np.arange(1, 7), np.zeros(6)], 1)
    for _ in range(6):
        world.step(straight)
        if world.collided:
            break
    assert world.collided


def test_riders_enter_and_leave_as_road_objects():
    world = World(family_config("city", episode_keyframes=30))
    world.reset(50000)
    seen = set()
    for _ in range(30):
        world.crowd.keyframe()
        riders = [b for b in world.crowd.bodies if isinstance(b.motion, behaviour.Rider)]
        assert all(any(r is o for o in world.road.objects) for r in riders)
        seen |= {id(r) for r in riders}
        for r in riders:  # jump each rider 10 m on
            r.motion.step(r, world.crowd, 10.0 / max(r.motion.speed, 1e-3))
    assert len(seen) > len([b for b in world.crowd.bodies if isinstance(b.motion, behaviour.Rider)])


def test_the_city_renders_sidewalks_zebra_stripes_and_class_colours(city):
    from gamead.world.bev import render_bev
    from gamead.world.render import SIDEWALK_COLOR
    from gamead.world.scene import CLASS_COLORS, render_scene

    frame = city.observation()
    scene = render_scene(frame, city.geometry, city.config)
    assert scene.sidewalk_polygons and scene.paint_polygons
    image = render_bev(scene, extent=50.0, size=200)
    assert (image == np.array(SIDEWALK_COLOR, dtype=np.uint8)).all(-1).any()
    cone = frame.agent_class[(frame.agent_boxes[:, :2] ** 2).sum(-1) <= city.config.render_radius**2] == CONE
    assert (scene.box_colors[cone] == np.array(CLASS_COLORS[CONE])).all()
    plain = World(family_config("intersection", episode_keyframes=2))
    plain_frame = plain.reset(3)
    bare = render_scene(plain_frame, plain.geometry, plain.config)
    assert not bare.sidewalk_polygons and not bare.paint_polygons


def _car_waiting_for_a_crosser(ego_waiting: bool) -> tuple[World, behaviour.CrowdBody]:
    """City seed 20036, built by hand. The ego turns left at the junction; a car inside the junction, bound for the
    ego's arm (across the ego's turn), waits for a crosser on the crosswalk at the end of the ego's approach (it is in
    the car's exit lane). `ego_waiting`: the ego already stands at the junction with its rear on the crosswalk and
    the crosser, walking towards the ego's lane, has reached it: the ego's box covers the crosser's next step, so
    the crosser waits for the ego, the car for the crosser, the ego for the car. Otherwise the ego comes from its
    start and the crosser stands."""
    from gamead.sim.closed_loop import ego_follower
    from gamead.world.highway import IntersectionIDM

    config = family_config("city", density=0.0, spawn_probability=0.0, episode_keyframes=40)
    world = World(config, ego_follower("pid"))  # the validation's ego
    world.reset(21001)
    assert world.route.lanes[:2] == [("o0", "ir0", 0), ("ir0", "il1", 0)]  # left, across the car's lane
    road = world.road
    road.vehicles = [world.ego]
    if ego_waiting:
        world.ego.position, world.ego.speed = np.array([2.0, 11.2]), 0.0  # its rear at y = 13.65
        world.ego.on_state_update()
    ends = (np.array([-5.3, 13.0]), np.array([5.3, 13.0]))
    world.crowd.crosswalks.append(crowd_lib.Crosswalk(ends, CROSSWALK))
    car = IntersectionIDM.make_on_lane(road, ("ir2", "il0", 0), longitudinal=17.0, speed=0.0)  # at y = 6
    car.plan_route_to("o0")
    car.target_speed = 10.0
    road.vehicles.append(car)
    start = np.array([0.3, 13.0]) if ego_waiting else np.array([-2.5, 13.0])
    body = behaviour.CrowdBody(road, start, 0.0, PED, (0.73, 0.67, 1.77), traffic_sees=True)
    if ego_waiting:
        body.motion = behaviour.Crosser(ends, gap=0.0, speed=1.3, wait=0.0, crossing=True, at=0)
    world.crowd.bodies.append(body)
    road.objects.append(body)
    for v in (car, body):
        world._register(v)
    return world, body


CROSSWALK = np.array([[-4.0, 11.5], [-4.0, 14.5], [4.0, 14.5], [4.0, 11.5]])
"""The crosswalk of _car_waiting_for_a_crosser: across the ego's approach, 0.5-3.5 m before its end (y = 11)."""


def _drive_expert(world: World, keyframes: int) -> int | None:
    """Let the expert drive; the keyframe at which the ego has turned into its exit (or None)."""
    expert = E.Expert()
    expert.reset(world)
    for k in range(keyframes):
        world.step(expert.plan(world))
        assert not world.collided
        if world.ego.lane_index[:2] == ("il1", "o1"):
            return k + 1
    return None


def _no_crosswalk_zones(monkeypatch) -> None:
    monkeypatch.setattr(E, "crosswalk_zones", lambda path, outlines: np.zeros(len(path.points), dtype=bool))


@pytest.mark.parametrize(("ego_y", "on_crosswalk"), [(16.0, True), (20.0, False)])
def test_standing_on_a_crosswalk_is_stalling_in_a_conflict_zone(monkeypatch, ego_y, on_crosswalk):
    """The expert keeps crosswalks clear: a candidate that stands with its box on one (front at y 13.55, the
    crosswalk spans 11.5-14.5, the junction's conflict zone begins at 12.5) pays the conflict-stall cost, as in a
    junction; one that stands before it (front at 17.55) does not. Without crosswalk zones neither pays."""
    world, _ = _car_waiting_for_a_crosser(ego_waiting=False)
    world.ego.position, world.ego.speed = np.array([2.0, ego_y]), 0.0
    world.ego.on_state_update()
    zone = E.crosswalk_zones(world.paths[0], [CROSSWALK])
    path = world.paths[0]
    s_ego = path.project(world.ego.position)[0]
    assert zone[np.abs(path.s - s_ego) < 0.5].all() == on_crosswalk
    assert not zone[path.s < s_ego - 10.0].any()
    expert = E.Expert()
    expert.reset(world)
    stand = expert._candidate(world, 0, 0.0, 0.0, expert.config.comfort_dec, None)
    assert (stand.stall_in_conflict == 1.0) == on_crosswalk and (stand.stall_in_conflict == 0.0) != on_crosswalk
    _no_crosswalk_zones(monkeypatch)
    expert.reset(world)
    assert expert._candidate(world, 0, 0.0, 0.0, expert.config.comfort_dec, None).stall_in_conflict == 0.0


def test_the_three_way_wait_resolves_when_the_crosser_walks_around_the_ego(monkeypatch):
    _no_crosswalk_zones(monkeypatch)  # (zones or not: the ego already stands on the crosswalk)
    world, body = _car_waiting_for_a_crosser(ego_waiting=True)
    assert behaviour.blocking(body.position + np.array([0.1, 0.0]), world.road.vehicles) is world.ego
    assert _drive_expert(world, 24) is not None  # about 12 s: the crosser's detour, the car, then the ego's turn
    # a crosser that waits as long as the ego stands: nobody moves again
    monkeypatch.setattr(behaviour, "DETOUR_AFTER", math.inf)
    world, body = _car_waiting_for_a_crosser(ego_waiting=True)
    assert _drive_expert(world, 24) is None
    assert body.motion.crossing and body.speed == 0.0 and np.allclose(body.position, [0.3, 13.0])


def test_roadside_barrier_rows_stand_off_the_lane_and_keep_parked_vehicles_out():
    world = World(family_config("city", episode_keyframes=2))
    world.reset(4)
    crowd = world.crowd
    barrier = AGENT_CLASSES.index("barrier")
    rows = [b for b in crowd.bodies if b.agent_class == barrier and not b.traffic_sees]
    assert len(rows) >= 4
    # off the lane: a row barrier's near side (long side along the kerb) lies beyond the lane edge
    assert crowd_lib.BARRIER_OFFSET - crowd_lib.CLASS_SIZE[barrier][0] / 2 > 0.0
    for kerb in crowd.kerbs:
        mine = []
        for body in rows:
            rel = body.position - kerb.start
            along, off = float(np.dot(rel, kerb.direction)), float(np.dot(rel, kerb.outward))
            if 0.0 <= along <= kerb.length and abs(off - crowd_lib.BARRIER_OFFSET) < 1e-6:
                mine.append(along)
        for along in mine:
            for parked in (b for b in crowd.bodies if b.parked):
                rel = parked.position - kerb.start
                if abs(float(np.dot(rel, kerb.outward))) < crowd_lib.PARKING_BAND:
                    assert abs(float(np.dot(rel, kerb.direction)) - along) > parked.LENGTH / 2
    cones = [b for b in crowd.bodies if b.agent_class == CONE and not b.traffic_sees]
    assert cones and all(crowd_lib.CONE_OFFSET - b.WIDTH / 2 > 0.0 for b in cones)
    # none of them is in a drivable lane: the ego's lane-centred box never reaches them
    for body in rows + cones:
        lane = world.road.network.get_closest_lane_index(body.position, body.heading)
        lat = world.road.network.get_lane(lane).local_coordinates(body.position)[1]
        assert abs(lat) > 1.97 / 2 + min(body.LENGTH, body.WIDTH) / 2


def test_the_city_mix_has_many_barriers_and_cones_and_fewer_pedestrians_than_vehicles():
    world = World(family_config("city", episode_keyframes=2))
    counts = dict.fromkeys(AGENT_CLASSES, 0)
    for seed in range(3):
        frame = world.reset(seed)
        near = np.linalg.norm(frame.agent_boxes[:, :2], axis=1) <= 50.0
        for c in frame.agent_class[near]:
            counts[AGENT_CLASSES[int(c)]] += 1
    vehicles = sum(counts[c] for c in ("car", "truck", "bus", "trailer", "construction_vehicle"))
    assert counts["pedestrian"] < vehicles
    assert counts["barrier"] + counts["traffic_cone"] >= 0.1 * sum(counts.values())
