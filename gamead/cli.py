"""`gamead <verb>`: thin argument parsing that calls library functions.

Each verb is a pair: `_add_<verb>(subparsers)` builds its parser and sets `func` to a `_run_<verb>(args) -> int`.
Heavy imports happen inside the run functions so that `gamead --help` stays fast.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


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
    from gamead.metrics import planning

    params = planning.PlanningMetricParams()
    overrides = {"tau": args.tau, "sigma": args.sigma, "eps": args.eps, "ttc_max": args.ttc_max}
    params = planning.PlanningMetricParams(
        **{**params.__dict__, **{k: v for k, v in overrides.items() if v is not None}}
    )
    inputs = planning.load_results(args.results)
    result = planning.evaluate_planning(inputs, convention=args.convention, params=params)
    print(planning.format_table(result))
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
    p.set_defaults(func=_run_convert_nuscenes)


def _run_convert_nuscenes(args: argparse.Namespace) -> int:
    from gamead.data import nuscenes

    config = nuscenes.ConvertConfig(
        image_size=None if args.no_cameras else tuple(args.image_size), workers=args.workers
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
    from gamead.data import nuscenes_fixture

    info = nuscenes_fixture.make_nuscenes_fixture(args.out, nuscenes_fixture.FixtureConfig(version=args.version))
    print(f"wrote {len(info.scenes)} scenes ({', '.join(info.scenes)}) at {info.location} into {info.root}")
    return 0


# Verbs, in the order `gamead --help` lists them. New verbs: add `_add_<verb>` above and list it here.
_VERBS = [
    _add_eval_planning,
    _add_anchors,
    _add_convert_nuscenes,
    _add_make_nuscenes_fixture,
    # -- verbs end --
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gamead", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="verb", required=True, metavar="VERB")
    for add in _VERBS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (FileNotFoundError, ValueError) as err:
        print(f"gamead {args.verb}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
