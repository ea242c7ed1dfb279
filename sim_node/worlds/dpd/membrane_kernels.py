"""Warp kernels of triangulated membranes: geometry sums, the energies, their forces and the edges' viscosity.

Energies of a cell (Juelicher bending, Lim in-plane, penalties; ``units.RBCParameters`` says where the numbers
come from):

    U_bend  = 2 kappa_b sum_v M_v^2 / A_v,   M_v = 1/4 sum_{e at v} l_e theta_e,   A_v = 1/3 sum_{t at v} A_t
    U_ade   = k_ade pi / (2 A0) (L - L0)^2,   L = sum_e l_e theta_e   (= Delta A / D, the leaflets' area difference)
    U_lim   = sum_t A_t0 [K_alpha / 2 (alpha^2 + a3 alpha^3 + a4 alpha^4) + mu (beta + b1 alpha beta + b2 beta^2)]
    U_local = sum_t k_local (A_t - A_t0)^2 / A_t0,   U_area = k_area (A - A0)^2 / A0,   U_vol = k_vol (V - V0)^2 / V0

theta_e is the signed dihedral angle of edge e (positive where the surface is convex). Lim's invariants of a
triangle come from its metric M = [e1.e1, e1.e2; e1.e2, e2.e2] (e1, e2 the edges from its first vertex) and its
stress-free metric R: alpha = sqrt(det M / det R) - 1, beta = tr(M R^-1) / (2 (1 + alpha)) - 1, so they need no
local frame and are invariant under rigid motion.

Arrays: the sums are taken over membrane vertices v in [0, nv) (``vertex_index[v]``: the particle's slot in the
simulation's x, vt, pid, f), triangles (nt,) vec3i and dihedrals (ne,) vec4i in membrane-vertex indices,
tri_cell (nt,) / edge_cell (ne,) the cell of each, cell_ref (nc,) a vertex of each cell from which its positions
are taken by minimum image (so a cell may straddle the periodic box), ref_metric (nt,) vec3 (R11, R12, R22) and
ref_area (nt,). Sums per cell (area, volume, L) are float64, per vertex (A_v, M_v) float32. Forces are added to
f with atomics: on the CPU each kernel is one launch (``abf_ros.parallel``).
"""

from __future__ import annotations

import warp as wp

from abf_ros.periodic import minimum_image_wp
from sim_node.worlds.dpd.pair_random import pair_random, step_seed

#: Energy terms, in the order of a cell's row of ``energies``.
ENERGY_TERMS = ("bending", "area_difference", "lim", "local_area", "area", "volume")
NUM_TERMS = wp.constant(6)


@wp.struct
class MembraneParams:
    """A membrane's coefficients in DPD units (``units.MembraneSimParams``), packed for the kernels."""

    kappa_b: float
    k_ade: float
    ade_target: float
    k_alpha: float
    mu: float
    a3: float
    a4: float
    b1: float
    b2: float
    k_local: float
    k_area: float
    k_volume: float
    area0: float
    volume0: float
    gamma_c: float
    sigma_c: float


@wp.func
def rel_position(x: wp.array(dtype=wp.vec3), vertex_index: wp.array(dtype=wp.int32), v: int, origin: wp.vec3,
                 box: wp.vec3) -> wp.vec3:
    """Vertex v's position relative to ``origin`` (its cell's reference vertex), by minimum image."""
    return minimum_image_wp(x[vertex_index[v]] - origin, box)


@wp.func
def dihedral_angle(x0: wp.vec3, x1: wp.vec3, x2: wp.vec3, x3: wp.vec3) -> float:
    """Signed angle between the normals of (x0, x1, x2) and (x1, x0, x3): > 0 where the surface is convex."""
    e = x1 - x0
    na = wp.cross(e, x2 - x0)
    nb = wp.cross(x3 - x0, e)
    return wp.atan2(wp.dot(wp.cross(na, nb), wp.normalize(e)), wp.dot(na, nb))


