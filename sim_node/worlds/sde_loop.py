"""The SDE world as a ``LoopWorld``: the batch engine with N = 1, driven by rotating-field commands.

The swimming direction is the field's rotation axis (an ABF swims along it), never the policy's output, so the
same loop can later drive coils. Walker id = episode number, so episode e of a ROS run replays walker e of a
batch run with the same seed exactly.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from abf_ros.field import RotatingField
from abf_ros.frames import quaternion_from_x
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.sde_params import SDEParams
from abf_ros.units import UnitSystem
from sim_node.worlds.sde import SDEWorld

#: Maps a field command (None: field off) to the swimming speed U, simulation units.
SpeedModel = Callable[[RotatingField | None], float]


def constant_speed(swim_speed: float) -> SpeedModel:
    """U whenever a field rotates, 0 when it is off: the paper's reduced-order model."""
    return lambda command: 0.0 if command is None else swim_speed


class SDELoopWorld:
    def __init__(self, flow: CapillaryFlow, params: SDEParams, seed: int, units: UnitSystem,
                 speed_model: SpeedModel | None = None, device: str | None = None) -> None:
        self.flow = flow
        self.params = params
        self.seed = seed
        self.units = units
        self.device = device
        self.speed_model = speed_model or constant_speed(params.swim_speed)
        """Maps a command to U: the paper's constant speed, or the step-out model (``sim_node.config``)."""
        self._engine: SDEWorld | None = None
        self._axis = np.array([1.0, 0.0, 0.0])
        self._reached = False

    def reset(self, episode: int, start: np.ndarray) -> None:
        self._engine = SDEWorld(self.flow, self.params, num_walkers=1, seed=self.seed, device=self.device,
                                walker_ids=np.array([episode]))
        self._engine.reset(np.asarray(start, dtype=float)[None])
        self._reached = False

    def advance(self, command: RotatingField | None, t0_s: float, duration_s: float) -> None:
        if command is not None:
            self._axis = np.asarray(command.axis, dtype=float)
        speed = float(self.speed_model(command))
        result = self._engine.step(self._axis[None], swim_speed=speed)
        self._reached = bool(result.reached[0])

    @property
    def position(self) -> np.ndarray:
        return self._engine.position[0]

    @property
    def orientation(self) -> np.ndarray:
        return quaternion_from_x(self._axis)

    @property
    def reached(self) -> bool:
        return self._reached

    def describe(self, control_step_s: float) -> str:
        p = self.params
        return (f"SDE world on the {self.flow.name} network: U = {p.swim_speed:g}, D = {p.noise_D:g}, "
                f"{p.substeps} Euler-Maruyama substeps per control step of {control_step_s * 1e3:.3g} ms")
