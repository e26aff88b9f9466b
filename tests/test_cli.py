"""The ``convexmpc`` command line (DESIGN.md, "Public API contract") and atomic file writing."""

from __future__ import annotations

import io
import json
import math
import os
import subprocess
import sys
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import pytest

from convexmpc.errors import ConfigurationError, ConvexMPCError
from convexmpc.io import atomic_write_text, write_json
from convexmpc.study.cli import build_parser, main

REQUIRED_KEYS = ("sse_mm", "step_ms_mean", "step_ms_median")
OPTIONS = ("--controllers", "--plant", "--horizon", "--json", "--force")


def check_results(path: Path) -> dict[str, object]:
    data = json.loads(path.read_text(encoding="utf-8"))
    controllers = data["controllers"]
    assert "LMPC" in controllers
    for name, row in controllers.items():
        for key in REQUIRED_KEYS:
            assert key in row, f"{name}: missing {key}"
            val = row[key]
            assert isinstance(val, float) and math.isfinite(val), f"{name}.{key} = {val!r}"
        assert row["sse_mm"] >= 0
        assert row["step_ms_mean"] > 0
        assert row["step_ms_median"] > 0
    return data


@pytest.fixture(scope="module")
def first_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int, str, str]:
    """One in-process ``convexmpc compare --json PATH`` (the default: all four controllers, the paper preset)."""
    path = tmp_path_factory.mktemp("cli") / "results.json"
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = main(["compare", "--json", str(path)])
    return path, code, out.getvalue(), err.getvalue()


FAST = ["--controllers", "lmpc", "--plant", "torricelli"]


def test_compare_exit_code_and_table(first_run: tuple[Path, int, str, str]) -> None:
    path, code, out, _ = first_run
    assert code == 0
    assert "LMPC" in out
    assert "22.189" in out  # the paper's Table 5 figure beside ours
    assert "calibrated on NLMPC's 2.720 mm" in out  # the preset says how it was made
    assert "identified on the 'paper' plant" in out  # NN-MPC says which network it predicts with
    assert str(path) in out


def test_compare_json_content(first_run: tuple[Path, int, str, str]) -> None:
    path, _, _, _ = first_run
    data = check_results(path)
    assert sorted(data["controllers"]) == ["LMPC", "LTV-MPC", "NLMPC", "NN-MPC"]  # type: ignore[call-overload]
    assert data["plant"] == "paper"  # the default plant (was "fine", the rig, before issue #18)
    assert "calibrated on NLMPC's 2.720 mm" in data["plant_label"]  # type: ignore[operator]
    row = data["controllers"]["LMPC"]  # type: ignore[index]
    assert row["paper_sse_mm"] == pytest.approx(22.189)
    assert row["steps"] == 2400
    assert data["horizon"] == 5


def test_compare_leaves_no_temp_files(first_run: tuple[Path, int, str, str]) -> None:
    path, _, _, _ = first_run
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]


def test_second_run_without_force_refuses_and_keeps_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "out.json"
    old = b'{"old": "content, not JSON of a run"}\n'
    path.write_bytes(old)
    code = main(["compare", *FAST, "--json", str(path)])
    err = capsys.readouterr().err
    assert code == 2
    assert str(path) in err
    assert "--force" in err
    assert path.read_bytes() == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]

    code = main(["compare", *FAST, "--json", str(path), "--force"])
    capsys.readouterr()
    assert code == 0
    assert path.read_bytes() != old
    check_results(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]


def test_second_run_on_real_results(first_run: tuple[Path, int, str, str], capsys: pytest.CaptureFixture[str]) -> None:
    path, _, _, _ = first_run
    before = path.read_bytes()
    code = main(["compare", *FAST, "--json", str(path)])
    err = capsys.readouterr().err
    assert code == 2
    assert str(path) in err and "--force" in err
    assert path.read_bytes() == before


