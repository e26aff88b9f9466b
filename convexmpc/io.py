"""Safe file writing (atomic replacement, no silent overwrite, no debris) and reading.

Every file the toolkit writes goes through these helpers (or, for a data-set folder,
through the same pattern in :mod:`nn.dataset`): the bytes go to a temporary file in the
target's folder (``.<name>.<random>.tmp``), are flushed and ``fsync``-ed, and the temporary
file is renamed over the target with :func:`os.replace`, so a reader sees the old file or
the new one, never a partial one.  An existing target is replaced only when the caller
passes ``overwrite=True`` (``--force`` on the command line); a failed write leaves the
previous file as it was and no temporary file behind.

Permissions: a file that replaces another keeps the other's mode; a new file gets the
mode ``open()`` would give it (0666 less the umask), never the 0600 of :func:`tempfile.mkstemp`.

Interrupted runs: a process killed mid-write (SIGKILL, power loss) cannot clean up.  What
it leaves — temporary files, the hard-link backups and the journal of a set of files
(:func:`atomic_write_files`) — is found by :func:`recover_files`, which every writer calls
for its targets before it writes: a set whose new files were all staged is completed (its
journal says which), anything else is removed.  A temporary file is locked
(:func:`fcntl.flock`) by the process writing it, so a run never removes what another live
run is writing.  What recovery does is logged (logger ``convexmpc.io``, level WARNING) and
returned.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import secrets
import shutil
from collections.abc import Iterator, Mapping, Sequence
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any, Literal

from convexmpc.errors import ConfigurationError, NotFiniteError

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: no locks, recovery then trusts the names only
    fcntl = None  # type: ignore[assignment]

__all__ = [
    "atomic_write_bytes",
    "atomic_write_files",
    "atomic_write_text",
    "is_locked",
    "json_text",
    "lock_fd",
    "new_mode",
    "read_json",
    "recover_files",
    "write_json",
]

LOG = logging.getLogger("convexmpc.io")


# ---- permissions and locks ----------------------------------------------------------------
def new_mode(replaced: Path | None = None, *, folder: bool = False) -> int:
    """The mode for a new file (or ``folder``): ``replaced``'s when it exists, else 0666 (0777) less the umask."""
    if replaced is not None:
        try:
            return replaced.stat().st_mode & 0o7777
        except OSError:
            pass
    return (0o777 if folder else 0o666) & ~_umask()


def _umask() -> int:
    """The process's umask, read without changing it where the system allows (Linux: /proc)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    old = os.umask(0o022)  # elsewhere: the classic read-by-setting (not thread-safe, brief)
    os.umask(old)
    return old


def lock_fd(fd: int) -> None:
    """Hold an exclusive :func:`fcntl.flock` on ``fd`` until it is closed (best effort: no-op without fcntl or locks)."""
    if fcntl is not None:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # a file system without locks (some NFS): recovery then sees "locked" and keeps the file
            pass


def is_locked(path: Path) -> bool:
    """True if a live process holds :func:`lock_fd` on ``path`` (a file or a folder), or locks cannot be taken there."""
    if fcntl is None:  # pragma: no cover
        return False
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return True
    finally:
        os.close(fd)
    return False


# ---- JSON -----------------------------------------------------------------------------------
def _nonfinite(obj: Any, where: str) -> str | None:
    """The JSON path of the first NaN or infinite float in ``obj`` (None: there is none)."""
    if isinstance(obj, float):
        return None if math.isfinite(obj) else where
    if isinstance(obj, Mapping):
        for key, value in obj.items():
            found = _nonfinite(value, f"{where}.{key}")
            if found:
                return found
    elif isinstance(obj, (list, tuple)):
        for i, value in enumerate(obj):
            found = _nonfinite(value, f"{where}[{i}]")
            if found:
                return found
    return None


def _nulled(obj: Any) -> Any:
    """``obj`` with every NaN or infinite float replaced by None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {key: _nulled(value) for key, value in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_nulled(value) for value in obj]
    return obj


