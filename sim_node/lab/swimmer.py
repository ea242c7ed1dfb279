"""The swimmer in the emulated lab: B at the swimmer from the coil currents, the ABF following its rotation.

The coil actuation matrix (``abf_ros.coils``) turns the amplifier's true currents into B at the swimmer.
``FieldObserver`` reads the rotation out of successive samples of B: the instantaneous angular velocity
(b0 x b1 / |b0 x b1| times the angle between them over dt), smoothed over ``smoothing_s`` as the helix's own
inertia-free alignment would, and |B|. The ABF swims along that axis at the step-out model's speed for that
frequency and magnitude (``sim_node.worlds.stepout``), so it swims only while the field rotates, and slows past
step-out; a stuck coil that distorts the rotation distorts the swimming. Position moves in the SDE world
(``sim_node.worlds.sde``, one walker, noise D) in simulation units. No rclpy here.
"""

from __future__ import annotations

import math

import numpy as np

from abf_ros.coils import CoilModel
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.sde_params import SDEParams
from sim_node.worlds.sde import SDEWorld
from sim_node.worlds.stepout import StepOutModel

#: Below this |B| the swimmer feels no field (tesla): it does not swim and the observer holds its axis.
MIN_FIELD_T = 1e-5


class FieldObserver:
    """Rotation axis, frequency and magnitude of B(t) from its samples."""

    def __init__(self, smoothing_s: float = 0.05) -> None:
        self.smoothing_s = smoothing_s
        self._b: np.ndarray | None = None
        self._omega = np.zeros(3)  # smoothed angular velocity vector, rad/s
        self._magnitude = 0.0
        self.axis = np.array([1.0, 0.0, 0.0])

    def update(self, b_t: np.ndarray, dt_s: float) -> None:
        b = np.asarray(b_t, dtype=float)
        w = -math.expm1(-dt_s / self.smoothing_s)
        inst = np.zeros(3)
        if self._b is not None and dt_s > 0 and np.linalg.norm(b) > MIN_FIELD_T and \
                np.linalg.norm(self._b) > MIN_FIELD_T:
            cross = np.cross(self._b, b)
            s = float(np.linalg.norm(cross))
            if s > 0:
                inst = cross / s * math.atan2(s, float(np.dot(self._b, b))) / dt_s
        self._omega += w * (inst - self._omega)
        self._magnitude += w * (float(np.linalg.norm(b)) - self._magnitude)
        self._b = b
        n = float(np.linalg.norm(self._omega))
        if n > 1e-9:
            self.axis = self._omega / n

    @property
    def frequency_hz(self) -> float:
        return float(np.linalg.norm(self._omega)) / (2.0 * math.pi)

    @property
    def magnitude_t(self) -> float:
        return self._magnitude if self._magnitude > MIN_FIELD_T else 0.0


class LabSwimmer:
    """One ABF in the SDE world, driven by the coil currents; simulation units for position and time."""

    def __init__(self, flow: CapillaryFlow, coils: CoilModel, params: SDEParams, stepout: StepOutModel,
                 seed: int = 0) -> None:
        self.flow, self.coils, self.params, self.stepout = flow, coils, params, stepout
        self.seed = seed
        self.observer = FieldObserver()
        self._engine: SDEWorld | None = None
        self.speed = 0.0

    def reset(self, episode: int, start: np.ndarray) -> None:
        self._engine = SDEWorld(self.flow, self.params, num_walkers=1, seed=self.seed, device="cpu",
                                walker_ids=np.array([episode]))
        self._engine.reset(np.asarray(start, dtype=float)[None])

    def field_at_swimmer(self, currents_a: np.ndarray) -> np.ndarray:
        return self.coils.field_of(currents_a)

    def sense(self, currents_a: np.ndarray, dt_s: float) -> np.ndarray:
        """Update the field the swimmer feels from the true coil currents; returns B (tesla)."""
        b = self.field_at_swimmer(currents_a)
        self.observer.update(b, dt_s)
        f, mag = self.observer.frequency_hz, self.observer.magnitude_t
        self.speed = float(self.stepout.speed(f, mag)) if mag > 0.0 else 0.0
        return b

    def step(self) -> tuple[bool, bool]:
        """One control step dt of the SDE; (reached, timed out)."""
        r = self._engine.step(self.observer.axis[None], swim_speed=self.speed)
        return bool(r.reached[0]), bool(r.truncated[0])

    @property
    def position(self) -> np.ndarray:
        return self._engine.position[0]

    @property
    def time(self) -> float:
        return float(self._engine.time[0])
