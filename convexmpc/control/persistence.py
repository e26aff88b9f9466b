"""Saving, loading and pickling controllers: their configuration, never the solver's memory.

A controller is described by its class, the options every controller takes
(:class:`~convexmpc.control.options.MPCOptions`), its own constructor arguments and the
identity of its model (dimensions, sampling period, bounds, and the model's fingerprint
where it has one).  :func:`save_controller` writes that description as JSON (atomically);
:func:`load_controller` rebuilds the controller on a given model and refuses a model that
does not match.  Pickling goes through the same description, so a controller can be sent to
a worker process: the solver is set up again on unpickling.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from convexmpc.control.constraints import LinearConstraint, SoftConstraints, VariableScaling
from convexmpc.errors import ConfigurationError
from convexmpc.io import atomic_write_text, read_json
from convexmpc.model.protocol import Model
from convexmpc.qp.osqp_backend import OSQPSettings

__all__ = ["FORMAT", "load_controller", "model_identity", "rebuild", "save_controller"]

#: Format tag of a saved controller.
FORMAT = "convexmpc-controller/1"


def rebuild(cls: type, model: Model, spec: dict[str, Any]) -> Any:
    """``cls(model, **spec)``: the unpickling of a controller."""
    return cls(model, **spec)


def model_identity(model: Model) -> dict[str, Any]:
    """What a saved controller records of its model: class, dimensions, ``dt``, bounds, fingerprint."""
    ident: dict[str, Any] = {
        "class": f"{type(model).__module__}.{type(model).__qualname__}",
        "nx": int(model.nx),
        "nu": int(model.nu),
        "dt": float(model.dt),
        "bounds": _bounds_hash(model),
    }
    fp = getattr(model, "fingerprint", None)
    if callable(fp):
        ident["fingerprint"] = str(fp())
    return ident


def _bounds_hash(model: Model) -> str:
    h = hashlib.sha256()
    for name in ("x_min", "x_max", "u_min", "u_max"):
        h.update(np.asarray(getattr(model, name), dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def _encode(value: Any) -> Any:
    """A JSON-ready form of a constructor argument (arrays, settings, constraints)."""
    if value is None or isinstance(value, (bool, int, float, str)):
        if isinstance(value, float) and not np.isfinite(value):
            return {"__float__": repr(value)}
        return value
    if isinstance(value, np.generic):
        return _encode(value.item())
    if isinstance(value, np.ndarray):
        return {"__array__": [_encode(v) for v in value.astype(np.float64).ravel().tolist()], "shape": list(value.shape)}
    if isinstance(value, (list, tuple)):
        return {"__list__": [_encode(v) for v in value], "tuple": isinstance(value, tuple)}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = {f.name: _encode(getattr(value, f.name)) for f in dataclasses.fields(value) if f.init}
        return {"__dataclass__": f"{type(value).__module__}.{type(value).__qualname__}", "fields": fields}
    if isinstance(value, dict):
        return {"__dict__": {str(k): _encode(v) for k, v in value.items()}}
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ConfigurationError(f"save: cannot describe an argument of type {type(value).__name__} as JSON") from exc
    return _encode(arr)


_DATACLASSES: dict[str, type] = {}


def _known_dataclasses() -> dict[str, type]:
    """The settings and constraint classes a saved controller may hold (loaded here, never by name from the file)."""
    if not _DATACLASSES:
        from convexmpc.control.sqp import SQPSettings

        for cls in (LinearConstraint, SoftConstraints, VariableScaling, OSQPSettings, SQPSettings):
            _DATACLASSES[f"{cls.__module__}.{cls.__qualname__}"] = cls
    return _DATACLASSES


def _decode(value: Any) -> Any:
    if isinstance(value, dict):
        if "__float__" in value:
            return float(value["__float__"])
        if "__array__" in value:
            return np.array([_decode(v) for v in value["__array__"]], dtype=np.float64).reshape(value["shape"])
        if "__list__" in value:
            items = [_decode(v) for v in value["__list__"]]
            return tuple(items) if value.get("tuple") else items
        if "__dataclass__" in value:
            cls = _known_dataclasses().get(value["__dataclass__"])
            if cls is None:
                raise ConfigurationError(f"load: unknown settings class {value['__dataclass__']!r} in the file")
            return cls(**{k: _decode(v) for k, v in value["fields"].items()})
        if "__dict__" in value:
            return {k: _decode(v) for k, v in value["__dict__"].items()}
    return value


def _controller_classes() -> dict[str, type]:
    from convexmpc.control.lmpc import LMPC
    from convexmpc.control.ltvmpc import LTVMPC
    from convexmpc.control.nlmpc import NLMPC, SQPController
    from convexmpc.control.nnmpc import NNMPC

    return {c.__name__: c for c in (LMPC, LTVMPC, NLMPC, NNMPC, SQPController)}


def save_controller(controller: Any, path: str | Path, *, overwrite: bool = True) -> Path:
    """Write ``controller``'s description (class, arguments, model identity) as JSON to ``path``, atomically."""
    name = type(controller).__name__
    if name not in _controller_classes():
        raise ConfigurationError(f"controller: expected one of {sorted(_controller_classes())}, got {name}")
    doc = {
        "format": FORMAT,
        "controller": name,
        "model": model_identity(controller.model),
        "arguments": {k: _encode(v) for k, v in controller.spec.items()},
    }
    return atomic_write_text(path, json.dumps(doc, indent=2) + "\n", overwrite=overwrite)


def load_controller(path: str | Path, model: Model) -> Any:
    """Rebuild the controller saved at ``path`` on ``model``.

    Raises
    ------
    ConfigurationError
        If the file is not a saved controller, or ``model`` differs from the saved model's
        identity (class, dimensions, sampling period, bounds, fingerprint), naming what differs.
    """
    doc = read_json(path)
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ConfigurationError(f"path: {path} is not a saved convexmpc controller (format {FORMAT!r})")
    classes = _controller_classes()
    cls = classes.get(doc.get("controller", ""))
    if cls is None:
        raise ConfigurationError(f"path: {path} names an unknown controller {doc.get('controller')!r}")
    saved = doc.get("model", {})
    here = model_identity(model)
    for key in ("class", "nx", "nu", "dt", "bounds", "fingerprint"):
        if saved.get(key) != here.get(key):
            raise ConfigurationError(
                f"model: does not match the model {path} was saved with: {key} is {here.get(key)!r}, saved {saved.get(key)!r}"
            )
    args = {k: _decode(v) for k, v in doc.get("arguments", {}).items()}
    return cls(model, **args)
