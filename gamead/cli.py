"""`gamead <verb>`: the command line. Each verb parses its arguments and calls library functions.

Each verb is a pair: `_add_<verb>(subparsers)` builds its parser and sets `func` to a `_run_<verb>(args) -> int`.
Heavy imports happen inside the run functions so that `gamead --help` stays fast.
"""

from __future__ import annotations

import argparse
import signal
import sys
import zipfile
from collections.abc import Sequence
from typing import Any

from gamead.errors import EpisodesFailed, GameadError, Terminated


def _add_eval_planning(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval-planning", help="open-loop planning metrics (L2, collision, PRE, TPC) of a results .npz")
    p.add_argument("results", help="RESULTS.npz with pred, gt, gt_mask, boxes, box_mask, box_vel (README: format)")
    p.add_argument("--convention", choices=["cumulative", "at-step"], default="cumulative")
    p.add_argument("--tau", type=float, default=None, help="PRE TTC decay in s (default 2.0)")
    p.add_argument("--sigma", type=float, default=None, help="PRE distance decay in m (default 5.0)")
    p.add_argument("--eps", type=float, default=None, help="TTC epsilon (default 1e-3)")
    p.add_argument("--ttc-max", type=float, default=None, help="TTC cap in s (default 8.0)")
    p.add_argument("--json", dest="json_out", default=None, help="write the metrics JSON here (atomically)")
    p.set_defaults(func=_run_eval_planning)


def _run_eval_planning(args: argparse.Namespace) -> int:
    import dataclasses
    import math

    from gamead.metrics import planning

    flags = {"tau": "--tau", "sigma": "--sigma", "eps": "--eps", "ttc_max": "--ttc-max"}
    given = {name: getattr(args, name) for name in flags if getattr(args, name) is not None}
    for name, value in given.items():
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{flags[name]}: expected a finite number > 0, got {value}")
    params = dataclasses.replace(planning.PlanningMetricParams(), **given)
    inputs = planning.load_results(args.results)
    result = planning.evaluate_planning(inputs, convention=args.convention, params=params)
    print(planning.format_table(result))
    for warning in result["warnings"]:
        print(f"gamead eval-planning: warning: {warning}", file=sys.stderr)
    if args.json_out:
        planning.write_json(result, args.json_out)
        print(f"wrote {args.json_out}")
    return 0


def _add_anchors(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("anchors", help="k-means detection, map, motion and planning anchors of a record store")
    p.add_argument("--data", required=True, help="store directory (with dataset.json and scene directories)")
    p.add_argument("--out", default=None, help="anchors .npz to write (default DATA/anchors.npz)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-frames", type=int, default=None, help="use this many frames spread over the dataset")
    p.set_defaults(func=_run_anchors)


def _run_anchors(args: argparse.Namespace) -> int:
    from pathlib import Path

    from gamead.data import anchors

    out = Path(args.out) if args.out else Path(args.data) / "anchors.npz"
    result = anchors.compute_anchors(args.data, seed=args.seed, max_frames=args.max_frames)
    anchors.save_anchors(result, out)
    for name in ("detection", "map", "motion", "planning"):
        print(f"{name:9s} {tuple(getattr(result, name).shape)}")
    print(f"wrote {out}")
    return 0


def _add_convert_nuscenes(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("convert-nuscenes", help="convert nuScenes (nuscenes-devkit) into the record store")
    p.add_argument("--dataroot", required=True, help="nuScenes root (holds v1.0-*/, samples/, maps/, can_bus/)")
    p.add_argument("--version", default="v1.0-trainval", help="table folder, e.g. v1.0-trainval or v1.0-mini")
    p.add_argument("--out", required=True, help="record store directory (resumable: finished scenes are skipped)")
    p.add_argument("--split", default=None, help="only this split (train, val, mini_val, or a splits.json name)")
    p.add_argument("--workers", type=int, default=1, help="scene-level worker processes")
    p.add_argument("--image-size", type=int, nargs=2, default=[352, 128], metavar=("W", "H"))
    p.add_argument("--no-cameras", action="store_true", help="store no images (object-mode records)")
    p.add_argument(
        "--no-lidar-depth",
        action="store_true",
        help="with cameras: store no LiDAR depth maps (stored by default, for the dense depth branch)",
    )
    p.set_defaults(func=_run_convert_nuscenes)


def _check_nuscenes_root(dataroot: str, version: str) -> None:
    """The devkit asserts on a missing table folder; say which folder was expected instead."""
    from pathlib import Path

    if not (Path(dataroot) / version).is_dir():
        raise FileNotFoundError(
            f"--dataroot {dataroot}: expected a nuScenes root holding {version}/ (the tables; see --version)"
        )


def _run_convert_nuscenes(args: argparse.Namespace) -> int:
    from gamead.data import nuscenes

    _check_nuscenes_root(args.dataroot, args.version)

    config = nuscenes.ConvertConfig(
        image_size=None if args.no_cameras else tuple(args.image_size),
        workers=args.workers,
        lidar_depth=not args.no_lidar_depth,
    )
    done = nuscenes.convert_nuscenes(args.dataroot, args.version, args.out, config, split=args.split)
    print(f"converted {len(done)} scenes into {args.out}")
    return 0


def _add_make_nuscenes_fixture(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("make-nuscenes-fixture", help="generate a small dataset in the nuScenes format (for tests)")
    p.add_argument("out", help="directory to write (becomes a nuScenes dataroot)")
    p.add_argument("--version", default="v1.0-mini")
    p.set_defaults(func=_run_make_nuscenes_fixture)


def _run_make_nuscenes_fixture(args: argparse.Namespace) -> int:
    from gamead.testing import nuscenes_fixture

    info = nuscenes_fixture.make_nuscenes_fixture(args.out, nuscenes_fixture.FixtureConfig(version=args.version))
    print(f"wrote {len(info.scenes)} scenes ({', '.join(info.scenes)}) at {info.location} into {info.root}")
    return 0


def _add_convert_bench2drive(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("convert-bench2drive", help="convert Bench2Drive clips into the record store")
    p.add_argument("--dataroot", required=True, help="folder holding <clip>/anno/, <clip>/camera/ and maps/")
    p.add_argument("--out", required=True, help="record store directory (resumable: finished clips are skipped)")
    p.add_argument("--workers", type=int, default=1, help="clip-level worker processes")
    p.add_argument("--clips", default=None, help="text file naming the clips to convert, one per line (default: all)")
    p.add_argument("--image-size", type=int, nargs=2, default=[352, 128], metavar=("W", "H"))
    p.add_argument("--no-cameras", action="store_true", help="store no images (object-mode records)")
    p.add_argument(
        "--command",
        choices=["route", "future"],
        default="route",
        help="route: the annotated CARLA command (default); future: from the GT ego future, as for nuScenes",
    )
    p.set_defaults(func=_run_convert_bench2drive)


def _run_convert_bench2drive(args: argparse.Namespace) -> int:
    from gamead.data import bench2drive

    if args.workers < 1:
        raise ValueError(f"--workers: expected >= 1, got {args.workers}")
    clips = bench2drive.find_clips(args.dataroot)
    names = bench2drive.read_clip_list(args.clips, clips) if args.clips else None
    config = bench2drive.ConvertConfig(
        image_size=None if args.no_cameras else tuple(args.image_size), command=args.command, workers=args.workers
    )
    result = bench2drive.convert_bench2drive(args.dataroot, args.out, config, clips=names)
    scenes = sum(len(ids) for ids in result.converted.values())
    print(f"converted {len(result.converted)} clips ({scenes} scenes) into {args.out}; {len(result.skipped)} skipped")
    if result.failed:
        raise bench2drive.ClipsFailed(result.summary())
    return 0


def _add_make_bench2drive_fixture(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("make-bench2drive-fixture", help="generate a small Bench2Drive-layout dataset (tests)")
    p.add_argument("--out", required=True, help="directory to write (becomes a Bench2Drive dataroot)")
    p.add_argument("--no-faults", action="store_true", help="leave out the missing-frame and corrupt-annotation clips")
    p.set_defaults(func=_run_make_bench2drive_fixture)


def _run_make_bench2drive_fixture(args: argparse.Namespace) -> int:
    from gamead.testing import bench2drive_fixture

    faults = not args.no_faults
    config = bench2drive_fixture.FixtureConfig(missing_frame=faults, corrupt=faults)
    info = bench2drive_fixture.make_bench2drive_fixture(args.out, config)
    print(f"wrote {len(info.clips)} clips ({', '.join(info.clips)}) into {info.root}")
    return 0


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train GameAD (or the baseline), object or camera mode, on a record store")
    p.add_argument(
        "--config",
        default=None,
        help="preset name or config .json (default tiny-object; with --resume: the checkpoint's)",
    )
    p.add_argument("--data", required=True, help="record store directory (gamead.data.store)")
    p.add_argument("--out", required=True, help="run directory: checkpoint.pt, config.json, losses.json, tb/")
    p.add_argument("--steps", type=int, default=None, help="override train.steps")
    p.add_argument("--batch-size", type=int, default=None, help="override train.batch_size")
    p.add_argument("--seed", type=int, default=None, help="override train.seed")
    p.add_argument("--baseline", action="store_true", help="switch every GameAD module off (SparseDrive baseline)")
    p.add_argument("--off", action="append", default=[], choices=["spa", "mrsa", "rces", "rta"],
                   help="switch one module off (repeatable)")  # fmt: skip
    p.add_argument("--scenes", default=None, help="a text file of scene ids to train on (default: every scene)")
    p.add_argument("--resume", action="store_true",
                   help="continue exactly from OUT/checkpoint.pt if present (its config wins; a larger --steps "
                        "extends the run)")  # fmt: skip
    p.add_argument("--overwrite", action="store_true", help="discard the run OUT holds and start again")
    p.add_argument("--stage", type=int, choices=[1, 2], default=None,
                   help="camera configs: 1 = perception only, 2 = end to end (backbone lr x0.5 / x0.1)")  # fmt: skip
    p.add_argument("--init", default=None, help="camera stage 2: start from this stage-1 checkpoint.pt")
    p.set_defaults(func=_run_train)


def _run_train(args: argparse.Namespace) -> int:
    from pathlib import Path

    from gamead.config import get_config
    from gamead.train import train

    cfg = get_config(args.config or "tiny-object")
    modules = cfg.modules.baseline() if args.baseline else cfg.modules
    cfg = cfg.replace(modules=modules, **{f"modules__{m}": None for m in args.off})
    if args.stage is not None:
        from gamead.perception.sparse_perception import with_stage

        cfg = with_stage(cfg, args.stage)
    scenes = Path(args.scenes).read_text().split() if args.scenes else None
    result = train(cfg, args.data, args.out, resume=args.resume, overwrite=args.overwrite, scenes=scenes,
                   init=args.init, steps=args.steps, batch_size=args.batch_size, seed=args.seed,
                   config_given=bool(args.config or args.baseline or args.off or args.stage))  # fmt: skip
    last = result.losses[-1] if result.losses else {}
    print(f"trained to step {result.step}; last loss {last.get('total', float('nan')):.4f}; {result.checkpoint}")
    return 0


def _add_eval(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="open-loop planning evaluation of a checkpoint on a record store")
    p.add_argument("--ckpt", required=True, help="checkpoint.pt of `gamead train` or a `gamead export` .onnx")
    p.add_argument("--data", required=True, help="record store directory")
    p.add_argument("--out", required=True, help="directory for planning.npz and metrics.json")
    p.add_argument("--scenes", default=None, help="a text file of scene ids to evaluate (default: every scene)")
    p.add_argument("--nuscenes", nargs=3, default=None, metavar=("DATAROOT", "VERSION", "SPLIT"),
                   help="camera checkpoint on converted nuScenes: also detection (devkit)")  # fmt: skip
    p.add_argument("--convention", choices=["cumulative", "at-step"], default="cumulative")
    p.add_argument("--batch-size", type=int, default=8, help="scenes walked in parallel (an .onnx file: its own)")
    p.add_argument("--no-rescore", dest="rescore", action="store_false",
                   help="switch the planner's collision-aware rescoring off (report both: issue 12)")  # fmt: skip
    p.add_argument("--risk-select", type=float, default=None, metavar="W",
                   help="risk-aware mode choice weight (PlannerConfig.risk_select; default: as saved)")  # fmt: skip
    p.set_defaults(func=_run_eval)


def _run_eval(args: argparse.Namespace) -> int:
    from pathlib import Path

    from gamead.evaluate import evaluate
    from gamead.metrics.planning import format_table

    scenes = Path(args.scenes).read_text().split() if args.scenes else None
    if args.nuscenes:
        _check_nuscenes_root(args.nuscenes[0], args.nuscenes[1])
    result = evaluate(
        args.ckpt, args.data, args.out, scenes, args.convention, args.batch_size, nuscenes=args.nuscenes,
        rescore=args.rescore, risk_select=args.risk_select,
    )  # fmt: skip
    if result.get("stage") != 1:
        print(f"collision-aware rescoring: {'on' if args.rescore else 'off'}")
        print(format_table(result))
    for key in ("motion", "map", "detection_ap", "detection"):  # camera checkpoints
        if key in result:
            print(f"{key}: " + ", ".join(f"{k}={v:.3f}" for k, v in result[key].items() if isinstance(v, float)))
    if result.get("stage") == 1:
        print(f"stage-1 checkpoint: perception metrics only; wrote {Path(args.out) / 'metrics.json'}")
    else:
        print(f"wrote {Path(args.out) / 'planning.npz'} and {Path(args.out) / 'metrics.json'}")
    return 0


def _add_eval_nuscenes_detection(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval-nuscenes-detection", help="nuscenes-devkit detection (or tracking) eval of a results JSON")
    p.add_argument("results", help="results JSON written by gamead.metrics.detection.write_results")
    p.add_argument("--dataroot", required=True)
    p.add_argument("--version", default="v1.0-trainval")
    p.add_argument("--split", default="val", help="predefined split or a name in <version>/splits.json")
    p.add_argument("--out", required=True, help="directory for the devkit's metrics files")
    p.add_argument("--tracking", action="store_true", help="run TrackingEval instead (needs motmetrics)")
    p.set_defaults(func=_run_eval_nuscenes_detection)


def _run_eval_nuscenes_detection(args: argparse.Namespace) -> int:
    from gamead.metrics import detection

    _check_nuscenes_root(args.dataroot, args.version)

    if args.tracking:
        metrics = detection.evaluate_tracking(args.dataroot, args.version, args.results, args.split, args.out)
        print(f"AMOTA {metrics['amota']:.4f}  AMOTP {metrics['amotp']:.4f}")
        return 0
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version=args.version, dataroot=args.dataroot, verbose=False)
    summary = detection.evaluate_detection(nusc, args.results, args.split, args.out)
    print(f"mAP {summary.mean_ap:.4f}  NDS {summary.nd_score:.4f}")
    print(f"classes with GT: {', '.join(summary.present_classes)}; their mean AP {summary.mean_ap_present:.4f}")
    print("(the devkit's mAP averages all 10 classes: a class without GT counts as AP 0)")
    return 0


def _add_record(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record", help="record expert-driven highway-env episodes into a dataset (resumable)")
    p.add_argument("--family", required=True, help="intersection, roundabout, merge, highway or all")
    p.add_argument("--scenes", type=int, required=True, help="scenes per family")
    p.add_argument("--out", required=True, help="dataset root directory")
    p.add_argument("--cameras", action="store_true", help="render the 6-camera nuScenes rig into every frame")
    p.add_argument("--resolution", type=int, nargs=2, default=[352, 128], metavar=("W", "H"))
    p.add_argument("--no-depth", action="store_true", help="with --cameras: store no depth maps (stored by default)")
    p.add_argument("--workers", type=int, default=1, help="processes recording scenes in parallel")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--keyframes", type=int, default=None, help="episode length in keyframes (default 40 = 20 s)")
    p.set_defaults(func=_run_record)


def _run_record(args: argparse.Namespace) -> int:
    from gamead.data import record
    from gamead.world import expert

    overrides = {} if args.keyframes is None else {"episode_keyframes": args.keyframes}
    result = record.record_dataset(
        args.family,
        args.scenes,
        args.out,
        cameras=args.cameras,
        workers=args.workers,
        seed=args.seed,
        resolution=tuple(args.resolution),
        world_overrides=overrides,
        depth=not args.no_depth,
    )
    print(f"recorded {len(result['recorded'])} scenes, {len(result['skipped'])} already complete, in {args.out}")
    print(expert.format_stats(result["stats"]))
    return 0


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the main job: record, train GameAD and the baseline, evaluate open/closed loop")
    p.add_argument("--out", default="runs/demo", help="output folder (data, runs, report); re-runs resume")
    p.add_argument("--retrain", action="store_true", help="discard the trained models and train again (keeps data)")
    p.add_argument("--family", default="intersection")
    p.add_argument("--train-scenes", type=int, default=None)
    p.add_argument("--val-scenes", type=int, default=None)
    p.add_argument("--steps", type=int, default=None, help="training steps per variant (more extends trained models)")
    p.add_argument("--episodes", type=int, default=None, help="closed-loop episodes per planner")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--preset", default=None)
    p.set_defaults(func=_run_demo)


def _run_demo(args: argparse.Namespace) -> int:
    import dataclasses

    from gamead.demo import DemoConfig, run_demo

    given = {"family": args.family, "train_scenes": args.train_scenes, "val_scenes": args.val_scenes,
             "steps": args.steps, "closed_loop_episodes": args.episodes, "workers": args.workers,
             "preset": args.preset}  # fmt: skip
    cfg = dataclasses.replace(DemoConfig(), **{k: v for k, v in given.items() if v is not None})
    run_demo(args.out, cfg, retrain=args.retrain)
    return 0


def _add_closed_loop(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("closed-loop", help="drive a planner through seeded world episodes; Bench2Drive-style scores")
    p.add_argument(
        "--planner",
        required=True,
        help="CKPT (checkpoint .pt or exported .onnx, object or camera mode), expert, cv or idm",
    )
    p.add_argument("--family", required=True, help="world family: intersection, roundabout, merge, highway")
    p.add_argument("--episodes", type=int, default=100, help="episodes; seeds SEED, SEED+1, ...")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    p.add_argument("--out", required=True, help="directory for the episode JSONL (resumed) and the summary JSON")
    p.add_argument("--ego", choices=["exact", "pid"], default="exact", help="exact plan following or PID + bicycle")
    p.add_argument("--shard", default="0/1", help="i/n: run only episodes j with j %% n == i (0 <= i < n)")
    p.add_argument("--episode-keyframes", type=int, default=None, help="override the world's episode length")
    p.add_argument("--max-attempts", type=int, default=3, help="attempts per seed: a rerun retries failed episodes")
    p.add_argument("--restart", action="store_true",
                   help="OUT holds another run's episodes under this name: move them aside, start again")  # fmt: skip
    p.add_argument("--no-rescore", action="store_true",
                   help="a checkpoint drives its best-scoring mode without collision-aware rescoring")  # fmt: skip
    p.add_argument("--risk-select", type=float, default=None, metavar="W",
                   help="risk-aware mode choice weight (PlannerConfig.risk_select; default: as saved)")  # fmt: skip
    p.add_argument("--through", choices=["native", "bench2drive"], default="native",
                   help="bench2drive: the checkpoint drives as the Bench2Drive leaderboard agent, our world playing "
                   "CARLA (20 Hz sensors, VehicleControl through a bicycle; docs/bench2drive.md)")  # fmt: skip
    p.set_defaults(func=_run_closed_loop)


def _run_closed_loop(args: argparse.Namespace) -> int:
    import dataclasses

    from gamead.sim import closed_loop

    overrides = {} if args.episode_keyframes is None else {"episode_keyframes": args.episode_keyframes}
    hooks: dict = {}
    cfg = closed_loop.ClosedLoopConfig(
        planner=args.planner, family=args.family, out=args.out, episodes=args.episodes, seed=args.seed,
        ego=args.ego, shard=closed_loop.parse_shard(args.shard), world_overrides=overrides,
        max_attempts=args.max_attempts, rescore=not args.no_rescore, through=args.through,
        risk_select=args.risk_select,
    )  # fmt: skip
    if args.through == "bench2drive":
        from gamead.bench2drive import results
        from gamead.bench2drive.bridge import closed_loop_hooks

        if args.ego != "exact":
            raise ValueError("--through bench2drive: the agent's VehicleControl drives the bridge's bicycle (no --ego)")
        if args.risk_select is not None:
            raise ValueError("--through bench2drive: the agent drives the checkpoint as saved (no --risk-select)")
        folder = str(results.run_folder(cfg.episode_file))
        through_config, hooks["world_factory"], hooks["factory"] = closed_loop_hooks(args.planner, save_path=folder)
        cfg = dataclasses.replace(cfg, through_config=through_config)
    summary = closed_loop.run_closed_loop(cfg, restart=args.restart, **hooks)
    print(closed_loop.summaries_table([summary]))
    print(f"wrote {cfg.episode_file} and {cfg.summary_file}")
    if args.through == "bench2drive":  # the leaderboard's own files beside ours (docs/bench2drive.md)
        written = results.run_folder(cfg.episode_file) / results.RESULTS_JSON
        results.write_results(closed_loop.read_episodes(cfg.episode_file), written)
        print(f"wrote {written} (the leaderboard's results) and metric_info.json per route beside it")
    failed = closed_loop.failure_message(summary)
    if failed:
        raise EpisodesFailed(failed)
    return 0


def _add_bench2drive_scores(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench2drive-scores",
        help="Bench2Drive's DS, SR, efficiency, smoothness and abilities of leaderboard results files",
    )
    p.add_argument("folder", help="a folder of leaderboard results JSON files (a bridge run's OUT/b2d_<run>/)")
    p.add_argument("--metric-dir", default=None, help="where <save_name>/metric_info.json are (default: FOLDER)")
    p.add_argument("--json", dest="json_out", default=None, help="also write the scores here")
    p.set_defaults(func=_run_bench2drive_scores)  # fmt: skip


def _run_bench2drive_scores(args: argparse.Namespace) -> int:
    from gamead.bench2drive import results
    from gamead.io import write_json

    scores = results.scores(args.folder, args.metric_dir)
    print(results.format_scores(scores))
    if scores["smoothness"] is None:
        print("smoothness: no metric_info.json found for these routes")
    if args.json_out:
        write_json(scores, args.json_out)
        print(f"wrote {args.json_out}")
    return 0


def _add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="a trained checkpoint as one ONNX file that onnxruntime runs (docs/export.md)")
    p.add_argument("--ckpt", required=True, help="checkpoint.pt written by `gamead train` (object or camera mode)")
    p.add_argument("--out", required=True, help="the .onnx file to write")
    p.add_argument("--batch-size", type=int, default=1, help="the graph's batch size (closed loop and agent: 1)")
    p.add_argument("--max-agents", type=int, default=160,
                   help="object mode: agents per frame the graph takes (the world's city: up to 149)")  # fmt: skip
    p.add_argument("--max-map", type=int, default=48, help="object mode: map elements per frame the graph takes")
    p.add_argument("--no-rescore", dest="rescore", action="store_false",
                   help="the graph chooses the best-scoring mode without collision-aware rescoring")  # fmt: skip
    p.add_argument("--risk-select", type=float, default=None, metavar="W",
                   help="risk-aware mode choice weight in the graph (default: as saved)")  # fmt: skip
    p.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("W", "H"),
                   help="camera mode: the image size the graph takes (default: the checkpoint config's)")  # fmt: skip
    p.add_argument("--check-frames", type=int, default=6,
                   help="keyframes of a world episode on which onnxruntime must match PyTorch")  # fmt: skip
    p.set_defaults(func=_run_export)


def _run_export(args: argparse.Namespace) -> int:
    from pathlib import Path

    from gamead.export import ExportConfig, export_checkpoint

    if Path(args.out).suffix.lower() != ".onnx":
        raise ValueError(f"--out {args.out}: expected a file name ending in .onnx (the consumers tell files by it)")
    export = ExportConfig(
        batch_size=args.batch_size, max_agents=args.max_agents, max_map=args.max_map, rescore=args.rescore,
        risk_select=args.risk_select, check_frames=args.check_frames,
        image_size=None if args.image_size is None else tuple(args.image_size),
    )  # fmt: skip
    result = export_checkpoint(args.ckpt, args.out, export)
    print(f"wrote {args.out} ({result['bytes'] / 1e6:.1f} MB); onnxruntime against PyTorch over "
          f"{result['frames']} frames: " + ", ".join(f"max |diff| {k} {v:.1e}" for k, v in result.items()
                                                      if k not in ("frames", "bytes")))  # fmt: skip
    return 0


def _add_replay(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="side-by-side GIF of planners driving the same closed-loop episode seed")
    p.add_argument("--planner", action="append", required=True,
                   help="CKPT (checkpoint .pt), expert, cv or idm; repeat: one column each, left to right")  # fmt: skip
    p.add_argument("--name", action="append", default=None, help="column title, one per --planner (repeatable)")
    p.add_argument("--family", required=True, help="world family: intersection, roundabout, merge, highway")
    p.add_argument("--seed", type=int, default=0, help="the episode seed every planner drives")
    p.add_argument("--ego", choices=["exact", "pid"], default="pid", help="exact plan following or PID + bicycle")
    p.add_argument("--episode-keyframes", type=int, default=None, help="override the world's episode length")
    p.add_argument("--fps", type=int, default=4, help="GIF frames (keyframes) per second; 2 is real time")
    p.add_argument("--out", required=True, help="FILE.gif to write")
    p.set_defaults(func=_run_replay)


def _run_replay(args: argparse.Namespace) -> int:
    from gamead.sim.replay import replay

    overrides = {} if args.episode_keyframes is None else {"episode_keyframes": args.episode_keyframes}
    path = replay(args.planner, args.family, args.seed, args.out, ego=args.ego, names=args.name,
                  world_overrides=overrides, fps=args.fps, report=print)  # fmt: skip
    print(f"wrote {path}")
    return 0


def _add_study_common(p: argparse.ArgumentParser, d: Any, data: str, out: str, results: str, chunk: str) -> None:
    """The flags `gamead study` and `gamead camera-study` share (defaults from their config `d`)."""
    p.add_argument("--data", required=True, help=data)
    p.add_argument("--out", default=d.out, help=out)
    p.add_argument("--results", default=d.results, help=results)
    p.add_argument("--preset", default=d.preset)
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--chunk", type=int, default=d.chunk, help=chunk)
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--train-per-family", type=int, default=d.train_per_family)
    p.add_argument("--val-per-family", type=int, default=d.val_per_family)


def _stop_after(minutes: float | None) -> float | None:
    """--stop-after in seconds; a negative or non-finite value is refused (it would start nothing and say nothing)."""
    import math

    if minutes is None:
        return None
    if not math.isfinite(minutes) or minutes < 0:
        raise ValueError(f"--stop-after {minutes}: expected minutes >= 0 (0 starts no task)")
    return 60.0 * minutes


def _raise_failed(verb: str, report: dict) -> None:
    """A study that finished with failed tasks exits 3, naming the first three."""
    if report.get("failed"):
        raise EpisodesFailed(f"{verb}: {len(report['failed'])} task(s) failed: " + "; ".join(
            f"{k}: {v}" for k, v in list(report["failed"].items())[:3]))  # fmt: skip


def _add_study(sub: argparse._SubParsersAction) -> None:
    from gamead.study import VARIANTS, StudyConfig

    d = StudyConfig(data="")
    p = sub.add_parser("study", help="GameAD vs the baseline and each module off: paired open/closed loop (resumable)")
    _add_study_common(p, d, "record store of every family (gamead record --family all ...)",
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
    p.add_argument("--episode-keyframes", type=int, default=None, help="closed-loop episode length (default 40)")
    p.add_argument("--workers", type=int, default=d.workers)
    p.add_argument("--stop-after", type=float, default=None, help="minutes: start no new task after this")
    p.add_argument("--report-only", action="store_true", help="rewrite the report from what is on disk; run nothing")
    p.add_argument("--replays", type=int, default=0,
                   help="then replay N test episodes where only one of GameAD and the baseline collides")  # fmt: skip
    p.set_defaults(func=_run_study)


def _run_study(args: argparse.Namespace) -> int:
    import shlex

    from gamead import study

    stop = _stop_after(args.stop_after)
    cfg = study.StudyConfig(
        data=args.data, out=args.out, results=args.results, preset=args.preset, steps=args.steps, chunk=args.chunk,
        batch_size=args.batch_size, train_per_family=args.train_per_family, val_per_family=args.val_per_family,
        variants=tuple(dict.fromkeys(args.variants)), main_seeds=tuple(args.main_seeds),
        other_seeds=tuple(args.other_seeds), families=tuple(args.families) if args.families else None,
        test_seed=args.test_seed, main_episodes=args.main_episodes, other_episodes=args.other_episodes,
        norescore_episodes=args.norescore_episodes, val_seed=args.val_seed, val_episodes=args.val_episodes,
        episode_keyframes=args.episode_keyframes, workers=args.workers,
    )  # fmt: skip
    command = "gamead " + shlex.join(sys.argv[1:]) if sys.argv[1:2] == ["study"] else ""
    splits = study.split_scenes(cfg.data, cfg.train_per_family, cfg.val_per_family)
    families = list(cfg.families or study.store_families(splits["train"]))
    if args.report_only:
        study.check_study_models(cfg)
        study.check_split(cfg)
        study.write_report(cfg, families, command)
    else:
        _raise_failed("study", study.run_study(cfg, command, stop_after=stop))
    if args.replays > 0:
        study.make_replays(cfg, families, args.replays)
        study.write_report(cfg, families, command)
    print(f"wrote {cfg.results}/study.md and study.json")
    return 0


def _add_camera_study(sub: argparse._SubParsersAction) -> None:
    from gamead.study.camera import CAMERA_VARIANTS, CameraStudyConfig

    d = CameraStudyConfig(data="")
    p = sub.add_parser("camera-study", help="camera perception on the world's cameras, RTA off / on / bidirectional "
                       "(stage 1), then camera planning open and closed loop (stage 2; resumable)")  # fmt: skip
    _add_study_common(
        p,
        d,
        "record store with cameras (gamead record ... --cameras)",
        "run directory: models, curves, test metrics, timings",
        "writes RESULTS/camera_study.md, .json, _curves.png",
        "steps between validation passes",
    )
    p.add_argument("--variants", nargs="+", default=list(d.variants), choices=list(CAMERA_VARIANTS))
    p.add_argument("--seeds", type=int, nargs="+", default=list(d.seeds), help="training seeds")
    p.add_argument("--max-range", type=float, default=d.max_range, help="detection AP counts boxes within this (m)")
    p.add_argument("--eval-batch-size", type=int, default=d.eval_batch_size)
    p.add_argument(
        "--plan-steps",
        type=int,
        default=d.plan_steps,
        help="stage-2 steps of camera GameAD and its baseline, and of their object twins (0: no planning)",
    )
    p.add_argument("--family", default=d.family, help="closed-loop family of the planners")
    p.add_argument("--episodes", type=int, default=d.episodes, help="closed-loop episodes per planner and seed")
    p.add_argument("--episode-seed", type=int, default=d.episode_seed, help="first closed-loop episode seed")
    p.add_argument("--ego", default=d.ego, help="closed-loop ego model (exact or pid)")
    p.add_argument("--episode-keyframes", type=int, default=None, help="closed-loop episode length (default 40)")
    p.add_argument("--workers", type=int, default=d.workers)
    p.add_argument("--stop-after", type=float, default=None, help="minutes: start no new task after this")
    p.add_argument("--report-only", action="store_true", help="rewrite the report from what is on disk; run nothing")
    p.set_defaults(func=_run_camera_study)


def _run_camera_study(args: argparse.Namespace) -> int:
    import shlex

    from gamead.study import camera

    stop = _stop_after(args.stop_after)
    cfg = camera.CameraStudyConfig(
        data=args.data, out=args.out, results=args.results, preset=args.preset, steps=args.steps, chunk=args.chunk,
        batch_size=args.batch_size, train_per_family=args.train_per_family, val_per_family=args.val_per_family,
        variants=tuple(dict.fromkeys(args.variants)), seeds=tuple(args.seeds), max_range=args.max_range,
        eval_batch_size=args.eval_batch_size, workers=args.workers, plan_steps=args.plan_steps, family=args.family,
        episodes=args.episodes, episode_seed=args.episode_seed, ego=args.ego,
        episode_keyframes=args.episode_keyframes,
    )  # fmt: skip
    command = "gamead " + shlex.join(sys.argv[1:]) if sys.argv[1:2] == ["camera-study"] else ""
    camera.check_camera_store(cfg.data)
    camera.camera_variant_config(cfg, camera.REFERENCE, cfg.seeds[0])  # a non-camera preset fails before any work
    if args.report_only:
        camera.check_camera_models(cfg)
        camera.check_split(cfg)
        camera.write_camera_report(cfg, command)
    else:
        _raise_failed("camera-study", camera.run_camera_study(cfg, command, stop_after=stop))
    print(f"wrote {cfg.results}/camera_study.md and camera_study.json")
    return 0


# Verbs, in the order `gamead --help` lists them. New verbs: add `_add_<verb>` above and list it here.
_VERBS = [  # the order a newcomer uses them: the demo, the world's data, training, evaluation, studies, the rest
    _add_demo,
    _add_record,
    _add_train,
    _add_eval,
    _add_closed_loop,
    _add_replay,
    _add_study,
    _add_camera_study,
    _add_export,
    _add_anchors,
    _add_eval_planning,
    _add_convert_nuscenes,
    _add_make_nuscenes_fixture,
    _add_eval_nuscenes_detection,
    _add_convert_bench2drive,
    _add_make_bench2drive_fixture,
    _add_bench2drive_scores,
    # -- verbs end --
]

DESCRIPTION = (
    "gamead: GameAD end-to-end autonomous driving (sparse camera perception, motion prediction and risk-prioritized "
    "game planning) in pure PyTorch. Start with `gamead demo`; every verb has --help."
)


def build_parser() -> argparse.ArgumentParser:
    from gamead import __version__

    parser = argparse.ArgumentParser(prog="gamead", description=DESCRIPTION)
    parser.add_argument("--version", action="version", version=f"gamead {__version__}")
    sub = parser.add_subparsers(dest="verb", required=True, metavar="VERB")
    for add in _VERBS:
        add(sub)
    return parser


# --- the error boundary -------------------------------------------------------------------------------------------

# Output arguments per verb: (attribute, flag as the user typed it). Directories must not be files, files not folders.
_OUTPUT_DIRS: dict[str, tuple[tuple[str, str], ...]] = {
    "train": (("out", "--out"),), "eval": (("out", "--out"),), "record": (("out", "--out"),),
    "demo": (("out", "--out"),), "closed-loop": (("out", "--out"),), "convert-nuscenes": (("out", "--out"),),
    "eval-nuscenes-detection": (("out", "--out"),), "make-nuscenes-fixture": (("out", "OUT"),),
    "convert-bench2drive": (("out", "--out"),), "make-bench2drive-fixture": (("out", "--out"),),
    "study": (("out", "--out"), ("results", "--results")), "camera-study": (("out", "--out"), ("results", "--results")),
}  # fmt: skip
_OUTPUT_FILES: dict[str, tuple[tuple[str, str], ...]] = {
    "eval-planning": (("json_out", "--json"),), "anchors": (("out", "--out"),), "export": (("out", "--out"),),
    "bench2drive-scores": (("json_out", "--json"),), "replay": (("out", "--out"),),
}  # fmt: skip

# What an interrupted verb leaves behind, and how to go on (Ctrl-C or SIGTERM).
_KEPT = {
    "train": "the last checkpoint in {out} is kept; rerun with --resume to continue from it",
    "record": "finished scenes in {out} are kept; rerun the same command to record the rest",
    "convert-nuscenes": "converted scenes in {out} are kept; rerun the same command to convert the rest",
    "convert-bench2drive": "converted clips in {out} are kept; rerun the same command to convert the rest",
    "closed-loop": "finished episodes in {out} are kept; rerun the same command to run the rest",
    "demo": "finished stages in {out} are kept; rerun the same command to go on",
    "study": "finished models, evaluations and episodes in {out} are kept; rerun the same command to go on",
    "camera-study": "finished training chunks and evaluations in {out} are kept; rerun the same command to go on",
}
_NOTHING_KEPT = "no output was written (outputs are written atomically, at the end); rerun the same command"


def _check_outputs(args: argparse.Namespace) -> None:
    """An output directory that is a file, an output file that is a directory, or an output whose folder is a file,
    is an error before any work, naming the flag."""
    from pathlib import Path

    wanted = [(a, f, "dir") for a, f in _OUTPUT_DIRS.get(args.verb, ())]
    wanted += [(a, f, "file") for a, f in _OUTPUT_FILES.get(args.verb, ())]
    for attr, flag, kind in wanted:
        value = getattr(args, attr, None)
        if not value:
            continue
        path = Path(value)
        if kind == "dir" and path.exists() and not path.is_dir():
            raise ValueError(f"{flag} {value}: expected a directory (or a new path), found a file")
        if kind == "file" and path.is_dir():
            raise ValueError(f"{flag} {value}: expected a file path, found a directory")
        blocking = next((p for p in path.parents if p.exists() and not p.is_dir()), None)
        if blocking is not None:
            raise ValueError(f"{flag} {value}: its folder {blocking} is a file")


def _describe(err: BaseException) -> str:
    """One line for an expected failure; OSErrors carry their file name, others their own message."""
    if isinstance(err, OSError) and err.filename is not None:
        return f"{err.filename}: {err.strerror or err}"
    if isinstance(err, EOFError | zipfile.BadZipFile):
        return f"a file ended early or is not a valid archive ({type(err).__name__}: {err})"
    return str(err)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one verb. Expected failures print `gamead VERB: error: MESSAGE` (exit 2; 3 when closed-loop episodes
    failed); Ctrl-C prints what was kept and how to resume (exit 130), and so does SIGTERM (exit 143). Anything else
    is a bug: it keeps its traceback.
    """
    from gamead.workers import sigterm_as_interrupt

    args = build_parser().parse_args(argv)
    try:
        with sigterm_as_interrupt():
            _check_outputs(args)
            return int(args.func(args) or 0)
    except KeyboardInterrupt as err:
        kept = _KEPT.get(args.verb, _NOTHING_KEPT).format(out=getattr(args, "out", "OUT"))
        cause = "terminated (SIGTERM)" if isinstance(err, Terminated) else "interrupted"
        print(f"\ngamead {args.verb}: {cause}; {kept}", file=sys.stderr)
        return 128 + (err.signum if isinstance(err, Terminated) else signal.SIGINT)
    except GameadError as err:
        print(f"gamead {args.verb}: error: {err}", file=sys.stderr)
        return err.exit_code
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        print(f"gamead {args.verb}: error: {_describe(err)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
