"""Warp kernels of the membranes' contacts: a truncated, force-capped Lennard-Jones repulsion of membrane vertices
from other cells' vertices, from the wall and from rigid bodies, on a cell list of the membrane vertices alone.

The potential of a distance d (vertex-vertex distance, or the SDF value of the wall or body at the vertex) is the
purely repulsive Weeks-Chandler-Andersen form used between cells and at walls in DPD blood models (Fedosov et al.
2011, Pan et al. 2010),

    U(d) = 4 eps [(sigma/d)^12 - (sigma/d)^6] + eps   for d_cap <= d < 2^(1/6) sigma,   0 beyond,

continued linearly below d_cap (U(d_cap) + f_cap (d_cap - d)), so that the force never exceeds f_cap and a vertex
that ends up inside a wall or another cell (d <= 0) is pushed out, not launched. Forces are gathered per vertex
(one thread writes one vertex), so the vertex-vertex and wall kernel may be split over threads; the body kernel
sums the reaction into the bodies and stays one launch.
"""

from __future__ import annotations

import warp as wp

from abf_ros.geometry.sampling import Grid, sample, stencil_axis
from abf_ros.periodic import minimum_image_wp
from sim_node.worlds.dpd.kernels import GriddedSDF, cell_coords, stencil_row, wrap_box


@wp.struct
class ContactParams:
    """The repulsion's coefficients (``contacts.contact_params``)."""

    epsilon: float
    sigma: float
    cutoff: float
    """2^(1/6) sigma: where U and its force vanish."""
    d_cap: float
    """Below it the force is f_cap (the linear continuation)."""
    u_cap: float
    """U(d_cap)."""
    f_cap: float
    """-U'(d_cap), the largest force."""


@wp.func
def wca(p: ContactParams, d: float) -> wp.vec2:
    """(U(d), -dU/dd) of the capped repulsion; (0, 0) at d >= cutoff."""
    if d >= p.cutoff:
        return wp.vec2(0.0, 0.0)
    if d < p.d_cap:
        return wp.vec2(p.u_cap + p.f_cap * (p.d_cap - d), p.f_cap)
    s2 = p.sigma * p.sigma / (d * d)
    s6 = s2 * s2 * s2
    return wp.vec2(4.0 * p.epsilon * (s6 * s6 - s6) + p.epsilon, 24.0 * p.epsilon * (2.0 * s6 * s6 - s6) / d)


@wp.func
def sample_gradient(grid: Grid, field: wp.array3d(dtype=float), x: wp.vec3) -> wp.vec3:
    """The exact gradient of the trilinear interpolant ``sampling.sample`` (inside a bounded grid's box)."""
    x0, x1, fx = stencil_axis(x[0], grid.lower[0], grid.h, grid.shape[0], grid.periodic[0])
    y0, y1, fy = stencil_axis(x[1], grid.lower[1], grid.h, grid.shape[1], grid.periodic[1])
    z0, z1, fz = stencil_axis(x[2], grid.lower[2], grid.h, grid.shape[2], grid.periodic[2])
    c000 = field[x0, y0, z0]
    c001 = field[x0, y0, z1]
    c010 = field[x0, y1, z0]
    c011 = field[x0, y1, z1]
    c100 = field[x1, y0, z0]
    c101 = field[x1, y0, z1]
    c110 = field[x1, y1, z0]
    c111 = field[x1, y1, z1]
    gx = 1.0 - fx
    gy = 1.0 - fy
    gz = 1.0 - fz
    dx = (gy * (gz * (c100 - c000) + fz * (c101 - c001)) + fy * (gz * (c110 - c010) + fz * (c111 - c011)))
    dy = (gx * (gz * (c010 - c000) + fz * (c011 - c001)) + fx * (gz * (c110 - c100) + fz * (c111 - c101)))
    dz = (gx * (gy * (c001 - c000) + fy * (c011 - c010)) + fx * (gy * (c101 - c100) + fy * (c111 - c110)))
    return wp.vec3(dx, dy, dz) / grid.h


