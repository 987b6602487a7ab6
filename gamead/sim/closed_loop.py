"""Closed-loop driving: any planner drives seeded episodes of the world, re-planning at 2 Hz, traffic reacting.

One episode: `world.reset(seed)`, then every keyframe (0.5 s) the planner sees the observation Frame and returns a
plan; the ego drives it for one keyframe (exactly, or through Bench2Drive's PID controller and a kinematic bicycle:
`controller.py`) while highway-env's IDM/MOBIL traffic reacts; the World stops at a collision, at route completion
or when its keyframes run out (time-out). The drive is scored by gamead.metrics.closed_loop.

Runs stream one JSON line per episode to `OUT/episodes_<tag>_<family>[_<ego>][_<through>][.shard<i>of<n>].jsonl`
(flushed and fsynced per line), so a crash loses nothing and a re-run skips the episodes already there. A re-run reuses
episodes only of the very same computation: every record carries the run key, a fingerprint of `run_identity` (the
planner's checkpoint content hash or builtin configuration, family, ego, world configuration, score parameters, the
driver when not native), kept with the identity in `OUT/episodes_<stem>.run.json`; a different key stops the run with
RunMismatch (or, with `restart`, moves the old files aside). A process holds an exclusive lock on its episode file while
it runs, so a second process on the same out and shard stops at once (RunLocked). An episode whose simulator or planner
raises is recorded with status "failed" and its error, the run goes on, a re-run retries it (up to `max_attempts`
records per seed), and a failed episode scores 0 in DS and success. The summary (mean and bootstrap 95 % CI per score
over every finished episode of the run, all shards) goes to `OUT/closed_loop_<tag>_<family>[_<ego>].json` (atomic).
`<ego>` is left out for the default ego, `<through>` for the native driver (ClosedLoopConfig.through); `<tag>` is
planners.planner_tag.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import os
import time
import traceback
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gamead import geometry
from gamead.errors import RunMismatch
from gamead.io import atomic_open, finite, tree_differences, write_json
from gamead.metrics import closed_loop as scores
from gamead.metrics.planning import PlanningMetricParams
from gamead.sim import controller as ctl
from gamead.sim.episode_record import NATIVE, EpisodeRecord
from gamead.sim.planners import (
    BUILTIN_PLANNERS,
    Planner,
    PlannerFactory,
    planner_factory,
    planner_identity,
    planner_tag,
)
from gamead.workers import exclusive
from gamead.world.ego import EgoFollower, ExactFollower
from gamead.world.families import FAMILIES, family_config
from gamead.world.labels import EgoIndex
from gamead.world.world import World

EPISODE_SCHEMA = 2
"""Version of the episode record; part of every run identity (records of another schema are never reused)."""
DEFAULT_EGO = "exact"
"""The ego used when none is named (the World's own plan-following ego)."""


@dataclasses.dataclass(frozen=True)
class ClosedLoopConfig:
    """One closed-loop run: a planner on a family, episodes with seeds seed, seed + 1, ...

    Attributes:
        planner: "expert", "cv", "idm" or a checkpoint path.
        family: world scenario family (world.FAMILIES).
        out: directory for the episode JSONL files and the summary.
        episodes: number of episodes (seeds seed ... seed + episodes - 1).
        seed: seed of the first episode.
        ego: "exact" (follow the plan exactly) or "pid" (Bench2Drive PID control + kinematic bicycle).
        shard: (i, n): run only the episodes whose index j has j % n == i (0 <= i < n).
        world_overrides: WorldConfig fields to replace (e.g. episode_keyframes for short tests).
        controller: the PID controller and bicycle (ego "pid").
        score: per-episode score parameters.
        ttc_range: agents within this many metres (|x| and |y|, ego frame) count for minimum TTC and PRE.
        bootstrap_resamples: resamples of the bootstrap confidence intervals.
        bootstrap_seed: seed of the bootstrap.
        max_attempts: attempts per seed; a rerun retries a failed episode until it has this many records.
        rescore: a checkpoint planner's collision-aware rescoring (PlannerConfig.rescore); False drives the
            best-scoring mode as it is (the study reports every number both ways). Ignored by the builtins.
        through: who drives the ego: "native" (the planner's plan through the ego model above) or the name of
            another driver whose World the caller builds (run_closed_loop's `world_factory`; "bench2drive":
            gamead.bench2drive.bridge plays CARLA for the leaderboard agent). Part of the file names and the run
            identity when not native.
        through_config: what configures that driver (JSON-ready); part of the run identity when not native.
        risk_select: a checkpoint planner's risk-aware mode choice weight (PlannerConfig.risk_select); None drives
            the checkpoint's own. Part of the file names (`_rs<W>`) and the run identity when set.
        rescore_confidence: the confidence from which a checkpoint planner's rescoring counts an agent
            (PlannerConfig.rescore_confidence); None drives the checkpoint's own. Part of the file names
            (`_conf<T>`) and the run identity when set.
    """

    planner: str
    family: str
    out: str
    episodes: int = 100
    seed: int = 0
    ego: str = DEFAULT_EGO
    shard: tuple[int, int] = (0, 1)
    world_overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    controller: ctl.ControllerConfig = dataclasses.field(default_factory=ctl.ControllerConfig)
    score: scores.ScoreConfig = dataclasses.field(default_factory=scores.ScoreConfig)
    ttc_range: float = 50.0
    bootstrap_resamples: int = 1000
    bootstrap_seed: int = 0
    max_attempts: int = 3
    rescore: bool = True
    through: str = NATIVE
    through_config: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    risk_select: float | None = None
    rescore_confidence: float | None = None

    def __post_init__(self) -> None:
        if self.ego not in ctl.EGO_MODELS:
            raise ValueError(f"ClosedLoopConfig.ego: expected one of {ctl.EGO_MODELS}, got {self.ego!r}")
        if self.family not in FAMILIES:
            raise ValueError(f"ClosedLoopConfig.family: expected one of {FAMILIES}, got {self.family!r}")
        i, n = self.shard
        if not (n >= 1 and 0 <= i < n):
            raise ValueError(f"ClosedLoopConfig.shard: expected (i, n) with 0 <= i < n, got {self.shard}")
        if self.episodes < 0:
            raise ValueError(f"--episodes: expected >= 0, got {self.episodes}")
        if self.seed < 0:
            raise ValueError(f"--seed: expected a seed >= 0 (episode seeds are seed, seed + 1, ...), got {self.seed}")
        if self.max_attempts < 1:
            raise ValueError(f"--max-attempts: expected >= 1, got {self.max_attempts}")
        if not self.through.isidentifier():
            raise ValueError(f"--through: expected a driver name such as {NATIVE!r}, got {self.through!r}")
        if self.risk_select is not None and not self.risk_select >= 0:
            raise ValueError(f"--risk-select: expected a weight >= 0 (0 = off), got {self.risk_select}")
        if self.rescore_confidence is not None and not 0.0 <= self.rescore_confidence <= 1.0:
            raise ValueError(f"--rescore-confidence: expected a confidence in [0, 1], got {self.rescore_confidence}")

    @property
    def stem(self) -> str:
        """<tag>_<family>[_<ego>]: the run's name in file names."""
        ego = "" if self.ego == DEFAULT_EGO else f"_{self.ego}"
        builtin = self.planner in BUILTIN_PLANNERS
        rescore = "" if self.rescore or builtin else "_norescore"
        risk = "" if self.risk_select is None or builtin else f"_rs{self.risk_select:g}"
        conf = "" if self.rescore_confidence is None or builtin else f"_conf{self.rescore_confidence:.6g}"
        through = "" if self.through == NATIVE else f"_{self.through}"
        return f"{planner_tag(self.planner)}{rescore}{risk}{conf}_{self.family}{ego}{through}"

    @property
    def episode_file(self) -> Path:
        i, n = self.shard
        shard = "" if n == 1 else f".shard{i}of{n}"
        return Path(self.out) / f"episodes_{self.stem}{shard}.jsonl"

    @property
    def identity_file(self) -> Path:
        """The run's identity and key (run_identity), shared by its shards."""
        return Path(self.out) / f"episodes_{self.stem}.run.json"

    @property
    def summary_file(self) -> Path:
        return Path(self.out) / f"closed_loop_{self.stem}.json"

    def seeds(self) -> list[int]:
        """This shard's episode seeds."""
        i, n = self.shard
        return [self.seed + j for j in range(self.episodes) if j % n == i]


def parse_shard(text: str) -> tuple[int, int]:
    """'i/n' -> (i, n), 0 <= i < n; a clear error otherwise."""
    try:
        i, n = (int(part) for part in text.split("/"))
    except ValueError as err:
        raise ValueError(f"--shard: expected i/n with integers 0 <= i < n, got {text!r}") from err
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"--shard: expected i/n with 0 <= i < n, got {text!r}")
    return i, n