def json_text(data: Any, *, nonfinite: Literal["refuse", "null"] = "refuse", what: str = "data", default: Any = None) -> str:
    """``data`` as indented, strictly valid JSON (never the ``NaN``/``Infinity`` tokens of :func:`json.dumps`).

    Parameters
    ----------
    data
        What to serialise.
    nonfinite
        ``"refuse"``: a NaN or infinite number raises; ``"null"``: it is written as ``null``.
    what
        How the message names ``data`` (say, the file it is for).
    default
        As :func:`json.dumps` (a function for objects JSON cannot represent).

    Raises
    ------
    NotFiniteError
        With ``nonfinite="refuse"``, for a NaN or infinite number; the message names its path
        in ``data`` (``$.controllers.LMPC.sse_mm``).
    """
    if nonfinite == "null":
        data = _nulled(data)
    where = _nonfinite(data, "$")
    if where is not None:
        raise NotFiniteError(f"{what}: {where} is NaN or infinite, which JSON cannot hold; nothing was written")
    return json.dumps(data, indent=2, allow_nan=False, default=default) + "\n"


# ---- writing ----------------------------------------------------------------------------------
def _refuse_existing(targets: list[Path], overwrite: bool) -> None:
    """Raise :class:`ConfigurationError` naming the first existing target unless ``overwrite``."""
    if overwrite:
        return
    for target in targets:
        if target.exists():
            raise ConfigurationError(f"path: {target} exists; pass overwrite=True (--force on the command line) to replace it")


def _debris(target: Path, kind: str) -> list[Path]:
    """The hidden files a write of ``target`` makes (``kind``: ``tmp``, ``bak`` or ``journal``) that exist now."""
    pattern = re.compile(rf"\.{re.escape(target.name)}\.[0-9a-f]{{12}}\.{kind}")
    try:
        names = os.listdir(target.parent)
    except OSError:
        return []
    return sorted(target.parent / n for n in names if pattern.fullmatch(n))


def _hidden(target: Path, kind: str) -> Path:
    return target.with_name(f".{target.name}.{secrets.token_hex(6)}.{kind}")


@contextmanager
def _staged(target: Path, data: bytes) -> Iterator[Path]:
    """``data`` in a new, locked temporary file beside ``target`` (flushed and fsync-ed).

    The file has ``target``'s mode when ``target`` exists, else the umask's; the lock is
    held, and a file left over (not renamed) is removed, when the block ends.
    """
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = _hidden(target, "tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # the umask applies
    try:
        lock_fd(fd)
        if target.is_file():
            os.fchmod(fd, new_mode(target))
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
        os.fsync(fd)
        yield tmp
    finally:
        os.close(fd)
        if os.path.lexists(tmp):
            os.unlink(tmp)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes, *, overwrite: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder, fsync, rename).

    Parameters
    ----------
    path
        The file to write; missing parent folders are created.
    data
        The complete content.
    overwrite
        Replace an existing file (it keeps its mode).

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
    recover_files([target])
    _refuse_existing([target], overwrite)
    with _staged(target, data) as tmp:
        os.replace(tmp, target)
    return target


def atomic_write_text(path: str | os.PathLike[str], text: str, *, overwrite: bool = False) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (see :func:`atomic_write_bytes`)."""
    if not isinstance(text, str):
        raise TypeError(f"text: expected a str, got {type(text).__name__}")
    return atomic_write_bytes(path, text.encode("utf-8"), overwrite=overwrite)


def write_json(
    path: str | os.PathLike[str], data: Any, *, overwrite: bool = False, nonfinite: Literal["refuse", "null"] = "refuse"
) -> Path:
    """Write ``data`` as indented, strictly valid JSON, atomically (see :func:`atomic_write_text`).

    The data are serialised before anything touches the disk, so a value JSON cannot
    represent (an object: ``TypeError``; NaN or infinity: :class:`NotFiniteError` naming
    its key, unless ``nonfinite="null"`` writes it as ``null``) leaves ``path`` as it was.
    """
    return atomic_write_text(path, json_text(data, nonfinite=nonfinite, what=f"path: {path}"), overwrite=overwrite)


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
    backup = _hidden(target, "bak")
    try:
        os.link(target, backup)
    except OSError:
        shutil.copy2(target, backup)
    return backup


def _write_journal(first: Path, pairs: Sequence[tuple[Path, Path]]) -> tuple[Path, int]:
    """The journal of a set write (staged file -> target, absolute), fsync-ed and locked; its path and fd."""
    journal = _hidden(first, "journal")
    text = json.dumps([[os.path.abspath(s), os.path.abspath(t)] for s, t in pairs])
    fd = os.open(journal, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        lock_fd(fd)
        os.write(fd, text.encode("utf-8"))
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        journal.unlink()
        raise
    return journal, fd


def atomic_write_files(files: Mapping[str | os.PathLike[str], bytes], *, overwrite: bool = False) -> list[Path]:
    """Write several files that belong together (say, weights and their card) as one unit.

    Every file is staged first (temporary file beside its target, fsync); then a journal
    naming the staged files is written beside the first target, and only then are they
    renamed into place, in the order given.  If staging fails, no target is touched.  If a
    rename fails, the targets already replaced are restored from hard-link backups (or
    removed, when they did not exist before), so the previous set stays consistent.  If the
    process dies during the renames, the next write of the set (or :func:`recover_files`)
    completes them from the journal.

    Parameters
    ----------
    files
        Target path -> complete content, in the order the renames should happen (put the
        file that "commits" the set, e.g. a card naming the others, last).
    overwrite
        Replace existing files (each keeps its mode); otherwise any existing target raises
        before anything is written.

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
    recover_files(targets)
    _refuse_existing(targets, overwrite)
    backups: dict[Path, Path] = {}
    replaced: list[Path] = []
    with _staged_all(items) as staged:
        journal, fd = _write_journal(targets[0], list(zip(staged, targets, strict=True)))
        try:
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
            for leftover in backups.values():
                if leftover.exists():
                    leftover.unlink()
            journal.unlink()  # last: until here, a dead process's set can be completed from it
            os.close(fd)
    return targets


