"""Coil models: from a commanded field B at the workspace centre to coil currents, within the hardware's limits.

A system of N coils is linear in its currents: B = A I, with A (3 x N, tesla per ampere) the actuation matrix
of the calibration. We take the minimum-norm least-squares currents I = A^+ B (exact whenever A has rank 3,
and the least power among all exact solutions when N > 3), then enforce two limits per coil:

* current: |I_i| <= max_current_a[i] (amplifier and winding rating);
* slew: |dI_i/dt| <= supply_voltage_v[i] / inductance_h[i] (the most an amplifier at its rail can push
  through the coil's inductance; winding resistance would lower it further and is neglected here).

When a limit binds we shrink the whole field, s B with the largest s in [0, 1] that all coils allow, so the
field keeps its direction and the swimmer keeps its heading; the scale s is reported. If no such s exists
(currents cannot fall fast enough), the currents move straight towards the target as far as the slowest coil
allows, and the report says the direction was not kept.

Built in: three orthogonal Helmholtz pairs, derived from radius and turns below. Others load from a JSON or
YAML file; ``abf_ros/data/octomag_illustrative.json`` is an eight-coil example (illustrative numbers, not a
real device's calibration).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.constants import mu_0
from scipy.special import ellipe, ellipk

from abf_ros.errors import ConfigError, check_range
from abf_ros.field import rotation_from_x

DATA_DIR = Path(__file__).parent / "data"

#: Built-in coil models by name; anything else given to ``coil_model`` is read as a file path.
BUILTIN_MODELS = ("helmholtz", "octomag-illustrative")


# -- Helmholtz pairs from first principles -------------------------------------------------------------------
def helmholtz_field_per_ampere(radius_m: float, turns: int) -> float:
    """Field at the centre of a Helmholtz pair per ampere, B / I = mu0 (4/5)^(3/2) n / R (tesla per ampere).

    Two coaxial coils of n turns and radius R, spaced R apart and carrying I in series.
    """
    return mu_0 * (4.0 / 5.0) ** 1.5 * turns / radius_m


def coil_self_inductance(radius_m: float, turns: int, winding_radius_m: float) -> float:
    """L = mu0 n^2 R (ln(8 R / a) - 2): a circular coil whose winding bundle has radius a << R (henry)."""
    return mu_0 * turns**2 * radius_m * (math.log(8.0 * radius_m / winding_radius_m) - 2.0)


def coaxial_mutual_inductance(radius_m: float, turns: int, separation_m: float) -> float:
    """Maxwell's mutual inductance of two coaxial filamentary coils of equal radius R, d apart (henry).

    M = mu0 n^2 R [(2/k - k) K(k) - (2/k) E(k)], k^2 = 4 R^2 / (4 R^2 + d^2) (complete elliptic integrals).
    """
    m = 4.0 * radius_m**2 / (4.0 * radius_m**2 + separation_m**2)
    k = math.sqrt(m)
    return mu_0 * turns**2 * radius_m * ((2.0 / k - k) * ellipk(m) - 2.0 / k * ellipe(m))


def helmholtz_pair_inductance(radius_m: float, turns: int, winding_radius_m: float) -> float:
    """Inductance of the two coils of a pair in series: 2 L + 2 M (henry)."""
    return 2.0 * coil_self_inductance(radius_m, turns, winding_radius_m) + \
        2.0 * coaxial_mutual_inductance(radius_m, turns, radius_m)


@dataclass(frozen=True)
class CoilModel:
    """A calibrated coil system: what each coil contributes at the workspace centre, and its limits."""

    name: str
    """Short name for logs and recordings."""
    actuation: np.ndarray
    """A, shape (3, N): field at the workspace centre per ampere in each coil, tesla per ampere."""
    max_current_a: np.ndarray
    """Shape (N,): current rating of each coil, amperes."""
    inductance_h: np.ndarray
    """Shape (N,): inductance of each coil (or series pair), henry."""
    supply_voltage_v: np.ndarray
    """Shape (N,): amplifier rail voltage available to each coil, volts."""
    coil_names: tuple[str, ...]
    """One name per coil, in column order of ``actuation``."""
    description: str = ""
    """Where the numbers come from."""
    pinv: np.ndarray = field(init=False, repr=False)
    """A^+, shape (N, 3): minimum-norm least-squares currents per tesla."""

    def __post_init__(self) -> None:
        a = np.asarray(self.actuation, dtype=float)
        if a.ndim != 2 or a.shape[0] != 3 or a.shape[1] < 3 or not np.all(np.isfinite(a)):
            raise ConfigError("actuation", a.shape, "a finite 3 x N matrix with N >= 3")
        n = a.shape[1]
        if np.linalg.matrix_rank(a) < 3:
            raise ConfigError("actuation", a.tolist(), "rank 3 (the coils must be able to make any field direction)")
        object.__setattr__(self, "actuation", a)
        for name in ("max_current_a", "inductance_h", "supply_voltage_v"):
            v = np.broadcast_to(np.asarray(getattr(self, name), dtype=float), (n,)).copy()
            if not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise ConfigError(name, v.tolist(), f"{n} finite positive values")
            object.__setattr__(self, name, v)
        if len(self.coil_names) != n:
            raise ConfigError("coil_names", self.coil_names, f"{n} names, one per actuation column")
        object.__setattr__(self, "coil_names", tuple(str(c) for c in self.coil_names))
        object.__setattr__(self, "pinv", np.linalg.pinv(a))

    @property
    def n_coils(self) -> int:
        return self.actuation.shape[1]

    @property
    def max_slew_a_s(self) -> np.ndarray:
        """Shape (N,): V_supply / L, the fastest each coil's current can change, amperes per second."""
        return self.supply_voltage_v / self.inductance_h

    def currents_for(self, b_t: np.ndarray) -> np.ndarray:
        """Minimum-norm least-squares currents (N,) for the field b_t (3,), ignoring limits."""
        return self.pinv @ np.asarray(b_t, dtype=float)

    def field_of(self, currents_a: np.ndarray) -> np.ndarray:
        """The field (3,) that currents (N,) produce at the workspace centre, A I."""
        return self.actuation @ np.asarray(currents_a, dtype=float)

    def max_rotating_magnitude(self, axis: np.ndarray, frequency_hz: float) -> float:
        """The largest B for which B R_x(p) (0, cos wt, sin wt) stays within every coil's current and slew limit.

        Coil i carries I_i(t) = B (u_i cos wt + v_i sin wt), u = A^+ R_x(p) e_y, v = A^+ R_x(p) e_z, whose peak is
        B |(u_i, v_i)| and whose peak slew is w B |(u_i, v_i)|; sampled slews (chords) are never larger.
        """
        r = rotation_from_x(axis)
        amp = np.hypot(self.pinv @ r[:, 1], self.pinv @ r[:, 2])
        omega = 2.0 * math.pi * check_range("frequency_hz", frequency_hz, 0.0, None)
        limit = self.max_current_a if omega == 0.0 else np.minimum(self.max_current_a, self.max_slew_a_s / omega)
        used = amp > 1e-15
        return float(np.min(limit[used] / amp[used]))


