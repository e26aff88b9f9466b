"""The FMU slave of the quadruple tank (built into an FMU by :func:`plants.fmu.export.export_fmu`).

This file is the script pythonfmu packs into the FMU.  At run time the FMU's embedded
Python imports it from the FMU's resources, together with the ``plants`` package (shipped
in the FMU) and the host environment's numpy/scipy.

FMU variables:

- parameters: ``plant`` (String: ``"torricelli"`` or ``"fine"``), ``noise`` (Boolean, fine plant's
  level-sensor noise and quantisation), ``seed`` (Integer), ``h1_0`` .. ``h4_0`` (Real,
  initial levels in m), ``dt`` (Real, internal step of the plant, s);
- inputs: ``qa``, ``qb``, pump flow commands, m³/h;
- outputs: ``h1`` .. ``h4``, true levels, m; ``y1`` .. ``y4``, measured levels, m.

``do_step`` advances the plant by whole multiples of ``dt``; a communication step that is
not a multiple of ``dt`` is refused (the step returns False).

No callback lets an exception out to pythonfmu: its C++ wrapper (0.7) releases the slave's
class, instance and log queue when a callback raises and again when the instance is freed,
a double release that corrupts the host interpreter's memory when the FMU runs in a Python
process (a crash at a later garbage collection).  A failure is logged with status
``fmi2Error`` instead (the master reads it: :class:`plants.fmu.plant.FMUPlant` raises with
that message), and a failed step returns False.
"""

from __future__ import annotations

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real
from pythonfmu.enums import Fmi2Status
from pythonfmu.variables import Boolean, String


class QuadrupleTankFMU(Fmi2Slave):
    """Quadruple tank co-simulation slave."""

    author = "convexmpc"
    description = "Quadruple tank (Torricelli or fine-scale multi-physics) for co-simulation"

    def __init__(self, **kwargs):  # type: ignore[no-untyped-def]
        super().__init__(**kwargs)
        self.plant = "fine"
        self.noise = False
        self.seed = 0
        self.dt = 5.0
        self.h1_0 = self.h2_0 = self.h3_0 = self.h4_0 = 0.6
        self.qa = self.qb = 0.0
        self.h1 = self.h2 = self.h3 = self.h4 = 0.6
        self.y1 = self.y2 = self.y3 = self.y4 = 0.6
        self._sim = None
        self.register_variable(String("plant", causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed))
        self.register_variable(Boolean("noise", causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed))
        self.register_variable(Integer("seed", causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed))
        self.register_variable(Real("dt", causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed))
        for name in ("h1_0", "h2_0", "h3_0", "h4_0"):
            self.register_variable(Real(name, causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed))
        for name in ("qa", "qb"):
            self.register_variable(Real(name, causality=Fmi2Causality.input))
        for name in ("h1", "h2", "h3", "h4", "y1", "y2", "y3", "y4"):
            self.register_variable(Real(name, causality=Fmi2Causality.output))

    def exit_initialization_mode(self):  # type: ignore[no-untyped-def]
        """Build the plant from the parameters and start it from the initial levels (a failure is logged)."""
        try:
            import numpy as np

            from plants.registry import make_plant

            self._sim = make_plant(str(self.plant), noise=bool(self.noise), dt=float(self.dt))
            self._sim.reset(np.array([self.h1_0, self.h2_0, self.h3_0, self.h4_0]), seed=int(self.seed))
            self._publish()
        except Exception as exc:  # never into pythonfmu (see the module docstring)
            self._sim = None
            self.log(f"{type(exc).__name__}: {exc}", status=Fmi2Status.error)

    def _publish(self) -> None:
        h = self._sim.true_state()
        y = self._sim.measure()
        self.h1, self.h2, self.h3, self.h4 = (float(v) for v in h)
        self.y1, self.y2, self.y3, self.y4 = (float(v) for v in y)

    def do_step(self, current_time, step_size):  # type: ignore[no-untyped-def]
        """Advance by ``step_size`` (a whole multiple of ``dt``, else refused: returns False; a failure is logged)."""
        try:
            import numpy as np

            n = round(step_size / self.dt)
            if n < 1 or abs(n * self.dt - step_size) > 1e-9 * max(1.0, step_size):
                self.log(f"step_size: expected a whole multiple of dt = {self.dt} s, got {step_size} s", status=Fmi2Status.error)
                return False
            if self._sim is None:
                self.log("the plant was not initialised (see the initialisation error)", status=Fmi2Status.error)
                return False
            u = np.array([self.qa, self.qb], dtype=np.float64)
            for _ in range(n):
                self._sim.advance(u)
            self._publish()
            return True
        except Exception as exc:  # never into pythonfmu (see the module docstring)
            self.log(f"{type(exc).__name__}: {exc}", status=Fmi2Status.error)
            return False
