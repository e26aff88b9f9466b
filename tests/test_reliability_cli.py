"""Reliability (issue #19): every command-line error is one line naming the option or the file, exit 2,
found before the long work starts; the unconverged steps are counted beside the fallbacks.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

import convexmpc.study.compare as compare
import convexmpc.study.scenarios as scenarios
from convexmpc import SolveStatus
from convexmpc.sim.closed_loop import Trajectory
from convexmpc.sim.metrics import TrackingError, step_time_stats
from convexmpc.study.cli import main


def _one_error_line(capfd: pytest.CaptureFixture[str]) -> str:
    _, err = capfd.readouterr()
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got {err!r}"
    return lines[0]


@pytest.fixture
def no_long_work(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any simulation, generation or training started is a test failure: the checks come first."""

    def forbidden(*_: object, **__: object) -> None:
        raise AssertionError("the long work started before the arguments were checked")

    monkeypatch.setattr(compare, "simulate", forbidden)
    monkeypatch.setattr(scenarios, "simulate", forbidden)
    monkeypatch.setattr("nn.dataset.excitation", forbidden)
    monkeypatch.setattr("nn.architecture_sweep.sweep", forbidden)
    monkeypatch.setattr("convexmpc.study.steady_bound.steady_error_bound", forbidden)
    monkeypatch.setattr("pythonfmu.builder.FmuBuilder.build_FMU", staticmethod(forbidden))


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["generate-data", "--out", "{tmp}/set", "--prbs-days", "inf"], "--prbs-days"),
        (["generate-data", "--out", "{tmp}/set", "--prbs-days", "nan"], "--prbs-days"),
        (["generate-data", "--out", "{tmp}/set", "--constant-days", "-1"], "--constant-days"),
        (["generate-data", "--out", "{tmp}/set", "--seed", "-1"], "--seed"),
        (["generate-data", "--out", "{tmp}/set", "--runs", "0"], "--runs"),  # not the profile's 32
        (["identify", "--data", "{tmp}/set", "--out", "{tmp}/m", "--epochs", "0"], "--epochs"),  # not the profile's 30
        (["identify", "--data", "{tmp}/set", "--out", "{tmp}/m", "--workers", "0"], "--workers"),
        (["identify", "--data", "{tmp}/set", "--out", "{tmp}/m", "--seed", "-3"], "--seed"),
        (["identify", "--data", "{tmp}/set", "--out", "{tmp}/m", "--dask", "not an address"], "--dask"),
        (["identify", "--data", "{tmp}/set", "--out", "{tmp}/m", "--dask", "tcp://host"], "--dask"),
        (["compare", "--horizon", "0"], "--horizon"),
        (["compare", "--seed", "-1"], "--seed"),
        (["faults", "--workers", "0"], "--workers"),
        (["faults", "--horizon", "-2"], "--horizon"),
        (["compare", "--seed", "x"], "--seed"),  # argparse's own errors are one line too
        (["generate-data", "--out", "{tmp}/set", "--profile", "huge"], "--profile"),
    ],
)
def test_bad_values_are_one_line_errors_naming_the_option(
    argv: list[str], option: str, tmp_path: Path, capfd: pytest.CaptureFixture[str], no_long_work: None
) -> None:
    args = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    try:
        code = main(args)
    except SystemExit as exc:  # argparse
        code = exc.code  # type: ignore[assignment]
    line = _one_error_line(capfd)
    assert code == 2
    assert option in line and "error" in line, line
    assert sorted(os.listdir(tmp_path)) == []


@pytest.fixture
def read_only(tmp_path: Path) -> Path:
    """A folder nobody can write into: mode 0555, or, for root (whom modes do not stop), /sys."""
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        return ro
    ro = Path("/sys")
    try:  # sysfs creates no files, not even for root
        os.close(os.open(ro / ".convexmpc-test-probe", os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    except OSError:
        return ro
    (ro / ".convexmpc-test-probe").unlink()  # pragma: no cover
    pytest.skip("no read-only folder to test with")  # pragma: no cover


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["compare", "--controllers", "lmpc", "--json", "{ro}/results.json"], "--json"),
        (["compare", "--controllers", "lmpc", "--out", "{ro}/run"], "--out"),
        (["faults", "--controllers", "lmpc", "--markdown", "{ro}/faults.md"], "--markdown"),
        (["faults", "--controllers", "lmpc", "--json", "{ro}/deep/er/faults.json"], "--json"),
        (["steady-bound", "--json", "{ro}/bound.json"], "--json"),
        (["generate-data", "--out", "{ro}/set"], "--out"),
        (["identify", "--data", "{tmp}/set", "--out", "{ro}/models/fnn"], "--out"),
        (["export-fmu", "--out", "{ro}/tank.fmu"], "--out"),
    ],
)
def test_a_read_only_destination_is_refused_before_the_run(
    argv: list[str], option: str, read_only: Path, tmp_path: Path, capfd: pytest.CaptureFixture[str], no_long_work: None
) -> None:
    args = [a.replace("{ro}", str(read_only)).replace("{tmp}", str(tmp_path)) for a in argv]
    assert main(args) == 2
    line = _one_error_line(capfd)
    assert option in line and "not writable" in line and str(read_only) in line, line


