"""GNSS to metres, the leaderboard's global plan, and the route planner that turns its RoadOptions into our commands.

GNSS: CARLA's GNSS sensor and the leaderboard's route (route_manipulation.location_to_gps) map a CARLA location to
latitude / longitude by a Mercator projection about the map's geo-reference (lat_ref, lon_ref), with scale
cos(lat_ref) and the equatorial radius 6378137 m; y grows southwards (CARLA's y is "right" of x = east). `gps_to_carla`
is its inverse (the agents of Bench2DriveZoo use the same one); `carla_to_gps` is the forward map the bridge uses to
play the GNSS. The agent does not know the map's reference, so it solves it from the first point of the global plan,
which the leaderboard hands over both in GNSS and in world coordinates (`solve_reference`).

Frames: `carla_to_canonical` turns CARLA (x, y right, yaw clockwise) into our right-handed global frame (x, y left,
yaw counter-clockwise): y and yaw change sign. The IMU compass is the heading from north (CARLA -y) clockwise, so the
canonical yaw is pi / 2 - compass (`compass_to_yaw`).

Commands: the global plan is a list of (point, RoadOption) (CARLA's agents.navigation RoadOption: VOID -1, LEFT 1,
RIGHT 2, STRAIGHT 3, LANEFOLLOW 4, CHANGELANELEFT 5, CHANGELANERIGHT 6; the leaderboard keeps one point every 50 m and
wherever the option changes). `RoutePlanner` keeps the ego's progress along the route (the nearest route point ahead
of the last one, searched within a window so that a route crossing itself is not confused) and gives the command
our model was trained on (gamead.world.World.route_command looks max(3 s x speed, 8 m) ahead): the first LEFT / RIGHT /
CHANGELANELEFT / CHANGELANERIGHT option met between the ego and that look-ahead distance along the route gives LEFT or
RIGHT, anything else (STRAIGHT, LANEFOLLOW, VOID) STRAIGHT.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from gamead import geometry
from gamead.types import Command

EARTH_RADIUS = 6378137.0
"""Metres; the equatorial radius of CARLA's GNSS projection."""


class RoadOption(enum.IntEnum):
    """CARLA's agents.navigation.local_planner.RoadOption values (the global plan's second element)."""

    VOID = -1
    LEFT = 1
    RIGHT = 2
    STRAIGHT = 3
    LANEFOLLOW = 4
    CHANGELANELEFT = 5
    CHANGELANERIGHT = 6


ROAD_OPTION_COMMAND: dict[RoadOption, Command] = {
    RoadOption.VOID: Command.STRAIGHT,
    RoadOption.LEFT: Command.LEFT,
    RoadOption.RIGHT: Command.RIGHT,
    RoadOption.STRAIGHT: Command.STRAIGHT,
    RoadOption.LANEFOLLOW: Command.STRAIGHT,
    RoadOption.CHANGELANELEFT: Command.LEFT,
    RoadOption.CHANGELANERIGHT: Command.RIGHT,
}
"""Our three commands (SparseDrive's order) for CARLA's six road options."""


def road_option(value: Any) -> RoadOption:
    """A RoadOption from CARLA's enum (by its value), our RoadOption or a plain int."""
    raw = getattr(value, "value", value)
    try:
        return RoadOption(int(raw))
    except (TypeError, ValueError) as err:
        raise ValueError(f"global plan: expected a RoadOption (-1, 1 ... 6), got {value!r}") from err


# --- GNSS <-> metres ------------------------------------------------------------------------------------------------


def _mercator(lat: float | np.ndarray) -> float | np.ndarray:
    return np.log(np.tan((90.0 + np.asarray(lat)) * math.pi / 360.0))


def carla_to_gps(xy: np.ndarray, lat_ref: float, lon_ref: float) -> np.ndarray:
    """CARLA locations (..., 2) (x, y right) -> (..., 2) latitude, longitude in degrees (CARLA's projection)."""
    xy = np.asarray(xy, dtype=np.float64)
    scale = math.cos(math.radians(lat_ref))
    mx = scale * lon_ref * math.pi * EARTH_RADIUS / 180.0 + xy[..., 0]
    my = scale * EARTH_RADIUS * _mercator(lat_ref) - xy[..., 1]
    lon = mx * 180.0 / (math.pi * EARTH_RADIUS * scale)
    lat = 360.0 * np.arctan(np.exp(my / (EARTH_RADIUS * scale))) / math.pi - 90.0
    return np.stack([lat, lon], -1)


def gps_to_carla(latlon: np.ndarray, lat_ref: float, lon_ref: float) -> np.ndarray:
    """(..., 2) latitude, longitude in degrees -> CARLA locations (..., 2) in metres (the inverse of carla_to_gps)."""
    latlon = np.asarray(latlon, dtype=np.float64)
    scale = math.cos(math.radians(lat_ref))
    x = (latlon[..., 1] - lon_ref) * math.pi * EARTH_RADIUS * scale / 180.0
    y = scale * EARTH_RADIUS * (_mercator(lat_ref) - _mercator(latlon[..., 0]))
    return np.stack([x, y], -1)