@wp.func
def body_distance(shape: GriddedSDF, y: wp.vec3) -> wp.vec4:
    """(value, gradient) of a body's SDF at y (body frame), extended beyond its bounded grid by the distance to the
    grid's box: continuous at the box, and a lower bound there, since the solid keeps the grid's margin from it."""
    g = shape.grid
    c = y
    for a in range(3):
        c[a] = wp.clamp(y[a], g.lower[a], g.lower[a] + g.h * float(g.shape[a] - 1))
    out = y - c
    dist = wp.length(out)
    grad = sample_gradient(g, shape.values, c)
    for a in range(3):
        if out[a] != 0.0:
            grad[a] = out[a] / dist
    return wp.vec4(sample(g, shape.values, c) + dist, grad[0], grad[1], grad[2])


@wp.kernel
def gather_vertices(start: int, vertex_index: wp.array(dtype=wp.int32), x: wp.array(dtype=wp.vec3),
                    xm: wp.array(dtype=wp.vec3)):
    """The membrane vertices' positions, contiguous (what their cell list is built on)."""
    v = start + wp.tid()
    xm[v] = x[vertex_index[v]]


@wp.kernel
def eval_vertex_contacts(start: int, xs: wp.array(dtype=wp.vec4), ps: wp.array(dtype=wp.int32),
                         cell_start: wp.array(dtype=wp.int32), lower: wp.vec3, box: wp.vec3, cell: wp.vec3,
                         ncell: wp.vec3i, p: ContactParams, has_wall: int, wall: GriddedSDF,
                         vertex_index: wp.array(dtype=wp.int32), f: wp.array(dtype=wp.vec3),
                         energy: wp.array(dtype=wp.float64)):
    """Sorted slot s (xs: position and cell id, ps: the membrane vertex): the repulsion from the vertices of other
    cells within the cutoff (27 cells of the vertex grid) and from the wall (its SDF); adds the force to f at the
    vertex's particle and writes the vertex's energy (half of each pair's) to energy[vertex]."""
    s = start + wp.tid()
    xi4 = xs[s]
    xi = wp.vec3(xi4[0], xi4[1], xi4[2])
    ci = xi4[3]
    c = cell_coords(xi, lower, cell, ncell)
    fi = wp.vec3(0.0, 0.0, 0.0)
    u = wp.float32(0.0)
    cut2 = p.cutoff * p.cutoff
    for k in range(18):
        first, end, shift = stencil_row(k, c, ncell, box, cell_start, 1)
        for t in range(first, end):
            xj4 = xs[t]
            if xj4[3] != ci:
                d = xi - (wp.vec3(xj4[0], xj4[1], xj4[2]) + shift)
                r2 = wp.dot(d, d)
                if r2 < cut2:
                    r = wp.sqrt(r2)
                    w = wca(p, r)
                    u += 0.5 * w[0]
                    if r > 1.0e-9:
                        fi += w[1] / r * d
    if has_wall != 0:
        w = wca(p, -sample(wall.grid, wall.values, xi))
        if w[1] > 0.0:
            fi -= w[1] * sample_gradient(wall.grid, wall.values, xi)
            u += w[0]
    v = ps[s]
    i = vertex_index[v]
    f[i] = f[i] + fi
    energy[v] = wp.float64(u)


