"""The reduced-order model's parameters (eq. sde:rl and eq. rl:reward), shared by the simulator's SDE world, the
training run and the emulated lab: plain data, no Warp."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from abf_ros.params import check_settings, setting


@dataclass(frozen=True)
class SDEParams:
    """The reduced-order model's parameters; defaults are the paper's training values (simulation units)."""

    swim_speed: float = setting(0.2, "U, swimming speed along p at the operating field, in units of the mean inlet "
                                "velocity (paper: 0.2)", "U_in", (0.0, 100.0))
    noise_D: float = setting(0.1, "D of eq. sde:rl, noise variance per axis and time unit (paper: 0.1 for "
                             "training, D_sim = 0.0123 in blood)", "length^2/time", (0.0, 1000.0))
    dt: float = setting(0.1, "Control step: p is held constant over dt, simulation time units (1 unit = 1 ms "
                        "by default)", "time", (0.0, 1000.0), low_open=True)
    substeps: int = setting(10, "Euler-Maruyama substeps per control step", "", (1, 10_000))
    target_radius: float = setting(5.0, "delta: success distance to the target, simulation length units (1 unit = "
                                   "1 um; 0: never, a release from the target)", "length", (0.0, 1e6))
    t_max: float = setting(500.0, "T_max: episode time limit, simulation time units (paper: 500)", "time",
                           (0.0, 1e9), low_open=True)
    time_penalty: float = setting(1.0, "C in the reward r_t = -C dt + |x_{t-1} - x_T| - |x_t - x_T| (paper: C = "
                                  "U_in = 1)", "", (0.0, 1e6))

    def __post_init__(self) -> None:
        check_settings(self)

    @property
    def max_steps(self) -> int:
        return int(np.ceil(self.t_max / self.dt - 1e-9))
