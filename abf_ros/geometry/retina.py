"""A seeded generator of retina-like capillary networks, the default world when no patient geometry is given.

The layout follows a retinal microcirculation seen en face: one arteriole enters (the inlet), splits over
``generations`` bifurcations into capillaries, the capillaries (with a few cross-links, anastomoses) run across
the middle of the domain and merge back through a mirrored venous tree into one venule (the outlet). Radii follow
Murray's law, r_parent^3 = r_1^3 + r_2^3, with random asymmetric splits, from the port radius down to the
capillary radius. Everything lies in a thin slab around z = domain_z / 2; capillaries undulate in z, so the
network is three-dimensional. Inlet and outlet sit on one straight line along x and are joined by a cylinder
through the periodic boundary (supplementary, "Generation of the geometry"), so the domain is fully periodic.

The default target is chosen from the solved flow (``place_target``, called by ``catalog.build_retina`` after the
Stokes solve): the middle of the vessel with the least net flux |Q| / Q_inlet, among the vessels at or beyond
``target_generation`` whose middle keeps ``target_clearance`` (the SDE's target radius) from the wall of every
vessel carrying more than ``target_max_flux`` of the inlet flux. In practice that is a cross-link (anastomosis)
joining two neighbouring capillaries near their middles, where the two sit at nearly the same pressure: almost no
net flow enters it (about 0.1% of the inlet flux in the default network, speeds ~0.02 U_in), so a passive tracer,
carried by the flow, practically never gets in (only diffusion could take it there, and the clearance keeps the
target sphere out of the perfused capillaries), while a swimmer at U = 0.2 swims in against next to no flow. The
paper's premise (tracers never reach the target, a steered swimmer nearly always does) then holds for physical
reasons instead of by the luck of a rarely chosen branch. ``meta["target_path"]`` is the centreline route from
the inlet, down the arterial tree and the capillary upstream of the cross-link, to the target; ``meta
["target_rule"]`` records the rule and every candidate's flux and clearance. ``retina_geometry`` alone (no flow)
places a provisional target in the first cross-link.

The same seed gives the same network on every machine: all randomness comes from one numpy Generator, drawn in
a fixed order.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass

import numpy as np

from abf_ros.errors import ConfigError, GeometryError, check_range
from abf_ros.geometry.ports import join_ports
from abf_ros.geometry.tubes import Tubes, periodic_grid, sdf_on_grid
from abf_ros.geometry.world import CapillaryFlow

#: Bumped whenever the generator's output for a given spec changes (it is part of the cache key).
GENERATOR_VERSION = 3


@dataclass(frozen=True)
class RetinaSpec:
    """Parameters of a procedural network; defaults give the paper's 576 x 528 x 24 domain."""

    name: str = "retina"
    """Name recorded in the world's meta."""
    domain: tuple[float, float, float] = (576.0, 528.0, 24.0)
    """Periodic box size along x, y, z, simulation length units (paper: 576 x 528 x 24)."""
    spacing: float = 1.0
    """Grid spacing of the SDF and the flow, simulation length units."""
    port_radius: float = 10.0
    """Radius of the inlet and outlet vessels (paper: 20 units across)."""
    capillary_radius: float = 3.0
    """Smallest vessel radius; Murray's law is clamped here."""
    generations: int = 5
    """Bifurcations from the inlet to the capillaries (2^generations capillaries)."""
    split_asymmetry: float = 0.15
    """Each split sends a fraction 0.5 +- U(0, split_asymmetry) of the parent's r^3 (Murray flux) to one child."""
    anastomosis_fraction: float = 0.3
    """Probability that two neighbouring capillaries are cross-linked."""
    target_generation: int = 4
    """The default target lies no shallower than this generation (capillaries and cross-links lie beyond the
    tree): among those vessels, in the one of least solved flux."""
    target_clearance: float = 5.0
    """Least distance from the target to the wall of any vessel above ``target_max_flux``: the SDE's
    target_radius (paper: 5), so the target sphere never reaches into a vessel tracers fill."""
    target_max_flux: float = 0.01
    """Vessels carrying more than this fraction of the inlet flux count as perfused for the clearance."""
    seed: int = 0
    """Seed of the one random generator that places everything."""

    def __post_init__(self) -> None:
        if len(self.domain) != 3:
            raise ConfigError("domain", self.domain, "three lengths (x, y, z)")
        object.__setattr__(self, "domain", tuple(float(d) for d in self.domain))
        check_range("spacing", self.spacing, 0.0, None, lo_open=True)
        check_range("port_radius", self.port_radius, 0.0, None, lo_open=True)
        check_range("capillary_radius", self.capillary_radius, 0.0, self.port_radius, lo_open=True)
        if not isinstance(self.generations, (int, np.integer)) or not 1 <= self.generations <= 8:
            raise ConfigError("generations", self.generations, "an integer in [1, 8]")
        if not isinstance(self.target_generation, (int, np.integer)) or \
                not 1 <= self.target_generation <= self.generations:
            raise ConfigError("target_generation", self.target_generation, f"an integer in [1, {self.generations}]")
        check_range("target_clearance", self.target_clearance, 0.0, None)
        check_range("target_max_flux", self.target_max_flux, 0.0, 1.0, lo_open=True)
        check_range("split_asymmetry", self.split_asymmetry, 0.0, 0.45)
        check_range("anastomosis_fraction", self.anastomosis_fraction, 0.0, 1.0)
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ConfigError("seed", self.seed, "an integer >= 0")
        Lx, Ly, Lz = self.domain
        if Lz < 2 * self.port_radius + 2 * self.spacing:
            raise ConfigError("domain.z", Lz, f">= 2 * port_radius + 2 * spacing = "
                              f"{2 * self.port_radius + 2 * self.spacing:g} (the inlet must fit in the slab)")
        lane = (Ly / 2 - 2 * self.port_radius) / 2 ** (self.generations - 1)
        if lane < 2 * self.capillary_radius + 2 * self.spacing:
            raise ConfigError("generations", self.generations,
                              f"fewer: {2 ** self.generations} capillaries leave {lane:.3g} units each across "
                              f"y = {Ly:g}, less than a capillary plus a gap ({2 * self.capillary_radius:g} + "
                              f"{2 * self.spacing:g})")
        if Lx < 8 * self.generations * self.capillary_radius:
            raise ConfigError("domain.x", Lx, f">= {8 * self.generations * self.capillary_radius:g} "
                              "(room for the arterial and venous trees)")

    @classmethod
    def small(cls, **overrides) -> RetinaSpec:
        """A 192 x 176 x 24 network with 8 capillaries: solves in seconds, for tests and quick runs."""
        kw = dict(name="retina-small", domain=(192.0, 176.0, 24.0), port_radius=6.0, generations=3,
                  target_generation=3)
        kw.update(overrides)
        return cls(**kw)

    def to_dict(self) -> dict:
        return asdict(self) | {"generator_version": GENERATOR_VERSION}


