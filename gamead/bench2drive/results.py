"""Bench2Drive's own files and scores: the leaderboard's results JSON, metric_info.json, and what its tools compute.

A run through the bridge (`gamead closed-loop --through bench2drive`) writes what a CARLA evaluation writes, so that
Bench2Drive's tools and `gamead bench2drive-scores` read it as they read a leaderboard run (docs/bench2drive.md):

- **the results JSON** (`OUT/bench2drive/results.json`): the layout of the leaderboard's StatisticsManager
  (Bench2Drive's fork): `_checkpoint` with `records` (one per route: index, route_id, scenario_name, weather_id,
  save_name, status, num_infractions, infractions as lists of messages under the leaderboard's keys, scores
  score_route / score_penalty / score_composed, meta, town_name), `global_record` and `progress`; `entry_status`,
  `eligible`, `sensors`, `values`, `labels`. Each route is one world episode (`RouteScenario_<seed>_rep0`).
- **metric_info.json** per route (`OUT/bench2drive/<save_name>/metric_info.json`): every 20 Hz tick, what the
  leaderboard's `get_metric_info` gives (the hero's acceleration, angular velocity in deg/s, forward and right
  vectors, location, rotation), in CARLA's frame, as Bench2DriveZoo's agents write it (`metric_info_step`).

Our episode records map onto the leaderboard's as follows (the world has no red lights, stop signs, emergency
vehicles or scenarios with their own time-outs):

- collided_with pedestrian / vehicle / static: collisions_pedestrian x0.5 / collisions_vehicle x0.6 /
  collisions_layout x0.65;
- timeout (the route not done in the episode's keyframes): route_timeout and scenario_timeouts x0.7, status
  "Failed - Agent timed out";
- off_road_pct > 0: outside_route_lanes, penalty x (1 - off-road % / 100), the leaderboard's 'increases' factor;
- efficiency: one min_speed_infractions entry ("Average speed is {v}% of the surrounding traffic's one"; no penalty);
- route_completion: score_route (a route counts as completed within ScoreConfig.completion_tolerance of 100 %);
- a failed episode (an exception): status "Failed - Agent crashed", score 0.

So score_composed is our driving score exactly, and DS / SR below are the closed-loop summary's DS and success rate.
Where the leaderboard differs: its route time-out carries no multiplier of its own (our time-out takes the scenario
time-out's 0.7, as the closed-loop DS always has); it logs min-speed entries at 20 checkpoints along the route, we
log one per route (the episode's mean ratio); our collision ends the episode, so a route has at most one collision.

The scores (`scores`): DS = mean score_composed over the routes; SR = the share of routes whose status is
Completed or Perfect with no infraction but min-speed ones (tools/merge_route_json.py's rule; it divides by the 220
routes of Bench2Drive, we by the routes there are); efficiency = the mean over routes of each route's mean
min-speed percentage, values above 1000 % dropped (tools/efficiency_smoothness_benchmark.py); smoothness = the
mean over routes of the share of 20-tick chunks whose Savitzky-Golay smoothed motion (window min(7, n), order 2,
differentiated with dt = 0.1 s as the tool does although agents log at 20 Hz) stays within nuPlan's bounds; the
abilities = success rates of the routes of each ability (`ABILITIES`).
"""

from __future__ import annotations

import json
import math
import os
import re
import statistics
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gamead.io import write_json
from gamead.metrics.closed_loop import PENALTIES, ScoreConfig

RESULTS_JSON = "results.json"
"""The results file of a bridge run, under OUT/bench2drive/."""
METRIC_INFO_JSON = "metric_info.json"
"""Per route, under OUT/bench2drive/<save_name>/ (Bench2DriveZoo's name)."""
TOWN = "gamead-world"
WEATHER = "0"
INFRACTION_KEYS: tuple[str, ...] = (
    "collisions_layout", "collisions_pedestrian", "collisions_vehicle", "red_light", "stop_infraction",
    "outside_route_lanes", "min_speed_infractions", "yield_emergency_vehicle_infractions", "scenario_timeouts",
    "route_dev", "vehicle_blocked", "route_timeout",
)  # fmt: skip
"""The leaderboard's infraction lists, in its order."""
PENALTY: dict[str, float] = {
    "collisions_pedestrian": PENALTIES["pedestrian"], "collisions_vehicle": PENALTIES["vehicle"],
    "collisions_layout": PENALTIES["static"], "scenario_timeouts": PENALTIES["timeout"],
    "red_light": 0.7, "stop_infraction": 0.8, "yield_emergency_vehicle_infractions": 0.7,
}  # fmt: skip
"""The leaderboard's multiplicative penalty per entry (outside_route_lanes: x (1 - % / 100); the rest: none); the
classes the world has take the closed-loop DS's own factors (metrics.closed_loop.PENALTIES), so the two cannot part."""
LABELS: tuple[str, ...] = (
    "Avg. driving score", "Avg. route completion", "Avg. infraction penalty", "Collisions with pedestrians",
    "Collisions with vehicles", "Collisions with layout", "Red lights infractions", "Stop sign infractions",
    "Off-road infractions", "Route deviations", "Route timeouts", "Agent blocked",
    "Yield emergency vehicles infractions", "Scenario timeouts", "Min speed infractions",
)  # fmt: skip
_LABEL_KEYS = ("collisions_pedestrian", "collisions_vehicle", "collisions_layout", "red_light", "stop_infraction",
               "outside_route_lanes", "route_dev", "route_timeout", "vehicle_blocked",
               "yield_emergency_vehicle_infractions", "scenario_timeouts", "min_speed_infractions")  # fmt: skip
