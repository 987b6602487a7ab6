"""`gamead <verb>`: the command line. Every verb is one `Verb` record (gamead/cli/verb.py) in VERBS; `main` is the
one error boundary: expected failures become one line and an exit code, interruptions say what was kept."""

from __future__ import annotations

import argparse
import signal
import sys
import zipfile
from collections.abc import Sequence

from gamead.cli.data_verbs import (
    ANCHORS,
    CONVERT_BENCH2DRIVE,
    CONVERT_NUSCENES,
    MAKE_BENCH2DRIVE_FIXTURE,
    MAKE_NUSCENES_FIXTURE,
    RECORD,
)
from gamead.cli.drive_verbs import BENCH2DRIVE_SCORES, CLOSED_LOOP, REPLAY
from gamead.cli.model_verbs import DEMO, EVAL, EVAL_NUSCENES_DETECTION, EVAL_PLANNING, EXPORT, TRAIN
from gamead.cli.study_verbs import CAMERA_STUDY, STUDY
from gamead.cli.verb import Verb, config_from_args
from gamead.errors import GameadError, Terminated

VERBS: tuple[Verb, ...] = (  # the order a newcomer uses them: the demo, the world's data, training, evaluation, ...
    DEMO, RECORD, TRAIN, EVAL, CLOSED_LOOP, REPLAY, STUDY, CAMERA_STUDY, EXPORT, ANCHORS, EVAL_PLANNING,
    CONVERT_NUSCENES, MAKE_NUSCENES_FIXTURE, EVAL_NUSCENES_DETECTION, CONVERT_BENCH2DRIVE, MAKE_BENCH2DRIVE_FIXTURE,
    BENCH2DRIVE_SCORES,
)  # fmt: skip
"""Every verb, in the order `gamead --help` lists them."""

DESCRIPTION = (
    "gamead: GameAD end-to-end autonomous driving (sparse camera perception, motion prediction and risk-prioritized "
    "game planning) in pure PyTorch. Start with `gamead demo`; every verb has --help."
)

__all__ = ["DESCRIPTION", "VERBS", "Verb", "build_parser", "config_from_args", "main"]


def build_parser() -> argparse.ArgumentParser:
    from gamead import __version__

    parser = argparse.ArgumentParser(prog="gamead", description=DESCRIPTION)
    parser.add_argument("--version", action="version", version=f"gamead {__version__}")
    sub = parser.add_subparsers(dest="verb", required=True, metavar="VERB")
    for verb in VERBS:
        p = sub.add_parser(verb.name, help=verb.help)
        verb.arguments(p)
        p.set_defaults(verb_record=verb)
    return parser


def _check_outputs(args: argparse.Namespace, verb: Verb) -> None:
    """An output directory that is a file, an output file that is a directory, or an output whose folder is a file,
    is an error before any work, naming the flag."""
    from pathlib import Path

    wanted = [(a, f, "dir") for a, f in verb.output_dirs] + [(a, f, "file") for a, f in verb.output_files]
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
    verb: Verb = args.verb_record
    try:
        with sigterm_as_interrupt():
            _check_outputs(args, verb)
            return int(verb.run(args) or 0)
    except KeyboardInterrupt as err:
        kept = verb.kept.format(out=getattr(args, "out", "OUT"))
        cause = "terminated (SIGTERM)" if isinstance(err, Terminated) else "interrupted"
        print(f"\ngamead {verb.name}: {cause}; {kept}", file=sys.stderr)
        return 128 + (err.signum if isinstance(err, Terminated) else signal.SIGINT)
    except GameadError as err:
        print(f"gamead {verb.name}: error: {err}", file=sys.stderr)
        return err.exit_code
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        print(f"gamead {verb.name}: error: {_describe(err)}", file=sys.stderr)
        return 2
