"""Checks that an object satisfies the :class:`~convexmpc.model.protocol.Model` protocol."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from convexmpc.errors import BoundsError, ConfigurationError, DimensionError
from convexmpc.validation import check_positive_int

__all__ = ["check_model"]

FloatArray = NDArray[np.float64]

#: the batching rule every model follows, quoted by the errors of :func:`check_model`
BATCHING_RULE = (
    "the Model protocol is batched: step(x, u) takes x of shape (..., nx) and u of shape (..., nu) and returns "
    "(..., nx); jacobians(x, u) returns (..., nx, nx) and (..., nx, nu) (index states as x[..., i], not x[i]; "
    "see convexmpc.model.protocol)"
)


def check_model(model: Any, name: str = "model") -> None:
    """Check that ``model`` satisfies the :class:`convexmpc.model.protocol.Model` protocol.

    Verifies ``nx``/``nu`` (integers >= 1), ``dt`` (finite, positive), the four bound
    arrays (shapes ``(nx,)``/``(nu,)``, finite input bounds) and the ``step`` and
    ``jacobians`` methods, and names what is missing or wrong.  Then it evaluates the
    model: ``step`` and ``jacobians`` (and ``step_and_jacobians`` where the model has
    one) at one point and at a batch of two points inside the bounds, and checks the
    shapes of what they return, ``(nx,)``, ``(nx, nx)``, ``(nx, nu)`` for the point and
    ``(2, nx)``, ``(2, nx, nx)``, ``(2, nx, nu)`` for the batch, and that each row of the
    batch is the point's own result.  Only shapes and that agreement are checked, not
    the values (a model may return NaN; the controllers handle that at run time).

    Raises
    ------
    ConfigurationError
        If an attribute is missing, ``dt`` is not a positive number, or ``step``/``jacobians``
        raise on a point or on a batch; the message quotes the batching rule.
    DimensionError
        If a bound or a result has the wrong shape, or a batch's rows differ from the
        results of its points (a model that does not batch, say one that reads ``x[0]``
        for the first state); the message gives the shapes and the batching rule.
    BoundsError
        If a bound is NaN or an input bound is infinite.
    """
    for attr in ("nx", "nu", "dt", "x_min", "x_max", "u_min", "u_max", "step", "jacobians"):
        if not hasattr(model, attr):
            raise ConfigurationError(
                f"{name}: expected an object with the Model protocol (nx, nu, dt, x_min, x_max, u_min, u_max, "
                f"step, jacobians); {type(model).__name__} has no '{attr}'"
            )
    nx = check_positive_int(f"{name}.nx", model.nx)
    nu = check_positive_int(f"{name}.nu", model.nu)
    dt = model.dt
    if not (isinstance(dt, (int, float, np.floating)) and np.isfinite(dt) and dt > 0):
        raise ConfigurationError(f"{name}.dt: expected a finite positive sampling period, got {dt!r}")
    for attr, size in (("x_min", nx), ("x_max", nx), ("u_min", nu), ("u_max", nu)):
        arr = np.asarray(getattr(model, attr), dtype=np.float64)
        if arr.shape != (size,):
            raise DimensionError(f"{name}.{attr}: expected shape ({size},), got {arr.shape}")
        if np.isnan(arr).any():
            raise BoundsError(f"{name}.{attr}: expected numbers or +-inf, got NaN")
    for attr in ("u_min", "u_max"):
        if not np.isfinite(np.asarray(getattr(model, attr), dtype=np.float64)).all():
            raise BoundsError(f"{name}.{attr}: expected finite input bounds")
    _check_evaluations(model, name, nx, nu)


def _probe_points(model: Any, nx: int, nu: int) -> tuple[FloatArray, FloatArray]:
    """Two states and two inputs inside the bounds, shapes ``(2, nx)`` and ``(2, nu)``."""
    lo = np.asarray(model.x_min, dtype=np.float64)
    hi = np.asarray(model.x_max, dtype=np.float64)
    both = np.isfinite(lo) & np.isfinite(hi)
    x0 = np.where(both, 0.5 * (lo + hi), np.where(np.isfinite(lo), lo + 1.0, np.where(np.isfinite(hi), hi - 1.0, 0.0)))
    nominal = getattr(model, "nominal_state", None)
    if nominal is not None:
        try:
            cand = np.asarray(nominal, dtype=np.float64)
        except (TypeError, ValueError):
            cand = None
        if cand is not None and cand.shape == (nx,) and np.isfinite(cand).all():
            x0 = cand
    width = np.where(both, hi - lo, 1.0)
    x1 = np.clip(x0 + 0.1 * width, lo, hi)
    u_lo = np.asarray(model.u_min, dtype=np.float64)
    u_hi = np.asarray(model.u_max, dtype=np.float64)
    u0 = 0.5 * (u_lo + u_hi)
    u1 = u_lo + 0.6 * (u_hi - u_lo)
    return np.stack([x0, x1]), np.stack([u0, u1]).reshape(2, nu)


def _call(fn: Callable[..., Any], what: str, batch: bool, x: FloatArray, u: FloatArray) -> Any:
    """``fn(x, u)`` with numpy's warnings silenced; an exception becomes a :class:`ConfigurationError`."""
    try:
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore")
            return fn(x.copy(), u.copy())
    except Exception as exc:
        where = f"a batch of 2 points (x of shape {x.shape}, u of shape {u.shape})" if batch else f"x of shape {x.shape}"
        raise ConfigurationError(f"{what} raised {type(exc).__name__} on {where}: {exc}; {BATCHING_RULE}") from exc


