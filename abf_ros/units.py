"""The one place where physical and simulation units meet.

The reduced-order (SDE) world uses the paper's simulation units: lengths in grid units of the capillary
network (the 576 x 528 x 24 domain, inlet and outlet 20 units across), velocities relative to the mean inlet
velocity U_in (so U_in = 1), and time in units of length / U_in. The paper does not state the length scale of
its simulation unit. We take one unit = 1 um by default, because the network's inlet is 20 um and 20 units
across, which makes U_in = 1 mm/s correspond to a time unit of 1 ms. With that choice the paper's measured
D_sim = 542 um^2/s would be 0.542 units, not the 0.0123 it prints; we keep the paper's reduced-order numbers
(U = 0.2, D = 0.1, D_sim = 0.0123, delta = 5, T_max = 500, dt = 0.1) as stated and expose the scale here so a
lab can convert its own measurements.

A DPD calibration (``bench/dpd_validation.py calibrate``: the ABF in a tube, U and D as the supplementary defines
them) becomes the reduced model's U and noise through ``sde_from_calibration``: U over U_in, and for the noise
eq. sde:rl's D as printed (sqrt(D) xi, which adds D t to each axis's <dx^2>). The calibration's D is the slope of
the axial <dx^2> against 6t, so the axis's variance rate is 6 D and noise_D = 6 D in simulation diffusivity units
(length_m^2 / time_s; 1 um^2/ms = 1000 um^2/s by default). By that rule the paper's own 542 um^2/s would be
noise_D = 3.25 = 264 D_sim: the paper's D_sim = 0.0123 does not follow from its calibration in any stated unit.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from abf_ros.errors import ConfigError, check_range
from abf_ros.sde_params import SDEParams

#: The paper's reduced-order noise level measured from blood simulations, in simulation units.
D_SIM = 0.0123


@dataclass(frozen=True)
class UnitSystem:
    """Scales that map one simulation unit to SI."""

    length_m: float = 1e-6
    """Length of one simulation unit in metres (default 1 um; see the module docstring)."""
    velocity_m_s: float = 1e-3
    """Velocity of one simulation unit in m/s: the mean inlet velocity U_in (paper: 1 mm/s)."""

    def __post_init__(self) -> None:
        check_range("length_m", self.length_m, 0.0, None, lo_open=True)
        check_range("velocity_m_s", self.velocity_m_s, 0.0, None, lo_open=True)

    @property
    def time_s(self) -> float:
        """Seconds per simulation time unit (length / velocity)."""
        return self.length_m / self.velocity_m_s

    @property
    def diffusivity_m2_s(self) -> float:
        """m^2/s per simulation diffusivity unit."""
        return self.length_m**2 / self.time_s

    def to_si_length(self, x: float) -> float:
        return x * self.length_m

    def to_si_time(self, t: float) -> float:
        return t * self.time_s

    def to_si_velocity(self, v: float) -> float:
        return v * self.velocity_m_s

    def to_sim_time(self, t_s: float) -> float:
        return t_s / self.time_s

    def to_sim_length(self, x_m: float) -> float:
        return x_m / self.length_m

    def to_sim_diffusivity(self, d_m2_s: float) -> float:
        return d_m2_s / self.diffusivity_m2_s


#: The default mapping (1 unit = 1 um, U_in = 1 mm/s, so 1 time unit = 1 ms).
PAPER_UNITS = UnitSystem()

#: Largest clock origin (s). Stamps are sec + nanosec (int32 seconds), nodes compute in time since the origin.
MAX_CLOCK_ORIGIN_S = 2**30

#: The simulated time a run may span from its clock origin (s): a node refuses a /clock outside it, so that a
#: clock from another origin is taken for this run's only by a chance of about CLOCK_SPAN_S / MAX_CLOCK_ORIGIN_S.
CLOCK_SPAN_S = 2**20


def run_time_s(stamp_ns: int | np.ndarray, clock_origin_s: int = 0) -> float | np.ndarray:
    """A simulation stamp (an int, or an int64 array of them) as seconds of the run (since its clock origin),
    computed one way wherever it is shown (recordings, the live view): whole seconds first, so it is the same
    float to the nanosecond."""
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    return (sec - clock_origin_s) + 1e-9 * nanosec


def read_calibration(path: str | Path) -> tuple[float, float, dict]:
    """(U in m/s, D in m^2/s, the record) of a DPD calibration record (``bench/dpd_validation.py calibrate``'s
    JSON, once it has a result: two trials or more)."""
    try:
        record = json.loads(Path(path).read_text())
        result = record["result"]
        return float(result["U_m_s"]), float(result["D_m2_s"]), record
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ConfigError("calibration", str(path), f"a calibration record with a result ({e!r})") from e


def sde_from_calibration(speed_m_s: float, diffusivity_m2_s: float, base: SDEParams | None = None,
                         units: UnitSystem = PAPER_UNITS) -> SDEParams:
    """The reduced model (``base``'s dt, target, T_max, C) at a calibration's U (m/s) and D (m^2/s, the slope of
    the axial <dx^2> against 6t): swim_speed = U / U_in, noise_D = 6 D in simulation units (module docstring)."""
    if not diffusivity_m2_s >= 0.0:
        raise ConfigError("diffusivity_m2_s", diffusivity_m2_s, ">= 0: the calibration did not resolve D (its "
                          "estimate is negative; more or longer trials)")
    fields = {**(base or SDEParams()).__dict__, "swim_speed": speed_m_s / units.velocity_m_s,
              "noise_D": units.to_sim_diffusivity(6.0 * diffusivity_m2_s)}
    return SDEParams(**fields)