@wp.func
def dihedral_gradient(x0: wp.vec3, x1: wp.vec3, x2: wp.vec3, x3: wp.vec3):
    """d theta / d x0..x3: the wing vertices move theta along their triangles' normals over their heights, the
    edge's two ends share these by where the wings project onto the edge (so the four sum to zero)."""
    e = x1 - x0
    l2 = wp.dot(e, e)
    le = wp.sqrt(l2)
    na = wp.cross(e, x2 - x0)
    nb = wp.cross(x3 - x0, e)
    u2 = -le / wp.dot(na, na) * na
    u3 = -le / wp.dot(nb, nb) * nb
    s2 = wp.dot(x2 - x0, e) / l2
    s3 = wp.dot(x3 - x0, e) / l2
    return (s2 - 1.0) * u2 + (s3 - 1.0) * u3, -s2 * u2 - s3 * u3, u2, u3


@wp.func
def lim_energy(p: MembraneParams, alpha: float, beta: float) -> float:
    """Lim's in-plane energy per unit stress-free area."""
    a2 = alpha * alpha
    return 0.5 * p.k_alpha * (a2 + p.a3 * a2 * alpha + p.a4 * a2 * a2) \
        + p.mu * (beta + p.b1 * alpha * beta + p.b2 * beta * beta)


@wp.func
def lim_invariants(e1: wp.vec3, e2: wp.vec3, ref: wp.vec3) -> wp.vec2:
    """(alpha, beta) of a triangle with edges e1, e2 from its first vertex and stress-free metric ref."""
    m11 = wp.dot(e1, e1)
    m12 = wp.dot(e1, e2)
    m22 = wp.dot(e2, e2)
    det_r = ref[0] * ref[2] - ref[1] * ref[1]
    j = wp.sqrt((m11 * m22 - m12 * m12) / det_r)
    t = (m11 * ref[2] - 2.0 * m12 * ref[1] + m22 * ref[0]) / det_r
    return wp.vec2(j - 1.0, t / (2.0 * j) - 1.0)


@wp.func
def lim_gradient(p: MembraneParams, e1: wp.vec3, e2: wp.vec3, ref: wp.vec3, area0: float):
    """d U_lim / d e1 and d U_lim / d e2 of one triangle, through the three metric entries."""
    m11 = wp.dot(e1, e1)
    m12 = wp.dot(e1, e2)
    m22 = wp.dot(e2, e2)
    det_m = m11 * m22 - m12 * m12
    det_r = ref[0] * ref[2] - ref[1] * ref[1]
    j = wp.sqrt(det_m / det_r)
    t = (m11 * ref[2] - 2.0 * m12 * ref[1] + m22 * ref[0]) / det_r
    alpha = j - 1.0
    beta = t / (2.0 * j) - 1.0
    a2 = alpha * alpha
    du_da = area0 * (0.5 * p.k_alpha * (2.0 * alpha + 3.0 * p.a3 * a2 + 4.0 * p.a4 * a2 * alpha) + p.mu * p.b1 * beta)
    du_db = area0 * p.mu * (1.0 + p.b1 * alpha + 2.0 * p.b2 * beta)
    # dJ/dm and dT/dm for (m11, m12, m22); beta = T / 2J - 1
    dj = wp.vec3(j * m22, -2.0 * j * m12, j * m11) / (2.0 * det_m)
    dt = wp.vec3(ref[2], -2.0 * ref[1], ref[0]) / det_r
    du_dm = du_da * dj + du_db * (dt / (2.0 * j) - t / (2.0 * j * j) * dj)
    return 2.0 * du_dm[0] * e1 + du_dm[1] * e2, 2.0 * du_dm[2] * e2 + du_dm[1] * e1


