"""The studies: `gamead study` (object mode, GameAD against its baseline and each module off) and `gamead
camera-study` (camera perception with RTA off / on / bidirectional, then camera planning)."""

from __future__ import annotations

import argparse
from typing import Any

from gamead.cli.verb import Verb, command_line, config_from_args, raise_failed, stop_after_seconds

STUDY_OUTPUTS = (("out", "--out"), ("results", "--results"))


def _study_common(p: argparse.ArgumentParser, d: Any, data: str, out: str, results: str, chunk: str) -> None:
    """The flags both studies share (defaults from their config `d`)."""
    p.add_argument("--data", required=True, help=data)
    p.add_argument("--out", default=d.out, help=out)
    p.add_argument("--results", default=d.results, help=results)
    p.add_argument("--preset", default=d.preset)
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--chunk", type=int, default=d.chunk, help=chunk)
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--train-per-family", type=int, default=d.train_per_family)
    p.add_argument("--val-per-family", type=int, default=d.val_per_family)
    p.add_argument("--episode-keyframes", type=int, default=None, help="closed-loop episode length (default 40)")
    p.add_argument("--workers", type=int, default=d.workers)
    p.add_argument("--stop-after", type=float, default=None, help="minutes: start no new task after this")
    p.add_argument("--report-only", action="store_true", help="rewrite the report from what is on disk; run nothing")


def _study_arguments(p: argparse.ArgumentParser) -> None:
    from gamead.study import VARIANTS, StudyConfig

    d = StudyConfig(data="")
    _study_common(p, d, "record store of every family (gamead record --family all ...)",
                  "run directory: models, evaluations, episodes, timings",
                  "writes RESULTS/study.md, study.json, study_curves.png",
                  "steps between held-out loss evaluations")  # fmt: skip
    p.add_argument("--variants", nargs="+", default=list(d.variants), choices=list(VARIANTS))
    p.add_argument("--main-seeds", type=int, nargs="+", default=list(d.main_seeds))
    p.add_argument("--other-seeds", type=int, nargs="+", default=list(d.other_seeds))
    p.add_argument("--families", nargs="+", default=None, help="closed-loop families (default: the store's)")
    p.add_argument("--test-seed", type=int, default=d.test_seed)
    p.add_argument("--main-episodes", type=int, default=d.main_episodes)
    p.add_argument("--other-episodes", type=int, default=d.other_episodes)
    p.add_argument("--norescore-episodes", type=int, default=d.norescore_episodes)
    p.add_argument("--val-seed", type=int, default=d.val_seed)
    p.add_argument("--val-episodes", type=int, default=d.val_episodes)
    p.add_argument("--replays", type=int, default=0,
                   help="then replay N test episodes where only one of GameAD and the baseline collides")  # fmt: skip


def _study(args: argparse.Namespace) -> int:
    from gamead import study

    stop = stop_after_seconds(args.stop_after)
    cfg = config_from_args(study.StudyConfig, args, variants=tuple(dict.fromkeys(args.variants)))
    command = command_line("study")
    splits = study.check_split(cfg)  # the split, refused where the --out was made with another one
    families = list(cfg.families or study.store_families(splits["train"]))
    if args.report_only:
        study.check_study_models(cfg)
        study.write_report(cfg, families, command)
    else:
        raise_failed("study", study.run_study(cfg, command, stop_after=stop))
    if args.replays > 0:
        study.make_replays(cfg, families, args.replays)
        study.write_report(cfg, families, command)
    print(f"wrote {cfg.results}/study.md and study.json")
    return 0


STUDY = Verb(
    "study", "GameAD vs the baseline and each module off: paired open/closed loop (resumable)", _study_arguments,
    _study, output_dirs=STUDY_OUTPUTS,
    kept="finished models, evaluations and episodes in {out} are kept; rerun the same command to go on",
)  # fmt: skip


def _camera_study_arguments(p: argparse.ArgumentParser) -> None:
    from gamead.study.camera import CAMERA_VARIANTS, CameraStudyConfig
    from gamead.study.camera_base import RESCORING

    d = CameraStudyConfig(data="")
    _study_common(p, d, "record store with cameras (gamead record ... --cameras)",
                  "run directory: models, curves, test metrics, timings",
                  "writes RESULTS/camera_study.md, .json, _curves.png", "steps between validation passes")  # fmt: skip
    p.add_argument("--variants", nargs="+", default=list(d.variants), choices=list(CAMERA_VARIANTS))
    p.add_argument("--seeds", type=int, nargs="+", default=list(d.seeds), help="training seeds")
    p.add_argument("--max-range", type=float, default=d.max_range, help="detection AP counts boxes within this (m)")
    p.add_argument("--eval-batch-size", type=int, default=d.eval_batch_size)
    p.add_argument("--plan-steps", type=int, default=d.plan_steps,
                   help="stage-2 steps of camera GameAD and its baseline, and of their object twins (0: no "
                        "planning)")  # fmt: skip
    p.add_argument("--families", nargs="+", default=list(d.families), help="closed-loop families of the planners")
    p.add_argument("--rescoring", nargs="+", choices=list(RESCORING), default=list(d.rescoring),
                   help="drive the planners with collision-aware rescoring on (the checkpoint's threshold), off, "
                   "val (the threshold chosen on the validation scenes), or several (same seeds)")  # fmt: skip
    p.add_argument("--episodes", type=int, default=d.episodes,
                   help="closed-loop episodes per planner, family, rescoring and seed")  # fmt: skip
    p.add_argument("--episode-seed", type=int, default=d.episode_seed, help="first closed-loop episode seed")
    p.add_argument("--ego", default=d.ego, help="closed-loop ego model (exact or pid)")


def _camera_study(args: argparse.Namespace) -> int:
    from gamead.study import camera

    stop = stop_after_seconds(args.stop_after)
    rescoring = tuple(dict.fromkeys(args.rescoring))
    cfg = config_from_args(camera.CameraStudyConfig, args, variants=tuple(dict.fromkeys(args.variants)),
                           rescoring=rescoring)  # fmt: skip
    command = command_line("camera-study")
    camera.check_camera_store(cfg.data)
    camera.camera_variant_config(cfg, camera.REFERENCE, cfg.seeds[0])  # a non-camera preset fails before any work
    if args.report_only:
        camera.check_camera_models(cfg)
        camera.check_split(cfg)
        camera.write_camera_report(cfg, command)
    else:
        raise_failed("camera-study", camera.run_camera_study(cfg, command, stop_after=stop))
    print(f"wrote {cfg.results}/camera_study.md and camera_study.json")
    return 0


CAMERA_STUDY = Verb(
    "camera-study", "camera perception on the world's cameras, RTA off / on / bidirectional (stage 1), then camera "
    "planning open and closed loop (stage 2; resumable)", _camera_study_arguments, _camera_study,
    output_dirs=STUDY_OUTPUTS,
    kept="finished training chunks and evaluations in {out} are kept; rerun the same command to go on",
)  # fmt: skip
