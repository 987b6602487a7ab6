"""Record expert-driven world episodes into the on-disk store (issue 3, item 5): `gamead record`.

One scene per episode, id `<family>-<index:06d>`, written atomically by store.write_scene. The expert's statistics of
each scene go to `<out>/expert_log/<scene id>.json` right after the scene itself, so an interrupted recording resumes
without redoing finished scenes (store.scene_complete) and still reports statistics over all of them.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from gamead import io
from gamead.data import expert as expert_lib
from gamead.data import store
from gamead.data import world as world_lib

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
        world_overrides: WorldConfig fields to replace (e.g. episode_keyframes, traffic), as (name, value) pairs.
    """

    family: str
    index: int
    seed: int
    out: str
    cameras: bool = False
    resolution: tuple[int, int] = (352, 128)
    world_overrides: tuple[tuple[str, object], ...] = ()

    @property
    def scene_id(self) -> str:
        return scene_id(self.family, self.index)


def scene_id(family: str, index: int) -> str:
    """The scene id of a family's index-th episode, e.g. intersection-000012."""
    return f"{family}-{index:06d}"


def families_of(family: str) -> list[str]:
    """`all` -> every family; otherwise the one family (checked)."""
    if family == "all":
        return list(world_lib.FAMILIES)
    if family not in world_lib.FAMILIES:
        raise ValueError(f"--family: expected one of {(*world_lib.FAMILIES, 'all')}, got {family!r}")
    return [family]


def record_scene(job: SceneJob) -> dict:
    """Drive one expert episode, write its frames as a scene and its statistics; returns the statistics."""
    world = world_lib.World(world_lib.family_config(job.family, **dict(job.world_overrides)))
    result = expert_lib.run_episode(
        world, expert_lib.Expert(), expert_lib.episode_seed(job.seed, job.family, job.index)
    )
    frames = world.frames(job.scene_id, cameras=job.cameras, resolution=job.resolution)
    store.write_scene(job.out, job.scene_id, frames)
    stats = {**dataclasses.asdict(result), "scene_id": job.scene_id, "frames": len(frames)}
    io.write_json(stats, Path(job.out) / EXPERT_LOG / f"{job.scene_id}.json")
    return stats


def pending_jobs(jobs: Sequence[SceneJob]) -> list[SceneJob]:
    """The jobs whose scene is not complete on disk yet."""
    return [j for j in jobs if not store.scene_complete(j.out, j.scene_id)]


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
) -> dict:
    """Record `num_scenes` scenes per family (`family` may be "all") into `out`, resuming finished work.

    Returns {"recorded": ids run now, "skipped": ids already complete, "stats": expert statistics per family over
    every requested scene that has an expert log}.
    """
    from tqdm import tqdm

    if num_scenes < 0:
        raise ValueError(f"num_scenes: expected >= 0, got {num_scenes}")
    overrides = tuple(sorted((world_overrides or {}).items()))
    jobs = [
        SceneJob(f, i, seed, str(out), cameras, tuple(resolution), overrides)
        for f in families_of(family)
        for i in range(num_scenes)
    ]
    todo = pending_jobs(jobs)
    done = [j.scene_id for j in jobs if j not in todo]
    Path(out).mkdir(parents=True, exist_ok=True)
    store.write_dataset_meta(out, {"source": "world", "seed": seed, "cameras": cameras, "resolution": list(resolution)})
    bar = tqdm(total=len(todo), desc="record", disable=not progress)
    if workers > 1 and len(todo) > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for _ in pool.map(record_scene, todo):
                bar.update(1)
    else:
        for job in todo:
            record_scene(job)
            bar.update(1)
    bar.close()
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
