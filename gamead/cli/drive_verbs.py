"""The verbs that drive: the closed loop (native or through the Bench2Drive agent), replays, and the leaderboard's
scores of a run's result files."""

from __future__ import annotations

import argparse

from gamead.cli.verb import OUT_DIR, Verb, config_from_args, world_overrides
from gamead.errors import EpisodesFailed

FAMILIES_HELP = "world family: intersection, roundabout, merge, highway or city"


def _closed_loop_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--planner", required=True,
                   help="CKPT (checkpoint .pt or exported .onnx, object or camera mode), expert, cv or "
                        "idm")  # fmt: skip
    p.add_argument("--family", required=True, help=FAMILIES_HELP)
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
    p.add_argument("--rescore-confidence", type=float, default=None, metavar="T",
                   help="rescoring counts agents with confidence >= T (PlannerConfig.rescore_confidence; default: "
                   "as saved)")  # fmt: skip
    p.add_argument("--through", choices=["native", "bench2drive"], default="native",
                   help="bench2drive: the checkpoint drives as the Bench2Drive leaderboard agent, our world playing "
                   "CARLA (20 Hz sensors, VehicleControl through a bicycle; docs/bench2drive.md)")  # fmt: skip


def _closed_loop(args: argparse.Namespace) -> int:
    import dataclasses

    from gamead.sim import closed_loop

    hooks: dict = {}
    cfg = config_from_args(closed_loop.ClosedLoopConfig, args, shard=closed_loop.parse_shard(args.shard),
                           world_overrides=world_overrides(args), rescore=not args.no_rescore)  # fmt: skip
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


CLOSED_LOOP = Verb(
    "closed-loop", "drive a planner through seeded world episodes; Bench2Drive-style scores", _closed_loop_arguments,
    _closed_loop, output_dirs=OUT_DIR,
    kept="finished episodes in {out} are kept; rerun the same command to run the rest",
)  # fmt: skip


def _replay_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--planner", action="append", required=True,
                   help="CKPT (checkpoint .pt), expert, cv or idm; repeat: one column each, left to right")  # fmt: skip
    p.add_argument("--name", action="append", default=None, help="column title, one per --planner (repeatable)")
    p.add_argument("--family", required=True, help=FAMILIES_HELP)
    p.add_argument("--seed", type=int, default=0, help="the episode seed every planner drives")
    p.add_argument("--ego", choices=["exact", "pid"], default="pid", help="exact plan following or PID + bicycle")
    p.add_argument("--episode-keyframes", type=int, default=None, help="override the world's episode length")
    p.add_argument("--fps", type=int, default=4, help="GIF frames (keyframes) per second; 2 is real time")
    p.add_argument("--out", required=True, help="FILE.gif to write")


def _replay(args: argparse.Namespace) -> int:
    from gamead.sim.replay import replay

    path = replay(args.planner, args.family, args.seed, args.out, ego=args.ego, names=args.name,
                  world_overrides=world_overrides(args), fps=args.fps, report=print)  # fmt: skip
    print(f"wrote {path}")
    return 0


REPLAY = Verb("replay", "side-by-side GIF of planners driving the same closed-loop episode seed", _replay_arguments,
              _replay, output_files=OUT_DIR)  # fmt: skip


def _scores_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("folder", help="a folder of leaderboard results JSON files (a bridge run's OUT/b2d_<run>/)")
    p.add_argument("--metric-dir", default=None, help="where <save_name>/metric_info.json are (default: FOLDER)")
    p.add_argument("--json", dest="json_out", default=None, help="also write the scores here")


def _scores(args: argparse.Namespace) -> int:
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


BENCH2DRIVE_SCORES = Verb(
    "bench2drive-scores", "Bench2Drive's DS, SR, efficiency, smoothness and abilities of leaderboard results files",
    _scores_arguments, _scores, output_files=(("json_out", "--json"),),
)  # fmt: skip