@wp.func
def area_gradient(r0: wp.vec3, r1: wp.vec3, r2: wp.vec3):
    """d A / d r0..r2 of a triangle: half the unit normal crossed with the opposite edge."""
    n = wp.normalize(wp.cross(r1 - r0, r2 - r0))
    return 0.5 * wp.cross(n, r2 - r1), 0.5 * wp.cross(n, r0 - r2), 0.5 * wp.cross(n, r1 - r0)


@wp.kernel
def eval_membrane_triangle_sums(x: wp.array(dtype=wp.vec3), vertex_index: wp.array(dtype=wp.int32),
                                triangles: wp.array(dtype=wp.vec3i), tri_cell: wp.array(dtype=wp.int32),
                                cell_ref: wp.array(dtype=wp.int32), box: wp.vec3,
                                cell_area: wp.array(dtype=wp.float64), cell_volume: wp.array(dtype=wp.float64),
                                vertex_area: wp.array(dtype=float)):
    """A (per cell), V (per cell, signed tetrahedra from the reference vertex) and A_v (per vertex)."""
    t = wp.tid()
    tri = triangles[t]
    c = tri_cell[t]
    o = x[vertex_index[cell_ref[c]]]
    r0 = rel_position(x, vertex_index, tri[0], o, box)
    r1 = rel_position(x, vertex_index, tri[1], o, box)
    r2 = rel_position(x, vertex_index, tri[2], o, box)
    a = 0.5 * wp.length(wp.cross(r1 - r0, r2 - r0))
    wp.atomic_add(cell_area, c, wp.float64(a))
    wp.atomic_add(cell_volume, c, wp.float64(wp.dot(r0, wp.cross(r1, r2)) / 6.0))
    for k in range(3):
        wp.atomic_add(vertex_area, tri[k], a / 3.0)


@wp.kernel
def eval_membrane_edge_sums(x: wp.array(dtype=wp.vec3), vertex_index: wp.array(dtype=wp.int32),
                            dihedrals: wp.array(dtype=wp.vec4i), edge_cell: wp.array(dtype=wp.int32), box: wp.vec3,
                            vertex_curvature: wp.array(dtype=float), cell_lt: wp.array(dtype=wp.float64)):
    """M_v += l_e theta_e / 4 at both ends of every edge; L += l_e theta_e per cell."""
    e = wp.tid()
    d = dihedrals[e]
    o = x[vertex_index[d[0]]]
    x1 = rel_position(x, vertex_index, d[1], o, box)
    lt = wp.length(x1) * dihedral_angle(wp.vec3(0.0, 0.0, 0.0), x1, rel_position(x, vertex_index, d[2], o, box),
                                        rel_position(x, vertex_index, d[3], o, box))
    wp.atomic_add(vertex_curvature, d[0], 0.25 * lt)
    wp.atomic_add(vertex_curvature, d[1], 0.25 * lt)
    wp.atomic_add(cell_lt, edge_cell[e], wp.float64(lt))


