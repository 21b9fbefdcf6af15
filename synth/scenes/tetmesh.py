"""Structured tetrahedral meshes of soft furniture parts and closed surfaces of rigid parts.

Every soft part is a structured hexahedral lattice, split into tetrahedra and mapped by a
smooth function onto its shape (box, disc, rounded blob). The lattice keeps a fixed,
documented node order, so the surface vertices of the scene mesh can be matched one to one
with the vertices of the MuJoCo flex built from the same nodes.

Shapes: M tet-mesh nodes, E tetrahedra, S surface nodes, F triangles.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from mcd.tolerances import EPS_LENGTH

__all__ = [
    "TetMesh",
    "TriSurface",
    "lattice_coords",
    "lattice_tets",
    "boundary_faces",
    "tet_volumes",
    "tet_mesh_from_lattice",
    "box_tet_mesh",
    "disc_tet_mesh",
    "blob_tet_mesh",
    "blob_radius",
    "box_surface",
    "cylinder_surface",
    "lattice_counts",
]

#: A tetrahedron whose volume is below this fraction of the mean tet volume is rejected.
_MIN_RELATIVE_VOLUME = 1e-3


@dataclass
class TetMesh:
    """A tetrahedral mesh and its boundary.

    nodes: (M, 3) float64 node positions.
    tets: (E, 4) int64, positively oriented (det[b-a, c-a, d-a] > 0).
    surface_nodes: (S,) int64, ascending ids of the nodes on the boundary; this is the fixed
        order of the soft part's vertices in the scene mesh.
    surface_faces: (F, 3) int64 boundary triangles indexing ``surface_nodes`` (0..S-1),
        counter-clockwise seen from outside.
    counts: (3,) lattice cell counts the mesh was made from.
    """

    nodes: np.ndarray
    tets: np.ndarray
    surface_nodes: np.ndarray
    surface_faces: np.ndarray
    counts: tuple[int, int, int]

    @property
    def surface_vertices(self) -> np.ndarray:
        """(S, 3) positions of the boundary nodes in ``surface_nodes`` order."""
        return self.nodes[self.surface_nodes]


@dataclass
class TriSurface:
    """A closed triangle surface. vertices: (N, 3) float64; faces: (F, 3) int64, outward."""

    vertices: np.ndarray
    faces: np.ndarray


def lattice_counts(extent, edge_length: float, minimum: int = 1) -> tuple[int, int, int]:
    """Cells per axis so that cell sizes are as close as possible to ``edge_length``.

    extent: (3,) lengths along x, y, z (m).
    """
    extent = np.asarray(extent, dtype=np.float64)
    if extent.shape != (3,) or not np.all(extent > 0):
        raise ValueError(f"extent: expected 3 positive lengths, got {extent.tolist()}")
    if not edge_length > 0:
        raise ValueError(f"edge_length: expected > 0, got {edge_length}")
    n = np.maximum(np.rint(extent / edge_length).astype(int), minimum)
    return int(n[0]), int(n[1]), int(n[2])


def _check_counts(counts) -> tuple[int, int, int]:
    c = tuple(int(x) for x in counts)
    if len(c) != 3 or min(c) < 1:
        raise ValueError(f"counts: expected 3 integers >= 1, got {counts}")
    return c


def lattice_coords(counts) -> np.ndarray:
    """(M, 3) lattice node coordinates in [0, 1]^3, M = prod(counts + 1).

    Node (i, j, k) has index (i * (ny + 1) + j) * (nz + 1) + k: z fastest, then y, then x.
    """
    nx, ny, nz = _check_counts(counts)
    i, j, k = np.meshgrid(
        np.linspace(0.0, 1.0, nx + 1), np.linspace(0.0, 1.0, ny + 1), np.linspace(0.0, 1.0, nz + 1),
        indexing="ij",
    )
    return np.stack([i, j, k], axis=-1).reshape(-1, 3)


def lattice_tets(counts) -> np.ndarray:
    """(E, 4) tetrahedra of a lattice, six per cell (Kuhn split), E = 6 * prod(counts).

    Each cell is split along its diagonal that points away from the lattice centre, so the
    split is mirror-symmetric per octant. Neighbouring cells share face diagonals (a face's
    diagonal depends only on the octant signs along the face's own two axes), so the mesh is
    conforming; and the cells at the corners of a disc- or ball-mapped lattice, whose outer
    corner angle opens up to ~180 degrees, are cut through that corner instead of across it.
    Orientation is not normalised here (see :func:`tet_mesh_from_lattice`).
    """
    nx, ny, nz = _check_counts(counts)
    ci, cj, ck = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    cells = np.stack([ci, cj, ck], axis=-1).reshape(-1, 3)
    # Octant sign of each cell centre: the diagonal runs from the corner nearest the centre.
    half = np.array([nx, ny, nz]) / 2.0
    flip = (cells + 0.5) < half
    start = cells + flip.astype(int)
    step = np.where(flip, -1, 1)
    perms = np.array([(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)])
    dims = np.array([ny + 1, nz + 1])

    def node_index(c):
        return (c[..., 0] * dims[0] + c[..., 1]) * dims[1] + c[..., 2]

    tets = np.empty((len(cells), 6, 4), dtype=np.int64)
    for p, perm in enumerate(perms):
        corner = start.copy()
        tets[:, p, 0] = node_index(corner)
        for q, axis in enumerate(perm):
            corner[:, axis] += step[:, axis]
            tets[:, p, q + 1] = node_index(corner)
    return tets.reshape(-1, 4)


def tet_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(E,) signed volumes; nodes: (M, 3), tets: (E, 4)."""
    a, b, c, d = (nodes[tets[:, q]] for q in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """(F, 3) triangles that belong to exactly one tetrahedron, oriented outward.

    tets: (E, 4) positively oriented tetrahedra.
    """
    # Faces of a positive tet (a, b, c, d) wound counter-clockwise from outside.
    local = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])
    faces = tets[:, local].reshape(-1, 3)
    key = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return faces[counts[inverse.ravel()] == 1]


