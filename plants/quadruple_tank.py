r"""The Torricelli quadruple tank (paper eqs. 10-13, Table 1 parameters).

Levels ``h = (h1, h2, h3, h4)`` in metres, pump flows ``q = (qa, qb)`` in m³/h.  Pump a
feeds tank 1 (fraction ``gamma_a``) and tank 4 (the rest); pump b feeds tank 2
(``gamma_b``) and tank 3 (the rest); tank 3 drains into tank 1, tank 4 into tank 2.

.. math::

    S \dot h_1 &= -a_1 \sqrt{2 g h_1} + a_3 \sqrt{2 g h_3} + \gamma_a q_a / 3600 \\
    S \dot h_2 &= -a_2 \sqrt{2 g h_2} + a_4 \sqrt{2 g h_4} + \gamma_b q_b / 3600 \\
    S \dot h_3 &= -a_3 \sqrt{2 g h_3} + (1 - \gamma_b) q_b / 3600 \\
    S \dot h_4 &= -a_4 \sqrt{2 g h_4} + (1 - \gamma_a) q_a / 3600

Near-empty tanks: ``sqrt(h)`` is replaced below ``h_reg`` (1 mm by default) by the
quadratic ``h (3 h_reg - h) / (2 h_reg^1.5)``, which matches value and slope at ``h_reg``
and is 0 at 0, and continued linearly below 0.  The right-hand side is therefore C¹
everywhere, finite Jacobians exist at and below zero, and nothing produces NaN.  The
change is invisible above 1 mm, far below the 0.2 m lower bound.

The discrete step over ``dt`` (5 s) is classical Runge-Kutta 4 with ``substeps``
sub-intervals; its Jacobians are propagated through the RK4 stages analytically.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import BoundsError, ConfigurationError, DimensionError, NotFiniteError
from convexmpc.model.second_order import rk4_weighted_hessians

__all__ = ["NOMINAL_LEVELS", "QuadrupleTank", "TankParameters"]

FloatArray = NDArray[np.float64]

#: The paper's nominal linearisation point h0 (section 5.2), metres.
NOMINAL_LEVELS: tuple[float, float, float, float] = (0.65, 0.66, 0.65, 0.66)


def _tuple(value: ArrayLike, n: int, name: str) -> tuple[float, ...]:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.size == 1:
        arr = np.repeat(arr, n)
    if arr.shape != (n,):
        raise DimensionError(f"{name}: expected {n} values, got {arr.size}")
    if not np.isfinite(arr).all():
        raise NotFiniteError(f"{name}: expected finite values, got {arr.tolist()}")
    return tuple(float(v) for v in arr)


@dataclass(frozen=True)
class TankParameters:
    """Physical parameters of the quadruple tank (defaults: paper Table 1).

    Attributes
    ----------
    S : float
        Cross-section of every tank, m².
    a : tuple of 4 floats
        Outlet orifice areas of tanks 1-4, m².
    gamma_a, gamma_b : float
        Three-way valve splits: fraction of pump a going to tank 1, of pump b to tank 2.
    g : float
        Gravitational acceleration, m/s².
    h_min, h_max : tuple of 4 floats
        Level bounds used as state constraints, m.
    q_min, q_max : tuple of 2 floats
        Pump flow bounds, m³/h.
    h_reg : float
        Level below which ``sqrt`` is regularised (see module docstring), m.
    """

    S: float = 0.06
    a: tuple[float, float, float, float] = (1.31e-4, 1.51e-4, 9.27e-5, 8.82e-5)
    gamma_a: float = 0.3
    gamma_b: float = 0.4
    g: float = 9.81
    h_min: tuple[float, float, float, float] = (0.2, 0.2, 0.2, 0.2)
    h_max: tuple[float, float, float, float] = (1.36, 1.36, 1.30, 1.30)
    q_min: tuple[float, float] = (0.0, 0.0)
    q_max: tuple[float, float] = (3.26, 4.0)
    h_reg: float = 1e-3

    def __post_init__(self) -> None:
        """Check the fields; an error names the field and what it expects."""
        for name, n in (("a", 4), ("h_min", 4), ("h_max", 4), ("q_min", 2), ("q_max", 2)):
            object.__setattr__(self, name, _tuple(getattr(self, name), n, name))
        for name in ("S", "g", "h_reg"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise BoundsError(f"{name}: expected a finite positive number, got {val!r}")
        if min(self.a) <= 0:
            raise BoundsError(f"a: expected positive orifice areas, got {self.a}")
        for name in ("gamma_a", "gamma_b"):
            val = getattr(self, name)
            if not (0.0 <= val <= 1.0):
                raise BoundsError(f"{name}: expected a valve split in [0, 1], got {val!r}")
        if any(lo >= hi for lo, hi in zip(self.h_min, self.h_max, strict=False)):
            raise BoundsError(f"h_min/h_max: expected h_min < h_max, got {self.h_min} and {self.h_max}")
        if any(lo >= hi for lo, hi in zip(self.q_min, self.q_max, strict=False)):
            raise BoundsError(f"q_min/q_max: expected q_min < q_max, got {self.q_min} and {self.q_max}")


def _readonly(values: tuple[float, ...]) -> FloatArray:
    arr = np.array(values, dtype=np.float64)
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, eq=False)
class QuadrupleTank:
    """Torricelli model of the quadruple tank, discretised by RK4 over ``dt``.

    Parameters
    ----------
    params
        Physical parameters (paper Table 1 by default).
    dt
        Sampling period of :meth:`step`, seconds (paper: 5 s).
    substeps
        Number of RK4 sub-intervals per ``dt``.  One is accurate to ~1e-9 m per 5 s step
        at the paper's operating points (time constants above 100 s).

    Examples
    --------
    >>> plant = QuadrupleTank()
    >>> x_ss, u_ss = plant.steady_state(0.5, 0.75)
    >>> np.round(u_ss, 3)
    array([2.201, 1.361])
    """

    params: TankParameters = field(default_factory=TankParameters)
    dt: float = 5.0
    substeps: int = 1

    nx: int = field(default=4, init=False)
    nu: int = field(default=2, init=False)

    def __post_init__(self) -> None:
        """Check the fields; an error names the field and what it expects."""
        if not isinstance(self.params, TankParameters):
            raise ConfigurationError(f"params: expected TankParameters, got {type(self.params).__name__}")
        if not (isinstance(self.dt, (int, float)) and math.isfinite(self.dt) and self.dt > 0):
            raise ConfigurationError(f"dt: expected a finite positive number of seconds, got {self.dt!r}")
        if isinstance(self.substeps, bool) or not isinstance(self.substeps, int) or self.substeps < 1:
            raise ConfigurationError(f"substeps: expected an integer >= 1, got {self.substeps!r}")
        p = self.params
        s = p.S
        # dh/dt = (k * phi(h)) @ M.T + q @ Bc.T, with k_i = a_i sqrt(2 g).
        m = np.array([[-1.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 1.0], [0.0, 0.0, -1.0, 0.0], [0.0, 0.0, 0.0, -1.0]]) / s
        bc = np.array([[p.gamma_a, 0.0], [0.0, p.gamma_b], [0.0, 1.0 - p.gamma_b], [1.0 - p.gamma_a, 0.0]]) / (3600.0 * s)
        k = np.array(p.a) * math.sqrt(2.0 * p.g)
        e46 = np.hstack([np.eye(4), np.zeros((4, 2))])
        b46 = np.hstack([np.zeros((4, 4)), bc])
        h = self.dt / self.substeps  # the Runge-Kutta step
        for name, arr in (
            ("_m", m),
            ("_mt", m.T.copy()),
            ("_bc", bc),
            ("_bct", bc.T.copy()),
            ("_k", k),
            ("_half_k", 0.5 * k),
            ("_e46", e46),
            ("_e46_half", 0.5 * h * e46),
            ("_eb_half", e46 + 0.5 * h * b46),
            ("_eb_full", e46 + h * b46),
        ):
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "_x_min", _readonly(p.h_min))
        object.__setattr__(self, "_x_max", _readonly(p.h_max))
        object.__setattr__(self, "_u_min", _readonly(p.q_min))
        object.__setattr__(self, "_u_max", _readonly(p.q_max))

    # -- bounds ---------------------------------------------------------------------
    @property
    def nominal_state(self) -> FloatArray:
        """The paper's nominal linearisation point h0 = (0.65, 0.66, 0.65, 0.66) m."""
        return _readonly(NOMINAL_LEVELS)

    @property
    def x_min(self) -> FloatArray:
        """Lower level bounds (m), shape (4,)."""
        return self._x_min  # type: ignore[attr-defined, no-any-return]

    @property
    def x_max(self) -> FloatArray:
        """Upper level bounds (m), shape (4,)."""
        return self._x_max  # type: ignore[attr-defined, no-any-return]

    @property
    def u_min(self) -> FloatArray:
        """Lower pump-flow bounds (m³/h), shape (2,)."""
        return self._u_min  # type: ignore[attr-defined, no-any-return]

    @property
    def u_max(self) -> FloatArray:
        """Upper pump-flow bounds (m³/h), shape (2,)."""
        return self._u_max  # type: ignore[attr-defined, no-any-return]

    # -- continuous dynamics -----------------------------------------------------------
    def _phi(self, h: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Regularised sqrt(h) and its derivative (plain sqrt when every level is above h_reg)."""
        eps = self.params.h_reg
        if h.min() >= eps:
            root = np.sqrt(h)
            return root, 0.5 / root
        root = np.sqrt(np.maximum(h, eps))
        quad = h * (3.0 * eps - h) / (2.0 * eps**1.5)
        lin = 1.5 * h / math.sqrt(eps)
        phi = np.where(h >= eps, root, np.where(h >= 0.0, quad, lin))
        dphi = np.where(h >= eps, 0.5 / root, np.where(h >= 0.0, (3.0 * eps - 2.0 * h) / (2.0 * eps**1.5), 1.5 / math.sqrt(eps)))
        return phi, dphi

    def _f(self, x: FloatArray, bu: FloatArray) -> FloatArray:
        """Derivative for levels ``x`` and the input term ``bu = u @ Bc.T`` (precomputed per step)."""
        phi, _ = self._phi(x)
        return (phi * self._k) @ self._mt + bu  # type: ignore[attr-defined, no-any-return]

    def _f_jac(self, x: FloatArray, bu: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Derivative and its state Jacobian ``M diag(k phi'(x))``."""
        if x.min() >= self.params.h_reg:  # plain sqrt: the usual case, fewer operations
            root = np.sqrt(x)
            f = (root * self._k) @ self._mt + bu  # type: ignore[attr-defined]
            return f, self._m * (self._half_k / root)[..., None, :]  # type: ignore[attr-defined]
        phi, dphi = self._phi(x)
        f = (phi * self._k) @ self._mt + bu  # type: ignore[attr-defined]
        a = self._m * (dphi * self._k)[..., None, :]  # type: ignore[attr-defined]
        return f, a

    def _check(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
        xa = np.asarray(x, dtype=np.float64)
        ua = np.asarray(u, dtype=np.float64)
        if xa.shape[-1:] != (4,):
            raise DimensionError(f"x: expected shape (..., 4) of tank levels in m, got {xa.shape}")
        if ua.shape[-1:] != (2,):
            raise DimensionError(f"u: expected shape (..., 2) of pump flows in m³/h, got {ua.shape}")
        if xa.shape[:-1] != ua.shape[:-1]:
            try:
                np.broadcast_shapes(xa.shape[:-1], ua.shape[:-1])
            except ValueError as exc:
                raise DimensionError(f"x, u: leading shapes {xa.shape[:-1]} and {ua.shape[:-1]} do not broadcast") from exc
        if not (np.isfinite(xa).all() and np.isfinite(ua).all()):
            raise NotFiniteError("x, u: expected finite levels and flows, got NaN or inf")
        return xa, ua

    def derivatives(self, x: ArrayLike, u: ArrayLike) -> FloatArray:
        """Time derivative of the levels, m/s (paper eqs. 10-13); batched over leading axes."""
        xa, ua = self._check(x, u)
        return self._f(xa, ua @ self._bct)  # type: ignore[attr-defined]

    def continuous_jacobians(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Jacobians ``(df/dh, df/dq)`` of the continuous dynamics, in 1/s and m/s per m³/h."""
        xa, ua = self._check(x, u)
        _, a = self._f_jac(xa, ua @ self._bct)  # type: ignore[attr-defined]
        if xa.ndim == 1 and ua.ndim == 1:
            return a, self._bc.copy()  # type: ignore[attr-defined]
        batch = np.broadcast_shapes(xa.shape[:-1], ua.shape[:-1])
        return np.broadcast_to(a, (*batch, 4, 4)).copy(), np.broadcast_to(self._bc, (*batch, 4, 2)).copy()  # type: ignore[attr-defined]

    def derivatives_and_jacobians(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(derivatives, df/dh, df/dq)`` in one evaluation (used by the ZOH linearisation)."""
        xa, ua = self._check(x, u)
        f, a = self._f_jac(xa, ua @ self._bct)  # type: ignore[attr-defined]
        batch = np.broadcast_shapes(xa.shape[:-1], ua.shape[:-1])
        if not batch:
            return f, a, self._bc.copy()  # type: ignore[attr-defined]
        return (
            np.broadcast_to(f, (*batch, 4)).copy(),
            np.broadcast_to(a, (*batch, 4, 4)).copy(),
            np.broadcast_to(self._bc, (*batch, 4, 2)).copy(),  # type: ignore[attr-defined]
        )

    # -- discrete step (RK4) -----------------------------------------------------------------
    def step(self, x: ArrayLike, u: ArrayLike) -> FloatArray:
        """Levels after ``dt`` seconds under constant flows ``u`` (RK4); batched."""
        xa, ua = self._check(x, u)
        bu = ua @ self._bct  # type: ignore[attr-defined]
        h = self.dt / self.substeps
        for _ in range(self.substeps):
            k1 = self._f(xa, bu)
            k2 = self._f(xa + 0.5 * h * k1, bu)
            k3 = self._f(xa + 0.5 * h * k2, bu)
            k4 = self._f(xa + h * k3, bu)
            xa = xa + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return xa

    def step_and_jacobians(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Return ``(step(x, u), d step/dx, d step/du)``, the Jacobians exact for the RK4 map.

        The stage sensitivities ``D_i = d k_i / d(x, u)`` are carried as one ``(4, 6)``
        matrix per point (state and input columns together).  With ``A_i`` the state
        Jacobian of the right-hand side at stage ``i``, ``E = [I | 0]`` and
        ``B_0 = [0 | B_c]``: ``D_1 = A_1 E + B_0`` and ``D_i = A_i (E + c_i D_{i-1}) + B_0``
        (``c = h/2, h/2, h``), so the substep's map has the derivative
        ``E + h/6 (D_1 + 2 D_2 + 2 D_3 + D_4) = E + h B_0 + h/6 (T_1 + 2 T_2 + 2 T_3 + T_4)``
        with ``T_i = D_i - B_0``; the constant parts ``E + c B_0`` are precomputed.
        """
        xa, ua = self._check(x, u)
        if xa.shape[:-1] != ua.shape[:-1]:
            xa = np.broadcast_to(xa, (*np.broadcast_shapes(xa.shape[:-1], ua.shape[:-1]), 4))
        bu = ua @ self._bct  # type: ignore[attr-defined]
        h = self.dt / self.substeps
        half = 0.5 * h
        e = self._e46  # type: ignore[attr-defined]  # [I | 0]
        e_h = self._e46_half  # type: ignore[attr-defined]  # h/2 [I | 0]
        c_half = self._eb_half  # type: ignore[attr-defined]  # E + h/2 B_0
        c_full = self._eb_full  # type: ignore[attr-defined]  # E + h B_0
        fj = self._f_jac
        total: FloatArray | None = None
        for _ in range(self.substeps):
            k1, a1 = fj(xa, bu)
            acc = a1 @ e  # T_1
            y = a1 @ e_h
            y += c_half  # E + h/2 D_1
            k2, a2 = fj(xa + half * k1, bu)
            t2 = a2 @ y  # T_2
            y = half * t2
            y += c_half  # E + h/2 D_2
            k3, a3 = fj(xa + half * k2, bu)
            t3 = a3 @ y  # T_3
            y = h * t3
            y += c_full  # E + h D_3
            k4, a4 = fj(xa + h * k3, bu)
            xa = xa + (h / 6.0) * (k1 + k4 + 2.0 * (k2 + k3))
            t2 += t3
            t2 *= 2.0
            t2 += a4 @ y  # T_4
            t2 += acc
            t2 *= h / 6.0
            t2 += c_full  # d x_next / d (x, u)
            if total is None:
                total = t2
            else:  # chain rule: d/dx = Sx Tx, d/du = Sx Tu + Su
                total = np.concatenate([t2[..., :4] @ total[..., :4], t2[..., :4] @ total[..., 4:] + t2[..., 4:]], axis=-1)
        jac = cast(FloatArray, total)  # substeps >= 1, so the loop ran
        return xa, jac[..., :4], jac[..., 4:]

    def jacobians(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Jacobians ``(d step/dx, d step/du)`` of the RK4 step; batched."""
        _, a, b = self.step_and_jacobians(x, u)
        return a, b

    def _f_hessians(self, x: FloatArray, u: FloatArray, w: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Hessian blocks of ``w^T f(x, u)``: ``diag((M^T w) k phi''(h))``, nothing in the inputs (they enter linearly)."""
        eps = self.params.h_reg
        if x.min() >= eps:
            d2 = -0.25 / (x * np.sqrt(x))
        else:  # the regularised root: quadratic on [0, eps), linear below 0
            root = np.sqrt(np.maximum(x, eps))
            d2 = np.where(x >= eps, -0.25 / (np.maximum(x, eps) * root), np.where(x >= 0.0, -1.0 / eps**1.5, 0.0))
        diag = (w @ self._m) * self._k * d2  # type: ignore[attr-defined]
        lead = diag.shape[:-1]
        return diag[..., :, None] * np.eye(4), np.zeros((*lead, 4, 2)), np.zeros((*lead, 2, 2))

    def weighted_hessians(self, x: ArrayLike, u: ArrayLike, w: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Exact Hessian blocks ``(H_xx, H_xu, H_uu)`` of ``w^T step(x, u)`` for the RK4 step; batched.

        The second-order adjoint rule of :func:`convexmpc.model.second_order.rk4_weighted_hessians`
        with the analytic second derivative of the outflow terms.
        """
        xa, ua = self._check(x, u)
        wa = np.asarray(w, dtype=np.float64)
        bc = self._bc  # type: ignore[attr-defined]
        bct = self._bct  # type: ignore[attr-defined]

        def f(xx: FloatArray, uu: FloatArray) -> FloatArray:
            return self._f(xx, uu @ bct)

        def jac(xx: FloatArray, uu: FloatArray) -> tuple[FloatArray, FloatArray]:
            _, a = self._f_jac(xx, uu @ bct)
            return a, np.broadcast_to(bc, (*a.shape[:-2], 4, 2))

        return rk4_weighted_hessians(f, jac, self._f_hessians, xa, ua, wa, self.dt, self.substeps)

    # -- steady state ------------------------------------------------------------------
    def steady_state(self, h1: float, h2: float, *, check_bounds: bool = True) -> tuple[FloatArray, FloatArray]:
        """Equilibrium with lower levels ``(h1, h2)`` from the static model (paper Table 3).

        Setting the derivatives to zero gives the pump flows from the linear system
        ``[[ga, 1-gb], [1-ga, gb]] q / 3600 = (a1 sqrt(2 g h1), a2 sqrt(2 g h2))`` and the
        upper levels from ``a3 sqrt(2 g h3) = (1-gb) qb / 3600`` and
        ``a4 sqrt(2 g h4) = (1-ga) qa / 3600``.

        Returns
        -------
        x_ss, u_ss
            Levels (m), shape (4,), and pump flows (m³/h), shape (2,).

        Raises
        ------
        BoundsError
            If ``h1``/``h2`` are not positive, or (with ``check_bounds``) the equilibrium
            needs flows or levels outside the bounds.
        """
        p = self.params
        for name, val in (("h1", h1), ("h2", h2)):
            if not (isinstance(val, (int, float, np.floating)) and math.isfinite(val) and val > p.h_reg):
                raise BoundsError(f"{name}: expected a level above {p.h_reg} m, got {val!r}")
        ga, gb = p.gamma_a, p.gamma_b
        a1, a2, a3, a4 = p.a
        r = math.sqrt(2.0 * p.g)
        rhs = np.array([a1 * r * math.sqrt(h1), a2 * r * math.sqrt(h2)]) * 3600.0
        mat = np.array([[ga, 1.0 - gb], [1.0 - ga, gb]])
        try:
            q = np.linalg.solve(mat, rhs)
        except np.linalg.LinAlgError as exc:
            raise BoundsError(f"gamma_a + gamma_b = {ga + gb}: the static model has no unique steady input") from exc
        if (q < 0).any():
            raise BoundsError(f"(h1, h2) = ({h1}, {h2}): the steady state needs negative pump flows {q.round(4).tolist()}")
        h3 = ((1.0 - gb) * q[1] / 3600.0 / (a3 * r)) ** 2
        h4 = ((1.0 - ga) * q[0] / 3600.0 / (a4 * r)) ** 2
        x = np.array([h1, h2, h3, h4], dtype=np.float64)
        if check_bounds:
            if (q < self.u_min - 1e-12).any() or (q > self.u_max + 1e-12).any():
                raise BoundsError(
                    f"(h1, h2) = ({h1}, {h2}): steady pump flows {q.round(4).tolist()} m³/h are outside "
                    f"[{self.u_min.tolist()}, {self.u_max.tolist()}]"
                )
            if (x < self.x_min - 1e-12).any() or (x > self.x_max + 1e-12).any():
                raise BoundsError(
                    f"(h1, h2) = ({h1}, {h2}): steady levels {x.round(4).tolist()} m are outside "
                    f"[{self.x_min.tolist()}, {self.x_max.tolist()}]"
                )
        return x, q

    def steady_input_lstsq(self, x: ArrayLike) -> FloatArray:
        """Input minimising ``|f(x, u)|`` (exact steady input when ``x`` is an equilibrium).

        The derivative is affine in ``u``, so this is a linear least-squares solve.  Used
        for the nominal point h0, which is not an exact equilibrium.
        """
        xa = np.asarray(x, dtype=np.float64)
        phi, _ = self._phi(xa)
        drift = (phi * self._k) @ self._mt  # type: ignore[attr-defined]
        u, *_ = np.linalg.lstsq(self._bc, -drift, rcond=None)  # type: ignore[attr-defined]
        return np.asarray(u, dtype=np.float64)
