"""Safe file writing (atomic replacement, no silent overwrite) and reading.

Every file the toolkit writes goes through these helpers (or, for a data-set folder,
through the same pattern in :mod:`nn.dataset`): the bytes go to a temporary file in the
target's folder, are flushed and ``fsync``-ed, and the temporary file is renamed over the
target with :func:`os.replace`, so a reader sees the old file or the new one, never a
partial one.  An existing target is replaced only when the caller passes
``overwrite=True`` (``--force`` on the command line); a failed write leaves the previous
file as it was and no temporary file behind.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from convexmpc.errors import ConfigurationError

__all__ = ["atomic_write_bytes", "atomic_write_files", "atomic_write_text", "write_json"]


def _refuse_existing(targets: list[Path], overwrite: bool) -> None:
    """Raise :class:`ConfigurationError` naming the first existing target unless ``overwrite``."""
    if overwrite:
        return
    for target in targets:
        if target.exists():
            raise ConfigurationError(f"path: {target} exists; pass overwrite=True (--force on the command line) to replace it")


def _stage(target: Path, data: bytes) -> Path:
    """Write ``data`` to a new temporary file beside ``target`` (flushed and fsync-ed); return its path."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return Path(tmp)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes, *, overwrite: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder, fsync, rename).

    Parameters
    ----------
    path
        The file to write; missing parent folders are created.
    data
        The complete content.
    overwrite
        Replace an existing file.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    ConfigurationError
        If ``path`` exists and ``overwrite`` is false (nothing is overwritten silently).
    """
    target = Path(path)
    _refuse_existing([target], overwrite)
    tmp = _stage(target, data)
    try:
        os.replace(tmp, target)
    except BaseException:
        if tmp.exists():
            tmp.unlink()
        raise
    return target


def atomic_write_text(path: str | os.PathLike[str], text: str, *, overwrite: bool = False) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (see :func:`atomic_write_bytes`)."""
    if not isinstance(text, str):
        raise TypeError(f"text: expected a str, got {type(text).__name__}")
    return atomic_write_bytes(path, text.encode("utf-8"), overwrite=overwrite)


def write_json(path: str | os.PathLike[str], data: Any, *, overwrite: bool = False) -> Path:
    """Write ``data`` as indented JSON, atomically (see :func:`atomic_write_text`).

    The data are serialised before anything touches the disk, so a value JSON cannot
    represent raises ``TypeError`` and leaves ``path`` as it was.
    """
    return atomic_write_text(path, json.dumps(data, indent=2, sort_keys=False) + "\n", overwrite=overwrite)


def read_json(path: str | os.PathLike[str]) -> Any:
    """Parse the JSON file ``path``; :class:`ConfigurationError` naming it if it cannot be.

    Raises
    ------
    ConfigurationError
        If the file cannot be read (missing, a folder, no permission) or is not valid
        UTF-8 JSON (empty, truncated or corrupt).
    """
    file = Path(path)
    try:
        return json.loads(file.read_bytes().decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigurationError(f"path: {file} is not valid JSON (empty, truncated or corrupt): {exc}") from exc
    except OSError as exc:
        raise ConfigurationError(f"path: {file} cannot be read ({exc})") from exc


def _backup(target: Path) -> Path:
    """A hard link (or, where links are not supported, a copy) of ``target`` under a fresh hidden name."""
    backup = target.with_name(f".{target.name}.{secrets.token_hex(6)}.bak")
    try:
        os.link(target, backup)
    except OSError:
        shutil.copy2(target, backup)
    return backup


def atomic_write_files(files: Mapping[str | os.PathLike[str], bytes], *, overwrite: bool = False) -> list[Path]:
    """Write several files that belong together (say, weights and their card) as one unit.

    Every file is staged first (temporary file beside its target, fsync); only then are
    they renamed into place, in the order given.  If staging fails, no target is touched.
    If a rename fails, the targets already replaced are restored from hard-link backups
    (or removed, when they did not exist before), so the previous set stays consistent.

    Parameters
    ----------
    files
        Target path -> complete content, in the order the renames should happen (put the
        file that "commits" the set, e.g. a card naming the others, last).
    overwrite
        Replace existing files; otherwise any existing target raises before anything is
        written.

    Returns
    -------
    list of Path
        The targets, in order.

    Raises
    ------
    ConfigurationError
        If a target exists and ``overwrite`` is false.
    """
    items = [(Path(p), data) for p, data in files.items()]
    targets = [t for t, _ in items]
    _refuse_existing(targets, overwrite)
    staged: list[Path] = []
    backups: dict[Path, Path] = {}
    replaced: list[Path] = []
    try:
        for target, data in items:
            staged.append(_stage(target, data))
        for target in targets:
            if target.is_file():
                backups[target] = _backup(target)
        for tmp, target in zip(staged, targets, strict=True):
            os.replace(tmp, target)
            replaced.append(target)
    except BaseException:
        for target in reversed(replaced):  # roll back to the previous set
            if target in backups:
                os.replace(backups.pop(target), target)
            elif target.exists():
                target.unlink()
        raise
    finally:
        for leftover in [*staged, *backups.values()]:
            if leftover.exists():
                leftover.unlink()
    return targets
