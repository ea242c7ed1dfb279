"""The DPD world as a ``LoopWorld``, so ``abf-sim --world dpd`` closes the same ROS loop as the SDE world.

Two set-ups. With ``dpd_box`` empty the ABF swims inside the capillary network itself: frozen-particle walls from
its periodic SDF and a body force from its Stokes pressure gradient (the paper's set-up; GPU-sized, so use
``dpd_device cuda:0``). With ``dpd_box "Lx,Ly,Lz"`` (um) it swims in a periodic box of quiescent plasma, small
enough for a CPU: the pose it publishes is the box displacement added to the episode's start in the network,
so the policy still reads network coordinates while the physics (m x B torque, rigid-body helix, DPD solvent) is
the fine-grained one. The ABF is the paper's navigating swimmer (helical tail, spherical head, m = 1e-11 N m/T).
"""

from __future__ import annotations

import numpy as np

from abf_ros.errors import ConfigError
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.units import UnitSystem
from field_node.field import RotatingField
from sim_node.worlds.dpd.abf import NETWORK_ABF
from sim_node.worlds.dpd.loop import DPDLoopWorld
from sim_node.worlds.dpd.units import DPDParams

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
                 number_density: float) -> None:
        self.flow = flow
        self.target_radius = target_radius
        self.box = parse_box(box)
        params = DPDParams(number_density=number_density)
        kwargs = {"params": params, "shape": NETWORK_ABF, "moment_n_m_per_t": NETWORK_MOMENT_N_M_PER_T,
                  "device": device, "seed": seed}
        self.world = DPDLoopWorld(**kwargs, box=self.box) if self.box else DPDLoopWorld(flow=flow, **kwargs)
        self._offset = np.zeros(3)
        self._position = flow.inlet.copy()
        self._orientation = np.array([0.0, 0.0, 0.0, 1.0])
        self._reached = False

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

    @property
    def position(self) -> np.ndarray:
        return self._position.copy()

    @property
    def orientation(self) -> np.ndarray:
        return self._orientation

    @property
    def reached(self) -> bool:
        return self._reached


def make_loop_world(flow: CapillaryFlow, values: dict, units: UnitSystem) -> DPDLoopAdapter:
    return DPDLoopAdapter(flow, float(values["target_radius"]), int(values["seed"]), str(values["dpd_device"]),
                          str(values["dpd_box"]), float(values["dpd_density"]))
