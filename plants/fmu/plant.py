"""Any FMI 2.0 co-simulation FMU as a :class:`convexmpc.model.protocol.Plant`, stepped through fmpy.

As in the paper (section 5.3), the FMU is paused every ``dt``: the master sets the inputs,
calls ``doStep(t, dt)``, and reads the outputs.  Inputs and outputs are mapped by name.

Whatever fails inside the FMU (a binary that does not load, a slave that raises during
instantiation, initialisation or a step, a value that cannot be read) raises a
:mod:`convexmpc.errors` exception naming the ``.fmu`` file (never the temporary folder it
was extracted to), with the FMU's own last error message when it logged one.  The true
levels are returned as read; :func:`convexmpc.simulate` stops a run whose true levels are
not finite, naming the FMU and the time.  A message logged with status ``fmi2Error`` during
initialisation fails the initialisation (a slave may report a failure that way rather than
raise: a pythonfmu slave must, see :mod:`plants.fmu.quadtank_slave`).
"""

from __future__ import annotations

import os
import shutil
import tempfile
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import ConfigurationError, DimensionError, NotFiniteError, SolverError, missing_extra

__all__ = ["FMUPlant"]

FloatArray = NDArray[np.float64]
ParamValue = float | int | bool | str

#: FMI 2.0 status codes of the log messages kept for error messages (fmi2Error, fmi2Fatal).
_ERROR_STATUS = (3, 4)


def _collecting_callbacks(messages: list[str]) -> Any:
    """Callbacks for fmpy whose logger keeps the FMU's error messages in ``messages`` (never prints)."""
    import fmpy.fmi2 as fmi2

    def logger(component: object, instance: bytes, status: int, category: bytes, message: bytes) -> None:
        if status in _ERROR_STATUS and message:
            text = message.decode("utf-8", "replace").strip()
            messages.append(" ".join(text.split())[:400])  # one line, bounded

    callbacks = fmi2.fmi2CallbackFunctions()
    callbacks.logger = fmi2.fmi2CallbackLoggerTYPE(logger)
    callbacks.allocateMemory = fmi2.defaultCallbacks.allocateMemory
    callbacks.freeMemory = fmi2.defaultCallbacks.freeMemory
    return callbacks


def _without(text: str, folder: str) -> str:
    """``text`` with the temporary extraction ``folder`` left out of the paths it names."""
    return text.replace(folder + os.sep, "").replace(folder, "<fmu>") if folder else text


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
        self._messages: list[str] = []
        self._callbacks = _collecting_callbacks(self._messages)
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
        """Number of measured states (the FMU's level outputs)."""
        return len(self._outputs)

    @property
    def nu(self) -> int:
        """Number of inputs (the FMU's input variables)."""
        return len(self._inputs)

    @property
    def dt(self) -> float:
        """Communication step, seconds."""
        return self._dt

    @property
    def u_min(self) -> FloatArray | None:
        """Lower input bounds (None when not given)."""
        return self._u_min

    @property
    def u_max(self) -> FloatArray | None:
        """Upper input bounds (None when not given)."""
        return self._u_max

    @property
    def name(self) -> str:
        """How errors name this plant: ``FMU <path>``."""
        return f"FMU {self.path}"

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
        self._messages.clear()
        values: dict[str, ParamValue] = dict(self._parameters)
        if self._initial is not None:
            values.update(zip(self._initial, (float(v) for v in x0a), strict=True))
        if self._seed_parameter is not None and seed is not None:
            values[self._seed_parameter] = int(seed)
        cwd = os.getcwd()
        try:
            fmu = FMU2Slave(
                guid=self._md.guid,
                unzipDirectory=self._unzipdir,
                modelIdentifier=self._md.coSimulation.modelIdentifier,
                instanceName="convexmpc_plant",
            )
        except Exception as exc:  # fmpy raises a bare Exception naming the extracted binary
            os.chdir(cwd)  # fmpy changes into the binary's folder to load it, and stays there when that fails
            raise ConfigurationError(
                f"path: the FMU {self.path} has no binary that loads on this platform "
                f"(corrupt, or built for another system): {_without(str(exc), self._unzipdir)}"
            ) from exc
        try:
            fmu.instantiate(callbacks=self._callbacks, loggingOn=True)
        except Exception as exc:
            fmu.freeLibrary()
            raise SolverError(f"FMU {self.path}: instantiation failed{self._why(exc)}") from exc
        self._fmu = fmu
        try:
            fmu.setupExperiment(startTime=0.0)
            for name, value in values.items():
                self._set(name, value)
            fmu.enterInitializationMode()
            fmu.exitInitializationMode()
            if self._messages:  # a slave may log its failure (status fmi2Error) instead of raising into the wrapper
                raise SolverError(f"FMU {self.path}: initialisation failed ({_without(self._messages[-1], self._unzipdir)})")
        except (ConfigurationError, SolverError):
            self._free()
            raise
        except Exception as exc:  # FMICallException: the slave raised or returned an error
            self._free()
            raise SolverError(f"FMU {self.path}: initialisation failed{self._why(exc)}") from exc
        self._t = 0.0

    def advance(self, u: ArrayLike) -> None:
        """Set the inputs, ``doStep(t, dt)``."""
        fmu = self._require()
        ua = np.asarray(u, dtype=np.float64)
        if ua.shape != (self.nu,):
            raise DimensionError(f"u: expected shape ({self.nu},), got {ua.shape}")
        try:
            fmu.setReal(self._vr_in, [float(v) for v in ua])
            fmu.doStep(currentCommunicationPoint=self._t, communicationStepSize=self._dt)
        except Exception as exc:  # fmpy raises FMICallException on fmi2Error/fmi2Discard
            raise SolverError(f"FMU {self.path}: doStep at t = {self._t:g} s failed{self._why(exc)}") from exc
        self._t += self._dt

    def true_state(self) -> FloatArray:
        """Values of the ``outputs``."""
        return self._read(self._vr_out, "the true-level outputs")

    def measure(self) -> FloatArray:
        """Values of the ``measured`` outputs."""
        return self._read(self._vr_meas, "the measured outputs")

    def _read(self, refs: list[int], what: str) -> FloatArray:
        fmu = self._require()
        try:
            return np.array(fmu.getReal(refs), dtype=np.float64)
        except Exception as exc:
            raise SolverError(f"FMU {self.path}: reading {what} at t = {self._t:g} s failed{self._why(exc)}") from exc

    def _why(self, exc: BaseException) -> str:
        """`` (the FMU's last error message, or the exception)`` for an error message."""
        detail = self._messages[-1] if self._messages else str(exc)
        return f" ({_without(detail, self._unzipdir)})" if detail else ""

    # ---- lifecycle ---------------------------------------------------------------------
    def close(self) -> None:
        """Free the FMU instance and delete its extracted files."""
        self._free()
        if self._unzipdir and os.path.isdir(self._unzipdir):
            shutil.rmtree(self._unzipdir, ignore_errors=True)
        self._unzipdir = ""

    def __enter__(self) -> FMUPlant:
        """The plant itself (``with FMUPlant(...) as plant:`` closes the FMU at the end)."""
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        """Close the FMU (:meth:`close`)."""
        self.close()

    def __del__(self) -> None:
        """Close the FMU if it is still open."""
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
            fmu, self._fmu = self._fmu, None
            try:
                fmu.terminate()
            except Exception:  # a slave that failed cannot always terminate; free it anyway
                pass
            finally:
                fmu.freeInstance()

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
