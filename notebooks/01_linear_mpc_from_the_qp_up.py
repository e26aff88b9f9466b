# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # A linear MPC from the QP up
#
# Model predictive control solves, at every sampling instant, a finite-horizon optimal
# control problem from the measured state, applies the first input of the plan, and does it
# again at the next instant.  With a linear model, a quadratic cost and linear constraints
# that problem is a **quadratic program** (QP).  This notebook builds one for the quadruple
# tank, writes it twice (readably in CVXPY, and as the sparse QP the controller solves with
# OSQP), checks that both give the same plan, and closes the loop.
#
# **What you should observe**
#
# 1. The readable CVXPY formulation and the fast path give the same plan (to ~1e-7).
# 2. The QP's matrices are sparse and block-structured: one block row per stage.
# 3. A step of the fast path takes tens of microseconds; the CVXPY path milliseconds.
# 4. The linear MPC, on the nonlinear tank, settles with a small offset: its model is linear.

# %%
import time

import matplotlib.pyplot as plt
import numpy as np

from convexmpc import LMPC
from convexmpc.control.cvxpy_formulation import CvxpyMPC
from plants import QuadrupleTank

plant = QuadrupleTank()
print(f"states nx = {plant.nx} (levels h1..h4, m), inputs nu = {plant.nu} (pump flows qa, qb, m³/h), dt = {plant.dt} s")

# %% [markdown]
# ## The model: one linearisation, an affine prediction
#
# `LMPC` linearises the tank once, at the paper's nominal levels, and discretises the
# linearisation exactly (zero-order hold): $x_{k+1} = A x_k + B u_k + c$.  The offset $c$
# is kept because the nominal point is not an equilibrium.

# %%
ctrl = LMPC(plant, horizon=5)  # the paper's Q = I, R = 0.01 I, P from P - A'PA = Q
lin = ctrl.linear_model
np.set_printoptions(precision=4, suppress=True)
print("A =\n", lin.A, "\nB =\n", lin.B, "\nc =", lin.c)

# %% [markdown]
# ## The optimal control problem, readably (CVXPY)
#
# $$\min_{x,u}\ \|x_N - x^r\|_P^2 + \sum_{k=0}^{N-1} \|x_k - x^r\|_Q^2 + \|u_k - u^r\|_R^2$$
# subject to $x_0 = x_m$, $x_{k+1} = A x_k + B u_k + c$, the input bounds and the (soft)
# level bounds.  `CvxpyMPC` writes exactly this with CVXPY Parameters, from the same problem
# description the controller uses (`ctrl.problem`).

# %%
ocp = CvxpyMPC(ctrl.problem)
x_m = np.array([0.4, 0.9, 0.3, 1.1])  # a measured state
x_ref, u_ref = plant.steady_state(0.90, 0.75)  # the set-point h1 = 0.90, h2 = 0.75 and its steady inputs
slow = ocp.solve(x_m, x_ref, u_ref, lin.A, lin.B, lin.c, ctrl.terminal_weight)
fast = ctrl.step(x_m, x_ref, u_ref)
print("first input, CVXPY :", slow.U[0])
print("first input, OSQP  :", fast.u)
print(f"largest difference in the plan: {max(np.abs(fast.X - slow.X).max(), np.abs(fast.U - slow.U).max()):.1e}")

# %% [markdown]
# ## The QP the controller actually solves
#
# The fast path stacks states, inputs and slacks into one vector $z$ and solves
# $\min \tfrac12 z^T P z + q^T z$ s.t. $l \le A z \le u$.  The matrices are built **once**;
# a step only writes numbers: the measured state into $l = u$ of the first rows, the
# references into $q$.  Here is their sparsity pattern.

# %%
data = ctrl.qp.data()
fig, axes = plt.subplots(1, 2, figsize=(10, 4))
axes[0].spy(data.P, markersize=2)
axes[0].set_title(f"cost matrix P ({data.P.shape[0]}x{data.P.shape[1]}, upper triangle)")
axes[1].spy(data.A, markersize=2)
axes[1].set_title(f"constraint matrix A ({data.A.shape[0]}x{data.A.shape[1]})")
plt.tight_layout()
plt.show()
print(f"{data.A.nnz} non-zeros in A out of {data.A.shape[0] * data.A.shape[1]}")

# %% [markdown]
# ## Time per step

# %%
n = 200
t0 = time.perf_counter()
for _ in range(n):
    ctrl.step(x_m, x_ref, u_ref)
t_fast = (time.perf_counter() - t0) / n
t0 = time.perf_counter()
for _ in range(10):
    ocp.solve(x_m, x_ref, u_ref, lin.A, lin.B, lin.c, ctrl.terminal_weight, solver="OSQP")
t_cvx = (time.perf_counter() - t0) / 10
print(f"fast path {t_fast * 1e6:.0f} µs per step, CVXPY + OSQP {t_cvx * 1e3:.1f} ms per step")

# %% [markdown]
# ## The closed loop
#
# Controller step, plant step, repeated: 3000 s from 0.6 m in every tank to the set-point.

# %%
ctrl.reset()
x = np.full(4, 0.6)
xs, us = [x], []
for _ in range(600):
    sol = ctrl.step(x, x_ref, u_ref)
    x = plant.step(x, sol.u)
    xs.append(x)
    us.append(sol.u)
xs, us = np.array(xs), np.array(us)
t = np.arange(len(xs)) * plant.dt
fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
for i in range(4):
    axes[0].plot(t, xs[:, i], label=f"h{i + 1}")
    axes[0].axhline(x_ref[i], color=f"C{i}", ls=":", lw=0.8)
axes[0].set(xlabel="t (s)", ylabel="level (m)", title="levels (dotted: references)")
axes[0].legend()
axes[1].step(t[:-1], us)
axes[1].set(xlabel="t (s)", ylabel="flow (m³/h)", title="pump flows")
plt.tight_layout()
plt.show()
print("offset after 3000 s (mm):", np.round((xs[-1] - x_ref) * 1e3, 2))

# %% [markdown]
# ## Exercise
#
# 1. Set `R = 1.0 * np.eye(2)` (`LMPC(plant, R=...)`) and rerun the closed loop: how do the
#    pump flows and the settling time change?  Why?
# 2. Lengthen the horizon to `horizon=20`.  How does the size of the QP grow (rows of $A$,
#    non-zeros)?  How does the time per step?
# 3. The offset is not zero: replace `LMPC` by `LTVMPC` (relinearised every step) and
#    compare.  Notebook 2 explains what you see.
