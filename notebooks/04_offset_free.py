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
# # Offset-free control on a mismatched plant
#
# The controller predicts with the Torricelli model; the plant is the fine-scale tank, whose
# pumps deliver less than the model thinks and whose valves split the flow differently.  A
# plain MPC settles where *its model* meets the set-point, which on the plant is some
# millimetres off.  Offset-free MPC estimates a constant disturbance $d$ that explains the
# mismatch, corrects the prediction with it and recomputes its steady-state target every step.
#
# **What you should observe**
#
# 1. Plain LMPC keeps a steady offset of about a centimetre on $h_1, h_2$; offset-free LMPC
#    brings both to their set-points to a fraction of a millimetre, with the *same* model.
# 2. The disturbance estimate $\hat d$ converges to a constant: the mismatch at that
#    operating point, in metres per sample.
# 3. Two pumps cannot set four levels: with $h_1, h_2$ exact, $h_3, h_4$ sit where the plant
#    puts them.  Which levels to favour is a choice of target, and the least four-tank error
#    is a property of the plant, not of the controller.
# 4. With only two sensors ($h_1, h_2$) a state disturbance is not observable; a disturbance
#    on the two inputs is, and is offset free on the measured levels.

# %%
import matplotlib.pyplot as plt
import numpy as np

from convexmpc import LMPC, ConfigurationError, OffsetFreeMPC
from convexmpc.study.benchmark import PAPER_X0
from plants import FineEffects, FinePlant, QuadrupleTank

np.set_printoptions(precision=3, suppress=True)
model = QuadrupleTank()
x_ref, u_ref = model.steady_state(0.50, 0.75)  # the Torricelli model's steady state for h1 = 0.50, h2 = 0.75
K = 600  # 3000 s


def run(ctrl, measure=slice(None), ref=None):
    """Measure, step, advance on a fresh noise-free fine plant; record the true levels and the estimate."""
    plant = FinePlant(effects=FineEffects.noise_free())
    plant.reset(np.array(PAPER_X0))
    X, D = [plant.true_state()], []
    for _ in range(K):
        sol = ctrl.step(plant.measure()[measure], x_ref if ref is None else ref, u_ref if ref is None else None)
        plant.advance(sol.u)
        X.append(plant.true_state())
        D.append(getattr(ctrl, "d_hat", np.zeros(0)))
    return np.array(X), np.array(D)


# %% [markdown]
# ## 1. Plain and offset-free LMPC
#
# `OffsetFreeMPC(LMPC(model), controlled=(0, 1))`: every level measured, one integrating
# disturbance per state ($x_{k+1} = f(x_k, u_k) + d_k$), an extended Kalman filter for
# $(x, d)$, and the target "the steady state of $f + \hat d$ with $h_1, h_2$ at their set-points".

# %%
plain, _ = run(LMPC(model))
of_ctrl = OffsetFreeMPC(LMPC(model), controlled=(0, 1))
offset_free, d_hat = run(of_ctrl)

t = np.arange(K + 1) * model.dt
fig, axes = plt.subplots(1, 3, figsize=(13, 3.5))
for i in range(2):
    axes[i].plot(t, plain[:, i], label="LMPC")
    axes[i].plot(t, offset_free[:, i], label="LMPC + offset-free")
    axes[i].axhline(x_ref[i], color="k", ls=":", lw=0.8)
    axes[i].set(xlabel="t (s)", ylabel="level (m)", title=f"h{i + 1} (dotted: set-point)", ylim=(x_ref[i] - 0.1, x_ref[i] + 0.1))
axes[0].legend()
axes[2].plot(t[1:], 1e3 * d_hat)
axes[2].set(xlabel="t (s)", ylabel="mm per 5 s", title="disturbance estimate d̂ (one per tank)")
plt.tight_layout()
plt.show()
print("final error, h1..h4 (mm): plain       ", 1e3 * (plain[-1] - x_ref))
print("final error, h1..h4 (mm): offset-free ", 1e3 * (offset_free[-1] - x_ref))

