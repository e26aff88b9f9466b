"""The Python blocks of the guide run, so the guide does not rot.

Each listed page's ```python blocks run in order in one namespace, after a preamble that
stands in for what the page's text assumes (``plant``, ``ctrl``, ...).  Pages whose blocks
need large files, a cluster or an FMU (network, Dask, FMU) are covered by the examples and
their own tests instead; blocks that are fragments of a loop are skipped by index.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from convexmpc.errors import DimensionError

DOCS = Path(__file__).resolve().parent.parent / "docs"

TANK = (
    "import numpy as np\nfrom convexmpc import LMPC\nfrom plants import QuadrupleTank\n"
    "plant = model = QuadrupleTank()\nctrl = LMPC(plant)\nx = np.full(4, 0.6)\nx_ref, u_ref = plant.steady_state(0.5, 0.75)\n"
)

#: page -> (preamble, block indices to skip, {block index: the exception it demonstrates})
PAGES: dict[str, tuple[str, set[int], dict[int, type[Exception]]]] = {
    "index.md": ("", set(), {}),
    "getting-started/first-lmpc.md": ("", set(), {}),
    "getting-started/closed-loop.md": ("", {1}, {}),  # block 1: the three lines of a step, for reading
    "getting-started/solution.md": (TANK, set(), {}),
    "concepts/problem.md": (TANK + "y_ref = x_ref\ny_preview = np.tile(x_ref, (6, 1))\nd = np.zeros(4)\n", set(), {}),
    "concepts/qp.md": (TANK, set(), {}),
    "concepts/soft-constraints.md": (
        TANK + "E, F = np.array([[1.0, 1, 0, 0], [0, 0, 1, 1]]), None\nlo, hi = -np.inf, [1.5, 2.0]\n",
        set(),
        {},
    ),
    "concepts/sqp.md": (TANK, set(), {}),
    "concepts/offset-free.md": (TANK + "y = x\n", set(), {}),
    "how-to/own-plant.md": ("", set(), {0: DimensionError}),
    "how-to/qp-backend.md": (TANK + "ctrl.step(x, x_ref, u_ref)\n", set(), {}),
    "how-to/rates-polytopes-terminal.md": (TANK + "lo, hi = [0.4, 0.6], [0.6, 0.9]\n", set(), {}),
    "how-to/speed.md": (TANK + "K = 3\n", set(), {}),
    "study/mismatch-dial.md": ("", set(), {}),
}


def _blocks(page: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", (DOCS / page).read_text(encoding="utf-8"), re.S)


@pytest.mark.parametrize("page", sorted(PAGES))
def test_the_python_blocks_of_the_page_run(page: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # a block that saves a file writes it here
    preamble, skip, raises = PAGES[page]
    blocks = _blocks(page)
    assert blocks, f"{page}: no python blocks (remove it from PAGES)"
    namespace: dict[str, object] = {"np": np}
    exec(compile(preamble, f"{page}:preamble", "exec"), namespace)
    for i, block in enumerate(blocks):
        if i in skip:
            continue
        code = compile(block, f"{page}:block {i}", "exec")
        if i in raises:
            with pytest.raises(raises[i]):
                exec(code, namespace)
        else:
            exec(code, namespace)
