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
# # LTV vs nonlinear MPC on the quadruple tank
#
# The tank is nonlinear: a tank drains through its outlet at a rate proportional to
# $\sqrt{h}$ (Torricelli), so the same change of pump flow moves a low level more than a high
# one.  This notebook compares three ways of predicting with that model inside MPC:
#
# - **LMPC**: one linearisation at the nominal levels $h_0$, used for every prediction;
# - **LTV-MPC**: a new linearisation at every measured state (one QP per step);
# - **NLMPC**: the nonlinear RK4 model itself, solved by SQP (a few QPs per step).
#
# **What you should observe**
#
# 1. A linearisation predicts well near its own point and drifts away from it; the fixed one
#    of LMPC drifts most when the levels move far from $h_0$.
# 2. On the exact model, LMPC keeps a steady offset at set-points far from $h_0$; LTV-MPC and
#    NLMPC have none (at rest, a linearisation *at the current state* is exact).
# 3. LTV-MPC and NLMPC can differ only during transients, where the state moves within the
#    horizon, and on this tank they differ by a fraction of a millimetre; NLMPC solves up to
#    three QPs per step for it, the real-time iteration one.
# 4. On a plant the model gets wrong (the fine-scale tank), LTV-MPC and NLMPC end at the
#    *same* offset: the steady error is set by the model, not by how the model is used.

# %%
import time

import matplotlib.pyplot as plt
import numpy as np

from convexmpc import LMPC, LTVMPC, NLMPC, SQPSettings, simulate
from convexmpc.model.linearization import linearize
from convexmpc.sim.metrics import steady_state_error
from convexmpc.study.benchmark import PAPER_X0, schedule_from_levels
from plants import FinePlant, QuadrupleTank

np.set_printoptions(precision=4, suppress=True)
model = QuadrupleTank()
print("nominal levels h0 =", model.nominal_state, " initial levels x0 =", PAPER_X0)

# %% [markdown]
# ## 1. How good is a linearisation?
#
# Hold the pump flows that keep $h_1 = h_2 = 0.30$ m at rest, start from 0.6 m in every tank,
# and predict 400 s ahead with three models: the nonlinear RK4 step (the truth here), the
# linearisation at $h_0$ (LMPC's), and the linearisation at the starting state (what LTV-MPC
# would use at this step).  Both linear models are exact ZOH discretisations of the
# Jacobians, affine term included: $x_{k+1} = A x_k + B u_k + c$.

# %%
x_low, u_low = model.steady_state(0.30, 0.30)
x0 = np.array(PAPER_X0, dtype=float)
lin_h0 = linearize(model, "zoh", np.asarray(model.nominal_state), u_low)
lin_x0 = linearize(model, "zoh", x0, u_low)

steps = 80  # 80 x 5 s = 400 s; the MPC horizon is only 5 of them
paths = {"nonlinear (RK4)": [x0], "linearised at h0 (LMPC)": [x0], "linearised at x0 (LTV, this step)": [x0]}
for _ in range(steps):
    paths["nonlinear (RK4)"].append(model.step(paths["nonlinear (RK4)"][-1], u_low))
    for name, lin in (("linearised at h0 (LMPC)", lin_h0), ("linearised at x0 (LTV, this step)", lin_x0)):
        x = paths[name][-1]
        paths[name].append(lin.A @ x + lin.B @ u_low + lin.c)
t = np.arange(steps + 1) * model.dt
fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
for name, xs in paths.items():
    xs = np.array(xs)
    axes[0].plot(t, xs[:, 0], label=name)
    axes[1].plot(t, xs[:, 3], label=name)
for ax, title in zip(axes, ("h1 (lower tank)", "h4 (upper tank)"), strict=True):
    ax.axvline(5 * model.dt, color="k", lw=0.7, ls=":")
    ax.set(xlabel="t (s)", ylabel="level (m)", title=title)
axes[0].legend(fontsize=8)
plt.tight_layout()
plt.show()
truth = np.array(paths["nonlinear (RK4)"])
for name in list(paths)[1:]:
    err = np.abs(np.array(paths[name]) - truth)
    print(f"{name:<34} after 5 steps (the horizon): {1e3 * err[5].max():6.2f} mm, after 80 steps: {1e3 * err[-1].max():6.1f} mm")

# %% [markdown]
# Over the MPC horizon (dotted line) both linear models are close; the one linearised at the
# current state is closer, and it is the one that LTV-MPC refreshes every 5 s.  Over longer
# times both drift: neither knows that the outflow slows as the tank drains.
#
# ## 2. The closed loop on the exact model
#
# Two set-points of the paper's schedule: (0.65, 0.65) m, close to $h_0$, then (0.30, 0.30) m,
# far from it.  The plant is the Torricelli model itself, so any offset comes from the
# controller's prediction, not from model mismatch.

# %%
setpoints = [model.steady_state(0.65, 0.65), model.steady_state(0.30, 0.30)]  # (x_ref, u_ref) each
K = 600  # 600 steps of 5 s: 1500 s per set-point


