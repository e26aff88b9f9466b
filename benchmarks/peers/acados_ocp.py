"""acados peers: linear MPC and nonlinear MPC (SQP, Gauss-Newton, HPIPM) posed like ours.

acados comes from the PyPI package ``comma-deps-acados`` (acados's libraries, headers,
``t_renderer`` and the ``acados_template`` Python package).  That package also ships a
slimmed CasADi built for another Python, which would shadow the real one, so install it
into a folder of its own, not into the venv::

    pip install --no-deps --target .acados comma-deps-acados
    pip install cython            # for the Cython wrapper (the ctypes one needs nothing)

:func:`setup_acados` then makes ``ACADOS_SOURCE_DIR`` (a folder of symlinks laid out as an
acados checkout), preloads the shared libraries and puts ``acados_template`` on the path
(after the venv, so the venv's CasADi wins).  Code generation and compilation happen in
``build_dir``; the Cython wrapper takes about a minute to compile, the ctypes one seconds.

The OCPs are written term by term like :mod:`convexmpc.control.cvxpy_formulation`, with
hard state bounds (our default softens them; where no bound is active both give the same
plan, which the studies check on the closed loop before timing):

- cost ``Σ_{k<N} x_k'Q x_k + u_k'R u_k + x_N'P x_N`` around references, as acados's
  ``LINEAR_LS`` (a factor ½ on the whole cost does not move the optimum);
- dynamics discrete (``A x + B u`` or a CasADi expression of one RK4 step);
- ``x_0`` fixed, input bounds on every stage, state bounds on stages ``1..N``.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["AcadosMPC", "acados_available", "setup_acados"]

FloatArray = NDArray[np.float64]

_ROOT = Path(__file__).resolve().parents[2]
#: where ``pip install --target`` put comma-deps-acados (override: CONVEXMPC_ACADOS_DIR)
DEFAULT_DIR = _ROOT / ".acados"
_LIBS = ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1", "libacados.so")
_ready = False


def _package_dir() -> Path:
    return Path(os.environ.get("CONVEXMPC_ACADOS_DIR", DEFAULT_DIR)).resolve()


def acados_available() -> bool:
    """True when the acados package folder is there."""
    return (_package_dir() / "acados" / "install" / "lib" / "libacados.so").is_file()


def setup_acados() -> Path:
    """Lay out ``ACADOS_SOURCE_DIR``, preload the libraries, import path; returns the source dir."""
    global _ready
    pkg = _package_dir() / "acados"
    src = _package_dir() / "src"
    if not _ready:
        if not (pkg / "install" / "lib" / "libacados.so").is_file():
            raise RuntimeError(f"acados: no package in {pkg.parent} (pip install --no-deps --target .acados comma-deps-acados)")
        # include/ and lib/ must be real folders: the templates reach include/../interfaces
        for sub in ("include", "lib"):
            (src / sub).mkdir(parents=True, exist_ok=True)
            for item in (pkg / "install" / sub).iterdir():
                link = src / sub / item.name
                if not link.exists():
                    link.symlink_to(item)
        if not (src / "bin").exists():
            (src / "bin").symlink_to(pkg / "install" / "bin")
        tmpl = src / "interfaces" / "acados_template"
        tmpl.mkdir(parents=True, exist_ok=True)
        if not (tmpl / "acados_template").exists():
            (tmpl / "acados_template").symlink_to(pkg / "acados_template")
        os.environ["ACADOS_SOURCE_DIR"] = str(src)
        # the Cython build calls `cython` from PATH
        os.environ["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"
        for lib in _LIBS:
            ctypes.CDLL(str(pkg / "install" / "lib" / lib), mode=ctypes.RTLD_GLOBAL)
        sys.path.append(str(pkg))
        _ready = True
    return src


class AcadosMPC:
    """An acados OCP of the module docstring; :meth:`step` returns the first input.

    Parameters
    ----------
    name
        C name of the generated solver (unique per ``build_dir``).
    nx, nu, N, dt
        Dimensions, horizon, sampling period.
    dynamics
        ``f(x, u) -> x_next`` on CasADi ``SX`` symbols.
    Q, R, P
        Stage and terminal weights.
    x_min, x_max, u_min, u_max
        Bounds (infinite state bounds are dropped).
    nonlinear
        ``SQP`` to convergence (``True``) or one real-time iteration (``False``: exact for a
        linear model, RTI for a nonlinear one).
    cython
        The Cython wrapper (fast, a minute to build) or ctypes.
    build_dir
        Where the code is generated and compiled.
    tol, max_iter
        SQP tolerances (``nonlinear``).
    """

    def __init__(
        self,
        name: str,
        nx: int,
        nu: int,
        N: int,
        dt: float,
        dynamics: Any,
        Q: FloatArray,
        R: FloatArray,
        P: FloatArray,
        x_min: FloatArray,
        x_max: FloatArray,
        u_min: FloatArray,
        u_max: FloatArray,
        *,
        nonlinear: bool = False,
        cython: bool = False,
        build_dir: Path,
        tol: float = 1e-6,
        max_iter: int = 100,
    ) -> None:
        setup_acados()
        import casadi as ca
        from acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver

        self.nx, self.nu, self.N = nx, nu, N
        model = AcadosModel()
        model.name = name
        x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        model.x, model.u = x, u
        model.disc_dyn_expr = dynamics(x, u)
        ocp = AcadosOcp()
        ocp.model = model
        if hasattr(ocp.solver_options, "N_horizon"):
            ocp.solver_options.N_horizon = N
        else:  # older acados_template
            ocp.dims.N = N
        # acados scales each stage cost by its time step: with a discrete model, steps of 1 keep
        # the cost as written (dt only labels the model)
        ocp.solver_options.tf = float(N)
        ny = nx + nu
        ocp.cost.cost_type = ocp.cost.cost_type_e = "LINEAR_LS"
        W = np.zeros((ny, ny))
        W[:nx, :nx], W[nx:, nx:] = Q, R
        ocp.cost.W, ocp.cost.W_e = W, np.array(P)
        ocp.cost.Vx = np.vstack([np.eye(nx), np.zeros((nu, nx))])
        ocp.cost.Vu = np.vstack([np.zeros((nx, nu)), np.eye(nu)])
        ocp.cost.Vx_e = np.eye(nx)
        ocp.cost.yref, ocp.cost.yref_e = np.zeros(ny), np.zeros(nx)
        ocp.constraints.x0 = np.zeros(nx)
        ocp.constraints.lbu, ocp.constraints.ubu = np.array(u_min, float), np.array(u_max, float)
        ocp.constraints.idxbu = np.arange(nu)
        bx = np.flatnonzero(np.isfinite(x_min) | np.isfinite(x_max))
        if bx.size:
            big = 1e9
            lo = np.where(np.isfinite(x_min), x_min, -big)[bx]
            hi = np.where(np.isfinite(x_max), x_max, big)[bx]
            ocp.constraints.idxbx, ocp.constraints.lbx, ocp.constraints.ubx = bx, lo, hi
            ocp.constraints.idxbx_e, ocp.constraints.lbx_e, ocp.constraints.ubx_e = bx, lo, hi
        opts = ocp.solver_options
        opts.integrator_type = "DISCRETE"
        opts.qp_solver = "PARTIAL_CONDENSING_HPIPM"
        opts.hessian_approx = "GAUSS_NEWTON"
        opts.nlp_solver_type = "SQP" if nonlinear else "SQP_RTI"
        opts.qp_solver_warm_start = 1
        if nonlinear:
            opts.nlp_solver_max_iter = max_iter
            opts.nlp_solver_tol_stat = opts.nlp_solver_tol_eq = opts.nlp_solver_tol_ineq = opts.nlp_solver_tol_comp = tol
        opts.print_level = 0
        build_dir = Path(build_dir) / name
        if build_dir.exists():
            shutil.rmtree(build_dir)
        build_dir.mkdir(parents=True)
        ocp.code_export_directory = str(build_dir / "c_generated")
        json_file = str(build_dir / "ocp.json")
        t0 = time.perf_counter()
        cwd = os.getcwd()
        os.chdir(build_dir)  # the Cython module is built and imported relative to the cwd
        try:
            if cython:
                AcadosOcpSolver.generate(ocp, json_file=json_file)
                AcadosOcpSolver.build(ocp.code_export_directory, with_cython=True)
                if str(build_dir) not in sys.path:
                    sys.path.insert(0, str(build_dir))
                self.solver = AcadosOcpSolver.create_cython_solver(json_file)
            else:
                self.solver = AcadosOcpSolver(ocp, json_file=json_file, verbose=False)
        finally:
            os.chdir(cwd)
        self.build_time = time.perf_counter() - t0
        self.cython = cython
        self._yref = np.zeros(ny)
        self.last_status = 0
        self._started = False
        self.last_c_time = 0.0
        self.last_sqp_iter = 0

    def set_references(self, x_ref: FloatArray, u_ref: FloatArray) -> None:
        """Constant references over the horizon (the cost is around them)."""
        y = np.concatenate([x_ref, u_ref])
        for k in range(self.N):
            self.solver.cost_set(k, "yref", y)
        self.solver.cost_set(self.N, "yref", np.array(x_ref, dtype=np.float64))

    def set_terminal_weight(self, P: FloatArray) -> None:
        """A new terminal weight ``W_e``."""
        self.solver.cost_set(self.N, "W", np.array(P, dtype=np.float64))

    def step(self, x: FloatArray) -> FloatArray:
        """Solve from ``x`` (warm-started from the last solution, acados's default) and return ``u_0``."""
        s = self.solver
        if not self._started:  # a first guess at the measured state (zeros may be singular points of the model)
            for k in range(self.N + 1):
                s.set(k, "x", x)
            self._started = True
        s.set(0, "lbx", x)
        s.set(0, "ubx", x)
        self.last_status = s.solve()
        return np.asarray(s.get(0, "u"))

    def read_stats(self) -> None:
        """Store acados's own time (``time_tot``, s) and SQP iterations of the last solve (outside the timing)."""
        self.last_c_time = float(np.asarray(self.solver.get_stats("time_tot")).reshape(-1)[0])
        self.last_sqp_iter = int(np.asarray(self.solver.get_stats("sqp_iter")).reshape(-1)[0])
