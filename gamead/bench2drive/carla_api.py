"""The few CARLA and leaderboard types the agent and the bridge touch, with small stand-ins when they are missing.

`carla` is an optional extra (`pip install gamead[carla]`: its 0.9.16 client wheel works without a server); without
it, `VehicleControl`, `Location` and `Transform` below carry the same fields. The leaderboard's `AutonomousAgent`
(Bench2Drive's leaderboard/leaderboard/autoagents/autonomous_agent.py) is the agent's base class when it can be
imported (inside Bench2Drive, with CARLA's PythonAPI on the path); otherwise `object`.
"""

from __future__ import annotations

import dataclasses
import importlib
from types import ModuleType
from typing import Any


def carla_module() -> ModuleType | None:
    """The `carla` client package, or None when it is not installed."""
    try:
        return importlib.import_module("carla")
    except ImportError:
        return None


def leaderboard_base() -> tuple[type, Any]:
    """(AutonomousAgent, Track.SENSORS) from the leaderboard when importable, else (object, "SENSORS")."""
    try:
        module = importlib.import_module("leaderboard.autoagents.autonomous_agent")
    except Exception:  # not inside Bench2Drive (ImportError) or CARLA's own modules missing
        return object, "SENSORS"
    return module.AutonomousAgent, module.Track.SENSORS


@dataclasses.dataclass
class VehicleControl:
    """Stand-in for carla.VehicleControl (same fields and defaults; mutable, as the leaderboard sets
    manual_gear_shift on what run_step returns). steer in [-1, 1] is positive to the RIGHT (CARLA)."""

    throttle: float = 0.0
    steer: float = 0.0
    brake: float = 0.0
    hand_brake: bool = False
    reverse: bool = False
    manual_gear_shift: bool = False
    gear: int = 0


@dataclasses.dataclass
class Location:
    """Stand-in for carla.Location: metres in CARLA's frame (x forward/east, y right/south, z up)."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


@dataclasses.dataclass
class Rotation:
    """Stand-in for carla.Rotation: degrees; yaw clockwise seen from above."""

    pitch: float = 0.0
    yaw: float = 0.0
    roll: float = 0.0


@dataclasses.dataclass
class Transform:
    """Stand-in for carla.Transform."""

    location: Location = dataclasses.field(default_factory=Location)
    rotation: Rotation = dataclasses.field(default_factory=Rotation)


def vehicle_control(throttle: float, steer: float, brake: float) -> Any:
    """A carla.VehicleControl when carla is installed, else the stand-in; steer positive to the RIGHT."""
    carla = carla_module()
    cls = carla.VehicleControl if carla is not None else VehicleControl
    return cls(throttle=float(throttle), steer=float(steer), brake=float(brake))


def transform(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> Any:
    """A carla.Transform (or the stand-in) at CARLA location (x, y, z) with yaw in degrees."""
    carla = carla_module()
    if carla is None:
        return Transform(Location(x, y, z), Rotation(yaw=yaw))
    return carla.Transform(carla.Location(x=x, y=y, z=z), carla.Rotation(yaw=yaw))