def _shaped(value: Any, what: str, expected: tuple[int, ...]) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DimensionError(
            f"{what}: expected an array of shape {expected}, got {type(value).__name__}; {BATCHING_RULE}"
        ) from exc
    if arr.shape != expected:
        raise DimensionError(f"{what}: expected shape {expected}, got {arr.shape}; {BATCHING_RULE}")
    return arr


def _agree(batch: FloatArray, single: FloatArray) -> bool:
    both = np.isfinite(batch) & np.isfinite(single)
    if not np.array_equal(np.isfinite(batch), np.isfinite(single)):
        return False
    scale = 1.0 + float(np.abs(single[both]).max(initial=0.0))
    return bool(np.allclose(batch[both], single[both], rtol=1e-6, atol=1e-8 * scale))


def _check_evaluations(model: Any, name: str, nx: int, nu: int) -> None:
    """Evaluate ``step``/``jacobians`` on a point and on a batch of two; check shapes and agreement."""
    with np.errstate(all="ignore"):  # the midpoints of infinite bounds, discarded by np.where
        X, U = _probe_points(model, nx, nu)
    calls: list[tuple[str, Callable[..., Any], tuple[tuple[int, ...], ...]]] = [
        ("step", model.step, ((nx,),)),
        ("jacobians", model.jacobians, ((nx, nx), (nx, nu))),
    ]
    fused = getattr(model, "step_and_jacobians", None)
    if callable(fused):
        calls.append(("step_and_jacobians", fused, ((nx,), (nx, nx), (nx, nu))))
    for method, fn, shapes in calls:
        what = f"{name}.{method}"
        singles = []
        for i in range(2):
            out = _call(fn, what, False, X[i], U[i])
            parts = (out,) if len(shapes) == 1 else _parts(out, what, len(shapes))
            singles.append([_shaped(p, f"{what}(x, u) for x of shape ({nx},)", s) for p, s in zip(parts, shapes, strict=True)])
        out = _call(fn, what, True, X, U)
        parts = (out,) if len(shapes) == 1 else _parts(out, what, len(shapes))
        for n, (p, s) in enumerate(zip(parts, shapes, strict=True)):
            label = f"{what} on a batch of 2 points" + (f" (result {n})" if len(shapes) > 1 else "")
            arr = _shaped(p, label, (2, *s))
            for i in range(2):
                if not _agree(arr[i], singles[i][n]):
                    raise DimensionError(
                        f"{label}: row {i} differs from {method} at that point alone (largest difference "
                        f"{float(np.nanmax(np.abs(arr[i] - singles[i][n]))):.3g}); {BATCHING_RULE}"
                    )


def _parts(out: Any, what: str, n: int) -> tuple[Any, ...]:
    if not isinstance(out, (tuple, list)) or len(out) != n:
        raise DimensionError(f"{what}: expected a tuple of {n} arrays, got {type(out).__name__}")
    return tuple(out)
