"""Export the quadruple tank as an FMI 2.0 co-simulation FMU (with pythonfmu)."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from convexmpc.errors import ConfigurationError, missing_extra
from convexmpc.io import atomic_write_bytes

__all__ = ["export_fmu"]

_HERE = Path(__file__).resolve().parent


def export_fmu(dest: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
    """Build ``QuadrupleTankFMU.fmu`` at ``dest`` (a ``.fmu`` path).

    The FMU contains the slave script and the ``plants`` and ``convexmpc`` packages; it
    runs on any FMI 2.0 co-simulation master that can load pythonfmu FMUs, with numpy and
    scipy available to its Python.  The file is written atomically; an existing file is
    replaced only with ``overwrite``; a failed build leaves it as it was.

    Parameters
    ----------
    dest
        The ``.fmu`` file to write (missing folders are created).
    overwrite
        Replace an existing file.

    Returns
    -------
    Path
        ``dest``.

    Raises
    ------
    ConfigurationError
        If ``dest`` does not end in ``.fmu``, or exists and ``overwrite`` is false.
    """
    try:
        from pythonfmu.builder import FmuBuilder
    except ImportError as exc:
        raise missing_extra("pythonfmu", "fmi", "FMU export") from exc

    target = Path(dest)
    if target.suffix != ".fmu":
        raise ConfigurationError(f"dest: expected a path ending in .fmu, got {target}")
    if target.exists() and not overwrite:
        raise ConfigurationError(f"dest: {target} exists; pass overwrite=True to replace it")
    pkg_root = _HERE.parent.parent  # the folder holding plants/ and convexmpc/
    with tempfile.TemporaryDirectory(prefix="convexmpc_fmu_") as tmp:
        tmpd = Path(tmp)
        # copy the packages without caches, so the FMU holds sources only
        for pkg in ("plants", "convexmpc"):
            shutil.copytree(pkg_root / pkg, tmpd / "pkgs" / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        built = FmuBuilder.build_FMU(
            _HERE / "quadtank_slave.py",
            dest=tmpd / "QuadrupleTankFMU.fmu",
            project_files=[tmpd / "pkgs" / "plants", tmpd / "pkgs" / "convexmpc"],
        )
        # the built archive is moved in atomically; overwrite again, in case the file appeared meanwhile
        return atomic_write_bytes(target, Path(built).read_bytes(), overwrite=overwrite)