# --- the ego --------------------------------------------------------------------------------------------------------


def ego_follower(ego: str, controller: ctl.ControllerConfig | None = None) -> EgoFollower:
    """The World's ego follower for an ego name: "exact" (ExactFollower) or "pid" (controller.PIDFollower: Bench2Drive
    PID + kinematic bicycle, PID windows carried over between keyframes and reset with the episode)."""
    if ego not in ctl.EGO_MODELS:
        raise ValueError(f"ego: expected one of {ctl.EGO_MODELS}, got {ego!r}")
    return ExactFollower() if ego == "exact" else ctl.PIDFollower(controller)


def make_world(cfg: ClosedLoopConfig) -> World:
    """The run's World: its family with cfg.world_overrides, driven by the run's ego."""
    world_cfg = family_config(cfg.family, **dict(cfg.world_overrides))
    return World(world_cfg, ego_follower(cfg.ego, cfg.controller))


# --- what the world does not expose: derived from its public state ------------------------------------------------


def world_value(world: World, name: str) -> Any:
    """A World fact that is a property or a method (`done`, `route_completion`), read either way."""
    value = getattr(world, name)
    return value() if callable(value) else value


def crashed_flags(world: World) -> dict[int, bool]:
    """{id(road user): crashed} for every other vehicle and object (to find the new collision partner after a step)."""
    return {id(v): bool(getattr(v, "crashed", False)) for v in _others(world)}


