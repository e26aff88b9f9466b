"""Every example runs as a script and prints what it promises (a smoke test, in CI)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"

#: script -> regular expressions its output must match
EXPECTED = {
    "01_simulate_tank.py": [r"\(0\.50, 0\.75\) -> h3=0\.305 m, h4=1\.200 m, q=\(2\.201, 1\.361\)", r"after 1 h: 0\.\d mm"],
    "02_lmpc_in_20_lines.py": [r"offset after 3000 s: \[", r"OSQP it\."],
    "03_cvxpy_beside_fast_path.py": [r"largest difference in the plan: \d\.\de-(0[6-9]|1\d)", r"ratio \d+x"],
    "04_ltv_vs_nonlinear.py": [r"NLMPC \(SQP, converged\)\s+sse =\s+0\.00\d\d mm", r"LMPC \(fixed linearisation\)\s+sse ="],
    "05_bring_your_own_plant.py": [
        r"batched: step \(3, 2\), jacobians \(3, 2, 2\) and \(3, 2, 1\)",
        r"final angle 60\.0\d deg \(target 60\), status solved",
    ],
    "06_train_small_network.py": [r"one-step MSE: train \d\.\d\de-0[5-7]", r"network\s+open-loop MSE after 1 step"],
    "07_nn_mpc.py": [r"NN-MPC \(shipped network\)\s+sse =\s+\d+\.\d\d mm .* fallbacks 0"],
    "09_outputs_and_targets.py": [
        r"T set-point 330\.0 K: T = 330\.00 K.*exact True",
        r"T set-point 500\.0 K: .*exact False, reference outside True",
    ],
    "10_input_rates.py": [r"\|du\| <= 0\.2\s+largest \|du\| = 0\.200 m³/h"],
    "11_polytopes_and_terminal_sets.py": [
        r"hard h1 \+ h2 <= 1\.15 m: largest h1 \+ h2 = 1\.1[0-4]\d\d m",
        r"double integrator from -3 m: x_N = \[ ?-?0\. +-?0\.\]",
    ],
    "12_previews_disturbances_online.py": [
        r"preview False: the pumps start to move at t = 1000 s",
        r"preview True : the pumps start to move at t =  9\d\d s",
        r"measured, d=\s+offset of h1, h2 after 2000 s: \[ ?-?0\.\d+ +-?0\.\d+\] mm",
        r"Q = diag\(10, 10, 0\.1, 0\.1\).*status solved",
    ],
    "08_offset_free.py": [
        r"target=setpoints\s+sse =\s+\d+\.\d\d mm\s+per tank \(mm\): h1\s+0\.00\s+h2\s+0\.00",
        r"target=references-l1\s+sse =\s+(?P<l1>\d+\.\d\d) mm",
        r"plant's own floor for this segment: \d+\.\d\d mm",
    ],
}


def test_every_example_is_covered() -> None:
    scripts = sorted(p.name for p in EXAMPLES.glob("[0-9][0-9]_*.py"))
    assert scripts == sorted(EXPECTED), "add the new example to EXPECTED (and to examples/README.md)"
    index = (EXAMPLES / "README.md").read_text()
    for name in scripts:
        assert name in index, f"{name} is missing from examples/README.md"


@pytest.mark.parametrize("script", sorted(EXPECTED))
def test_example_runs(script: str) -> None:
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / script)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=EXAMPLES.parent,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    for pattern in EXPECTED[script]:
        assert re.search(pattern, proc.stdout), f"{script}: no match for {pattern!r} in:\n{proc.stdout[-2000:]}"
