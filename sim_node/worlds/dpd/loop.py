"""The DPD world in the closed loop: one rigid ABF driven by the latest rotating-field command.

The ROS sim node drives it like this (``--world dpd``):

    world = DPDLoopWorld(flow=None, box=(40, 24, 24), device="cuda:0")       # or flow=<periodic CapillaryFlow>
    position, quat = world.reset(position=None, axis=(1, 0, 0))
    while running:
        position, quat = world.advance(latest_command_or_None, duration_s=control_period_s)
        world.save("run.ckpt.npz")                                           # now and then; load() resumes

``position`` is the ABF's centre of mass (unwrapped across the periodic box) in the SDE world's length units
(``abf_ros.units``: 1 unit = 1 um by default), so the policies trained on the SDE world read it unchanged;
``quat`` is the body orientation (x, y, z, w) whose body e_x is the helix axis. B(t) is evaluated on the device
at every DPD step from the command (``RotatingField.sample`` semantics, times in seconds on the simulation clock,
which starts at 0 on ``reset``). With a ``CapillaryFlow`` (its grid must be periodic, as the paper's network
SDF is), the vessel walls are frozen particles with bounce-back and the flow is driven by its Stokes pressure
gradient scaled to ``inlet_velocity`` (the mean inlet speed in DPD units; 0: no flow). Without one, the ABF swims
in a periodic box of quiescent fluid.
"""

from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path

import numpy as np

from abf_ros import interrupt
from abf_ros.errors import ConfigError, GeometryError
from abf_ros.geometry.grid import Grid
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.progress import progress
from field_node.field import RotatingField, unit_direction
from sim_node.worlds.dpd.abf import FIG2_ABF, HelixShape
from sim_node.worlds.dpd.experiments import FIG2_CALIBRATED_MOMENT_N_M_PER_T, build_abf_simulation
from sim_node.worlds.dpd.parts import PressureGradientForce, SDFWall
from sim_node.worlds.dpd.simulation import Simulation
from sim_node.worlds.dpd.units import DPDParams, DPDUnitSystem


def quat_from_x_to(axis: np.ndarray) -> np.ndarray:
    """Quaternion (xyzw) of the shortest rotation taking e_x to the unit ``axis``."""
    a = unit_direction(np.asarray(axis, dtype=float), "axis")
    ex = np.array([1.0, 0.0, 0.0])
    c = float(ex @ a)
    if c < -1 + 1e-12:
        return np.array([0.0, 0.0, 1.0, 0.0])
    v = np.cross(ex, a)
    q = np.array([v[0], v[1], v[2], 1.0 + c])
    return q / np.linalg.norm(q)


def _fields(obj) -> dict:
    return {f.name: getattr(obj, f.name) for f in fields(obj)}