def helmholtz_pairs(radii_m: tuple[float, float, float] = (0.04, 0.05, 0.06), turns: int = 100,
                    winding_radius_m: float = 0.004, max_current_a: float = 5.0,
                    supply_voltage_v: float = 120.0) -> CoilModel:
    """Three nested orthogonal Helmholtz pairs (x, y, z), the usual bench-top rotating-field source.

    The defaults are a plausible bench-top set, not a particular device: nested pairs of 40, 50 and 60 mm
    radius (so they fit inside one another), 100 turns per coil, a 4 mm winding bundle, 5 A amplifiers on a
    120 V rail. They give 2.25, 1.80 and 1.50 mT/A and 2.8, 3.8 and 4.8 mH per pair, so 3 mT needs at most 2 A
    and the rotating field at 1 kHz may reach about 6 mT before the z pair's slew limit (25 kA/s) binds.
    """
    if len(radii_m) != 3:
        raise ConfigError("radii_m", radii_m, "three radii (x, y, z pairs)")
    for r in radii_m:
        check_range("radii_m", r, 0.0, 10.0, lo_open=True)
    if not isinstance(turns, (int, np.integer)) or turns < 1:
        raise ConfigError("turns", turns, "an integer >= 1")
    check_range("winding_radius_m", winding_radius_m, 0.0, min(radii_m) / 2.0, lo_open=True)
    k = [helmholtz_field_per_ampere(r, turns) for r in radii_m]
    inductance = [helmholtz_pair_inductance(r, turns, winding_radius_m) for r in radii_m]
    return CoilModel(
        name="helmholtz", actuation=np.diag(k), max_current_a=np.full(3, max_current_a),
        inductance_h=np.asarray(inductance), supply_voltage_v=np.full(3, supply_voltage_v),
        coil_names=("pair-x", "pair-y", "pair-z"),
        description=(f"three orthogonal Helmholtz pairs, radii {list(radii_m)} m, {turns} turns per coil, "
                     f"winding radius {winding_radius_m} m (thin-filament formulas), {max_current_a} A, "
                     f"{supply_voltage_v} V"))


