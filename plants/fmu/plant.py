"""Any FMI 2.0 co-simulation FMU as a :class:`convexmpc.model.protocol.Plant`, stepped through fmpy.

As in the paper (section 5.3), the FMU is paused every ``dt``: the master sets the inputs,
calls ``doStep(t, dt)``, and reads the outputs.  Inputs and outputs are mapped by name.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import ConfigurationError, DimensionError, NotFiniteError, SolverError, missing_extra

__all__ = ["FMUPlant"]

FloatArray = NDArray[np.float64]
ParamValue = float | int | bool | str


class FMUPlant:
    """A co-simulation FMU driven in steps of ``dt`` seconds.

    Parameters
    ----------
    path
        The ``.fmu`` file.
    inputs
        Names of the FMU's input variables, in the order of ``u`` (default: the quadruple
        tank's ``qa``, ``qb``).
    outputs
        Names of the outputs holding the true plant states, in the order of ``x``.
    measured
        Names of the outputs holding the measurements (default: ``outputs``).
    initial
        Names of the parameters that take the initial state ``x0`` at :meth:`reset`
        (None: the FMU's own start values).
    seed_parameter
        Name of an Integer parameter that takes the ``seed`` of :meth:`reset` (None: none).
    parameters
        Other start values to set before initialisation, by name.
    dt
        Communication step, seconds.
    u_min, u_max
        Input bounds (for information; the controllers have their own).

    Raises
    ------
    ConfigurationError
        Missing or corrupt file, an FMU without co-simulation, unknown variable names.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        inputs: Sequence[str] = ("qa", "qb"),
        outputs: Sequence[str] = ("h1", "h2", "h3", "h4"),
        measured: Sequence[str] | None = ("y1", "y2", "y3", "y4"),
        initial: Sequence[str] | None = ("h1_0", "h2_0", "h3_0", "h4_0"),
        seed_parameter: str | None = "seed",
        parameters: Mapping[str, ParamValue] | None = None,
        dt: float = 5.0,
        u_min: ArrayLike | None = None,
        u_max: ArrayLike | None = None,
    ) -> None:
        try:
            from fmpy import extract, read_model_description
        except ImportError as exc:
            raise missing_extra("fmpy", "fmi", "an FMU plant") from exc

        self.path = Path(path)
        if not self.path.is_file():
            raise ConfigurationError(f"path: no FMU file at {self.path}")
        if not zipfile.is_zipfile(self.path):
            raise ConfigurationError(
                f"path: {self.path} is not an FMU (not a zip archive); the file is corrupt or of another kind"
            )
        try:
            md = read_model_description(str(self.path))
        except Exception as exc:  # fmpy raises various errors on a bad modelDescription.xml
            raise ConfigurationError(f"path: {self.path} has no valid modelDescription.xml ({exc})") from exc
        if md.coSimulation is None:
            raise ConfigurationError(
                f"path: {self.path} has no co-simulation interface (model exchange only?); FMUPlant needs co-simulation"
            )
        if not (np.isfinite(dt) and dt > 0):
            raise ConfigurationError(f"dt: expected a positive communication step in seconds, got {dt!r}")
        self._vars = {v.name: v for v in md.modelVariables}
        measured = tuple(outputs) if measured is None else tuple(measured)
        wanted = {"inputs": tuple(inputs), "outputs": tuple(outputs), "measured": measured}
        wanted["initial"] = tuple(initial) if initial is not None else ()
        wanted["parameters"] = tuple(parameters or {})
        if seed_parameter is not None:
            wanted["seed_parameter"] = (seed_parameter,)
        for arg, names in wanted.items():
            unknown = [n for n in names if n not in self._vars]
            if unknown:
                raise ConfigurationError(f"{arg}: {unknown} are not variables of {self.path.name}; it has {sorted(self._vars)}")
        if len(measured) != len(outputs):
            raise DimensionError(f"measured: expected {len(outputs)} names (one per output), got {len(measured)}")
        if initial is not None and len(initial) != len(outputs):
            raise DimensionError(f"initial: expected {len(outputs)} names (one per output), got {len(initial)}")
        self._md = md
        self._inputs = tuple(inputs)
        self._outputs = tuple(outputs)
        self._measured = measured
        self._initial = tuple(initial) if initial is not None else None
        self._seed_parameter = seed_parameter
        self._parameters = dict(parameters or {})
        self._dt = float(dt)
        self._u_min = None if u_min is None else np.asarray(u_min, dtype=np.float64)
        self._u_max = None if u_max is None else np.asarray(u_max, dtype=np.float64)
        self._vr_in = [self._vars[n].valueReference for n in self._inputs]
        self._vr_out = [self._vars[n].valueReference for n in self._outputs]
        self._vr_meas = [self._vars[n].valueReference for n in self._measured]
        self._fmu = None
        self._unzipdir = ""
        unzipdir = tempfile.mkdtemp(prefix="convexmpc_fmu_")
        try:
            extract(str(self.path), unzipdir=unzipdir)
        except Exception as exc:  # zipfile.BadZipFile (bad CRC: flipped bytes), OSError, fmpy's path checks
            shutil.rmtree(unzipdir, ignore_errors=True)
            raise ConfigurationError(f"path: {self.path} cannot be extracted, the archive is corrupt ({exc})") from exc
        self._unzipdir = unzipdir
        self._t = 0.0

    # ---- protocol ---------------------------------------------------------------------
    @property
    def nx(self) -> int:
        return len(self._outputs)

    @property
    def nu(self) -> int:
        return len(self._inputs)

    @property
    def dt(self) -> float:
        return self._dt

    @property
    def u_min(self) -> FloatArray | None:
        return self._u_min

    @property
    def u_max(self) -> FloatArray | None:
        return self._u_max

    @property
    def time(self) -> float:
        """Simulated time since the last :meth:`reset`, seconds."""
        return self._t

    def reset(self, x0: ArrayLike, *, seed: int | None = None) -> None:
        """(Re)instantiate and initialise the FMU from state ``x0`` (and noise ``seed``)."""
        from fmpy.fmi2 import FMU2Slave

        x0a = np.asarray(x0, dtype=np.float64)
        if x0a.shape != (self.nx,):
            raise DimensionError(f"x0: expected shape ({self.nx},), got {x0a.shape}")
        if not np.isfinite(x0a).all():
            raise NotFiniteError("x0: expected finite values")
        self._free()
        fmu = FMU2Slave(
            guid=self._md.guid,
            unzipDirectory=self._unzipdir,
            modelIdentifier=self._md.coSimulation.modelIdentifier,
            instanceName="convexmpc_plant",
        )
        fmu.instantiate()
        self._fmu = fmu
        fmu.setupExperiment(startTime=0.0)
        values: dict[str, ParamValue] = dict(self._parameters)
        if self._initial is not None:
            values.update(zip(self._initial, (float(v) for v in x0a), strict=True))
        if self._seed_parameter is not None and seed is not None:
            values[self._seed_parameter] = int(seed)
        for name, value in values.items():
            self._set(name, value)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        self._t = 0.0

    def advance(self, u: ArrayLike) -> None:
        """Set the inputs, ``doStep(t, dt)``."""
        fmu = self._require()
        ua = np.asarray(u, dtype=np.float64)
        if ua.shape != (self.nu,):
            raise DimensionError(f"u: expected shape ({self.nu},), got {ua.shape}")
        fmu.setReal(self._vr_in, [float(v) for v in ua])
        try:
            fmu.doStep(currentCommunicationPoint=self._t, communicationStepSize=self._dt)
        except Exception as exc:  # fmpy raises FMICallException on fmi2Error/fmi2Discard
            raise SolverError(f"FMU {self.path.name}: doStep at t={self._t} s failed ({exc})") from exc
        self._t += self._dt

    def true_state(self) -> FloatArray:
        """Values of the ``outputs``."""
        return np.array(self._require().getReal(self._vr_out), dtype=np.float64)

    def measure(self) -> FloatArray:
        """Values of the ``measured`` outputs."""
        return np.array(self._require().getReal(self._vr_meas), dtype=np.float64)

    # ---- lifecycle ---------------------------------------------------------------------
    def close(self) -> None:
        """Free the FMU instance and delete its extracted files."""
        self._free()
        if self._unzipdir and os.path.isdir(self._unzipdir):
            shutil.rmtree(self._unzipdir, ignore_errors=True)
        self._unzipdir = ""

    def __enter__(self) -> FMUPlant:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

    # ---- helpers -----------------------------------------------------------------------
    def _require(self):  # type: ignore[no-untyped-def]
        if self._fmu is None:
            raise ConfigurationError("FMUPlant: call reset(x0) before advancing or reading the plant")
        return self._fmu

    def _free(self) -> None:
        if self._fmu is not None:
            try:
                self._fmu.terminate()
            finally:
                self._fmu.freeInstance()
                self._fmu = None

    def _set(self, name: str, value: ParamValue) -> None:
        fmu = self._require()
        var = self._vars[name]
        vr = [var.valueReference]
        kind = var.type
        if kind == "Real":
            fmu.setReal(vr, [float(value)])
        elif kind in ("Integer", "Enumeration"):
            fmu.setInteger(vr, [int(value)])
        elif kind == "Boolean":
            fmu.setBoolean(vr, [bool(value)])
        elif kind == "String":
            fmu.setString(vr, [str(value)])
        else:
            raise ConfigurationError(f"parameters: variable {name!r} has unsupported type {kind}")
