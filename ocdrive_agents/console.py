"""What the command-line tools say while they work: one ``logging`` tree and ``-q`` / ``-v``.

Every command (``collect``, ``train``, ``offline``, ``rollout``, ``report``, ``dagger``,
``export``, ``export_policy``, ``experiments.paper``) takes

* ``-q`` / ``--quiet``: warnings only, and no progress bars;
* ``-v`` / ``--verbose``: also the details (``DEBUG``: per-shard, per-rollout, per-step lines);

and says its plan and progress through the ``ocdrive`` logger on stderr (``INFO`` by default).
What a command *produces* (its tables, the final "wrote ..." line) goes to stdout, whatever the
level, so scripts can read it; one-line errors are printed by :func:`ocdrive_agents.cli.run_main`.
Library callers get no output unless they configure logging themselves (the logger has a
``NullHandler``), as usual for a library.
"""

from __future__ import annotations

import argparse
import logging
import sys

LOGGER = "ocdrive"
"""The root of the package's loggers (``ocdrive.collect``, ``ocdrive.train``, ...)."""

logging.getLogger(LOGGER).addHandler(logging.NullHandler())


class _Handler(logging.Handler):
    """The command-line handler: plain messages (``warning:`` before warnings) to the
    ``sys.stderr`` of the moment (so redirected streams and pytest's capture see them), through
    ``tqdm.write`` so that a progress bar on the screen is cleared and drawn again below them."""

    def __init__(self) -> None:
        super().__init__()
        self.setFormatter(_Format())

    def emit(self, record: logging.LogRecord) -> None:
        try:
            from tqdm import tqdm

            tqdm.write(self.format(record), file=sys.stderr)
        except Exception:  # noqa: BLE001  (logging must never raise)
            self.handleError(record)


class _Format(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        msg = record.getMessage()
        if record.levelno >= logging.WARNING and not msg.startswith(("warning:", "error:")):
            msg = f"{record.levelname.lower()}: {msg}"
        return msg


def add_verbosity(parser: argparse.ArgumentParser, quiet_help: str = "warnings only, no progress bars") -> None:
    """Add ``-q/--quiet`` and ``-v/--verbose`` to ``parser``."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument("-q", "--quiet", action="store_true", help=quiet_help)
    group.add_argument("-v", "--verbose", action="count", default=0, help="say more (details of each step)")


def configure(args: argparse.Namespace | None = None, *, quiet: bool = False, verbose: int = 0) -> logging.Logger:
    """Send the ``ocdrive`` loggers to stderr at the level ``args`` (or ``quiet``/``verbose``)
    asks for; returns the root ``ocdrive`` logger. Calling it again replaces the level."""
    if args is not None:
        quiet, verbose = bool(getattr(args, "quiet", False)), int(getattr(args, "verbose", 0) or 0)
    root = logging.getLogger(LOGGER)
    for h in [h for h in root.handlers if isinstance(h, _Handler)]:
        root.removeHandler(h)
    root.addHandler(_Handler())
    root.setLevel(logging.WARNING if quiet else (logging.DEBUG if verbose else logging.INFO))
    root.propagate = False
    return root


def get_logger(name: str) -> logging.Logger:
    """The logger of one part (``get_logger("collect")`` is ``ocdrive.collect``)."""
    return logging.getLogger(f"{LOGGER}.{name}")


def progress_enabled(args: argparse.Namespace) -> bool:
    """Whether a command shows progress bars (not with ``--quiet``)."""
    return not getattr(args, "quiet", False)


__all__ = ["LOGGER", "add_verbosity", "configure", "get_logger", "progress_enabled"]