SENSORS: tuple[str, ...] = ("carla_camera", "carla_gnss", "carla_imu", "carla_speedometer")
"""The leaderboard's sensor icons of the agent's rig (gamead.bench2drive.rig)."""
ABILITIES: dict[str, tuple[str, ...]] = {
    "Merging": ("merge", "roundabout", "intersection"),
    "Overtaking": ("highway",),
    "Emergency_Brake": ("city",),
    "Give_Way": (),
    "Traffic_Signs": (),
}
"""Bench2Drive's five abilities and the world families that exercise them (scenario_name = family): merging and
unsignalised junctions (Bench2Drive files NonSignalizedJunction* under Merging), lane changes past slower traffic,
pedestrians crossing in the city. Give_Way (emergency vehicles, invading turns) and Traffic_Signs (lights, signs)
have no counterpart in the world: reported as None, left out of the mean."""
SMOOTH_BOUNDS: dict[str, tuple[float, float]] = {
    "lon_acc": (-4.05, 2.40), "lat_acc": (-4.89, 4.89), "jerk": (-8.37, 8.37), "lon_jerk": (-4.13, 4.13),
    "yaw_acc": (-1.93, 1.93), "yaw_rate": (-0.95, 0.95),
}  # fmt: skip
"""tools/efficiency_smoothness_benchmark.py's bounds (open intervals)."""
SMOOTH_CHUNK = 20
SMOOTH_DT = 0.1
_PERCENT = re.compile(r"\b\d+\.?\d*%")


# --- the results JSON -----------------------------------------------------------------------------------------------


def run_folder(episode_file: str | os.PathLike) -> Path:
    """Where a bridge run's leaderboard files go: OUT/b2d_<run>/ beside OUT/episodes_<run>.jsonl (results.json and
    one <save_name>/metric_info.json per route), so that runs sharing an --out keep their own."""
    path = Path(episode_file)
    return path.with_name("b2d_" + path.stem.removeprefix("episodes_"))


def route_id(seed: int) -> str:
    return f"RouteScenario_{int(seed)}_rep0"


def save_name(seed: int, family: str) -> str:
    """The route's folder name (the leaderboard's `<route_id>_<town>_<scenario>_<weather>`, without its clock time,
    so that a rerun of the same episode writes the same folder)."""
    return f"{route_id(seed)}_{TOWN}_{family}_{WEATHER}"


def route_record(episode: Mapping[str, Any], index: int) -> dict[str, Any]:
    """The leaderboard's route record of one closed-loop episode record (module docstring's table)."""
    seed, family = int(episode["seed"]), str(episode.get("family", "world"))
    failed = episode.get("status", "ok") != "ok"
    infractions: dict[str, list[str]] = {key: [] for key in INFRACTION_KEYS}
    rc = 0.0 if failed else float(episode["route_completion"])
    if not failed:
        _add_infractions(infractions, episode, rc)
    penalty = 1.0 if failed else _penalty(infractions, float(episode.get("off_road_pct", 0.0)))
    completed = not failed and rc >= 100.0 - ScoreConfig().completion_tolerance
    if failed:
        status = "Failed - Agent crashed"
    elif episode.get("timeout"):
        status = "Failed - Agent timed out"
    elif not completed:  # the world ends an episode at its first collision: the route stops there
        status = "Failed"
    else:
        status = "Perfect" if not sum(len(v) for v in infractions.values()) else "Completed"
    length = float(episode.get("route_length", math.nan))
    return {
        "index": index,
        "route_id": route_id(seed),
        "scenario_name": family,
        "weather_id": WEATHER,
        "save_name": save_name(seed, family),
        "status": status,
        "num_infractions": sum(len(v) for v in infractions.values()),
        "infractions": infractions,
        "scores": {
            "score_route": round(rc, 6),
            "score_penalty": round(penalty, 6),
            "score_composed": round(max(rc * penalty, 0.0), 6),
        },
        "meta": {
            "route_length": None if math.isnan(length) else round(length, 3),
            "duration_game": round(float(episode.get("sim_seconds", 0.0)), 3),
            "duration_system": round(float(episode.get("seconds", 0.0)), 3),
        },
        "town_name": TOWN,
    }