# %% [markdown]
# $h_1$ and $h_2$ are where they should be.  $h_3$ and $h_4$ are not at the *Torricelli*
# steady state `x_ref`, and cannot be: for $h_1, h_2$ at their set-points the plant needs
# particular pump flows, and those flows fix $h_3, h_4$.  The metric of the paper averages
# the error over all four tanks, so the offset-free controller scores *worse* on it than
# the plain one.
#
# ## 2. Which steady state to aim at
#
# The target is a choice (`target=`):
#
# - `"setpoints"`: $h_1, h_2$ exact (above);
# - `"references"`: the steady state closest to all four references, least squares;
# - `"references-l1"`: the least mean absolute error over the four tanks, the paper's metric.
#
# And the least four-tank error that *any* constant input leaves on this plant can be found
# without a controller at all: hold constant inputs on the plant until it settles, and search
# over the inputs (`convexmpc steady-bound`, `convexmpc.study.steady_bound`).  For this
# set-point it is 6.30 mm, at $u = (2.312, 1.253)$ m³/h (the table in the guide's
# "Offset-free on the rig" page; exercise 5 recomputes it).

# %%
for target in ("references", "references-l1"):
    X, _ = run(OffsetFreeMPC(LMPC(model), target=target))
    err = np.abs(X[-1] - x_ref) * 1e3
    print(f"target={target!r:<16} |error| h1..h4 (mm) {err}   mean {err.mean():.2f} mm")
err = np.abs(offset_free[-1] - x_ref) * 1e3
print(f"target='setpoints'     |error| h1..h4 (mm) {err}   mean {err.mean():.2f} mm")
err = np.abs(plain[-1] - x_ref) * 1e3
print(f"plain LMPC             |error| h1..h4 (mm) {err}   mean {err.mean():.2f} mm")
print("the plant's own floor (convexmpc steady-bound): mean 6.30 mm")

# %% [markdown]
# The L1 target reaches the plant's floor: it puts two of the four levels exactly on their
# references, as many as there are pumps, and it is not $h_1, h_2$.
#
# ## 3. Only two sensors
#
# Measure only $h_1, h_2$.  The disturbance model must then have no more disturbances than
# measurements, or the estimator cannot tell them apart: four state disturbances from two
# sensors are refused when the controller is built.

# %%
levels = [[1, 0, 0, 0], [0, 1, 0, 0]]  # the tracked outputs y = (h1, h2)
try:
    OffsetFreeMPC(LMPC(model, outputs=levels, Q=np.eye(2)), measured=(0, 1), disturbance="state")
except ConfigurationError as exc:
    print("refused:", exc)

partial = OffsetFreeMPC(LMPC(model, outputs=levels, Q=np.eye(2)), measured=(0, 1))  # input disturbances (the default here)
print("disturbance model:", partial.disturbance_model.kind, "| target:", partial.target_mode)
X, D = run(partial, measure=slice(0, 2), ref=x_ref[:2])
print("final error h1, h2 (mm):", 1e3 * (X[-1, :2] - x_ref[:2]), "  estimated pump errors d̂ (m³/h):", D[-1])

# %% [markdown]
# With two sensors the disturbance is on the two pumps ($B_d = B$): "the pumps deliver
# $\hat d$ more than commanded".  That is observable from two levels, and offset free on them:
# after 3000 s $h_1, h_2$ are within 0.2 mm and still closing (it is slower than with four
# sensors, because the filter must infer the upper tanks from the lower ones).
#
# ## Exercise
#
# 1. Switch the sensor noise on (`FineEffects.all_on()` in `run`).  The levels now jitter
#    around the set-point.  Raise `disturbance_noise` in
#    `OffsetFreeMPC(..., estimator=EstimatorSettings(disturbance_noise=1e-5))` (import it from
#    `convexmpc`): the offset goes away faster; what happens to the inputs?
# 2. Wrap `NLMPC(model)` instead of `LMPC(model)`.  Is the steady state different?  Why not?
#    (Hint: what does the target calculation use as the model?)
# 3. Measure only $h_1$ (`measured=(0,)`) with two tracked outputs.  Read the error message:
#    which condition fails?
# 4. Replace the set-point by (0.30, 0.30), far from LMPC's linearisation point.  Plain LMPC's
#    offset grows; does the offset-free one?
# 5. Recompute the floor: `steady_error_bound(schedule_references([(0.50, 0.75)]), grid=(12, 15),
#    zooms=1, points=9)` (from `convexmpc.study.steady_bound`; it holds a few hundred constant
#    inputs on the plant, so it takes tens of seconds).  Compare its inputs with the last input
#    of the `"references-l1"` run.
