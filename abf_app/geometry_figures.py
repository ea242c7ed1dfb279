"""The supplementary's figures of a world: the SDF slice with its zero isoline, and the x and y velocity."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from abf_ros.errors import ConfigError
from abf_ros.geometry.world import CapillaryFlow


def slice_z(world: CapillaryFlow, z: float, x: np.ndarray | None = None,
            y: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """x, y sample coordinates and the SDF (nx, ny) and velocity (nx, ny, 3) on the plane z (trilinear).

    ``x`` and ``y`` default to the grid's own sample coordinates; finer or windowed axes zoom into a region (a
    bifurcation) without resampling the whole plane."""
    g = world.grid
    half = 0.5 * g.spacing if g.periodic[2] else 0.0  # a periodic cell-centred grid's box starts half a cell lower
    lo, hi = g.lower[2] - half, g.upper[2] - half
    if not lo <= z <= hi:
        raise ConfigError("z", z, f"a height inside the domain [{lo:g}, {hi:g}]")
    x = g.axis(0) if x is None else np.asarray(x, dtype=float)
    y = g.axis(1) if y is None else np.asarray(y, dtype=float)
    pts = np.stack(np.meshgrid(x, y, [z], indexing="ij"), axis=-1)[:, :, 0]
    return x, y, world.sdf_at(pts), world.velocity_at(pts)


def world_figures(world: CapillaryFlow, out_dir: str | Path, z: float = 12.0) -> list[Path]:
    """Write sdf_z<z>.png, velocity_x_z<z>.png and velocity_y_z<z>.png into ``out_dir``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    x, y, sdf, vel = slice_z(world, z)
    extent = (x[0], x[-1], y[0], y[-1])
    inside = sdf < 0
    tag = f"z{z:g}"
    size = (7.5, 7.5 * (y[-1] - y[0]) / max(x[-1] - x[0], 1e-9) + 1.0)
    paths = []

    fig, ax = plt.subplots(figsize=size, constrained_layout=True)
    depth = float(max(-sdf.min(), world.grid.spacing))  # grey scale spans the vessels and as much outside
    im = ax.imshow(sdf.T, origin="lower", extent=extent, cmap="gray", vmin=-depth, vmax=3 * depth)
    ax.contour(x, y, sdf.T, levels=[0.0], colors="k", linewidths=1.0)
    for name, p, style in (("inlet", world.inlet, "g^"), ("outlet", world.outlet, "bv"), ("target", world.target,
                                                                                             "r*")):
        if p is not None:
            ax.plot(p[0], p[1], style, ms=10, label=name)
    ax.legend(loc="upper right", fontsize=8)
    fig.colorbar(im, ax=ax, shrink=0.8, extend="max", label="signed distance (negative inside)")
    ax.set(xlabel="x", ylabel="y", title=f"{world.name}: SDF at z = {z:g} and its zero isoline")
    paths.append(out / f"sdf_{tag}.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    for comp, label in ((0, "x"), (1, "y")):
        v = np.where(inside, vel[..., comp], np.nan)
        lim = float(np.nanmax(np.abs(v))) if np.any(inside) else 1.0
        fig, ax = plt.subplots(figsize=size, constrained_layout=True)
        im = ax.imshow(v.T, origin="lower", extent=extent, cmap="RdBu_r", vmin=-lim, vmax=lim)
        ax.contour(x, y, sdf.T, levels=[0.0], colors="k", linewidths=0.5)
        fig.colorbar(im, ax=ax, shrink=0.8, label=f"u_{label} / U_in")
        ax.set(xlabel="x", ylabel="y", title=f"{world.name}: velocity u_{label} at z = {z:g} (Stokes)")
        paths.append(out / f"velocity_{label}_{tag}.png")
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)
    return paths
