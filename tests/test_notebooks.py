"""Every teaching notebook (a jupytext percent file in notebooks/) runs top to bottom, and is listed in the index.

Each executed copy is kept in ``build/notebooks/NAME.ipynb`` (ignored by git) with the hash of
its source: the docs build (``docs/_hooks/pages.py``) shows the outputs of a copy whose source
is unchanged.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

import pytest

jupytext = pytest.importorskip("jupytext")
nbclient = pytest.importorskip("nbclient")
nbformat = pytest.importorskip("nbformat")

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.py"))
EXECUTED = ROOT / "build" / "notebooks"


def test_the_index_lists_every_notebook() -> None:
    index = (ROOT / "notebooks" / "README.md").read_text(encoding="utf-8")
    assert NOTEBOOKS, "no notebooks found"
    for path in NOTEBOOKS:
        assert path.name in index, f"{path.name} is missing from notebooks/README.md"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path: Path) -> None:
    nb = jupytext.read(path)
    text = "\n".join(c.source for c in nb.cells if c.cell_type == "markdown")
    assert "What you should observe" in text, f"{path.name}: say what the student should observe"
    assert "## Exercise" in text, f"{path.name}: give the student an exercise"
    client = nbclient.NotebookClient(nb, timeout=240, kernel_name="python3", resources={"metadata": {"path": str(ROOT)}})
    start = time.perf_counter()
    client.execute()
    seconds = time.perf_counter() - start
    nb.metadata["convexmpc_source_sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    nb.metadata["convexmpc_seconds"] = round(seconds, 1)
    EXECUTED.mkdir(parents=True, exist_ok=True)
    nbformat.write(nb, EXECUTED / f"{path.stem}.ipynb")
