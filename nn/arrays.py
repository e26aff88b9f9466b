"""Access to training arrays: validation, memory-mapped ``.npz``/``.npy``, chunked row gathers.

The training data may be far larger than what should sit in memory (the paper-size set
has ~8.3 M rows).  Everything here reads rows in chunks: :func:`chunks` gathers a chunk
of (possibly shuffled) row indices at a time, reading memory maps in increasing row
order, and checks the rows are finite.
"""

from __future__ import annotations

import hashlib
import zipfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Protocol, cast

import numpy as np
from numpy.typing import NDArray

from convexmpc.errors import BoundsError, ConfigurationError, DimensionError, NotFiniteError

__all__ = ["ArrayData", "Range", "as_arrays", "check_rows", "chunks", "hash_arrays", "open_arrays"]

#: Plausible values per column: ``(inputs_low, inputs_high, targets_low, targets_high)``.
Range = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]


class ArrayData(Protocol):
    """Any data set object with 2-D ``inputs`` (M, nu + nx) and ``targets`` (M, nx) arrays."""

    @property
    def inputs(self) -> NDArray[Any]:
        """Network inputs ``cat(u_k, x_k)``, shape ``(M, nu + nx)``."""
        ...

    @property
    def targets(self) -> NDArray[Any]:
        """Network targets ``x_{k+1}``, shape ``(M, nx)``."""
        ...


_DAMAGED = (zipfile.BadZipFile, OSError, ValueError, EOFError, SyntaxError)


def _npz_member(path: Path, key: str) -> NDArray[Any]:
    """Memory-map an uncompressed ``.npz`` member; load it when it is compressed.

    A truncated or damaged archive raises :class:`ConfigurationError` naming the file.
    The member's size is checked against the file, so a truncated member is refused; a
    member whose bytes were changed in place is not detected here (data sets carry a hash
    in their card for that, see :func:`nn.dataset.load_dataset`).
    """
    try:
        return _npz_member_unchecked(path, key)
    except ConfigurationError:
        raise
    except _DAMAGED as exc:
        raise ConfigurationError(f"path: {path} is truncated or corrupt ({type(exc).__name__}: {exc})") from exc


def _npz_member_unchecked(path: Path, key: str) -> NDArray[Any]:
    name = f"{key}.npy"
    with zipfile.ZipFile(path) as zf:
        try:
            info = zf.getinfo(name)
        except KeyError as exc:
            raise ConfigurationError(f"path: {path} has no array {key!r} (members: {zf.namelist()})") from exc
        if info.compress_type != zipfile.ZIP_STORED:
            with zf.open(info) as fh:
                return np.asarray(np.lib.format.read_array(fh))
        with open(path, "rb") as raw:
            raw.seek(info.header_offset + 26)
            n_name, n_extra = np.frombuffer(raw.read(4), dtype="<u2")
            start = info.header_offset + 30 + int(n_name) + int(n_extra)
            raw.seek(start)
            version = np.lib.format.read_magic(raw)
            read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, fortran, dtype = read_header(raw)
            offset = raw.tell()
            need = offset + int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
            if need > path.stat().st_size:
                raise ConfigurationError(
                    f"path: {path} is truncated: member {name} needs {need} bytes, the file has {path.stat().st_size}"
                )
    return np.memmap(path, dtype=dtype, mode="r", shape=shape, order="F" if fortran else "C", offset=offset)


def open_arrays(
    path: str | Path, *, inputs_key: str = "inputs", targets_key: str = "targets"
) -> tuple[NDArray[Any], NDArray[Any]]:
    """Open ``inputs`` and ``targets`` from an ``.npz`` file (``np.savez``) without reading them.

    Uncompressed members are memory-mapped; compressed ones (``np.savez_compressed``)
    have to be loaded.  A directory is read as ``inputs.npy`` and ``targets.npy`` inside
    it, memory-mapped.
    """
    p = Path(path)
    if p.is_dir():
        out = []
        for key in (inputs_key, targets_key):
            f = p / f"{key}.npy"
            try:
                out.append(np.load(f, mmap_mode="r"))
            except FileNotFoundError as exc:
                raise ConfigurationError(f"path: {p} must hold {inputs_key}.npy and {targets_key}.npy") from exc
            except _DAMAGED as exc:
                raise ConfigurationError(f"path: {f} is truncated or corrupt ({type(exc).__name__}: {exc})") from exc
        return out[0], out[1]
    if not p.is_file():
        raise ConfigurationError(f"path: {p} does not exist")
    return _npz_member(p, inputs_key), _npz_member(p, targets_key)