@dataclass(frozen=True)
class Network:
    """A generated network before sampling: its tubes and the named points of the world."""

    tubes: Tubes
    inlet: np.ndarray
    """On the inlet axis, half-way between the periodic seam and the first bifurcation."""
    outlet: np.ndarray
    """On the outlet axis, mirror image of the inlet."""
    target: np.ndarray
    """Provisional (geometry only): the middle of the first cross-link, else of the last capillary.
    ``place_target`` moves it to the vessel of least solved flux."""
    target_path: np.ndarray
    """Centreline points from the inlet to the target, shape (K, 3): a route a steered swimmer can follow."""
    vessels: tuple[Vessel, ...]
    """The arterioles, capillaries and cross-links a target may lie in (not the venous tree, which a swimmer
    reaches only through the capillaries it drains, nor the ports)."""


@dataclass(frozen=True)
class Vessel:
    """One vessel of the network with its route from the inlet: where a target may be placed."""

    name: str
    """"arteriole g<generation>.<k>", "capillary <k>" or "anastomosis <k>-<k+1>" (k counts along +y)."""
    points: np.ndarray
    """Centreline, shape (K, 3), in the direction the route enters it."""
    radius: float
    """Tube radius, simulation length units."""
    route: np.ndarray
    """Centreline points from the inlet to points[0], shape (M, 3)."""

    def middle(self) -> tuple[np.ndarray, np.ndarray, int]:
        """The centreline point half-way along (by arc length), the unit tangent there, and the index of the last
        centreline point before it."""
        seg = np.diff(self.points, axis=0)
        length = np.linalg.norm(seg, axis=1)
        s = np.concatenate([[0.0], np.cumsum(length)])
        k = int(np.clip(np.searchsorted(s, 0.5 * s[-1]) - 1, 0, len(seg) - 1))
        f = (0.5 * s[-1] - s[k]) / length[k]
        return self.points[k] + f * seg[k], seg[k] / length[k], k

    def path_to_middle(self) -> np.ndarray:
        """Centreline route from the inlet to the middle of this vessel, shape (M, 3)."""
        mid, _, k = self.middle()
        return np.concatenate([self.route, self.points[: k + 1], mid[None]])


