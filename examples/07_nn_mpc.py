"""Example 7: NN-MPC with the shipped network, beside NLMPC, on the fine-scale plant.

The network in ``nn/models/`` was identified from the fine plant by ``convexmpc
generate-data`` and ``convexmpc identify``; its card is checked against the plant. The same
SQP core runs on the network (NN-MPC) and on the Torricelli model (NLMPC).
Run: ``python examples/07_nn_mpc.py``
"""

from convexmpc import NLMPC, NNMPC, simulate
from convexmpc.sim.metrics import steady_state_error, step_time_stats
from convexmpc.study.benchmark import PAPER_X0, schedule_from_levels
from convexmpc.study.identify import load_shipped_model
from plants import FinePlant, QuadrupleTank

plant = FinePlant()  # every physical effect on, exact sensors
torricelli = QuadrupleTank()
schedule = schedule_from_levels(torricelli, [(3000.0, 0.65, 0.65), (6000.0, 0.50, 0.75)])
network = load_shipped_model()

for name, ctrl in (("NLMPC (Torricelli model)", NLMPC(torricelli)), ("NN-MPC (shipped network)", NNMPC(network))):
    traj = simulate(plant, ctrl, schedule, PAPER_X0)
    err = steady_state_error(traj, schedule)
    t = step_time_stats(traj)
    print(f"{name:<26} sse = {err.sse_mm:6.2f} mm   median step {t.median_ms:.2f} ms   fallbacks {traj.fallbacks}")
