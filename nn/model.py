r"""A trained network as a prediction model (:class:`convexmpc.model.protocol.Model`).

:class:`NetworkModel` wraps an :class:`~nn.network.FNN` with the sampling period and the
state/input bounds of the plant it imitates.  ``step`` and the Jacobians are batched over
leading axes like every model.

The weights are exported once to float64 numpy arrays with the standardisation folded
into the first and last layers, so the network is a plain MLP
``y = W_L s(... s(W_0 v + b_0) ...) + b_L (+ x)``.  Three evaluation paths give the same
numbers (to rounding, in float64):

``"compiled"`` (the default when numba is installed)
    :mod:`nn.kernels`: the prediction, the Jacobians and the weighted Hessians as compiled
    loops over the points, a third to a quarter of the numpy path's time at an MPC
    horizon's batch.
``"numpy"`` (the default without numba)
    The same arithmetic batched in numpy.  The Jacobian is the chain rule
    ``W_L diag(s'(z_{L-1})) W_{L-1} ... diag(s'(z_0)) W_0`` with
    ``silu'(z) = sigma(z) + z sigma(z) (1 - sigma(z))``: a few small matrix products per layer
    for the whole batch, where the overhead of the small array operations outweighs their
    arithmetic.
``"autograd"`` (Jacobians only; the prediction and Hessians as ``"numpy"``)
    A float64 copy of the torch module differentiated by
    ``torch.func.vmap(torch.func.jacrev(...))`` over all points in one call: the reference.
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import expit

from convexmpc.errors import ConfigurationError, DimensionError, MissingDependencyError, NotFiniteError, missing_extra
from convexmpc.validation import is_finite
from nn.architecture import NetworkWeights

if TYPE_CHECKING:
    import torch

    from nn.network import FNN

__all__ = ["JacobianPath", "NetworkModel", "compiled_available"]

FloatArray = NDArray[np.float64]
JacobianPath = Literal["compiled", "numpy", "autograd"]


def _bound(value: ArrayLike, n: int, name: str) -> FloatArray:
    arr = np.array(value, dtype=np.float64).reshape(-1)
    if arr.shape != (n,):
        raise DimensionError(f"{name}: expected shape ({n},), got {arr.shape}")
    if np.isnan(arr).any():
        raise NotFiniteError(f"{name}: expected numbers (infinite bounds allowed), got NaN")
    arr.flags.writeable = False
    return arr


class NetworkModel:
    """The trained FNN as a discrete-time model ``x_next = step(x, u)`` over ``dt``.

    Parameters
    ----------
    network
        The trained one-step predictor (input ``cat(u, x)``): an :class:`~nn.network.FNN`, or
        its weights as :class:`~nn.architecture.NetworkWeights`
        (:func:`nn.artifact.load_weights`), which the model evaluates without torch (the
        ``"autograd"`` path imports it).
    dt
        Sampling period the network was trained for, s.
    x_min, x_max, u_min, u_max
        Bounds of the states and inputs (those of the plant the data came from).
    jacobians
        The evaluation path: ``"compiled"`` (numba), ``"numpy"`` or ``"autograd"`` (the
        torch.func reference for the Jacobians); default ``"compiled"`` when numba is found
        and compiles the kernels, else ``"numpy"`` (the attribute ``jacobian_path`` says which).
    nominal_state
        Optional state at which controllers make their first linearisation.

    Examples
    --------
    >>> model = NetworkModel.like(plant, network)          # doctest: +SKIP
    >>> A, B = model.jacobians(X[:-1], U)                   # doctest: +SKIP
    """

    def __init__(
        self,
        network: FNN | NetworkWeights,
        *,
        dt: float,
        x_min: ArrayLike,
        x_max: ArrayLike,
        u_min: ArrayLike,
        u_max: ArrayLike,
        jacobians: JacobianPath | None = None,
        nominal_state: ArrayLike | None = None,
    ) -> None:
        weights = network if isinstance(network, NetworkWeights) else _weights_of(network)
        if not (isinstance(dt, (int, float)) and np.isfinite(dt) and dt > 0):
            raise ConfigurationError(f"dt: expected a finite positive number of seconds, got {dt!r}")
        self._path_given = jacobians is not None  # a default "compiled" falls back to numpy where numba fails
        if jacobians is None:
            jacobians = "compiled" if compiled_available() else "numpy"
        if jacobians not in ("compiled", "numpy", "autograd"):
            raise ConfigurationError(f"jacobians: expected 'compiled', 'numpy' or 'autograd', got {jacobians!r}")
        arch = weights.architecture
        self._nx, self._nu, self._dt = arch.nx, arch.nu, float(dt)
        self._x_min, self._x_max = _bound(x_min, arch.nx, "x_min"), _bound(x_max, arch.nx, "x_max")
        self._u_min, self._u_max = _bound(u_min, arch.nu, "u_min"), _bound(u_max, arch.nu, "u_max")
        self.jacobian_path: JacobianPath = jacobians
        self._nominal = None if nominal_state is None else _bound(nominal_state, arch.nx, "nominal_state")
        self.residual = arch.residual
        self._weights = weights
        self._torch_net: Any = None  # the float64 torch copy of the autograd path, built when first used
        # numpy export with the standardisation folded into the outer layers
        layers = weights.layers()
        state = weights.state
        in_mean, in_std = state["in_mean"].astype(np.float64), state["in_std"].astype(np.float64)
        out_mean, out_std = state["out_mean"].astype(np.float64), state["out_std"].astype(np.float64)
        w0, b0 = layers[0]
        layers[0] = (w0 / in_std, b0 - (w0 / in_std) @ in_mean)
        wl, bl = layers[-1]
        layers[-1] = (wl * out_std[:, None], bl * out_std + out_mean)
        # store transposed weights (rows are points): z = h @ W.T + b
        self._wt = [np.ascontiguousarray(w.T) for w, _ in layers]
        self._b = [b for _, b in layers]
        self._w = [np.ascontiguousarray(w) for w, _ in layers]
        # the first layer with its input columns in (x, u) order: Hessians in the order of the QP's stages
        nu = arch.nu
        self._w0_xu = np.ascontiguousarray(np.concatenate([self._w[0][:, nu:], self._w[0][:, :nu]], axis=1))
        self._eye = np.eye(arch.nx)
        self._eye.flags.writeable = False
        # the hidden layers at the last point evaluated with slopes: (v, z_l, sigmoid(z_l), silu'(z_l)).
        # The exact-Hessian SQP asks for the Hessians where it has just asked for the Jacobians.
        self._memo: tuple[FloatArray, list[FloatArray], list[FloatArray], list[FloatArray]] | None = None
        self._kernels: Any = None  # the module nn.kernels on the compiled path
        if jacobians == "compiled":
            self._load_kernels()

    def _load_kernels(self) -> None:
        """Import :mod:`nn.kernels` and compile (or load from numba's cache) now, not at a controller's first steps.

        Where numba is found but fails (it refuses the installed numpy, or has nowhere to
        cache the compiled code), a path chosen by default becomes ``"numpy"``; one asked
        for raises :class:`~convexmpc.errors.MissingDependencyError` from the cause.
        """
        try:
            kernels = _import_kernels()
            params, layout = kernels.pack(self._w, self._b)
            v0, w0 = np.zeros((1, self._nu + self._nx)), np.zeros((1, self._nx))
            kernels.forward(v0, params, layout, self.residual)
            kernels.step_and_jacobians(v0, params, layout, self.residual)
            kernels.weighted_hessians(v0, w0, params, layout)
        except (MissingDependencyError, ImportError, RuntimeError, OSError) as exc:
            if self._path_given:
                if isinstance(exc, MissingDependencyError):
                    raise
                raise MissingDependencyError(
                    f"jacobians='compiled': numba is installed but cannot compile the network ({type(exc).__name__}: {exc}); "
                    "use jacobians='numpy'"
                ) from exc
            self.jacobian_path = "numpy"
            self._kernels = None
            return
        self._kernels, self._params, self._layout = kernels, params, layout

    def __getstate__(self) -> dict[str, Any]:
        """The model without its compiled kernels (a module); unpickling loads them again."""
        state = self.__dict__.copy()
        state["_kernels"] = None
        state["_memo"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Restore a pickled model (its kernels compiled or loaded again on the compiled path).

        A model whose compiled path was the default is evaluated by numpy where numba is
        missing or fails (a worker without it).
        """
        self.__dict__.update(state)
        self._path_given = state.get("_path_given", True)
        if self.jacobian_path == "compiled":
            self._load_kernels()

    @property
    def _torch(self) -> Any:
        """The network as a float64 torch module (the autograd path's reference), built on first use."""
        if self._torch_net is None:
            try:
                import torch
            except ImportError as exc:  # the optional extra is not installed
                raise missing_extra("torch", "nn", "the autograd Jacobians of a network") from exc
            from nn.network import FNN

            net = FNN.from_state(self._weights.architecture, self._weights.state, dtype=torch.float64).eval()
            for p in net.parameters():
                p.requires_grad_(False)
            self._torch_net = net
        return self._torch_net

    @classmethod
    def like(cls, plant: Any, network: FNN | NetworkWeights, **kwargs: Any) -> NetworkModel:
        """A model with the ``dt`` and bounds (and ``nominal_state``, if any) of ``plant``."""
        kwargs.setdefault("nominal_state", getattr(plant, "nominal_state", None))
        return cls(network, dt=plant.dt, x_min=plant.x_min, x_max=plant.x_max, u_min=plant.u_min, u_max=plant.u_max, **kwargs)

    def with_jacobians(self, jacobians: JacobianPath) -> NetworkModel:
        """The same network, bounds and ``dt`` evaluated by another path (see the module docstring)."""
        return NetworkModel(
            self._weights,
            dt=self._dt,
            x_min=self._x_min,
            x_max=self._x_max,
            u_min=self._u_min,
            u_max=self._u_max,
            jacobians=jacobians,
            nominal_state=self._nominal,
        )

    # ---- protocol attributes ----------------------------------------------------------
    @property
    def nx(self) -> int:
        """Number of states."""
        return self._nx

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return self._nu

    @property
    def dt(self) -> float:
        """Sampling period, s."""
        return self._dt

    @property
    def x_min(self) -> FloatArray:
        """Lower state bounds."""
        return self._x_min

    @property
    def x_max(self) -> FloatArray:
        """Upper state bounds."""
        return self._x_max

    @property
    def u_min(self) -> FloatArray:
        """Lower input bounds."""
        return self._u_min

    @property
    def u_max(self) -> FloatArray:
        """Upper input bounds."""
        return self._u_max

    @property
    def nominal_state(self) -> FloatArray:
        """First linearisation point for controllers (given, else the middle of the state box)."""
        if self._nominal is not None:
            return self._nominal
        return 0.5 * (self._x_min + self._x_max)

    # ---- evaluation -------------------------------------------------------------------------
    def _inputs(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, tuple[int, ...]]:
        xa = np.asarray(x, dtype=np.float64)
        ua = np.asarray(u, dtype=np.float64)
        nx, nu = self._nx, self._nu
        if xa.shape[-1:] != (nx,):
            raise DimensionError(f"x: expected shape (..., {nx}), got {xa.shape}")
        if ua.shape[-1:] != (nu,):
            raise DimensionError(f"u: expected shape (..., {nu}), got {ua.shape}")
        batch = xa.shape[:-1]
        if ua.shape[:-1] == batch:  # the usual case: one input per state
            v = np.ascontiguousarray(np.concatenate([ua, xa], axis=-1).reshape(-1, nu + nx))  # F-ordered inputs stay F
        else:
            try:
                batch = np.broadcast_shapes(batch, ua.shape[:-1])
            except ValueError as exc:
                raise DimensionError(f"x, u: leading shapes {xa.shape[:-1]} and {ua.shape[:-1]} do not broadcast") from exc
            v = np.empty((*batch, nu + nx))
            v[..., :nu] = ua
            v[..., nu:] = xa
            v = v.reshape(-1, nu + nx)
        if not is_finite(v):
            raise NotFiniteError("x, u: expected finite states and inputs, got NaN or inf")
        return v, batch

    def _hidden(self, v: FloatArray) -> tuple[list[FloatArray], list[FloatArray], FloatArray]:
        """Pre-activations ``z_l`` and sigmoids ``sigmoid(z_l)`` of the hidden (SiLU) layers, and the last one's output."""
        zs: list[FloatArray] = []
        sig: list[FloatArray] = []
        h = v
        for i in range(len(self._wt) - 1):
            z = h @ self._wt[i]
            z += self._b[i]
            s = expit(z)
            h = z * s
            zs.append(z)
            sig.append(s)
        return zs, sig, h

    def _output(self, v: FloatArray, h: FloatArray) -> FloatArray:
        last = len(self._wt) - 1
        y = h @ self._wt[last]
        y += self._b[last]
        if self.residual:
            y += v[:, self._nu :]
        return y

    def step(self, x: ArrayLike, u: ArrayLike) -> FloatArray:
        """Predicted state after ``dt``, shape ``broadcast(x, u)[:-1] + (nx,)``."""
        v, batch = self._inputs(x, u)
        if self._kernels is not None:
            return self._kernels.forward(v, self._params, self._layout, self.residual).reshape(*batch, self._nx)  # type: ignore[no-any-return]
        _, _, h = self._hidden(v)
        return self._output(v, h).reshape(*batch, self._nx)

    def step_and_jacobians(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(step(x, u), d step/dx, d step/du)``, batched; the path set by ``jacobians``."""
        if self.jacobian_path == "autograd":
            return self.step_and_jacobians_autograd(x, u)
        v, batch = self._inputs(x, u)
        nx, nu = self._nx, self._nu
        if self._kernels is not None:
            yk, ak, bk = self._kernels.step_and_jacobians(v, self._params, self._layout, self.residual)
            return yk.reshape(*batch, nx), ak.reshape(*batch, nx, nx), bk.reshape(*batch, nx, nu)
        zs, sig, h = self._hidden(v)
        slopes = _silu_slopes(zs, sig)
        self._memo = (v, zs, sig, slopes)
        y = self._output(v, h)
        w = self._w
        j = w[-1] * slopes[-1][:, None, :]  # (n, nx, h_last)
        for i in range(len(w) - 2, 0, -1):
            j = (j @ w[i]) * slopes[i - 1][:, None, :]
        j = j @ w[0]  # (n, nx, nu + nx)
        a = j[:, :, nu:] + self._eye if self.residual else j[:, :, nu:]
        return y.reshape(*batch, nx), a.reshape(*batch, nx, nx), j[:, :, :nu].reshape(*batch, nx, nu)

    def jacobians(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """``(d step/dx, d step/du)`` of shapes ``(..., nx, nx)`` and ``(..., nx, nu)``."""
        _, a, b = self.step_and_jacobians(x, u)
        return a, b

    def weighted_hessians(self, x: ArrayLike, u: ArrayLike, w: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Exact Hessian blocks ``(H_xx, H_xu, H_uu)`` of ``w^T step(x, u)``, batched (analytic).

        With ``z_l`` the pre-activations, ``J_l = dz_l/d(x, u)`` (forward) and ``a_l`` the
        adjoint of the ``l``-th hidden layer's output (backward),
        ``H = sum_l J_l^T diag(a_l silu''(z_l)) J_l`` where
        ``silu''(z) = s (1 - s) (2 + z (1 - 2 s))``, ``s = sigmoid(z)``.  At the point of the
        last :meth:`step_and_jacobians` call (where an SQP asks for them) the hidden layers of
        that call are reused.  The three blocks are views of one new array.
        """
        v, batch = self._inputs(x, u)
        nx, nu = self._nx, self._nu
        wa = np.asarray(w, dtype=np.float64)
        if wa.shape != (*batch, nx):
            wa = np.broadcast_to(wa, (*batch, nx))
        wa = wa.reshape(-1, nx)
        if self._kernels is not None:
            Hk = self._kernels.weighted_hessians(v, np.ascontiguousarray(wa), self._params, self._layout)
            Hk = Hk.reshape(*batch, nx + nu, nx + nu)
            return Hk[..., :nx, :nx], Hk[..., :nx, nx:], Hk[..., nx:, nx:]
        ws = self._w
        last = len(ws) - 1
        memo = self._memo
        if memo is not None and np.array_equal(memo[0], v):
            _, zs, sig, d1 = memo  # the Jacobians' pass at this point: z_l, sigmoid(z_l), silu'(z_l)
        else:
            zs, sig, _ = self._hidden(v)
            d1 = _silu_slopes(zs, sig)
        d2: list[FloatArray] = []  # silu''(z_l) = s (1 - s) (2 + z - 2 silu(z))
        for z, s in zip(zs, sig, strict=True):
            t = z - 2.0 * (z * s)
            t += 2.0
            t *= s - s * s
            d2.append(t)
        adj = wa @ ws[last]  # adjoint of the last hidden output
        jac: list[FloatArray] = [self._w0_xu]  # dz_l/d(x, u): shared by the batch at l = 0, (n, width, n_in) after
        for i in range(1, last):
            jac.append(ws[i] @ (d1[i - 1][:, :, None] * jac[i - 1]))
        H = np.zeros((v.shape[0], nu + nx, nu + nx))
        for i in range(last - 1, -1, -1):
            curv = adj * d2[i]
            J = jac[i]
            H += np.swapaxes(J * curv[:, :, None], -1, -2) @ J  # J^T diag(curv) J, batched
            if i > 0:
                adj = (adj * d1[i]) @ ws[i]
        H += np.swapaxes(H, -1, -2)
        H *= 0.5
        H = H.reshape(*batch, nx + nu, nx + nu)
        return H[..., :nx, :nx], H[..., :nx, nx:], H[..., nx:, nx:]

    def step_and_jacobians_autograd(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The autograd reference: ``vmap(jacrev)`` of the float64 torch network, one batched call."""
        v, batch = self._inputs(x, u)
        net = self._torch

        import torch

        def f(point: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            out = net(point)
            return out, out

        with torch.no_grad():
            jac, out = torch.func.vmap(torch.func.jacrev(f, has_aux=True))(torch.from_numpy(v))
        j = jac.numpy()
        nx, nu = self._nx, self._nu
        return (
            out.numpy().reshape(*batch, nx),
            np.ascontiguousarray(j[:, :, nu:]).reshape(*batch, nx, nx),
            np.ascontiguousarray(j[:, :, :nu]).reshape(*batch, nx, nu),
        )


def compiled_available() -> bool:
    """True when numba can be found (the default path is then ``"compiled"``, if numba works)."""
    return importlib.util.find_spec("numba") is not None


def _import_kernels() -> Any:
    try:
        return importlib.import_module("nn.kernels")
    except ImportError as exc:  # the optional extra is not installed
        raise missing_extra("numba", "nn", "the compiled evaluation of a network") from exc


def _silu_slopes(zs: list[FloatArray], sig: list[FloatArray]) -> list[FloatArray]:
    """``silu'(z_l) = s + z s (1 - s)`` of each hidden layer, ``s = sigmoid(z_l)``."""
    return [s + z * (s - s * s) for z, s in zip(zs, sig, strict=True)]


def _weights_of(network: Any) -> NetworkWeights:
    """The weights of an :class:`~nn.network.FNN` as numpy arrays, in the network's precision."""
    from nn.network import FNN

    if not isinstance(network, FNN):
        raise ConfigurationError(f"network: expected an nn.network.FNN or NetworkWeights, got {type(network).__name__}")
    state = {k: v.detach().cpu().numpy().copy() for k, v in network.state_dict().items()}
    return NetworkWeights(network.architecture, state)
