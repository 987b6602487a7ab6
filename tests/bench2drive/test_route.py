"""GNSS to metres with CARLA's projection, the reference solved from the global plan, RoadOptions to our commands,
and the compass convention."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gamead.bench2drive import route as rt
from gamead.types import Command


@pytest.mark.parametrize("ref", [(0.0, 0.0), (42.0, 2.0), (-33.9, 151.2)])
def test_gnss_round_trip_and_reference(ref) -> None:
    xy = np.array([[0.0, 0.0], [120.5, -340.25], [-800.0, 655.0]])
    latlon = rt.carla_to_gps(xy, *ref)
    np.testing.assert_allclose(rt.gps_to_carla(latlon, *ref), xy, atol=1e-6)
    solved = rt.solve_reference(latlon[1], xy[1])
    np.testing.assert_allclose(solved, ref, atol=1e-9)
    np.testing.assert_allclose(rt.gps_to_carla(latlon, *solved), xy, atol=1e-4)


def test_latitude_grows_northwards_which_is_carla_minus_y() -> None:
    north, south = rt.carla_to_gps(np.array([[0.0, -100.0], [0.0, 100.0]]), 42.0, 2.0)
    assert north[0] > south[0]


def test_compass_convention() -> None:
    assert rt.compass_to_yaw(0.0) == pytest.approx(math.pi / 2)  # facing north = canonical +y
    assert rt.compass_to_yaw(math.pi / 2) == pytest.approx(0.0)  # facing east = CARLA +x
    for yaw in (-3.0, -1.0, 0.0, 0.5, 3.1):
        assert rt.compass_to_yaw(rt.yaw_to_compass(yaw)) == pytest.approx(yaw)


def test_road_options_become_our_commands_within_the_lookahead() -> None:
    points = np.stack([np.arange(60.0), np.zeros(60)], -1)
    options = [rt.RoadOption.LANEFOLLOW] * 60
    options[30:40] = [rt.RoadOption.LEFT] * 10
    route = rt.Route.from_plan(points, options)
    cfg = rt.RouteConfig()
    assert rt.route_command(route, 0.0, 5.0, cfg) == Command.STRAIGHT  # 15 m ahead: no turn yet
    assert rt.route_command(route, 20.0, 5.0, cfg) == Command.LEFT
    assert rt.route_command(route, 45.0, 5.0, cfg) == Command.STRAIGHT  # past the turn
    assert rt.progress(route, np.array([20.3, 1.0]), 10.0, cfg) == pytest.approx(20.3)
    assert rt.road_option(6) == rt.RoadOption.CHANGELANERIGHT
    assert rt.ROAD_OPTION_COMMAND[rt.RoadOption.CHANGELANERIGHT] == Command.RIGHT
    with pytest.raises(ValueError, match="RoadOption"):
        rt.road_option("left")