class DPDLoopWorld:
    """A DPD simulation of one ABF, advanced in control periods. See the module docstring."""

    def __init__(self, flow: CapillaryFlow | None = None, params: DPDParams | None = None,
                 units: DPDUnitSystem | None = None, shape: HelixShape = FIG2_ABF,
                 moment_n_m_per_t: float = FIG2_CALIBRATED_MOMENT_N_M_PER_T,
                 box: tuple[float, float, float] = (40., 24., 24.), inlet_velocity: float = 0.0,
                 device: str | None = None, seed: int = 0) -> None:
        self.params = params or DPDParams()
        self.units = units or DPDUnitSystem(params=self.params)
        if self.units.params != self.params:
            raise ConfigError("units.params", self.units.params, f"the world's params {self.params}")
        self.flow = flow
        self.shape = shape
        self.moment = float(moment_n_m_per_t)
        self.box = tuple(float(b) for b in box)
        self.inlet_velocity = float(inlet_velocity)
        self.device = device
        self.seed = int(seed)
        self.sim: Simulation | None = None
        self._wall: SDFWall | None = None
        self._forcing = None
        if flow is not None:
            g = flow.grid
            if not all(g.periodic):
                raise GeometryError(f"the DPD world needs a periodic flow grid (got periodic={g.periodic})")
            s = self.units.to_dpd_from_sde_length(1.0)  # DPD lengths per flow length unit
            grid = Grid(g.shape, g.spacing * s, tuple((g.lower * s).tolist()), g.periodic)
            self._wall = SDFWall("vessels", grid, flow.sdf * s)
            if flow.pressure is not None and self.inlet_velocity > 0:
                self._forcing = PressureGradientForce(flow, self.params, self.inlet_velocity, grid_unit_length=s)
            elif self.inlet_velocity > 0:
                raise ConfigError("inlet_velocity", inlet_velocity, "0 for a flow without pressure")
        self._config = {"box": self.box, "shape": _fields(shape), "moment_n_m_per_t": self.moment,
                        "params": _fields(self.params), "time_s": self.units.time_s, "seed": self.seed,
                        "inlet_velocity": self.inlet_velocity, "flow": None if flow is None else flow.name}

    def reset(self, position: np.ndarray | None = None, axis: np.ndarray = (1.0, 0.0, 0.0),
              seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """New fluid and ABF at ``position`` (SDE units; default: the flow's inlet or the box centre) with its
        helix axis along ``axis``; the clock restarts at 0 and no field is applied until a command comes."""
        if seed is not None:
            self.seed = int(seed)
        if position is None:
            com = None if self.flow is None else np.array([self.units.to_dpd_from_sde_length(v)
                                                           for v in self.flow.inlet])
        else:
            com = np.array([self.units.to_dpd_from_sde_length(float(v)) for v in np.asarray(position).reshape(3)])
        if self.flow is not None and com is not None and self.flow.sdf_at(
                np.array([self.units.to_sde_length(v) for v in com])) >= 0:
            raise ConfigError("position", None if position is None else list(position), "a point inside the vessels")
        self._reset_args = {"position": None if position is None else [float(v) for v in np.ravel(position)],
                            "axis": [float(v) for v in np.ravel(axis)], "seed": self.seed}
        self.sim, self._abf, _ = build_abf_simulation(
            self.params, self.units, self.box, self.shape, com=None if com is None else tuple(com),
            quat=tuple(quat_from_x_to(np.asarray(axis))), moment_n_m_per_t=self.moment, device=self.device,
            seed=self.seed, trajectory_every=10**9, wall=self._wall, forcing=self._forcing)
        self.sim.build()
        return self.pose()

    def _require(self) -> Simulation:
        if self.sim is None:
            raise ConfigError("world", "not reset", "reset() before advance/save/load")
        return self.sim

    @property
    def time_s(self) -> float:
        return self.units.to_si_time(self._require().time)

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        com, quat = self._require().body_pose()
        return np.array([self.units.to_sde_length(v) for v in com[0]]), quat[0].astype(float)

    def advance(self, command: RotatingField | None, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Apply ``command`` (None: no field) for ``duration_s`` seconds of simulated time; returns the pose."""
        sim = self._require()
        if not (duration_s >= 0 and np.isfinite(duration_s)):
            raise ConfigError("duration_s", duration_s, "a finite number >= 0")
        sim.set_field(command)
        steps = self.steps_for(duration_s)
        with progress(total=steps, desc="DPD steps", unit="step") as bar:
            for start in range(0, steps, sim.graph_steps):  # a stop asked for (Ctrl-C) is heard between chunks
                interrupt.check()
                chunk = min(sim.graph_steps, steps - start)
                sim.run(chunk)
                bar.update(chunk)
        return self.pose()

    def steps_for(self, duration_s: float) -> int:
        """DPD steps that make ``duration_s`` seconds of simulated time."""
        return int(round(self.units.to_sim_time(duration_s) / self.params.dt))

    def save(self, path: str | Path, extra: dict | None = None) -> Path:
        """Checkpoint (state, configuration, how this episode was reset, and the caller's JSON-able ``extra``) to
        ``path`` (.npz, written aside and renamed, so a kill mid-save keeps the previous one); ``load`` on an
        identically configured world resumes the run exactly on the CPU (to rounding on CUDA, where force sums
        are reordered)."""
        sim = self._require()
        d = sim.save_state()
        for key, value in (("config", self._config), ("reset", self._reset_args), ("extra", extra or {})):
            d[key] = np.frombuffer(json.dumps(value).encode(), dtype=np.uint8)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".part")
        with open(tmp, "wb") as fh:
            np.savez(fh, **d)
        tmp.replace(path)
        return path

    def load(self, path: str | Path) -> tuple[np.ndarray, np.ndarray]:
        """Rebuild the checkpointed episode (same start, axis and seed, so the same particle sets) and take its
        state; returns the pose."""
        with np.load(Path(path), allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        cfg = _json(d.pop("config"))
        if cfg != json.loads(json.dumps(self._config)):
            raise ConfigError("checkpoint config", cfg, f"this world's configuration {self._config}")
        reset, _ = _json(d.pop("reset")), d.pop("extra")
        self.reset(position=reset["position"], axis=reset["axis"], seed=reset["seed"])
        self._require().load_state(d)
        return self.pose()


def checkpoint_extra(path: str | Path) -> dict:
    """The ``extra`` a checkpoint was saved with (read alone: the particle arrays stay on disk)."""
    with np.load(Path(path), allow_pickle=False) as z:
        return _json(z["extra"])


def _json(buf: np.ndarray) -> dict:
    return json.loads(bytes(buf).decode())
