"""The layers: what each import loads, the missing-extra errors, the public names of every package."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

from convexmpc.errors import MissingDependencyError

HEAVY = ("osqp", "clarabel", "daqp", "torch", "cvxpy", "matplotlib", "fmpy")


def _loaded_after(statement: str) -> list[str]:
    code = f"import sys; {statement}; print(' '.join(sorted({{m.split('.')[0] for m in sys.modules}})))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    return [m for m in HEAVY if m in out]


@pytest.mark.parametrize(
    "statement",
    [
        "import plants.quadruple_tank",
        "import convexmpc.errors",
        "import convexmpc",
        "import plants",
        "import nn",
        "import convexmpc.model",
    ],
)
def test_plants_and_leaves_load_no_solver_and_no_torch(statement: str) -> None:
    assert _loaded_after(statement) == []


def test_a_controller_loads_its_qp_solver_but_no_torch() -> None:
    loaded = _loaded_after("from convexmpc import LMPC")
    assert "osqp" in loaded and "torch" not in loaded and "cvxpy" not in loaded


@pytest.mark.parametrize(
    ("module", "missing", "extra"),
    [
        ("nn.network", "torch", "nn"),
        ("convexmpc.control.cvxpy_formulation", "cvxpy", "cvxpy"),
    ],
)
def test_a_missing_extra_names_the_pip_install(module: str, missing: str, extra: str, monkeypatch: pytest.MonkeyPatch) -> None:
    for name in [m for m in sys.modules if m == module or m.startswith(module + ".")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, missing, None)  # "import missing" raises ImportError
    with pytest.raises(MissingDependencyError, match=rf"pip install 'convexmpc\[{extra}\]'"):
        importlib.import_module(module)


def test_the_plotting_extra_is_named_when_matplotlib_is_missing(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from convexmpc.study import report

    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(MissingDependencyError, match=r"convexmpc\[plot\]"):
        report._figure()


@pytest.mark.parametrize(
    ("package", "names"),
    [
        ("convexmpc", ["LMPC", "LTVMPC", "NLMPC", "NNMPC", "OffsetFreeMPC", "Solution", "simulate", "Schedule"]),
        ("convexmpc.model", ["Model", "ContinuousModel", "ModelPlant", "Plant", "AffineModel", "check_model"]),
        ("plants", ["QuadrupleTank", "FinePlant", "FMUPlant", "FaultyPlant", "make_plant"]),
        ("plants.fmu", ["FMUPlant", "export_fmu"]),
        ("nn", ["NetworkModel", "FNN", "train", "sweep", "load_network"]),
    ],
)
def test_public_classes_are_importable_from_their_package(package: str, names: list[str]) -> None:
    mod = importlib.import_module(package)
    for name in names:
        assert name in mod.__all__
        assert getattr(mod, name) is not None
    assert set(mod.__all__) <= set(dir(mod))


def test_an_unknown_name_is_an_attribute_error() -> None:
    import convexmpc

    with pytest.raises(AttributeError, match="no attribute 'LMCP'"):
        convexmpc.LMCP  # noqa: B018