def _add_infractions(infractions: dict[str, list[str]], episode: Mapping[str, Any], rc: float) -> None:
    kind = episode.get("collided_with")
    key = {"pedestrian": "collisions_pedestrian", "vehicle": "collisions_vehicle", "static": "collisions_layout"}
    if kind in key:
        infractions[key[kind]].append(f"Agent collided against object with type={kind}")
    if episode.get("timeout"):
        infractions["scenario_timeouts"].append("Agent timed out a scenario")
        infractions["route_timeout"].append("Route timeout.")
    off = float(episode.get("off_road_pct", 0.0))
    if off > 0.0:
        length = float(episode.get("route_length", 0.0)) * rc / 100.0
        infractions["outside_route_lanes"].append(
            f"Agent went outside its route lanes for about {length * off / 100.0:.3f} meters "
            f"({off:.2f}% of the completed route)"
        )
    efficiency = episode.get("efficiency")
    if efficiency is not None and math.isfinite(float(efficiency)):
        infractions["min_speed_infractions"].append(f"Average speed is {float(efficiency):.2f}% of the surrounding "
                                                    "traffic's one")  # fmt: skip


def _penalty(infractions: Mapping[str, Sequence[str]], off_road_pct: float) -> float:
    penalty = 1.0
    for key, factor in PENALTY.items():
        penalty *= factor ** len(infractions[key])
    if infractions["outside_route_lanes"]:
        penalty *= 1.0 - off_road_pct / 100.0
    return penalty


def results_json(records: Sequence[Mapping[str, Any]], total_routes: int | None = None) -> dict[str, Any]:
    """The whole results file of route `records` (route_record's), with the leaderboard's global record."""
    total = len(records) if total_routes is None else total_routes
    statuses = [r["status"] for r in records]
    global_status = "Failed" if any("Failed" in s for s in statuses) else (
        "Perfect" if all(s == "Perfect" for s in statuses) else "Completed")  # fmt: skip
    scores = {key: [float(r["scores"][key]) for r in records] for key in ("score_composed", "score_route",
                                                                          "score_penalty")}  # fmt: skip
    mean = {k: round(sum(v) / max(total, 1), 6) for k, v in scores.items()}
    std = {k: round(statistics.stdev(v), 3) if len(v) > 1 else 0.0 for k, v in scores.items()}
    km = max(sum((r["meta"]["route_length"] or 0.0) / 1000.0 * r["scores"]["score_route"] / 100.0 for r in records),
             0.001)  # fmt: skip
    rates = {key: round(sum(len(r["infractions"][key]) for r in records) / km, 3) for key in INFRACTION_KEYS}
    rates["outside_route_lanes"] = round(sum(_off_lane_metres(r) for r in records) / 1000.0, 3)
    global_record = {
        "index": -1, "route_id": -1, "status": global_status, "infractions": rates,
        "scores_mean": mean, "scores_std_dev": std,
        "meta": {"total_length": round(sum(r["meta"]["route_length"] or 0.0 for r in records), 3),
                 "duration_game": round(sum(r["meta"]["duration_game"] for r in records), 3),
                 "duration_system": round(sum(r["meta"]["duration_system"] for r in records), 3),
                 "exceptions": [[r["route_id"], r["index"], r["status"]] for r in records if "Failed" in r["status"]]},
    }  # fmt: skip
    values = [mean["score_composed"], mean["score_route"], mean["score_penalty"]] + [rates[k] for k in _LABEL_KEYS]
    entry = "Crashed" if any("Simulation crashed" in s for s in statuses) else "Finished"
    return {
        "_checkpoint": {"global_record": global_record, "progress": [len(records), total], "records": list(records)},
        "entry_status": entry,
        "eligible": entry == "Finished",
        "sensors": list(SENSORS),
        "values": [str(v) for v in values],
        "labels": list(LABELS),
    }


