"""The verbs that train, evaluate and export models: demo, train, eval, eval-planning, eval-nuscenes-detection,
export."""

from __future__ import annotations

import argparse
from typing import cast

from gamead.cli.verb import OUT_DIR, Verb, check_nuscenes_root, config_from_args, read_scene_list


def _demo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="runs/demo", help="output folder (data, runs, report); re-runs resume")
    p.add_argument("--retrain", action="store_true", help="discard the trained models and train again (keeps data)")
    p.add_argument("--family", default="intersection")
    p.add_argument("--train-scenes", type=int, default=None)
    p.add_argument("--val-scenes", type=int, default=None)
    p.add_argument("--steps", type=int, default=None, help="training steps per variant (more extends trained models)")
    p.add_argument("--episodes", type=int, default=None, help="closed-loop episodes per planner")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--preset", default=None)


def _demo(args: argparse.Namespace) -> int:
    from gamead.demo import DemoConfig, run_demo

    episodes = {} if args.episodes is None else {"closed_loop_episodes": args.episodes}
    cfg = config_from_args(DemoConfig, args, **episodes)
    run_demo(args.out, cfg, retrain=args.retrain)
    return 0


DEMO = Verb(
    "demo", "the main job: record, train GameAD and the baseline, evaluate open/closed loop", _demo_arguments, _demo,
    output_dirs=OUT_DIR, kept="finished stages in {out} are kept; rerun the same command to go on",
)  # fmt: skip


def _train_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None,
                   help="preset name or config .json (default tiny-object; with --resume: the "
                        "checkpoint's)")  # fmt: skip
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


def _train(args: argparse.Namespace) -> int:
    from gamead.config import get_config
    from gamead.train import train

    cfg = get_config(args.config or "tiny-object")
    modules = cfg.modules.baseline() if args.baseline else cfg.modules
    cfg = cfg.replace(modules=modules, **{f"modules__{m}": None for m in args.off})
    if args.stage is not None:
        from gamead.perception.sparse_perception import with_stage

        cfg = with_stage(cfg, args.stage)
    given = bool(args.config or args.baseline or args.off or args.stage)
    result = train(cfg, args.data, args.out, resume=args.resume, overwrite=args.overwrite,
                   scenes=read_scene_list(args.scenes), init=args.init, steps=args.steps, batch_size=args.batch_size,
                   seed=args.seed, config_given=given)  # fmt: skip
    last = result.losses[-1] if result.losses else {}
    print(f"trained to step {result.step}; last loss {last.get('total', float('nan')):.4f}; {result.checkpoint}")
    return 0


TRAIN = Verb("train", "train GameAD (or the baseline), object or camera mode, on a record store", _train_arguments,
             _train, output_dirs=OUT_DIR,
             kept="the last checkpoint in {out} is kept; rerun with --resume to continue from it")  # fmt: skip


def _eval_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ckpt", required=True, help="checkpoint.pt of `gamead train` or a `gamead export` .onnx")
    p.add_argument("--data", required=True, help="record store directory")
    p.add_argument("--out", required=True, help="directory for planning.npz and metrics.json")
    p.add_argument("--scenes", default=None, help="a text file of scene ids to evaluate (default: every scene)")
    p.add_argument("--nuscenes", nargs=3, default=None, metavar=("DATAROOT", "VERSION", "SPLIT"),
                   help="camera checkpoint on converted nuScenes: also detection (devkit)")  # fmt: skip
    p.add_argument("--convention", choices=["cumulative", "at-step"], default="cumulative")
    p.add_argument("--batch-size", type=int, default=8, help="scenes walked in parallel (an .onnx file: its own)")
    p.add_argument("--no-rescore", dest="rescore", action="store_false",
                   help="switch the planner's collision-aware rescoring off (report both)")  # fmt: skip
    p.add_argument("--risk-select", type=float, default=None, metavar="W",
                   help="risk-aware mode choice weight (PlannerConfig.risk_select; default: as saved)")  # fmt: skip