@wp.kernel
def eval_body_contacts(vertex_index: wp.array(dtype=wp.int32), x: wp.array(dtype=wp.vec3), p: ContactParams,
                       nbodies: int, com: wp.array(dtype=wp.vec3d), quat: wp.array(dtype=wp.quatd),
                       radius: wp.array(dtype=float), shape: GriddedSDF, box: wp.vec3, f: wp.array(dtype=wp.vec3),
                       body_force: wp.array(dtype=wp.vec3d), body_torque: wp.array(dtype=wp.vec3d),
                       energy: wp.array(dtype=wp.float64)):
    """Membrane vertex v against every rigid body (the shared body-frame SDF, ``kernels.bounce_rigid``'s
    convention): the repulsion on the vertex, its reaction as force and torque about the com on the body, the
    energy added to energy[v]. One launch: the body sums are shared."""
    v = wp.tid()
    i = vertex_index[v]
    for b in range(nbodies):
        d1 = minimum_image_wp(x[i] - wp.vec3(com[b]), box)
        if wp.length(d1) < radius[b] + p.cutoff:
            q = wp.quat(quat[b])
            y = wp.quat_rotate(wp.quat_inverse(q), d1)
            dg = body_distance(shape, y)
            w = wca(p, dg[0])
            if w[1] > 0.0:
                fv = w[1] * wp.quat_rotate(q, wp.vec3(dg[1], dg[2], dg[3]))
                f[i] = f[i] + fv
                wp.atomic_sub(body_force, b, wp.vec3d(fv))
                wp.atomic_sub(body_torque, b, wp.vec3d(wp.cross(d1, fv)))
                energy[v] = energy[v] + wp.float64(w[0])


@wp.func
def plane_side(a: wp.vec3, b: wp.vec3, c: wp.vec3, p: wp.vec3) -> float:
    """(p - a) . ((b - a) x (c - a)): > 0 on the side the outward (counter-clockwise) normal points to."""
    return wp.dot(p - a, wp.cross(b - a, c - a))


@wp.func
def barycentric(a: wp.vec3, b: wp.vec3, c: wp.vec3, p: wp.vec3) -> wp.vec3:
    """Barycentric weights of p's projection on the triangle's plane."""
    e1 = b - a
    e2 = c - a
    d = p - a
    d11 = wp.dot(e1, e1)
    d12 = wp.dot(e1, e2)
    d22 = wp.dot(e2, e2)
    den = d11 * d22 - d12 * d12
    w1 = (d22 * wp.dot(d, e1) - d12 * wp.dot(d, e2)) / den
    w2 = (d11 * wp.dot(d, e2) - d12 * wp.dot(d, e1)) / den
    return wp.vec3(1.0 - w1 - w2, w1, w2)


@wp.kernel
def eval_triangle_boxes(start: int, x: wp.array(dtype=wp.vec3), x_old: wp.array(dtype=wp.vec3),
                        vertex_index: wp.array(dtype=wp.int32), triangles: wp.array(dtype=wp.vec3i), box: wp.vec3,
                        centre: wp.array(dtype=wp.vec3), half: wp.array(dtype=wp.vec3)):
    """The box (centre, half-widths) a triangle swept this step, from its old and new vertices (one image)."""
    t = start + wp.tid()
    ids = triangles[t]
    o = x[vertex_index[ids[0]]]
    lo = o
    hi = o
    for k in range(3):
        p = o + minimum_image_wp(x[vertex_index[ids[k]]] - o, box)
        q = o + minimum_image_wp(x_old[ids[k]] - o, box)
        lo = wp.min(lo, wp.min(p, q))
        hi = wp.max(hi, wp.max(p, q))
    centre[t] = 0.5 * (lo + hi)
    half[t] = 0.5 * (hi - lo)


@wp.func
def box_cell(x: float, lower: float, cell: float) -> int:
    return int(wp.floor((x - lower) / cell))


