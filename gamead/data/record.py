"""Record expert-driven world episodes into the on-disk store: `gamead record`.

One scene per episode, id `<family>-<index:06d>`, written atomically by store.write_scene. The expert's statistics of
each scene go to `<out>/expert_log/<scene id>.json` right after the scene itself, so an interrupted recording resumes
without redoing finished scenes (store.scene_complete) and still reports statistics over all of them.

Reruns never mix parameters: each scene's scene.json carries the parameters that produced it ("generation": family,
index, seed, world seed, cameras, resolution, depth, world overrides). A rerun into the same `out` first checks every
scene already there against what it would record for it and refuses, naming the flags that differ, instead of
skipping scenes made otherwise. So every scene of a store shares seed, cameras, resolution, depth and world overrides,
and dataset.json states them with the families present.

Camera recordings store each frame's depth maps by default (`--no-depth` leaves them out) and mark the agents the
cameras cannot see with num_points 0 (World.frames).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path

from gamead import io
from gamead.data import store
from gamead.workers import holds_lock, worker_pool
from gamead.world import expert as expert_lib
from gamead.world.families import FAMILIES, WorldConfig, family_config
from gamead.world.world import World

EXPERT_LOG = "expert_log"
"""Sub-directory of the output holding one expert-statistics JSON per recorded scene."""


@dataclasses.dataclass(frozen=True)
class SceneJob:
    """One scene to record.

    Attributes:
        family: scenario family.
        index: scene index within the family (the id's number).
        seed: the recording's base seed; the world seed is expert.episode_seed(seed, family, index).
        out: dataset root.
        cameras: render the nuScenes rig into every frame.
        resolution: (width, height) of the rendered images.
        depth: with cameras, also store each frame's (V, H, W) depth maps (metres, 0 for sky).
        world_overrides: WorldConfig fields to replace (e.g. episode_keyframes, traffic), as (name, value) pairs.
    """

    family: str
    index: int
    seed: int
    out: str
    cameras: bool = False
    resolution: tuple[int, int] = (352, 128)
    world_overrides: tuple[tuple[str, object], ...] = ()
    depth: bool = True

    @property
    def scene_id(self) -> str:
        return scene_id(self.family, self.index)

    def generation(self) -> dict:
        """The parameters that determine this scene, as stored in its scene.json (JSON types).

        resolution and depth are null without cameras (they change nothing then); world_overrides keeps only the
        fields that differ from the family's defaults, so `--keyframes 40` and no `--keyframes` describe the same
        scenes.
        """
        return {
            "family": self.family,
            "index": self.index,
            "seed": self.seed,
            "world_seed": expert_lib.episode_seed(self.seed, self.family, self.index),
            "cameras": self.cameras,
            "resolution": list(self.resolution) if self.cameras else None,
            "depth": self.depth if self.cameras else None,
            "world_overrides": effective_overrides(self.family, dict(self.world_overrides)),
        }


def scene_id(family: str, index: int) -> str:
    """The scene id of a family's index-th episode, e.g. intersection-000012."""
    return f"{family}-{index:06d}"


def _jsonable(value: object) -> object:
    return json.loads(json.dumps(value))


def effective_overrides(family: str, overrides: dict) -> dict:
    """The overrides (JSON types) that change the family's WorldConfig, i.e. without those equal to its default."""
    default = family_config(family)
    return {k: _jsonable(v) for k, v in sorted(overrides.items()) if _jsonable(v) != _jsonable(getattr(default, k))}


def check_overrides(overrides: dict) -> None:
    """Raise ValueError when a world override names no WorldConfig field."""
    known = {f.name for f in dataclasses.fields(WorldConfig)} - {"family"}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ValueError(f"world_overrides: unknown WorldConfig fields {unknown}; expected some of {sorted(known)}")


def families_of(family: str) -> list[str]:
    """`all` -> every family; otherwise the one family (checked)."""
    if family == "all":
        return list(FAMILIES)
    if family not in FAMILIES:
        raise ValueError(f"--family: expected one of {(*FAMILIES, 'all')}, got {family!r}")
    return [family]


def record_scene(job: SceneJob) -> dict:
    """Drive one expert episode, write its frames as a scene and its statistics; returns the statistics."""
    world = World(family_config(job.family, **dict(job.world_overrides)))
    result = expert_lib.run_episode(
        world, expert_lib.Expert(), expert_lib.episode_seed(job.seed, job.family, job.index)
    )
    frames = world.frames(job.scene_id, cameras=job.cameras, resolution=job.resolution, depth=job.depth)
    generation = job.generation()
    store.write_scene(job.out, job.scene_id, frames, generation=generation)
    stats = {**dataclasses.asdict(result), "scene_id": job.scene_id, "frames": len(frames), "generation": generation}
    io.write_json(stats, Path(job.out) / EXPERT_LOG / f"{job.scene_id}.json")
    return stats


def pending_jobs(jobs: Sequence[SceneJob]) -> list[SceneJob]:
    """The jobs whose scene is not complete on disk yet."""
    return [j for j in jobs if not store.scene_complete(j.out, j.scene_id)]


# Store-wide parameters (equal for every scene of a store) and the flag of `gamead record` that sets each.
_FLAGS = {"seed": "--seed", "cameras": "--cameras", "resolution": "--resolution", "depth": "--no-depth"}
_OVERRIDE_FLAGS = {"episode_keyframes": "--keyframes"}


def _show(flag: str, value: object) -> str:
    if flag == "--cameras":
        return f"{flag} {'on' if value else 'off'}"
    if flag == "--no-depth":
        return "depth (no --no-depth)" if value else flag
    if isinstance(value, list):
        return f"{flag} {' '.join(str(v) for v in value)}"
    return f"{flag} {'default' if value is None else value}"


def _differences(recorded: dict, wanted: dict) -> list[tuple[str, object, object]]:
    """(flag, recorded value, this run's value) for each store-wide parameter that differs; keys absent from
    `recorded` are unknown and not compared (scenes of an older gamead)."""
    out = []
    for key, flag in _FLAGS.items():
        if key in ("resolution", "depth") and recorded.get("cameras") != wanted["cameras"]:
            continue  # the camera switch already differs; resolution and depth follow it
        if key in recorded and recorded[key] != wanted[key]:
            out.append((flag, recorded[key], wanted[key]))
    if "world_overrides" in recorded:
        old, new = recorded["world_overrides"], wanted["world_overrides"]
        for key in sorted(set(old) | set(new)):
            if old.get(key) != new.get(key):
                out.append((_OVERRIDE_FLAGS.get(key, f"world override {key}"), old.get(key), new.get(key)))
    return out


def _legacy_generation(out: Path) -> dict:
    """What dataset.json of an older gamead claims for scenes that carry no generation (seed, cameras, resolution)."""
    meta = store.read_dataset_meta(out) if (out / store.DATASET_META).is_file() else {}
    claims = {k: meta[k] for k in ("seed", "cameras") if k in meta}
    if "resolution" in meta and "cameras" in meta:
        claims["resolution"] = meta["resolution"] if meta["cameras"] else None
    return claims


def _as_recorded(recorded: dict, scene_meta: dict) -> dict:
    """The recorded generation, completed for a scene of an older gamead (no "depth" key) with what it was made
    with: its depth as on disk (scene.json's cameras) and, with cameras, num_points without the visibility rule
    (min_visible_pixels 0)."""
    if "depth" in recorded or "cameras" not in recorded:
        return recorded
    cams = scene_meta.get("cameras")
    out = {**recorded, "depth": bool(cams["depth"]) if cams else None}
    if recorded["cameras"] and "world_overrides" in recorded:
        out["world_overrides"] = {**recorded["world_overrides"], "min_visible_pixels": 0}
    return out


def recorded_families(out: str | os.PathLike) -> list[str]:
    """Families of the complete scenes under `out`, in FAMILIES order (from each id's prefix)."""
    present = {name.rsplit("-", 1)[0] for name in store.list_scenes(out)}
    return [f for f in FAMILIES if f in present]


def check_store(
    out: str | os.PathLike,
    seed: int,
    cameras: bool,
    resolution: tuple[int, int],
    overrides: dict,
    depth: bool = True,
) -> None:
    """Refuse (ValueError naming the flags, recorded and asked values) to record into a store made otherwise.

    Every complete scene under `out` is compared with the scene this run would record for it; a dataset.json of
    another source (nuScenes) is refused too.
    """
    out = Path(out)
    meta = store.read_dataset_meta(out) if (out / store.DATASET_META).is_file() else {}
    if meta.get("source", "world") != "world":
        raise ValueError(
            f"{out / store.DATASET_META}: source: expected world (a `gamead record` store), got {meta['source']!r}:"
            " record into another --out"
        )
    legacy = None
    clashes: dict[str, tuple[list, list[str]]] = {}  # the differences (as JSON) -> (differences, scenes)
    for name in store.list_scenes(out):
        family, _, index = name.rpartition("-")
        if family not in FAMILIES or not index.isdigit():
            raise ValueError(
                f"{out / name}: expected a recorded scene <family>-<index>, got {name!r}: use another --out"
            )
        scene_meta = store.read_scene_meta(out / name)
        recorded = scene_meta.get("generation")
        if recorded is None:
            legacy = _legacy_generation(out) if legacy is None else legacy
            recorded = legacy
        recorded = _as_recorded(recorded, scene_meta)
        wanted = SceneJob(family, int(index), seed, str(out), cameras, resolution, tuple(overrides.items()), depth)
        diffs = _differences(recorded, wanted.generation())
        if diffs:
            clashes.setdefault(json.dumps(diffs), (diffs, []))[1].append(name)
    if clashes:
        diffs, names = next(iter(clashes.values()))
        others = sum(len(v[1]) for v in clashes.values()) - len(names)
        old = ", ".join(_show(flag, a) for flag, a, _ in diffs)
        new = ", ".join(_show(flag, b) for flag, _, b in diffs)
        more = f" (and {others} more scenes recorded otherwise)" if others else ""
        raise ValueError(
            f"{out}: {len(names)} scenes there (e.g. {names[0]}) were recorded with {old}{more}; this run asks for"
            f" {new}: rerun with the recorded flags or record into another --out"
        )


def _write_meta(out: str | os.PathLike, job: SceneJob, overrides: dict) -> None:
    """dataset.json: the store-wide parameters (true of every scene: check_store; those of `job`, any scene of the
    run) and the families present."""
    generation = job.generation()
    meta = {
        "source": "world",
        "families": recorded_families(out),
        **{key: generation[key] for key in _FLAGS},
        "world_overrides": _jsonable(dict(sorted(overrides.items()))),
    }
    store.write_dataset_meta(out, meta)


@holds_lock(lambda a: a["out"], "record")
def record_dataset(
    family: str,
    num_scenes: int,
    out: str | os.PathLike,
    cameras: bool = False,
    workers: int = 1,
    seed: int = 0,
    resolution: tuple[int, int] = (352, 128),
    world_overrides: dict | None = None,
    progress: bool = True,
    depth: bool = True,
) -> dict:
    """Record `num_scenes` scenes per family (`family` may be "all") into `out`, resuming finished work.

    Returns {"recorded": ids run now, "skipped": ids already complete, "stats": expert statistics per family over
    every requested scene that has an expert log}. Raises ValueError when `out` holds scenes recorded with another
    seed, camera switch, resolution, depth switch or world overrides (check_store). With cameras, depth maps are
    stored unless depth=False. Stale temporary scene directories of killed
    recorders (older than store.remove_stale_temporaries' guard) are removed first.
    """
    from tqdm import tqdm

    if num_scenes < 0:
        raise ValueError(f"num_scenes: expected >= 0, got {num_scenes}")
    if workers < 1:
        raise ValueError(f"--workers: expected >= 1, got {workers}")
    if seed < 0:
        raise ValueError(f"--seed: expected >= 0 (highway-env seeds numpy), got {seed}")
    overrides = dict(sorted((world_overrides or {}).items()))
    check_overrides(overrides)
    for name in families_of(family):  # every override checked before anything is written (WorldConfig validates)
        family_config(name, **overrides)
    resolution = (int(resolution[0]), int(resolution[1]))
    first = SceneJob(families_of(family)[0], 0, seed, str(out), cameras, resolution, tuple(overrides.items()), depth)
    jobs = [dataclasses.replace(first, family=f, index=i) for f in families_of(family) for i in range(num_scenes)]
    check_store(out, seed, cameras, resolution, overrides, depth)
    Path(out).mkdir(parents=True, exist_ok=True)
    store.remove_stale_temporaries(out)  # before this run's workers start; the age guard spares other live writers
    todo = pending_jobs(jobs)
    done = [j.scene_id for j in jobs if j not in todo]
    _write_meta(out, first, overrides)
    bar = tqdm(total=len(todo), desc="record", disable=not progress)
    if workers > 1 and len(todo) > 1:
        with worker_pool(workers, context=None) as pool:  # the platform's start method, as before
            for _ in pool.map(record_scene, todo):
                bar.update(1)
    else:
        for job in todo:
            record_scene(job)
            bar.update(1)
    bar.close()
    _write_meta(out, first, overrides)  # now with the families recorded in this run
    return {"recorded": [j.scene_id for j in todo], "skipped": done, "stats": _stats(jobs)}


def _stats(jobs: Sequence[SceneJob]) -> dict:
    results = []
    for job in jobs:
        path = Path(job.out) / EXPERT_LOG / f"{job.scene_id}.json"
        if path.is_file():
            row = json.loads(path.read_text())
            fields = {f.name for f in dataclasses.fields(expert_lib.EpisodeResult)}
            results.append(expert_lib.EpisodeResult(**{k: v for k, v in row.items() if k in fields}))
    return expert_lib.summarize(results)