def _others(world: World) -> list:
    return [v for v in world.road.vehicles + world.road.objects if v is not world.ego]


def collision_class(world: World, before: Mapping[int, bool]) -> str:
    """Infraction class of the ego's collision: the road user that became crashed this step, nearest first; if none
    did (a vehicle that had crashed into another one already runs into the ego), the nearest crashed one."""
    others = _others(world)
    fresh = [v for v in others if getattr(v, "crashed", False) and not before.get(id(v), False)]
    candidates = fresh or [v for v in others if getattr(v, "crashed", False)] or others
    if not candidates:
        return "vehicle"
    partner = min(candidates, key=lambda v: float(np.linalg.norm(v.position - world.ego.position)))
    if partner.__class__.__name__ == "Obstacle":
        return "static"
    return scores.infraction_class(getattr(partner, "agent_class", None))


# --- one episode --------------------------------------------------------------------------------------------------


def run_episode(world: World, planner: Planner, seed: int, cfg: ClosedLoopConfig) -> dict[str, Any]:
    """Drive one seeded episode and score it. Returns the scores plus the episode's facts (JSON-ready)."""
    start = time.perf_counter()
    frame = world.reset(seed)
    planner.reset(seed)
    off_road, collided_with = [bool(world.off_road)], None
    while not world_value(world, "done"):
        plan = np.asarray(planner.plan(frame), dtype=np.float64)
        before = crashed_flags(world)
        frame = world.step(plan)
        off_road.append(bool(world.off_road))
        if world.collided and collided_with is None:
            collided_with = collision_class(world, before)
    trace = episode_trace(world, off_road, collided_with, cfg)
    record = scores.score_episode(trace, cfg.score)
    decisions = getattr(planner, "decisions", None)  # a checkpoint planner's DecisionTrace
    if decisions is not None:
        record.update(decisions.scores())
    record.update(seconds=time.perf_counter() - start, sim_seconds=world.time,
                  route_length=float(world_value(world, "route_goal")))  # fmt: skip
    return record