@wp.kernel
def bin_triangles(nt: int, centre: wp.array(dtype=wp.vec3), half: wp.array(dtype=wp.vec3), margin: float,
                  lower: wp.vec3, cell: wp.vec3, ncell: wp.vec3i, span: int, cell_first: wp.array(dtype=wp.int32),
                  cursor: wp.array(dtype=wp.int32), entries: wp.array(dtype=wp.int32)):
    """One thread: every triangle into the cells (of a periodic grid) its swept box, widened by ``margin``,
    overlaps; cell c lists entries[cell_first[c] .. cell_first[c + 1]) in triangle order (a counting sort, so
    the lists are the same however the run is split). A box is taken to span at most ``span`` cells per axis
    (``entries`` holds nt span^3), which a triangle stretched to the reach the caller sized it for does not
    exceed."""
    nc = ncell[0] * ncell[1] * ncell[2]
    for c in range(nc + 1):
        cell_first[c] = 0
    for pass_ in range(2):
        for t in range(nt):
            lo = centre[t] - half[t] - wp.vec3(margin, margin, margin)
            hi = centre[t] + half[t] + wp.vec3(margin, margin, margin)
            x0 = box_cell(lo[0], lower[0], cell[0])
            y0 = box_cell(lo[1], lower[1], cell[1])
            z0 = box_cell(lo[2], lower[2], cell[2])
            nx = wp.min(box_cell(hi[0], lower[0], cell[0]) - x0 + 1, wp.min(ncell[0], span))
            ny = wp.min(box_cell(hi[1], lower[1], cell[1]) - y0 + 1, wp.min(ncell[1], span))
            nz = wp.min(box_cell(hi[2], lower[2], cell[2]) - z0 + 1, wp.min(ncell[2], span))
            for a in range(nx):
                for b in range(ny):
                    for d in range(nz):
                        cx = (x0 + a) % ncell[0]
                        cy = (y0 + b) % ncell[1]
                        cz = (z0 + d) % ncell[2]
                        if cx < 0:
                            cx += ncell[0]
                        if cy < 0:
                            cy += ncell[1]
                        if cz < 0:
                            cz += ncell[2]
                        c = (cz * ncell[1] + cy) * ncell[0] + cx
                        if pass_ == 0:
                            cell_first[c + 1] = cell_first[c + 1] + 1
                        else:
                            entries[cursor[c]] = t
                            cursor[c] = cursor[c] + 1
        if pass_ == 0:
            for c in range(nc):
                cell_first[c + 1] = cell_first[c + 1] + cell_first[c]
                cursor[c] = cell_first[c]


