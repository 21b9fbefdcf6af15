"""Collision proxies and mass of a posed body for the physics simulation.

The proxy is a union of spheres, each tangent to the skin from inside at one body vertex
(centre = vertex - radius * normal): by default one on every vertex of the full-resolution
body (13,718, about 1.2 cm apart), or a farthest-point sample of them, or every vertex of the
body mesh after midpoint subdivisions. A radius starts from a fraction of the local body
thickness at rest and is fitted inside the body, at rest and again in every pose (where a
joint flexes, the skin folds over a sphere sized at rest), so no sphere pokes out through the
far side of a limb, past a heel or through a fold. Spheres follow the skinned surface exactly
at their vertices and, in between, leave scallops of depth ~ spacing^2 / (8 radius): closer
to the skin than per-part convex hulls, which bridge every concavity (lumbar curve, gluteal
fold, sole arch). Unlike mesh geoms, spheres can be moved and resized in place each frame
without recompiling the MuJoCo model (``synth.physics.settle.BodyHandle``).

Shapes: V body vertices, F faces, P proxy spheres, K selected vertices, Q query points.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import open3d as o3d
import torch
from scipy import sparse
from scipy.spatial import cKDTree

from mcd.body import BodyModel
from mcd.geometry import check_mesh, vertex_normals

__all__ = [
    "MassProperties",
    "SphereProxy",
    "ProxyBuilder",
    "body_mass_properties",
    "mesh_centroid",
    "skin_thickness",
    "proxy_radii",
    "fit_radii",
    "sphere_proxy",
    "farthest_point_sampling",
    "proxy_signed_distance",
    "midpoint_subdivision",
    "Subdivision",
    "proxy_mjcf",
    "ProxyMJCF",
]

#: Body density (kg/m^3): soft tissue, bone and lungs average close to water.
BODY_DENSITY = 1000.0
#: Default sphere radius limits (m) and the fraction of the local thickness a radius takes.
MAX_RADIUS = 0.05
MIN_RADIUS = 0.004
THICKNESS_FRACTION = 0.45
#: A sphere may reach past the skin by this fraction of its radius (see fit_radii).
FIT_TOLERANCE = 0.1
#: Vertices the proxy's surface has at least by default (ProxyBuilder): about 1.2 cm apart on an adult.
PROXY_MIN_VERTICES = 10_000


@dataclass
class MassProperties:
    """Rigid-body mass properties of a closed body mesh of uniform density.

    mass: kg. volume: m^3. com: (3,) centre of mass. inertia: (3, 3) about the centre of mass.
    """

    mass: float
    volume: float
    com: np.ndarray
    inertia: np.ndarray


@dataclass
class SphereProxy:
    """Union-of-spheres collision proxy of one posed body (world frame).

    centers: (P, 3) metres. radii: (P,) metres. vertex_ids: (P,) the body vertex each
    sphere touches. part_labels: (P,) index into ``mcd.body.PART_NAMES``.
    """

    centers: np.ndarray
    radii: np.ndarray
    vertex_ids: np.ndarray
    part_labels: np.ndarray


def body_mass_properties(vertices, faces, density: float = BODY_DENSITY) -> MassProperties:
    """Mass, centre of mass and inertia of a closed body mesh.

    vertices: (V, 3) metres; faces: (F, 3), outward oriented; density: kg/m^3.
    Use a rest-pose mesh: flexed joints of a posed mesh self-intersect and the divergence
    theorem then counts the overlap twice.
    """
    import trimesh

    v, f = check_mesh(vertices, faces)
    if not (np.isfinite(density) and density > 0):
        raise ValueError(f"density: expected a value > 0 (kg/m^3), got {density!r}")
    mesh = trimesh.Trimesh(v, f, process=False)
    if not mesh.is_watertight:
        raise ValueError("body mesh is not watertight; its volume (hence mass) is undefined")
    volume = float(mesh.volume)
    if volume <= 0:
        raise ValueError(f"body mesh has volume {volume:.4g} m^3; expected > 0 (inward-facing faces?)")
    mesh.density = density
    return MassProperties(mass=density * volume, volume=volume, com=np.asarray(mesh.center_mass, float),
                          inertia=np.asarray(mesh.moment_inertia, float))


def mesh_centroid(vertices, faces) -> np.ndarray:
    """(3,) centre of mass of a closed mesh (V, 3) / (F, 3) of uniform density: the volume-weighted
    centroid of the tetrahedra that its faces span with the origin (divergence theorem)."""
    v = np.asarray(vertices, dtype=np.float64)
    tri = v[np.asarray(faces)]
    vol = np.einsum("fi,fi->f", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
    if not abs(vol.sum()) > 0:
        raise ValueError("vertices, faces: expected a closed mesh with a volume, got volume 0")
    return (vol[:, None] * tri.sum(axis=1)).sum(axis=0) / (4.0 * vol.sum())


def _raycasting_scene(v: np.ndarray, f: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    return scene


def skin_thickness(vertices, faces, vertex_ids=None) -> np.ndarray:
    """(K,) distance from vertices, inward along their normals, to the opposite skin (m).

    vertices: (V, 3) of a closed mesh; faces: (F, 3); vertex_ids: (K,) which vertices
    (default all). Infinite where the inward ray escapes (not on a closed mesh).
    """
    v, f = check_mesh(vertices, faces)
    ids = np.arange(len(v)) if vertex_ids is None else np.asarray(vertex_ids)
    n = vertex_normals(v, f)[ids]
    # Start just inside so the ray does not hit the vertex's own faces.
    rays = np.concatenate([v[ids] - 1e-4 * n, -n], axis=1).astype(np.float32)
    t = _raycasting_scene(v, f).cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
    return t + 1e-4


def fit_radii(vertices, faces, vertex_ids, radii, min_radius: float = MIN_RADIUS,
              fit_tolerance: float = FIT_TOLERANCE) -> np.ndarray:
    """(K,) radii, at most ``radii``, of spheres tangent to the skin from inside at ``vertex_ids``
    that stay inside the closed mesh (V, 3) / faces (F, 3).

    A radius shrinks (by 0.8, down to ``min_radius``) while its sphere reaches the skin elsewhere
    by more than ``fit_tolerance`` of the radius (its centre is closer to the surface than
    ``(1 - fit_tolerance) * r``).
    """
    v, f = check_mesh(vertices, faces)
    ids = np.asarray(vertex_ids)
    n = vertex_normals(v, f)[ids]
    r = np.maximum(np.array(radii, dtype=np.float64), min_radius)
    scene = _raycasting_scene(v, f)
    active = np.arange(len(ids))
    for _ in range(30):
        centers = o3d.core.Tensor((v[ids[active]] - r[active, None] * n[active]).astype(np.float32))
        clearance = scene.compute_distance(centers).numpy().astype(np.float64)
        too_big = (clearance < (1.0 - fit_tolerance) * r[active]) & (r[active] > min_radius)
        if not too_big.any():
            break
        active = active[too_big]
        r[active] = np.maximum(0.8 * r[active], min_radius)
    return r


def proxy_radii(rest_vertices, faces, vertex_ids=None, max_radius: float = MAX_RADIUS,
                min_radius: float = MIN_RADIUS, fraction: float = THICKNESS_FRACTION,
                fit_tolerance: float = FIT_TOLERANCE) -> np.ndarray:
    """(K,) radii of spheres tangent to the rest-pose skin from inside at ``vertex_ids``.

    rest_vertices: (V, 3) body at rest; faces: (F, 3); vertex_ids: (K,) (default all).
    Starts from ``fraction`` of the skin thickness along the normal (clipped to
    [min_radius, max_radius]) and fits them inside the body (:func:`fit_radii`; a heel's
    normal runs along the foot, so the thickness there says nothing about the foot's height).
    """
    if not 0 < min_radius <= max_radius:
        raise ValueError(f"radii: expected 0 < min_radius <= max_radius, got {min_radius}, {max_radius}")
    if not 0 < fraction < 0.5:
        raise ValueError(f"fraction: expected a value in (0, 0.5), got {fraction}")
    v, f = check_mesh(rest_vertices, faces)
    ids = np.arange(len(v)) if vertex_ids is None else np.asarray(vertex_ids)
    r = np.clip(fraction * skin_thickness(v, f, ids), min_radius, max_radius)
    return fit_radii(v, f, ids, r, min_radius, fit_tolerance)


def farthest_point_sampling(points, n: int, start: int = 0) -> np.ndarray:
    """(n,) indices of n points (V, 3) spread evenly by greedy farthest-point sampling."""
    p = np.asarray(points, dtype=np.float64)
    if not (isinstance(n, (int, np.integer)) and 1 <= n <= len(p)):
        raise ValueError(f"n: expected an integer in [1, {len(p)}], got {n!r}")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    picked = np.asarray(cloud.farthest_point_down_sample(int(n), int(start) % len(p)).points)
    # Open3D returns the points, not their indices: the samples are exact copies.
    dist, idx = cKDTree(p).query(picked)
    if dist.max() > 0 or len(np.unique(idx)) != n:
        raise ValueError("points: farthest-point sampling needs distinct points")
    return idx.astype(np.int64)


class Subdivision(NamedTuple):
    """A subdivided mesh: operator (V', V) maps the vertices (V, 3) to the subdivided ones (the
    old vertices first, then one per edge); faces (F', 3); edges (V' - V, 2) the parents of each
    new vertex."""

    operator: sparse.csr_matrix
    faces: np.ndarray
    edges: np.ndarray


def midpoint_subdivision(faces, n_vertices: int) -> Subdivision:
    """One midpoint subdivision of a triangle mesh with ``n_vertices`` vertices and faces (F, 3):
    every edge gets a vertex at its middle and every triangle becomes four, orientation kept."""
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or (f.size and (f.min() < 0 or f.max() >= n_vertices)):
        raise ValueError(f"faces: expected (F, 3) indices into {n_vertices} vertices, got shape {f.shape}")
    edges = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    unique, inverse = np.unique(edges, axis=0, return_inverse=True)
    ab, bc, ca = (n_vertices + inverse.reshape(-1, 3)).T
    a, b, c = f.T
    new_faces = np.concatenate([np.stack(t, axis=1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    E = len(unique)
    rows = np.concatenate([np.arange(n_vertices), np.repeat(n_vertices + np.arange(E), 2)])
    cols = np.concatenate([np.arange(n_vertices), unique.ravel()])
    vals = np.concatenate([np.ones(n_vertices), np.full(2 * E, 0.5)])
    operator = sparse.csr_matrix((vals, (rows, cols)), shape=(n_vertices + E, n_vertices))
    return Subdivision(operator, new_faces, unique)


def sphere_proxy(vertices, faces, vertex_ids, radii, part_labels) -> SphereProxy:
    """Place spheres tangent to the skin from inside at ``vertex_ids``.

    vertices: (V, 3) posed body; faces: (F, 3); vertex_ids: (P,); radii: (P,);
    part_labels: (V,) of all vertices.
    """
    v, f = check_mesh(vertices, faces)
    ids = np.asarray(vertex_ids)
    radii = np.asarray(radii, dtype=np.float64)
    labels = np.asarray(part_labels)
    if radii.shape != ids.shape or labels.shape != (len(v),):
        raise ValueError(f"radii: expected shape {ids.shape}, part_labels ({len(v)},); "
                         f"got {radii.shape}, {labels.shape}")
    centers = v[ids] - radii[:, None] * vertex_normals(v, f)[ids]
    return SphereProxy(centers=centers, radii=radii, vertex_ids=ids, part_labels=labels[ids])


def proxy_signed_distance(points, proxy: SphereProxy) -> np.ndarray:
    """(Q,) signed distance of points (Q, 3) to the union of the proxy spheres (negative inside).

    Exact outside the union; inside, the depth below the surface of the deepest sphere.
    """
    q = np.asarray(points, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 3:
        raise ValueError(f"points: expected shape (Q, 3), got {q.shape}")
    tree = cKDTree(proxy.centers)
    d0, i0 = tree.query(q)
    # Any sphere beating the nearest centre's sphere lies within this reach.
    reach = d0 - proxy.radii[i0] + proxy.radii.max() + 1e-12
    best = d0 - proxy.radii[i0]
    for k, idx in enumerate(tree.query_ball_point(q, reach)):
        if idx:
            idx = np.asarray(idx)
            best[k] = np.min(np.linalg.norm(proxy.centers[idx] - q[k], axis=1) - proxy.radii[idx])
    return best


class ProxyBuilder:
    """Proxy spheres and mass of one person (fixed shape), posed frame after frame.

    model: the body model (use the full resolution: the spheres sit on its vertices and the
    mass comes from its closed mesh). shape: (S,) the person's shape parameters.
    subdivisions: midpoint subdivisions of the body mesh the spheres sit on (its posed
    vertices interpolate the body's); None: the fewest that give PROXY_MIN_VERTICES vertices
    (none for full-resolution Anny, two for the low resolution). n_spheres: proxy spheres, spread over that surface by
    farthest-point sampling from vertex ``seed``; None (or at least its vertex count): one on
    every vertex, so no sampling is involved. The radii are fixed at rest (see
    :func:`proxy_radii`).

    Why every vertex by default: with 2,000 spheres sampled from the full-resolution body
    (2.5 cm apart, scallops of a few millimetres between them), another start of the sampling
    alone moved the dented region of a stool cushion by 7.2 mm mean (sink 2.8 -> 3.6 cm) and of
    a sofa seat by 3.9 mm, more than any refinement of the flex grid
    (benchmarks/convergence_study.py, docs/ground-truth-convergence.md).
    """

    def __init__(self, model: BodyModel, shape, n_spheres: int | None = None, seed: int = 0,
                 subdivisions: int | None = None,
                 density: float = BODY_DENSITY, max_radius: float = MAX_RADIUS, min_radius: float = MIN_RADIUS,
                 fraction: float = THICKNESS_FRACTION):
        if not isinstance(model, BodyModel):
            raise TypeError(f"model: expected a mcd.body.BodyModel, got {type(model).__name__}")
        shape = torch.as_tensor(np.asarray(shape, dtype=np.float32)).reshape(1, -1)
        if shape.shape[1] != model.shape_dim:
            raise ValueError(f"shape: expected {model.shape_dim} values, got {shape.shape[1]}")
        if not (subdivisions is None or (isinstance(subdivisions, (int, np.integer)) and subdivisions >= 0)):
            raise ValueError(f"subdivisions: expected None or an integer >= 0, got {subdivisions!r}")
        self.model = model
        self.faces = model.faces.cpu().numpy()
        p = model.default_params(1)
        p.shape = shape.to(p.shape.dtype)
        with torch.no_grad():
            rest = model(p).vertices[0].double().numpy()
        self.mass_properties = body_mass_properties(rest, self.faces, density)
        self.n_body_vertices = len(rest)
        #: The surface the spheres sit on: (V', V) interpolation of the body's vertices (None: the
        #: body itself), its faces (F', 3) and part labels (V',) (a midpoint takes its first parent's).
        self.surface_operator = None
        self.surface_faces = self.faces
        labels = model.part_labels.cpu().numpy()
        self.subdivisions = 0
        while (len(labels) < PROXY_MIN_VERTICES) if subdivisions is None else (self.subdivisions < subdivisions):
            self.subdivisions += 1
            sub = midpoint_subdivision(self.surface_faces, len(labels))
            self.surface_operator = sub.operator if self.surface_operator is None else sub.operator @ self.surface_operator
            self.surface_faces = sub.faces
            labels = np.concatenate([labels, labels[sub.edges[:, 0]]])
        self.part_labels = labels
        surface = self._surface(rest)
        n = len(surface) if n_spheres is None else min(int(n_spheres), len(surface))
        self.vertex_ids = np.arange(n) if n == len(surface) else farthest_point_sampling(surface, n, start=seed)
        self.radii = proxy_radii(surface, self.surface_faces, self.vertex_ids, max_radius, min_radius, fraction)
        self.min_radius = min_radius

    def _surface(self, vertices: np.ndarray) -> np.ndarray:
        return vertices if self.surface_operator is None else self.surface_operator @ vertices

    @property
    def mass(self) -> float:
        return self.mass_properties.mass

    @property
    def body_vertex_ids(self) -> np.ndarray:
        """The spheres' vertices that are body vertices (not midpoints of a subdivision)."""
        return self.vertex_ids[self.vertex_ids < self.n_body_vertices]

    def proxy(self, vertices) -> SphereProxy:
        """The proxy of one posed body, vertices (V, 3) of ``model``.

        The rest radii are refitted inside the posed skin: where a joint flexes (hip, knee) the
        skin folds, and a sphere sized at rest there would reach centimetres past it (up to
        5.7 cm in a seated adult), holding the body above what it sits on, the more so the
        denser the spheres.
        """
        surface = self._surface(np.asarray(vertices, dtype=np.float64))
        radii = fit_radii(surface, self.surface_faces, self.vertex_ids, self.radii, self.min_radius)
        return sphere_proxy(surface, self.surface_faces, self.vertex_ids, radii, self.part_labels)


@dataclass
class ProxyMJCF:
    """MJCF of the body: ``body_xml`` goes into <worldbody>; ``geom_names`` (P,) the spheres
    in proxy order; ``joint_name`` the vertical slide joint; ``body_name``."""

    body_xml: str
    body_name: str
    joint_name: str
    geom_names: list[str]


def proxy_mjcf(proxy: SphereProxy, mass_properties: MassProperties, damping: float, contype: int,
               conaffinity: int, name: str = "mcd_body", friction: float = 1.0) -> ProxyMJCF:
    """A rigid body at the world origin with one vertical slide joint and the proxy spheres.

    The sphere positions are relative to the world origin (so the body frame is the world
    frame when the joint is at 0); the simulation moves them in place per frame. Only the
    mass matters to a body that can only slide vertically; the inertia is the body's own.
    damping: the slide joint's viscous damping (N s/m); it changes how fast the body
    settles, not where (at rest the damping force vanishes). contype, conaffinity: the
    scene's collision bits for body geoms (``synth.physics.mjcf.BODY_CONTYPE`` ...).
    """
    if not (np.isfinite(damping) and damping >= 0):
        raise ValueError(f"damping: expected a value >= 0 (N s/m), got {damping!r}")
    m = mass_properties
    inertia = np.linalg.eigvalsh(m.inertia)
    diag = " ".join(f"{x:.6g}" for x in inertia)
    lines = [f'<body name="{name}" pos="0 0 0">',
             f'  <inertial pos="0 0 0" mass="{m.mass:.6g}" diaginertia="{diag}"/>',
             f'  <joint name="{name}_z" type="slide" axis="0 0 1" damping="{damping:.6g}" limited="false"/>']
    names = []
    for i, (c, r) in enumerate(zip(proxy.centers, proxy.radii)):
        names.append(f"{name}_s{i}")
        lines.append(f'  <geom name="{names[-1]}" type="sphere" size="{r:.6g}" pos="{c[0]:.6g} {c[1]:.6g} {c[2]:.6g}" '
                     f'density="0" friction="{friction:.4g} 0.005 0.0001" contype="{contype}" '
                     f'conaffinity="{conaffinity}" group="3"/>')
    lines.append("</body>")
    return ProxyMJCF(body_xml="\n".join(lines), body_name=name, joint_name=f"{name}_z", geom_names=names)
