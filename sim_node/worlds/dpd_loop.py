"""The DPD world as a ``LoopWorld``, so ``abf-sim --world dpd`` closes the same ROS loop as the SDE world.

Two set-ups. With ``dpd_box`` empty the ABF swims inside the capillary network itself: frozen-particle walls from
its periodic SDF and a body force from its Stokes pressure gradient (the paper's set-up; GPU-sized, so use
``dpd_device cuda:0``). With ``dpd_box "Lx,Ly,Lz"`` (um) it swims in a periodic box of quiescent plasma, small
enough for a CPU: the pose it publishes is the box displacement added to the episode's start in the network,
so the policy still reads network coordinates while the physics (m x B torque, rigid-body helix, DPD solvent) is
the fine-grained one. The ABF is the paper's navigating swimmer (helical tail, spherical head, m = 1e-11 N m/T).

One DPD time scale serves both set-ups, the paper's: the one at which the DPD flow through the inlet has the inlet
Reynolds number ``dpd_reynolds`` (0: the real plasma flow's, about 0.016 on the retina). Matching viscosity and
speed directly instead would make the inlet flow supersonic in DPD units and the 1 kHz field turn the helix by
0.16 rad per DPD step; at the real Reynolds number a 0.1 ms control step is about 5000 DPD steps, which is why
the network set-up wants a GPU and why this world reports its cost when it starts.
"""

from __future__ import annotations

import numpy as np

from abf_ros import warp_init
from abf_ros.errors import ConfigError
from abf_ros.field import RotatingField
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.units import UnitSystem
from sim_node.worlds.dpd.abf import NETWORK_ABF
from sim_node.worlds.dpd.config import DPDWorldConfig
from sim_node.worlds.dpd.loop import DPDLoopWorld, checkpoint_extra
from sim_node.worlds.dpd.units import DPDParams, DPDUnitSystem, plasma_reynolds

#: The navigating ABF's magnetic moment (main text: 1e-11 N m/T, a nickel head).
NETWORK_MOMENT_N_M_PER_T = 1e-11


def parse_box(text: str) -> tuple[float, float, float] | None:
    if not text.strip():
        return None
    try:
        box = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError("dpd_box", text, "empty or three comma-separated lengths in um, e.g. 24,16,16") from None
    if len(box) != 3 or not all(np.isfinite(b) and b > 0 for b in box):
        raise ConfigError("dpd_box", text, "three positive lengths in um, e.g. 24,16,16")
    return box


class DPDLoopAdapter:
    def __init__(self, flow: CapillaryFlow, target_radius: float, seed: int, device: str, box: str,
                 number_density: float, units: UnitSystem, reynolds: float = 0.0) -> None:
        warp_init.init(device)
        self.flow = flow
        self.target_radius = target_radius
        self.box = parse_box(box)
        params = DPDParams(number_density=number_density)
        diameter_m = -2.0 * float(flow.sdf_at(flow.inlet)) * units.length_m
        self.reynolds = reynolds if reynolds > 0 else plasma_reynolds(diameter_m, units.velocity_m_s)
        self.dpd_units = DPDUnitSystem.for_reynolds(params, self.reynolds, diameter_m, units.velocity_m_s,
                                                    sde=units)
        kwargs = {"params": params, "units": self.dpd_units, "shape": NETWORK_ABF,
                  "moment_n_m_per_t": NETWORK_MOMENT_N_M_PER_T, "device": device, "seed": seed}
        if self.box:
            self.world = DPDLoopWorld(**kwargs, box=self.box)
        else:
            inlet = self.dpd_units.to_sim_velocity(units.velocity_m_s)
            self.world = DPDLoopWorld(flow=flow, inlet_velocity=inlet, **kwargs)
        self._offset = np.zeros(3)
        self._position = flow.inlet.copy()
        self._orientation = np.array([0.0, 0.0, 0.0, 1.0])
        self._reached = False

    def describe(self, control_step_s: float) -> str:
        u, p = self.dpd_units, self.dpd_units.params
        steps = self.world.steps_for(control_step_s)
        where = (f"a periodic {'x'.join(f'{b:g}' for b in self.box)} um plasma box" if self.box else
                 f"the {self.flow.name} network (frozen-particle walls, Stokes body force)")
        return (f"DPD world in {where} at number density {p.number_density:g} on {self.world.device or 'cpu'}: "
                f"inlet Reynolds number {self.reynolds:.3g}, one DPD time unit = {u.time_s:.3g} s, so a control "
                f"step of {control_step_s * 1e3:.3g} ms is {steps} DPD steps")

    def reset(self, episode: int, start: np.ndarray) -> None:
        self.world.seed = self.world.seed + episode
        if self.box:
            pos, self._orientation = self.world.reset(position=None)
            self._offset = np.asarray(start, dtype=float) - pos
        else:
            pos, self._orientation = self.world.reset(position=start)
        self._position = pos + self._offset
        self._reached = False

    def advance(self, command: RotatingField | None, t0_s: float, duration_s: float) -> None:
        pos, self._orientation = self.world.advance(command, duration_s)
        self._position = pos + self._offset
        d = self._position - self.flow.target
        g = self.flow.grid
        for a in range(3):
            if g.periodic[a]:
                d[a] -= g.lengths[a] * np.round(d[a] / g.lengths[a])
        self._reached = float(np.linalg.norm(d)) <= self.target_radius

    def save_state(self, path: str, loop_state: dict) -> None:
        self.world.save(path, extra={"loop": loop_state, "offset": self._offset.tolist()})

    def load_state(self, path: str) -> dict:
        extra = checkpoint_extra(path)
        pos, self._orientation = self.world.load(path)
        self._offset = np.asarray(extra["offset"], dtype=float)
        self._position = pos + self._offset
        self._reached = False
        return extra["loop"]

    @property
    def position(self) -> np.ndarray:
        return self._position.copy()

    @property
    def orientation(self) -> np.ndarray:
        return self._orientation

    @property
    def reached(self) -> bool:
        return self._reached


def make_loop_world(flow: CapillaryFlow, config: DPDWorldConfig, target_radius: float, seed: int,
                    units: UnitSystem) -> DPDLoopAdapter:
    return DPDLoopAdapter(flow, target_radius, seed, config.device, config.box, config.density, units,
                          config.reynolds)