@wp.kernel
def eval_membrane_triangle_forces(p: MembraneParams, x: wp.array(dtype=wp.vec3),
                                  vertex_index: wp.array(dtype=wp.int32), triangles: wp.array(dtype=wp.vec3i),
                                  tri_cell: wp.array(dtype=wp.int32), cell_ref: wp.array(dtype=wp.int32),
                                  ref_metric: wp.array(dtype=wp.vec3), ref_area: wp.array(dtype=float), box: wp.vec3,
                                  cell_area: wp.array(dtype=wp.float64), cell_volume: wp.array(dtype=wp.float64),
                                  vertex_area: wp.array(dtype=float), vertex_curvature: wp.array(dtype=float),
                                  f: wp.array(dtype=wp.vec3)):
    """Forces of the terms that a triangle's area or shape carries: Lim, local and global area, volume, and the
    bending energy's dependence on A_v."""
    t = wp.tid()
    tri = triangles[t]
    c = tri_cell[t]
    o = x[vertex_index[cell_ref[c]]]
    r0 = rel_position(x, vertex_index, tri[0], o, box)
    r1 = rel_position(x, vertex_index, tri[1], o, box)
    r2 = rel_position(x, vertex_index, tri[2], o, box)
    a = 0.5 * wp.length(wp.cross(r1 - r0, r2 - r0))
    a0 = ref_area[t]
    du_da = 2.0 * p.k_area * (float(cell_area[c]) - p.area0) / p.area0 + 2.0 * p.k_local * (a - a0) / a0
    for k in range(3):
        h = vertex_curvature[tri[k]] / vertex_area[tri[k]]
        du_da -= 2.0 * p.kappa_b * h * h / 3.0
    du_dv = 2.0 * p.k_volume * (float(cell_volume[c]) - p.volume0) / p.volume0
    g0, g1, g2 = area_gradient(r0, r1, r2)
    l1, l2 = lim_gradient(p, r1 - r0, r2 - r0, ref_metric[t], a0)
    s = du_dv / 6.0
    wp.atomic_sub(f, vertex_index[tri[0]], du_da * g0 + s * wp.cross(r1, r2) - l1 - l2)
    wp.atomic_sub(f, vertex_index[tri[1]], du_da * g1 + s * wp.cross(r2, r0) + l1)
    wp.atomic_sub(f, vertex_index[tri[2]], du_da * g2 + s * wp.cross(r0, r1) + l2)


@wp.kernel
def eval_membrane_edge_forces(p: MembraneParams, x: wp.array(dtype=wp.vec3), vt: wp.array(dtype=wp.vec3),
                              pid: wp.array(dtype=wp.int32), vertex_index: wp.array(dtype=wp.int32),
                              dihedrals: wp.array(dtype=wp.vec4i), edge_cell: wp.array(dtype=wp.int32), box: wp.vec3,
                              vertex_area: wp.array(dtype=float), vertex_curvature: wp.array(dtype=float),
                              cell_lt: wp.array(dtype=wp.float64), step: wp.array(dtype=wp.int32), seed: int,
                              inv_sqrt_dt: float, f: wp.array(dtype=wp.vec3)):
    """Forces through l_e theta_e (bending's M_v, the area difference's L) and the edge's viscous pair:
    -gamma_c (v_ij . e_ij) e_ij plus sigma_c xi_ij / sqrt(dt) e_ij, sigma_c^2 = 2 gamma_c k_B T, xi pair-symmetric."""
    e = wp.tid()
    d = dihedrals[e]
    i = d[0]
    j = d[1]
    o = x[vertex_index[i]]
    x0 = wp.vec3(0.0, 0.0, 0.0)
    x1 = rel_position(x, vertex_index, j, o, box)
    x2 = rel_position(x, vertex_index, d[2], o, box)
    x3 = rel_position(x, vertex_index, d[3], o, box)
    le = wp.length(x1)
    theta = dihedral_angle(x0, x1, x2, x3)
    coef = p.kappa_b * (vertex_curvature[i] / vertex_area[i] + vertex_curvature[j] / vertex_area[j]) \
        + p.k_ade * 3.14159265358979 / p.area0 * (float(cell_lt[edge_cell[e]]) - p.ade_target)
    g0, g1, g2, g3 = dihedral_gradient(x0, x1, x2, x3)
    u = x1 / le  # d l / d x1 = u = -d l / d x0
    gi = vertex_index[i]
    gj = vertex_index[j]
    xi = pair_random(pid[gi], pid[gj], step_seed(step[0], seed))
    fv = -(p.gamma_c * wp.dot(u, vt[gi] - vt[gj]) + p.sigma_c * xi * inv_sqrt_dt) * u  # on i
    wp.atomic_sub(f, gi, coef * (le * g0 - theta * u) - fv)
    wp.atomic_sub(f, gj, coef * (le * g1 + theta * u) + fv)
    wp.atomic_sub(f, vertex_index[d[2]], coef * le * g2)
    wp.atomic_sub(f, vertex_index[d[3]], coef * le * g3)


