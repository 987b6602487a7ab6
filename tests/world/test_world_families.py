"""Family definitions (defaults, environments, start lanes, lane routes, the context they read), lane routes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gamead.world import families
from gamead.world.highway import IntersectionIDM, TrafficIDM
from gamead.world.routes import Route
from gamead.world.world import World


def test_every_family_has_a_definition_and_its_defaults():
    assert families.FAMILIES == ("intersection", "roundabout", "merge", "highway", "city")
    for name in families.FAMILIES:
        definition = families.definition(name)
        assert definition.name == name
        cfg = families.family_config(name)
        assert {k: getattr(cfg, k) for k in definition.defaults} == dict(definition.defaults)
    assert families.family_config("merge").lanes == 2 and families.family_config("highway").lanes == 4
    assert families.family_config("city").density == 1.0 and families.family_config("intersection").density == 0.0
    assert families.family_config("merge", lanes=3, traffic=5).lanes == 3
    with pytest.raises(ValueError, match=r"expected one of .*intersection"):
        families.definition("motorway")
    with pytest.raises(ValueError, match=r"WorldConfig\.family"):
        families.WorldConfig(family="motorway")


def test_only_the_intersection_uses_its_own_traffic_class():
    # highway-env's intersection overwrites IDM parameters on the class it spawns: no other family may share it
    assert families.definition("intersection").traffic_class is IntersectionIDM
    for name in ("roundabout", "merge", "highway"):
        assert families.definition(name).traffic_class is TrafficIDM
    env = families.make_env(families.family_config("intersection", traffic=2), seed=0)
    assert all(type(v) is IntersectionIDM for v in env.road.vehicles if v is not env.vehicle)


@pytest.mark.parametrize(
    "name, routes",
    [("intersection", 1), ("roundabout", 1), ("merge", 3), ("highway", 4)],  # merge: ramp + 2 lanes; highway: 4 lanes
)
def test_lane_routes_start_on_the_ego_lane(name, routes):
    world = World(families.family_config(name, episode_keyframes=1))
    world.reset(2)
    assert len(world.paths) == routes
    _, lateral, _ = world.paths[0].project(world.ego.position)
    assert abs(lateral) < 0.5  # the ego starts on the first lane route
    if name == "merge":  # progress is measured along the main road's merge-side lane
        assert world.route.lanes == [("a", "b", 1), ("b", "c", 1), ("c", "d", 1)]
    else:
        assert world.route.lanes == world.ego.route


def test_route_known_values():
    points = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 1.0]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    route = Route(points=points, s=s, lanes=[("a", "b", 0)])
    assert route.length == pytest.approx(2.0 + math.sqrt(2.0))
    along, lateral, index = route.project(np.array([1.5, 0.5]))
    assert along == pytest.approx(1.5) and lateral == pytest.approx(0.5) and index in (1, 2)
    np.testing.assert_allclose(route.interpolate(np.array([-1.0, 0.5, 99.0])), [[0, 0], [0.5, 0], [3, 1]])
    np.testing.assert_allclose(route.tangent(np.array(0.5)), [1.0, 0.0])
    assert route.curvature().shape == (4,) and route.curvature()[0] > 0.0  # the 45-degree bend is in the window


@pytest.mark.parametrize("name", families.FAMILIES)
def test_a_family_starts_an_episode_from_its_context_alone(name):
    """A family reads the episode only through its FamilyContext (no World): the start it gives from a context built
    by hand is the World's, and the World's context holds the World's own road and random stream."""
    cfg = families.family_config(name, episode_keyframes=1)
    env = families.make_env(cfg, seed=5)
    ctx = families.FamilyContext(config=cfg, env=env, road=env.road, rng=np.random.default_rng(5))
    definition = families.definition(name)
    start = definition.start(ctx)
    lanes = definition.route_lanes(ctx, start)
    world = World(cfg)
    world.reset(5)
    assert world.context.road is world.road and world.context.rng is world.rng
    np.testing.assert_allclose(start.position, world.ego.position, atol=1e-9)
    assert lanes == world.route.lanes
    assert len(definition.lane_routes(ctx, start, lanes)) == len(world.paths)