def _eval(args: argparse.Namespace) -> int:
    from pathlib import Path

    from gamead.evaluate import evaluate
    from gamead.metrics.planning import format_table

    if args.nuscenes:
        check_nuscenes_root(args.nuscenes[0], args.nuscenes[1])
    result = evaluate(
        args.ckpt, args.data, args.out, read_scene_list(args.scenes), args.convention, args.batch_size,
        nuscenes=args.nuscenes, rescore=args.rescore, risk_select=args.risk_select,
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


EVAL = Verb("eval", "open-loop planning evaluation of a checkpoint on a record store", _eval_arguments, _eval,
            output_dirs=OUT_DIR)  # fmt: skip


def _eval_planning_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("results", help="RESULTS.npz with pred, gt, gt_mask, boxes, box_mask, box_vel (docs/metrics.md)")
    p.add_argument("--convention", choices=["cumulative", "at-step"], default="cumulative")
    p.add_argument("--tau", type=float, default=None, help="PRE TTC decay in s (default 2.0)")
    p.add_argument("--sigma", type=float, default=None, help="PRE distance decay in m (default 5.0)")
    p.add_argument("--eps", type=float, default=None, help="TTC epsilon (default 1e-3)")
    p.add_argument("--ttc-max", type=float, default=None, help="TTC cap in s (default 8.0)")
    p.add_argument("--json", dest="json_out", default=None, help="write the metrics JSON here (atomically)")


def _eval_planning(args: argparse.Namespace) -> int:
    import math
    import sys

    from gamead.metrics import planning

    flags = {"tau": "--tau", "sigma": "--sigma", "eps": "--eps", "ttc_max": "--ttc-max"}
    for name, flag in flags.items():
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ValueError(f"{flag}: expected a finite number > 0, got {value}")
    params = config_from_args(planning.PlanningMetricParams, args)
    result = planning.evaluate_planning(planning.load_results(args.results), convention=args.convention, params=params)
    print(planning.format_table(result))
    for warning in cast(list, result["warnings"]):
        print(f"gamead eval-planning: warning: {warning}", file=sys.stderr)
    if args.json_out:
        planning.write_json(result, args.json_out)
        print(f"wrote {args.json_out}")
    return 0


EVAL_PLANNING = Verb("eval-planning", "open-loop planning metrics (L2, collision, PRE, TPC) of a results .npz",
                     _eval_planning_arguments, _eval_planning, output_files=(("json_out", "--json"),))  # fmt: skip


def _eval_nuscenes_detection_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("results", help="results JSON written by gamead.metrics.detection.write_results")
    p.add_argument("--dataroot", required=True)
    p.add_argument("--version", default="v1.0-trainval")
    p.add_argument("--split", default="val", help="predefined split or a name in <version>/splits.json")
    p.add_argument("--out", required=True, help="directory for the devkit's metrics files")
    p.add_argument("--tracking", action="store_true", help="run TrackingEval instead (needs motmetrics)")


def _eval_nuscenes_detection(args: argparse.Namespace) -> int:
    from gamead.metrics import detection

    check_nuscenes_root(args.dataroot, args.version)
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


EVAL_NUSCENES_DETECTION = Verb(
    "eval-nuscenes-detection", "nuscenes-devkit detection (or tracking) eval of a results JSON",
    _eval_nuscenes_detection_arguments, _eval_nuscenes_detection, output_dirs=OUT_DIR,
)  # fmt: skip


def _export_arguments(p: argparse.ArgumentParser) -> None:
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


def _export(args: argparse.Namespace) -> int:
    from pathlib import Path

    from gamead.export import ExportConfig, export_checkpoint

    if Path(args.out).suffix.lower() != ".onnx":
        raise ValueError(f"--out {args.out}: expected a file name ending in .onnx (the consumers tell files by it)")
    result = export_checkpoint(args.ckpt, args.out, config_from_args(ExportConfig, args))
    print(f"wrote {args.out} ({result['bytes'] / 1e6:.1f} MB); onnxruntime against PyTorch over "
          f"{result['frames']} frames: " + ", ".join(f"max |diff| {k} {v:.1e}" for k, v in result.items()
                                                      if k not in ("frames", "bytes")))  # fmt: skip
    return 0


EXPORT = Verb("export", "a trained checkpoint as one ONNX file that onnxruntime runs (docs/export.md)",
              _export_arguments, _export, output_files=OUT_DIR)  # fmt: skip
