"""Turn a :class:`~synth.scenes.recipes.SceneRecipe` into the rest scene mesh and its parts.

The scene mesh concatenates closed surfaces, one per part (a part is one rigid box or
cylinder, or one soft cushion / mattress / beanbag). The vertices of a soft part are the
boundary nodes of its tetrahedral mesh in ascending node order; the MuJoCo flex built from
the same nodes (``synth.physics.mjcf``) has flex vertex i == node i, so the deformed scene
is read back one to one (``synth.physics.mjcf.soft_surface_positions``).

Shapes: N scene vertices, F faces, M tet nodes, E tets, S surface nodes of a soft part.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from mcd.geometry.mesh import face_normals
from mcd.io.structures import SceneMesh
from synth.scenes.recipes import (
    Beanbag, Bed, Occluder, Room, SceneRecipe, Slab, SoftMaterial, Sofa, Stool,
)
from synth.scenes.tetmesh import (
    TetMesh, TriSurface, blob_tet_mesh, box_surface, box_tet_mesh, cylinder_surface, disc_tet_mesh, tet_volumes,
)

__all__ = ["Pose", "SoftPart", "RigidPart", "SupportSurface", "SceneBuild", "build_scene"]

#: Soft-part edge lengths outside this range are refused (m): coarser is useless for ARAP and
#: raycasting, finer makes the flexes too large to simulate.
EDGE_LENGTH_RANGE = (0.01, 0.1)


@dataclass(frozen=True)
class Pose:
    """Rigid transform local -> world: x_world = rotation @ x_local + translation."""

    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)

    @staticmethod
    def from_yaw(yaw: float, translation) -> "Pose":
        c, s = np.cos(yaw), np.sin(yaw)
        return Pose(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.asarray(translation, float))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) local points -> (..., 3) world points."""
        return points @ self.rotation.T + self.translation

    def compose(self, inner: "Pose") -> "Pose":
        """self o inner (inner applied first)."""
        return Pose(self.rotation @ inner.rotation, self.apply(inner.translation))

    @property
    def quat(self) -> np.ndarray:
        """(4,) unit quaternion (w, x, y, z) of ``rotation`` (MuJoCo's convention)."""
        return Rotation.from_matrix(self.rotation).as_quat(scalar_first=True)


@dataclass
class SoftPart:
    """A deformable part, simulated as one MuJoCo flex named ``name``.

    label: semantic class (e.g. "sofa_seat"). part_id: instance id in the scene mesh.
    tet: tetrahedral mesh in the part's local frame (lattice axes = local axes).
    pose: local -> world. material: elasticity parameters.
    vertex_index: (S,) scene-mesh vertex ids; scene vertex ``vertex_index[k]`` is flex vertex
        (= tet node) ``tet.surface_nodes[k]``.
    pinned_faces: faces of the part's local bounding box held fixed to the frame or floor,
        among "-x", "+x", "-y", "+y", "-z", "+z"; interpolated flexes pin their background-grid
        nodes on these faces. pinned_nodes: (P,) tet nodes held fixed by a "full"-dof flex
        (the nodes on ``pinned_faces`` for boxes; for the beanbag, the nodes near the floor).
    """

    name: str
    label: str
    part_id: int
    tet: TetMesh
    pose: Pose
    material: SoftMaterial
    vertex_index: np.ndarray
    pinned_faces: tuple[str, ...]
    pinned_nodes: np.ndarray

    @property
    def nodes_world(self) -> np.ndarray:
        """(M, 3) tet nodes in world coordinates."""
        return self.pose.apply(self.tet.nodes)

    @property
    def mass(self) -> float:
        """Total mass (kg) from the tet volume and the material density."""
        return float(self.material.density * tet_volumes(self.tet.nodes, self.tet.tets).sum())


@dataclass
class RigidPart:
    """A static rigid part: one convex closed surface.

    shape: "box" (size = full lengths along its local axes) or "cylinder" (size = radius,
    radius, height; local origin at the bottom cap centre). pose: local -> world with the
    box centred on its local origin. vertex_index: (n,) scene-mesh vertex ids.
    """

    name: str
    label: str
    part_id: int
    shape: str
    size: np.ndarray
    pose: Pose
    vertex_index: np.ndarray


