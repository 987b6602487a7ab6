"""The verbs that make data: world recordings, anchors, the nuScenes and Bench2Drive converters and their fixtures."""

from __future__ import annotations

import argparse

from gamead.cli.verb import OUT_DIR, Verb, check_nuscenes_root, config_from_args, world_overrides


def _record_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--family", required=True, help="intersection, roundabout, merge, highway, city or all")
    p.add_argument("--scenes", type=int, required=True, help="scenes per family")
    p.add_argument("--out", required=True, help="dataset root directory")
    p.add_argument("--cameras", action="store_true", help="render the 6-camera nuScenes rig into every frame")
    p.add_argument("--resolution", type=int, nargs=2, default=[352, 128], metavar=("W", "H"))
    p.add_argument("--no-depth", action="store_true", help="with --cameras: store no depth maps (stored by default)")
    p.add_argument("--workers", type=int, default=1, help="processes recording scenes in parallel")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--keyframes", type=int, default=None, help="episode length in keyframes (default 40 = 20 s)")


def _record(args: argparse.Namespace) -> int:
    from gamead.data import record
    from gamead.world import expert

    result = record.record_dataset(
        args.family, args.scenes, args.out, cameras=args.cameras, workers=args.workers, seed=args.seed,
        resolution=tuple(args.resolution), world_overrides=world_overrides(args), depth=not args.no_depth,
    )  # fmt: skip
    print(f"recorded {len(result['recorded'])} scenes, {len(result['skipped'])} already complete, in {args.out}")
    print(expert.format_stats(result["stats"]))
    return 0


RECORD = Verb(
    "record", "record expert-driven highway-env episodes into a dataset (resumable)", _record_arguments, _record,
    output_dirs=OUT_DIR, kept="finished scenes in {out} are kept; rerun the same command to record the rest",
)  # fmt: skip


def _anchors_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="store directory (with dataset.json and scene directories)")
    p.add_argument("--out", default=None, help="anchors .npz to write (default DATA/anchors.npz)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-frames", type=int, default=None, help="use this many frames spread over the dataset")


def _anchors(args: argparse.Namespace) -> int:
    from pathlib import Path

    from gamead.data import anchors

    out = Path(args.out) if args.out else Path(args.data) / "anchors.npz"
    result = anchors.compute_anchors(args.data, seed=args.seed, max_frames=args.max_frames)
    anchors.save_anchors(result, out)
    for name in ("detection", "map", "motion", "planning"):
        print(f"{name:9s} {tuple(getattr(result, name).shape)}")
    print(f"wrote {out}")
    return 0


ANCHORS = Verb("anchors", "k-means detection, map, motion and planning anchors of a record store",
               _anchors_arguments, _anchors, output_files=OUT_DIR)  # fmt: skip


def _convert_nuscenes_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataroot", required=True, help="nuScenes root (holds v1.0-*/, samples/, maps/, can_bus/)")
    p.add_argument("--version", default="v1.0-trainval", help="table folder, e.g. v1.0-trainval or v1.0-mini")
    p.add_argument("--out", required=True, help="record store directory (resumable: finished scenes are skipped)")
    p.add_argument("--split", default=None, help="only this split (train, val, mini_val, or a splits.json name)")
    p.add_argument("--workers", type=int, default=1, help="scene-level worker processes")
    p.add_argument("--image-size", type=int, nargs=2, default=[352, 128], metavar=("W", "H"))
    p.add_argument("--no-cameras", action="store_true", help="store no images (object-mode records)")
    p.add_argument("--no-lidar-depth", action="store_true",
                   help="with cameras: store no LiDAR depth maps (stored by default, for the dense depth "
                        "branch)")  # fmt: skip


def _convert_nuscenes(args: argparse.Namespace) -> int:
    from gamead.data import nuscenes

    check_nuscenes_root(args.dataroot, args.version)
    config = config_from_args(nuscenes.ConvertConfig, args, lidar_depth=not args.no_lidar_depth,
                              image_size=None if args.no_cameras else tuple(args.image_size))  # fmt: skip
    done = nuscenes.convert_nuscenes(args.dataroot, args.version, args.out, config, split=args.split)
    print(f"converted {len(done)} scenes into {args.out}")
    return 0