def _off_lane_metres(record: Mapping[str, Any]) -> float:
    entries = record["infractions"]["outside_route_lanes"]
    return float(entries[0].split()[8]) if entries else 0.0  # "... lanes for about {metres} meters ..."


def write_results(episodes: Iterable[Mapping[str, Any]], path: str | os.PathLike) -> dict[str, Any]:
    """The results JSON of closed-loop episode records (seed order), written atomically to `path`."""
    ordered = sorted(episodes, key=lambda e: int(e["seed"]))
    data = results_json([route_record(e, i) for i, e in enumerate(ordered)])
    write_json(data, path)
    return data


# --- metric_info.json ---------------------------------------------------------------------------------------------


def metric_info_step(state: np.ndarray, previous: np.ndarray, dt: float) -> dict[str, list[float]]:
    """What the leaderboard's get_metric_info gives for the hero at canonical state (x, y, yaw, speed), the last
    tick's `previous` state `dt` s before: acceleration (world frame, m/s^2: the speed change along the heading and
    v x yaw rate across it), angular velocity (deg/s, CARLA's z: clockwise-positive), forward and right vectors,
    location, rotation [roll, pitch, yaw] (degrees), all in CARLA's left-handed frame (y = -ours)."""
    x, y, yaw, speed = (float(v) for v in state)
    rate = math.remainder(yaw - float(previous[2]), 2.0 * math.pi) / dt
    lon, lat = (speed - float(previous[3])) / dt, speed * rate
    forward, left = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
    accel = lon * forward + lat * left  # canonical world frame
    return {
        "acceleration": [float(accel[0]), float(-accel[1]), 0.0],
        "angular_velocity": [0.0, 0.0, -math.degrees(rate)],
        "forward_vector": [math.cos(yaw), -math.sin(yaw), 0.0],
        "right_vector": [math.sin(yaw), math.cos(yaw), 0.0],
        "location": [x, -y, 0.0],
        "rotation": [0.0, 0.0, -math.degrees(yaw)],
    }


# --- the scores -----------------------------------------------------------------------------------------------------


def read_records(folder: str | os.PathLike) -> list[dict[str, Any]]:
    """Every route record of the results JSON files in `folder` (tools/merge_route_json.py's reading: every *.json
    but merged.json, the records of `_checkpoint.records`); a ValueError naming a file that is not one."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such folder of Bench2Drive results")
    records = []
    for path in sorted(folder.glob("*.json")):
        if "merged.json" in path.name:
            continue
        try:
            data = json.loads(path.read_text())
            found = data["_checkpoint"]["records"]
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as err:
            raise ValueError(f"{path}: not a leaderboard results file (_checkpoint.records): {err}") from err
        for record in found:
            for key in ("route_id", "status", "infractions", "scores", "save_name"):
                if key not in record:
                    raise ValueError(f"{path}: a record without {key!r}")
        records += found
    if not records:
        raise ValueError(f"{folder}: no results JSON with route records")
    return records


def successful(record: Mapping[str, Any]) -> bool:
    """merge_route_json.py's success: Completed or Perfect, and no infraction but min-speed ones."""
    if record["status"] not in ("Completed", "Perfect"):
        return False
    return not any(v for k, v in record["infractions"].items() if k != "min_speed_infractions")


def route_efficiency(record: Mapping[str, Any]) -> float | None:
    """The mean of a route's min-speed percentages (values above 1000 dropped); None when it has none."""
    values = [float(m[:-1]) for entry in record["infractions"].get("min_speed_infractions", [])
              for m in _PERCENT.findall(entry)]  # fmt: skip
    values = [v for v in values if v <= 1000.0]
    return sum(values) / len(values) if values else None


def route_smoothness(steps: Sequence[Mapping[str, Any]]) -> float:
    """The share of a route's full 20-tick chunks within SMOOTH_BOUNDS (the whole route tested once when it has 20
    ticks or fewer), as tools/efficiency_smoothness_benchmark.py computes it."""
    if len(steps) <= SMOOTH_CHUNK:
        return float(chunk_smooth(steps))
    chunks = [steps[i : i + SMOOTH_CHUNK] for i in range(0, len(steps) - SMOOTH_CHUNK + 1, SMOOTH_CHUNK)]
    return sum(chunk_smooth(c) for c in chunks) / len(chunks)