def episode_trace(
    world: World, off_road: Sequence[bool], collided_with: str | None, cfg: ClosedLoopConfig
) -> scores.EpisodeTrace:
    """The EpisodeTrace of a finished episode, from the world's log and sim-rate ego states."""
    log = world.log
    ego_xy = np.stack([s.ego[[EgoIndex.X, EgoIndex.Y]] for s in log])  # (K, 2)
    step = np.concatenate([[0.0], np.linalg.norm(np.diff(ego_xy, axis=0), axis=1)])
    completion = float(world_value(world, "route_completion"))
    completed = completion >= 1.0
    risk, risk_mask = scores.driven_risk(log, cfg.ttc_range, PlanningMetricParams())
    return scores.EpisodeTrace(
        route_completion=completion,
        collided_with=collided_with,
        timed_out=bool(not world.collided and not completed),
        ego_states=np.stack(world.sim_states),
        sim_dt=1.0 / world.config.sim_hz,
        keyframe_speed=np.array([np.linalg.norm(s.ego[[EgoIndex.VX, EgoIndex.VY]]) for s in log]),
        traffic_speed=np.array([scores.traffic_speed(s, cfg.score.efficiency_radius) for s in log]),
        off_road=np.asarray(off_road, dtype=bool),
        step_distance=step,
        min_ttc=np.array([scores.min_ttc(s, cfg.ttc_range) for s in log]),
        box_ttc=np.array([scores.box_ttc(s, cfg.ttc_range) for s in log]),
        risk=risk,
        risk_mask=risk_mask,
    )


# --- runs: identity, locks, JSONL streaming, resume, retries, shards, summary -------------------------------------


DRIVING_CODE: tuple[str, ...] = (
    "world", "sim", "planning", "perception", "bench2drive", "config", "metrics/closed_loop.py", "model.py",
    "outputs.py", "types.py", "geometry.py", "checkpoint.py", "onnx_runtime.py",
)  # fmt: skip
"""The parts of the gamead package (paths under gamead/) whose source decides an episode's record: the world, the
closed loop and its drivers, the model, the scores. Their content hash is part of every run identity, so that episodes
of changed code are never resumed as if they were the same run (a long study runs from one fixed checkout)."""


