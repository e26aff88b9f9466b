"""Saving and loading a trained network: weights plus a JSON model card.

An artifact is two files with one stem: ``<stem>.safetensors`` (the ``state_dict``,
including the normalisation buffers; ``<stem>.pt`` written by ``torch.save`` and read
with ``torch.load(weights_only=True)`` when ``safetensors`` is not installed) and
``<stem>.json``, the card: architecture, normalisation, ``dt``, the plant fingerprint and
data hash given by the caller, metrics and training settings, library versions, the
creation time and the sha256 of the weights file.

Both files are written atomically and together (:func:`convexmpc.io.atomic_write_files`:
both staged in the same folder, then renamed, weights first, the previous pair restored if
the second rename fails), and nothing is overwritten unless ``overwrite=True``.
:func:`load_network` refuses, with :class:`ArtifactError` saying what mismatched and how
to fix it, a card or weights file that is truncated or corrupt, weights whose sha256 or
tensor shapes differ from the card's, weights holding NaN or infinity (even when the card's
sha256 matches them), and a card whose plant fingerprint, ``dt`` or architecture differ
from what the caller expects.  :func:`save_network` refuses a network with NaN or infinite
weights (a training run that diverged).

A save killed between its two renames leaves new weights beside the old card; the next
save of the same stem (and ``convexmpc identify``, before it trains) completes it from the
journal :func:`convexmpc.io.atomic_write_files` keeps (:func:`recover_artifact`), and a
load in the meantime says so.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import platform
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from convexmpc.errors import ConfigurationError, NotFiniteError, missing_extra
from convexmpc.io import atomic_write_files, json_text, recover_files
from nn.architecture import Architecture, NetworkWeights, Normalization
from nn.arrays import hash_arrays

if TYPE_CHECKING:
    import torch

    from nn.network import FNN
    from nn.training import TrainResult

__all__ = [
    "CARD_FORMAT",
    "ArtifactError",
    "ArtifactPaths",
    "ModelCard",
    "artifact_paths",
    "hash_arrays",
    "load_network",
    "load_weights",
    "read_card",
    "recover_artifact",
    "save_network",
]

#: Version of the card layout written by :func:`save_network`.
CARD_FORMAT = 1

_st: Any
try:  # optional: safetensors is the preferred weights format (its numpy reader needs no torch)
    import safetensors.numpy as _st
except ImportError:  # pragma: no cover - exercised only without safetensors
    _st = None


def _torch() -> Any:
    """The torch module (saving, and loading into an :class:`~nn.network.FNN`, need it; reading weights does not)."""
    try:
        import torch
    except ImportError as exc:  # the optional extra is not installed
        raise missing_extra("torch", "nn", "the neural-network models (nn)") from exc
    return torch


class ArtifactError(ConfigurationError):
    """A saved network does not match its card, is damaged, or is not the expected one."""


@dataclass(frozen=True)
class ArtifactPaths:
    """Where an artifact lives: the card and the weights file."""

    card: Path
    weights: Path


@dataclass(frozen=True)
class ModelCard:
    """The parsed JSON card of a saved network (see module docstring)."""

    architecture: Architecture
    normalization: Normalization
    dt: float
    plant_fingerprint: str
    data_hash: str
    metrics: dict[str, Any]
    training: dict[str, Any]
    versions: dict[str, str]
    created: str
    weights_file: str
    weights_sha256: str
    weights_format: str
    tensor_shapes: dict[str, list[int]]
    format: int = CARD_FORMAT

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary."""
        return {
            "format": self.format,
            "architecture": self.architecture.to_dict(),
            "normalization": self.normalization.to_dict(),
            "dt": self.dt,
            "plant_fingerprint": self.plant_fingerprint,
            "data_hash": self.data_hash,
            "metrics": self.metrics,
            "training": self.training,
            "versions": self.versions,
            "created": self.created,
            "weights_file": self.weights_file,
            "weights_sha256": self.weights_sha256,
            "weights_format": self.weights_format,
            "tensor_shapes": self.tensor_shapes,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelCard:
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        ValueError
            (or ``KeyError``/``TypeError``/:class:`ConfigurationError`) on a card that is not a
            JSON object, lacks a key or holds a value of the wrong type; the message names the key.
        """
        if not isinstance(d, dict):
            raise ValueError(f"expected a JSON object, got {type(d).__name__}")
        dt = _field(d, "dt", (int, float))
        if not math.isfinite(dt) or dt <= 0:
            raise ValueError(f"dt: expected a finite positive number of seconds, got {dt!r}")
        weights_file = _field(d, "weights_file", str)
        if not weights_file or Path(weights_file).name != weights_file or weights_file in (".", ".."):
            raise ValueError(f"weights_file: expected a file name beside the card, got {weights_file!r}")
        shapes = _field(d, "tensor_shapes", dict)
        for name, shape in shapes.items():
            if not (isinstance(shape, list) and all(isinstance(n, int) and not isinstance(n, bool) for n in shape)):
                raise ValueError(f"tensor_shapes: expected a list of integers for {name!r}, got {shape!r}")
        return cls(
            format=_field(d, "format", int),
            architecture=Architecture.from_dict(_field(d, "architecture", dict)),
            normalization=Normalization.from_dict(_field(d, "normalization", dict)),
            dt=float(dt),
            plant_fingerprint=_field(d, "plant_fingerprint", str),
            data_hash=_field(d, "data_hash", str),
            metrics=_field(d, "metrics", dict),
            training=_field(d, "training", dict),
            versions=_field(d, "versions", dict),
            created=_field(d, "created", str),
            weights_file=weights_file,
            weights_sha256=_field(d, "weights_sha256", str),
            weights_format=_field(d, "weights_format", str),
            tensor_shapes={k: list(v) for k, v in shapes.items()},
        )


def _field(d: dict[str, Any], key: str, kind: type | tuple[type, ...]) -> Any:
    """``d[key]``, checked to be of ``kind`` (booleans are not numbers here); ValueError naming the key."""
    if key not in d:
        raise ValueError(f"missing key {key!r}")
    value = d[key]
    if isinstance(value, bool) and bool not in (kind if isinstance(kind, tuple) else (kind,)):
        raise ValueError(f"{key}: expected {_kind_name(kind)}, got {value!r}")
    if not isinstance(value, kind):
        raise ValueError(f"{key}: expected {_kind_name(kind)}, got {type(value).__name__} {value!r}")
    return value


def _kind_name(kind: type | tuple[type, ...]) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if set(kinds) == {int, float}:
        return "a number"
    names = {int: "an integer", float: "a number", str: "a string", dict: "a JSON object", list: "a list"}
    return " or ".join(names.get(k, k.__name__) for k in kinds)


def artifact_paths(path: str | os.PathLike[str]) -> ArtifactPaths:
    """The card and weights paths of the artifact with stem (or either file name) ``path``."""
    return _paths(path)


def _paths(path: str | os.PathLike[str]) -> ArtifactPaths:
    p = Path(path)
    if p.suffix in (".json", ".safetensors", ".pt"):
        p = p.with_suffix("")
    ext = ".safetensors" if _st is not None else ".pt"
    return ArtifactPaths(card=p.with_name(p.name + ".json"), weights=p.with_name(p.name + ext))


def _versions() -> dict[str, str]:
    import convexmpc

    v = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "torch": _torch().__version__,
        "convexmpc": convexmpc.__version__,
    }
    if _st is not None:
        import safetensors

        v["safetensors"] = safetensors.__version__
    return v


def save_network(
    path: str | os.PathLike[str],
    network: FNN,
    *,
    dt: float,
    plant_fingerprint: str,
    data_hash: str,
    result: TrainResult | None = None,
    overwrite: bool = False,
) -> ArtifactPaths:
    """Write ``network`` as ``<stem>.safetensors`` + ``<stem>.json`` (atomically, weights first).

    Parameters
    ----------
    path
        The stem, or either file's name (``models/fnn_10x3``, ``models/fnn_10x3.json``).
    network
        The trained network (its buffers hold the normalisation).
    dt
        Sampling period the network predicts over, s.
    plant_fingerprint, data_hash
        Strings identifying the plant the data came from and the data set (see
        :func:`hash_arrays`); :func:`load_network` compares the fingerprint.
    result
        The training result, for metrics and settings on the card.
    overwrite
        Replace existing files; otherwise an existing card or weights file raises.

    Raises
    ------
    ConfigurationError
        If a file exists and ``overwrite`` is false, or an argument is invalid.
    """
    torch = _torch()
    from nn.network import FNN

    if not isinstance(network, FNN):
        raise ConfigurationError(f"network: expected an nn.network.FNN, got {type(network).__name__}")
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ConfigurationError(f"dt: expected a finite positive number of seconds, got {dt!r}")
    for name, val in (("plant_fingerprint", plant_fingerprint), ("data_hash", data_hash)):
        if not isinstance(val, str) or not val:
            raise ConfigurationError(f"{name}: expected a non-empty string, got {val!r}")
    paths = _paths(path)
    for p in (paths.weights, paths.card):
        if p.exists() and not overwrite:
            raise ConfigurationError(f"path: {p} exists; pass overwrite=True to replace it")
        if p.is_dir():
            raise ConfigurationError(f"path: {p} is a folder; expected a file path for the network's {p.suffix} file")
    tensors = {k: v.detach().cpu().to(torch.float32).contiguous() for k, v in network.state_dict().items()}
    bad = _nonfinite_tensor(tensors)
    if bad is not None:
        raise NotFiniteError(f"network: tensor {bad!r} holds NaN or infinity (training diverged?); it cannot be saved")
    if _st is not None:
        arrays = {k: v.numpy() for k, v in tensors.items()}
        blob: bytes = _st.save(arrays, metadata={"format": f"convexmpc-fnn-{CARD_FORMAT}"})
        fmt = "safetensors"
    else:  # pragma: no cover
        buf = io.BytesIO()
        torch.save(tensors, buf)
        blob, fmt = buf.getvalue(), "torch"
    card = ModelCard(
        architecture=network.architecture,
        normalization=network.normalization,
        dt=float(dt),
        plant_fingerprint=plant_fingerprint,
        data_hash=data_hash,
        metrics=result.metrics() if result is not None else {},
        training=result.settings.to_dict() if result is not None else {},
        versions=_versions(),
        created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        weights_file=paths.weights.name,
        weights_sha256=hashlib.sha256(blob).hexdigest(),
        weights_format=fmt,
        tensor_shapes={k: list(v.shape) for k, v in tensors.items()},
    )
    card_bytes = json_text(card.to_dict(), nonfinite="null", what=f"the card {paths.card}").encode("utf-8")  # before any file
    # weights, then the card that names them: both staged first, rolled back together on failure
    atomic_write_files({paths.weights: blob, paths.card: card_bytes}, overwrite=overwrite)
    return paths


def _nonfinite_tensor(tensors: dict[str, torch.Tensor]) -> str | None:
    """The name of the first tensor holding NaN or infinity (None: all finite)."""
    return _nonfinite_array({k: t.numpy() for k, t in tensors.items()})


def _nonfinite_array(arrays: dict[str, NDArray[Any]]) -> str | None:
    """The name of the first floating-point array holding NaN or infinity (None: all finite)."""
    for name, a in arrays.items():
        if np.issubdtype(a.dtype, np.floating) and not bool(np.isfinite(a).all()):
            return name
    return None


def recover_artifact(path: str | os.PathLike[str]) -> list[str]:
    """Settle what an interrupted :func:`save_network` left beside the artifact ``path`` (see :func:`convexmpc.io.recover_files`).

    Returns
    -------
    list of str
        What was done (logged too); empty when nothing was left over.
    """
    paths = _paths(path)
    return recover_files([paths.weights, paths.card])


def _interrupted_save(paths: ArtifactPaths) -> str:
    """A hint for load errors when an interrupted save left its journal beside the files."""
    names = [n for n in os.listdir(paths.card.parent) if n.startswith(f".{paths.weights.name}.") and n.endswith(".journal")]
    if not names:
        return ""
    return (
        f" (an interrupted save left {paths.card.parent / names[0]}: nn.artifact.recover_artifact, or the next save of "
        "this stem, completes it)"
    )


def read_card(path: str | os.PathLike[str]) -> ModelCard:
    """Parse the card of an artifact (stem or file name); :class:`ArtifactError` if unreadable."""
    card_path = _paths(path).card
    if not card_path.exists():
        raise ArtifactError(f"path: no model card at {card_path}; save the network with nn.artifact.save_network")
    if not card_path.is_file():
        raise ArtifactError(f"path: the model card {card_path} is not a regular file (a folder?)")
    try:
        text = card_path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ArtifactError(f"path: the model card {card_path} is not UTF-8 text (corrupt: {exc}); re-save the network") from exc
    except OSError as exc:
        raise ArtifactError(f"path: the model card {card_path} cannot be read ({exc})") from exc
    try:
        card = ModelCard.from_dict(json.loads(text))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ArtifactError(f"path: the model card {card_path} is truncated or corrupt ({exc}); re-save the network") from exc
    if card.format != CARD_FORMAT:
        raise ArtifactError(f"path: card format {card.format} at {card_path} is not supported (expected {CARD_FORMAT})")
    return card


def _read_weights(path: Path, card: ModelCard) -> dict[str, NDArray[Any]]:
    try:
        blob = path.read_bytes()
    except FileNotFoundError as exc:
        raise ArtifactError(f"path: weights file {path} named by the card is missing") from exc
    except OSError as exc:  # a folder in its place, no permission, ...
        raise ArtifactError(f"path: weights file {path} named by the card cannot be read ({exc})") from exc
    digest = hashlib.sha256(blob).hexdigest()
    if digest != card.weights_sha256:
        raise ArtifactError(
            f"path: weights file {path} has sha256 {digest[:16]}..., the card records {card.weights_sha256[:16]}...: "
            "the file was modified, truncated or belongs to another card; re-save the network" + _interrupted_save(_paths(path))
        )
    try:
        if card.weights_format == "safetensors":
            if _st is None:  # pragma: no cover
                raise ArtifactError("path: the weights are safetensors; install the 'safetensors' package to load them")
            return dict(_st.load(blob))
        return {k: v.numpy() for k, v in _torch().load(io.BytesIO(blob), weights_only=True).items()}
    except ArtifactError:
        raise
    except Exception as exc:  # the parsers raise assorted types on damaged input
        raise ArtifactError(f"path: weights file {path} is corrupt ({exc}); re-save the network") from exc


def load_network(
    path: str | os.PathLike[str],
    *,
    plant_fingerprint: str | None,
    dt: float | None,
    architecture: Architecture | None = None,
    nx: int | None = None,
    nu: int | None = None,
) -> tuple[FNN, ModelCard]:
    """Load a network saved by :func:`save_network`, refusing one that does not match.

    Parameters
    ----------
    path
        The stem or either file's name.
    plant_fingerprint, dt
        What the caller expects; pass None explicitly to skip a check.
    architecture, nx, nu
        Optional expected architecture, or just its state/input sizes.

    Returns
    -------
    network, card
        The network in eval mode (CPU, float32) and its card.

    Raises
    ------
    ArtifactError
        On a missing, truncated or corrupt file, a sha256 or tensor-shape mismatch between
        the weights and the card, or a card that differs from the expectations.
    """
    weights, card = load_weights(path, plant_fingerprint=plant_fingerprint, dt=dt, architecture=architecture, nx=nx, nu=nu)
    _torch()  # a clear error without the nn extra
    from nn.network import FNN

    return FNN.from_state(weights.architecture, weights.state).eval(), card


def load_weights(
    path: str | os.PathLike[str],
    *,
    plant_fingerprint: str | None,
    dt: float | None,
    architecture: Architecture | None = None,
    nx: int | None = None,
    nu: int | None = None,
) -> tuple[NetworkWeights, ModelCard]:
    """The weights of a network saved by :func:`save_network` as numpy arrays, checked as :func:`load_network` checks them.

    Reads the weights without torch (from safetensors; a ``torch.save`` file needs torch),
    so that :class:`nn.model.NetworkModel` evaluates a saved network where torch is not
    installed.  The arguments, the checks and the errors are those of :func:`load_network`.

    Returns
    -------
    weights, card
        The architecture and the ``state_dict`` arrays (float32, read-only), and the card.
    """
    card = read_card(path)
    where = _paths(path).card
    if plant_fingerprint is not None and card.plant_fingerprint != plant_fingerprint:
        raise ArtifactError(
            f"plant_fingerprint: the network at {where} was trained for plant {card.plant_fingerprint!r}, "
            f"expected {plant_fingerprint!r}; retrain on data from this plant or load the matching artifact"
        )
    if dt is not None and not math.isclose(card.dt, float(dt), rel_tol=1e-12, abs_tol=0.0):
        raise ArtifactError(
            f"dt: the network at {where} predicts over {card.dt} s, expected {dt} s; retrain at this sampling period"
        )
    arch = card.architecture
    if architecture is not None and arch != architecture:
        raise ArtifactError(f"architecture: the card at {where} describes {arch}, expected {architecture}")
    for name, want, have in (("nx", nx, arch.nx), ("nu", nu, arch.nu)):
        if want is not None and want != have:
            raise ArtifactError(f"{name}: the network at {where} has {name} = {have}, expected {want}")
    expected_shapes = {k: list(v) for k, v in arch.tensor_shapes().items()}
    if card.tensor_shapes != expected_shapes:
        raise ArtifactError(f"path: the card at {where} lists tensor shapes {card.tensor_shapes} inconsistent with {arch}")
    weights_path = where.with_name(card.weights_file)
    arrays = _read_weights(weights_path, card)
    shapes = {k: list(v.shape) for k, v in arrays.items()}
    if shapes != expected_shapes:
        raise ArtifactError(
            f"path: tensors in {weights_path} have shapes {shapes}, the card's architecture needs {expected_shapes}"
        )
    bad = _nonfinite_array(arrays)
    if bad is not None:
        raise ArtifactError(
            f"path: weights file {weights_path} holds NaN or infinity in tensor {bad!r}; "
            "the network cannot predict (retrain it, or restore the weights it was saved with)"
        )
    weights = NetworkWeights(arch, arrays)
    if weights.normalization != card.normalization:
        raise ArtifactError(f"path: the normalisation buffers in {weights_path} differ from the card's; re-save the network")
    return weights, card