def chunk_motion(steps: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    """The tool's smoothed quantities of one chunk: lon_acc, lat_acc (acceleration onto the forward / right vector),
    jerk and lon_jerk (first derivatives of the smoothed magnitude and lon_acc, delta SMOOTH_DT), yaw_rate (the
    unwrapped angular_velocity z, deg/s) and yaw_acc (the tool's: the smoothed yaw rate itself, no derivative)."""
    from scipy.signal import savgol_filter

    acc = np.array([s["acceleration"][:2] for s in steps], dtype=float)
    forward = np.array([s["forward_vector"][:2] for s in steps], dtype=float)
    right = np.array([s["right_vector"][:2] for s in steps], dtype=float)
    lon, lat = (acc * forward).sum(1), (acc * right).sum(1)
    magnitude = np.hypot(acc[:, 0], acc[:, 1])
    yaw_rate = np.unwrap(np.array([s["angular_velocity"][2] for s in steps], dtype=float))
    window = min(7, len(steps))
    order = min(2, window - 1)

    def smooth(x: np.ndarray, deriv: int = 0) -> np.ndarray:
        return savgol_filter(x, window, order, deriv=deriv, delta=SMOOTH_DT)

    yaw = smooth(yaw_rate)
    return {"lon_acc": smooth(lon), "lat_acc": smooth(lat), "jerk": smooth(smooth(magnitude), 1),
            "lon_jerk": smooth(smooth(lon), 1), "yaw_acc": yaw, "yaw_rate": yaw}  # fmt: skip


def chunk_smooth(steps: Sequence[Mapping[str, Any]]) -> bool:
    """Whether every smoothed quantity of the chunk lies strictly inside its bound."""
    if len(steps) < 2:
        return True
    motion = chunk_motion(steps)
    return all(bool(((lo < motion[k]) & (motion[k] < hi)).all()) for k, (lo, hi) in SMOOTH_BOUNDS.items())


def read_metric_info(path: str | os.PathLike) -> list[dict[str, Any]]:
    """A metric_info.json's steps in file order; a ValueError naming the file and the missing field."""
    try:
        data = json.loads(Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from err
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected an object of steps, got {type(data).__name__}")
    steps = list(data.values())
    for field in ("acceleration", "angular_velocity", "forward_vector", "right_vector"):
        if steps and not all(isinstance(s, dict) and field in s for s in steps):
            raise ValueError(f"{path}: a step without {field!r}")
    return steps


def scores(folder: str | os.PathLike, metric_dir: str | os.PathLike | None = None) -> dict[str, Any]:
    """DS, SR, efficiency, smoothness and the abilities of the results in `folder` (module docstring); metric_info
    files are read from `metric_dir` (default: `folder`)/<save_name>/metric_info.json where they exist."""
    records = read_records(folder)
    metric_dir = Path(metric_dir if metric_dir is not None else folder)
    efficiencies = [e for e in (route_efficiency(r) for r in records) if e is not None]
    smooth = []
    for record in records:
        path = metric_dir / record["save_name"] / METRIC_INFO_JSON
        if path.is_file():
            smooth.append(route_smoothness(read_metric_info(path)))
    abilities: dict[str, float | None] = {}
    for ability, families in ABILITIES.items():
        routes = [r for r in records if r.get("scenario_name") in families]
        abilities[ability] = sum(successful(r) for r in routes) / len(routes) if routes else None
    present = [v for v in abilities.values() if v is not None]
    return {
        "routes": len(records),
        "driving_score": sum(float(r["scores"]["score_composed"]) for r in records) / len(records),
        "success_rate": sum(successful(r) for r in records) / len(records),
        "efficiency": sum(efficiencies) / len(efficiencies) if efficiencies else None,
        "smoothness": sum(smooth) / len(smooth) if smooth else None,
        "smoothness_routes": len(smooth),
        "abilities": abilities,
        "ability_mean": sum(present) / len(present) if present else None,
    }


def format_scores(result: Mapping[str, Any]) -> str:
    """The scores as a small markdown table."""

    def cell(v: Any, scale: float = 1.0) -> str:
        return "-" if v is None else f"{v * scale:.2f}"

    lines = ["| routes | DS | SR % | efficiency % | smoothness % |", "| --- | --- | --- | --- | --- |",
             f"| {result['routes']} | {cell(result['driving_score'])} | {cell(result['success_rate'], 100)} | "
             f"{cell(result['efficiency'])} | {cell(result['smoothness'], 100)} |", "",
             "| " + " | ".join(result["abilities"]) + " | mean |", "|" + " --- |" * (len(result["abilities"]) + 1),
             "| " + " | ".join(cell(v, 100) for v in result["abilities"].values()) + f" | "
             f"{cell(result['ability_mean'], 100)} |"]  # fmt: skip
    return "\n".join(lines)