def as_arrays(
    data: NDArray[Any] | ArrayData | str | Path, targets: NDArray[Any] | None = None
) -> tuple[NDArray[Any], NDArray[Any]]:
    """Validate ``(inputs, targets)`` given as two arrays, a data set object or a path."""
    if isinstance(data, (str, Path)):
        inputs, tgt = open_arrays(data)
    elif targets is None:
        if not (hasattr(data, "inputs") and hasattr(data, "targets")):
            raise ConfigurationError(
                f"data: expected arrays (inputs, targets) or an object with .inputs and .targets, got {type(data).__name__}"
            )
        inputs, tgt = cast(ArrayData, data).inputs, cast(ArrayData, data).targets
    else:
        inputs, tgt = cast("NDArray[Any]", data), targets
    if not isinstance(inputs, np.ndarray):
        inputs = np.asarray(inputs, dtype=np.float32)
    if not isinstance(tgt, np.ndarray):
        tgt = np.asarray(tgt, dtype=np.float32)
    if inputs.ndim != 2 or tgt.ndim != 2:
        raise DimensionError(f"inputs, targets: expected 2-D arrays (M, nu + nx) and (M, nx), got {inputs.shape} and {tgt.shape}")
    if inputs.shape[0] != tgt.shape[0]:
        raise DimensionError(f"targets: expected {inputs.shape[0]} rows like inputs, got {tgt.shape[0]}")
    if tgt.shape[1] >= inputs.shape[1]:
        raise DimensionError(f"inputs: expected more columns (nu + nx) than targets (nx = {tgt.shape[1]}), got {inputs.shape[1]}")
    if not (np.issubdtype(inputs.dtype, np.floating) and np.issubdtype(tgt.dtype, np.floating)):
        raise DimensionError(f"inputs, targets: expected floating-point arrays, got {inputs.dtype} and {tgt.dtype}")
    return inputs, tgt


def _gather(arr: NDArray[Any], idx: NDArray[np.int64]) -> NDArray[np.float32]:
    """Rows ``arr[idx]`` as float32; memory maps are read in increasing row order."""
    if isinstance(arr, np.memmap):
        order = np.argsort(idx, kind="stable")
        block = np.asarray(arr[idx[order]], dtype=np.float32)
        out = np.empty_like(block)
        out[order] = block
    else:
        out = np.asarray(arr[idx], dtype=np.float32)
    return out


def chunks(
    inputs: NDArray[Any], targets: NDArray[Any], idx: NDArray[np.int64], rows: int
) -> Iterator[tuple[NDArray[np.float32], NDArray[np.float32]]]:
    """Yield ``(inputs[idx_chunk], targets[idx_chunk])`` as float32, ``rows`` at a time, in ``idx`` order.

    Raises
    ------
    NotFiniteError
        If a gathered row holds NaN or infinity (the message lists the first such rows).
    """
    for start in range(0, idx.size, rows):
        sel = idx[start : start + rows]
        v, y = _gather(inputs, sel), _gather(targets, sel)
        if not (np.isfinite(v).all() and np.isfinite(y).all()):
            bad = sel[~(np.isfinite(v).all(axis=1) & np.isfinite(y).all(axis=1))]
            raise NotFiniteError(f"inputs, targets: expected finite values, got NaN or inf in rows {bad[:5].tolist()}")
        yield v, y


def check_rows(
    inputs: NDArray[Any],
    targets: NDArray[Any],
    *,
    what: str,
    plausible: Range | None = None,
    columns: tuple[Sequence[str], Sequence[str]] | None = None,
    chunk_rows: int = 1 << 18,
) -> None:
    """Scan every row (in chunks, memory maps welcome): finite, and within ``plausible`` when given.

    Parameters
    ----------
    inputs, targets
        The arrays, ``(M, nu + nx)`` and ``(M, nx)``.
    what
        How messages name the data (say, ``"the data set /data/rig"``).
    plausible
        Lowest and highest plausible value of each column of ``inputs`` and ``targets``.
    columns
        Column names of ``inputs`` and ``targets``, for messages (default: their indices).
    chunk_rows
        Rows read at a time.

    Raises
    ------
    NotFiniteError
        For the first row holding NaN or infinity; the message names ``what``, the row, the file and the column.
    BoundsError
        For the first row holding a value outside ``plausible``.
    """
    names = columns or (tuple(str(i) for i in range(inputs.shape[1])), tuple(str(i) for i in range(targets.shape[1])))
    for start in range(0, inputs.shape[0], chunk_rows):
        for label, arr, cols, k in (("inputs", inputs, names[0], 0), ("targets", targets, names[1], 2)):
            block = np.asarray(arr[start : start + chunk_rows], dtype=np.float64)
            finite = np.isfinite(block)
            if not finite.all():
                r, c = np.argwhere(~finite)[0]
                raise NotFiniteError(
                    f"data: the first of the rows of {what} with a non-finite value is row {start + int(r)}: "
                    f"{label} column {cols[int(c)]} = {float(block[r, c])!r}; regenerate it or drop the row"
                )
            if plausible is None:
                continue
            lo, hi = plausible[k], plausible[k + 1]
            bad = (block < lo) | (block > hi)
            if bad.any():
                r, c = np.argwhere(bad)[0]
                raise BoundsError(
                    f"data: the first of the rows of {what} with an implausible value is row {start + int(r)}: "
                    f"{label} column {cols[int(c)]} = {block[r, c]:.6g}, outside [{lo[c]:.6g}, {hi[c]:.6g}] (the plant's "
                    "bounds recorded in its card, with a margin); regenerate it or drop the row"
                )


def hash_arrays(*arrays: NDArray[Any], chunk_rows: int = 1 << 18) -> str:
    """``"sha256:<hex>"`` of arrays' shapes, dtypes and bytes, read in row chunks (memory maps welcome)."""
    h = hashlib.sha256()
    for a in arrays:
        h.update(f"{a.dtype.str}{a.shape}".encode())
        for start in range(0, max(a.shape[0], 1), chunk_rows):
            h.update(np.ascontiguousarray(a[start : start + chunk_rows]).tobytes())
    return "sha256:" + h.hexdigest()