@dataclass
class SupportSurface:
    """Where a body can be placed: the rest top surface of a soft part (world frame).

    name: "seat" (all seat cushions together), "seat_<i>" (one cushion), "backrest", "lying".
    parts: soft-part names it lies on. centre: (3,) on the rest surface. normal: (3,) unit,
    pointing away from the furniture (up for seats and lying surfaces, +facing for a
    backrest). facing: (3,) horizontal unit vector a seated person looks along; for "lying"
    the head-to-feet direction. lateral: (3,) unit, normal x facing (a seated person's
    left). half_extent: (2,) half sizes along (lateral, facing) for seats and lying,
    (lateral, up) for a backrest. height: z of ``centre``. vertex_index: (K,) scene vertices
    of that rest surface.
    """

    name: str
    parts: tuple[str, ...]
    centre: np.ndarray
    normal: np.ndarray
    facing: np.ndarray
    lateral: np.ndarray
    half_extent: np.ndarray
    vertex_index: np.ndarray

    @property
    def height(self) -> float:
        return float(self.centre[2])

    @property
    def corners(self) -> np.ndarray:
        """(4, 3) corners of the surface rectangle."""
        second = self.facing if abs(self.normal[2]) > 0.5 else np.array([0.0, 0.0, 1.0])
        a, b = self.half_extent
        return np.array([self.centre + sa * a * self.lateral + sb * b * second
                         for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))])


@dataclass
class SceneBuild:
    """Everything built from a recipe.

    mesh: the rest scene mesh (world frame, closed surfaces, labels, deformable flags).
    soft_parts / rigid_parts: the parts, in scene-mesh order of their vertices.
    supports: named placement surfaces, see :class:`SupportSurface`.
    furniture_pose: furniture local -> world. edge_length: soft-part target edge (m).
    free_floor: (2, 2) [[x_lo, y_lo], [x_hi, y_hi]], the floor rectangle inside the walls.
    """

    recipe: SceneRecipe
    mesh: SceneMesh
    soft_parts: list[SoftPart]
    rigid_parts: list[RigidPart]
    supports: dict[str, SupportSurface]
    furniture_pose: Pose
    edge_length: float
    free_floor: np.ndarray

    def soft_part(self, name: str) -> SoftPart:
        for p in self.soft_parts:
            if p.name == name:
                return p
        raise KeyError(f"no soft part {name!r}; have {[p.name for p in self.soft_parts]}")

    @property
    def furniture_type(self) -> str:
        return self.recipe.furniture_type


# ----------------------------------------------------------------------------- assembly
_FACE_AXES = {"-x": (0, 0), "+x": (0, 1), "-y": (1, 0), "+y": (1, 1), "-z": (2, 0), "+z": (2, 1)}


def _lattice_face_nodes(tet: TetMesh, faces: tuple[str, ...]) -> np.ndarray:
    """Node ids on the given lattice faces (node order: z fastest, then y, then x)."""
    n = np.array(tet.counts) + 1
    ijk = np.stack(np.unravel_index(np.arange(len(tet.nodes)), tuple(n)), axis=1)
    mask = np.zeros(len(tet.nodes), bool)
    for f in faces:
        axis, side = _FACE_AXES[f]
        mask |= ijk[:, axis] == (n[axis] - 1 if side else 0)
    return np.flatnonzero(mask)


