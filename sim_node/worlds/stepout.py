"""Step-out: how fast an ABF swims under a rotating field of frequency f and magnitude B (supplementary).

The magnetic torque m B sin(omega t - theta) drags the helix round against its rotational drag, so
d theta / dt = omega_c sin(omega t - theta) with omega_c = M m B (M: the rotational mobility). Up to omega_c the
helix turns with the field; beyond it, it slips, and its time-averaged rotation rate falls to
omega - sqrt(omega^2 - omega_c^2). Speed is proportional to rotation rate, so

    V(omega) = a omega                              for omega <= omega_c,
    V(omega) = a (omega - sqrt(omega^2 - omega_c^2))  above

(the supplementary prints sqrt(omega_c^2 - omega^2) in the second line, imaginary there; see
``shared/reference/README.md``). Past step-out the speed falls as a omega_c^2 / (2 omega): a faster field
makes a slower swimmer, and a weaker field steps out sooner.

Calibration: ``a`` is fixed so that the paper's operating point (f = 1 kHz, B = 3 mT) gives the reduced model's
U (``swim_speed``, 0.2 in simulation units). The paper does not state omega_c for its navigating ABF. Our fit of
the Fig. 2 data (Mhanna et al. 2014, ``shared/reference/mhanna2014_speed_vs_frequency.csv``; m = 1e-14 N m/T,
B = 3 mT) gives a step-out frequency of 9.3 Hz. omega_c is linear in m, and the navigating ABF has
m = 1e-11 N m/T, a thousand times more, which would put step-out near 9 kHz at equal mobility; its longer body
(18.37 um against 15.75 um) and blood's higher viscosity lower the mobility, so we take 3 kHz at 3 mT as the
default. That keeps the paper's 1 kHz in step with margin, as its results require; change it with
``step_out_frequency_hz``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from abf_ros.errors import ConfigError, check_range
from abf_ros.field import PAPER_FREQUENCY_HZ, PAPER_MAGNITUDE_T, RotatingField

#: Default step-out frequency at the paper's 3 mT (see the module docstring for where it comes from).
DEFAULT_STEP_OUT_FREQUENCY_HZ = 3e3


def rotation_rate(omega: np.ndarray | float, omega_c: np.ndarray | float) -> np.ndarray:
    """The helix's time-averaged rotation rate: omega in step, omega - sqrt(omega^2 - omega_c^2) beyond (rad/s)."""
    omega = np.asarray(omega, dtype=float)
    omega_c = np.asarray(omega_c, dtype=float)
    slip = np.sqrt(np.clip(omega**2 - omega_c**2, 0.0, None))
    return np.where(omega <= omega_c, omega, omega - slip)


@dataclass(frozen=True)
class StepOutModel:
    """V(omega, B) calibrated at one operating point; simulation velocity units (U_in = 1)."""

    swim_speed: float = 0.2
    """U at the operating point, in units of the mean inlet velocity (the reduced model's U = 0.2)."""
    operating_frequency_hz: float = PAPER_FREQUENCY_HZ
    """f at which the ABF swims at ``swim_speed`` (paper: 1 kHz)."""
    operating_magnitude_t: float = PAPER_MAGNITUDE_T
    """B at which it does so (paper: 3 mT), tesla."""
    step_out_frequency_hz: float = DEFAULT_STEP_OUT_FREQUENCY_HZ
    """f_c = omega_c / (2 pi) at ``operating_magnitude_t``, Hz; omega_c scales linearly with B."""

    def __post_init__(self) -> None:
        check_range("swim_speed", self.swim_speed, 0.0, 100.0)
        check_range("operating_frequency_hz", self.operating_frequency_hz, 0.0, 1e6, lo_open=True)
        check_range("operating_magnitude_t", self.operating_magnitude_t, 0.0, 1.0, lo_open=True)
        check_range("step_out_frequency_hz", self.step_out_frequency_hz, 0.0, 1e7, lo_open=True)

    @property
    def a(self) -> float:
        """Speed per unit rotation rate (simulation velocity per rad/s), from the operating point."""
        omega = 2.0 * math.pi * self.operating_frequency_hz
        return self.swim_speed / float(rotation_rate(omega, self.critical_omega(self.operating_magnitude_t)))

    def critical_omega(self, magnitude_t: np.ndarray | float) -> np.ndarray:
        """omega_c = M m B at field magnitude B (rad/s), proportional to B."""
        return 2.0 * math.pi * self.step_out_frequency_hz * np.asarray(magnitude_t, dtype=float) / \
            self.operating_magnitude_t

    def speed(self, frequency_hz: np.ndarray | float, magnitude_t: np.ndarray | float) -> np.ndarray:
        """V at field frequency f (Hz) and magnitude B (T), broadcasting; zero for a zero field."""
        return self.a * rotation_rate(2.0 * math.pi * np.asarray(frequency_hz, dtype=float),
                                      self.critical_omega(magnitude_t))


def swim_speed(command: RotatingField | None, model: StepOutModel) -> float:
    """U for one control step under ``command`` (None: no field, so no swimming)."""
    if command is None:
        return 0.0
    return float(model.speed(command.frequency_hz, command.magnitude_t))


def fit_step_out(frequency_hz: np.ndarray, speed: np.ndarray,
                 speed_sem: np.ndarray | None = None) -> tuple[float, float]:
    """Least-squares (a per Hz, f_c in Hz) of V = a f (f <= f_c), a (f - sqrt(f^2 - f_c^2)) (f > f_c).

    For calibrating the model on a lab's own speed-against-frequency sweep at fixed B; the speed unit is the
    data's. With ``speed_sem`` each sample counts by its standard error, as simulated speeds past step-out are
    several times noisier than in step. The fastest sample starts f_c and its slope starts a.
    """
    from scipy.optimize import curve_fit

    f = np.asarray(frequency_hz, dtype=float)
    v = np.asarray(speed, dtype=float)
    if f.ndim != 1 or f.shape != v.shape or f.size < 3 or not (np.all(np.isfinite(f)) and np.all(np.isfinite(v))):
        raise ConfigError("frequency_hz, speed", (f.shape, v.shape), "two finite 1-D arrays of equal length >= 3")
    sigma = None if speed_sem is None else np.asarray(speed_sem, dtype=float)
    if sigma is not None and (sigma.shape != f.shape or not np.all(np.isfinite(sigma) & (sigma > 0))):
        raise ConfigError("speed_sem", speed_sem, f"finite values > 0, one per sample ({f.size})")
    k = int(np.argmax(v))

    def model(f: np.ndarray, a: float, fc: float) -> np.ndarray:
        return a * rotation_rate(f, fc)

    (a, fc), _ = curve_fit(model, f, v, p0=(v[k] / f[k], f[k]), sigma=sigma)
    return float(a), float(fc)
