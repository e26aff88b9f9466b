"""Neural-network MPC (paper implementation 4): the SQP core on the trained network."""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import ConfigurationError
from convexmpc.osqp_backend import OSQPSettings
from convexmpc.problem import SoftConstraints
from convexmpc.qp_controller import WarmStart
from convexmpc.solution import Solution
from convexmpc.sqp import SQPSettings
from convexmpc.sqp_controller import SQPController
from convexmpc.targets import steady_target

__all__ = ["NNMPC"]

FloatArray = NDArray[np.float64]
Target = Literal["given", "model"]


class NNMPC(SQPController):
    """NN-MPC: :class:`~convexmpc.SQPController` with a trained network as the prediction model.

    The NLP, the SQP iterations and the terminal weight (``P - A^T P A = Q`` with ``A`` the
    network's Jacobian at the measured state) are those of :class:`~convexmpc.NLMPC`; only
    the model differs.  Use :class:`nn.NetworkModel` (numpy Jacobians by default) or any
    model of the protocol.

    Parameters
    ----------
    model
        The network as a model (``nn.NetworkModel``).
    horizon, Q, R, P, sqp, settings, warm_start, soft
        As :class:`~convexmpc.sqp_controller.SQPController`.
    target
        ``"given"`` (default, the paper): track the ``x_ref, u_ref`` passed to :meth:`step`
        (Table 3, from the Torricelli static model).  ``"model"``: keep the set-points
        ``x_ref[0], x_ref[1]`` (h1, h2) and replace the other references by the network's
        own equilibrium (:func:`convexmpc.targets.steady_target`: Newton on
        ``f_NN(x, u) = x`` from the given references; where that fails or leaves the bounds,
        the closest equilibrium within them), so a network whose steady states differ from
        Torricelli's is not pulled towards the wrong h3, h4, u.
    """

    def __init__(
        self,
        model: object,
        horizon: int = 5,
        Q: ArrayLike | None = None,
        R: ArrayLike | None = None,
        P: ArrayLike | None = None,
        *,
        target: Target = "given",
        sqp: SQPSettings | None = None,
        settings: OSQPSettings | None = None,
        warm_start: WarmStart = "shift",
        soft: SoftConstraints | None = SoftConstraints(),  # noqa: B008 - frozen, immutable default
    ) -> None:
        if target not in ("given", "model"):
            raise ConfigurationError(f"target: expected 'given' or 'model', got {target!r}")
        self.target = target
        self._targets: dict[bytes, tuple[FloatArray, FloatArray]] = {}
        super().__init__(model, horizon, Q, R, P, sqp=sqp, settings=settings, warm_start=warm_start, soft=soft)

    def model_target(self, x_ref: ArrayLike, u_ref: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """The network's equilibrium with h1, h2 = ``x_ref[0], x_ref[1]`` (cached per reference)."""
        xr = np.asarray(x_ref, dtype=np.float64)
        ur = np.asarray(u_ref, dtype=np.float64)
        key = xr.tobytes() + ur.tobytes()
        hit = self._targets.get(key)
        if hit is None:
            xs, us, _exact = steady_target(self.model, xr[:2], np.zeros(xr.size), (xr, ur))
            hit = (xs, us)
            self._targets[key] = hit
        return hit

    def step(self, x: ArrayLike, x_ref: ArrayLike, u_ref: ArrayLike) -> Solution:
        """As :meth:`convexmpc.NLMPC.step`; with ``target="model"`` constant references are replaced first."""
        if self.target == "model":
            x_ref, u_ref = self.model_target(x_ref, u_ref)
        return super().step(x, x_ref, u_ref)
