"""Tests of the embedded world: frame conversion, futures and masks, commands, map crops, plan following."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gamead import geometry
from gamead.types import AGENT_CLASSES, MAP_POINTS, MOTION_STEPS, PLAN_STEPS, Command, EgoStatusIndex
from gamead.world import families, highway, labels, maps
from gamead.world import world as W
from gamead.world.cameras import nuscenes_rig
from gamead.world.scene import render_visible


def _snap(t: float, ego_xy, ego_yaw=0.0, ego_v=(0.0, 0.0), agents=()) -> labels.Snapshot:
    """A hand-made snapshot; agents are (track id, x, y, yaw, vx, vy) in the canonical global frame."""
    agents = list(agents)
    n = len(agents)
    arr = np.array(agents, dtype=np.float64).reshape(n, 6)
    return labels.Snapshot(
        time=t,
        ego=np.array([ego_xy[0], ego_xy[1], ego_yaw, ego_v[0], ego_v[1]]),
        crashed=False,
        track_id=arr[:, 0].astype(np.int64),
        agent_class=np.zeros(n, dtype=np.int64),
        agent_pose=arr[:, 1:4],
        agent_velocity=arr[:, 4:6],
        agent_size=np.tile([5.0, 2.0, 1.5], (n, 1)),
    )


EMPTY_GEOM = maps.RoadGeometry([], [], [], [], [])
CFG = families.family_config("highway")


# --- screen frame (y down) -> canonical ---------------------------------------------------------------------


def test_he_to_global_flips_y_exactly():
    xy = np.array([[10.0, -3.0], [0.0, 0.0], [-2.5, 7.25]])
    assert np.array_equal(highway.he_to_global(xy), np.array([[10.0, 3.0], [0.0, 0.0], [-2.5, -7.25]]))
    assert np.array_equal(highway.global_to_he(highway.he_to_global(xy)), xy)


def test_heading_conversion_hand_cases():
    # highway-env heading +pi/2 points down the screen (south): canonical yaw -pi/2.
    assert highway.he_heading_to_yaw(math.pi / 2) == pytest.approx(-math.pi / 2)
    assert highway.he_heading_to_yaw(0.0) == pytest.approx(0.0)
    assert highway.he_heading_to_yaw(-math.pi / 4) == pytest.approx(math.pi / 4)  # up-right on screen = north-east


@pytest.mark.parametrize(
    "ego_he, heading_he, other_he, expected",
    [
        # ego facing screen-right (east); a car 10 m right and 3 m UP on screen is ahead-LEFT
        ((0.0, 0.0), 0.0, (10.0, -3.0), (10.0, 3.0)),
        # ego facing screen-down (south); a car 10 m below and 5 m right on screen (east) is ahead, to its LEFT
        ((0.0, 0.0), math.pi / 2, (5.0, 10.0), (10.0, 5.0)),
        # ego facing screen-up (north) at (100, 50); a car 4 m right on screen (east) is to its RIGHT
        ((100.0, 50.0), -math.pi / 2, (104.0, 50.0), (0.0, -4.0)),
        # behind: ego east, car 8 m to the screen-left
        ((0.0, 0.0), 0.0, (-8.0, 0.0), (-8.0, 0.0)),
    ],
)
def test_screen_to_ego_frame_hand_cases(ego_he, heading_he, other_he, expected):
    xy = highway.he_to_global(np.array(ego_he))
    pose = np.array([xy[0], xy[1], highway.he_heading_to_yaw(heading_he)])
    local = geometry.to_frame(highway.he_to_global(np.array(other_he))[None], pose)[0]
    np.testing.assert_allclose(local, expected, atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(
    st.floats(-200, 200),
    st.floats(-200, 200),
    st.floats(-math.pi, math.pi),
    st.floats(-50, 50),
    st.floats(-50, 50),
)
def test_conversion_preserves_distances_and_handedness(x, y, heading, dx, dy):
    """The conversion is a reflection: distances are kept and screen-clockwise headings become counter-clockwise."""
    ego_he, other_he = np.array([x, y]), np.array([x + dx, y + dy])
    pose = np.array([*highway.he_to_global(ego_he), highway.he_heading_to_yaw(heading)])
    local = geometry.to_frame(highway.he_to_global(other_he)[None], pose)[0]
    assert np.linalg.norm(local) == pytest.approx(math.hypot(dx, dy), abs=1e-7)
    forward_he = np.array([math.cos(heading), math.sin(heading)])
    right_he = np.array([-math.sin(heading), math.cos(heading)])  # highway-env's lateral +: right of travel
    assert local[0] == pytest.approx(float(np.dot([dx, dy], forward_he)), abs=1e-7)
    assert local[1] == pytest.approx(-float(np.dot([dx, dy], right_he)), abs=1e-7)


def test_live_world_boxes_match_simulator_state():
    world = W.World(families.family_config("highway", traffic=20))
    frame = world.reset(5)
    ego = world.ego
    others = [v for v in world.road.vehicles + world.road.objects if v is not ego]
    assert frame.num_agents == len(others)
    for v in others:
        row = int(np.flatnonzero(frame.agent_track_id == v.track_id)[0])
        d = v.position - ego.position  # screen frame
        forward = np.array([math.cos(ego.heading), math.sin(ego.heading)])
        left = np.array([math.sin(ego.heading), -math.cos(ego.heading)])  # screen-left of travel
        np.testing.assert_allclose(frame.agent_boxes[row, :2], [d @ forward, d @ left], atol=1e-6)
        yaw = geometry.wrap_angle(-(v.heading - ego.heading))
        assert float(geometry.wrap_angle(frame.agent_boxes[row, 6] - yaw)) == pytest.approx(0.0, abs=1e-9)
        # on the highway (lanes stacked down the screen), a car on a lower-index lane is to the ego's left
        if v.lane_index[2] < ego.lane_index[2]:
            assert frame.agent_boxes[row, 1] > 0


# --- futures, masks and commands from a hand-made log -------------------------------------------------------


def _straight_log(n: int, agent_until: int) -> list[labels.Snapshot]:
    """Ego driving +x at 10 m/s; agent 7 drives +y (left) at 2 m/s from (20, 5) and exists only up to agent_until."""
    log = []
    for k in range(n):
        t = 0.5 * k
        agents = [(7, 20.0, 5.0 + 2.0 * t, math.pi / 2, 0.0, 2.0)] if k <= agent_until else []
        log.append(_snap(t, (10.0 * t, 0.0), 0.0, (10.0, 0.0), agents))
    return log


def test_ego_future_mask_and_repeat_at_episode_end():
    log = _straight_log(5, agent_until=4)
    frame = labels.build_frame(log, 3, EMPTY_GEOM, CFG, "s", last=4)
    assert frame.ego_future_mask.tolist() == [True, False, False, False, False, False]
    np.testing.assert_allclose(frame.ego_future, np.tile([5.0, 0.0], (PLAN_STEPS, 1)))
    assert frame.ego_history_mask.tolist() == [False, True, True, True]
    np.testing.assert_allclose(frame.ego_history[1:], [[-15.0, 0.0], [-10.0, 0.0], [-5.0, 0.0]])
    assert np.all(frame.ego_history[0] == 0)
    frame.validate()


def test_agent_future_masked_where_agent_is_gone_and_past_end():
    log = _straight_log(10, agent_until=2)
    frame = labels.build_frame(log, 0, EMPTY_GEOM, CFG, "s", last=9)
    assert frame.num_agents == 1 and frame.agent_track_id[0] == 7
    mask = frame.agent_future_mask[0]
    assert mask.tolist() == [True, True] + [False] * (MOTION_STEPS - 2)
    np.testing.assert_allclose(frame.agent_future[0, :2], [[20.0, 6.0], [20.0, 7.0]])
    np.testing.assert_allclose(frame.agent_boxes[0, :2], [20.0, 5.0])
    np.testing.assert_allclose(frame.agent_velocity[0], [0.0, 2.0])
    np.testing.assert_allclose(frame.agent_boxes[0, 6], math.pi / 2)
    # future boxes: the agent is present at plan steps 1, 2 only, seen from keyframe 0's frame
    assert frame.future_box_mask[:, 0].tolist() == [True, True, False, False, False, False]
    np.testing.assert_allclose(frame.future_boxes[1, 0, :2], [20.0, 7.0])


def test_observation_knows_no_future():
    log = _straight_log(6, agent_until=5)
    frame = labels.build_frame(log, 5, EMPTY_GEOM, CFG, "s", last=5)
    assert not frame.ego_future_mask.any() and not frame.agent_future_mask.any()
    assert frame.future_boxes.shape[1] == 0


def test_ego_status_velocity_acceleration_yaw_rate():
    log = [_snap(0.0, (0, 0), 0.0, (10.0, 0.0)), _snap(0.5, (5, 0), 0.1, (11.0 * math.cos(0.1), 11.0 * math.sin(0.1)))]
    status = labels._ego_status(log, 1)
    assert status[EgoStatusIndex.VEL_X] == pytest.approx(11.0)
    assert status[EgoStatusIndex.VEL_Y] == pytest.approx(0.0, abs=1e-12)
    assert status[EgoStatusIndex.RATE_Z] == pytest.approx(0.2)
    acc = geometry.rotate(np.array([11.0 * math.cos(0.1) - 10.0, 11.0 * math.sin(0.1)]) / 0.5, -0.1)
    np.testing.assert_allclose(status[[EgoStatusIndex.ACC_X, EgoStatusIndex.ACC_Y]], acc)
    assert np.all(labels._ego_status(log, 0)[[EgoStatusIndex.ACC_X, EgoStatusIndex.RATE_Z]] == 0)


@pytest.mark.parametrize("turn, expected", [(1.0, Command.LEFT), (-1.0, Command.RIGHT), (0.0, Command.STRAIGHT)])
def test_command_from_recorded_future(turn, expected):
    """An ego that drifts 1 m/step sideways (left for +1 in the canonical frame) gets the matching command."""
    log = [_snap(0.5 * k, (5.0 * k, turn * k), 0.0) for k in range(8)]
    assert labels.build_frame(log, 0, EMPTY_GEOM, CFG, "s", last=7).command == expected


def test_command_uses_last_valid_step_near_the_end():
    log = [_snap(0.5 * k, (5.0 * k, 3.0 * k), 0.0) for k in range(3)]
    frame = labels.build_frame(log, 1, EMPTY_GEOM, CFG, "s", last=2)
    assert frame.ego_future_mask.sum() == 1 and frame.command == Command.LEFT  # +3 m to the left after one step


# --- map elements -------------------------------------------------------------------------------------------


def test_map_crop_split_and_resample():
    xs = np.arange(-100.0, 100.01, 0.5)
    line = np.stack([xs, np.full_like(xs, 2.0)], -1)
    far = np.stack([xs, np.full_like(xs, 40.0)], -1)  # outside y in [-15, 15]
    geom = maps.RoadGeometry([line, far], [maps.DIVIDER, maps.BOUNDARY], [True, False], [], [])
    polylines, classes = maps.map_elements(geom, np.zeros(3), CFG)
    assert polylines.shape == (2, MAP_POINTS, 2) and classes.tolist() == [maps.DIVIDER, maps.DIVIDER]
    np.testing.assert_allclose(polylines[..., 1], 2.0)
    assert polylines[..., 0].min() == pytest.approx(-30.0) and polylines[..., 0].max() == pytest.approx(30.0)
    lengths = np.linalg.norm(np.diff(polylines, axis=1), axis=-1).sum(-1)
    assert np.all(lengths <= CFG.map_piece_length + 1e-6)


def test_map_elements_in_rotated_ego_frame():
    xs = np.arange(0.0, 10.01, 0.5)
    line = np.stack([np.full_like(xs, 3.0), xs], -1)  # a line going north at x = 3
    geom = maps.RoadGeometry([line], [maps.BOUNDARY], [False], [], [])
    polylines, classes = maps.map_elements(geom, np.array([3.0, 0.0, math.pi / 2]), CFG)  # ego at (3, 0) facing north
    assert classes.tolist() == [maps.BOUNDARY]
    np.testing.assert_allclose(polylines[0, :, 1], 0.0, atol=1e-9)
    np.testing.assert_allclose(polylines[0, [0, -1], 0], [0.0, 10.0], atol=1e-9)


def test_map_elements_empty():
    polylines, classes = maps.map_elements(EMPTY_GEOM, np.zeros(3), CFG)
    assert polylines.shape == (0, MAP_POINTS, 2) and classes.shape == (0,)


def test_road_geometry_classes_from_line_types():
    world = W.World(families.family_config("highway", traffic=5))
    world.reset(0)
    geom = world.geometry
    # 4 lanes: one continuous edge each side (boundary), 3 striped dividers between them
    assert sorted(geom.line_class) == [maps.DIVIDER] * 3 + [maps.BOUNDARY] * 2
    assert [d for d, c in zip(geom.line_dashed, geom.line_class, strict=True) if c == maps.DIVIDER] == [True] * 3
    assert len(geom.lane_polygons) == 4


# --- the live world -----------------------------------------------------------------------------------------


def _straight_plan(speed: float, lateral: float = 0.0) -> np.ndarray:
    t = np.arange(1, PLAN_STEPS + 1) * 0.5
    return np.stack([speed * t, lateral * t], -1)


@pytest.mark.parametrize("family", families.FAMILIES)
def test_reset_gives_a_valid_observation(family):
    world = W.World(families.family_config(family))
    frame = world.reset(1).validate()
    assert frame.num_agents >= 3 and frame.num_map >= 1
    assert not frame.ego_future_mask.any()
    assert world.route_completion == 0.0 and not world.collided
    if family == "highway":
        near = np.linalg.norm(frame.agent_boxes[:, :2], axis=1) <= 250.0
        assert near.sum() >= 40  # dense: at least 40 vehicles around the ego


def test_step_follows_the_plan_exactly_at_the_keyframe():
    world = W.World(families.family_config("highway", traffic=5))
    world.reset(2)
    pose = world.ego_pose()
    plan = _straight_plan(world.ego.speed, 0.4)
    world.step(plan)
    np.testing.assert_allclose(world.ego_pose()[:2], geometry.from_frame(plan[0], pose), atol=1e-9)
    assert world.keyframe == 1 and len(world.log) == 2


def test_step_rejects_bad_plans():
    world = W.World(families.family_config("highway", traffic=5))
    world.reset(2)
    with pytest.raises(ValueError, match="plan"):
        world.step(np.full((6, 2), np.nan))
    with pytest.raises(ValueError, match="plan"):
        world.step(np.zeros((6, 3)))


def test_off_road_and_collision_flags():
    world = W.World(families.family_config("highway", traffic=5))
    world.reset(3)
    for _ in range(3):
        world.step(_straight_plan(world.ego.speed, 12.0))  # steer hard left off the 4-lane road
    assert world.off_road
    world = W.World(families.family_config("highway", traffic=5))
    world.reset(3)
    target = min(
        (v for v in world.road.vehicles if v is not world.ego and v.position[0] > world.ego.position[0]),
        key=lambda v: np.linalg.norm(v.position - world.ego.position),
    )
    for _ in range(20):
        if world.collided:
            break
        pose = world.ego_pose()
        rel = geometry.to_frame(highway.he_to_global(target.position)[None], pose)[0]
        vel = geometry.rotate(highway.he_to_global(target.velocity), -pose[2])
        world.step(rel + vel * np.arange(1, PLAN_STEPS + 1)[:, None] * 0.5)  # be where the target will be
    assert world.collided and world.done


def test_recorded_frames_are_consistent():
    world = W.World(families.family_config("roundabout", episode_keyframes=4))
    world.reset(4)
    while not world.done:
        world.step(_straight_plan(max(world.ego.speed, 5.0)))
    frames = world.frames("roundabout-000000")
    assert [f.frame_index for f in frames] == list(range(5))
    assert not frames[-1].ego_future_mask.any() and frames[0].ego_future_mask[:4].all()
    # the ego future of frame 0 is where the ego really was at frames 1..4
    for t in range(4):
        expected = geometry.to_frame(frames[t + 1].ego_pose[:2][None], frames[0].ego_pose)[0]
        np.testing.assert_allclose(frames[0].ego_future[t], expected, atol=1e-9)
    # an agent's future at step 1 is its box at the next keyframe, moved into this frame
    f0, f1 = frames[0], frames[1]
    tid = int(np.intersect1d(f0.agent_track_id, f1.agent_track_id)[0])
    i0, i1 = int(np.flatnonzero(f0.agent_track_id == tid)[0]), int(np.flatnonzero(f1.agent_track_id == tid)[0])
    pose_rel = geometry.relative_pose(f1.ego_pose, f0.ego_pose)
    np.testing.assert_allclose(f0.agent_future[i0, 0], geometry.from_frame(f1.agent_boxes[i1, :2], pose_rel), atol=1e-9)
    assert f0.agent_future_mask[i0, 0]


@pytest.mark.parametrize("family", ["intersection", "roundabout"])
def test_route_lanes_are_consecutive_and_continuous(family):
    world = W.World(families.family_config(family))
    world.reset(6)
    lanes = world.route.lanes
    assert len(set(lanes)) == len(lanes)
    net = world.road.network
    for a, b in itertools.pairwise(lanes):
        assert a[1] == b[0]
        end = net.get_lane(a).position(net.get_lane(a).length, 0.0)
        assert np.linalg.norm(net.get_lane(b).position(0.0, 0.0) - end) < 1.0
    gaps = np.linalg.norm(np.diff(world.route.points, axis=0), axis=1)
    assert gaps.max() < 1.5  # no jumps along the sampled route


def test_wrecks_are_cleared_after_a_while():
    world = W.World(families.family_config("highway", traffic=10, wreck_keyframes=2))
    world.reset(8)
    wreck = next(v for v in world.road.vehicles if v is not world.ego)
    wreck.crashed = True
    for _ in range(2):
        world._traffic_update()
        assert wreck in world.road.vehicles
    world._traffic_update()
    assert wreck not in world.road.vehicles and world.ego in world.road.vehicles


# --- camera frames: depth, and visibility drives num_points --------------------------------------------------------

BARRIER_CLASS = AGENT_CLASSES.index("barrier")
# (x, y, length, width, height) in the ego frame (the ego is at the origin, yaw 0): a car beyond render_radius, a
# 3 m wall 10 m ahead, a car wholly behind it, a car ahead-left that the front cameras see past the wall's end
SEEN_BY_CAMERAS = {"far": False, "wall": True, "hidden": False, "seen": True}
PLACED = {"far": (40.0, -3.0, 4.0, 2.0, 1.5), "wall": (10.0, 0.0, 1.0, 8.0, 3.0)}
PLACED |= {"hidden": (20.0, 0.0, 4.0, 2.0, 1.5), "seen": (15.0, 9.0, 4.0, 2.0, 1.5)}


def _placed_world(**overrides) -> W.World:
    """A World whose log is one hand-made keyframe of PLACED, no road; render_radius 30 m, perception 60 m."""
    cfg = families.family_config("highway", render_radius=30.0, perception_range=60.0, **overrides)
    world = W.World(cfg)
    rows = np.array(list(PLACED.values()))  # (N, 5)
    n = len(rows)
    world.log = [
        labels.Snapshot(
            time=0.0,
            ego=np.zeros(5),
            crashed=False,
            track_id=np.arange(n, dtype=np.int64),
            agent_class=np.where(np.array(list(PLACED)) == "wall", BARRIER_CLASS, 0).astype(np.int64),
            agent_pose=np.concatenate([rows[:, :2], np.zeros((n, 1))], 1),
            agent_velocity=np.zeros((n, 2)),
            agent_size=rows[:, 2:],
        )
    ]
    world.geometry = EMPTY_GEOM
    return world


def test_camera_frames_give_unseen_agents_no_points_and_keep_the_rest():
    world = _placed_world()
    [plain] = world.frames("placed")
    [cams] = world.frames("placed", cameras=True, resolution=(96, 32))
    assert plain.cameras is None and (plain.agent_num_points > 0).all()  # the LiDAR proxy counts every one
    want = np.where(list(SEEN_BY_CAMERAS.values()), plain.agent_num_points, 0)
    np.testing.assert_array_equal(cams.agent_num_points, want)
    assert cams.agent_num_points.dtype == np.int64
    for name, value in plain.array_fields().items():  # nothing else changes
        if name != "agent_num_points":
            np.testing.assert_array_equal(getattr(cams, name), value, err_msg=name)
    _, pixels = render_visible(cams, world.geometry, world.config, nuscenes_rig(96, 32))
    assert pixels[list(PLACED).index("seen")] >= world.config.min_visible_pixels
    assert pixels[list(PLACED).index("hidden")] == pixels[list(PLACED).index("far")] == 0


def test_min_visible_pixels_sets_the_threshold():
    [everyone] = _placed_world(min_visible_pixels=0).frames("placed", cameras=True, resolution=(96, 32))
    assert (everyone.agent_num_points > 0).all()  # 0 pixels suffice: the proxy is kept
    [nobody] = _placed_world(min_visible_pixels=10**6).frames("placed", cameras=True, resolution=(96, 32))
    assert (nobody.agent_num_points == 0).all()
    with pytest.raises(ValueError, match=r"WorldConfig\.min_visible_pixels"):
        families.family_config("highway", min_visible_pixels=-1)
    np.testing.assert_array_equal(W.visible_num_points(np.array([5, 7, 9]), np.array([3, 4, 0]), 4), [0, 7, 0])


def test_camera_frames_carry_depth_unless_asked_not_to():
    world = _placed_world()
    [with_depth] = world.frames("placed", cameras=True, resolution=(48, 16))
    depth = with_depth.cameras.depth
    assert depth.shape == (6, 16, 48) and depth.dtype == np.float32
    assert (depth[:, :8] == 0).any() and depth.max() > 9.0  # sky above the horizon; the wall and the ground below
    [without] = world.frames("placed", cameras=True, resolution=(48, 16), depth=False)
    assert without.cameras.depth is None
    np.testing.assert_array_equal(without.cameras.images, with_depth.cameras.images)
