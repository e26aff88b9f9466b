"""The folders of data sets: built under a hidden name, swapped in atomically, leftovers settled.

A data set (:mod:`nn.dataset`) is built in a hidden folder beside its path
(``.<name>.<random>/``, locked with :func:`fcntl.flock` by the generating process, created
with the umask's mode) and put in place when complete.  An existing set is swapped with the
new one in one atomic step where the system can (``renameat2(RENAME_EXCHANGE)`` on Linux),
so the path is never empty; elsewhere the old set is moved aside
(``.<name>.old.<random>/<name>``) for the moment between two renames.  The replaced set's
modes are kept.

:func:`recover_dataset` settles what a killed generation left: unfinished folders are
removed, a set left aside is put back when its path is empty (removed when a newer set is
in place).  Folders a live generation holds locked, and folders holding anything but
data-set files, are never touched.
"""

from __future__ import annotations

import ctypes
import errno
import logging
import os
import re
import secrets
import shutil
import sys
from pathlib import Path

from convexmpc.io import is_locked, lock_fd, new_mode

__all__ = ["FILES", "build_folder", "keep_modes", "leftovers", "recover_dataset", "replace_folder"]

LOG = logging.getLogger("convexmpc.io")

#: The files of a data-set folder; a folder holding anything else is never replaced.
FILES: tuple[str, ...] = ("inputs.npy", "targets.npy", "card.json")


def build_folder(target: Path) -> tuple[Path, int]:
    """A new hidden folder beside ``target`` (the umask's mode) and an fd holding its lock."""
    while True:
        tmp = target.with_name(f".{target.name}.{secrets.token_hex(4)}")
        try:
            os.mkdir(tmp, 0o777)  # the umask applies
            break
        except FileExistsError:  # pragma: no cover - 8 random hex digits taken
            continue
    fd = os.open(tmp, os.O_RDONLY)
    lock_fd(fd)
    return tmp, fd


def keep_modes(old: Path, new: Path) -> None:
    """Give the folder ``new`` and its files the modes of ``old``'s (when ``old`` is a data set folder)."""
    if not old.is_dir():
        return
    os.chmod(new, new_mode(old, folder=True))
    for name in FILES:
        if (old / name).is_file() and (new / name).is_file():
            os.chmod(new / name, new_mode(old / name))


_RENAME_EXCHANGE = 2  # linux/fs.h
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap the folders ``a`` and ``b`` in one atomic step (Linux ``renameat2``); False where not supported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):  # pragma: no cover - glibc < 2.28
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):  # the file system cannot exchange
        return False
    raise OSError(err, f"cannot swap {a} and {b}: {os.strerror(err)}")


def replace_folder(new: Path, target: Path) -> None:
    """Put the complete folder ``new`` at ``target``; an old ``target`` is swapped out, then deleted.

    The swap is one atomic step where the system can do it, so ``target`` is never missing;
    elsewhere the old folder is moved aside first (a kill between the two renames leaves it
    there, and :func:`recover_dataset` puts it back).
    """
    try:
        os.replace(new, target)  # nothing (or an empty folder) at the path: one rename
        return
    except OSError as exc:
        if exc.errno not in (errno.ENOTEMPTY, errno.EEXIST):
            raise
    if _exchange(new, target):
        shutil.rmtree(new, ignore_errors=True)  # it now holds the old data set
        return
    aside_root = target.with_name(f".{target.name}.old.{secrets.token_hex(4)}")
    os.mkdir(aside_root, 0o700)
    fd = os.open(aside_root, os.O_RDONLY)
    try:
        lock_fd(fd)
        aside = aside_root / target.name
        os.replace(target, aside)
        try:
            os.replace(new, target)
        except BaseException:
            os.replace(aside, target)  # put the previous data set back
            raise
    finally:
        os.close(fd)
        shutil.rmtree(aside_root, ignore_errors=True)


def leftovers(target: Path) -> tuple[list[Path], list[Path]]:
    """Hidden folders beside ``target`` that interrupted generations left: (unfinished builds, sets moved aside)."""
    name = re.escape(target.name)
    build, aside = re.compile(rf"\.{name}\.[a-z0-9_]{{8}}"), re.compile(rf"\.{name}\.old\.[a-z0-9_]{{8}}")
    builds: list[Path] = []
    asides: list[Path] = []
    try:
        entries = sorted(target.parent.iterdir())
    except OSError:
        return builds, asides
    for p in entries:
        if not p.is_dir() or p.is_symlink() or is_locked(p):  # a live run's folder is left alone
            continue
        if build.fullmatch(p.name) and _only_dataset_files(p):
            builds.append(p)
        elif aside.fullmatch(p.name) and [q.name for q in p.iterdir()] == [target.name]:
            if _only_dataset_files(p / target.name):
                asides.append(p)
    return builds, asides


def _only_dataset_files(folder: Path) -> bool:
    """True if ``folder`` holds nothing but data-set files (and the card's temporary files)."""
    card_tmp = re.compile(r"\.card\.json\.[a-z0-9_]+\.tmp")
    return all(p.is_file() and (p.name in FILES or card_tmp.fullmatch(p.name)) for p in folder.iterdir())


def _size_mb(folder: Path) -> float:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 1e6


def recover_dataset(path: str | os.PathLike[str]) -> list[str]:
    """Settle what interrupted :func:`nn.dataset.generate_dataset` runs left beside the data set ``path``.

    - A set moved aside (``.<name>.old.<random>/<name>``, the fallback swap killed between
      its two renames): put back at ``path`` when nothing is there, else removed (a newer
      set is in place).
    - An unfinished build folder (``.<name>.<random>/``) whose process is gone: removed.

    Folders a live generation holds locked, and folders holding anything but data-set
    files, are left alone.  Each action is logged (logger ``convexmpc.io``, WARNING).

    Parameters
    ----------
    path
        The data-set folder (it need not exist).

    Returns
    -------
    list of str
        What was done, one sentence each (empty: nothing was left over).
    """
    target = Path(path)
    builds, asides = leftovers(target)
    done: list[str] = []
    for aside in asides:
        if not os.path.lexists(target):
            os.replace(aside / target.name, target)
            shutil.rmtree(aside, ignore_errors=True)
            done.append(
                f"restored the previous data set at {target} from {aside}, where an interrupted generate-data "
                "had moved it to put a new one in its place"
            )
        else:
            size = _size_mb(aside)
            shutil.rmtree(aside, ignore_errors=True)
            done.append(f"removed {aside} ({size:.1f} MB), an older data set an interrupted generate-data left beside {target}")
    for build in builds:
        size = _size_mb(build)
        shutil.rmtree(build, ignore_errors=True)
        done.append(f"removed {build} ({size:.1f} MB), the unfinished data set of an interrupted generate-data")
    for message in done:
        LOG.warning(message)
    return done
