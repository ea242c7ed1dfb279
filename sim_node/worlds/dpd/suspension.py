"""Red blood cell suspensions at a requested hematocrit, without overlaps, in a periodic box or in any wall SDF
(a tube, a capillary network).

    susp = build_suspension(mesh, domain, 0.25, rng, wall=wall, gap=contacts_cutoff)
    cells = Membranes("rbc", mesh, params, susp.centers, susp.quats)
    print(susp.describe())

The number of cells is the hematocrit times the lumen volume (the box, or where the wall's SDF is negative) over
the volume of one cell's mesh, rounded; the measured hematocrit is that number of mesh volumes over the lumen.
Cells are placed at ``start_scale`` of their size at random points and orientations (random sequential
addition of their bounding spheres, which at half size fill an eighth of what they will), then grown to full
size in small steps as rigid bodies; after each step, vertices of different cells closer than ``gap`` and
vertices closer than ``gap`` to the wall push their cells apart (a translation and a small rotation per cell,
the usual overlap-removal relaxation of packing algorithms), until none is. Growing in steps smaller than the
gap keeps the surfaces from passing through each other between checks, and a final winding-number test
confirms that no vertex is inside another cell. The cells are then exact copies of the mesh, so the membranes
start at their resting shape. Where the cells do not fit (a hematocrit too high for the lumen, vessels too narrow
for a cell), ``ConfigError`` says so.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from abf_ros.errors import ConfigError, check_range
from abf_ros.frames import matrix_from_quaternion
from sim_node.worlds.dpd.parts import Domain, SDFWall
from sim_node.worlds.dpd.rbc_mesh import RBCMesh, winding_numbers

#: Placement tries per cell at the start size before the hematocrit is declared out of reach.
PLACEMENT_TRIES = 2000
#: Contacts are pushed to this multiple of the gap, so that they clear it rather than creep towards it.
OVERSHOOT = 1.05
#: Relaxation sweeps per growth step before the hematocrit is declared out of reach.
RELAX_SWEEPS = 300


@dataclass(frozen=True)
class Suspension:
    """Cells as centres (n, 3) and orientations (n, 4, xyzw) of ``mesh`` (centred on its vertex mean, as
    ``membrane.Membranes`` places it), and the hematocrit they make."""

    centers: np.ndarray
    quats: np.ndarray
    target: float
    """The hematocrit asked for."""
    hematocrit: float
    """Measured: cells x the mesh's volume / lumen volume."""
    lumen_volume: float
    cell_volume: float

    @property
    def count(self) -> int:
        return len(self.centers)

    def describe(self) -> str:
        return (f"{self.count} red cells of volume {self.cell_volume:.4g} in a lumen of {self.lumen_volume:.5g}: "
                f"hematocrit {self.hematocrit:.4f} (asked for {self.target:.4f})")


def random_quaternions(n: int, rng: np.random.Generator) -> np.ndarray:
    """Uniform random rotations (Shoemake 1992), xyzw."""
    u1, u2, u3 = rng.random((3, n))
    a, b = np.sqrt(1.0 - u1), np.sqrt(u1)
    return np.column_stack([a * np.sin(2 * np.pi * u2), a * np.cos(2 * np.pi * u2), b * np.sin(2 * np.pi * u3),
                            b * np.cos(2 * np.pi * u3)])


def _rotate_quaternion(q: np.ndarray, w: np.ndarray) -> np.ndarray:
    """q turned by the rotation vectors w (n, 3) (applied after q), normalised."""
    angle = np.linalg.norm(w, axis=1)
    axis = w / np.maximum(angle, 1e-30)[:, None]
    s = np.sin(0.5 * angle)[:, None]
    r = np.column_stack([axis * s, np.cos(0.5 * angle)])
    x1, y1, z1, w1 = r.T
    x2, y2, z2, w2 = q.T
    out = np.column_stack([w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2, w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                           w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2, w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2])
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def lumen_volume(domain: Domain, wall: SDFWall | None) -> float:
    """The box's volume, or the part of it where the wall's SDF is negative (its grid samples' share)."""
    if wall is None:
        return domain.volume
    return domain.volume * float(np.count_nonzero(wall.sdf < 0)) / wall.sdf.size


