"""Steady Stokes flow through an SDF geometry: staggered (MAC) finite volumes, MINRES with algebraic multigrid.

    -mu lap u + grad p = f,    div u = 0    in the fluid (sdf < 0),    u = 0 on the wall (sdf = 0)

Unknowns: pressure at the centres of fluid cells (the grid's samples), each velocity component on the faces
between two fluid cells. A face with a solid cell on either side carries no flux, so mass is conserved cell by
cell on the staircase of fluid cells. The viscous term uses the SDF to place the wall between a face and a
neighbour outside the fluid (Dirichlet u = 0 at fraction theta of the link), in the symmetric form of Gibou,
Fedkiw, Cheng & Kang (J. Comput. Phys. 176, 2002), which is second-order accurate and keeps the matrix symmetric:
the saddle-point system [[A, D^T], [D, 0]] is symmetric indefinite, the case MINRES is made for. The
preconditioner is block diagonal: a classical (Ruge-Stuben) AMG V-cycle for the viscous block, and for the
pressure the scaled least-squares commutator of Elman, Howle, Shadid, Shuttleworth & Tuminaro (SIAM J. Sci.
Comput. 27, 2006) with smoothed-aggregation AMG for its pressure Laplacian. The usual choice, identity / mu,
is spectrally equivalent to the Schur complement only for compact domains: in long thin vessels the pressure
modes along a vessel see the Poiseuille resistance 8 mu / R^2 and MINRES needed 10-30 times more iterations.

The network is periodic with its inlet and outlet joined through the seam in x, so no inflow boundary is needed:
a uniform body force along x drives the flow (it equals a pressure jump across the seam) and, Stokes being
linear, velocity, pressure and force are scaled afterwards so that the mean (or the maximum) inlet velocity is
exactly 1. A last projection onto discretely divergence-free fields makes mass conservation hold to round-off.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np
import pyamg
import scipy.sparse as sp
from scipy import ndimage
from scipy.sparse.linalg import LinearOperator, minres
from threadpoolctl import threadpool_limits

from abf_ros.errors import ConfigError, FlowError, check_range
from abf_ros.geometry.grid import Grid
from abf_ros.geometry.ports import nearest_index

#: Bumped whenever the solver's output for given inputs changes (it is part of the cache key).
SOLVER_VERSION = 2
#: Peak bytes per fluid cell of the solve (matrices, AMG hierarchies, Krylov vectors), measured at full size.
BYTES_PER_FLUID_CELL = 3000.0
#: Peak bytes per grid cell (masks, index maps, face fields on the whole grid).
BYTES_PER_GRID_CELL = 120.0


@dataclass(frozen=True)
class StokesConfig:
    """How the flow is discretised, driven, solved and normalised."""

    viscosity: float = 1.0
    """mu, simulation units; velocity is normalised, so mu only scales pressure and body force."""
    inlet_profile: str = "mean"
    """Normalise the inlet velocity to unit "mean" (the paper's U_in = 1) or unit "max"."""
    rtol: float = 1e-8
    """MINRES stopping tolerance on the preconditioned residual, relative to the right-hand side."""
    maxiter: int = 1000
    """MINRES iteration cap; reaching it without meeting rtol is a FlowError."""
    theta_min: float = 0.05
    """Smallest wall fraction of a grid link (walls closer than this are moved to it, for conditioning)."""

    def __post_init__(self) -> None:
        check_range("viscosity", self.viscosity, 0.0, None, lo_open=True)
        if self.inlet_profile not in ("mean", "max"):
            raise ConfigError("inlet_profile", self.inlet_profile, '"mean" or "max"')
        check_range("rtol", self.rtol, 0.0, 0.1, lo_open=True)
        if not isinstance(self.maxiter, (int, np.integer)) or self.maxiter < 1:
            raise ConfigError("maxiter", self.maxiter, "an integer >= 1")
        check_range("theta_min", self.theta_min, 0.0, 1.0, lo_open=True)

    def to_dict(self) -> dict:
        return asdict(self) | {"solver_version": SOLVER_VERSION}


@dataclass
class StokesSolution:
    """A solved flow on the grid of its geometry; arrays are grid.shape unless noted."""

    grid: Grid
    faces: tuple[np.ndarray, np.ndarray, np.ndarray]
    """Velocity component a on the face between cell c - e_a and cell c, stored at c (zero where no face)."""
    pressure: np.ndarray
    """Pressure at cell centres (periodic part; zero mean over the fluid), extended outwards by nearest value."""
    fluid: np.ndarray
    """Cells that were solved for: sdf < 0 and connected to the inlet."""
    body_force: np.ndarray
    """The uniform driving force density, shape (3,): the total force is body_force - grad(pressure)."""
    info: dict = field(default_factory=dict)
    """Solver residuals, iterations, timings, inlet statistics."""

    def cell_velocity(self) -> np.ndarray:
        """Velocity at the cell centres (the grid samples), shape grid.shape + (3,), zero outside the fluid."""
        out = np.zeros((*self.grid.shape, 3), dtype=np.float32)
        for a in range(3):
            out[..., a] = 0.5 * (self.faces[a] + _shifted(self.faces[a], a, +1, self.grid.periodic[a], 0.0))
        out[~self.fluid] = 0.0
        return out

    def flux_through_planes(self, axis: int = 0) -> np.ndarray:
        """Volume flux through every grid plane of face centres normal to ``axis``, shape (n_axis,)."""
        other = tuple(d for d in range(3) if d != axis)
        return self.faces[axis].sum(axis=other, dtype=np.float64) * self.grid.spacing**2

    def divergence(self) -> np.ndarray:
        """Discrete divergence per cell (zero outside the fluid)."""
        div = np.zeros(self.grid.shape)
        for a in range(3):
            div += (_shifted(self.faces[a], a, +1, self.grid.periodic[a], 0.0) - self.faces[a]) / self.grid.spacing
        div[~self.fluid] = 0.0
        return div


def _shifted(arr: np.ndarray, axis: int, shift: int, periodic: bool, fill) -> np.ndarray:
    """The value at c + shift * e_axis, placed at c (``fill`` beyond a bounded axis)."""
    out = np.roll(arr, -shift, axis=axis)
    if not periodic:
        edge = [slice(None)] * arr.ndim
        edge[axis] = slice(-1, None) if shift > 0 else slice(0, 1)
        out[tuple(edge)] = fill
    return out


def connected_fluid(grid: Grid, fluid: np.ndarray, seed_point: np.ndarray) -> np.ndarray:
    """The cells of ``fluid`` face-connected to the cell at ``seed_point``, across periodic seams too."""
    labels, count = ndimage.label(fluid)
    # Merge labels that touch across a periodic seam (a small union-find over label pairs).
    parent = np.arange(count + 1)

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a in range(3):
        if not grid.periodic[a]:
            continue
        first = np.take(labels, 0, axis=a)
        last = np.take(labels, -1, axis=a)
        pairs = np.unique(np.stack([first[(first > 0) & (last > 0)], last[(first > 0) & (last > 0)]], 1), axis=0)
        for i, j in pairs:
            ri, rj = find(int(i)), int(find(int(j)))
            if ri != rj:
                parent[max(ri, rj)] = min(ri, rj)
    roots = np.array([find(i) for i in range(count + 1)])
    seed = nearest_index(grid, seed_point)
    if labels[seed] == 0:
        raise FlowError(f"the inlet point {np.round(seed_point, 3).tolist()} is not in a fluid cell")
    return roots[labels] == roots[labels[seed]]


def check_solve_memory(grid: Grid, n_fluid: int, limit_bytes: float | None = None) -> None:
    """Refuse, before assembling, a solve whose matrices would not fit in memory."""
    from abf_ros.geometry.tubes import available_memory

    need = n_fluid * BYTES_PER_FLUID_CELL + float(np.prod(grid.shape)) * BYTES_PER_GRID_CELL
    limit = available_memory() if limit_bytes is None else float(limit_bytes)
    if need > limit:
        raise FlowError(f"the Stokes solve on grid {grid.shape} with {n_fluid} fluid cells needs about "
                        f"{need / 2**30:.1f} GiB, {limit / 2**30:.1f} GiB are available: coarsen the spacing")


def solve_stokes(grid: Grid, sdf: np.ndarray, inlet: np.ndarray, config: StokesConfig | None = None,
                 progress: bool = False, memory_limit_bytes: float | None = None,
                 normalise: bool = True) -> StokesSolution:
    """Stokes flow in the fluid of ``sdf`` connected to ``inlet``, driven along +x and normalised at the inlet.

    With ``normalise=False`` the raw solution for body force (1, 0, 0) is returned (used by the analytic tests).
    BLAS runs single-threaded here: the solve's dense work is tiny (coarse-grid solves, Krylov dot products) and
    threaded OpenBLAS made it four times slower on a loaded two-core machine.
    """
    with threadpool_limits(limits=1, user_api="blas"):
        return _solve_stokes(grid, sdf, inlet, config, progress, memory_limit_bytes, normalise)


def _solve_stokes(grid: Grid, sdf: np.ndarray, inlet: np.ndarray, config: StokesConfig | None, progress: bool,
                  memory_limit_bytes: float | None, normalise: bool) -> StokesSolution:
    cfg = StokesConfig() if config is None else config
    if sdf.shape != grid.shape:
        raise FlowError(f"sdf has shape {sdf.shape}, the grid {grid.shape}")
    if not grid.periodic[0]:
        raise FlowError("the flow is driven through the periodic seam in x, but the grid is not periodic in x")
    t_start = time.perf_counter()
    h = grid.spacing
    phi = np.asarray(sdf, dtype=np.float64)
    fluid = connected_fluid(grid, phi < 0, inlet)
    n_p = int(fluid.sum())
    check_solve_memory(grid, n_p, memory_limit_bytes)
    bar = _Progress(progress, cfg.maxiter)
    bar.stage("assemble")

    A, D, unknown = assemble(grid, phi, fluid, cfg)
    n_u = A.shape[0]
    K = sp.bmat([[A, D.T], [D, None]], format="csr")
    rhs = np.zeros(n_u + n_p)
    rhs[: int(unknown[0].sum())] = 1.0  # body force (1, 0, 0) on the x faces, which are numbered first
    t_assemble = time.perf_counter() - t_start

    bar.stage("multigrid setup")
    t0 = time.perf_counter()
    q_inv = 1.0 / A.diagonal()
    Ls = (D @ sp.diags(q_inv) @ D.T).tocsr()  # pressure Laplacian weighted by diag(A)^-1
    # Ls is singular (constant pressure); a shift far below its smallest useful eigenvalue keeps the AMG
    # hierarchy positive definite, which MINRES and the projection's CG both require.
    Ls = (Ls + sp.identity(n_p, format="csr") * (1e-10 * Ls.diagonal().mean())).tocsr()
    # pyamg estimates spectral radii from numpy's global random stream: seed it for this setup only, so the
    # same geometry gives the same flow bit for bit, and leave the caller's stream as it was.
    rng_state = np.random.get_state()
    np.random.seed(0)
    try:
        amg_a = pyamg.ruge_stuben_solver(A, max_coarse=500).aspreconditioner(cycle="V")
        amg_l = pyamg.smoothed_aggregation_solver(Ls, symmetry="symmetric", max_coarse=500)
    finally:
        np.random.set_state(rng_state)
    amg_ls = amg_l.aspreconditioner(cycle="V")

    def schur_inv(r: np.ndarray) -> np.ndarray:
        """Scaled least-squares commutator: S^-1 ~ Ls^-1 (D Q^-1 A Q^-1 D^T) Ls^-1, Q = diag(A)."""
        y = amg_ls.matvec(r)
        return amg_ls.matvec(D @ (q_inv * (A @ (q_inv * (D.T @ y)))))

    M = LinearOperator(K.shape, matvec=lambda r: np.concatenate([amg_a.matvec(r[:n_u]), schur_inv(r[n_u:])]),
                       dtype=np.float64)
    t_setup = time.perf_counter() - t0

    bar.stage("MINRES")
    t0 = time.perf_counter()
    iters = [0]

    def count(_x: np.ndarray) -> None:
        iters[0] += 1
        bar.tick()

    x, code = minres(K, rhs, M=M, rtol=cfg.rtol, maxiter=cfg.maxiter, callback=count)
    if code != 0 or not np.all(np.isfinite(x)):
        raise FlowError(f"MINRES did not converge to rtol={cfg.rtol:g} in {iters[0]} iterations (code {code}); "
                        "raise maxiter or rtol")
    t_minres = time.perf_counter() - t0
    residual = float(np.linalg.norm(K @ x - rhs) / np.linalg.norm(rhs))
    vel, p = x[:n_u], x[n_u:]

    bar.stage("projection")
    t0 = time.perf_counter()
    # Weighted projection u <- u - Q^-1 D^T Ls^-1 D u makes D u = 0 to solver precision (reuses Ls's AMG).
    corr = amg_l.solve(D @ vel, tol=1e-8, accel="cg", maxiter=500)
    vel = vel - q_inv * (D.T @ corr)
    t_project = time.perf_counter() - t0
    momentum_residual = float(np.linalg.norm(A @ vel + D.T @ p - rhs[:n_u]) / np.linalg.norm(rhs[:n_u]))

    faces = []
    offset = 0
    for a in range(3):
        f = np.zeros(grid.shape)
        f[unknown[a]] = vel[offset: offset + int(unknown[a].sum())]
        offset += int(unknown[a].sum())
        faces.append(f)
    pressure = np.zeros(grid.shape)
    pressure[fluid] = p - p.mean()
    sol = StokesSolution(grid, tuple(faces), pressure, fluid, np.array([1.0, 0.0, 0.0]))

    inlet_stats = _inlet_section(sol, unknown[0], inlet)
    scale = 1.0
    if normalise:
        ref = inlet_stats["mean"] if cfg.inlet_profile == "mean" else inlet_stats["max"]
        if not ref > 0:
            raise FlowError(f"the inlet sees no inflow along +x (inlet {cfg.inlet_profile} velocity {ref:.3g}): "
                            "the inlet must be upstream (low x) of the outlet, joined through the seam in x")
        scale = 1.0 / ref
        sol.faces = tuple(f * scale for f in faces)
        sol.pressure = pressure * scale
        sol.body_force = sol.body_force * scale
    _fill_outside(sol.pressure, fluid)

    speed = np.linalg.norm(sol.cell_velocity(), axis=-1)
    flux = sol.flux_through_planes(0)
    sol.info = {
        "method": "MAC finite volumes; MINRES, AMG + scaled LSC block preconditioner; divergence projection",
        "fluid_cells": n_p, "velocity_unknowns": n_u, "minres_iterations": iters[0],
        "minres_relative_residual": residual, "momentum_relative_residual": momentum_residual,
        "divergence_max_over_speed_max": float(np.abs(sol.divergence()).max() * h / speed.max()),
        "flux_spread_over_x_planes": float((flux.max() - flux.min()) / abs(flux.mean())),
        "flux": float(flux.mean()), "max_speed": float(speed.max()),
        "inlet_mean": inlet_stats["mean"] * scale, "inlet_max": inlet_stats["max"] * scale,
        "inlet_faces": inlet_stats["faces"], "scale": scale, "fluid_cells_dropped": int((phi < 0).sum() - n_p),
        "seconds": {"assemble": t_assemble, "amg_setup": t_setup, "minres": t_minres, "projection": t_project,
                    "total": time.perf_counter() - t_start},
    }
    bar.close()
    return sol


def assemble(grid: Grid, phi: np.ndarray, fluid: np.ndarray, cfg: StokesConfig) -> tuple[
        sp.csr_matrix, sp.csr_matrix, list[np.ndarray]]:
    """The viscous matrix A (SPD, velocity faces), the negative divergence D (fluid cells x faces) and,
    per axis, the mask of faces that are unknowns; faces are numbered x first, then y, then z."""
    h, mu = grid.spacing, cfg.viscosity
    n_p = int(fluid.sum())
    pidx = np.full(grid.shape, -1, dtype=np.int64)
    pidx[fluid] = np.arange(n_p)
    unknown, fidx, n_u = [], [], 0
    for a in range(3):
        u = fluid & _shifted(fluid, a, -1, grid.periodic[a], False)
        idx = np.full(grid.shape, -1, dtype=np.int64)
        idx[u] = n_u + np.arange(int(u.sum()))
        n_u += int(u.sum())
        unknown.append(u)
        fidx.append(idx)
    if n_u == 0:
        raise FlowError("no face lies between two fluid cells: the vessels are thinner than the grid spacing")

    rows, cols, vals = [], [], []
    diag = np.zeros(n_u)
    for a in range(3):
        u, idx = unknown[a], fidx[a]
        phi_f = 0.5 * (phi + _shifted(phi, a, -1, grid.periodic[a], h))
        me = idx[u]
        for d in range(3):
            for s in (-1, 1):
                nb_u = _shifted(u, d, s, grid.periodic[d], False)[u]
                nb_idx = _shifted(idx, d, s, grid.periodic[d], -1)[u]
                rows.append(me[nb_u])
                cols.append(nb_idx[nb_u])
                vals.append(np.full(int(nb_u.sum()), -mu / h**2))
                diag[me[nb_u]] += mu / h**2
                wall = ~nb_u
                if d == a:  # the neighbour face is a solid face of the staircase: u = 0 there exactly
                    theta = np.ones(int(wall.sum()))
                else:
                    p_me = phi_f[u][wall]
                    p_nb = _shifted(phi_f, d, s, grid.periodic[d], h)[u][wall]
                    theta = np.where(p_nb > 0, p_me / np.minimum(p_me - p_nb, -1e-300), 1.0)
                    theta = np.clip(theta, cfg.theta_min, 1.0)
                diag[me[wall]] += mu / (theta * h**2)
    rows.append(np.arange(n_u))
    cols.append(np.arange(n_u))
    vals.append(diag)
    A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n_u, n_u))
    d_rows, d_cols, d_vals = [], [], []
    for a in range(3):
        u, idx = unknown[a], fidx[a]
        d_rows += [pidx[u], _shifted(pidx, a, -1, grid.periodic[a], -1)[u]]
        d_cols += [idx[u], idx[u]]
        d_vals += [np.full(int(u.sum()), 1.0 / h), np.full(int(u.sum()), -1.0 / h)]
    D = sp.csr_matrix((np.concatenate(d_vals), (np.concatenate(d_rows), np.concatenate(d_cols))), shape=(n_p, n_u))
    return A, D, unknown