class _Assembler:
    """Collects part surfaces into one scene mesh."""

    def __init__(self):
        self.vertices, self.faces, self.labels, self.deformable, self.part_ids = [], [], [], [], []
        self.label_names: list[str] = []
        self.n = 0
        self.soft: list[SoftPart] = []
        self.rigid: list[RigidPart] = []

    def _add(self, vertices: np.ndarray, faces: np.ndarray, label: str, deformable: bool) -> tuple[int, np.ndarray]:
        if label not in self.label_names:
            self.label_names.append(label)
        part_id = len(self.soft) + len(self.rigid)
        index = np.arange(self.n, self.n + len(vertices))
        self.vertices.append(vertices)
        self.faces.append(faces + self.n)
        self.labels.append(np.full(len(vertices), self.label_names.index(label), np.int32))
        self.deformable.append(np.full(len(vertices), deformable))
        self.part_ids.append(np.full(len(vertices), part_id, np.int32))
        self.n += len(vertices)
        return part_id, index

    def soft_part(self, name: str, label: str, tet: TetMesh, pose: Pose, material: SoftMaterial,
                  pinned_faces: tuple[str, ...] = ("-z",), pinned_nodes: np.ndarray | None = None) -> SoftPart:
        part_id, index = self._add(pose.apply(tet.surface_vertices), tet.surface_faces, label, True)
        if pinned_nodes is None:
            pinned_nodes = _lattice_face_nodes(tet, pinned_faces)
        part = SoftPart(name, label, part_id, tet, pose, material, index, pinned_faces, pinned_nodes)
        self.soft.append(part)
        return part

    def box(self, name: str, label: str, lo, hi, frame: Pose, edge_length: float) -> RigidPart:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        size = hi - lo
        pose = frame.compose(Pose(np.eye(3), (lo + hi) / 2))
        surf = box_surface(size, edge_length)
        part_id, index = self._add(pose.apply(surf.vertices), surf.faces, label, False)
        part = RigidPart(name, label, part_id, "box", size, pose, index)
        self.rigid.append(part)
        return part

    def cylinder(self, name: str, label: str, radius: float, z0: float, z1: float, xy, frame: Pose,
                 edge_length: float) -> RigidPart:
        pose = frame.compose(Pose(np.eye(3), np.array([xy[0], xy[1], z0])))
        surf: TriSurface = cylinder_surface(radius, z1 - z0, edge_length)
        part_id, index = self._add(pose.apply(surf.vertices), surf.faces, label, False)
        part = RigidPart(name, label, part_id, "cylinder", np.array([radius, radius, z1 - z0]), pose, index)
        self.rigid.append(part)
        return part

    def mesh(self) -> SceneMesh:
        return SceneMesh(
            vertices=np.concatenate(self.vertices).astype(np.float64),
            faces=np.concatenate(self.faces).astype(np.int64),
            labels=np.concatenate(self.labels),
            label_names=list(self.label_names),
            deformable=np.concatenate(self.deformable),
            part_ids=np.concatenate(self.part_ids),
        )


def _top_surface(part: SoftPart, min_normal_z: float = 0.9) -> np.ndarray:
    """Scene vertex ids of a soft part's upward-facing rest surface (top face or dome)."""
    tet = part.tet
    v = tet.surface_vertices
    f = tet.surface_faces
    world_nz = face_normals(v, f) @ part.pose.rotation[2]
    up = np.unique(f[world_nz > min_normal_z])
    return part.vertex_index[up]


def _support(name: str, parts: list[SoftPart], vertex_index: np.ndarray, mesh_vertices: np.ndarray,
             normal, facing, half_extent, centre=None) -> SupportSurface:
    pts = mesh_vertices[vertex_index]
    if centre is None:
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2]]) if abs(normal[2]) > 0.5 \
            else pts.mean(axis=0)
    normal, facing = np.asarray(normal, float), np.asarray(facing, float)
    return SupportSurface(name, tuple(p.name for p in parts), np.asarray(centre, float), normal, facing,
                          np.cross(normal, facing), np.asarray(half_extent, float), vertex_index)


# ----------------------------------------------------------------------------- furniture
def _build_sofa(a: _Assembler, s: Sofa, frame: Pose, e: float, er: float) -> None:
    W, D = s.width, s.depth
    base_top = s.seat_height - s.cushion_thickness
    x_in = W / 2 - s.arm_width
    y_back = -D / 2 + s.back_thickness
    a.box("sofa_base", "sofa_frame", (-x_in, y_back, 0), (x_in, D / 2, base_top), frame, er)
    a.box("sofa_back", "sofa_frame", (-W / 2, -D / 2, 0), (W / 2, y_back, s.back_height), frame, er)
    a.box("sofa_arm_left", "sofa_frame", (-W / 2, y_back, 0), (-x_in, D / 2, s.arm_height), frame, er)
    a.box("sofa_arm_right", "sofa_frame", (x_in, y_back, 0), (W / 2, D / 2, s.arm_height), frame, er)
    y_seat = y_back + s.back_cushion_thickness + s.gap
    for i in range(s.n_seats):
        x0 = -x_in + s.gap + i * (s.seat_width + s.gap)
        tet = box_tet_mesh((s.seat_width, s.seat_depth, s.cushion_thickness), e)
        a.soft_part(f"sofa_seat_{i}", "sofa_seat", tet, frame.compose(Pose(np.eye(3), (x0, y_seat, base_top))),
                    s.seat_material)
    back_w = 2 * (x_in - s.gap)
    back_h = s.cushion_thickness + s.back_cushion_height
    tet = box_tet_mesh((back_w, s.back_cushion_thickness, back_h), e)
    a.soft_part("sofa_back_cushion", "sofa_back_cushion", tet,
                frame.compose(Pose(np.eye(3), (-x_in + s.gap, y_back, base_top))), s.back_material,
                pinned_faces=("-y", "-z"))


