"""Checks of the command line's values and destinations, run before any long work.

Each check raises :class:`~convexmpc.errors.ConfigurationError` with a one-line message
that starts with the option it is about (``--runs: expected an integer >= 1, got 0``), so
that ``convexmpc`` can print it as one line and exit 2 before it simulates or trains.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import secrets
import sys
from pathlib import Path
from typing import NoReturn

from convexmpc.errors import ConfigurationError

__all__ = [
    "OneLineParser",
    "check_count",
    "check_days",
    "check_seed",
    "check_writable",
    "install_notes",
]


class OneLineParser(argparse.ArgumentParser):
    """An :class:`argparse.ArgumentParser` whose errors are one line (``convexmpc compare: error: ...``), exit 2."""

    def error(self, message: str) -> NoReturn:
        """Print ``prog: error: message (see prog --help)`` on stderr and exit with status 2."""
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def check_count(option: str, value: int | None) -> None:
    """``value`` is None (not given) or an integer >= 1: 0 is an error, never "the default"."""
    if value is not None and value < 1:
        raise ConfigurationError(f"{option}: expected an integer >= 1, got {value}")


def check_seed(option: str, value: int | None) -> None:
    """A seed is an integer >= 0 (numpy's generators refuse negative ones)."""
    if value is not None and value < 0:
        raise ConfigurationError(f"{option}: expected an integer >= 0, got {value}")


def check_days(option: str, value: float | None) -> None:
    """A length of the experiment is a finite number of days >= 0."""
    if value is not None and not 0 <= value < math.inf:
        raise ConfigurationError(f"{option}: expected a finite number of days >= 0, got {value}")


def check_writable(option: str, path: str | os.PathLike[str] | None, *, folder: bool = False) -> None:
    """Refuse a destination the run could not write, before the run: a probe file is created and removed.

    Parameters
    ----------
    option
        The option, for the message.
    path
        The file (or, with ``folder``, the folder) the run will write; None: nothing to check.
    folder
        ``path`` is a folder the run writes into (or creates).

    Raises
    ------
    ConfigurationError
        If ``path`` (a file) is a folder, if the nearest existing folder on its way is not a
        folder or is not writable (read-only file system, permissions).
    """
    if path is None:
        return
    target = Path(path)
    if not folder and target.is_dir():
        raise ConfigurationError(f"{option}: {target} is a folder; expected a file path")
    if folder and target.exists() and not target.is_dir():
        raise ConfigurationError(f"{option}: {target} is a file; expected a folder")
    where = target if folder and target.is_dir() else target.parent
    while not where.exists() and where != where.parent:  # missing folders are created: check the first existing one
        where = where.parent
    if not where.is_dir():
        raise ConfigurationError(f"{option}: cannot write {target}: {where} is not a folder")
    probe = where / f".convexmpc-probe-{secrets.token_hex(4)}"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as exc:
        raise ConfigurationError(f"{option}: cannot write {target}: {where} is not writable ({exc.strerror})") from exc
    os.close(fd)
    probe.unlink()


class _NoteHandler(logging.Handler):
    """Prints a log record as ``convexmpc: note: ...`` on the stderr of the moment."""

    def emit(self, record: logging.LogRecord) -> None:
        print(f"convexmpc: note: {record.getMessage()}", file=sys.stderr)


_NOTES = _NoteHandler(logging.INFO)


def install_notes() -> None:
    """Show what the library logs under ``convexmpc`` (leftovers settled, ...) as one-line notes on stderr."""
    logger = logging.getLogger("convexmpc")
    if _NOTES not in logger.handlers:
        logger.addHandler(_NOTES)
    logger.setLevel(logging.INFO)