@wp.kernel
def eval_edge_viscosity_sweep(start: int, x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3),
                              pid: wp.array(dtype=wp.int32), edges: wp.array(dtype=wp.vec2i), box: wp.vec3,
                              step: wp.array(dtype=wp.int32), seed: int, decay: float, spread: float):
    """The edges' viscous and random pair force over a step, solved exactly edge by edge (Shardlow 2003): the
    velocity difference along an edge is an Ornstein-Uhlenbeck process, w' = w decay + spread xi, decay =
    exp(-2 gamma_c h / m), spread = sqrt(2 k_B T / m (1 - decay^2)); stable at any step. Edges that share a
    vertex must not run concurrently: the edges come in colours (``edge_colours``), one launch per colour on
    CUDA; on the CPU a launch runs its threads in order, so one launch is the same sweep."""
    e = start + wp.tid()
    ij = edges[e]
    i = ij[0]
    j = ij[1]
    u = wp.normalize(minimum_image_wp(x[i] - x[j], box))
    w = wp.dot(v[i] - v[j], u)
    xi = pair_random(pid[i], pid[j], step_seed(step[0], seed))
    dv = 0.5 * (w * (decay - 1.0) + spread * xi) * u
    v[i] = v[i] + dv
    v[j] = v[j] - dv


@wp.kernel
def eval_membrane_triangle_energy(p: MembraneParams, x: wp.array(dtype=wp.vec3),
                                  vertex_index: wp.array(dtype=wp.int32), triangles: wp.array(dtype=wp.vec3i),
                                  tri_cell: wp.array(dtype=wp.int32), ref_metric: wp.array(dtype=wp.vec3),
                                  ref_area: wp.array(dtype=float), box: wp.vec3,
                                  energies: wp.array(dtype=wp.float64)):
    """U_lim and U_local of every triangle into its cell's row of ``energies`` (ncells * NUM_TERMS)."""
    t = wp.tid()
    tri = triangles[t]
    o = x[vertex_index[tri[0]]]
    e1 = rel_position(x, vertex_index, tri[1], o, box)
    e2 = rel_position(x, vertex_index, tri[2], o, box)
    a0 = ref_area[t]
    inv = lim_invariants(e1, e2, ref_metric[t])
    da = 0.5 * wp.length(wp.cross(e1, e2)) - a0
    row = tri_cell[t] * NUM_TERMS
    wp.atomic_add(energies, row + 2, wp.float64(a0 * lim_energy(p, inv[0], inv[1])))
    wp.atomic_add(energies, row + 3, wp.float64(p.k_local * da * da / a0))


@wp.kernel
def eval_membrane_vertex_energy(p: MembraneParams, vertex_cell: wp.array(dtype=wp.int32),
                                vertex_area: wp.array(dtype=float), vertex_curvature: wp.array(dtype=float),
                                energies: wp.array(dtype=wp.float64)):
    v = wp.tid()
    m = vertex_curvature[v]
    wp.atomic_add(energies, vertex_cell[v] * NUM_TERMS, wp.float64(2.0 * p.kappa_b * m * m / vertex_area[v]))


@wp.kernel
def eval_membrane_cell_energy(p: MembraneParams, cell_area: wp.array(dtype=wp.float64),
                              cell_volume: wp.array(dtype=wp.float64), cell_lt: wp.array(dtype=wp.float64),
                              energies: wp.array(dtype=wp.float64)):
    c = wp.tid()
    dl = cell_lt[c] - wp.float64(p.ade_target)
    da = cell_area[c] - wp.float64(p.area0)
    dv = cell_volume[c] - wp.float64(p.volume0)
    row = c * NUM_TERMS
    energies[row + 1] = wp.float64(p.k_ade * 3.14159265358979 / (2.0 * p.area0)) * dl * dl
    energies[row + 4] = wp.float64(p.k_area / p.area0) * da * da
    energies[row + 5] = wp.float64(p.k_volume / p.volume0) * dv * dv