def _sofa_supports(a: _Assembler, mesh: SceneMesh, s: Sofa, frame: Pose) -> dict[str, SupportSurface]:
    up, fwd = np.array([0.0, 0.0, 1.0]), frame.rotation[:, 1]
    seats = [p for p in a.soft if p.label == "sofa_seat"]
    out = {}
    for i, p in enumerate(seats):
        out[f"seat_{i}"] = _support(f"seat_{i}", [p], _top_surface(p), mesh.vertices, up, fwd,
                                    (s.seat_width / 2, s.seat_depth / 2))
    all_top = np.concatenate([_top_surface(p) for p in seats])
    inner = s.n_seats * s.seat_width + (s.n_seats - 1) * s.gap
    out["seat"] = _support("seat", seats, all_top, mesh.vertices, up, fwd, (inner / 2, s.seat_depth / 2))
    back = next(p for p in a.soft if p.label == "sofa_back_cushion")
    tet = back.tet
    front = back.vertex_index[np.isclose(tet.surface_vertices[:, 1], tet.nodes[:, 1].max())]
    above = front[mesh.vertices[front, 2] >= s.seat_height - 1e-9]
    out["backrest"] = _support("backrest", [back], above, mesh.vertices, fwd, up,
                               (tet.nodes[:, 0].max() / 2, s.back_cushion_height / 2))
    return out


def _build_bed(a: _Assembler, b: Bed, frame: Pose, e: float, er: float) -> None:
    W, L = b.width, b.length
    y_head = -L / 2 + b.headboard_thickness
    a.box("bed_base", "bed_frame", (-W / 2, y_head, 0), (W / 2, L / 2, b.frame_height), frame, er)
    a.box("bed_headboard", "bed_frame", (-W / 2, -L / 2, 0), (W / 2, y_head, b.headboard_height), frame, er)
    size = (W - 2 * b.gap, L / 2 - y_head - 2 * b.gap, b.mattress_thickness)
    tet = box_tet_mesh(size, e)
    a.soft_part("mattress", "mattress", tet,
                frame.compose(Pose(np.eye(3), (-W / 2 + b.gap, y_head + b.gap, b.frame_height))), b.material)


def _build_stool(a: _Assembler, s: Stool, frame: Pose, e: float, er: float) -> None:
    z_plate = s.height - s.top_thickness - s.plate_thickness
    for k in range(s.n_legs):
        ang = 2 * np.pi * (k + 0.5) / s.n_legs
        r = s.radius - s.leg_inset
        a.cylinder(f"stool_leg_{k}", "stool_legs", s.leg_radius, 0.0, z_plate, (r * np.cos(ang), r * np.sin(ang)),
                   frame, min(er, s.leg_radius * 2))
    a.cylinder("stool_plate", "stool_legs", s.radius, z_plate, z_plate + s.plate_thickness, (0.0, 0.0), frame, er)
    tet = disc_tet_mesh(s.radius, s.top_thickness, e)
    a.soft_part("stool_top", "stool_top", tet, frame.compose(Pose(np.eye(3), (0.0, 0.0, s.height - s.top_thickness))),
                s.material)


def _build_beanbag(a: _Assembler, b: Beanbag, frame: Pose, e: float) -> None:
    tet = blob_tet_mesh((b.radius_x, b.radius_y, b.height - b.centre_height, b.centre_height),
                        b.top_roundness, b.bottom_flatness, e)
    pinned = np.flatnonzero(tet.nodes[:, 2] <= b.pin_height)
    a.soft_part("beanbag", "beanbag", tet, frame, b.material, pinned_faces=("-z",), pinned_nodes=pinned)


