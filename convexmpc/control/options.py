"""What every controller takes, validated once: :class:`ControllerConfig`.

The four controllers (:class:`~convexmpc.LMPC`, :class:`~convexmpc.LTVMPC`,
:class:`~convexmpc.NLMPC`, :class:`~convexmpc.NNMPC`) accept the keywords of
:class:`MPCOptions` beside the model and the horizon; :meth:`ControllerConfig.build` checks
them all in one place and names the argument that is wrong.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, TypedDict

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.control.constraints import LinearConstraint, SoftConstraints, VariableScaling
from convexmpc.control.problem import MPCProblem, as_outputs, as_weight
from convexmpc.errors import ConfigurationError, DimensionError
from convexmpc.model.check import check_model
from convexmpc.model.protocol import Model
from convexmpc.qp.osqp_backend import OSQPSettings
from convexmpc.validation import as_vector

__all__ = ["DEFAULT_SOFT", "Backend", "ControllerConfig", "MPCOptions", "WarmStart", "choose_backend"]

FloatArray = NDArray[np.float64]

#: ``"shift"``: the previous solution shifted one stage; ``"previous"``: as it was; ``"none"``: cold.
WarmStart = Literal["shift", "previous", "none"]

#: ``"osqp"``: the sparse QP and OSQP; ``"daqp"``: the condensed QP and DAQP; ``"auto"``: :func:`choose_backend`.
Backend = Literal["osqp", "daqp", "auto"]

#: Soft state bounds unless ``soft=None`` is passed (a state outside its bounds still gets a plan).
DEFAULT_SOFT = SoftConstraints()


class MPCOptions(TypedDict, total=False):
    """Keyword arguments every controller accepts.

    Attributes
    ----------
    Q, R : array_like
        Stage weights, symmetric positive semi-definite (``R`` definite), shapes ``(nx, nx)``
        and ``(nu, nu)`` or their diagonals; default the paper's ``Q = I``, ``R = 0.01 I``.
    P : array_like or None
        Fixed terminal weight ``(nx, nx)``; None: each controller's own rule (the discrete
        Lyapunov equation ``P - A^T P A = Q`` for its linearisation).
    soft : SoftConstraints or None
        Soft state bounds (default :class:`~convexmpc.control.problem.SoftConstraints`);
        None for hard state bounds.
    settings : OSQPSettings or None
        Settings of the QP solver (None: the defaults).
    warm_start : {"shift", "previous", "none"}
        Warm start of each step's first QP.
    outputs : array_like or None
        ``C``, ``(ny, nx)``: the tracked outputs ``y = C x`` (default every state); ``Q`` is
        then ``(ny, ny)`` and :meth:`~convexmpc.control.controller.MPCController.step` takes output references.
    du_weight : array_like or None
        ``S``, ``(nu, nu)`` or a diagonal: the weight of the input rate ``u_k - u_{k-1}``.
    du_min, du_max : array_like or None
        Limits of the input rate (hard; ``(nu,)`` or scalars).
    constraints : sequence of LinearConstraint
        General linear constraints ``lower <= E x_k + F u_k <= upper``.
    terminal : None, "equality" or LinearConstraint
        ``x_N = x_s``, or a polytope on ``x_N``.
    backend : {"osqp", "daqp", "auto"}
        The QP form and solver: ``"osqp"`` (default) the sparse QP (states and inputs) and
        OSQP; ``"daqp"`` the condensed QP (inputs and slacks only) and DAQP's dual active-set
        method, exact and fastest for short horizons and few states; ``"auto"`` picks one by
        the rule of :func:`choose_backend` (the condensed form only for LMPC's fixed dynamics).
    x_setup : array_like or None
        The state ``(nx,)`` at which the QP is set up (LMPC's model is this linearisation,
        and it fixes OSQP's equilibration of LMPC's QP).  Default: the model's
        ``nominal_state``; without one, the SQP controllers set up at the first measured
        state and the others at the middle of the finite state bounds.
    scaling : VariableScaling, "auto" or None
        Solve the QP in scaled variables (:class:`~convexmpc.VariableScaling`): given
        magnitudes, or ``"auto"`` from the bounds and the setup state
        (:meth:`~convexmpc.VariableScaling.auto`).  None (the default): the model's units
        (OSQP still equilibrates the data internally).  Use it when states or inputs differ
        by orders of magnitude.  It applies to the sparse form (OSQP): with ``backend="auto"``
        it selects that form, with ``backend="daqp"`` it is refused.
    """

    Q: ArrayLike | None
    R: ArrayLike | None
    P: ArrayLike | None
    soft: SoftConstraints | None
    settings: OSQPSettings | None
    warm_start: WarmStart
    outputs: ArrayLike | None
    du_weight: ArrayLike | None
    du_min: ArrayLike | None
    du_max: ArrayLike | None
    constraints: Sequence[LinearConstraint]
    terminal: str | LinearConstraint | None
    backend: Backend
    x_setup: ArrayLike | None
    scaling: VariableScaling | Literal["auto"] | None


_OPTION_NAMES = frozenset(MPCOptions.__annotations__)


def _optional_vector(value: ArrayLike | None) -> FloatArray | None:
    """``value`` as a float array (checked by the problem), None kept."""
    if value is None:
        return None
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DimensionError(f"du_min/du_max: expected numbers, got {value!r}") from exc


#: Largest condensed QP (variables: inputs and slacks) ``"auto"`` gives to DAQP.
AUTO_MAX_VARIABLES = 60
#: Largest ``N nx`` (states eliminated) ``"auto"`` condenses.
AUTO_MAX_STATES = 200


def choose_backend(problem: MPCProblem, *, time_varying: bool = False) -> Literal["osqp", "daqp"]:
    """The backend of ``backend="auto"``: ``"daqp"`` for small condensed QPs of fixed dynamics, else ``"osqp"``.

    The condensed QP has ``n_v = N nu + n_slack`` variables and a dense Hessian: DAQP's
    factorisation costs ``O(n_v^3)`` whenever the dynamics or the terminal weight change,
    condensing ``O(N^2 nx^2 nu)``; the sparse QP grows only linearly with ``N``.  The rule
    (from the measurements in ``benchmarks/README.md``): condense when ``n_v <= 60`` and
    ``N nx <= 200``, and only for fixed dynamics.  The condensed form is faster well beyond
    that on well-conditioned systems (on the scaling study's stable random systems up to
    ``N nu`` of 140-350), but its Hessian ``Γᵀ H_X Γ`` inherits the growth of ``A^N``: for an
    unstable system over a long horizon (spectral radius 1.1, ``N = 100``, condition number
    2e16) DAQP returned a plan marked solved that was not the optimum.  The small bound keeps
    ``"auto"`` where neither happens, and a controller with ``"auto"`` takes the sparse form
    when the condensed Hessian's condition number exceeds
    :data:`~convexmpc.control.condensed_qp.MAX_CONDITION`.  With dynamics that change every step or
    SQP iteration (``time_varying``: LTV-MPC, NLMPC, NN-MPC) the condensing and the dense
    factorisation cost more than OSQP's sparse refactorisation: 18-36 % slower on the
    quadruple tank, 3-35 times on the chain of masses.
    """
    if time_varying:
        return "osqp"
    nv = problem.horizon * problem.nu + problem.n_slack
    if nv <= AUTO_MAX_VARIABLES and problem.horizon * problem.nx <= AUTO_MAX_STATES:
        return "daqp"
    return "osqp"


@dataclass(frozen=True, eq=False)
class ControllerConfig:
    """The validated configuration of a controller.

    Attributes
    ----------
    problem : MPCProblem
        Dimensions, horizon, weights, bounds and softening.
    P : ndarray or None
        The fixed terminal weight, symmetrised; None for the controller's own rule.
    settings : OSQPSettings
        QP solver settings.
    warm_start : str
        ``"shift"``, ``"previous"`` or ``"none"``.
    backend : str
        ``"osqp"`` or ``"daqp"`` (``"auto"`` resolved by :func:`choose_backend`).
    x_setup : ndarray or None
        The setup state given by the user.
    scaling : VariableScaling, "auto" or None
        The QP's variable scaling as given (checked against the dimensions).
    auto_backend : bool
        ``backend="auto"`` was asked for: a condensed QP whose Hessian is too ill-conditioned
        for DAQP (:data:`~convexmpc.control.condensed_qp.MAX_CONDITION`) is set up in the
        sparse form instead, and ``backend`` then reads ``"osqp"``.
    """

    problem: MPCProblem
    P: FloatArray | None
    settings: OSQPSettings
    warm_start: WarmStart
    backend: Literal["osqp", "daqp"] = "osqp"
    x_setup: FloatArray | None = None
    scaling: VariableScaling | Literal["auto"] | None = None
    auto_backend: bool = False

    @classmethod
    def build(cls, model: Model, horizon: int, options: MPCOptions, *, time_varying: bool = False) -> ControllerConfig:
        """Check ``model`` and every option and return the configuration.

        ``time_varying``: the controller writes new dynamics every step (for ``backend="auto"``,
        :func:`choose_backend`).

        Raises
        ------
        ConfigurationError, DimensionError, WeightError, BoundsError
            Naming the argument that is wrong and what was expected.
        """
        unknown = sorted(set(options) - _OPTION_NAMES)
        if unknown:
            raise ConfigurationError(
                f"{unknown[0]}: not an option of the controllers; expected one of {', '.join(sorted(_OPTION_NAMES))}"
            )
        check_model(model)
        warm_start = options.get("warm_start", "shift")
        if warm_start not in ("shift", "previous", "none"):
            raise ConfigurationError(f"warm_start: expected 'shift', 'previous' or 'none', got {warm_start!r}")
        backend = options.get("backend", "osqp")
        if backend not in ("osqp", "daqp", "auto"):
            raise ConfigurationError(f"backend: expected 'osqp', 'daqp' or 'auto', got {backend!r}")
        settings = options.get("settings")
        if settings is not None and not isinstance(settings, OSQPSettings):
            raise ConfigurationError(f"settings: expected an OSQPSettings instance or None, got {type(settings).__name__}")
        nx, nu = int(model.nx), int(model.nu)
        Q = options.get("Q")
        R = options.get("R")
        outputs = options.get("outputs")
        C = as_outputs(outputs, nx)
        ny = C.shape[0]
        du_weight = options.get("du_weight")
        problem = MPCProblem(
            nx=nx,
            nu=nu,
            horizon=horizon,
            Q=np.eye(ny) if Q is None else as_weight("Q", Q, ny, strict=False),
            R=0.01 * np.eye(nu) if R is None else as_weight("R", R, nu, strict=True),
            x_min=model.x_min,
            x_max=model.x_max,
            u_min=model.u_min,
            u_max=model.u_max,
            soft=options.get("soft", DEFAULT_SOFT),
            outputs=None if outputs is None else C,
            du_weight=None if du_weight is None else as_weight("du_weight", du_weight, nu, strict=False),
            du_min=_optional_vector(options.get("du_min")),
            du_max=_optional_vector(options.get("du_max")),
            constraints=tuple(options.get("constraints", ())),
            terminal=options.get("terminal"),
        )
        P = options.get("P")
        x_setup = options.get("x_setup")
        if x_setup is not None:
            x_setup = as_vector("x_setup", x_setup, nx).copy()
        scaling = options.get("scaling")
        if isinstance(scaling, VariableScaling):
            if scaling.x.shape != (nx,) or scaling.u.shape != (nu,):
                raise DimensionError(
                    f"scaling: expected magnitudes of shapes x ({nx},) and u ({nu},), got {scaling.x.shape} and {scaling.u.shape}"
                )
        elif scaling is not None and not (isinstance(scaling, str) and scaling == "auto"):
            raise ConfigurationError(f"scaling: expected a VariableScaling, 'auto' or None, got {scaling!r}")
        if scaling is not None and backend == "daqp":
            raise ConfigurationError("scaling: the variable scaling is for the sparse QP and OSQP; use backend='osqp' or 'auto'")
        return cls(
            problem=problem,
            P=None if P is None else problem.check_terminal(P),
            settings=settings or OSQPSettings(),
            warm_start=warm_start,
            backend=("osqp" if scaling is not None else choose_backend(problem, time_varying=time_varying))
            if backend == "auto"
            else backend,
            x_setup=x_setup,
            scaling=scaling,
            auto_backend=backend == "auto",
        )
