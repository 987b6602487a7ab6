"""highway-env 1.12.1 adapters: its screen frame <-> the canonical frame, our traffic classes, the scripted ego, and
road copies for look-ahead roll-outs.

Frames. highway-env's world frame is a screen frame: x right, y DOWN, headings measured from x towards y (clockwise on
screen). The canonical global frame (types.Frame.ego_pose) is x_g = x_he, y_g = -y_he, yaw_g = -heading_he, which makes
it right-handed (x east-like, y north-like, yaw counter-clockwise) and keeps the picture the same. Everything stored is
then moved into the canonical ego frame of its keyframe with geometry.to_frame (x forward, y left).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from gamead import geometry
from gamead.types import EGO_LENGTH, EGO_WIDTH
from gamead.world.speedups import install_fast_road

# --- frame conversion -------------------------------------------------------------------------------------------


def he_to_global(xy: np.ndarray) -> np.ndarray:
    """highway-env positions (..., 2) (screen frame, y down) -> canonical global positions (y up). Exact."""
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack([xy[..., 0], -xy[..., 1]], -1)


def global_to_he(xy: np.ndarray) -> np.ndarray:
    """Canonical global positions (..., 2) -> highway-env positions. The inverse (and the same map) of he_to_global."""
    return he_to_global(xy)


def he_heading_to_yaw(heading: np.ndarray | float) -> np.ndarray:
    """highway-env heading (clockwise on screen, from x towards y-down) -> canonical yaw (counter-clockwise)."""
    return geometry.wrap_angle(-np.asarray(heading, dtype=np.float64))


def yaw_to_he_heading(yaw: np.ndarray | float) -> np.ndarray:
    """Canonical yaw -> highway-env heading. The inverse of he_heading_to_yaw (up to wrapping)."""
    return geometry.wrap_angle(-np.asarray(yaw, dtype=np.float64))


# --- traffic models ---------------------------------------------------------------------------------------------


class ForwardIDM(IDMVehicle):
    """highway-env's IDM/MOBIL vehicle that never drives backwards and stands still while it yields.

    highway-env integrates the speed without a floor (Vehicle.MIN_SPEED is -40 m/s): an IDM vehicle that brakes hard
    (behind a close leader, or when told to yield) overshoots to a negative speed and creeps backwards. And a vehicle
    told to yield (RegulatedRoad sets its target speed to 0) gets, once at rest, IDM's free-road term
    a (1 - (0 / v0)^delta) = +a, then the full braking of the zero target: it jitters back and forth at up to
    ACC_MAX x dt. Here the speed is floored at 0 after every step (so a position never moves backwards), and with a
    target speed of 0 the acceleration is at most 0 (a yielding vehicle brakes to a stop and stays there until it is
    released).
    """

    def acceleration(self, ego_vehicle, front_vehicle=None, rear_vehicle=None) -> float:
        acc = super().acceleration(ego_vehicle, front_vehicle, rear_vehicle)
        if getattr(ego_vehicle, "target_speed", 1.0) <= 0.0:
            return min(acc, 0.0)
        return acc

    def step(self, dt: float) -> None:
        super().step(dt)
        self.speed = max(float(self.speed), 0.0)  # type: ignore[has-type]  # highway-env's


class TrafficIDM(ForwardIDM):
    """The traffic class of every family but the intersection's (a class of our own).

    highway-env's intersection environment overwrites IDM parameters on the class it spawns (jam distance 7 m,
    comfort accelerations 6 / -3 m/s^2); giving each family its own subclass keeps that from leaking into the others.
    """


class IntersectionIDM(ForwardIDM):
    """The intersection family's traffic class (highway-env sets its IDM parameters at reset)."""


# --- the ego ----------------------------------------------------------------------------------------------------


class ScriptedVehicle(Vehicle):
    """A vehicle whose state is set, at every simulation step, from a script of states (highway-env frame).

    The world's ego and the expert's roll-out ghosts are ScriptedVehicles; other vehicles see them as ordinary
    vehicles. `script` rows are (x, y, heading, speed), one per upcoming step; when it runs out the vehicle stops.
    """

    LENGTH = EGO_LENGTH
    WIDTH = EGO_WIDTH
    hits_crowd = True
    """Collides with crowd bodies (crowd.py); IDM traffic does not (speedups.physics_step)."""

    def __init__(self, road, position, heading: float = 0.0, speed: float = 0.0, route=None):
        super().__init__(road, position, heading, speed)
        self.route = list(route or [])
        self.script = np.zeros((0, 4))
        self.cursor = 0

    def set_script(self, states: np.ndarray) -> None:
        """Replace the script with `states` (S, 4) = x, y, heading, speed in highway-env's frame."""
        self.script = np.asarray(states, dtype=np.float64)
        self.cursor = 0

    def act(self, action: dict | str | None = None) -> None:
        """Scripted: there is no action to take."""

    def step(self, dt: float) -> None:
        if self.cursor < len(self.script):
            x, y, heading, speed = self.script[self.cursor]
            self.cursor += 1
            self.position = np.array([x, y], dtype=np.float64)
            self.heading, self.speed = float(heading), float(speed)
        else:
            self.speed = 0.0
        self.impact = None
        self.on_state_update()


# --- road copies ------------------------------------------------------------------------------------------------


def deep_copy_road(road, vehicles: Sequence) -> tuple[Any, dict]:
    """A copy of `road` holding copies of `vehicles` (and the same static objects); the network is shared.

    Returns (road copy, {id(original vehicle): copy}). Lanes and the network are not copied (they are static).
    """
    memo: dict[int, object] = {id(road.network): road.network}
    for lane in road.network.lanes_list():
        memo[id(lane)] = lane
    clone = copy.copy(road)
    memo[id(road)] = clone
    if hasattr(road, "np_random"):
        memo[id(road.np_random)] = road.np_random
    copies = [copy.deepcopy(v, memo) for v in vehicles]
    clone.vehicles = copies
    clone.objects = list(road.objects)
    clone._position_cache = None
    if "neighbour_vehicles" in road.__dict__:  # re-bind to the clone, or it would search the original's vehicles
        install_fast_road(clone)
    return clone, {id(v): c for v, c in zip(vehicles, copies, strict=True)}
