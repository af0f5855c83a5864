"""The exit codes of every command-line tool of the project (``recognizer ...``, ``harsim ...``,
``python -m recognizer.results``, ``python -m harsim.studies.fall_fit``), defined here once.

* `EXIT_OK` (0): success.
* `EXIT_FAILED` (1): the run itself failed: a job or worker failed, some outputs could not be
  produced (``harsim generate`` with failed jobs, every job failed, a render that failed, a
  ``--check`` that found a difference, output cut by a closed pipe).
* `EXIT_BAD_INPUT` (2): bad input, found before or while reading it: a bad argument value, a bad
  or missing input file, a refused output path. argparse exits 2 for a bad argument as well.
* `EXIT_INTERRUPTED` (130, 128 + SIGINT): stopped by Ctrl-C (what is finished is kept).

A tool prints one line ``<prog>: error: <message>`` on stderr before exiting 1 or 2
(`bad_input`, `run_failed`).
"""

from __future__ import annotations

import sys

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130

__all__ = ["EXIT_OK", "EXIT_FAILED", "EXIT_BAD_INPUT", "EXIT_INTERRUPTED", "bad_input", "run_failed"]


def bad_input(prog: str, message: object) -> int:
    """Print ``<prog>: error: <message>`` on stderr; returns `EXIT_BAD_INPUT`."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


def run_failed(prog: str, message: object) -> int:
    """Print ``<prog>: error: <message>`` on stderr; returns `EXIT_FAILED`."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    return EXIT_FAILED