def _build_slab(a: _Assembler, s: Slab, frame: Pose, e: float) -> None:
    tet = box_tet_mesh(s.size, e)
    a.soft_part("slab", "slab", tet, frame.compose(Pose(np.eye(3), (-s.size[0] / 2, -s.size[1] / 2, 0.0))), s.material)


def _footprint(furniture) -> tuple[float, float]:
    """Half sizes (x, y) of a furniture footprint in its local frame."""
    if isinstance(furniture, Sofa):
        return furniture.width / 2, furniture.depth / 2
    if isinstance(furniture, Bed):
        return furniture.width / 2, furniture.length / 2
    if isinstance(furniture, Stool):
        return furniture.radius, furniture.radius
    if isinstance(furniture, Beanbag):
        return furniture.radius_x, furniture.radius_y
    return furniture.size[0] / 2, furniture.size[1] / 2


# ----------------------------------------------------------------------------- room
def _build_room(a: _Assembler, room: Room, er: float) -> tuple[np.ndarray, np.ndarray]:
    """Floor and walls; returns the free floor rectangle (lo (2,), hi (2,)) inside the walls."""
    X, Y = room.size
    t, H = room.thickness, room.wall_height
    world = Pose(np.eye(3), np.zeros(3))
    a.box("floor", "floor", (-X / 2, -Y / 2, -t), (X / 2, Y / 2, 0.0), world, er)
    lo, hi = np.array([-X / 2, -Y / 2]), np.array([X / 2, Y / 2])
    if "back" in room.walls:
        a.box("wall_back", "wall", (-X / 2, -Y / 2, 0), (X / 2, -Y / 2 + t, H), world, er)
        lo[1] += t
    if "front" in room.walls:
        a.box("wall_front", "wall", (-X / 2, Y / 2 - t, 0), (X / 2, Y / 2, H), world, er)
        hi[1] -= t
    if "left" in room.walls:
        a.box("wall_left", "wall", (-X / 2, lo[1], 0), (-X / 2 + t, hi[1], H), world, er)
        lo[0] += t
    if "right" in room.walls:
        a.box("wall_right", "wall", (X / 2 - t, lo[1], 0), (X / 2, hi[1], H), world, er)
        hi[0] -= t
    return lo, hi


def _build_occluder(a: _Assembler, i: int, occ: Occluder, er: float) -> None:
    frame = Pose.from_yaw(occ.yaw, (occ.position[0], occ.position[1], 0.0))
    sx, sy, sz = occ.size
    name = f"{occ.kind}_{i}"
    if occ.kind != "table":
        a.box(name, occ.kind, (-sx / 2, -sy / 2, 0), (sx / 2, sy / 2, sz), frame, er)
        return
    top, leg, inset = 0.04, 0.05, 0.04
    a.box(f"{name}_top", "table", (-sx / 2, -sy / 2, sz - top), (sx / 2, sy / 2, sz), frame, er)
    for k, (cx, cy) in enumerate(((-1, -1), (1, -1), (1, 1), (-1, 1))):
        x = cx * (sx / 2 - inset - leg / 2)
        y = cy * (sy / 2 - inset - leg / 2)
        a.box(f"{name}_leg_{k}", "table", (x - leg / 2, y - leg / 2, 0), (x + leg / 2, y + leg / 2, sz - top), frame,
              min(er, leg))


def _rectangle_corners(half, pose: Pose) -> np.ndarray:
    hx, hy = half
    return pose.apply(np.array([[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0]]))[:, :2]


def _overlap(p: np.ndarray, q: np.ndarray) -> bool:
    """Separating-axis test for two convex quadrilaterals (4, 2)."""
    for poly in (p, q):
        for k in range(4):
            edge = poly[(k + 1) % 4] - poly[k]
            axis = np.array([-edge[1], edge[0]])
            a, b = p @ axis, q @ axis
            if a.max() <= b.min() or b.max() <= a.min():
                return False
    return True


