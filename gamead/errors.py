"""The expected failures that the CLI reports in one line instead of a traceback.

Library code raises `ValueError` (or `FileNotFoundError`, `FileExistsError`) for bad input, with a message that starts
with the file, flag or field it is about and says what was expected. The classes here are for the few failures that
are neither: a run that another process holds, and a run that finished with failed episodes. `gamead.cli.main` turns
each into `gamead VERB: error: MESSAGE` and the exit code the class names.
"""

from __future__ import annotations


class GameadError(Exception):
    """An expected failure with its own exit code (2 = the input or the situation is wrong)."""

    exit_code = 2


class RunLocked(GameadError):
    """Another process holds the lock of the run (its output file) this process was asked to write."""


class RunMismatch(GameadError):
    """An output directory holds results of a different computation than the one asked for."""


class EpisodesFailed(GameadError):
    """A closed-loop run finished, but some episodes failed (they are recorded and score 0); exit code 3."""

    exit_code = 3


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived (inside `gamead.workers.sigterm_as_interrupt`). A KeyboardInterrupt, so that a killed job ends
    the way Ctrl-C ends it (what was kept is kept and named), with the exit status 128 + `signum`."""

    signum = 15