class _Packing:
    """Rigid copies of one mesh at a common scale: vertex positions, contacts, overlap-removal moves."""

    def __init__(self, mesh: RBCMesh, domain: Domain, wall: SDFWall | None, gap: float,
                 keep_out: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        self.local = mesh.vertices - mesh.vertices.mean(axis=0)
        self.triangles = mesh.triangles
        self.radius = float(np.linalg.norm(self.local, axis=1).max())
        self.lower = np.asarray(domain.lower)
        self.box = np.asarray(domain.box)
        self.wall = wall
        self.keep_out = keep_out
        self.gap = gap
        self.h = 0.5 * wall.grid.spacing if wall is not None else 0.25  # the clearance's difference step

    def clearance(self, x: np.ndarray) -> np.ndarray | None:
        """Distance from points (m, 3) to the nearest solid (the wall, the keep_out bodies); None without any."""
        parts = ([] if self.wall is None else [-self.wall.sdf_at(x)]) + \
            ([] if self.keep_out is None else [self.keep_out(x)])
        return np.minimum.reduce(parts) if parts else None

    def vertices(self, centers: np.ndarray, quats: np.ndarray, scale: float) -> np.ndarray:
        """(n, nv, 3) unwrapped vertex positions."""
        rot = np.stack([matrix_from_quaternion(q) for q in quats])
        return centers[:, None] + scale * np.einsum("vj,nij->nvi", self.local, rot)

    def _wrap(self, x: np.ndarray) -> np.ndarray:
        y = np.mod(x - self.lower, self.box)
        return np.where(y >= self.box, 0.0, y)

    def _clearance_gradient(self, x: np.ndarray) -> np.ndarray:
        e = self.h
        return np.stack([(self.clearance(x + e * d) - self.clearance(x - e * d)) / (2 * e) for d in np.eye(3)],
                        axis=-1)

    def pushes(self, centers: np.ndarray, quats: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray, int]:
        """Per cell, the translation and rotation vector that clear its contacts (vertex pairs of different cells
        closer than gap, vertices closer than gap to a solid), and the number of contacts."""
        n = len(centers)
        x = self.vertices(centers, quats, scale)
        nv = x.shape[1]
        flat = x.reshape(-1, 3)
        owner = np.repeat(np.arange(n), nv)
        arm = (x - centers[:, None]).reshape(-1, 3)
        push = np.zeros_like(flat)
        hits = np.zeros(len(flat))
        tree = cKDTree(self._wrap(flat), boxsize=self.box)
        pairs = tree.query_pairs(self.gap, output_type="ndarray")
        pairs = pairs[owner[pairs[:, 0]] != owner[pairs[:, 1]]]
        if len(pairs):
            d = flat[pairs[:, 0]] - flat[pairs[:, 1]]
            d -= self.box * np.round(d / self.box)
            r = np.linalg.norm(d, axis=1)
            p = (0.5 * (OVERSHOOT * self.gap - r) / np.maximum(r, 1e-9))[:, None] * d
            np.add.at(push, pairs[:, 0], p)
            np.add.at(push, pairs[:, 1], -p)
            np.add.at(hits, pairs.ravel(), 1.0)
        contacts = len(pairs)
        s = self.clearance(flat)
        if s is not None:
            near = np.flatnonzero(s < self.gap)
            if len(near):
                g = self._clearance_gradient(flat[near])
                g /= np.maximum(np.linalg.norm(g, axis=1), 1e-9)[:, None]
                push[near] += (OVERSHOOT * self.gap - s[near])[:, None] * g
                hits[near] += 1.0
                contacts += len(near)
        shift = np.zeros((n, 3))
        turn = np.zeros((n, 3))
        count = np.bincount(owner, weights=hits, minlength=n)
        for a in range(3):
            shift[:, a] = np.bincount(owner, weights=push[:, a], minlength=n)
        shift /= np.maximum(count, 1.0)[:, None]
        tq = np.cross(arm, push)
        moment = np.bincount(owner, weights=hits * np.einsum("ij,ij->i", arm, arm), minlength=n)
        for a in range(3):
            turn[:, a] = np.bincount(owner, weights=tq[:, a], minlength=n)
        turn /= np.maximum(moment, 1e-9)[:, None]
        return shift, turn, contacts

    def inside_pairs(self, centers: np.ndarray, quats: np.ndarray) -> int:
        """Vertices inside another cell (winding number > 1/2), over cell pairs whose spheres overlap."""
        x = self.vertices(centers, quats, 1.0)
        bad = 0
        for i in range(len(centers)):
            d = centers - centers[i]
            d -= self.box * np.round(d / self.box)
            for j in np.flatnonzero(np.linalg.norm(d, axis=1) < 2 * self.radius):
                if j != i:  # cell j's vertices, brought to the image next to cell i
                    shift = d[j] - (centers[j] - centers[i])
                    bad += int(np.sum(winding_numbers(x[j] + shift, x[i], self.triangles) > 0.5))
        return bad


def build_suspension(mesh: RBCMesh, domain: Domain, hematocrit: float, rng: np.random.Generator,
                     wall: SDFWall | None = None, gap: float = 0.5, start_scale: float = 0.5,
                     growth_step: float | None = None,
                     keep_out: Callable[[np.ndarray], np.ndarray] | None = None) -> Suspension:
    """Cells of ``mesh`` (DPD lengths) at ``hematocrit`` in ``domain`` (inside ``wall``'s lumen if given), at
    least ``gap`` apart and from the solids (vertex to vertex, vertex to wall and to ``keep_out``: the distance
    of points (m, 3) from other bodies, such as the ABF, positive outside); growth in scale steps of
    ``growth_step`` (default: a third of the gap over the cell's radius). ConfigError where they cannot be put.
    The lumen is the wall's alone (the ABF's volume counts as lumen: its share of a box is small)."""
    check_range("hematocrit", hematocrit, 0.0, 0.7, lo_open=True)
    check_range("gap", gap, 0.0, None, lo_open=True)
    check_range("start_scale", start_scale, 0.05, 1.0)
    pack = _Packing(mesh, domain, wall, gap, keep_out)
    lumen = lumen_volume(domain, wall)
    v_cell = mesh.volume
    n = int(round(hematocrit * lumen / v_cell))
    if n < 1:
        raise ConfigError("hematocrit", hematocrit, f">= {0.5 * v_cell / lumen:.3g}: one cell of volume "
                          f"{v_cell:.3g} in a lumen of {lumen:.4g}")
    step = growth_step or gap / (3.0 * pack.radius)
    centers, quats = _place(pack, n, start_scale, rng, hematocrit)
    scale = start_scale
    while True:
        for _ in range(RELAX_SWEEPS):
            shift, turn, contacts = pack.pushes(centers, quats, scale)
            if contacts == 0:
                break
            centers = centers + shift
            quats = _rotate_quaternion(quats, turn)
        else:
            raise ConfigError("hematocrit", hematocrit, f"one whose {n} cells fit this lumen of {lumen:.4g} "
                              f"(overlaps remained at {scale:.2f} of their size)")
        if scale >= 1.0:
            break
        scale = min(1.0, scale + step)
    if pack.inside_pairs(centers, quats):
        raise ConfigError("hematocrit", hematocrit, "one whose cells can be grown without passing through each "
                          "other (try a smaller growth_step)")
    centers = np.asarray(domain.lower) + np.mod(centers - np.asarray(domain.lower), np.asarray(domain.box))
    return Suspension(centers, quats, float(hematocrit), n * v_cell / lumen, lumen, v_cell)


def _place(pack: _Packing, n: int, scale: float, rng: np.random.Generator, hematocrit: float
           ) -> tuple[np.ndarray, np.ndarray]:
    """Random sequential addition of n bounding spheres of radius scale * R + gap/2 in the lumen."""
    r = scale * pack.radius + 0.5 * pack.gap
    centers: list[np.ndarray] = []
    for _ in range(n):
        for _try in range(PLACEMENT_TRIES):
            c = pack.lower + rng.random(3) * pack.box
            clear = pack.clearance(c[None])
            if clear is not None and clear[0] < r + 0.5 * pack.gap:
                continue
            if centers:
                d = np.asarray(centers) - c
                d -= pack.box * np.round(d / pack.box)
                if np.min(np.einsum("ij,ij->i", d, d)) < (2 * r) ** 2:
                    continue
            centers.append(c)
            break
        else:
            raise ConfigError("hematocrit", hematocrit, f"one whose {n} cells can be placed at {scale:.2f} of "
                              f"their size in this lumen (placed {len(centers)})")
    return np.asarray(centers), random_quaternions(n, rng)

