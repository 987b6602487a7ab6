"""The expert's configuration: its candidates, roll-outs and cost weights (expert.py drives with it, expert_geometry.py
computes its profiles and interaction terms with it)."""

from __future__ import annotations

import dataclasses

from gamead.types import KEYFRAME_DT


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """The expert's candidates, roll-outs and cost weights.

    Attributes:
        horizon: roll-out length in seconds (>= 3 s so that the plan is covered).
        rollout_dt: roll-out integration step in seconds (a divisor of KEYFRAME_DT).
        speed_fractions: target speeds as fractions of the family's ego speed limit (plus "keep current speed").
        max_acc: largest acceleration in m/s^2.
        comfort_dec: deceleration of ordinary speed changes in m/s^2.
        max_dec: deceleration of the emergency-stop candidate in m/s^2.
        lateral_acc: largest lateral acceleration in curves in m/s^2 (caps speed by curvature).
        lane_change_time: seconds over which a lane change blends into the target lane.
        radius: vehicles within this many metres of the ego are copied into the roll-outs.
        clearance: wanted gap in metres between the ego's box and every other box (geometry.box_gap).
        w_collision: cost of a collision (scaled up the earlier it happens).
        w_clearance: weight of the worst clearance shortfall, ((clearance - gap) / clearance)^2, over the horizon
            (steps weighted from 1 now down to 0.5 at the horizon).
        w_risk: weight of the maximum risk kernel over the horizon.
        w_progress: reward per metre of progress.
        w_acc: weight of the squared first acceleration.
        w_jerk: weight of the squared change of acceleration from the previous decision.
        w_lane_change: cost of switching the target lane.
        w_conflict: cost per horizon fraction of stalling (slow and not speeding up) with the ego's box on another
            road's lane (a conflict zone: an intersection box, a roundabout ring at the entry), where traffic arriving
            after the horizon would hit it, or on a crosswalk (crowd.py), where it blocks the pedestrians.
        stall_speed: under this speed (m/s), a step whose acceleration is at most 0.5 m/s^2 is a stall.
        nudges: lateral offsets (m, to the left of the path) of the nudge candidates (at the three fastest target
            speeds), offered while a crowd body (crowd.py) stands within `nudge_look` m ahead and within reach of the
            ego's corridor.
        nudge_look: metres ahead within which a crowd body triggers the nudge candidates.
        w_nudge: cost per metre of nudge offset.
    """

    horizon: float = 4.0
    rollout_dt: float = 0.25
    speed_fractions: tuple[float, ...] = (0.0, 0.3, 0.55, 0.8, 1.0)
    max_acc: float = 2.5
    comfort_dec: float = 3.5
    max_dec: float = 7.0
    lateral_acc: float = 3.0
    lane_change_time: float = 3.0
    radius: float = 60.0
    clearance: float = 1.0
    w_collision: float = 1e4
    w_clearance: float = 60.0
    w_risk: float = 40.0
    w_progress: float = 1.0
    w_acc: float = 0.5
    w_jerk: float = 0.3
    w_lane_change: float = 6.0
    w_conflict: float = 200.0
    stall_speed: float = 3.0
    nudges: tuple[float, ...] = (0.8,)
    nudge_look: float = 40.0
    w_nudge: float = 4.0

    @property
    def steps(self) -> int:
        return round(self.horizon / self.rollout_dt)

    @property
    def per_keyframe(self) -> int:
        return round(KEYFRAME_DT / self.rollout_dt)