@contextmanager
def _staged_all(items: Sequence[tuple[Path, bytes]]) -> Iterator[list[Path]]:
    """Every ``(target, data)`` staged (see :func:`_staged`), for the length of the block."""
    with ExitStack() as stack:
        yield [stack.enter_context(_staged(target, data)) for target, data in items]


# ---- recovery -----------------------------------------------------------------------------------
def recover_files(targets: Sequence[str | os.PathLike[str]]) -> list[str]:
    """Find and settle what interrupted writes of ``targets`` left beside them; return what was done.

    - A journal of :func:`atomic_write_files` whose writer is gone: its staged files are
      complete (the journal is written after them), so the renames are finished (the set
      is the new one, consistent) and the backups removed.
    - Temporary files (``.<name>.<hex>.tmp``) and backups (``.<name>.<hex>.bak``) whose
      writer is gone: removed (the target holds the previous or the new complete file).

    Files a live process holds locked are left alone.  Each action is logged (logger
    ``convexmpc.io``, WARNING) and returned as a sentence.

    Parameters
    ----------
    targets
        The files of one write (a set of :func:`atomic_write_files` in its order, or one file).

    Returns
    -------
    list of str
        What was done, one sentence each (empty: nothing was left over).
    """
    paths = [Path(t) for t in targets]
    done: list[str] = []
    for journal in (j for t in paths for j in _debris(t, "journal")):
        if is_locked(journal):
            continue
        done.append(_complete_from_journal(journal))
    removed = [p for t in paths for kind in ("tmp", "bak") for p in _debris(t, kind) if not is_locked(p)]
    for p in removed:
        p.unlink(missing_ok=True)
    if removed:
        names = ", ".join(p.name for p in removed)
        done.append(f"removed {len(removed)} file(s) an interrupted write left beside {paths[0]}: {names}")
    for message in done:
        LOG.warning(message)
    return done


def _complete_from_journal(journal: Path) -> str:
    """Finish the renames a dead writer's ``journal`` lists; the sentence saying so."""
    try:
        pairs = [(Path(s), Path(t)) for s, t in json.loads(journal.read_text(encoding="utf-8"))]
    except (OSError, ValueError, TypeError) as exc:  # torn journal: the renames had not started
        journal.unlink(missing_ok=True)
        return f"removed the unreadable journal {journal} of an interrupted write ({exc})"
    finished = []
    for staged, target in pairs:
        if staged.exists():
            os.replace(staged, target)
            finished.append(target.name)
    for _, target in pairs:
        for backup in _debris(target, "bak"):
            backup.unlink(missing_ok=True)
    journal.unlink(missing_ok=True)
    names = ", ".join(t.name for _, t in pairs)
    if finished:
        return f"completed an interrupted write of {names} in {pairs[0][1].parent} (renamed the staged {', '.join(finished)})"
    return f"an interrupted write of {names} in {pairs[0][1].parent} had finished its renames; removed its journal"
