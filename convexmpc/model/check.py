"""Checks that an object satisfies the :class:`~convexmpc.model.protocol.Model` protocol."""

from __future__ import annotations

from typing import Any

import numpy as np

from convexmpc.errors import BoundsError, ConfigurationError, DimensionError
from convexmpc.validation import check_positive_int

__all__ = ["check_model"]


def check_model(model: Any, name: str = "model") -> None:
    """Check that ``model`` satisfies the :class:`convexmpc.model.protocol.Model` protocol.

    Verifies ``nx``/``nu`` (integers >= 1), ``dt`` (finite, positive), the four bound
    arrays (shapes ``(nx,)``/``(nu,)``, finite input bounds) and the ``step`` and
    ``jacobians`` methods, and names what is missing or wrong.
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