def load_coil_model(path: str | Path) -> CoilModel:
    """Read a calibration file (.json, .yaml or .yml); see ``abf_ros/data/octomag_illustrative.json``.

    Top level: ``name``, ``description``, ``coils``: a list of {``name``, ``field_per_ampere_t_a`` (3 numbers),
    ``max_current_a``, ``inductance_h``, ``supply_voltage_v``}.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError("coil_model", str(path), f"one of {list(BUILTIN_MODELS)} or an existing .json/.yaml file")
    text = path.read_text()
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml  # only needed for YAML calibrations

        try:
            doc = yaml.safe_load(text)  # plain YAML only: no tags that construct Python objects
        except yaml.YAMLError as e:
            raise ConfigError("coil_model", str(path), f"a YAML calibration file ({str(e).splitlines()[0]})") from None
    else:
        try:
            doc = json.loads(text)
        except ValueError as e:
            raise ConfigError("coil_model", str(path), f"a JSON calibration file ({e})") from None
    try:
        coils = doc["coils"]
        return CoilModel(
            name=str(doc.get("name", path.stem)),
            actuation=np.array([c["field_per_ampere_t_a"] for c in coils], dtype=float).T,
            max_current_a=np.array([c["max_current_a"] for c in coils], dtype=float),
            inductance_h=np.array([c["inductance_h"] for c in coils], dtype=float),
            supply_voltage_v=np.array([c["supply_voltage_v"] for c in coils], dtype=float),
            coil_names=tuple(c.get("name", f"coil-{i}") for i, c in enumerate(coils)),
            description=str(doc.get("description", "")),
        )
    except (KeyError, TypeError, ValueError) as e:
        if isinstance(e, ConfigError):
            raise
        raise ConfigError("coil_model", str(path), f"a calibration file with coils[*] fields ({e!r})") from None


def coil_model(spec: str) -> CoilModel:
    """A built-in model by name (``BUILTIN_MODELS``) or a calibration file by path."""
    if spec == "helmholtz":
        return helmholtz_pairs()
    if spec == "octomag-illustrative":
        return load_coil_model(DATA_DIR / "octomag_illustrative.json")
    return load_coil_model(spec)


# -- currents within limits -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Allocation:
    """The set point sent to the amplifiers for one field sample."""

    currents_a: np.ndarray
    """Shape (N,): commanded coil currents, amperes (always within current and slew limits)."""
    b_actual_t: np.ndarray
    """Shape (3,): the field those currents produce, A I, tesla."""
    scale: float
    """s in [0, 1]: b_actual = s b_commanded when ``direction_kept``; otherwise the share of b along b."""
    direction_kept: bool
    """False only when the slew limit made every s infeasible (see the module docstring)."""


class CurrentAllocator:
    """Turns successive field samples into current set points, remembering the last one for the slew limit.

    State is the previous set point (currents, time); it starts at zero current at the first sample's time.
    """

    def __init__(self, model: CoilModel) -> None:
        self.model = model
        self.currents_a = np.zeros(model.n_coils)
        self.time_s: float | None = None

    def reset(self, t_s: float | None = None) -> None:
        """Zero the currents at once (an emergency stop opening the amplifiers), as of time t_s."""
        self.currents_a = np.zeros(self.model.n_coils)
        self.time_s = t_s

    def allocate(self, b_t: np.ndarray, t_s: float) -> Allocation:
        """Currents for field b_t (3,) at time t_s (seconds, not earlier than the previous sample)."""
        m = self.model
        b = np.asarray(b_t, dtype=float)
        if b.shape != (3,) or not np.all(np.isfinite(b)):
            raise ConfigError("b_t", b.tolist() if b.size < 10 else b.shape, "a finite 3-vector")
        if self.time_s is None:
            self.time_s = float(t_s)
        dt = check_range("t_s", t_s, self.time_s, None) - self.time_s
        want = m.pinv @ b
        prev = self.currents_a
        step = m.max_slew_a_s * dt
        imax = m.max_current_a
        # The largest s in [0, 1] with |s want_i| <= Imax_i and |s want_i - prev_i| <= step_i for every coil:
        # each coil that is asked for current bounds s to an interval, the others must already be within reach.
        # (A plain loop over Python floats: N is a handful, and this runs at every field sample.)
        lo, hi, reachable = 0.0, 1.0, True
        for w, p, d, cap in zip(want.tolist(), prev.tolist(), step.tolist(), imax.tolist(), strict=True):
            if abs(w) < 1e-300:
                reachable = reachable and abs(p) <= d
                continue
            a, c = sorted(((p - d) / w, (p + d) / w))
            lo, hi = max(lo, a), min(hi, c, cap / abs(w))
        feasible = reachable and lo <= hi + 1e-12
        if feasible:
            currents = np.minimum(np.maximum(hi * want, prev - step), prev + step)
            currents = np.minimum(np.maximum(currents, -imax), imax)
        else:
            # Head straight for the current-limited target as far as the slowest coil allows: a convex
            # combination of two in-limit set points, so currents and |A I| stay within what either had.
            target = want * min(1.0, float(np.min(imax / np.maximum(np.abs(want), 1e-300))))
            gap = np.abs(target - prev)
            moving = gap > 0
            frac = min(1.0, float(np.min(step[moving] / gap[moving], initial=1.0)))
            currents = prev + frac * (target - prev)
        actual = m.actuation @ currents
        bb = float(b @ b)
        if feasible:
            scale = float(np.clip(hi, 0.0, 1.0)) if bb > 0.0 else 1.0
        else:
            scale = float(np.clip(actual @ b / bb, 0.0, 1.0)) if bb > 0.0 else 0.0
        self.currents_a = currents
        self.time_s = float(t_s)
        return Allocation(currents_a=currents, b_actual_t=actual, scale=scale, direction_kept=bool(feasible))