def tet_mesh_from_lattice(counts, mapping: Callable[[np.ndarray], np.ndarray]) -> TetMesh:
    """Tetrahedral mesh of the lattice image under ``mapping``.

    counts: (3,) cells per axis. mapping: (M, 3) lattice coordinates in [0, 1]^3 -> (M, 3)
    positions; must be orientation-preserving (raises ValueError on inverted or flat tets).
    """
    counts = _check_counts(counts)
    lattice = lattice_coords(counts)
    nodes = np.asarray(mapping(lattice), dtype=np.float64)
    if nodes.shape != lattice.shape or not np.isfinite(nodes).all():
        raise ValueError(f"mapping: expected finite positions of shape {lattice.shape}, got {nodes.shape}")
    tets = lattice_tets(counts)
    # Orientation relative to the lattice must not change sign: a flip means a fold.
    relative = np.sign(tet_volumes(nodes, tets)) * np.sign(tet_volumes(lattice, tets))
    vol = tet_volumes(nodes, tets)
    tets[vol < 0] = tets[vol < 0][:, [0, 2, 1, 3]]
    vol = np.abs(vol)
    mean = vol.mean()
    if not (np.all(relative == relative[0]) and vol.min() > _MIN_RELATIVE_VOLUME * mean):
        raise ValueError(
            f"mapping produced inverted or degenerate tetrahedra (min volume {vol.min():.3g} m^3, "
            f"mean {mean:.3g} m^3); use more cells or a smoother shape"
        )
    faces = boundary_faces(tets)
    surface_nodes = np.unique(faces)
    remap = np.full(len(nodes), -1, dtype=np.int64)
    remap[surface_nodes] = np.arange(len(surface_nodes))
    return TetMesh(nodes, tets, surface_nodes, remap[faces], counts)


# ----------------------------------------------------------------------------- shapes
def box_tet_mesh(size, edge_length: float) -> TetMesh:
    """Box [0, size] (local frame, origin at a corner). size: (3,) lengths (m)."""
    size = np.asarray(size, dtype=np.float64)
    counts = lattice_counts(size, edge_length)
    return tet_mesh_from_lattice(counts, lambda u: u * size)