def _inlet_section(sol: StokesSolution, x_faces: np.ndarray, inlet: np.ndarray) -> dict:
    """Mean and maximum x velocity over the inlet's cross-section: the x-face plane nearest the inlet point,
    restricted to the connected patch of fluid faces around the inlet axis."""
    g = sol.grid
    i, j, k = nearest_index(g, inlet)
    plane = x_faces[i]
    labels, _ = ndimage.label(plane)
    if labels[j, k] == 0:
        raise FlowError(f"the inlet point {np.round(inlet, 3).tolist()} has no fluid face in its cross-section")
    patch = labels == labels[j, k]
    u = sol.faces[0][i][patch]
    return {"mean": float(u.mean()), "max": float(u.max()), "faces": int(patch.sum())}


def _fill_outside(pressure: np.ndarray, fluid: np.ndarray) -> None:
    """Give solid cells the pressure of the nearest fluid cell, so trilinear gradients near walls stay sane."""
    _, nearest = ndimage.distance_transform_edt(~fluid, return_distances=True, return_indices=True)
    pressure[~fluid] = pressure[tuple(nearest[:, ~fluid])]


class _Progress:
    """One bar through the solver's stages (on a terminal, if asked); MINRES's maxiter bounds its estimate."""

    def __init__(self, enabled: bool, maxiter: int) -> None:
        from abf_ros.progress import progress

        self.bar = progress(desc="Stokes", total=maxiter, unit="it", enabled=enabled)

    def stage(self, name: str) -> None:
        self.bar.set_description(f"Stokes: {name}")

    def tick(self) -> None:
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()
