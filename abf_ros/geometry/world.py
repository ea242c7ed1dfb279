"""The one data product both worlds and the training read: geometry and flow on one grid, in one file.

A ``CapillaryFlow`` holds the signed distance function (negative inside the vessels), the Stokes velocity
(simulation units, U_in = 1) and, where a solver produced it, the pressure, whose gradient is the DPD world's
body force. It also names the network's inlet, outlet and default target. The file is a NumPy ``.npz`` with a
JSON ``meta`` entry (units, provenance, solver residuals), so it is self-describing and loads without us.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from abf_ros.errors import GeometryError
from abf_ros.files import write_aside
from abf_ros.geometry.grid import Grid, trilinear

FORMAT = "abf-ros/capillary-flow"
FORMAT_VERSION = 1


@dataclass
class CapillaryFlow:
    grid: Grid
    """Where every array below is sampled."""
    sdf: np.ndarray
    """Signed distance to the vessel wall, shape grid.shape, negative inside, simulation length units."""
    velocity: np.ndarray
    """Stokes velocity, shape grid.shape + (3,), in units of the mean inlet velocity (zero outside)."""
    inlet: np.ndarray
    """A point on the axis of the inlet vessel, shape (3,): where episodes start by default."""
    target: np.ndarray
    """The default target, shape (3,)."""
    pressure: np.ndarray | None = None
    """Stokes pressure, shape grid.shape, or None when the flow is analytic."""
    outlet: np.ndarray | None = None
    """A point on the axis of the outlet vessel, shape (3,), if the geometry has one."""
    meta: dict = field(default_factory=dict)
    """Units, provenance (generator, seed, source file, content hash) and solver residuals."""

    def __post_init__(self) -> None:
        self.sdf = np.ascontiguousarray(self.sdf, dtype=np.float32)
        self.velocity = np.ascontiguousarray(self.velocity, dtype=np.float32)
        self.inlet = np.asarray(self.inlet, dtype=float).reshape(3)
        self.target = np.asarray(self.target, dtype=float).reshape(3)
        if self.outlet is not None:
            self.outlet = np.asarray(self.outlet, dtype=float).reshape(3)
        if self.pressure is not None:
            self.pressure = np.ascontiguousarray(self.pressure, dtype=np.float32)
        if self.sdf.shape != self.grid.shape:
            raise GeometryError(f"sdf has shape {self.sdf.shape}, the grid {self.grid.shape}")
        if self.velocity.shape != (*self.grid.shape, 3):
            raise GeometryError(f"velocity has shape {self.velocity.shape}, expected {(*self.grid.shape, 3)}")
        if self.pressure is not None and self.pressure.shape != self.grid.shape:
            raise GeometryError(f"pressure has shape {self.pressure.shape}, the grid {self.grid.shape}")
        for name in ("inlet", "target"):
            p = getattr(self, name)
            if not np.all(np.isfinite(p)):
                raise GeometryError(f"{name}={p.tolist()} is not finite")
            if self.sdf_at(p) >= 0:
                raise GeometryError(f"{name}={p.tolist()} lies outside the vessels (sdf={self.sdf_at(p):.3g})")

    @property
    def name(self) -> str:
        return str(self.meta.get("name", "unnamed"))

    def sdf_at(self, x: np.ndarray) -> np.ndarray:
        """SDF at points (..., 3); a scalar for one point."""
        return trilinear(self.grid, self.sdf, x)

    def velocity_at(self, x: np.ndarray) -> np.ndarray:
        """Velocity at points (..., 3) -> (..., 3)."""
        return trilinear(self.grid, self.velocity, x)

    def inside(self, x: np.ndarray) -> np.ndarray:
        return self.sdf_at(x) < 0

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "grid": self.grid.to_dict(),
                "inlet": self.inlet.tolist(), "target": self.target.tolist(),
                "outlet": None if self.outlet is None else self.outlet.tolist(), **self.meta}
        arrays = {"sdf": self.sdf, "velocity": self.velocity}
        if self.pressure is not None:
            arrays["pressure"] = self.pressure
        return write_aside(path, lambda f: np.savez_compressed(
            f, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays))

    @classmethod
    def load(cls, path: str | Path) -> CapillaryFlow:
        path = Path(path)
        if not path.is_file():
            raise GeometryError(f"no capillary-flow file at {path}")
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(bytes(z["meta"]).decode())
                if meta.get("format") != FORMAT:
                    raise GeometryError(f"{path} is not a {FORMAT} file (format={meta.get('format')!r})")
                arrays = {k: z[k] for k in z.files if k != "meta"}
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as e:
            raise GeometryError(f"cannot read {path}: {e}") from e
        grid = Grid.from_dict(meta.pop("grid"))
        inlet, target, outlet = meta.pop("inlet"), meta.pop("target"), meta.pop("outlet", None)
        for k in ("format", "format_version"):
            meta.pop(k, None)
        return cls(grid=grid, sdf=arrays["sdf"], velocity=arrays["velocity"], pressure=arrays.get("pressure"),
                   inlet=np.asarray(inlet), target=np.asarray(target),
                   outlet=None if outlet is None else np.asarray(outlet), meta=meta)
