"""Membrane energies and forces: every force against central differences of its energy, invariance under rigid
motion, the continuum limits that fix their scale, and the SI conversion of the published parameters."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import warp as wp

from abf_ros.errors import ConfigError
from abf_ros.frames import matrix_from_quaternion
from sim_node.worlds.dpd.membrane import MembraneModel, run
from sim_node.worlds.dpd.membrane_kernels import ENERGY_TERMS
from sim_node.worlds.dpd.rbc_mesh import RBCMesh, geodesic_sphere, mesh_tables, rbc_mesh
from sim_node.worlds.dpd.units import DPDUnitSystem, MembraneSimParams, RBCParameters, rbc_sim_params

DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() > 0 else [])
BOX = (40.0, 40.0, 40.0)
#: All coefficients off; each test switches on the terms it checks (DPD-like magnitudes, lengths in um).
OFF = MembraneSimParams(mu=0.0, k_alpha=0.0, kappa_b=0.0, a3=-2.0, a4=8.0, b1=0.7, b2=1.84, k_area=0.0,
                        k_local=0.0, k_volume=0.0, area=120.0, volume=80.0, k_ade=0.0, ade_target=0.0, gamma_c=0.0)
TERMS = {"bending": {"kappa_b": 50.0}, "area_difference": {"k_ade": 30.0, "ade_target": 20.0},
         "lim": {"mu": 100.0, "k_alpha": 100.0}, "local_area": {"k_local": 100.0}, "area": {"k_area": 100.0},
         "volume": {"k_volume": 100.0}}


def _model(mesh: RBCMesh, params: MembraneSimParams, device: str) -> MembraneModel:
    return MembraneModel(mesh, 1, np.arange(mesh.num_vertices), params, 0.0, device)


def _energy(model: MembraneModel, x: np.ndarray, device: str) -> dict[str, float]:
    e = model.energy(wp.array(x.astype(np.float32), dtype=wp.vec3, device=device), wp.vec3(*BOX))
    return {k: float(v[0]) for k, v in e.items()}


def _forces(model: MembraneModel, x: np.ndarray, device: str) -> np.ndarray:
    n = len(x)
    f = wp.zeros(n, dtype=wp.vec3, device=device)
    run(model.force_stages(wp.array(x.astype(np.float32), dtype=wp.vec3, device=device),
                           wp.zeros(n, dtype=wp.vec3, device=device),
                           wp.array(np.arange(n, dtype=np.int32), device=device), f, wp.vec3(*BOX),
                           wp.zeros(1, dtype=wp.int32, device=device), 0, 1.0))
    return f.numpy().astype(float)


def _deformed(seed: int = 0) -> tuple[RBCMesh, np.ndarray]:
    """The 42-vertex Evans-Fung cell, jittered: strained against its spheroid, curved, no symmetry left."""
    mesh = rbc_mesh(42)
    rng = np.random.default_rng(seed)
    return mesh, mesh.vertices + 0.05 * rng.normal(size=mesh.vertices.shape)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("term", list(TERMS))
def test_force_is_minus_the_energy_gradient(device, term):
    mesh, x = _deformed()
    model = _model(mesh, replace(OFF, **TERMS[term]), device)
    f = _forces(model, x, device)
    h = 1e-3
    rng = np.random.default_rng(1)
    worst = 0.0
    for v in rng.choice(len(x), 3, replace=False):
        for a in range(3):
            xp, xm = x.copy(), x.copy()
            xp[v, a] += h
            xm[v, a] -= h
            fd = -(_energy(model, xp, device)[term] - _energy(model, xm, device)[term]) / (2 * h)
            worst = max(worst, abs(fd - f[v, a]))
    assert worst < 2e-3 * np.abs(f).max(), (term, worst, np.abs(f).max())  # measured: <= 4e-4 on the CPU


@pytest.mark.parametrize("device", DEVICES)
def test_energies_are_invariant_under_rigid_motion_and_forces_balance(device):
    mesh, x = _deformed(2)
    allon = replace(OFF, **{k: v for kw in TERMS.values() for k, v in kw.items()})
    model = _model(mesh, allon, device)
    rot = matrix_from_quaternion(np.array([0.3, -0.5, 0.2, 0.8]))
    y = x @ rot.T + np.array([3.0, -7.0, 12.5])
    ex, ey = _energy(model, x, device), _energy(model, y, device)
    for term in ENERGY_TERMS:
        assert ey[term] == pytest.approx(ex[term], rel=1e-4, abs=1e-6), term
    f = _forces(model, y, device)
    scale = np.abs(f).max()
    assert np.abs(f.sum(axis=0)).max() < 1e-4 * scale * len(f)
    c = y.mean(axis=0)
    assert np.abs(np.cross(y - c, f).sum(axis=0)).max() < 1e-4 * scale * len(f) * 4.0


@pytest.mark.parametrize("device", DEVICES)
def test_a_cell_across_the_periodic_boundary_is_the_same_cell(device):
    mesh, x = _deformed(3)
    model = _model(mesh, replace(OFF, **{k: v for kw in TERMS.values() for k, v in kw.items()}), device)
    inside = x + 20.0
    across = np.mod(x + np.array([39.0, 0.5, 39.5]), np.array(BOX))  # wrapped into the box, split by its faces
    ea, eb = _energy(model, inside, device), _energy(model, across, device)
    for term in ENERGY_TERMS:
        assert eb[term] == pytest.approx(ea[term], rel=1e-4, abs=1e-6), term


@pytest.mark.parametrize("device", DEVICES)
def test_sphere_limits_fix_the_scale_of_bending(device):
    """A sphere: 2 kappa oint H^2 dA = 8 pi kappa whatever its radius, and sum_e l theta = 8 pi R."""
    v, t = geodesic_sphere(642)
    r = 3.0
    e, d = mesh_tables(t)
    sphere = RBCMesh(r * v, r * v, t, e, d)
    model = _model(sphere, replace(OFF, kappa_b=1.0, k_ade=1.0, area=4 * math.pi * r * r), device)
    en = _energy(model, sphere.vertices, device)
    assert en["bending"] == pytest.approx(8 * math.pi, rel=0.01)
    lt = math.sqrt(en["area_difference"] * 2 * model.params.area / math.pi)  # target 0: L from the energy
    assert lt == pytest.approx(8 * math.pi * r, rel=0.01)


@pytest.mark.parametrize("device", DEVICES)
def test_lim_is_zero_at_the_stress_free_shape_and_positive_away(device):
    mesh = rbc_mesh(162)
    model = _model(mesh, replace(OFF, mu=10.0, k_alpha=10.0), device)
    assert abs(_energy(model, mesh.stress_free, device)["lim"]) < 1e-6 * 10.0 * 135.0  # float32 rounding of beta
    assert np.abs(_forces(model, mesh.stress_free, device)).max() < 1e-3
    assert _energy(model, mesh.vertices, device)["lim"] > 1.0
    assert _energy(model, 1.05 * mesh.stress_free, device)["lim"] > 0.0  # pure dilation


def test_published_parameters_convert_through_the_dpd_energy_unit():
    units = DPDUnitSystem()
    rbc = RBCParameters()
    p = rbc_sim_params(rbc, units)
    e, length = units.torque_n_m, units.length_m
    assert p.kappa_b * e == pytest.approx(2.10e-19)
    assert p.mu * e / length**2 == pytest.approx(4.99e-6) and p.k_alpha == p.mu
    assert p.k_volume * e / length**3 == pytest.approx(7.23e5)
    assert p.area == pytest.approx(135.0) and p.volume == pytest.approx(94.0)  # 1 um per r_c
    assert p.gamma_c * e * units.time_s / length**2 == pytest.approx(4 * 0.42e-6 / math.sqrt(3))
    assert 40 < p.kappa_b < 60  # about 50 k_B T: this unit system's energy unit is about k_B T at 300 K
    with pytest.raises(ConfigError, match="bending_modulus_j"):
        RBCParameters(bending_modulus_j=-1.0)


def _linear_in_plane_energy(x0: np.ndarray, triangles: np.ndarray, strain: np.ndarray, k_alpha: float,
                            mu: float) -> float:
    """Continuum 2D linear elasticity of the affine strain ``strain`` (3, 3, symmetric) on every flat triangle of
    x0: E = P strain P in the triangle's plane, W = K_alpha / 2 (tr E)^2 + mu / 2 ((tr E)^2 - 4 det E), det E =
    ((tr E)^2 - tr E^2) / 2: the area modulus K_alpha and the shear modulus mu of the small-strain limit."""
    p = x0[triangles]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    area = 0.5 * np.linalg.norm(n, axis=1)
    n /= 2.0 * area[:, None]
    proj = np.eye(3)[None] - n[:, :, None] * n[:, None, :]
    e = proj @ strain @ proj
    tr = np.trace(e, axis1=1, axis2=2)
    tr2 = np.einsum("tij,tji->t", e, e)
    det = 0.5 * (tr * tr - tr2)
    return float(np.sum(area * (0.5 * k_alpha * tr * tr + 0.5 * mu * (tr * tr - 4.0 * det))))


@pytest.mark.parametrize("device", DEVICES)
def test_lim_small_strains_give_the_area_and_shear_moduli(device):
    """Affine strains of a sphere against its own stress-free state: the Lim energy's small-strain limit is 2D
    linear elasticity with area modulus K_alpha and shear modulus mu (Lim et al. 2008: alpha = lambda1 lambda2 - 1,
    beta = (lambda1 - lambda2)^2 / (2 lambda1 lambda2)); a wrong factor in either invariant or modulus fails. The
    +-eps mean cancels the cubic terms (a3, b1)."""
    v, t = geodesic_sphere(162)
    x0 = 3.0 * v
    e, d = mesh_tables(t)
    sphere = RBCMesh(x0, x0, t, e, d)
    eps = 0.01
    shear = np.diag([1.0, -1.0, 0.0]) + 0.5 * (np.eye(3, k=1) + np.eye(3, k=-1))  # shear and dilation mixed
    for strain in (np.eye(3), shear):
        for k_alpha, mu in ((10.0, 0.0), (0.0, 10.0), (10.0, 10.0)):
            model = _model(sphere, replace(OFF, k_alpha=k_alpha, mu=mu), device)
            lim = 0.5 * sum(_energy(model, x0 @ (np.eye(3) + s * eps * strain).T, device)["lim"] for s in (1, -1))
            want = _linear_in_plane_energy(x0, t, eps * strain, k_alpha, mu)
            scale = _linear_in_plane_energy(x0, t, eps * strain, 10.0, 10.0)  # pure dilation: no shear energy
            assert abs(lim - want) < 0.01 * scale, (strain.tolist(), k_alpha, mu, lim, want)
