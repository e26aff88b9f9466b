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
# # Identify a network from data, and control with it
#
# The Torricelli model is physics with textbook parameters; the real plant (here the
# fine-scale tank) has pump curves, pipe losses and a valve that does not split as designed.
# Instead of modelling those, **learn** the plant: record how it responds to an exciting input
# signal, fit a small neural network $x_{k+1} \approx f_\theta(x_k, u_k)$ to those one-step pairs,
# and hand the network to the same SQP that NLMPC uses.  This notebook does it in miniature:
# a data set of a few simulated days (the paper used 480) and a few epochs of training, all
# in well under a minute, nothing downloaded.
#
# **What you should observe**
#
# 1. The excitation (a PRBS on both pumps, then random constant flows) visits a wide range
#    of levels: the network can only be trusted where the data went.
# 2. After a few seconds of training, the network predicts the plant better than the
#    physics model does, both one step and five steps (the MPC horizon) ahead.
# 3. NN-MPC with that network leaves a smaller steady-state error on the plant than NLMPC
#    with the Torricelli model; the shipped network, trained on the paper's amount of data,
#    smaller still.
# 4. The network is just another model of the protocol: `NNMPC` is the SQP controller of
#    NLMPC with a different `model`, and the SQP's options (its Hessian) apply to it too.

# %%
import warnings

# tqdm (progress bars, none shown here) warns in a notebook without ipywidgets, at import
warnings.filterwarnings("ignore", message="IProgress not found")

import shutil
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from convexmpc import NLMPC, NNMPC, simulate
from convexmpc.model import check_model
from convexmpc.sim.metrics import steady_state_error
from convexmpc.study.benchmark import PAPER_X0, schedule_from_levels
from convexmpc.study.identify import load_shipped_model
from nn import Architecture, NetworkModel, TrainSettings, train
from nn.dataset import generate_dataset
from nn.evaluate import prediction_errors
from nn.excitation import ExcitationSettings
from plants import BatchSimulator, FineEffects, FinePlant, QuadrupleTank

workdir = Path(tempfile.mkdtemp(prefix="convexmpc-nb3-"))

# %% [markdown]
# ## 1. The identification experiment
#
# `BatchSimulator` runs many copies of the fine plant side by side (here 32, each from its
# own random initial levels and with its own excitation); `generate_dataset` records the
# one-step pairs $((u_k, x_k), x_{k+1})$ in a folder, in chunks, with a card that names the
# plant it came from.  Sensor noise is off here to keep the miniature clean.

# %%
sim = BatchSimulator(effects=FineEffects.noise_free())
train_set = generate_dataset(
    sim, workdir / "train", ExcitationSettings(prbs_days=0.25, constant_days=1.5), runs=32, seed=0, progress=False
)
test_set = generate_dataset(
    sim, workdir / "test", ExcitationSettings(prbs_days=0.1, constant_days=0.5), runs=32, seed=1, progress=False
)
print(f"{train_set.rows} training pairs, {test_set.rows} held-out pairs")

inputs = np.asarray(train_set.inputs[:: train_set.card["runs"]])  # run 0 of the training set: rows (u, x)
t_h = np.arange(len(inputs)) * sim.dt / 3600
fig, axes = plt.subplots(1, 2, figsize=(10, 3.2))
axes[0].plot(t_h, inputs[:, 0], lw=0.6, label="qa")
axes[0].plot(t_h, inputs[:, 1], lw=0.6, label="qb")
axes[0].set(xlabel="t (h)", ylabel="flow (m³/h)", title="excitation of one run: PRBS, then random levels")
axes[0].legend()
axes[1].plot(t_h, inputs[:, 2:], lw=0.6)
axes[1].set(xlabel="t (h)", ylabel="level (m)", title="the levels it produces (h1..h4)")
plt.tight_layout()
plt.show()

# %% [markdown]
# ## 2. Training
#
# A feedforward network with two hidden layers of 10 SiLU neurons, inputs $(u_k, x_k)$,
# output $x_{k+1}$ (as a normalised increment), trained by RAdam on batches of 128 with an
# 80/20 train/test split: the paper's recipe (section 5.1), with far fewer epochs.

