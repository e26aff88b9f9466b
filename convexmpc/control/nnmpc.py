"""Neural-network MPC (paper implementation 4): the SQP core on the trained network."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from typing_extensions import Unpack

from convexmpc.control.nlmpc import SQPController
from convexmpc.control.options import MPCOptions
from convexmpc.control.solution import Solution
from convexmpc.control.sqp import SQPSettings
from convexmpc.errors import ConfigurationError
from convexmpc.model.linearization import steady_input
from convexmpc.model.protocol import Model
from convexmpc.targets.setpoint import steady_target
from convexmpc.targets.steady import Controlled
from convexmpc.validation import as_trajectory

__all__ = ["NNMPC"]

FloatArray = NDArray[np.float64]
Target = Literal["given", "model"]

#: Number of references whose ``target="model"`` equilibrium :class:`NNMPC` keeps.
TARGET_CACHE = 64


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
    horizon, sqp
        As :class:`~convexmpc.control.nlmpc.SQPController`.
    target
        ``"given"`` (default, the paper): track the ``x_ref, u_ref`` passed to :meth:`step`
        (Table 3, from the Torricelli static model).  ``"model"``: keep the set-points of the
        controlled variables ``C x_ref`` and replace the references by the network's own
        equilibrium (:func:`convexmpc.targets.setpoint.steady_target`: Newton on
        ``f_NN(x, u) = x``, ``C x = C x_ref`` from the given references; where that fails or
        leaves the bounds, the closest equilibrium within them), so a network whose steady
        states differ from the static model's is not pulled towards the wrong ones.
    controlled
        The controlled variables of ``target="model"``: state indices (``(0, 1)``: h1, h2
        of the quadruple tank) or an ``(nc, nx)`` matrix; default every state.
    **options
        As :class:`~convexmpc.LMPC` (:class:`~convexmpc.control.options.MPCOptions`).

    Notes
    -----
    The default QP Hessian is ``"exact"`` (the network's analytic second derivatives,
    convexified per stage, with the filter line search): on the fine plant over the paper's
    schedule it takes 1.40 QPs per step on average (p99 3, max 22, none at the cap) where
    Gauss-Newton takes 3.04 with the merit line search (p99 31, max 198, 2 steps at the
    cap) and worse with the filter (18 steps at the cap); the curvature of the network's SiLU layers is what
    Gauss-Newton leaves out.  See ``docs/how-to/sqp.md``.
    """

    #: The QP Hessian when ``sqp.hessian`` is None (measured: see the class notes).
    default_hessian = "exact"

    def __init__(
        self,
        model: Model,
        horizon: int = 5,
        *,
        target: Target = "given",
        controlled: ArrayLike | Sequence[int] | None = None,
        sqp: SQPSettings | None = None,
        **options: Unpack[MPCOptions],
    ) -> None:
        if target not in ("given", "model"):
            raise ConfigurationError(f"target: expected 'given' or 'model', got {target!r}")
        self.target = target
        self._targets: OrderedDict[bytes, tuple[FloatArray, FloatArray]] = OrderedDict()
        super().__init__(model, horizon, sqp=sqp, **options)
        self._spec.update(target=target, controlled=controlled)
        #: the controlled variables of ``target="model"``
        self.controlled = Controlled.of(controlled, self.problem.nx)

    def model_target(self, x_ref: ArrayLike, u_ref: ArrayLike | None = None) -> tuple[FloatArray, FloatArray]:
        """The network's equilibrium with ``C x = C x_ref`` (a preview: its last row), the last :data:`TARGET_CACHE` cached.

        ``u_ref`` (its first row for a preview) seeds the search; without it, the input that
        best holds ``x_ref`` at rest.
        """
        pr = self.problem
        xr = as_trajectory("x_ref", x_ref, self.horizon + 1, pr.nx)[-1]
        if u_ref is None:
            ur = steady_input(self.model, np.clip(xr, pr.x_min, pr.x_max))
        else:
            ur = np.clip(as_trajectory("u_ref", u_ref, self.horizon, pr.nu)[0], pr.u_min, pr.u_max)
        key = xr.tobytes() + ur.tobytes()
        hit = self._targets.get(key)
        if hit is None:
            C = self.controlled
            xs, us, _exact = steady_target(self.model, C, C.matrix @ xr, np.zeros(xr.size), (xr, ur))
            hit = (xs, us)
            self._targets[key] = hit
            if len(self._targets) > TARGET_CACHE:
                self._targets.popitem(last=False)
        else:
            self._targets.move_to_end(key)
        return hit

    def step(
        self,
        x: ArrayLike,
        y_ref: ArrayLike | None = None,
        u_ref: ArrayLike | None = None,
        *,
        d: ArrayLike | None = None,
        x_ref: ArrayLike | None = None,
    ) -> Solution:
        """As :meth:`convexmpc.NLMPC.step`; with ``target="model"`` the references are replaced by the equilibrium first."""
        if self.target == "model":
            y_ref, u_ref = self.model_target(x_ref if y_ref is None else y_ref, u_ref)  # type: ignore[arg-type]
            x_ref = None
        return super().step(x, y_ref, u_ref, d=d, x_ref=x_ref)