CONVERT_NUSCENES = Verb(
    "convert-nuscenes", "convert nuScenes (nuscenes-devkit) into the record store", _convert_nuscenes_arguments,
    _convert_nuscenes, output_dirs=OUT_DIR,
    kept="converted scenes in {out} are kept; rerun the same command to convert the rest",
)  # fmt: skip


def _nuscenes_fixture_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", help="directory to write (becomes a nuScenes dataroot)")
    p.add_argument("--version", default="v1.0-mini")


def _nuscenes_fixture(args: argparse.Namespace) -> int:
    from gamead.testing import nuscenes_fixture

    info = nuscenes_fixture.make_nuscenes_fixture(args.out, nuscenes_fixture.FixtureConfig(version=args.version))
    print(f"wrote {len(info.scenes)} scenes ({', '.join(info.scenes)}) at {info.location} into {info.root}")
    return 0


MAKE_NUSCENES_FIXTURE = Verb("make-nuscenes-fixture", "generate a small dataset in the nuScenes format (for tests)",
                             _nuscenes_fixture_arguments, _nuscenes_fixture, output_dirs=(("out", "OUT"),))  # fmt: skip


def _convert_bench2drive_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataroot", required=True, help="folder holding <clip>/anno/, <clip>/camera/ and maps/")
    p.add_argument("--out", required=True, help="record store directory (resumable: finished clips are skipped)")
    p.add_argument("--workers", type=int, default=1, help="clip-level worker processes")
    p.add_argument("--clips", default=None, help="text file naming the clips to convert, one per line (default: all)")
    p.add_argument("--image-size", type=int, nargs=2, default=[352, 128], metavar=("W", "H"))
    p.add_argument("--no-cameras", action="store_true", help="store no images (object-mode records)")
    p.add_argument("--command", choices=["route", "future"], default="route",
                   help="route: the annotated CARLA command (default); future: from the GT ego future, as for "
                        "nuScenes")  # fmt: skip


def _convert_bench2drive(args: argparse.Namespace) -> int:
    from gamead.data import bench2drive, bench2drive_clips

    if args.workers < 1:
        raise ValueError(f"--workers: expected >= 1, got {args.workers}")
    clips = bench2drive_clips.find_clips(args.dataroot)
    names = bench2drive_clips.read_clip_list(args.clips, clips) if args.clips else None
    config = config_from_args(bench2drive.ConvertConfig, args,
                              image_size=None if args.no_cameras else tuple(args.image_size))  # fmt: skip
    result = bench2drive.convert_bench2drive(args.dataroot, args.out, config, clips=names)
    scenes = sum(len(ids) for ids in result.converted.values())
    print(f"converted {len(result.converted)} clips ({scenes} scenes) into {args.out}; {len(result.skipped)} skipped")
    if result.failed:
        raise bench2drive.ClipsFailed(result.summary())
    return 0


CONVERT_BENCH2DRIVE = Verb(
    "convert-bench2drive", "convert Bench2Drive clips into the record store", _convert_bench2drive_arguments,
    _convert_bench2drive, output_dirs=OUT_DIR,
    kept="converted clips in {out} are kept; rerun the same command to convert the rest",
)  # fmt: skip


def _bench2drive_fixture_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="directory to write (becomes a Bench2Drive dataroot)")
    p.add_argument("--no-faults", action="store_true", help="leave out the missing-frame and corrupt-annotation clips")


def _bench2drive_fixture(args: argparse.Namespace) -> int:
    from gamead.testing import bench2drive_fixture

    faults = not args.no_faults
    config = bench2drive_fixture.FixtureConfig(missing_frame=faults, corrupt=faults)
    info = bench2drive_fixture.make_bench2drive_fixture(args.out, config)
    print(f"wrote {len(info.clips)} clips ({', '.join(info.clips)}) into {info.root}")
    return 0


MAKE_BENCH2DRIVE_FIXTURE = Verb("make-bench2drive-fixture", "generate a small Bench2Drive-layout dataset (tests)",
                                _bench2drive_fixture_arguments, _bench2drive_fixture, output_dirs=OUT_DIR)  # fmt: skip