# %%
result = train(
    train_set, architecture=Architecture(nx=4, nu=2, hidden=(10, 10)), settings=TrainSettings(epochs=15, progress=False)
)
print(f"one-step MSE: train {result.mse_train:.2e} m², test {result.mse_test:.2e} m²   ({result.seconds:.0f} s of training)")

network = NetworkModel.like(FinePlant(), result.network())  # the network as a Model: bounds, dt, analytic Jacobians
check_model(network)  # the same protocol as the tank and your own models
torricelli = QuadrupleTank()
for name, model in (("network", network), ("Torricelli model", torricelli)):
    err = prediction_errors(model, test_set, horizon=5, starts=2000)
    print(f"{name:<17} open-loop MSE on held-out data: 1 step {err.one_step:.2e} m², 5 steps {err.horizon_mse:.2e} m²")

# %% [markdown]
# ## 3. Control with it
#
# One set-point of the paper's schedule, $h_1 = 0.50$, $h_2 = 0.75$ m, for 1500 s, on the fine
# plant.  NLMPC predicts with the Torricelli model; NN-MPC with the network just trained, and
# with the network that ships in `nn/models/` (identified by `convexmpc generate-data` and
# `convexmpc identify` with the paper's amount of data and sensor noise on).

# %%
schedule = schedule_from_levels(torricelli, [(1500.0, 0.50, 0.75)])
controllers = {
    "NLMPC (Torricelli model)": NLMPC(torricelli),
    "NN-MPC (this notebook's network)": NNMPC(network),
    "NN-MPC (shipped network)": NNMPC(load_shipped_model()),
}
fig, ax = plt.subplots(figsize=(6, 3.5))
for name, ctrl in controllers.items():
    traj = simulate(FinePlant(), ctrl, schedule, PAPER_X0)
    err = steady_state_error(traj, schedule)
    unconverged = sum(s.unconverged for s in traj.status)
    print(f"{name:<33} sse = {err.sse_mm:5.2f} mm  per tank {np.round(err.per_tank_mm, 1)}  unconverged SQP steps: {unconverged}")
    ax.plot(traj.t, traj.x[:, 0], label=f"h1, {name}")
ax.axhline(0.50, color="k", ls=":", lw=0.8)
ax.set(xlabel="t (s)", ylabel="h1 (m)", ylim=(0.45, 0.65))
ax.legend(fontsize=8)
plt.tight_layout()
plt.show()

# %% [markdown]
# The network identified on the plant knows the pump curves and the valve split that the
# Torricelli model gets wrong, so its steady states are closer to the plant's.  None of the
# three is offset free: every model is still wrong somewhere, and a controller that predicts
# with a wrong model settles where *the model* meets the references.  Notebook 4 removes what
# is left.
#
# NN-MPC's SQP uses the exact Hessian by default (the network's analytic second
# derivatives): where a network is curved, a Gauss-Newton Hessian, which leaves that curvature
# out, can need many more QPs per step (exercise 2).

# %%
shutil.rmtree(workdir, ignore_errors=True)  # the data sets of this notebook

# %% [markdown]
# ## Exercise
#
# 1. Train for 2 epochs instead of 15, and for 40.  How do the test MSE, the 5-step
#    prediction error and the closed-loop `sse` move?  Is a lower one-step MSE always a better
#    controller?
# 2. Use the Gauss-Newton Hessian, `NNMPC(network, sqp=SQPSettings(hessian="gauss-newton"))`
#    (import `SQPSettings` from `convexmpc`).  How many SQP steps stop at the iteration cap
#    (the `ConvergenceWarning`, the count printed), and how long does the run take?
# 3. Shrink the experiment to `constant_days=0.3`.  Plot the levels the data visited: which
#    set-points of the paper's schedule (Table 3) are then outside the data, and what does
#    NN-MPC do there?
# 4. Switch the sensor noise on (`BatchSimulator(effects=FineEffects.all_on())`).  What does
#    the network learn from noisy levels?