def _check_layout(recipe: SceneRecipe, frame: Pose, free_lo: np.ndarray, free_hi: np.ndarray) -> None:
    rects = [("furniture", _rectangle_corners(_footprint(recipe.furniture), frame))]
    for i, occ in enumerate(recipe.occluders):
        pose = Pose.from_yaw(occ.yaw, (occ.position[0], occ.position[1], 0.0))
        rects.append((f"occluders[{i}] ({occ.kind})", _rectangle_corners((occ.size[0] / 2, occ.size[1] / 2), pose)))
    for name, r in rects:
        if np.any(r < free_lo - 1e-9) or np.any(r > free_hi + 1e-9):
            raise ValueError(
                f"SceneRecipe: {name} footprint {np.round(r, 3).tolist()} leaves the free floor "
                f"[{free_lo.round(3).tolist()}, {free_hi.round(3).tolist()}] (room size and walls)"
            )
    for i in range(len(rects)):
        for j in range(i + 1, len(rects)):
            if _overlap(rects[i][1], rects[j][1]):
                raise ValueError(f"SceneRecipe: {rects[i][0]} and {rects[j][0]} overlap on the floor")


def build_scene(recipe: SceneRecipe, edge_length: float = 0.03, rigid_edge_length: float = 0.05,
                room_edge_length: float = 0.1) -> SceneBuild:
    """Build the rest scene mesh and its parts from a recipe.

    edge_length: target edge length on soft parts (m), in [0.01, 0.1]; 0.02-0.04 suits the
    method's raycasting and ARAP. rigid_edge_length: furniture frames and occluders.
    room_edge_length: floor and walls. Raises ValueError on a bad layout (furniture or
    occluders off the floor, in a wall, or overlapping).
    """
    if not isinstance(recipe, SceneRecipe):
        raise TypeError(f"recipe: expected a SceneRecipe, got {type(recipe).__name__}")
    lo_e, hi_e = EDGE_LENGTH_RANGE
    for name, value in (("edge_length", edge_length), ("rigid_edge_length", rigid_edge_length),
                        ("room_edge_length", room_edge_length)):
        if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
            raise ValueError(f"{name}: expected a length > 0 (m), got {value!r}")
    if not lo_e <= edge_length <= hi_e:
        raise ValueError(f"edge_length: expected a value in [{lo_e}, {hi_e}] m, got {edge_length}")

    a = _Assembler()
    free_lo, free_hi = _build_room(a, recipe.room, room_edge_length)
    frame = Pose.from_yaw(recipe.yaw, (recipe.position[0], recipe.position[1], 0.0))
    _check_layout(recipe, frame, free_lo, free_hi)
    for i, occ in enumerate(recipe.occluders):
        _build_occluder(a, i, occ, rigid_edge_length)

    f = recipe.furniture
    if isinstance(f, Sofa):
        _build_sofa(a, f, frame, edge_length, rigid_edge_length)
    elif isinstance(f, Bed):
        _build_bed(a, f, frame, edge_length, rigid_edge_length)
    elif isinstance(f, Stool):
        _build_stool(a, f, frame, edge_length, rigid_edge_length)
    elif isinstance(f, Beanbag):
        _build_beanbag(a, f, frame, edge_length)
    else:
        _build_slab(a, f, frame, edge_length)
    mesh = a.mesh()

    up, fwd = np.array([0.0, 0.0, 1.0]), frame.rotation[:, 1]
    if isinstance(f, Sofa):
        supports = _sofa_supports(a, mesh, f, frame)
    else:
        part = a.soft[0]
        top = _top_surface(part, 0.8 if isinstance(f, Beanbag) else 0.9)
        if isinstance(f, Beanbag):
            # The dome's crown: where a person sinks in, seated or lying.
            apex = mesh.vertices[top][np.argmax(mesh.vertices[top, 2])]
            half = (0.5 * f.radius_x, 0.5 * f.radius_y)
            supports = {k: _support(k, [part], top, mesh.vertices, up, fwd, half, centre=apex)
                        for k in ("seat", "lying")}
        elif isinstance(f, Bed):
            supports = {"lying": _support("lying", [part], top, mesh.vertices, up, fwd,
                                          (part.tet.nodes[:, 0].max() / 2, part.tet.nodes[:, 1].max() / 2))}
        elif isinstance(f, Stool):
            supports = {"seat": _support("seat", [part], top, mesh.vertices, up, fwd, (0.7 * f.radius,) * 2)}
        else:
            supports = {"seat": _support("seat", [part], top, mesh.vertices, up, fwd,
                                         (f.size[0] / 2, f.size[1] / 2))}
    return SceneBuild(recipe, mesh, a.soft, a.rigid, supports, frame, float(edge_length),
                      np.array([free_lo, free_hi]))