def test_a_destination_under_a_file_is_refused_before_the_run(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], no_long_work: None
) -> None:
    (tmp_path / "plain").write_text("a file", encoding="utf-8")
    assert main(["compare", "--controllers", "lmpc", "--json", str(tmp_path / "plain" / "r.json")]) == 2
    line = _one_error_line(capfd)
    assert "--json" in line and "is not a folder" in line


START, END = scenarios.MARKERS


@pytest.mark.parametrize(
    "text",
    [
        f"# Faults\n\nhand-written\n{START}\nold table\n",  # no end marker
        f"# Faults\n{END}\nold table\n{START}\nnotes\n",  # end before start
        f"{START}\na\n{END}\n{START}\nb\n{END}\n",  # two blocks
    ],
)
def test_faults_markdown_with_unpaired_markers_is_refused_and_kept(
    text: str, tmp_path: Path, capfd: pytest.CaptureFixture[str], no_long_work: None
) -> None:
    md = tmp_path / "faults.md"
    md.write_text(text, encoding="utf-8")
    assert main(["faults", "--controllers", "lmpc", "--markdown", str(md), "--force"]) == 2
    line = _one_error_line(capfd)
    assert "--markdown" in line and str(md) in line and "unchanged" in line
    assert md.read_text(encoding="utf-8") == text
    with pytest.raises(Exception, match="expected one of each"):  # the library refuses it too
        scenarios.write_markdown(md, f"{START}\nnew\n{END}\n", overwrite=True)
    assert md.read_text(encoding="utf-8") == text


# ---- unconverged steps ----------------------------------------------------------------------------
def _trajectory(statuses: list[SolveStatus]) -> Trajectory:
    k = len(statuses)
    return Trajectory(
        t=np.arange(k + 1) * 5.0,
        x=np.full((k + 1, 4), 0.6),
        y=np.full((k + 1, 4), 0.6),
        u=np.ones((k, 2)),
        x_ref=np.full((k, 4), 0.6),
        u_ref=np.ones((k, 2)),
        step_time=np.full(k, 1e-3),
        iterations=np.ones(k, dtype=np.int64),
        status=tuple(statuses),
    )


def test_unconverged_steps_are_counted_and_shown_beside_the_fallbacks() -> None:
    S = SolveStatus
    traj = _trajectory([S.SOLVED, S.MAX_ITER, S.FALLBACK, S.MAX_ITER, S.SOLVED_INACCURATE, S.MAX_ITER])
    assert (traj.unconverged, traj.fallbacks) == (3, 1)
    err = TrackingError(sse_mm=1.0, per_tank_mm=np.ones(4), per_segment_mm=np.ones(1), per_segment_tank_mm=np.ones((1, 4)))
    result = compare.ControllerResult("NLMPC", traj, err, step_time_stats(traj))
    head, _, row = compare.format_table([result]).splitlines()
    assert head.split()[head.split().index("fallbacks") + 1] == "unconverged"
    for column, value in (("fallbacks", "1"), ("unconverged", "3")):  # right-aligned under its heading
        end = head.index(column) + len(column)
        assert row[:end].split()[-1] == value
    data = compare.result_to_json(result)
    assert (data["fallbacks"], data["unconverged"]) == (1, 3) and "sse_mm" in data and "step_ms_median" in data
    fault = scenarios.FaultResult("none", "NLMPC", (), 1.0, 1.0, 0.0, traj.fallbacks, traj.unconverged, 0, 0.0, 0, 1.0, 2.0, traj)
    table = scenarios.format_table([fault]).splitlines()
    cells = [c.strip() for c in table[0].strip("|").split("|")]
    values = [c.strip() for c in table[2].strip("|").split("|")]
    assert cells[cells.index("fallbacks") + 1] == "unconverged" and values[cells.index("unconverged")] == "3"
    (row_json,) = scenarios.results_to_json([fault])
    assert (row_json["fallbacks"], row_json["unconverged"]) == (1, 3)


def test_a_convergence_warning_is_one_line_on_stderr(monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]) -> None:
    """The once-per-run ConvergenceWarning of an SQP controller reads as one CLI line, not a source listing."""
    import warnings

    import convexmpc.study.cli as cli
    from convexmpc import ConvergenceWarning

    def warn_and_finish(args: object) -> int:
        text = "NNMPC: the SQP stopped unconverged (max_iter, 100 QPs);\n  the best iterate is applied"
        warnings.warn(text, ConvergenceWarning, stacklevel=2)
        warnings.warn("something else", RuntimeWarning, stacklevel=2)
        return 0

    monkeypatch.setattr(cli, "_compare", warn_and_finish)
    before = warnings.showwarning
    with warnings.catch_warnings():
        warnings.simplefilter("always")  # as outside pytest (whose settings make warnings errors)
        assert main(["compare"]) == 0
    assert warnings.showwarning is before  # restored after the command
    _, err = capfd.readouterr()
    lines = err.strip().splitlines()
    assert lines[0] == "convexmpc: warning: NNMPC: the SQP stopped unconverged (max_iter, 100 QPs); the best iterate is applied"
    assert any("RuntimeWarning: something else" in line for line in lines[1:])  # other warnings as Python shows them