@functools.lru_cache(maxsize=8)
def code_fingerprint(root: str | None = None) -> str:
    """16 hex digits of the sha256 over the DRIVING_CODE .py files under `root` (default: this gamead package), each
    with its path relative to `root`, in sorted order."""

    base = Path(root) if root is not None else Path(__file__).resolve().parent.parent
    digest = hashlib.sha256()
    for part in DRIVING_CODE:
        files = [base / part] if part.endswith(".py") else sorted((base / part).rglob("*.py"))
        for path in files:
            if path.is_file():
                digest.update(path.relative_to(base).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


def run_identity(cfg: ClosedLoopConfig) -> dict[str, Any]:
    """Everything that determines an episode's record besides its seed, JSON-ready: the planner (a checkpoint's
    content hash), family, ego and controller, the full world configuration, the score parameters, the schema and the
    driving code's fingerprint (code_fingerprint)."""
    world_cfg = family_config(cfg.family, **dict(cfg.world_overrides))
    through = {} if cfg.through == NATIVE else {"through": cfg.through, "through_config": dict(cfg.through_config)}
    return finite({
        **through,
        "schema": EPISODE_SCHEMA,
        "code": code_fingerprint(),
        "planner": planner_identity(cfg.planner, cfg.rescore, cfg.risk_select, cfg.rescore_confidence),
        "family": cfg.family,
        "ego": cfg.ego,
        "controller": dataclasses.asdict(cfg.controller) if cfg.ego == "pid" else None,
        "world": dataclasses.asdict(world_cfg),
        "score": dataclasses.asdict(cfg.score),
        "ttc_range": cfg.ttc_range,
        "pre_params": {"tau": geometry.RISK_TAU, "sigma": geometry.RISK_SIGMA},
    })  # fmt: skip


def run_key(identity: Mapping[str, Any]) -> str:
    """A short fingerprint (16 hex digits of sha256) of a run identity."""
    text = json.dumps(identity, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def identity_differences(old: Any, new: Any) -> list[str]:
    """Dotted names of the fields where two identities differ (`planner.sha256`, `world.episode_keyframes`)."""
    return tree_differences(old, new, root="identity")


def read_episodes(path: str | os.PathLike, repair: bool = True) -> list[EpisodeRecord]:
    """The records of an episode file's complete JSON lines ([] if missing). A torn line (a crash mid-write) is
    skipped; with `repair` (only by the process holding the file's lock) the file is rewritten without it, its other
    lines as they were, so that appending goes on cleanly. A line that is JSON but no episode record is a ValueError
    naming the file and line."""
    path = Path(path)
    if not path.is_file():
        return []
    good: list[dict[str, Any]] = []
    torn = False
    for line in path.read_text().splitlines():
        try:
            good.append(json.loads(line))
        except json.JSONDecodeError:
            torn = True
    if torn and repair:
        with atomic_open(path, "w") as handle:
            handle.writelines(json.dumps(e) + "\n" for e in good)
    return [EpisodeRecord.from_json(e, f"{path}: line {i + 1}") for i, e in enumerate(good)]


def append_episode(path: str | os.PathLike, record: Mapping[str, Any]) -> None:
    """Append one JSON line and flush it to disk (fsync) before returning."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    line = json.dumps(finite(dict(record)), allow_nan=False)
    with open(path, "a") as handle:
        handle.write(line + "\n")
        handle.flush()
        os.fsync(handle.fileno())


def run_lock(path: Path) -> contextlib.AbstractContextManager[None]:
    """The run's exclusive lock (workers.exclusive): RunLocked at once, naming the holder's pid, if another process
    runs these episodes."""
    busy = (
        f"{path}: another process (pid {{pid}}) is running these episodes; wait for it, or give this one another "
        "--out or --shard"
    )
    return exclusive(path, busy)


def run_files(cfg: ClosedLoopConfig) -> list[Path]:
    """Every episode file of this run in cfg.out (all shards)."""
    return sorted(Path(cfg.out).glob(f"episodes_{cfg.stem}.jsonl")) + sorted(
        Path(cfg.out).glob(f"episodes_{cfg.stem}.shard*of*.jsonl")
    )


def episode_history(cfg: ClosedLoopConfig) -> dict[int, list[EpisodeRecord]]:
    """{seed: its records in file order} over this run's files (any shard); other shards' torn lines are skipped."""
    out: dict[int, list[EpisodeRecord]] = {}
    for path in run_files(cfg):
        for record in read_episodes(path, repair=False):
            out.setdefault(record.seed, []).append(record)
    return out


def finished_episodes(cfg: ClosedLoopConfig) -> dict[int, EpisodeRecord]:
    """{seed: record} of the episodes already in this run's files (any shard), last record per seed."""
    return {seed: records[-1] for seed, records in episode_history(cfg).items()}


def check_identity(
    cfg: ClosedLoopConfig, identity: Mapping[str, Any], restart: bool = False
) -> dict[int, list[EpisodeRecord]]:
    """Make sure cfg.out holds episodes of this very run (same run key) or none; write the identity file. Returns the
    run's episode history (episode_history) that was checked: empty after a restart.

    A mismatch (another checkpoint under the same name, a checkpoint retrained in place, other world overrides, or
    records older than run keys) raises RunMismatch naming what differs, or, with `restart`, moves the old files aside
    (`<name>.stale-<key>`, nothing is deleted) so the run starts over.
    """
    key = run_key(identity)
    old = _read_identity(cfg.identity_file)
    history = episode_history(cfg)
    keys = {r.run_key for records in history.values() for r in records}
    if old is not None:
        keys.add(old.get("key"))
    stale = keys - {key}
    if stale:
        if not restart:
            raise RunMismatch(_mismatch_message(cfg, old, identity, stale))
        _move_aside(cfg, sorted(k or "legacy" for k in stale)[0], held=_lock_path(cfg.episode_file))
        history = {}
    if old is None or old.get("key") != key:
        write_json({"key": key, "identity": identity}, cfg.identity_file)
    return history


def _read_identity(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not a closed-loop run identity (invalid JSON: {err})") from err


def _mismatch_message(
    cfg: ClosedLoopConfig, old: Mapping[str, Any] | None, identity: Mapping[str, Any], stale: set
) -> str:
    if old is None or None in stale:
        what = "episodes written without a run key (by an older gamead or another tool)"
    else:
        diff = identity_differences(old.get("identity", {}), identity)
        what = f"episodes of a different run (differs in: {', '.join(diff) or 'the run key'})"
    return (
        f"{Path(cfg.out) / ('episodes_' + cfg.stem)}*.jsonl: holds {what}, so they would be reported under "
        f"--planner {cfg.planner}; use another --out, or pass --restart to move them aside (kept as *.stale-*) "
        "and run again"
    )


def _move_aside(cfg: ClosedLoopConfig, old_key: str, held: Path) -> None:
    """Rename this run's episode files and identity file to `<name>.stale-<old key>-<time>`; another shard's file
    only while no process holds it (this process already holds `held`)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for path in [*run_files(cfg), cfg.identity_file]:
        lock = _lock_path(path)
        with contextlib.nullcontext() if lock == held or path == cfg.identity_file else run_lock(lock):
            path.rename(path.with_name(f"{path.name}.stale-{old_key}-{stamp}"))


def _lock_path(episode_file: Path) -> Path:
    return episode_file.with_name(f".{episode_file.name}.lock")


def pending_seeds(cfg: ClosedLoopConfig, history: Mapping[int, Sequence[Mapping[str, Any]]]) -> list[int]:
    """This shard's seeds to run: never run, or whose last attempt failed with attempts left (cfg.max_attempts)."""
    todo = []
    for seed in cfg.seeds():
        records = history.get(seed, [])
        if not records or (records[-1].get("status") != "ok" and len(records) < cfg.max_attempts):
            todo.append(seed)
    return todo


def safe_episode(world: World, planner: Planner, seed: int, cfg: ClosedLoopConfig) -> EpisodeRecord:
    """run_episode, with any exception recorded as a failed episode (status FAILED, the error and its origin)."""
    meta = {"seed": seed, "family": cfg.family, "planner": planner_tag(cfg.planner), "ego": cfg.ego,
            "through": cfg.through}  # fmt: skip
    try:
        return EpisodeRecord.ok_episode(meta, run_episode(world, planner, seed, cfg))
    except Exception as err:  # a failing episode is data; the run goes on
        origin = traceback.extract_tb(err.__traceback__)[-1]
        where = f"{Path(origin.filename).name}:{origin.lineno}"
        return EpisodeRecord.failed_episode(meta, f"{type(err).__name__}: {err}", where)


def run_closed_loop(
    cfg: ClosedLoopConfig,
    progress: bool = True,
    factory: PlannerFactory | None = None,
    restart: bool = False,
    world_factory: Callable[[ClosedLoopConfig], World] | None = None,
) -> dict[str, Any]:
    """Run this shard's unfinished episodes (streamed to JSONL), then write and return the run's summary.

    `world_factory` builds the run's World instead of make_world (a driver other than native: cfg.through), and
    `factory` its planner.

    The run holds an exclusive lock on its episode file, checks that cfg.out holds only episodes of this very run
    (check_identity; `restart` moves others aside), retries failed episodes up to cfg.max_attempts, and stamps every
    record with the run key and its attempt number.
    """
    from tqdm import tqdm

    identity = run_identity(cfg)
    key = run_key(identity)
    with run_lock(_lock_path(cfg.episode_file)):
        read_episodes(cfg.episode_file, repair=True)  # this process owns its file: drop a torn last line
        history = check_identity(cfg, identity, restart)
        todo = pending_seeds(cfg, history)
        if todo:
            world = (world_factory or make_world)(cfg)
            factory = factory or planner_factory(cfg.planner, cfg.rescore, cfg.risk_select, cfg.rescore_confidence)
            planner = factory(world)
            bar = tqdm(todo, desc=f"closed-loop {cfg.stem}", unit="ep", disable=not progress)
            for seed in bar:
                attempt = len(history.get(seed, [])) + 1
                record = safe_episode(world, planner, seed, cfg).with_run(attempt, key)
                append_episode(cfg.episode_file, record)
                if record.ok:
                    bar.set_postfix(DS=f"{record['driving_score']:.0f}", col=int(record["collision"]))
    return write_summary(cfg, identity)


def write_summary(cfg: ClosedLoopConfig, identity: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Aggregate every finished episode of the run's seeds (all shards) into the summary file; returns it.

    A failed episode (its last attempt) scores 0 in DS and success, as Bench2Drive counts a crashed route; the other
    scores average the episodes that ran. Seeds with no record yet (other shards still running) count as missing.
    """
    identity = identity if identity is not None else run_identity(cfg)
    wanted = set(range(cfg.seed, cfg.seed + cfg.episodes))
    history = episode_history(cfg)
    episodes = [records[-1] for s, records in sorted(history.items()) if s in wanted]
    summary = scores.aggregate(episodes, cfg.bootstrap_resamples, cfg.bootstrap_seed)
    summary.update(
        planner=cfg.planner,
        family=cfg.family,
        ego=cfg.ego,
        through=cfg.through,
        seeds=[cfg.seed, cfg.seed + cfg.episodes - 1],
        expected=cfg.episodes,
        missing=len(wanted - set(history)),
        failures=[{"seed": e.seed, "error": e.error, "attempts": len(history[e.seed])} for e in episodes if not e.ok],
        max_attempts=cfg.max_attempts,
        run_key=run_key(identity),
        identity=dict(identity),
        score_config=dataclasses.asdict(cfg.score),
        controller=dataclasses.asdict(cfg.controller) if cfg.ego == "pid" else None,
        world_overrides=dict(cfg.world_overrides),
        pre_params={"tau": geometry.RISK_TAU, "sigma": geometry.RISK_SIGMA},
    )
    write_json(summary, cfg.summary_file)
    return summary


def failure_message(summary: Mapping[str, Any]) -> str | None:
    """One line on the failed episodes of a summary (None when none failed): how many, which seeds, what to do."""
    failures = summary.get("failures") or []
    if not failures:
        return None
    seeds = ", ".join(str(f["seed"]) for f in failures[:10]) + (", ..." if len(failures) > 10 else "")
    spent = [f["seed"] for f in failures if f.get("attempts", 1) >= summary.get("max_attempts", 1)]
    retry = (
        "rerun the same command to retry them"
        if len(spent) < len(failures)
        else f"each used its {summary.get('max_attempts')} attempts (raise --max-attempts to try again)"
    )
    first = failures[0].get("error")
    return (
        f"{len(failures)} of {summary['episodes']} episodes failed (seeds {seeds}; first error: {first}); they score 0 "
        f"in DS and success; {retry}"
    )


def summaries_table(summaries: Iterable[Mapping[str, Any]]) -> str:
    """One text table per summary (mean and 95 % CI per score)."""
    return "\n\n".join(scores.format_summary(s, f"{s['planner']} / {s['family']} / ego {s['ego']}") for s in summaries)
