"""Plan -> control -> ego motion, as Bench2Drive agents turn a plan into vehicle control.

Two egos drive a plan in the world, selectable by name (`EGO_MODELS`, `--ego pid|exact`):

- "exact": the ego follows the plan exactly (the World's own default: a cubic Hermite from the current state to the
  first waypoint, gamead.world.ego.ExactFollower). What open-loop imitation assumes.
- "pid": the plan is turned into throttle / brake / steer by two PID loops and the ego moves by a kinematic bicycle
  model, so a plan that cannot be tracked (too sharp, too fast a change of speed) is not driven as drawn
  (`PIDFollower`, which plugs into the World as its ego follower).

The PID controller is Bench2Drive's (as in its UniAD / VAD / TCP agents), written from the published description:

- turn PID (K_P 0.75, K_I 0.75, K_D 0.3) and speed PID (K_P 5.0, K_I 0.5, K_D 1.0), each over a window of the last
  40 errors: output = K_P e + K_I mean(window) + K_D (e - previous e);
- desired speed = spacing of the first two waypoints / 0.5 s; brake when the desired speed is below 0.4 m/s or the
  current speed is more than 10 % over it; throttle = speed PID of the speed error clipped to [0, 0.25], clipped to
  [0, 0.75], zero while braking;
- steer: aim point = mean of the first two waypoints; error = its bearing / 90 degrees (here positive to the LEFT:
  canonical frame, y left); steer = turn PID clipped to [-1, 1]; zero error while standing (< 0.01 m/s).

Our additions, because the plan is re-planned only at 2 Hz while control runs at `control_hz`: the waypoints are
time-shifted by the time elapsed since the plan was made (at elapsed t the controller sees the plan's positions at
t + 0.5 s and t + 1.0 s, linearly interpolated with the origin at t = 0), moved into the ego's current frame. The
bicycle maps throttle to acceleration (throttle x max_acceleration), brake to a fixed deceleration, steer to a front
wheel angle (steer x max_steer), with the reference point at the box centre (rear axle half a wheelbase behind).

Controller state (the two PID windows) is passed in and returned, never stored on an object (STYLE habit 8).
"""

from __future__ import annotations

import dataclasses
import enum
import math

import numpy as np

from gamead import geometry
from gamead.types import EGO_LENGTH, KEYFRAME_DT
from gamead.world.ego import EgoAtKeyframe

EGO_MODELS: tuple[str, ...] = ("exact", "pid")
"""Names of the egos: "exact" follows the plan exactly (World default), "pid" follows PID control + bicycle."""


