"""Example 8: offset-free MPC on a plant the model gets wrong, and the least error it allows.

LMPC's model is the Torricelli tank; the plant is the fine-scale tank (pump curves, pipe
losses, valve split error...), so the plain controller keeps a steady offset.
``OffsetFreeMPC`` adds an integrating disturbance, a Kalman filter for it and a
steady-state target each step.  Which target depends on what you want:

- ``"setpoints"``: h1, h2 exactly at their set-points (two pumps, two levels);
- ``"references"``: the steady state closest to all four references (least squares);
- ``"references-l1"``: the least mean absolute error to all four, the paper's metric.

Two pumps cannot set four levels, so the paper's 4-tank metric has a floor set by the
plant itself; ``convexmpc.study.steady_bound`` finds it by holding constant inputs on the plant.
Run: ``python examples/08_offset_free.py`` (about half a minute).
"""

import numpy as np

from convexmpc import LMPC, OffsetFreeMPC, simulate
from convexmpc.sim.metrics import steady_state_error
from convexmpc.study.benchmark import PAPER_X0, schedule_from_levels
from convexmpc.study.steady_bound import schedule_references, steady_error_bound
from plants import FineEffects, FinePlant, QuadrupleTank

model = QuadrupleTank()
schedule = schedule_from_levels(model, [(3000.0, 0.5, 0.75)])  # one segment of the paper's Table 3

controllers = {
    "LMPC (plain)": LMPC(model),
    "LMPC + OF, target=setpoints": OffsetFreeMPC(LMPC(model), controlled=(0, 1)),
    "LMPC + OF, target=references": OffsetFreeMPC(LMPC(model), target="references"),
    "LMPC + OF, target=references-l1": OffsetFreeMPC(LMPC(model), target="references-l1"),
}
for name, ctrl in controllers.items():
    plant = FinePlant(effects=FineEffects.noise_free())  # a fresh plant for each run
    err = steady_state_error(simulate(plant, ctrl, schedule, PAPER_X0), schedule)
    tanks = "  ".join(f"h{i + 1} {e:6.2f}" for i, e in enumerate(err.per_tank_mm))
    print(f"{name:<33} sse = {err.sse_mm:5.2f} mm   per tank (mm): {tanks}")

# the least 4-tank error any constant input leaves on this plant (a coarse search: a few seconds)
bound = steady_error_bound(schedule_references([(0.5, 0.75)]), grid=(12, 15), zooms=1, points=9)
u = np.round(bound.inputs[0], 3)
print(f"plant's own floor for this segment: {bound.mean_abs_mm[0]:.2f} mm at u = {u} m³/h (convexmpc steady-bound)")