def solve_reference(latlon: Sequence[float], xy: Sequence[float], iterations: int = 50) -> tuple[float, float]:
    """The map's (lat_ref, lon_ref) in degrees from one point known both ways: GNSS (lat, lon) and CARLA (x, y).

    Newton on lat_ref for y = R cos(lat_ref) (merc(lat_ref) - merc(lat)), started at lat; then lon_ref follows from x.
    """
    lat, lon = float(latlon[0]), float(latlon[1])
    x, y = float(xy[0]), float(xy[1])

    def residual(ref: float) -> float:
        return EARTH_RADIUS * math.cos(math.radians(ref)) * float(_mercator(ref) - _mercator(lat)) - y

    ref = lat
    for _ in range(iterations):
        h = 1e-7
        slope = (residual(ref + h) - residual(ref - h)) / (2 * h)
        step = residual(ref) / slope
        ref -= step
        if abs(step) < 1e-12:
            break
    lon_ref = lon - x * 180.0 / (math.pi * EARTH_RADIUS * math.cos(math.radians(ref)))
    return ref, lon_ref


def carla_to_canonical(xy: np.ndarray) -> np.ndarray:
    """CARLA (..., 2) x, y right -> canonical (..., 2) x, y left (and back: the map is its own inverse)."""
    return np.asarray(xy, dtype=np.float64) * np.array([1.0, -1.0])


def compass_to_yaw(compass: float) -> float:
    """IMU compass (radians from north = CARLA -y, clockwise) -> canonical yaw (radians, counter-clockwise from x)."""
    return float(geometry.wrap_angle(math.pi / 2.0 - compass))


def yaw_to_compass(yaw: float) -> float:
    """Canonical yaw -> the IMU compass in [0, 2 pi) (the bridge plays the IMU with it)."""
    return float((math.pi / 2.0 - yaw) % (2.0 * math.pi))


# --- the route planner ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RouteConfig:
    """How the route planner follows the global plan.

    Attributes:
        horizon: seconds of driving looked ahead for a turn (World.route_command: 3 s).
        min_lookahead: metres looked ahead at least (World.route_command: 8 m).
        search_window: metres of route ahead of the last matched point searched for the ego's progress.
    """

    horizon: float = 3.0
    min_lookahead: float = 8.0
    search_window: float = 60.0


@dataclasses.dataclass(frozen=True)
class Route:
    """A global plan in the canonical global frame.

    Attributes:
        points: (L, 2) route points, metres.
        options: (L,) RoadOption values (int64) of the points.
        s: (L,) metres of route from the first point (cumulative polyline length).
    """

    points: np.ndarray
    options: np.ndarray
    s: np.ndarray

    @staticmethod
    def from_plan(points: np.ndarray, options: Sequence[Any]) -> Route:
        """From (L, 2) canonical points and their L road options (CARLA's enum or ints)."""
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 2 or len(points) < 1 or len(points) != len(options):
            raise ValueError(f"global plan: expected L >= 1 points (L, 2) with L road options, got {points.shape}")
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
        return Route(points, np.array([road_option(o) for o in options], dtype=np.int64), s)


def progress(route: Route, xy: np.ndarray, last: float, cfg: RouteConfig) -> float:
    """Metres along the route of the ego at canonical `xy`: its projection on the route segments that lie within
    [last - 5 m, last + cfg.search_window] of arc length (never going back more than 5 m)."""
    if len(route.points) == 1:
        return 0.0
    a, b = route.points[:-1], route.points[1:]
    seg = b - a
    length2 = np.maximum((seg**2).sum(1), 1e-12)
    t = np.clip(((xy - a) * seg).sum(1) / length2, 0.0, 1.0)
    foot = a + t[:, None] * seg
    s = route.s[:-1] + t * np.sqrt(length2)
    window = (route.s[1:] >= last - 5.0) & (route.s[:-1] <= last + cfg.search_window)
    d = np.where(window, np.linalg.norm(foot - xy, axis=1), np.inf)
    i = int(np.argmin(d))
    return float(max(s[i], last - 5.0)) if np.isfinite(d[i]) else last


def route_command(route: Route, s_ego: float, speed: float, cfg: RouteConfig) -> Command:
    """Our command at s_ego metres along the route: the first turn option within max(horizon x speed, min_lookahead)
    metres ahead (LEFT / RIGHT / lane changes), else STRAIGHT. A point's option covers the segment it starts."""
    ahead = s_ego + max(cfg.horizon * max(speed, 0.0), cfg.min_lookahead)
    seg_end = np.append(route.s[1:], np.inf)
    covered = (seg_end > s_ego) & (route.s <= ahead)
    for option in route.options[covered]:
        command = ROAD_OPTION_COMMAND[RoadOption(int(option))]
        if command != Command.STRAIGHT:
            return command
    return Command.STRAIGHT
