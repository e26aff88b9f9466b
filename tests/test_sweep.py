"""The mismatch sweep (convexmpc.study.sweep): cells, the results file, resuming after an interruption."""

from __future__ import annotations

import json
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest

from convexmpc.errors import BoundsError, ConfigurationError
from convexmpc.study import sweep as sweep_mod
from convexmpc.study.sweep import MARKERS, SweepConfig, format_sweep_table, run_sweep, write_sweep_markdown

#: A tiny sweep: two mismatches, one controller, two short segments, no network, no floor.
TINY = SweepConfig(alphas=(1.0, 0.0), controllers=("lmpc",), bound=False, levels=((600.0, 0.65, 0.65), (1200.0, 0.50, 0.75)))


class Interrupt(KeyboardInterrupt):
    """What Ctrl-C raises, after the first cell."""


def test_interrupted_sweep_resumes_and_skips_finished_cells(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    results = tmp_path / "results.json"
    calls: list[float] = []
    real = sweep_mod._run_cell

    def counted(alpha: float, *args: Any) -> dict[str, Any]:
        calls.append(alpha)
        return real(alpha, *args)

    monkeypatch.setattr(sweep_mod, "_run_cell", counted)

    def stop(key: str, value: Mapping[str, Any]) -> None:
        raise Interrupt

    ex = ThreadPoolExecutor(max_workers=1)
    with pytest.raises(Interrupt):
        run_sweep(TINY, tmp_path, results, executor=ex, progress=False, on_cell=stop)
    ex.shutdown(wait=True)
    saved = json.loads(results.read_text(encoding="utf-8"))
    assert list(saved["cells"]) == ["run|0.0|lmpc"]  # the first cell (alphas sorted) was kept
    first = saved["cells"]["run|0.0|lmpc"]

    calls.clear()
    with ThreadPoolExecutor(max_workers=1) as ex2:
        done = run_sweep(TINY, tmp_path, results, executor=ex2, progress=False)
    assert calls == [1.0]  # only the missing cell ran
    assert (done.cells_kept, done.cells_run) == (1, 1)
    assert done.cells["run|0.0|lmpc"] == first
    assert done.sse(0.0, "lmpc") is not None and done.sse(1.0, "lmpc") is not None
    assert done.sse(0.0, "lmpc") < done.sse(1.0, "lmpc")  # type: ignore[operator]  # the rig's model error shows

    again = run_sweep(TINY, tmp_path, results, progress=False)  # nothing left: no executor is even made
    assert (again.cells_kept, again.cells_run) == (2, 0)

    table = format_sweep_table(again)
    assert "LMPC" in table and f"{again.sse(1.0, 'lmpc'):.3f}" in table
    doc = tmp_path / "mismatch.md"
    doc.write_text(f"# Title\n\nbefore\n\n{MARKERS[0]}\nold\n{MARKERS[1]}\n\nafter\n", encoding="utf-8")
    write_sweep_markdown(again, doc)
    text = doc.read_text(encoding="utf-8")
    assert text.startswith("# Title\n\nbefore") and text.rstrip().endswith("after") and "old" not in text
    assert "| 1 |" in text and "| 0 |" in text


def test_results_of_other_settings_are_refused(tmp_path: Path) -> None:
    results = tmp_path / "results.json"
    results.write_text(json.dumps({"format": 1, "settings": {**TINY.settings(), "horizon": 7}, "cells": {}}), encoding="utf-8")
    with pytest.raises(ConfigurationError, match="other settings"):
        run_sweep(TINY, tmp_path, results, progress=False)
    results.write_text("[1, 2]", encoding="utf-8")
    with pytest.raises(ConfigurationError, match="not a mismatch-sweep results file"):
        run_sweep(TINY, tmp_path, results, progress=False)


def test_sweep_config_checks_its_arguments() -> None:
    with pytest.raises(ConfigurationError, match="controllers"):
        SweepConfig(controllers=("pid",))
    with pytest.raises(ConfigurationError, match="alphas"):
        SweepConfig(alphas=(0.5, 0.5))
    with pytest.raises(BoundsError, match="alpha"):
        SweepConfig(alphas=(1.5,))
    with pytest.raises(ConfigurationError, match="profile"):
        SweepConfig(profile="huge")
    assert SweepConfig().needs_networks and not TINY.needs_networks
    assert SweepConfig(alphas=(1.0, 0.1, 0.0)).alphas == (0.0, 0.1, 1.0)
