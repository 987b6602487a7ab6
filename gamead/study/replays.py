"""Side-by-side replays of the test episodes where exactly one of GameAD and the baseline collides."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from gamead.io import write_json
from gamead.metrics.paired import paired_score
from gamead.study.paired import episodes_of
from gamead.study.plan import BASELINE, StudyConfig, Task, run_dir


def discordant_seeds(cfg: StudyConfig, families: Sequence[str], count: int) -> list[dict[str, Any]]:
    """Up to `count` test episodes (first main training seed) where exactly one of GameAD and the baseline collides,
    taken round-robin over families and over which of the two collided, in seed order."""
    seed = cfg.main_seeds[0]
    pools: list[list[dict[str, Any]]] = []
    for family in families:
        mine, base = (episodes_of(cfg, Task("closed_loop", v, seed, "test", family, cfg.main_episodes, cfg.test_seed))
                      for v in ("gamead", BASELINE))  # fmt: skip
        common = sorted(set(mine) & set(base))
        collided = {
            k: (paired_score(mine[k], "collision") == 1.0, paired_score(base[k], "collision") == 1.0) for k in common
        }
        pools.append([{"family": family, "seed": k[1], "collided": "gamead"} for k in common
                      if collided[k] == (True, False)])  # fmt: skip
        pools.append([{"family": family, "seed": k[1], "collided": BASELINE} for k in common
                      if collided[k] == (False, True)])  # fmt: skip
    picked: list[dict[str, Any]] = []
    while len(picked) < count and any(pools):
        for pool in pools:
            if pool and len(picked) < count:
                picked.append(pool.pop(0))
    return picked


def make_replays(cfg: StudyConfig, families: Sequence[str], count: int) -> list[dict[str, Any]]:
    """Side-by-side replays (gamead.sim.replay) of discordant test episodes into RESULTS/study_replays/; an existing
    GIF is kept. Returns what was written, also listed in RESULTS/study_replays/index.json for the report."""
    from gamead.checkpoint import CHECKPOINT
    from gamead.sim.replay import replay

    seed = cfg.main_seeds[0]
    folder = Path(cfg.results) / REPLAYS
    done = []
    overrides = {} if cfg.episode_keyframes is None else {"episode_keyframes": cfg.episode_keyframes}
    for item in discordant_seeds(cfg, families, count):
        gif = folder / f"{item['family']}_{item['seed']}.gif"
        if not gif.is_file():
            ckpts = [str(run_dir(cfg, v, seed) / CHECKPOINT) for v in ("gamead", BASELINE)]
            replay(ckpts, item["family"], item["seed"], gif, ego=cfg.ego, names=["GameAD", "SparseDrive"],
                   world_overrides=overrides)  # fmt: skip
        done.append({**item, "file": f"{REPLAYS}/{gif.name}"})
    write_json(done, folder / "index.json")
    return done


REPLAYS = "study_replays"