@pytest.mark.parametrize("argv", [["compare", "--help"], ["compare", "-h"]])
def test_compare_help(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as ei:
        main(argv)
    assert ei.value.code == 0
    out = capsys.readouterr().out
    for opt in OPTIONS:
        assert opt in out, f"{opt} missing from help"


def test_top_level_help(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as ei:
        main(["--help"])
    assert ei.value.code == 0
    assert "compare" in capsys.readouterr().out


def test_parser_knows_every_option() -> None:
    parser = build_parser()
    args = parser.parse_args(
        ["compare", "--controllers", "lmpc", "--plant", "torricelli", "--horizon", "7", "--json", "x.json", "--force"]
    )
    assert (args.controllers, args.plant, args.horizon, args.json, args.force) == ("lmpc", "torricelli", 7, "x.json", True)


@pytest.mark.parametrize("controllers", ["foo", "lmpc,foo"])
def test_unknown_controller(controllers: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "never.json"
    code = main(["compare", "--controllers", controllers, "--json", str(path)])
    captured = capsys.readouterr()
    assert code == 2
    assert "controllers" in captured.err
    assert "foo" in captured.err
    assert not path.exists()


def test_bad_horizon_exit_code(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["compare", "--horizon", "0"])
    assert code == 2
    assert "horizon" in capsys.readouterr().err


def test_unknown_plant_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["compare", "--plant", "nosuchplant", "--controllers", "lmpc"])
    assert code == 2
    err = capsys.readouterr().err
    assert "plant" in err and "fmu:PATH" in err


def test_out_folder_gets_report_figures_and_csvs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert main(["compare", *FAST, "--out", str(out)]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == [
        "fig2_h1_h2.png",
        "fig3_h3_h4.png",
        "fig4_h2_vs_h1.png",
        "fig5_h4_vs_h3.png",
        "report.md",
        "results.json",
        "trajectory_lmpc.csv",
    ]
    report = (out / "report.md").read_text()
    assert "22.189" in report and "fig4_h2_vs_h1.png" in report
    rows = np.loadtxt(out / "trajectory_lmpc.csv", delimiter=",", skiprows=1)
    assert rows.shape == (2401, 18)
    assert main(["compare", *FAST, "--out", str(out)]) == 2  # no silent overwrite
    assert "--force" in capsys.readouterr().err


def test_subprocess_compare(tmp_path: Path) -> None:
    path = tmp_path / "sub.json"
    cmd = [sys.executable, "-m", "convexmpc.study.cli", "compare", "--controllers", "lmpc", "--json", str(path)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "LMPC" in proc.stdout and "22.189" in proc.stdout
    check_results(path)
    before = path.read_bytes()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 2
    assert str(path) in proc.stderr and "--force" in proc.stderr
    assert path.read_bytes() == before


def test_console_script_help() -> None:
    script = Path(sys.executable).with_name("convexmpc")
    if not script.exists():
        pytest.skip("console script not installed next to the interpreter")
    proc = subprocess.run([str(script), "compare", "--help"], capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    for opt in OPTIONS:
        assert opt in proc.stdout


# ---- convexmpc.io ----------------------------------------------------------------------------


def test_atomic_write_text_leaves_no_temp_files(tmp_path: Path) -> None:
    target = tmp_path / "a.txt"
    assert atomic_write_text(target, "one\n") == target
    assert target.read_text(encoding="utf-8") == "one\n"
    assert os.listdir(tmp_path) == ["a.txt"]
    atomic_write_text(target, "two\n", overwrite=True)
    assert target.read_text(encoding="utf-8") == "two\n"
    assert os.listdir(tmp_path) == ["a.txt"]


def test_atomic_write_text_refuses_overwrite(tmp_path: Path) -> None:
    target = tmp_path / "a.txt"
    target.write_text("keep", encoding="utf-8")
    with pytest.raises(ConfigurationError) as ei:
        atomic_write_text(target, "new")
    assert isinstance(ei.value, ConvexMPCError)
    assert str(target) in str(ei.value)
    assert target.read_text(encoding="utf-8") == "keep"
    assert os.listdir(tmp_path) == ["a.txt"]


def test_atomic_write_text_cleans_up_on_failure(tmp_path: Path) -> None:
    target = tmp_path / "a.txt"
    target.write_text("keep", encoding="utf-8")
    with pytest.raises(TypeError):
        atomic_write_text(target, 123, overwrite=True)  # type: ignore[arg-type]
    assert target.read_text(encoding="utf-8") == "keep"
    assert os.listdir(tmp_path) == ["a.txt"]


def test_atomic_write_text_onto_directory_cleans_up(tmp_path: Path) -> None:
    target = tmp_path / "adir"
    target.mkdir()
    (target / "inside").write_text("x", encoding="utf-8")
    with pytest.raises(OSError):
        atomic_write_text(target, "text", overwrite=True)
    assert sorted(os.listdir(tmp_path)) == ["adir"]
    assert os.listdir(target) == ["inside"]


def test_atomic_write_text_creates_parent(tmp_path: Path) -> None:
    target = tmp_path / "sub" / "dir" / "a.txt"
    atomic_write_text(target, "x")
    assert target.read_text(encoding="utf-8") == "x"
    assert os.listdir(target.parent) == ["a.txt"]


def test_write_json_round_trip(tmp_path: Path) -> None:
    target = tmp_path / "d.json"
    write_json(target, {"a": [1, 2.5], "b": None})
    assert json.loads(target.read_text(encoding="utf-8")) == {"a": [1, 2.5], "b": None}
    assert os.listdir(tmp_path) == ["d.json"]


def test_compare_out_refuses_a_folder_with_results_but_no_report(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """--out without --force refuses any report file, not only report.md; the file is left as it was."""
    from convexmpc.study.cli import main

    (tmp_path / "results.json").write_text("{}\n")
    assert main(["compare", "--controllers", "lmpc", "--plant", "torricelli", "--out", str(tmp_path)]) == 2
    assert (tmp_path / "results.json").read_text() == "{}\n"


def test_bad_worker_count_exit_code(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["compare", *FAST, "--workers", "0"]) == 2
    assert "--workers" in capsys.readouterr().err
