"""`gamead study`: the split, the plan, the paired statistics on hand-made episodes, and a whole tiny study that a
rerun finds finished."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from gamead import study
from gamead.checkpoint import CHECKPOINT
from gamead.cli import main
from gamead.config import get_config
from gamead.data import store
from gamead.evaluate import heldout_loss
from gamead.metrics.paired import paired_score
from gamead.sim.closed_loop import append_episode
from gamead.study import BASELINE, StudyConfig, Task
from gamead.testing.fakes import random_scene, random_store
from gamead.train import train


def _named_store(root, families=("intersection", "highway"), per_family=5, frames=6) -> str:
    rng = np.random.default_rng(0)
    for family in families:
        for i in range(per_family):
            sid = f"{family}-{i:06d}"
            store.write_scene(root, sid, random_scene(rng, sid, frames, 6, 4))
    return str(root)


# --- split, config, plan ----------------------------------------------------------------------------------------------


def test_split_by_index_within_each_family(tmp_path) -> None:
    data = _named_store(tmp_path / "d", per_family=5, frames=2)
    splits = study.split_scenes(data, 3, 1)
    assert splits["train"] == [f"{f}-{i:06d}" for f in ("highway", "intersection") for i in range(3)]
    assert splits["val"] == ["highway-000003", "intersection-000003"]
    assert splits["test"] == ["highway-000004", "intersection-000004"]
    assert study.store_families(splits["train"]) == ["highway", "intersection"]


def test_split_rejects_unnamed_scenes_and_empty_splits(tmp_path) -> None:
    with pytest.raises(ValueError, match="not named <family>-<index>"):
        study.split_scenes(random_store(tmp_path / "r", 2, num_frames=2), 1, 1)
    with pytest.raises(ValueError, match="no test scenes"):
        study.split_scenes(_named_store(tmp_path / "d", per_family=3, frames=2), 2, 1)
    with pytest.raises(ValueError, match="no complete scenes"):
        study.split_scenes(tmp_path / "empty", 1, 1)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"variants": ("gamead",)}, "include it"),
        ({"other_seeds": (5,)}, "must be among --main-seeds"),
        ({"val_seed": 40_050}, "overlap the test seeds"),
        ({"steps": 0}, "study.steps"),
        ({"main_episodes": -1}, "study.main_episodes"),
        ({"variants": ("gamead", "baseline", "nope")}, "unknown"),
    ],
)
def test_config_refuses(changes: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        StudyConfig(data="x", **changes)


def test_plan_order_and_dependencies() -> None:
    cfg = StudyConfig(data="x", main_seeds=(0, 1), other_seeds=(0,))
    tasks = study.plan(cfg, ["intersection", "city"])
    names = [t.name for t in tasks]
    assert len(names) == len(set(names))
    assert names[:2] == ["train gamead-seed0", "train baseline-seed0"]
    assert names[2:4] == ["closed_loop gamead-seed0 test intersection", "closed_loop baseline-seed0 test intersection"]
    trains = {t.name: i for i, t in enumerate(tasks) if t.kind == "train"}
    for i, t in enumerate(tasks):
        if t.kind != "train":
            assert trains[t.needs] < i, t.name
    assert {t.seed for t in tasks if t.variant == "no_spa"} == {0}
    assert {t.seed for t in tasks if t.variant == "gamead"} == {0, 1}
    # the main comparison at every seed comes before any ablation or candidate
    first_other = min(i for i, t in enumerate(tasks) if study.VARIANTS[t.variant].group != "main")
    assert all(t.variant in ("gamead", BASELINE) for t in tasks[:first_other])
    assert max(i for i, t in enumerate(tasks) if t.seed == 1 and t.split == "test" and t.rescore) < first_other
    episodes = {t.episodes for t in tasks if t.kind == "closed_loop" and t.split == "test" and t.variant == "no_mrsa"}
    assert episodes == {cfg.other_episodes}
    val = [t for t in tasks if t.split == "val" and t.kind == "closed_loop"]
    assert {t.variant for t in val} == {"gamead"} | {n for n, v in study.VARIANTS.items() if v.group == "choice"}


@pytest.mark.parametrize("name", sorted(study.VARIANTS))
def test_every_variant_sets_what_it_names(name):
    """Each variant builds a valid config; it sets the fields its changes name, and only GameAD itself equals GameAD."""
    from gamead.study.plan import variant_config

    base = variant_config("small-object", "gamead", 0, 10, 2)
    cfg = variant_config("small-object", name, 0, 10, 2)
    changes = dict(study.VARIANTS[name].changes)
    for key, value in changes.items():
        node = cfg
        for part in key.split("__"):
            node = getattr(node, part)
        assert node == value, key
    assert (cfg == base) == (not changes)


# --- paired comparison on hand-made episodes --------------------------------------------------------------------------


def _episodes(cfg: StudyConfig, variant: str, seed: int, family: str, collisions: list[int], rc: list[float]) -> None:
    from gamead.io import save_torch
    from gamead.model import build_model
    from gamead.sim import closed_loop as cl

    task = Task("closed_loop", variant, seed, "test", family, len(collisions), cfg.test_seed)
    run = study.closed_loop_config(cfg, task)
    if not Path(run.planner).is_file():  # the model whose episodes these are (the report checks their run key)
        model_cfg = get_config("tiny-object")
        save_torch({"model": build_model(model_cfg).state_dict(), "config": model_cfg.to_dict(), "step": 1},
                   run.planner)  # fmt: skip
    key = cl.run_key(cl.run_identity(run))
    run.identity_file.parent.mkdir(parents=True, exist_ok=True)
    run.identity_file.write_text(json.dumps({"key": key}))
    for j, (col, r) in enumerate(zip(collisions, rc, strict=True)):
        append_episode(run.episode_file, {"seed": cfg.test_seed + j, "status": "ok", "collision": float(col),
                                          "route_completion": r, "driving_score": r, "success": 0.0, "pre": 1.0,
                                          "collided_with": "vehicle" if col else None, "run_key": key})  # fmt: skip


def test_compare_pairs_episodes_and_counts_discordant_pairs(tmp_path) -> None:
    cfg = StudyConfig(data="x", out=str(tmp_path), main_seeds=(0,), main_episodes=4)
    _episodes(cfg, "gamead", 0, "intersection", [1, 0, 0, 1], [50, 100, 100, 40])
    _episodes(cfg, BASELINE, 0, "intersection", [1, 1, 1, 0], [50, 60, 70, 100])
    row = study.compare(cfg, "gamead", ["intersection"], "test", 4, cfg.test_seed)
    assert row["episodes"] == 4 and row["scores"]["collision"] == pytest.approx(50.0)
    assert row["diff"]["collision"]["mean"] == pytest.approx(-25.0)  # (0 - 100 - 100 + 100) / 4
    assert row["diff"]["route_completion"]["mean"] == pytest.approx((0 + 40 + 30 - 60) / 4)
    assert row["mcnemar"] == {"only_b": 1, "only_a": 2, "p": pytest.approx(1.0)}  # B: the variant
    assert row["collided_with"] == {"vehicle": 2}
    reverse = study.compare(cfg, BASELINE, ["intersection"], "test", 4, cfg.test_seed, reference="gamead")
    assert reverse["diff"]["collision"]["mean"] == pytest.approx(25.0)  # the baseline minus GameAD
    assert reverse["mcnemar"] == {"only_b": 2, "only_a": 1, "p": pytest.approx(1.0)}
    # episodes outside the run's seed range are not counted
    short = study.compare(cfg, "gamead", ["intersection"], "test", 2, cfg.test_seed)
    assert short["episodes"] == 2 and short["diff"]["collision"]["mean"] == pytest.approx(-50.0)


def test_failed_episode_counts_zero_and_no_collision() -> None:
    failed = {"status": "failed", "error": "boom"}
    assert paired_score(failed, "driving_score") == 0.0 and paired_score(failed, "collision") == 0.0
    assert math.isnan(paired_score(failed, "pre"))


# --- the held-out loss and a whole tiny study -------------------------------------------------------------------------


def test_heldout_loss_falls_with_training(tmp_path) -> None:
    data = random_store(tmp_path / "d", 3, num_frames=6)
    cfg = get_config("tiny-object").replace(train__steps=40, train__batch_size=3, train__checkpoint_every=40,
                                            train__lr=3e-3)  # fmt: skip
    from gamead.checkpoint import model_from_checkpoint

    train(cfg.replace(train__steps=1), data, tmp_path / "r1", progress=False)
    train(cfg, data, tmp_path / "r40", progress=False)
    first = heldout_loss(*model_from_checkpoint(tmp_path / "r1" / CHECKPOINT)[:2], data, ["s0", "s1", "s2"], 3)
    last = heldout_loss(*model_from_checkpoint(tmp_path / "r40" / CHECKPOINT)[:2], data, ["s0", "s1", "s2"], 3)
    assert set(first) == set(last) and "total" in first and all(math.isfinite(v) for v in last.values())
    assert last["total"] < first["total"]
    with pytest.raises(ValueError, match="hold no frames"):
        heldout_loss(*model_from_checkpoint(tmp_path / "r1" / CHECKPOINT)[:2], data, [], 3)


@pytest.mark.slow
def test_tiny_study_runs_reports_and_resumes(tmp_path, monkeypatch) -> None:
    from gamead.data.record import record_dataset

    monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")
    data = tmp_path / "world"
    record_dataset("intersection", 3, data, workers=1, seed=0, world_overrides={"episode_keyframes": 4},
                   progress=False)  # fmt: skip
    argv = ["study", "--data", str(data), "--out", str(tmp_path / "runs"), "--results", str(tmp_path / "results"),
            "--preset", "tiny-object", "--steps", "4", "--chunk", "2", "--batch-size", "2", "--train-per-family", "1",
            "--val-per-family", "1", "--variants", "gamead", "baseline", "--main-seeds", "0", "--main-episodes", "2",
            "--norescore-episodes", "0", "--val-episodes", "0", "--episode-keyframes", "3",
            "--workers", "2"]  # fmt: skip
    assert main(argv) == 0
    report = json.loads((tmp_path / "results" / "study.json").read_text())
    row = report["closed_loop"]["gamead"]
    assert row["episodes"] == 2 and row["diff"]["collision"]["pairs"] == 2
    assert [s for s, _ in report["curves"]["gamead-seed0"]["val"]] == [2, 4]
    assert (tmp_path / "results" / "study.md").read_text().startswith("# GameAD against its SparseDrive baseline")
    timings = (tmp_path / "runs" / "timings.jsonl").read_text().splitlines()
    assert main(argv) == 0  # a rerun finds every task finished: no new work is timed
    assert (tmp_path / "runs" / "timings.jsonl").read_text().splitlines() == timings
    assert main([*argv[:-2], "--workers", "0"]) == 2  # refused before any work, no traceback
    # a model retrained in place (same config and step, other weights): its open-loop results are made again
    from gamead.io import save_torch
    from gamead.study import StudyConfig, Task, open_loop_dir, run_task

    cfg = StudyConfig(data=str(data), out=str(tmp_path / "runs"), results=str(tmp_path / "results"),
                      preset="tiny-object", steps=4, chunk=2, batch_size=2, train_per_family=1, val_per_family=1,
                      variants=("gamead", "baseline"), main_seeds=(0,), main_episodes=2, norescore_episodes=0,
                      val_episodes=0, episode_keyframes=3)  # fmt: skip
    task = Task("open_loop", "gamead", 0, "test")
    assert run_task(cfg, task)["worked"] is False  # cached on the checkpoint's bytes
    ckpt = tmp_path / "runs" / "models" / "gamead-seed0" / CHECKPOINT
    state = torch.load(ckpt, weights_only=True)
    state["model"] = {k: v + 0.01 if v.is_floating_point() else v for k, v in state["model"].items()}
    save_torch(state, ckpt)
    assert run_task(cfg, task)["worked"] is True
    assert json.loads((open_loop_dir(cfg, task) / "metrics.json").read_text())["checkpoint_sha256"]


def test_discordant_seeds_alternate_families_and_who_collided(tmp_path) -> None:
    cfg = StudyConfig(data="x", out=str(tmp_path), results=str(tmp_path / "res"), main_seeds=(0,), main_episodes=4)
    _episodes(cfg, "gamead", 0, "intersection", [1, 0, 1, 0], [0, 0, 0, 0])
    _episodes(cfg, BASELINE, 0, "intersection", [0, 1, 1, 1], [0, 0, 0, 0])
    _episodes(cfg, "gamead", 0, "city", [0, 0, 0, 1], [0, 0, 0, 0])
    _episodes(cfg, BASELINE, 0, "city", [0, 0, 0, 0], [0, 0, 0, 0])
    picked = study.discordant_seeds(cfg, ["intersection", "city"], 4)
    s0 = cfg.test_seed
    assert picked == [{"family": "intersection", "seed": s0, "collided": "gamead"},
                      {"family": "intersection", "seed": s0 + 1, "collided": BASELINE},
                      {"family": "city", "seed": s0 + 3, "collided": "gamead"},
                      {"family": "intersection", "seed": s0 + 3, "collided": BASELINE}]  # fmt: skip
    assert len(study.discordant_seeds(cfg, ["intersection", "city"], 2)) == 2
    assert study.discordant_seeds(cfg, ["merge"], 3) == []


def test_a_rerun_with_other_options_over_trained_models_is_refused(tmp_path) -> None:
    from gamead.errors import RunMismatch
    from gamead.study import check_study_models, run_dir, variant_config

    first = StudyConfig(data=str(tmp_path), out=str(tmp_path / "runs"), preset="tiny-object", steps=5, batch_size=2)
    run = run_dir(first, BASELINE, 0)
    run.mkdir(parents=True)
    (run / "config.json").write_text(variant_config("tiny-object", BASELINE, 0, 5, 2).to_json())
    check_study_models(first)
    for changes, field in (({"preset": "small-object"}, "name"), ({"steps": 6}, "train.steps"),
                           ({"batch_size": 4}, "train.batch_size")):  # fmt: skip
        with pytest.raises(RunMismatch, match=rf"baseline-seed0 was trained with another config .*{field}"):
            check_study_models(dataclasses.replace(first, **changes))


def test_a_training_view_of_another_store_is_refused(tmp_path) -> None:
    from gamead.study import training_view
    from gamead.testing.fakes import random_store

    random_store(tmp_path / "a", 2, num_frames=3)
    random_store(tmp_path / "b", 2, num_frames=3)
    view = training_view(tmp_path / "a", ["s0", "s1"], tmp_path / "out" / "train_store")
    assert training_view(tmp_path / "a", ["s0", "s1"], view) == view  # the same store again: reused
    with pytest.raises(ValueError, match=r"scene s0 links to .*/a/s0, not to --data .*/b"):
        training_view(tmp_path / "b", ["s0", "s1"], view)


def test_the_report_reads_only_episodes_of_the_model_as_it_is_now(tmp_path) -> None:
    import torch

    from gamead.io import save_torch, write_json
    from gamead.model import build_model
    from gamead.sim import closed_loop as cl
    from gamead.study import closed_loop_config, episodes_of, run_dir

    cfg = StudyConfig(data=str(tmp_path), out=str(tmp_path / "runs"), preset="tiny-object", steps=5, batch_size=2)
    task = Task("closed_loop", BASELINE, 0, "test", "merge", 2, 1000, True)
    run = closed_loop_config(cfg, task)

    def save_model(seed: int) -> None:
        torch.manual_seed(seed)
        model_cfg = get_config("tiny-object")
        save_torch({"model": build_model(model_cfg).state_dict(), "config": model_cfg.to_dict(), "step": 5},
                   run_dir(cfg, BASELINE, 0) / CHECKPOINT)  # fmt: skip

    save_model(0)
    key = cl.run_key(cl.run_identity(run))
    write_json({"key": key, "identity": cl.run_identity(run)}, run.identity_file)
    append_episode(run.episode_file, {"seed": 1000, "status": "ok", "run_key": key, "collision": 0.0})
    assert list(episodes_of(cfg, task)) == [("merge", 1000)]
    save_model(1)  # retrained in place: its episodes are not this model's
    assert episodes_of(cfg, task) == {}


def test_a_rerun_with_another_split_over_the_same_out_is_refused(tmp_path) -> None:
    from gamead.data.store import SCENE_META
    from gamead.errors import RunMismatch
    from gamead.study import check_split

    data = tmp_path / "world"
    for index in range(6):
        (data / f"merge-{index:06d}").mkdir(parents=True)
        (data / f"merge-{index:06d}" / SCENE_META).write_text("{}")
    cfg = StudyConfig(data=str(data), out=str(tmp_path / "runs"), train_per_family=3, val_per_family=1)
    check_split(cfg)  # --report-only before any run: nothing recorded, nothing refused
    assert not (cfg.root / "split.json").exists()
    splits = check_split(cfg, record=True)
    assert splits["test"] == ["merge-000004", "merge-000005"]
    assert check_split(cfg) == splits  # the same options again
    for changes, message in (({"train_per_family": 4}, "--train-per-family 3, not 4"),
                             ({"val_per_family": 2}, "--val-per-family 1, not 2"),
                             ({"episode_keyframes": 12}, "--episode-keyframes None, not 12")):  # fmt: skip
        with pytest.raises(RunMismatch, match=message):
            check_split(dataclasses.replace(cfg, **changes))
    (data / "merge-000006").mkdir()
    (data / "merge-000006" / SCENE_META).write_text("{}")  # the store grew: the test split is another one
    with pytest.raises(RunMismatch, match=r"the test scenes of --data .* lists 2, the store gives 3"):
        check_split(cfg)