def _square_to_disc(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Elliptical grid mapping of [-1, 1]^2 onto the unit disc (smooth, area-friendly)."""
    return u * np.sqrt(1.0 - 0.5 * v**2), v * np.sqrt(1.0 - 0.5 * u**2)


def disc_tet_mesh(radius: float, thickness: float, edge_length: float) -> TetMesh:
    """Flat cylinder (a round cushion), centre of its bottom face at the origin."""
    n_side = max(4, 2 * int(np.ceil(np.pi * radius / 4.0 / edge_length)))  # a side spans a quarter circle
    counts = (n_side, n_side, lattice_counts((1.0, 1.0, thickness), edge_length)[2])

    def mapping(u):
        x, y = _square_to_disc(2.0 * u[:, 0] - 1.0, 2.0 * u[:, 1] - 1.0)
        return np.stack([radius * x, radius * y, thickness * u[:, 2]], axis=1)

    return tet_mesh_from_lattice(counts, mapping)


def _cube_to_ball(p: np.ndarray) -> np.ndarray:
    """Radial projection of the cube [-1, 1]^3 onto the unit ball: p * |p|_inf / |p|_2.

    Cube shells map to evenly spaced spheres, so no cell collapses radially (the smooth
    'spherified cube' map is singular along the cube diagonals).
    """
    r2 = np.linalg.norm(p, axis=1)
    scale = np.divide(np.abs(p).max(axis=1), r2, out=np.ones_like(r2), where=r2 > EPS_LENGTH)
    return p * scale[:, None]


def blob_radius(directions: np.ndarray, semi_axes, top_exponent: float, bottom_exponent: float) -> np.ndarray:
    """Radial function of a squashed blob: distance from its centre to its surface.

    directions: (M, 3) unit vectors. semi_axes: (a, b, c_top, c_bottom) (m). The surface is
    ((x/a)^2 + (y/b)^2)^(e/2) + |z/c|^e = 1 with (c, e) = (c_top, top_exponent) above the
    centre and (c_bottom, bottom_exponent) below; e > 2 flattens the bottom onto the floor.
    Both halves meet with a continuous tangent at z = 0.
    """
    a, b, c_top, c_bot = semi_axes
    up = directions[:, 2] >= 0
    c = np.where(up, c_top, c_bot)
    e = np.where(up, top_exponent, bottom_exponent)
    horizontal = np.sqrt((directions[:, 0] / a) ** 2 + (directions[:, 1] / b) ** 2)
    return 1.0 / (horizontal**e + np.abs(directions[:, 2] / c) ** e) ** (1.0 / e)


def blob_tet_mesh(semi_axes, top_exponent: float, bottom_exponent: float, edge_length: float) -> TetMesh:
    """Rounded, squashed blob (a beanbag), lowest point at z = 0, centred on the z axis.

    semi_axes: (a, b, c_top, c_bottom) (m), see :func:`blob_radius`.
    """
    a, b, c_top, c_bot = (float(s) for s in semi_axes)
    # A ball lattice's surface spacing is ~ (pi/2) / n per unit radius along each cube face.
    extent = np.array([a, b, 0.5 * (c_top + c_bot)]) * (np.pi / 2.0)
    counts = tuple(max(2, 2 * int(np.ceil(e / edge_length / 2.0))) for e in extent)

    def mapping(u):
        p = _cube_to_ball(2.0 * u - 1.0)
        r = np.linalg.norm(p, axis=1)
        d = p / np.maximum(r, EPS_LENGTH)[:, None]
        d[r < EPS_LENGTH] = (0.0, 0.0, 1.0)
        x = p * blob_radius(d, (a, b, c_top, c_bot), top_exponent, bottom_exponent)[:, None]
        return x - (0.0, 0.0, x[:, 2].min())

    return tet_mesh_from_lattice(counts, mapping)


# ----------------------------------------------------------------------------- rigid surfaces
def box_surface(size, edge_length: float) -> TriSurface:
    """Closed, subdivided surface of the box [-size/2, size/2]. size: (3,) lengths (m)."""
    size = np.asarray(size, dtype=np.float64)
    counts = lattice_counts(size, edge_length)
    # Only the lattice boundary is kept, so one cell layer through the thickness suffices.
    mesh = tet_mesh_from_lattice(counts, lambda u: (u - 0.5) * size)
    return TriSurface(mesh.surface_vertices, mesh.surface_faces)


def cylinder_surface(radius: float, height: float, edge_length: float) -> TriSurface:
    """Closed cylinder surface, axis z, bottom cap centre at the origin."""
    n_seg = max(8, int(np.ceil(2 * np.pi * radius / edge_length)))
    n_z = max(1, int(np.rint(height / edge_length)))
    ang = 2 * np.pi * np.arange(n_seg) / n_seg
    ring = np.stack([radius * np.cos(ang), radius * np.sin(ang)], axis=1)
    z = np.linspace(0.0, height, n_z + 1)
    side = np.concatenate([np.column_stack([ring, np.full(n_seg, zz)]) for zz in z])
    vertices = np.vstack([side, [[0, 0, 0], [0, 0, height]]])
    bottom, top = len(side), len(side) + 1
    faces = []
    for k in range(n_z):
        for s in range(n_seg):
            a, b = k * n_seg + s, k * n_seg + (s + 1) % n_seg
            faces += [[a, b, b + n_seg], [a, b + n_seg, a + n_seg]]
    last = n_z * n_seg
    for s in range(n_seg):
        faces.append([bottom, (s + 1) % n_seg, s])
        faces.append([top, last + s, last + (s + 1) % n_seg])
    return TriSurface(vertices, np.asarray(faces, dtype=np.int64))