def closed_loop(ctrl):
    """Controller step, plant step; record the levels, references, QPs per step and step times."""
    x = np.array(PAPER_X0, dtype=float)
    X, R, qps, ms = [x], [], [], []
    for k in range(K):
        x_ref, u_ref = setpoints[0] if k < K // 2 else setpoints[1]
        t0 = time.perf_counter()
        sol = ctrl.step(x, x_ref, u_ref)
        ms.append(1e3 * (time.perf_counter() - t0))
        x = model.step(x, sol.u)  # the plant is the model here
        X.append(x)
        R.append(x_ref)
        qps.append(sol.sqp_iterations)
    return np.array(X), np.array(R), np.array(qps), np.array(ms)


controllers = {
    "LMPC": LMPC(model),
    "LTV-MPC": LTVMPC(model),
    "NLMPC (SQP)": NLMPC(model),
    "NLMPC (real-time iteration)": NLMPC(model, sqp=SQPSettings.rti()),
}
runs = {name: closed_loop(ctrl) for name, ctrl in controllers.items()}

t = np.arange(K + 1) * model.dt
fig, axes = plt.subplots(1, 2, figsize=(10, 3.5), sharex=True)
for name, (X, _, _, _) in runs.items():
    axes[0].plot(t, X[:, 0], label=name)
    axes[1].plot(t, X[:, 1], label=name)
R = runs["LMPC"][1]
for i, ax in enumerate(axes):
    ax.step(t[:-1], R[:, i], "k:", lw=0.8, where="post")
    ax.set(xlabel="t (s)", ylabel="level (m)", title=f"h{i + 1} (dotted: set-point)")
axes[0].legend(fontsize=8)
plt.tight_layout()
plt.show()

print(f"{'controller':<28} {'offset h1, h2 at the end (mm)':>30} {'QPs per step: median, max':>26} {'median step (ms)':>17}")
for name, (X, R, qps, ms) in runs.items():
    offset = 1e3 * (X[-1, :2] - R[-1, :2])
    print(
        f"{name:<28} {np.array2string(offset, precision=3):>30} {f'{np.median(qps):.0f}, {qps.max()}':>26} {np.median(ms):17.3f}"
    )

# %% [markdown]
# ## 3. Where LTV-MPC and NLMPC differ: the transient
#
# LTV-MPC and NLMPC both settle without offset.  Where they can differ is in the minutes
# after the set-point change, when the levels move within one horizon and a linearisation at
# the current state is no longer exact over the whole plan.

# %%
window = slice(K // 2, K // 2 + 120)  # the 600 s after the set-point change
X_nl = runs["NLMPC (SQP)"][0]
for name, (X, R, _, _) in runs.items():
    iae = np.abs(X[1:][window, :2] - R[window, :2]).sum() * model.dt
    gap = np.abs(X[1:][window] - X_nl[1:][window]).max() * 1e3
    print(f"{name:<28} integrated |error| of h1, h2 over 600 s: {iae:6.2f} m·s   largest gap to NLMPC: {gap:6.2f} mm")

# %% [markdown]
# On this tank the transient gap between LTV-MPC and NLMPC is a fraction of a millimetre: over
# a 25 s horizon the tank is nearly linear around the current state.  LMPC, whose one
# linearisation is at $h_0$, is the one that stands out.
#
# ## 4. On a plant the model gets wrong
#
# Now the plant is the fine-scale tank (pump curves, pipe losses, valve split error, ...): the
# controllers still predict with the Torricelli model.  One set-point, 1500 s.

# %%
short = schedule_from_levels(model, [(1500.0, 0.50, 0.75)])
for name, make in (("LMPC", lambda: LMPC(model)), ("LTV-MPC", lambda: LTVMPC(model)), ("NLMPC (SQP)", lambda: NLMPC(model))):
    traj = simulate(FinePlant(), make(), short, PAPER_X0)
    err = steady_state_error(traj, short)
    print(f"{name:<12} steady-state error (paper's metric) {err.sse_mm:6.2f} mm   per tank {np.round(err.per_tank_mm, 2)} mm")

# %% [markdown]
# On the fine plant LTV-MPC and NLMPC agree to about a hundredth of a millimetre:
# both converge to the steady state *of the Torricelli model*, which the fine plant does not
# share, and LMPC's error is of the same size, with a different split over the tanks.
# Removing that offset needs either a model identified on the plant (notebook 3) or an
# estimate of the mismatch (notebook 4).
#
# ## Exercise
#
# 1. Replace the second set-point by (0.90, 0.75) (the paper's last segment).  Which
#    controller keeps the largest offset, and why does the sign of LMPC's offset change?
# 2. Build `NLMPC(model, sqp=SQPSettings(hessian="exact"))` and compare `sol.sqp_iterations`
#    with the Gauss-Newton default on the first steps after the set-point change.  Is the
#    closed loop different?  Is the step time?
# 3. `LTVMPC(model, relinearize="trajectory")` linearises every stage along the previous plan
#    (one SQP iteration per step).  Where does its transient land between LTV-MPC and NLMPC?
# 4. Lengthen the horizon to 20 for all four.  Does the gap between LTV-MPC and NLMPC grow or
#    shrink?  Think about how far the state moves within the horizon.
