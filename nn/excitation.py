"""Excitation signals for identification (paper Table 2).

A pseudo-random binary sequence (PRBS) on both pumps, switching every 500 s between
``q_min`` and ``q_max``, followed by random constant levels (uniform in ``[q_min, q_max]``,
held 1200 s).  The PRBS is a maximum-length sequence of a linear-feedback shift register;
pump b uses the same register started at a different state, so the two pumps are
decorrelated.  Everything is seeded.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import ConfigurationError, DimensionError

__all__ = ["ExcitationSettings", "excitation", "prbs_bits"]

FloatArray = NDArray[np.float64]

#: taps of maximum-length Fibonacci LFSRs (Xilinx XAPP 052), by register length
_TAPS = {7: (7, 6), 9: (9, 5), 10: (10, 7), 11: (11, 9), 15: (15, 14)}


@dataclass(frozen=True)
class ExcitationSettings:
    """Lengths and levels of the identification experiment (defaults: Table 2, a quick length).

    Attributes
    ----------
    prbs_days, constant_days : float
        Length of the PRBS phase, then of the random-constant phase (paper: 30 and 450).
    prbs_period : float
        PRBS switching period, s (paper: 500).
    hold_period : float
        Hold time of each random constant level, s (paper: 1200).
    dt : float
        Sampling period, s (paper: 5).
    register : int
        LFSR length of the PRBS (period ``2^register - 1`` switching intervals).
    """

    prbs_days: float = 1.0
    constant_days: float = 15.0
    prbs_period: float = 500.0
    hold_period: float = 1200.0
    dt: float = 5.0
    register: int = 10

    def __post_init__(self) -> None:
        """Check the fields; an error names the field and what it expects."""
        for name in ("prbs_days", "constant_days"):
            if not 0 <= getattr(self, name) < float("inf"):
                raise ConfigurationError(f"{name}: expected a finite length >= 0 days, got {getattr(self, name)!r}")
        if self.prbs_days + self.constant_days <= 0:
            raise ConfigurationError("prbs_days, constant_days: the experiment must last more than 0 days")
        for name in ("prbs_period", "hold_period", "dt"):
            val = getattr(self, name)
            if not (val > 0 and np.isfinite(val)):
                raise ConfigurationError(f"{name}: expected a positive number of seconds, got {val!r}")
            if name != "dt" and abs(val / self.dt - round(val / self.dt)) > 1e-9:
                raise ConfigurationError(f"{name}: expected a multiple of dt = {self.dt} s, got {val}")
        if self.register not in _TAPS:
            raise ConfigurationError(f"register: expected one of {sorted(_TAPS)}, got {self.register!r}")

    @classmethod
    def paper(cls) -> ExcitationSettings:
        """The paper's experiment: 30 days of PRBS, then 450 days of random constant levels."""
        return cls(prbs_days=30.0, constant_days=450.0)

    @property
    def samples(self) -> int:
        """Number of input samples in the whole experiment."""
        return self.prbs_samples + self.constant_samples

    @property
    def prbs_samples(self) -> int:
        """Samples of the PRBS phase."""
        return round(self.prbs_days * 86400.0 / self.dt)

    @property
    def constant_samples(self) -> int:
        """Samples of the random-constant phase."""
        return round(self.constant_days * 86400.0 / self.dt)

    def to_dict(self) -> dict[str, float | int]:
        """Plain dictionary (for data-set cards)."""
        return asdict(self)


def prbs_bits(n: int, register: int = 10, state: int = 1) -> NDArray[np.int8]:
    """``n`` bits of the maximum-length LFSR sequence of the given register length.

    Parameters
    ----------
    n
        Number of bits.
    register
        Register length (its taps are a maximum-length polynomial).
    state
        Non-zero initial register state (selects the phase of the sequence).
    """
    if register not in _TAPS:
        raise ConfigurationError(f"register: expected one of {sorted(_TAPS)}, got {register!r}")
    period = (1 << register) - 1
    state = int(state) % (period + 1)
    if state == 0:
        raise ConfigurationError("state: expected a non-zero LFSR state")
    t1, t2 = _TAPS[register]
    one_period = np.empty(period, dtype=np.int8)
    s = state
    for i in range(period):
        bit = ((s >> (t1 - 1)) ^ (s >> (t2 - 1))) & 1
        one_period[i] = s & 1
        s = ((s << 1) | bit) & period
    reps = -(-n // period)
    return np.tile(one_period, reps)[:n]


def excitation(settings: ExcitationSettings, u_min: ArrayLike, u_max: ArrayLike, *, runs: int = 1, seed: int = 0) -> FloatArray:
    """Input sequences of ``runs`` independent experiments, shape ``(T, runs, 2)``, m³/h.

    Each run is a PRBS phase of ``settings.prbs_samples / runs`` samples, then a
    random-constant phase of ``settings.constant_samples / runs`` samples (the total
    length is that of the experiment, split across the runs; rounded up to whole runs).
    The PRBS of run ``r`` starts at a seeded random register state; levels are ``u_min`` /
    ``u_max``.  Random constants are uniform in ``[u_min, u_max]``, held ``hold_period``.
    """
    lo = np.asarray(u_min, dtype=np.float64)
    hi = np.asarray(u_max, dtype=np.float64)
    if lo.shape != (2,) or hi.shape != (2,):
        raise DimensionError(f"u_min, u_max: expected shape (2,), got {lo.shape} and {hi.shape}")
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise ConfigurationError(f"runs: expected an integer >= 1, got {runs!r}")
    rng = np.random.default_rng(seed)
    n_prbs = -(-settings.prbs_samples // runs)
    n_const = -(-settings.constant_samples // runs)
    per_switch = round(settings.prbs_period / settings.dt)
    per_hold = round(settings.hold_period / settings.dt)
    out = np.empty((n_prbs + n_const, runs, 2))
    period = (1 << settings.register) - 1
    for r in range(runs):
        if n_prbs:
            n_bits = -(-n_prbs // per_switch)
            states = rng.integers(1, period + 1, size=2)
            for p in range(2):
                bits = prbs_bits(n_bits, settings.register, int(states[p]))
                out[:n_prbs, r, p] = np.where(np.repeat(bits, per_switch)[:n_prbs] == 1, hi[p], lo[p])
        if n_const:
            n_levels = -(-n_const // per_hold)
            levels = rng.uniform(lo, hi, size=(n_levels, 2))
            out[n_prbs:, r, :] = np.repeat(levels, per_hold, axis=0)[:n_const]
    return out