@dataclasses.dataclass(frozen=True)
class PIDGains:
    """One PID loop over a sliding window of errors (Bench2Drive's form).

    Attributes:
        k_p: proportional gain.
        k_i: gain on the mean of the error window (Bench2Drive's "integral").
        k_d: gain on the difference of the last two errors.
        window: number of past errors kept (Bench2Drive: 40 control ticks).
    """

    k_p: float
    k_i: float
    k_d: float
    window: int = 40

    def __post_init__(self) -> None:
        if self.window < 1:
            raise ValueError(f"PIDGains.window: expected >= 1, got {self.window}")


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Bench2Drive's plan-to-control loop and the kinematic bicycle that carries it out.

    Attributes:
        turn: lateral PID on the normalised bearing of the aim point (Bench2Drive 0.75 / 0.75 / 0.3, window 40).
        speed: longitudinal PID on the speed error (Bench2Drive 5.0 / 0.5 / 1.0, window 40).
        brake_speed: brake when the desired speed is below this (m/s; Bench2Drive 0.4).
        brake_ratio: brake when speed / desired speed exceeds this (Bench2Drive 1.1, i.e. 10 % over).
        clip_delta: the speed error fed to the speed PID is clipped to [0, clip_delta] m/s (Bench2Drive 0.25).
        max_throttle: throttle is clipped to [0, max_throttle] (Bench2Drive 0.75).
        standing_speed: below this speed (m/s) the steering error is zero (Bench2Drive 0.01).
        waypoint_dt: seconds between plan waypoints (0.5).
        control_hz: control ticks per second (Bench2Drive's CARLA runs at 20 Hz; the PID window counts ticks).
        max_acceleration: m/s^2 at throttle 1 (the bicycle's longitudinal model).
        brake_deceleration: m/s^2 while braking (Bench2Drive brakes fully: brake = 1).
        max_steer: front wheel angle in radians at steer 1 (CARLA's default car: 70 degrees).
        wheelbase: metres between the axles (0.6 x the ego length, as the World's steering estimate).
        max_speed: the bicycle's speed cap in m/s.
    """

    turn: PIDGains = PIDGains(0.75, 0.75, 0.3, 40)
    speed: PIDGains = PIDGains(5.0, 0.5, 1.0, 40)
    brake_speed: float = 0.4
    brake_ratio: float = 1.1
    clip_delta: float = 0.25
    max_throttle: float = 0.75
    standing_speed: float = 0.01
    waypoint_dt: float = KEYFRAME_DT
    control_hz: int = 20
    max_acceleration: float = 4.0
    brake_deceleration: float = 6.0
    max_steer: float = math.radians(70.0)
    wheelbase: float = 0.6 * EGO_LENGTH
    max_speed: float = 40.0

    def __post_init__(self) -> None:
        if self.control_hz < 1:
            raise ValueError(f"ControllerConfig.control_hz: expected >= 1, got {self.control_hz}")
        if self.wheelbase <= 0 or self.waypoint_dt <= 0:
            raise ValueError("ControllerConfig: wheelbase and waypoint_dt must be positive")


class StateIndex(enum.IntEnum):
    """Columns of an ego state (..., 4): position, heading (canonical, counter-clockwise) and speed."""

    X = 0
    Y = 1
    YAW = 2
    SPEED = 3


@dataclasses.dataclass(frozen=True)
class Control:
    """One control command, CARLA's ranges.

    Attributes:
        throttle: in [0, 1].
        brake: 0 or 1 (Bench2Drive brakes fully or not at all).
        steer: in [-1, 1], positive to the LEFT (canonical frame).
    """

    throttle: float
    brake: float
    steer: float


@dataclasses.dataclass(frozen=True)
class ControllerState:
    """The two PID windows, oldest error first (passed in and returned by `control_step`).

    Attributes:
        turn: past steering errors.
        speed: past speed errors.
    """

    turn: tuple[float, ...] = ()
    speed: tuple[float, ...] = ()


def pid_step(gains: PIDGains, window: tuple[float, ...], error: float) -> tuple[float, tuple[float, ...]]:
    """One PID tick: (output, new window). Output = K_P e + K_I mean(window) + K_D (e - previous e)."""
    window = (*window, float(error))[-gains.window :]
    derivative = window[-1] - window[-2] if len(window) >= 2 else 0.0
    integral = float(np.mean(window))
    return gains.k_p * error + gains.k_i * integral + gains.k_d * derivative, window


def desired_speed(waypoints: np.ndarray, cfg: ControllerConfig) -> float:
    """Speed in m/s implied by the spacing of the first two waypoints (N >= 2, 2) taken `waypoint_dt` apart."""
    return float(np.linalg.norm(waypoints[1] - waypoints[0]) / cfg.waypoint_dt)


def control_step(
    cfg: ControllerConfig, state: ControllerState, waypoints: np.ndarray, speed: float
) -> tuple[Control, ControllerState]:
    """Bench2Drive's PID control from waypoints (>= 2, 2) in the CURRENT ego frame (x forward, y left) and speed."""
    waypoints = np.asarray(waypoints, dtype=np.float64)
    if waypoints.ndim != 2 or waypoints.shape[0] < 2 or waypoints.shape[1] != 2:
        raise ValueError(f"control_step waypoints: expected (>=2, 2) in the ego frame, got {waypoints.shape}")
    target = desired_speed(waypoints, cfg)
    brake = target < cfg.brake_speed or speed / max(target, 1e-9) > cfg.brake_ratio
    delta = float(np.clip(target - speed, 0.0, cfg.clip_delta))
    throttle, speed_window = pid_step(cfg.speed, state.speed, delta)
    throttle = 0.0 if brake else float(np.clip(throttle, 0.0, cfg.max_throttle))
    aim = (waypoints[0] + waypoints[1]) / 2.0
    bearing = math.atan2(aim[1], aim[0]) / (math.pi / 2)
    if speed < cfg.standing_speed:
        bearing = 0.0
    steer, turn_window = pid_step(cfg.turn, state.turn, bearing)
    control = Control(throttle=throttle, brake=1.0 if brake else 0.0, steer=float(np.clip(steer, -1.0, 1.0)))
    return control, ControllerState(turn=turn_window, speed=speed_window)


def bicycle_step(cfg: ControllerConfig, state: np.ndarray, control: Control, dt: float) -> np.ndarray:
    """Kinematic bicycle, centre reference: state (4,) StateIndex -> state after dt seconds of `control`.

    slip beta = atan(tan(delta) / 2) (centre half a wheelbase from each axle); x' = v cos(yaw + beta),
    y' = v sin(yaw + beta), yaw' = 2 v sin(beta) / wheelbase, v' = throttle x a_max or -brake x b (speed kept >= 0).
    """
    x, y, yaw, v = (float(s) for s in state)
    delta = control.steer * cfg.max_steer
    beta = math.atan(math.tan(delta) / 2.0)
    accel = control.throttle * cfg.max_acceleration - control.brake * cfg.brake_deceleration
    v_next = float(np.clip(v + accel * dt, 0.0, cfg.max_speed))
    v_mid = (v + v_next) / 2.0
    yaw_mid = yaw + v_mid * 2.0 * math.sin(beta) / cfg.wheelbase * dt / 2.0
    x += v_mid * math.cos(yaw_mid + beta) * dt
    y += v_mid * math.sin(yaw_mid + beta) * dt
    yaw = float(geometry.wrap_angle(yaw + v_mid * 2.0 * math.sin(beta) / cfg.wheelbase * dt))
    return np.array([x, y, yaw, v_next])


def shifted_waypoints(plan: np.ndarray, elapsed: float, cfg: ControllerConfig) -> np.ndarray:
    """The plan's positions at elapsed + dt and elapsed + 2 dt (2, 2), in the plan's frame (origin at time 0).

    Linear interpolation over the plan's times (0, dt, ..., T dt) with the origin prepended; past the last waypoint
    the last segment is extended at constant velocity.
    """
    plan = np.asarray(plan, dtype=np.float64)
    points = np.concatenate([np.zeros((1, 2)), plan], 0)  # (T+1, 2)
    times = np.arange(len(points)) * cfg.waypoint_dt
    query = elapsed + cfg.waypoint_dt * np.array([1.0, 2.0])
    out = np.stack([np.interp(query, times, points[:, 0]), np.interp(query, times, points[:, 1])], -1)
    beyond = query > times[-1]
    if beyond.any() and len(points) >= 2:
        velocity = (points[-1] - points[-2]) / cfg.waypoint_dt
        out[beyond] = points[-1] + velocity * (query[beyond] - times[-1])[:, None]
    return out


def follow_plan(
    cfg: ControllerConfig,
    state: ControllerState,
    plan: np.ndarray,
    speed: float,
    duration: float,
    sample_dt: float,
) -> tuple[np.ndarray, ControllerState]:
    """Drive `plan` (T, 2) (ego frame at the time it was made) for `duration` s from pose 0 at `speed`.

    Control runs at cfg.control_hz; returns the ego states (S, 4) StateIndex in the plan's frame every `sample_dt`
    seconds (S = round(duration / sample_dt), the first one sample_dt after the start) and the controller state.
    """
    plan = np.asarray(plan, dtype=np.float64)
    if plan.ndim != 2 or plan.shape[1] != 2 or len(plan) < 1 or not np.isfinite(plan).all():
        raise ValueError(f"follow_plan plan: expected a finite (T>=1, 2) array in the ego frame, got {plan.shape}")
    ticks_per_sample = max(1, round(sample_dt * cfg.control_hz))
    dt = sample_dt / ticks_per_sample
    ego = np.array([0.0, 0.0, 0.0, float(speed)])
    samples = []
    elapsed = 0.0
    for _ in range(round(duration / sample_dt)):
        for _ in range(ticks_per_sample):
            local = geometry.to_frame(shifted_waypoints(plan, elapsed, cfg), ego[:3])
            control, state = control_step(cfg, state, local, ego[StateIndex.SPEED])
            ego = bicycle_step(cfg, ego, control, dt)
            elapsed += dt
        samples.append(ego.copy())
    return np.stack(samples), state


class PIDFollower:
    """The World's ego follower (gamead.world.ego.EgoFollower) that drives each plan with `follow_plan`: Bench2Drive's
    PID controller and the kinematic bicycle, from the ego's current speed. Its state is the ControllerState (the PID
    windows), carried from keyframe to keyframe and reset with the episode."""

    def __init__(self, config: ControllerConfig | None = None):
        self.config = config or ControllerConfig()

    def initial_state(self) -> ControllerState:
        return ControllerState()

    def follow(
        self, plan: np.ndarray, ego: EgoAtKeyframe, state: ControllerState
    ) -> tuple[np.ndarray, ControllerState]:
        """The ego's states (ego.substeps, 4) StateIndex in the canonical global frame after each simulation step."""
        local, state = follow_plan(self.config, state, plan, ego.speed, KEYFRAME_DT, ego.sim_dt)
        xy = geometry.from_frame(local[:, :2], ego.pose)
        yaw = local[:, StateIndex.YAW] + ego.pose[2]
        return np.concatenate([xy, yaw[:, None], local[:, StateIndex.SPEED, None]], 1), state