@wp.kernel
def bounce_membranes(start: int, x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3),
                     vt: wp.array(dtype=wp.vec3), kind: wp.array(dtype=wp.int32), bounced: wp.array(dtype=wp.int32),
                     dt: float, lower: wp.vec3, box: wp.vec3, cell: wp.vec3, ncell: wp.vec3i,
                     cell_first: wp.array(dtype=wp.int32), entries: wp.array(dtype=wp.int32),
                     x_old: wp.array(dtype=wp.vec3), vertex_index: wp.array(dtype=wp.int32),
                     triangles: wp.array(dtype=wp.vec3i), tri_centre: wp.array(dtype=wp.vec3),
                     tri_half: wp.array(dtype=wp.vec3), hit_triangle: wp.array(dtype=wp.int32),
                     hit_weights: wp.array(dtype=wp.vec3), hit_impulse: wp.array(dtype=wp.vec3)):
    """Bounce-back of a solvent particle (kinds where ``bounced`` is 1) from the membrane triangles it crossed
    this step, after the integration. Candidates: the triangles ``bin_triangles`` listed in the particle's cell
    whose swept box (``eval_triangle_boxes``) its end lies within dt |v| of (the particle's path ends within dt
    |v| of where it crossed). A triangle is crossed where the particle's side of its plane changes between the
    old triangle and start (x - dt v) and the new triangle and end; the crossing time is where that side, taken
    linear in time, vanishes, and the crossing point must lie in the triangle interpolated to that time (first
    order in the triangles' motion per step, a small fraction of their size). The earliest crossing wins: the
    particle takes twice the triangle's velocity there minus its own and moves on for the rest of the step (back
    on its side); the impulse it gave is left in hit_* for ``push_membranes`` (-1: no hit), so no two threads
    write one vertex."""
    i = start + wp.tid()
    hit_triangle[i] = -1
    if bounced[kind[i]] == 0:
        return
    x1 = x[i]
    vh = v[i]
    x0 = x1 - dt * vh
    step = dt * wp.length(vh)
    c = cell_coords(x1, lower, cell, ncell)
    ci = (c[2] * ncell[1] + c[1]) * ncell[0] + c[0]
    best = wp.float32(2.0)
    best_tri = wp.int32(-1)
    best_w = wp.vec3(0.0, 0.0, 0.0)
    best_u = wp.vec3(0.0, 0.0, 0.0)
    best_side = wp.float32(0.0)
    for e in range(cell_first[ci], cell_first[ci + 1]):
        tri = entries[e]
        off = minimum_image_wp(x1 - tri_centre[tri], box)
        hw = tri_half[tri] + wp.vec3(step, step, step)
        if wp.abs(off[0]) <= hw[0] and wp.abs(off[1]) <= hw[1] and wp.abs(off[2]) <= hw[2]:
            ids = triangles[tri]
            a0 = x1 + minimum_image_wp(x_old[ids[0]] - x1, box)
            b0 = x1 + minimum_image_wp(x_old[ids[1]] - x1, box)
            c0 = x1 + minimum_image_wp(x_old[ids[2]] - x1, box)
            a1 = x1 + minimum_image_wp(x[vertex_index[ids[0]]] - x1, box)
            b1 = x1 + minimum_image_wp(x[vertex_index[ids[1]]] - x1, box)
            c1 = x1 + minimum_image_wp(x[vertex_index[ids[2]]] - x1, box)
            s0 = plane_side(a0, b0, c0, x0)
            s1 = plane_side(a1, b1, c1, x1)
            if (s0 > 0.0 and s1 <= 0.0) or (s0 < 0.0 and s1 >= 0.0):
                tau = s0 / (s0 - s1)
                if tau < best:
                    at = a0 + tau * (a1 - a0)
                    bt = b0 + tau * (b1 - b0)
                    ct = c0 + tau * (c1 - c0)
                    w = barycentric(at, bt, ct, x0 + tau * (x1 - x0))
                    if w[0] >= 0.0 and w[1] >= 0.0 and w[2] >= 0.0:
                        best = tau
                        best_tri = tri
                        best_w = w
                        best_u = (w[0] * (a1 - a0) + w[1] * (b1 - b0) + w[2] * (c1 - c0)) / dt
                        best_side = wp.sign(s0)
    if best_tri < 0:
        return
    ids = triangles[best_tri]
    a1 = x1 + minimum_image_wp(x[vertex_index[ids[0]]] - x1, box)
    b1 = x1 + minimum_image_wp(x[vertex_index[ids[1]]] - x1, box)
    c1 = x1 + minimum_image_wp(x[vertex_index[ids[2]]] - x1, box)
    v_new = 2.0 * best_u - vh
    hit = best_w[0] * a1 + best_w[1] * b1 + best_w[2] * c1  # the crossing point on the moved triangle
    n = wp.normalize(wp.cross(b1 - a1, c1 - a1))
    xn = hit + (1.0 - best) * dt * v_new
    if plane_side(a1, b1, c1, xn) * best_side <= 0.0:  # still across: stay just on the particle's side
        xn = hit + (1.0e-3 * best_side) * n
    x[i] = wrap_box(xn, lower, box)
    v[i] = v_new
    vt[i] = v_new
    hit_triangle[i] = best_tri
    hit_weights[i] = best_w
    hit_impulse[i] = vh - v_new  # per unit particle mass


@wp.kernel
def push_membranes(hit_triangle: wp.array(dtype=wp.int32), hit_weights: wp.array(dtype=wp.vec3),
                   hit_impulse: wp.array(dtype=wp.vec3), kind: wp.array(dtype=wp.int32),
                   kind_mass: wp.array(dtype=float), triangles: wp.array(dtype=wp.vec3i),
                   vertex_index: wp.array(dtype=wp.int32), vertex_mass: float, v: wp.array(dtype=wp.vec3),
                   vt: wp.array(dtype=wp.vec3)):
    """The bounced particles' impulses to their triangles' vertices, by the crossing point's barycentric
    weights (momentum is conserved). One launch, in particle order: the vertex sums are shared."""
    i = wp.tid()
    tri = hit_triangle[i]
    if tri < 0:
        return
    dp = kind_mass[kind[i]] * hit_impulse[i] / vertex_mass
    ids = triangles[tri]
    w = hit_weights[i]
    for k in range(3):
        j = vertex_index[ids[k]]
        v[j] = v[j] + w[k] * dp
        vt[j] = vt[j] + w[k] * dp
