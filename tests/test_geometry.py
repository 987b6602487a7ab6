"""gamead.geometry: known values worked by hand, and the invariances every caller relies on."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gamead import geometry as g

finite = st.floats(-100.0, 100.0, allow_nan=False)
angles = st.floats(-math.pi, math.pi, allow_nan=False)


def t(*values) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


def test_wrap_angle_known_values() -> None:
    np.testing.assert_allclose(g.wrap_angle(np.array([0.0, math.pi, -math.pi, 3 * math.pi, 2.5])),
                               [0.0, -math.pi, -math.pi, -math.pi, 2.5])  # fmt: skip
    assert g.wrap_angle(np.array([4.0]))[0] == pytest.approx(4.0 - 2 * math.pi)


def test_rotate_and_frames_known_values() -> None:
    np.testing.assert_allclose(g.rotate(np.array([1.0, 0.0]), math.pi / 2), [0.0, 1.0], atol=1e-12)
    pose = np.array([10.0, 5.0, math.pi / 2])  # at (10, 5), facing +y
    # a point 2 m ahead of that pose in the parent frame is (10, 7); in the pose's frame it is (2, 0)
    np.testing.assert_allclose(g.to_frame(np.array([10.0, 7.0]), pose), [2.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(g.from_frame(np.array([2.0, 0.0]), pose), [10.0, 7.0], atol=1e-12)
    # a point to the pose's left (parent -x) is +y in its frame
    np.testing.assert_allclose(g.to_frame(np.array([9.0, 5.0]), pose), [0.0, 1.0], atol=1e-12)
    rel = g.relative_pose(np.array([10.0, 7.0, math.pi]), pose)
    np.testing.assert_allclose(rel, [2.0, 0.0, math.pi / 2], atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(finite, finite, angles, finite, finite)
def test_to_frame_inverts_from_frame_for_numpy_and_torch(x, y, yaw, px, py) -> None:
    pose = np.array([x, y, yaw])
    point = np.array([px, py])
    np.testing.assert_allclose(g.from_frame(g.to_frame(point, pose), pose), point, atol=1e-9)
    back = g.from_frame(g.to_frame(torch.as_tensor(point), torch.as_tensor(pose)), torch.as_tensor(pose))
    np.testing.assert_allclose(back.numpy(), point, atol=1e-9)


def test_box_corners_counter_clockwise_known_values() -> None:
    corners = g.box_corners(np.array([1.0, 2.0, 4.0, 2.0, 0.0]))
    np.testing.assert_allclose(corners, [[3, 3], [-1, 3], [-1, 1], [3, 1]])
    turned = g.box_corners(np.array([0.0, 0.0, 4.0, 2.0, math.pi / 2]))
    np.testing.assert_allclose(turned, [[-1, 2], [-1, -2], [1, -2], [1, 2]], atol=1e-12)
    x, y = corners[:, 0], corners[:, 1]
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) == pytest.approx(8.0)  # positive area: CCW


def test_boxes_intersect_touching_apart_and_rotated() -> None:
    a = t(0.0, 0.0, 2.0, 2.0, 0.0)
    assert g.boxes_intersect(a, t(2.0, 0.0, 2.0, 2.0, 0.0))  # edges touch: counts (shapely intersects)
    assert not g.boxes_intersect(a, t(2.01, 0.0, 2.0, 2.0, 0.0))
    # a 45-degree square whose corner reaches sqrt(2) from its centre: apart at 1 + sqrt(2) + 0.01
    assert not g.boxes_intersect(a, t(1.0 + math.sqrt(2) + 0.01, 0.0, 2.0, 2.0, math.pi / 4))
    assert g.boxes_intersect(a, t(1.0 + math.sqrt(2) - 0.01, 0.0, 2.0, 2.0, math.pi / 4))
    # axis-aligned bounding boxes would overlap here, the rotated boxes do not
    assert not g.boxes_intersect(t(0.0, 0.0, 4.0, 0.2, math.pi / 4), t(1.2, -1.2, 4.0, 0.2, math.pi / 4))


def test_box_gap_known_values() -> None:
    a = t(0.0, 0.0, 2.0, 2.0, 0.0)
    assert float(g.box_gap(a, t(5.0, 0.0, 2.0, 2.0, 0.0))) == pytest.approx(3.0)
    assert float(g.box_gap(a, t(4.0, 4.0, 2.0, 2.0, 0.0))) == pytest.approx(math.sqrt(8.0))  # corner to corner
    assert float(g.box_gap(a, t(0.5, 0.0, 2.0, 2.0, 0.3))) == 0.0  # overlapping


def test_headings_and_the_two_static_rules() -> None:
    straight = t([1.0, 0.0], [2.0, 0.0], [3.0, 0.0])
    np.testing.assert_allclose(g.difference_headings(straight).numpy(), 0.0, atol=1e-12)
    left = t([0.0, 1.0], [0.0, 2.0], [0.0, 3.0])
    np.testing.assert_allclose(g.difference_headings(left).numpy(), math.pi / 2)
    # central differences with the origin prepended: step 1 sees q2 - q0 = (1, 1); last step q3 - q2 = (0, 1)
    bend = t([1.0, 0.0], [1.0, 1.0], [1.0, 2.0])
    np.testing.assert_allclose(g.difference_headings(bend).numpy(), [math.pi / 4, math.pi / 2, math.pi / 2])
    # moves 0.4 m, then stands: path length 0.4 < 0.5 (static), first-to-last 0 < 0.5 (static)
    stop = t([0.4, 0.3], [0.4, 0.3], [0.4, 0.3])
    assert float(g.path_length(stop)) == pytest.approx(0.5) and float(g.first_to_last_distance(stop)) == 0.0
    # moves 3 m in its first step, then stands: the path is long, first-to-last is 0 (SparseDrive calls it static)
    brake = t([3.0, 0.0], [3.0, 0.0], [3.0, 0.0])
    assert float(g.path_length(brake)) == pytest.approx(3.0) and float(g.first_to_last_distance(brake)) == 0.0
    tilted = t([0.3, 0.3], [0.3, 0.3], [0.3, 0.3])
    assert float(g.path_length(tilted)) < g.STATIC_MOTION
    np.testing.assert_allclose(g.trajectory_headings(tilted).numpy(), 0.0)  # static: straight ahead
    np.testing.assert_allclose(g.difference_headings(tilted).numpy()[0], math.pi / 4)


def test_velocity_from_positions_known_values() -> None:
    traj = np.array([[1.0, 0.0], [3.0, 0.0]])
    np.testing.assert_allclose(g.velocity_from_positions(traj), [[2.0, 0.0], [4.0, 0.0]])
    np.testing.assert_allclose(g.velocity_from_positions(traj, origin=np.array([1.0, 0.0])), [[0.0, 0.0], [4.0, 0.0]])


def test_ttc_and_risk_known_values() -> None:
    # an agent 20 m ahead closing at 10 m/s: TTC = 20 / (10 + eps)
    ttc = g.time_to_collision(t(20.0, 0.0), t(-10.0, 0.0))
    assert float(ttc) == pytest.approx(20.0 / (10.0 + g.TTC_EPS))
    assert float(g.time_to_collision(t(20.0, 0.0), t(10.0, 0.0))) == g.TTC_MAX  # opening: capped
    assert float(g.time_to_collision(t(0.0, 0.0), t(1.0, 0.0))) == 0.0  # same spot
    risk = g.pairwise_risk(t(0.0, 0.0), t(10.0, 0.0), t(20.0, 0.0), t(0.0, 0.0))
    assert float(risk) == pytest.approx(math.exp(-(20.0 / (10.0 + g.TTC_EPS)) / g.RISK_TAU - 20.0 / g.RISK_SIGMA))
    assert 0.0 < float(g.risk_kernel(t(8.0), t(100.0))) < 1e-8 and float(g.risk_kernel(t(0.0), t(0.0))) == 1.0


@settings(max_examples=40, deadline=None)
@given(finite, finite, finite, finite, angles)
def test_risk_is_invariant_under_rigid_motion(ax, ay, vx, vy, yaw) -> None:
    ego_p, ego_v = t(0.0, 0.0), t(5.0, 0.0)
    agent_p, agent_v = t(ax, ay), t(vx, vy)
    base = g.pairwise_risk(ego_p, ego_v, agent_p, agent_v)
    shift = t(3.0, -7.0)
    moved = g.pairwise_risk(
        g.rotate(ego_p, yaw) + shift, g.rotate(ego_v, yaw), g.rotate(agent_p, yaw) + shift, g.rotate(agent_v, yaw)
    )
    assert float(moved) == pytest.approx(float(base), rel=1e-6, abs=1e-12)


def test_hausdorff_known_values_and_symmetry() -> None:
    a = t([0.0, 0.0], [1.0, 0.0])
    b = t([0.0, 1.0], [1.0, 1.0], [5.0, 1.0])
    assert float(g.hausdorff(a, b)) == pytest.approx(math.hypot(4.0, 1.0))  # b's (5, 1) is 4.12 m from a
    assert float(g.hausdorff(b, a)) == float(g.hausdorff(a, b))
    assert float(g.hausdorff(a, a)) == 0.0


def test_resample_polyline_known_values_and_degenerate_inputs() -> None:
    out = g.resample_polyline(np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]]), 5)
    np.testing.assert_allclose(out, [[0, 0], [1, 0], [2, 0], [2, 1], [2, 2]])
    np.testing.assert_allclose(g.resample_polyline(np.array([[1.0, 2.0]]), 3), [[1, 2]] * 3)
    np.testing.assert_allclose(g.resample_polyline(np.array([[1.0, 2.0], [1.0, 2.0]]), 2), [[1, 2]] * 2)
    with pytest.raises(ValueError, match="expected a \\(L, 2\\) polyline"):
        g.resample_polyline(np.zeros((0, 2)), 4)


@given(st.integers(0, 2**31 - 1))
@settings(max_examples=40, deadline=None)
def test_inverse_4x4_is_the_inverse(seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    m = torch.randn(5, 4, 4, generator=gen, dtype=torch.float64) + 4.0 * torch.eye(4, dtype=torch.float64)
    inverse = g.inverse_4x4(m)
    assert torch.allclose(inverse, torch.linalg.inv(m), atol=1e-10, rtol=1e-10)
    assert torch.allclose(m @ inverse, torch.eye(4, dtype=torch.float64).expand(5, 4, 4), atol=1e-10)


def test_inverse_4x4_of_a_projection() -> None:
    intrinsics = torch.tensor([[100.0, 0, 80, 0], [0, 100.0, 40, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float64)
    pose = torch.eye(4, dtype=torch.float64)
    pose[:3, 3] = torch.tensor([1.5, -0.2, 1.6])
    pose[:2, :2] = torch.tensor([[0.0, -1.0], [1.0, 0.0]])
    lidar2img = intrinsics @ pose
    assert torch.allclose(g.inverse_4x4(lidar2img) @ lidar2img, torch.eye(4, dtype=torch.float64), atol=1e-12)


@given(st.lists(st.integers(0, 3), min_size=1, max_size=40), st.integers(1, 40))
@settings(max_examples=60, deadline=None)
def test_top_k_indices_breaks_ties_toward_the_lower_index(values: list[int], k: int) -> None:
    x = torch.tensor(values, dtype=torch.float32)[None]
    k = min(k, x.shape[1])
    got = g.top_k_indices(x, k, dim=1)[0].tolist()
    expected = sorted(range(len(values)), key=lambda i: (-values[i], i))[:k]  # value descending, then index
    assert got == expected