def _bezier(p0: np.ndarray, p3: np.ndarray, bulge: float, step: float) -> np.ndarray:
    """Points along an S-curve from p0 to p3 that leaves and arrives along x, bowed sideways by ``bulge``."""
    dx = p3[0] - p0[0]
    p1 = p0 + np.array([0.5 * dx, bulge, 0.0])
    p2 = p3 - np.array([0.5 * dx, -bulge, 0.0])
    chord = np.linalg.norm(p3 - p0) + abs(bulge)
    t = np.linspace(0.0, 1.0, max(2, int(np.ceil(chord / step)) + 1))[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3


def _tree(spec: RetinaSpec, rng: np.random.Generator, x_root: float, x_leaves: float):
    """A binary tree from (x_root, y0) to 2^G leaves at x_leaves; returns edges and leaves sorted by y.

    Each edge: (generation, parent index, child index, radius, Murray flux fraction, points).
    """
    Lx, Ly, Lz = spec.domain
    G = spec.generations
    y0, z0 = Ly / 2, Lz / 2
    half = Ly / 2 - 2 * spec.port_radius
    dy = [half / 2**g for g in range(1, G + 1)]
    weights = np.array([d + 2 * spec.port_radius for d in dy])
    dx = (x_leaves - x_root) * weights / weights.sum()
    nodes = [np.array([x_root, y0, z0])]
    radius = [spec.port_radius]
    flux = [1.0]
    level = [0]
    edges = []
    for g in range(1, G + 1):
        for parent in [i for i, lv in enumerate(level) if lv == g - 1]:
            alpha = 0.5 + rng.uniform(-spec.split_asymmetry, spec.split_asymmetry)
            for side, frac in ((+1, alpha), (-1, 1.0 - alpha)):
                jitter = rng.uniform(-0.15, 0.15, size=2)
                x = nodes[parent][0] + dx[g - 1] * (1 + jitter[0])
                if g == G:
                    x = x_leaves
                y = nodes[parent][1] + side * dy[g - 1] * (1 + jitter[1])
                r = max(spec.capillary_radius, radius[parent] * frac ** (1 / 3))
                nodes.append(np.array([x, y, z0]))
                radius.append(r)
                flux.append(flux[parent] * frac)
                level.append(g)
                bulge = rng.uniform(-0.1, 0.1) * dy[g - 1]
                pts = _bezier(nodes[parent], nodes[-1], bulge, step=min(4.0, 1.5 * r))
                edges.append((g, parent, len(nodes) - 1, r, flux[-1], pts))
    leaves = sorted((i for i, lv in enumerate(level) if lv == G), key=lambda i: nodes[i][1])
    return nodes, edges, leaves, radius


def generate(spec: RetinaSpec) -> Network:
    """The tubes and named points of the network ``spec`` describes (deterministic in spec.seed)."""
    rng = np.random.default_rng(spec.seed)
    Lx, Ly, Lz = spec.domain
    y0, z0 = Ly / 2, Lz / 2
    x_root = 0.1 * Lx
    art_nodes, art_edges, art_leaves, art_r = _tree(spec, rng, x_root, 0.4 * Lx)
    ven_nodes, ven_edges, ven_leaves, ven_r = _tree(spec, rng, x_root, 0.4 * Lx)
    mirror = np.array([-1.0, 1.0, 1.0])
    offset = np.array([Lx, 0.0, 0.0])
    ven_nodes = [offset + mirror * p for p in ven_nodes]
    ven_edges = [(g, p, c, r, q, offset + mirror * pts) for g, p, c, r, q, pts in ven_edges]

    tubes = [Tubes.polyline(pts, r) for *_, r, _, pts in art_edges + ven_edges]
    # Capillaries: arterial leaf k to venous leaf k, undulating sideways and in z.
    lane = (Ly / 2 - 2 * spec.port_radius) / 2 ** (spec.generations - 1)
    z_amp = max(0.0, min(4.0, z0 - spec.capillary_radius - 2 * spec.spacing))
    capillaries = []
    for a_leaf, v_leaf in zip(art_leaves, ven_leaves, strict=True):
        p, q = art_nodes[a_leaf], ven_nodes[v_leaf]
        r = max(spec.capillary_radius, min(art_r[a_leaf], ven_r[v_leaf]))
        s = np.linspace(0.0, 1.0, max(2, int(np.ceil(np.linalg.norm(q - p) / min(3.0, r))) + 1))
        periods = rng.integers(1, 4)
        phase = rng.uniform(0, 2 * np.pi)
        pts = p + s[:, None] * (q - p)
        envelope = np.sin(np.pi * s)
        pts[:, 1] += 0.2 * lane * envelope * np.sin(2 * np.pi * periods * s + phase)
        pts[:, 2] += z_amp * envelope * np.sin(2 * np.pi * periods * s + phase + np.pi / 2)
        capillaries.append(pts)
        tubes.append(Tubes.polyline(pts, r))
    links = []
    for k in range(len(capillaries) - 1):
        if rng.uniform() < spec.anastomosis_fraction:
            i = rng.integers(len(capillaries[k]) // 3, 2 * len(capillaries[k]) // 3)
            j = min(len(capillaries[k + 1]) - 1, i + rng.integers(-3, 4))
            links.append((k, i, j))
            tubes.append(Tubes.polyline(np.stack([capillaries[k][i], capillaries[k + 1][j]]),
                                        spec.capillary_radius))
    # The join: one cylinder from the outlet's tree root to the inlet's root, through the periodic seam in x.
    all_tubes = Tubes.concatenate([join_ports(np.array([x_root, y0, z0]), np.array([Lx - x_root, y0, z0]),
                                              spec.port_radius, Lx), *tubes])

    # Every vessel a target may lie in, with its centreline route from the inlet.
    inlet = np.array([0.5 * x_root, y0, z0])
    edge_into = {c: (g, p, r, pts) for g, p, c, r, _, pts in art_edges}

    def route_to(node: int) -> np.ndarray:
        chain = []
        while node != 0:
            _, node, _, pts = edge_into[node]
            chain.append(pts)
        return np.concatenate([np.stack([inlet, art_nodes[0]]), *chain[::-1]])

    vessels = []
    count = {}
    for g, parent, _, r, _, pts in art_edges:
        count[g] = count.get(g, 0) + 1
        vessels.append(Vessel(f"arteriole g{g}.{count[g] - 1}", pts, float(r), route_to(parent)))
    cap_r = [float(max(spec.capillary_radius, min(art_r[a], ven_r[v]))) for a, v in zip(art_leaves, ven_leaves,
                                                                                        strict=True)]
    for k, (leaf, pts) in enumerate(zip(art_leaves, capillaries, strict=True)):
        vessels.append(Vessel(f"capillary {k}", pts, cap_r[k], route_to(leaf)))
    for k, i, j in links:
        start = np.concatenate([route_to(art_leaves[k]), capillaries[k][: i + 1]])
        vessels.append(Vessel(f"anastomosis {k}-{k + 1}", np.stack([capillaries[k][i], capillaries[k + 1][j]]),
                              float(spec.capillary_radius), start))
    # Provisional target, from geometry alone (place_target chooses from the solved flow): a cross-link if any.
    provisional = next((v for v in vessels if v.name.startswith("anastomosis")), vessels[-1])
    return Network(all_tubes, inlet, np.array([Lx - 0.5 * x_root, y0, z0]), provisional.middle()[0],
                   provisional.path_to_middle(), tuple(vessels))


def _generation(vessel: Vessel, spec: RetinaSpec) -> int:
    """Bifurcations between the inlet and the vessel: g for an arteriole, generations + 1 beyond the tree."""
    if vessel.name.startswith("arteriole g"):
        return int(vessel.name[len("arteriole g"):].split(".")[0])
    return spec.generations + 1


def vessel_flux(flow: CapillaryFlow, vessel: Vessel, samples: int = 12) -> float:
    """Volume flux through the cross-section at the vessel's middle, along its route direction (U_in x length^2).

    The disk normal to the centreline is sampled on a polar grid of ``samples`` rings. It is 25% wider than the
    vessel so that the grid's rounding of the wall loses no fluid; the velocity is zero outside the fluid, so
    the margin adds nothing else.
    """
    mid, t, _ = vessel.middle()
    return _disk_flux(flow, mid, t, 1.25 * vessel.radius, samples)


def _disk_flux(flow: CapillaryFlow, centre: np.ndarray, normal: np.ndarray, radius: float, samples: int) -> float:
    """Midpoint rule for the integral of u . normal over the fluid part of a disk (``samples`` rings x 4 samples
    sectors)."""
    e1 = np.cross(normal, [0.0, 0.0, 1.0] if abs(normal[2]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    rho = (np.arange(samples) + 0.5) / samples * radius
    phi = np.arange(4 * samples) * (2 * np.pi / (4 * samples))
    R, P = np.meshgrid(rho, phi, indexing="ij")
    x = centre + (R * np.cos(P))[..., None] * e1 + (R * np.sin(P))[..., None] * e2
    u = flow.velocity_at(x) @ normal
    u = np.where(flow.sdf_at(x) < 0, u, 0.0)
    return float(np.sum(u * R) * (radius / samples) * (2 * np.pi / (4 * samples)))


def place_target(flow: CapillaryFlow, spec: RetinaSpec) -> CapillaryFlow:
    """``flow`` (solved) with its default target at the middle of the vessel of least |flux| / inlet flux.

    A candidate must keep ``spec.target_clearance`` between the target and the wall of every other vessel that
    carries more than ``spec.target_max_flux`` of the inlet flux, so the target sphere never reaches into a
    vessel that tracers fill. ``meta["target_path"]`` becomes the centreline route from the inlet to it and
    ``meta["target_rule"]`` records the rule and the candidates' fluxes.
    """
    net = generate(spec)
    q_in = abs(_disk_flux(flow, flow.inlet, np.array([1.0, 0.0, 0.0]), 1.25 * spec.port_radius, 16))
    q = np.array([vessel_flux(flow, v) / q_in for v in net.vessels])

    def clearance(v: Vessel) -> float:
        """Distance from v's middle to the wall of the nearest vessel (not v) carrying more flux than allowed."""
        mid = v.middle()[0]
        d = np.inf
        for w, q_w in zip(net.vessels, q, strict=True):
            if w is not v and abs(q_w) > spec.target_max_flux:
                d = min(d, float(Tubes.polyline(w.points, w.radius).signed_distance(mid)))
        return d

    eligible = [k for k, v in enumerate(net.vessels) if _generation(v, spec) >= spec.target_generation]
    ranked = sorted(eligible, key=lambda k: abs(q[k]))
    table = []
    chosen = None
    for k in ranked:
        v = net.vessels[k]
        c = clearance(v)
        table.append({"vessel": v.name, "flux_over_inlet": float(q[k]), "clearance": c if np.isfinite(c) else None})
        if chosen is None and c >= spec.target_clearance and flow.sdf_at(v.middle()[0]) < 0:
            chosen = v
    if chosen is None:
        raise GeometryError(f"no vessel of {spec.name!r} keeps the target clearance {spec.target_clearance:g} from "
                            f"the vessels carrying more than {spec.target_max_flux:g} of the inlet flux")
    meta = dict(flow.meta)
    meta["target_path"] = chosen.path_to_middle().tolist()
    meta["target_rule"] = {"rule": "middle of the vessel of least |flux| / inlet flux whose middle keeps "
                                   "target_clearance from every vessel above target_max_flux",
                           "vessel": chosen.name, "inlet_flux": q_in, "candidates": table}
    return dataclasses.replace(flow, target=chosen.middle()[0], meta=meta)


def retina_geometry(spec: RetinaSpec | None = None, progress: bool = False) -> CapillaryFlow:
    """The network of ``spec`` sampled on its periodic grid, as a world without flow (velocity zero).

    ``abf_ros.flow.solve_world`` adds the Stokes flow, ``place_target`` then the default target (the one here is
    provisional: no flux is known yet).
    """
    spec = RetinaSpec() if spec is None else spec
    grid = periodic_grid(spec.domain, spec.spacing)
    net = generate(spec)
    sdf = sdf_on_grid(net.tubes, grid, progress=progress)
    return CapillaryFlow(
        grid=grid, sdf=sdf, velocity=np.zeros((*grid.shape, 3), dtype=np.float32), inlet=net.inlet,
        target=net.target, outlet=net.outlet,
        meta={"name": spec.name, "units": "simulation (length: 1 um by default; velocity: U_in)",
              "provenance": {"generator": "abf_ros.geometry.retina.generate", "spec": spec.to_dict(),
                             "tubes": len(net.tubes)},
              "target_path": net.target_path.tolist(), "port_radius": spec.port_radius, "flow": None},
    )
