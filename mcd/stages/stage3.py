"""Stage 3: joint ARAP scene deformation and pose refinement (paper section 3.4, DESIGN.md section 5).

Alternation over the T frames of a sequence, all in the camera frame:

1. every ``arap_every`` pose iterations (and once after the last), per frame: pick the control
   vertices from the current body (:mod:`mcd.stages.controls`, tested against the rest mesh) and
   deform the rest scene with ARAP (:class:`mcd.geometry.ArapSolver`) over that frame's movable area
   only — its one-ring and everything else stay at rest. Each solve starts from the rest mesh, so
   the deformation is a function of the current body, not an accumulation of past steps;
2. Adam steps on E3 = E2 + pen_weight E_pen, every term evaluated on each frame's current deformed
   mesh M_s^k:

   * E_J, the priors and the temporal terms as Stage 2 computes them (weights from ``Stage2Config``;
     its pose anchor pulls toward the pose Stage 3 starts from, i.e. the Stage-2 pose);
   * E_obs: visible contacts pulled to their ray hits; a hit is a point of a scene triangle, so with
     ``obs_on_deformed`` it moves with its triangle (fixed barycentric coordinates);
   * E_un: the other contacts pulled to their nearest point of the deformed mesh;
   * E_pen: mean over the colliding body vertices of GM(r; pen_rho), r the residual to the nearest
     deformed scene point; a body vertex collides when the vector to its nearest scene point (within
     ``pen_radius``) points along the scene normal there. Nearest points are of Stage 2's ``nearest``
     kind: by default the closest surface point and its triangle's normal, with the point-to-plane
     residual as Stage 2's E_un (exact on coarse rigid meshes such as a floor of large triangles);
     "vertices" gives the paper's nearest vertex, its vertex normal and the point-to-point residual.
     E_pen sees the rigid parts too, so it stands in for Stage 2's E_rigid.

   The reference implementation drops its temporal and penetration terms (they sit on a separate
   statement); here every term of the report is summed into the loss that is back-propagated.

The scene is cleaned first (merged duplicate vertices, no degenerate or duplicated triangles); the
output is mapped back to the input topology, and only deformable vertices ever move (rigid ones are
bitwise unchanged). Frames whose movable areas coincide share spatial indices and ARAP
factorisations (a factorisation is reused whenever a frame's control set repeats).

Shapes: T frames, V body vertices, N scene vertices (input topology), F faces, P pose joints, S shape.
"""
from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass, fields

import numpy as np
import torch

from mcd.body.base import BodyModel, BodyParams
from mcd.config import DictConfig
from mcd.geometry.arap import ArapSolver
from mcd.geometry.mesh import clean_mesh, face_normals, k_ring, submesh, vertex_adjacency, vertex_normals
from mcd.geometry.nearest import PointIndex, SurfaceIndex
from mcd.io.structures import SceneMesh
from mcd.stages.controls import (
    NearestVertices,
    collides,
    movable_area,
    nearest_vertices,
    select_controls,
    supported_vertices,
)
from mcd.stages.deformable import DeformableSegmenter, deformable_mask
from mcd.stages.inputs import as_tensor
from mcd.stages.losses import geman_mcclure_unscaled, reprojection_term
from mcd.stages.priors import joint_limit_term, neutral_pull_term, pose_prior_for, shape_prior_term
from mcd.stages.raycast_contacts import FrameHits
from mcd.stages.stage2 import Stage2Config, Stage2Result
from mcd.stages.terms import temporal_terms, temporal_weights

__all__ = ["Stage3Config", "Stage3Timings", "Stage3Diagnostics", "Stage3Result", "Stage3Variables",
           "Stage3Problem", "run_stage3", "TERMS"]

#: Per-frame loss terms of E3, in report order ("total" is their sum).
TERMS = ("reprojection", "obs", "un", "pen", "temporal_transl", "temporal_orient", "temporal_pose", "prior",
         "total")


@dataclass(frozen=True)
class Stage3Config(DictConfig):
    """Stage 3 settings (reference values where the reference has one).

    iterations, lr: Adam on translation, orientation and pose: 30 iterations at 5e-4 (reference).
    lr_step, lr_gamma: step decay, the rate halves every 15 iterations (reference StepLR(15, 0.5)).
    arap_every: controls are picked and the scene re-deformed every this many iterations, starting at
        iteration 0 (reference 10). final_arap: re-deform once more after the last pose step, so the
        output scene fits the output body.
    arap_iterations: ARAP local-global iterations per solve, at most (reference 10).
    arap_tol: a solve stops early when one iteration lowers the ARAP energy by less than this
        fraction; the solves after the first start from the frame's previous deformation and
        usually stop after a few iterations.
    arap_min_weight: cotangent weights are raised to at least this (Open3D clamps them at 0); a
        small positive floor keeps every mesh edge in the system, so a movable piece tied to the
        fixed scene only through right-angled triangles (zero weight) still gives a regular system.
    k_ring: rings of growth of the movable area (paper 3; the reference code uses 4).
    support_distance: deformable vertices within this distance (m) of the rigid scene rest on it and
        stay fixed (:func:`mcd.stages.controls.supported_vertices`); without them a movable area
        that covers a whole free-standing soft object has no anchor and is left undeformed.
    movable_radius: only body vertices within this distance (m) of a scene vertex seed the movable
        area and can give controls; it bounds a control's displacement, so a body placed deep inside
        furniture cannot drag the scene along.
    normal_dot_max: control test (3), body normal . scene normal below this (reference -0.8).
    collision_margin: collision test (2), the body vertex must lie more than this (m) behind the
        tangent plane (reference 0).
    control_offset: targets lie this far (m) deeper than their body vertex, so the body ends strictly
        outside its deformed scene rather than on the surface, where inside tests (the non-collision
        score) are ambiguous; 1 mm. 0 puts targets at the body vertex's depth (paper).
    control_target: "normal" moves a control v_c along its own normal to the depth of its body
        vertex v_c' (the projection of v_c' onto v_c's normal line); "body_vertex" moves it onto v_c'
        (the paper). They agree where the body's vertices are much denser than the scene's; where
        they are not, a body vertex sits up to half a scene edge beside v_c and "body_vertex" drags
        the surface sideways: on the quick preset (5 cm scene edges, 1,229-vertex body, ground-truth
        bodies and contacts) it made the region deformation error 1.24x the undeformed mesh's,
        "normal" 0.68x.
    min_controls: a frame with fewer controls is not deformed (reference 2).
    pen_weight: lambda_pen on E_pen, a mean over the colliding vertices. The reference weights it 1
        beside contact weights 10; Stage 2 averages its contact terms and weights them 100, so 10
        keeps the reference's balance.
    pen_rho: Geman-McClure scale of E_pen (m, the contact terms' 0.05).
    pen_radius: collisions are looked for within this distance (m) of the deformed scene.
    near_slack: only body vertices within max(pen_radius, movable_radius) + near_slack (m) of the rest
        scene at the start are ever tested for collision or control (the allowance for the body's
        motion and the scene's deformation during the stage; querying far vertices is costly).
    nearest_every: the nearest deformed-scene points of E_un and E_pen (with the scene normals there)
        are re-queried every this many iterations and after every scene update; in between, E_pen's
        normal test runs against the stored tangent planes (the body moves well under a millimetre
        per iteration at these rates).
    obs_on_deformed: E_obs targets follow the deformation of their triangle (E2 on M_s^k, paper
        eq. 5); False keeps them on the rest mesh as the reference code does.
    optimize_shape: also optimise one shape shared by the sequence (off: Stage 2 has fitted it).
    shape_lr: Adam rate of the shape when optimised.
    chunk_frames: the body model is evaluated on at most this many frames at a time (memory).
    solver_cache: ARAP factorisations kept per movable area (least recently used dropped).
    """

    iterations: int = 30
    lr: float = 5e-4
    lr_step: int = 15
    lr_gamma: float = 0.5
    arap_every: int = 10
    final_arap: bool = True
    arap_iterations: int = 10
    arap_tol: float = 1e-3
    arap_min_weight: float = 1e-4
    k_ring: int = 3
    support_distance: float = 0.01
    movable_radius: float = 0.1
    normal_dot_max: float = -0.8
    collision_margin: float = 0.0
    control_offset: float = 1e-3
    control_target: str = "normal"
    min_controls: int = 2
    pen_weight: float = 10.0
    pen_rho: float = 0.05
    pen_radius: float = 0.1
    near_slack: float = 0.05
    nearest_every: int = 5
    obs_on_deformed: bool = True
    optimize_shape: bool = False
    shape_lr: float = 1e-3
    chunk_frames: int = 64
    solver_cache: int = 16

    def __post_init__(self) -> None:
        for name in ("iterations", "k_ring", "min_controls"):
            v = getattr(self, name)
            if int(v) != v or v < 0:
                raise ValueError(f"Stage3Config.{name}: expected an integer >= 0, got {v}")
        for name in ("lr_step", "arap_every", "arap_iterations", "nearest_every", "chunk_frames", "solver_cache"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"Stage3Config.{name}: expected an integer >= 1, got {v}")
        for name in ("lr", "lr_gamma", "movable_radius", "pen_rho", "pen_radius", "shape_lr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"Stage3Config.{name}: expected > 0, got {getattr(self, name)}")
        for name in ("pen_weight", "near_slack", "collision_margin", "control_offset", "arap_min_weight", "arap_tol",
                     "support_distance"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"Stage3Config.{name}: expected >= 0, got {getattr(self, name)}")
        if not -1.0 <= self.normal_dot_max <= 1.0:
            raise ValueError(f"Stage3Config.normal_dot_max: expected a cosine in [-1, 1], got {self.normal_dot_max}")
        if self.control_target not in ("normal", "body_vertex"):
            raise ValueError(
                f"Stage3Config.control_target: expected 'normal' or 'body_vertex', got {self.control_target!r}")


@dataclass
class Stage3Timings:
    """Wall-clock seconds: prepare (mesh cleaning, indices, movable areas), arap (control selection,
    solves, index updates), pose (the Adam iterations, body model and correspondences), total;
    n_frames: T."""

    prepare: float
    arap: float
    pose: float
    total: float
    n_frames: int

    @property
    def per_frame(self) -> float:
        """Seconds per frame, amortised over the sequence (everything included)."""
        return self.total / max(self.n_frames, 1)


@dataclass
class Stage3Diagnostics:
    """What Stage 3 did, per frame (T rows) and per scene update (U = number of updates).

    n_movable: (T,) movable scene vertices. n_unanchored: (T,) deformable vertices left fixed because
    their piece of the movable area touched no fixed vertex. n_controls: (T, U) controls per update.
    arap_iterations: (T, U) local-global iterations per solve (0 where no solve ran).
    n_colliding: (T,) body vertices colliding with the frame's final deformed mesh (normal test within
    pen_radius). n_flipped: (T,) triangles whose normal turned by more than 90 degrees;
    flipped_fraction: (T,) the same over all F scene triangles. max_displacement: (T,) metres.
    losses: term name (``TERMS``) -> (T,) final weighted per-frame values (temporal terms of the
    pair (t-1, t) on frame t). history: (iterations,) total energy per iteration.
    solver_builds, solver_reuses: ARAP factorisations computed and reused.
    n_clean_faces_removed: degenerate or duplicated scene triangles dropped by the cleaning.
    """

    n_movable: np.ndarray
    n_unanchored: np.ndarray
    n_controls: np.ndarray
    arap_iterations: np.ndarray
    n_colliding: np.ndarray
    n_flipped: np.ndarray
    flipped_fraction: np.ndarray
    max_displacement: np.ndarray
    losses: dict[str, np.ndarray]
    history: np.ndarray
    solver_builds: int
    solver_reuses: int
    n_clean_faces_removed: int
    timings: Stage3Timings


@dataclass
class Stage3Result:
    """Stage-3 bodies and deformed scenes of T frames (camera frame).

    params: BodyParams (T, ...). scene_vertices: (T, N, 3) float64 per-frame deformed scene over the
    input topology of ``scene_cam`` (faces unchanged; rigid vertices bitwise equal to the rest scene).
    deformed: (T,) bool, frames whose scene moved. flags: T lists of strings, empty when nothing is to
    report: "no_deformable_contact" (no control on a deformable part at the final update: the frame's
    scene is the rest scene), "unanchored_movable_area" (see ``Stage3Diagnostics.n_unanchored``),
    "stage2_fallback" (Stage 2 found no usable hit: no E_obs or E_un, as in Stage 2; when every frame
    is, the bodies are returned unchanged and the scene at rest).
    diagnostics: Stage3Diagnostics.
    """

    params: BodyParams
    scene_vertices: np.ndarray
    deformed: np.ndarray
    flags: list[list[str]]
    diagnostics: Stage3Diagnostics

    def frame_losses(self) -> list[dict[str, float]]:
        """T dicts {"stage3_<term>": final weighted value} (``TERMS``), one per frame."""
        losses = self.diagnostics.losses
        return [{f"stage3_{k}": float(losses[k][t]) for k in TERMS} for t in range(len(self.deformed))]


# ----------------------------------------------------------------------------- scene
class _Scene:
    """The cleaned rest scene (camera frame) with its fixed structures.

    A clean vertex is deformable only if every input vertex merged into it is, so merging never
    lets a rigid vertex move.
    """

    def __init__(self, scene_cam: SceneMesh, segmenter: DeformableSegmenter | None, support_distance: float):
        soft_in = deformable_mask(scene_cam, segmenter)
        self.input_vertices = np.asarray(scene_cam.vertices, dtype=np.float64)
        self.input_faces = np.asarray(scene_cam.faces, dtype=np.int64)
        clean = clean_mesh(self.input_vertices, self.input_faces)
        self.vertex_map = clean.vertex_map
        self.vertices, self.faces = clean.vertices, clean.faces
        self.n_faces_removed = clean.n_degenerate_faces + clean.n_duplicate_faces
        n = len(self.vertices)
        keep = clean.vertex_map >= 0
        soft = np.ones(n, dtype=bool)
        np.logical_and.at(soft, clean.vertex_map[keep], soft_in[keep])
        self.deformable = soft
        self.supported = supported_vertices(self.vertices, self.faces, soft, support_distance)
        self.adjacency = vertex_adjacency(self.faces, n)
        self.normals = vertex_normals(self.vertices, self.faces)
        self.index = PointIndex(self.vertices)

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)


class _Region:
    """A movable area and what frames sharing it share: the local mesh ARAP solves on, spatial
    indices of the parts that never move, and a cache of ARAP factorisations by control set."""

    def __init__(self, scene: _Scene, movable: np.ndarray, nearest_kind: str, cfg: Stage3Config):
        self.scene = scene
        self.cfg = cfg
        self.movable = movable
        self.movable_ids = np.flatnonzero(movable)
        n, f = scene.n_vertices, scene.faces
        self.slot = np.full(n, -1, dtype=np.int64)  # clean vertex -> row among movable_ids
        self.slot[self.movable_ids] = np.arange(len(self.movable_ids))
        moving_face = movable[f].any(axis=1)
        self.moving_face_ids = np.flatnonzero(moving_face)
        self.static_ids = np.flatnonzero(~movable)
        # Nearest points on the deformed mesh = the better of the never-moving part and the moved part.
        self.static_index = self.static_surface = None
        if nearest_kind == "vertices":
            self.static_index = PointIndex(scene.vertices[self.static_ids]) if len(self.movable_ids) else scene.index
        elif (~moving_face).any():
            self.static_surface = SurfaceIndex(scene.vertices, f[~moving_face])
        if len(self.movable_ids):
            cells = k_ring(f, movable, 1, adjacency=scene.adjacency)  # vertices whose normals can change
            self.cell_ids = np.flatnonzero(cells)
            self.local = submesh(scene.vertices, f, cells[f].any(axis=1))
            self.local_slot = self.slot[self.local.vertex_ids]  # local vertex -> movable row (-1: fixed)
            self.local_of = np.full(n, -1, dtype=np.int64)
            self.local_of[self.local.vertex_ids] = np.arange(len(self.local.vertex_ids))
            self.moving_sub = submesh(scene.vertices, f, moving_face)
        else:
            self.cell_ids = np.zeros(0, dtype=np.int64)
        self.cell_slot = np.full(n, -1, dtype=np.int64)
        self.cell_slot[self.cell_ids] = np.arange(len(self.cell_ids))
        self._solvers: OrderedDict[bytes, ArapSolver] = OrderedDict()
        self.builds = 0
        self.reuses = 0

    def solver(self, control_ids: np.ndarray) -> ArapSolver:
        """The factorised ARAP problem for these (C,) clean control vertex ids (cached)."""
        key = control_ids.tobytes()
        if key in self._solvers:
            self._solvers.move_to_end(key)
            self.reuses += 1
            return self._solvers[key]
        solver = ArapSolver(self.local.vertices, self.local.faces, self.local_slot >= 0,
                            self.local_of[control_ids], min_weight=self.cfg.arap_min_weight)
        self._solvers[key] = solver
        self.builds += 1
        while len(self._solvers) > self.cfg.solver_cache:
            self._solvers.popitem(last=False)
        return solver


class _FrameScene:
    """One frame's current deformed scene: positions of its movable vertices, the normals of the
    vertices around them, and indices over what moved."""

    def __init__(self, region: _Region, nearest_kind: str):
        self.region = region
        self.nearest_kind = nearest_kind
        self.reset()

    def reset(self) -> None:
        r = self.region
        self.moved = r.scene.vertices[r.movable_ids].copy()
        self.cell_normals = r.scene.normals[r.cell_ids].copy()
        self.displaced = False
        self._index_moved()

    def _index_moved(self) -> None:
        r = self.region
        self.moving_index = self.moving_surface = None
        if not len(r.movable_ids):
            return
        if self.nearest_kind == "vertices":
            self.moving_index = PointIndex(self.moved)
        else:
            self.moving_surface = SurfaceIndex(self.positions(r.moving_sub.vertex_ids), r.moving_sub.faces)

    def set_moved(self, moved: np.ndarray) -> None:
        r = self.region
        self.moved = moved
        self.displaced = True
        local = r.local.vertices.copy()
        rows = r.local_slot >= 0
        local[rows] = moved[r.local_slot[rows]]
        vn = vertex_normals(local, r.local.faces)
        self.cell_normals = vn[r.local_of[r.cell_ids]]
        self._index_moved()

    def positions(self, ids: np.ndarray) -> np.ndarray:
        """(Q, 3) current positions of clean vertex ids (Q,)."""
        r = self.region
        out = r.scene.vertices[ids].copy()
        slot = r.slot[ids]
        m = slot >= 0
        out[m] = self.moved[slot[m]]
        return out

    def normals(self, ids: np.ndarray) -> np.ndarray:
        """(Q, 3) current unit vertex normals of clean vertex ids (Q,)."""
        r = self.region
        out = r.scene.normals[ids].copy()
        slot = r.cell_slot[ids]
        m = slot >= 0
        out[m] = self.cell_normals[slot[m]]
        return out

    def nearest_vertex(self, queries: np.ndarray, max_distance: float = np.inf) -> NearestVertices:
        """Nearest vertex of the deformed mesh: the fixed part's KD-tree against the moved part's."""
        r = self.region
        n = r.scene.n_vertices
        a = r.static_index.query(queries, max_distance=max_distance)
        ids = np.where(a.indices < r.static_index.n_points, r.static_ids[np.minimum(a.indices, len(r.static_ids) - 1)],
                       n) if len(r.movable_ids) else a.indices
        dist = a.distances
        if self.moving_index is not None:
            b = self.moving_index.query(queries, max_distance=max_distance)
            closer = b.distances < dist
            ids = np.where(closer, r.movable_ids[np.minimum(b.indices, len(r.movable_ids) - 1)], ids)
            dist = np.where(closer, b.distances, dist)
        return NearestVertices(scene_ids=ids, distances=dist, found=ids < n)

    def closest(self, queries: np.ndarray, max_distance: float = np.inf) -> "_Closest":
        """Nearest points of the deformed mesh to (Q, 3) queries, of Stage 2's ``nearest`` kind:
        "surface" (closest point on the triangles, with the triangle's normal) or "vertices"
        (nearest vertex, with its vertex normal: the paper's choice)."""
        if self.nearest_kind == "vertices":
            near = self.nearest_vertex(queries, max_distance)
            ids = np.where(near.found, near.scene_ids, 0)
            return _Closest(points=self.positions(ids), normals=self.normals(ids), distances=near.distances,
                            found=near.found)
        parts = [s.closest(queries) for s in (self.region.static_surface, self.moving_surface) if s is not None]
        points, normals, dist = parts[0].points, parts[0].face_normals, parts[0].distances
        for p in parts[1:]:
            closer = p.distances < dist
            points = np.where(closer[:, None], p.points, points)
            normals = np.where(closer[:, None], p.face_normals, normals)
            dist = np.where(closer, p.distances, dist)
        return _Closest(points=points, normals=normals, distances=dist, found=dist <= max_distance)


@dataclass
class _Closest:
    """points, normals: (Q, 3) nearest scene points and outward unit normals there; distances: (Q,);
    found: (Q,) bool, within the query's max_distance (rows where False are meaningless)."""

    points: np.ndarray
    normals: np.ndarray
    distances: np.ndarray
    found: np.ndarray


# ----------------------------------------------------------------------------- hits on the deformed mesh
@dataclass
class _CarriedHits:
    """Ray hits of one frame as points of scene triangles. vertex_ids: (M,) body vertices; rest: (M, 3)
    hit points; corners: (M, 3) clean vertex ids of the hit triangle; weights: (M, 3) barycentric;
    offset: (M, 3) the hit's distance off the triangle's plane (kept, so an unmoved triangle gives the
    hit back)."""

    vertex_ids: np.ndarray
    rest: np.ndarray
    corners: np.ndarray
    weights: np.ndarray
    offset: np.ndarray

    @staticmethod
    def build(hits: FrameHits, scene: _Scene) -> "_CarriedHits":
        fid = np.asarray(hits.face_ids, dtype=np.int64)
        p = np.asarray(hits.points, dtype=np.float64).reshape(-1, 3)
        if fid.size and (fid.min() < 0 or fid.max() >= len(scene.input_faces)):
            raise ValueError(f"hits.face_ids: expected indices into the {len(scene.input_faces)} scene faces, "
                             f"got range [{fid.min()}, {fid.max()}]")
        tri_in = scene.input_faces[fid]
        a, b, c = (scene.input_vertices[tri_in[:, k]] for k in range(3))
        e0, e1, d = b - a, c - a, p - a
        d00, d01, d11 = (np.einsum("ij,ij->i", x, y) for x, y in ((e0, e0), (e0, e1), (e1, e1)))
        d20, d21 = np.einsum("ij,ij->i", d, e0), np.einsum("ij,ij->i", d, e1)
        den = np.maximum(d00 * d11 - d01 * d01, np.finfo(np.float64).tiny)
        w1 = (d11 * d20 - d01 * d21) / den
        w2 = (d00 * d21 - d01 * d20) / den
        w = np.stack([1.0 - w1 - w2, w1, w2], axis=1)
        on_plane = w[:, :1] * a + w[:, 1:2] * b + w[:, 2:] * c
        corners = scene.vertex_map[tri_in]
        return _CarriedHits(np.asarray(hits.vertex_ids, dtype=np.int64), p, corners, w, p - on_plane)

    def positions(self, frame: _FrameScene) -> np.ndarray:
        """(M, 3) hit points on the frame's deformed mesh."""
        out = self.rest.copy()
        if not frame.displaced or not len(out):
            return out
        r = frame.region
        c = np.maximum(self.corners, 0)
        moves = ((r.slot[c] >= 0) & (self.corners >= 0)).any(axis=1)
        if moves.any():
            cm = c[moves]
            pos = frame.positions(cm.ravel()).reshape(-1, 3, 3)
            # An input vertex dropped by the cleaning (corner -1) keeps its rest position.
            rest = r.scene.vertices[cm.ravel()].reshape(-1, 3, 3)
            pos = np.where((self.corners[moves] >= 0)[..., None], pos, rest)
            out[moves] = np.einsum("mk,mkd->md", self.weights[moves], pos) + self.offset[moves]
        return out


# ----------------------------------------------------------------------------- variables
@dataclass
class Stage3Variables:
    """Optimised tensors: transl (T, 3), orient (T, 3), pose_sel (T, J, 3) of the optimised joints
    (pose_index into the P pose joints, the rest fixed at pose_base (T, P, 3)), shape (T, S)
    (one shared row, a leaf of size (S,), when ``optimize_shape``)."""

    transl: torch.Tensor
    orient: torch.Tensor
    pose_sel: torch.Tensor
    shape: torch.Tensor
    pose_index: torch.Tensor
    pose_base: torch.Tensor
    shared_shape: bool

    def trainable(self) -> list[torch.Tensor]:
        return [self.transl, self.orient, self.pose_sel]

    def pose(self, a: int, b: int) -> torch.Tensor:
        """(b - a, P, 3) full pose of frames a..b-1."""
        return self.pose_base[a:b].index_copy(1, self.pose_index, self.pose_sel[a:b])

    def shape_rows(self, a: int, b: int) -> torch.Tensor:
        return self.shape.expand(b - a, -1) if self.shared_shape else self.shape[a:b]

    def params(self, a: int, b: int) -> BodyParams:
        return BodyParams(shape=self.shape_rows(a, b), pose=self.pose(a, b), global_orient=self.orient[a:b],
                          transl=self.transl[a:b])

    def grads(self) -> list[torch.Tensor | None]:
        """Gradients of the trainable tensors (and the shape when it is a leaf)."""
        leaves = self.trainable() + ([self.shape] if self.shape.requires_grad else [])
        return [x.grad for x in leaves]


# ----------------------------------------------------------------------------- the problem
def _per_frame_mean(values: torch.Tensor, frame: torch.Tensor, n_frames: int) -> torch.Tensor:
    """(n_frames,) mean of values (M,) per frame index (M,), 0 for frames without rows."""
    total = values.new_zeros(n_frames).index_add(0, frame, values)
    counts = values.new_zeros(n_frames).index_add(0, frame, torch.ones_like(values))
    return total / counts.clamp(min=1)


class Stage3Problem:
    """Inputs, per-frame deformed scenes and the energy E3 of one Stage-3 run.

    :func:`run_stage3` drives it: :meth:`update_scene` (controls + ARAP for every frame) and
    :meth:`backward` (E3 over all frames, back-propagated; exactly what the optimiser steps on).
    Arguments as :func:`run_stage3`.

    Per-frame state (T entries each): frames (the deformed scenes), obs_target ((M, 3) E_obs targets
    or None), un_ids ((U,) E_un body vertices), un_target and pen (their current nearest deformed
    points), candidates (body vertices ever tested for collision or control).
    """

    def __init__(self, params: BodyParams, keypoints, contact_probs, scene_cam: SceneMesh, K, dist,
                 body_model: BodyModel, config: Stage3Config | None = None,
                 stage2_config: Stage2Config | None = None, hits: list[FrameHits] | None = None,
                 segmenter: DeformableSegmenter | None = None):
        cfg = Stage3Config() if config is None else config
        cfg2 = Stage2Config() if stage2_config is None else stage2_config
        if not isinstance(cfg, Stage3Config):
            raise TypeError(f"config: expected a Stage3Config, got {type(cfg).__name__}")
        if not isinstance(cfg2, Stage2Config):
            raise TypeError(f"stage2_config: expected a Stage2Config, got {type(cfg2).__name__}")
        if not isinstance(body_model, BodyModel):
            raise TypeError(f"body_model: expected a BodyModel, got {type(body_model).__name__}")
        if not isinstance(params, BodyParams):
            raise TypeError(f"params: expected BodyParams, got {type(params).__name__}")
        if not isinstance(scene_cam, SceneMesh):
            raise TypeError(f"scene_cam: expected a SceneMesh (camera frame), got {type(scene_cam).__name__}")
        self.cfg, self.cfg2, self.model = cfg, cfg2, body_model
        T = params.batch_size
        if T < 1:
            raise ValueError("params: expected at least one frame, got 0")
        dt = body_model.dtype
        self.params0 = params.detach().to(dtype=dt)
        for f in fields(BodyParams):
            if not torch.isfinite(getattr(self.params0, f.name)).all():
                raise ValueError(f"params.{f.name}: contains non-finite values")
        kp = as_tensor(keypoints, "keypoints", dt).clone()
        if kp.shape != (T, 25, 3):
            raise ValueError(f"keypoints: expected shape ({T}, 25, 3) (T, 25, 3) BODY_25, got {tuple(kp.shape)}")
        kp[..., 2] = torch.where(kp[..., 2] > cfg2.keypoint_min_confidence, kp[..., 2], torch.zeros_like(kp[..., 2]))
        self.keypoints = kp
        probs = as_tensor(contact_probs, "contact_probs", torch.float64).cpu().numpy()
        V = body_model.num_vertices
        if probs.shape != (T, V):
            raise ValueError(f"contact_probs: expected shape ({T}, {V}) (T, V), got {probs.shape}")
        self.K = as_tensor(K, "K", dt)
        if self.K.shape != (3, 3):
            raise ValueError(f"K: expected shape (3, 3), got {tuple(self.K.shape)}")
        self.dist = None if dist is None else as_tensor(dist, "dist", dt).reshape(-1)
        if self.dist is not None and self.dist.shape != (5,):
            raise ValueError(f"dist: expected shape (5,) = (k1, k2, p1, p2, k3), got {tuple(self.dist.shape)}")
        for name, x in (("keypoints", kp), ("K", self.K), ("contact_probs", torch.as_tensor(probs))):
            if not torch.isfinite(x).all():
                raise ValueError(f"{name}: contains non-finite values")
        if hits is not None and len(hits) != T:
            raise ValueError(f"hits: expected {T} FrameHits (one per frame), got {len(hits)}")
        self.T, self.V = T, V
        self.contact = probs >= cfg2.raycast.contact_threshold
        self.body_faces = body_model.faces.cpu().numpy()
        self.prior = pose_prior_for(body_model).to(dt)
        self.neutral_shape = body_model.default_shape().to(dt)
        joints = list(self.prior.joint_names) if cfg2.pose_joints is None else list(cfg2.pose_joints)
        self.pose_index = torch.as_tensor(body_model.pose_index(joints), dtype=torch.long)

        self.scene = _Scene(scene_cam, segmenter, cfg.support_distance)
        self.fallback = np.array([h is not None and not h.usable for h in (hits or [None] * T)])
        self.hits = [None if hits is None or not hits[t].usable else _CarriedHits.build(hits[t], self.scene)
                     for t in range(T)]
        self.un_ids = []
        for t in range(T):
            if self.fallback[t]:
                self.un_ids.append(np.zeros(0, dtype=np.int64))
            else:
                seen = self.hits[t].vertex_ids if self.hits[t] is not None else np.zeros(0, dtype=np.int64)
                self.un_ids.append(np.setdiff1d(np.flatnonzero(self.contact[t]), seen))
        self.obs_target = [torch.as_tensor(h.rest, dtype=dt) if h is not None else None for h in self.hits]

        # Movable areas from the Stage-2 bodies; frames with equal areas share a region.
        verts0 = self.body_vertices(self.variables())
        self.regions: dict[bytes, _Region] = {}
        self.frames: list[_FrameScene] = []
        self.n_unanchored = np.zeros(T, dtype=np.int64)
        for t in range(T):
            area = movable_area(verts0[t], self.scene.index, self.scene.faces, self.scene.deformable,
                                k=cfg.k_ring, radius=cfg.movable_radius, adjacency=self.scene.adjacency,
                                supported=self.scene.supported)
            self.n_unanchored[t] = area.n_unanchored
            key = np.packbits(area.mask).tobytes()
            if key not in self.regions:
                self.regions[key] = _Region(self.scene, area.mask, cfg2.nearest, cfg)
            self.frames.append(_FrameScene(self.regions[key], cfg2.nearest))
        self.candidates = self._near_scene(verts0)
        self.pen: list[_Targets | None] = [None] * T
        self.un_target: list[_Targets | None] = [None] * T
        self.control_log: list[list[int]] = [[] for _ in range(T)]
        self.arap_log: list[list[int]] = [[] for _ in range(T)]

    # ------------------------------------------------------------------ variables and bodies
    def variables(self) -> Stage3Variables:
        """Fresh leaf tensors at the initial parameters."""
        p = self.params0
        shared = self.cfg.optimize_shape
        shape = p.shape.mean(0).clone().requires_grad_(True) if shared else p.shape.clone()
        return Stage3Variables(transl=p.transl.clone().requires_grad_(True),
                               orient=p.global_orient.clone().requires_grad_(True),
                               pose_sel=p.pose[:, self.pose_index].clone().requires_grad_(True),
                               shape=shape, pose_index=self.pose_index, pose_base=p.pose, shared_shape=shared)

    def body_vertices(self, var: Stage3Variables) -> np.ndarray:
        """(T, V, 3) float64 posed body vertices (no gradient)."""
        out = []
        with torch.no_grad():
            for a in range(0, self.T, self.cfg.chunk_frames):
                b = min(self.T, a + self.cfg.chunk_frames)
                out.append(self.model(var.params(a, b)).vertices.cpu().numpy().astype(np.float64))
        return np.concatenate(out)

    def _near_scene(self, verts: np.ndarray) -> list[np.ndarray]:
        """Per frame, the body vertices that can come near the scene during the stage: within
        max(pen_radius, movable_radius) + near_slack (m) of the rest surface. verts: (T, V, 3).

        A KD-tree over the scene vertices discards far vertices cheaply first (a point within r of
        a triangle is within r + longest edge / sqrt(3) of one of its corners); the exact distances
        to the surface are then computed for the rest only.
        """
        s = self.scene
        reach = max(self.cfg.pen_radius, self.cfg.movable_radius) + self.cfg.near_slack
        edges = np.linalg.norm(s.vertices[s.faces] - s.vertices[np.roll(s.faces, 1, axis=1)], axis=2)
        coarse = reach + float(edges.max()) / np.sqrt(3.0) if len(edges) else reach
        surface = SurfaceIndex(s.vertices, s.faces)
        out = []
        for v in verts:
            ids = np.flatnonzero(nearest_vertices(v, s.index, coarse).found)
            out.append(ids[surface.closest(v[ids]).distances <= reach] if len(ids) else ids)
        return out

    # ------------------------------------------------------------------ scene update
    def update_scene(self, var: Stage3Variables) -> None:
        """Controls from the current bodies and one ARAP solve per frame (from the rest mesh); then
        the correspondences of E_obs, E_un and E_pen on the new meshes."""
        cfg = self.cfg
        with torch.no_grad():
            chunks = []
            for a in range(0, self.T, cfg.chunk_frames):
                v = self.model(var.params(a, min(self.T, a + cfg.chunk_frames))).vertices
                chunks.append(torch.cat([v, vertex_normals(v, self.body_faces)], dim=-1).double().cpu().numpy())
        posed = np.concatenate(chunks)
        for t, frame in enumerate(self.frames):
            b, bn = posed[t, :, :3], posed[t, :, 3:]
            n_controls, iters = self._deform(t, b, bn)
            self.control_log[t].append(n_controls)
            self.arap_log[t].append(iters)
            if self.hits[t] is not None and cfg.obs_on_deformed:
                self.obs_target[t] = torch.as_tensor(self.hits[t].positions(frame), dtype=self.model.dtype)
            self._refresh(t, b)

    def _deform(self, t: int, b: np.ndarray, bn: np.ndarray) -> tuple[int, int]:
        """Controls and ARAP for frame t with body vertices b and normals bn (V, 3), tested against
        the rest mesh (every solve starts from it); returns the numbers of controls and of ARAP
        iterations."""
        cfg, frame = self.cfg, self.frames[t]
        region = frame.region
        cand = self.candidates[t]  # body vertices farther from the scene can be no control
        if not (len(region.movable_ids) and len(cand)):
            return 0, 0
        near = nearest_vertices(b[cand], self.scene.index, cfg.movable_radius)
        sel = select_controls(b[cand], bn[cand], self.contact[t, cand], self.scene.vertices, self.scene.normals,
                              region.movable, near, cfg.normal_dot_max, cfg.collision_margin, cfg.control_offset,
                              cfg.control_target)
        if sel.n_controls < max(cfg.min_controls, 1):
            if frame.displaced:
                frame.reset()
            return sel.n_controls, 0
        initial = None
        if frame.displaced:  # warm start from this frame's previous deformation
            initial = region.local.vertices.copy()
            rows = region.local_slot >= 0
            initial[rows] = frame.moved[region.local_slot[rows]]
        res = region.solver(sel.scene_ids).solve(sel.targets, iterations=cfg.arap_iterations, tol=cfg.arap_tol,
                                                 initial=initial)
        frame.set_moved(res.vertices[region.local_of[region.movable_ids]])
        return sel.n_controls, res.diagnostics.iterations

    def _refresh(self, t: int, verts: np.ndarray) -> None:
        """New nearest deformed-scene points of frame t's E_un contacts and collision candidates.
        verts: (V, 3) the frame's current body vertices."""
        dt = self.model.dtype
        frame = self.frames[t]
        if len(self.un_ids[t]):
            near = frame.closest(verts[self.un_ids[t]])
            self.un_target[t] = _Targets(ids=torch.as_tensor(self.un_ids[t]),
                                         points=torch.as_tensor(near.points, dtype=dt),
                                         normals=torch.as_tensor(near.normals, dtype=dt))
        cand = self.candidates[t]
        near = frame.closest(verts[cand], self.cfg.pen_radius) if len(cand) else None
        if near is None or not near.found.any():
            self.pen[t] = None
            return
        f = near.found
        self.pen[t] = _Targets(ids=torch.as_tensor(cand[f]), points=torch.as_tensor(near.points[f], dtype=dt),
                               normals=torch.as_tensor(near.normals[f], dtype=dt))

    # ------------------------------------------------------------------ energy
    def _chunk_terms(self, var: Stage3Variables, a: int, b: int, refresh: bool = False) -> dict[str, torch.Tensor]:
        """Weighted per-frame (b - a,) E_J, E_obs, E_un, E_pen and priors of frames a..b-1;
        ``refresh`` first re-queries the nearest scene points at the current bodies."""
        cfg, cfg2 = self.cfg, self.cfg2
        out = self.model(var.params(a, b))
        verts = out.vertices
        if refresh:
            verts_np = verts.detach().double().cpu().numpy()
            for i, t in enumerate(range(a, b)):
                self._refresh(t, verts_np[i])
        B = b - a
        rows: dict[str, list] = {"obs": [], "un": [], "pen": []}  # (frame row, vertex ids, targets, normals)
        for i, t in enumerate(range(a, b)):
            if self.hits[t] is not None:
                rows["obs"].append((i, torch.as_tensor(self.hits[t].vertex_ids), self.obs_target[t], None))
            un = self.un_target[t]
            if un is not None:
                rows["un"].append((i, un.ids, un.points, un.normals))
            pen = self.pen[t]
            if pen is not None:
                # The normal test against the tangent plane at the nearest point (refreshed every
                # nearest_every iterations; the body moves far less than an edge in between).
                with torch.no_grad():
                    hit = ((pen.points - verts[i, pen.ids]) * pen.normals).sum(-1) > 0
                if hit.any():
                    rows["pen"].append((i, pen.ids[hit], pen.points[hit], pen.normals[hit]))
        # As Stage 2: with surface points the nearest-point residuals are point-to-plane (the first-order
        # distance to the surface, right while the body slides along it between two queries).
        plane = cfg2.nearest == "surface"
        rho = {"obs": cfg2.rho_contact_m, "un": cfg2.rho_contact_m, "pen": cfg.pen_rho}
        weight = {"obs": cfg2.obs_weight, "un": cfg2.un_weight, "pen": cfg.pen_weight}
        terms = {"reprojection": cfg2.reprojection_weight * reprojection_term(
            out.keypoints, self.keypoints[a:b], self.K, self.dist, rho=cfg2.rho_px)}
        for name, r in rows.items():
            if not r:
                terms[name] = verts.new_zeros(B)
                continue
            frame = torch.cat([torch.full((len(row[1]),), row[0], dtype=torch.long) for row in r])
            d = verts[frame, torch.cat([row[1] for row in r])] - torch.cat([row[2] for row in r])
            if plane and name != "obs":
                sq = (d * torch.cat([row[3] for row in r])).sum(-1).square()
            else:
                sq = d.square().sum(-1)
            terms[name] = weight[name] * _per_frame_mean(geman_mcclure_unscaled(sq, rho[name]), frame, B)
        pose = var.pose(a, b)
        terms["prior"] = (cfg2.joint_limit_weight * joint_limit_term(pose, self.prior)
                          + cfg2.pose_prior_weight * neutral_pull_term(pose, self.prior)
                          + cfg2.pose_anchor_weight * (pose - self.params0.pose[a:b]).square().flatten(1).sum(-1)
                          + cfg2.shape_prior_weight * shape_prior_term(var.shape_rows(a, b), self.neutral_shape))
        return terms

    def _temporal_terms(self, var: Stage3Variables) -> dict[str, torch.Tensor]:
        """Weighted (T,) temporal terms, the orientation change measured as Stage 2 does (chordal)."""
        return temporal_terms(var.transl, var.orient, var.pose(0, self.T), temporal_weights(self.cfg2),
                              orientation="chordal")

    def terms(self, var: Stage3Variables, refresh: bool = False) -> dict[str, torch.Tensor]:
        """Every weighted per-frame (T,) term of E3 and their sum "total" (graph kept)."""
        chunks = [self._chunk_terms(var, a, min(self.T, a + self.cfg.chunk_frames), refresh)
                  for a in range(0, self.T, self.cfg.chunk_frames)]
        out = {k: torch.cat([c[k] for c in chunks]) for k in chunks[0]}
        out.update(self._temporal_terms(var))
        out["total"] = sum(out[k] for k in TERMS[:-1])
        return out

    def backward(self, var: Stage3Variables, refresh: bool = False) -> float:
        """E3 summed over all frames and terms, back-propagated chunk by chunk; returns its value.
        ``refresh``: re-query the nearest scene points first (see :meth:`terms`)."""
        total = 0.0
        for a in range(0, self.T, self.cfg.chunk_frames):
            terms = self._chunk_terms(var, a, min(self.T, a + self.cfg.chunk_frames), refresh)
            loss = sum(x.sum() for x in terms.values())
            self._check_finite(loss)
            loss.backward()
            total += float(loss.detach())
        loss = sum(x.sum() for x in self._temporal_terms(var).values())
        self._check_finite(loss)
        loss.backward()
        return total + float(loss.detach())

    @staticmethod
    def _check_finite(loss: torch.Tensor) -> None:
        if not torch.isfinite(loss):
            raise FloatingPointError("Stage 3: non-finite energy; the optimisation diverged (inputs were finite)")

    # ------------------------------------------------------------------ outputs
    def scene_vertices(self) -> np.ndarray:
        """(T, N, 3) deformed scenes over the input topology; only moved vertices differ from the rest."""
        s = self.scene
        out = np.broadcast_to(s.input_vertices, (self.T, *s.input_vertices.shape)).copy()
        mapped = np.flatnonzero(s.vertex_map >= 0)
        for t, frame in enumerate(self.frames):
            if not frame.displaced:
                continue
            r = frame.region
            slot = r.slot[s.vertex_map[mapped]]
            m = slot >= 0
            ids = mapped[m]
            out[t, ids] += frame.moved[slot[m]] - s.vertices[s.vertex_map[ids]]
        return out

    def frame_stats(self, verts: np.ndarray) -> dict[str, np.ndarray]:
        """(T,) n_colliding (normal test against the last refreshed nearest points), n_flipped,
        max_displacement of the current state, for the bodies verts (T, V, 3)."""
        f = self.scene.faces
        n_col = np.zeros(self.T, dtype=np.int64)
        n_flip = np.zeros(self.T, dtype=np.int64)
        max_disp = np.zeros(self.T)
        for t, frame in enumerate(self.frames):
            pen = self.pen[t]
            if pen is not None:
                n_col[t] = int(collides(verts[t][pen.ids.numpy()], pen.points.double().numpy(),
                                        pen.normals.double().numpy()).sum())
            if frame.displaced:
                r = frame.region
                tri = f[r.moving_face_ids]
                rest = face_normals(self.scene.vertices, tri)
                uniq, inv = np.unique(tri.ravel(), return_inverse=True)
                now = face_normals(frame.positions(uniq), inv.reshape(-1, 3))
                n_flip[t] = int((np.einsum("ij,ij->i", rest, now) <= 0).sum())
                max_disp[t] = float(np.linalg.norm(frame.moved - self.scene.vertices[r.movable_ids], axis=1).max())
        return {"n_colliding": n_col, "n_flipped": n_flip, "max_displacement": max_disp}


@dataclass
class _Targets:
    """Nearest deformed-scene points of some body vertices of one frame: ids (R,) long body vertices
    (E_un's contacts, or E_pen's candidates within pen_radius); points, normals: (R, 3) their nearest
    scene points and the unit normals there."""

    ids: torch.Tensor
    points: torch.Tensor
    normals: torch.Tensor


# ----------------------------------------------------------------------------- entry point
def run_stage3(
    stage2: Stage2Result | BodyParams,
    keypoints,
    contact_probs,
    scene_cam: SceneMesh,
    K,
    dist,
    body_model: BodyModel,
    config: Stage3Config | None = None,
    stage2_config: Stage2Config | None = None,
    hits: list[FrameHits] | None = None,
    segmenter: DeformableSegmenter | None = None,
) -> Stage3Result:
    """Stage 3 on a sequence of T frames, everything in the camera frame.

    stage2: a Stage2Result (its params and hits are used) or BodyParams (T, ...) to start from.
    keypoints: (T, 25, 3) BODY_25 (u, v, confidence). contact_probs: (T, V) body-contact probabilities.
    scene_cam: the rest scene in the camera frame. K: (3, 3); dist: (5,) or None.
    body_model: the model of the parameters (V vertices). config: Stage3Config.
    stage2_config: the Stage-2 settings E2 is built from (weights, robustifier scales, contact
        threshold, optimised joints, nearest-point kind); default Stage2Config().
    hits: T FrameHits for E_obs when ``stage2`` is BodyParams (None: no E_obs; every contact vertex
        goes to E_un); must be None when ``stage2`` is a Stage2Result.
    segmenter: which scene vertices are deformable (default: ``scene_cam.deformable``).
    Deterministic: same inputs and config, same result.
    """
    start = time.perf_counter()
    if isinstance(stage2, Stage2Result):
        if hits is not None:
            raise ValueError("hits: pass None with a Stage2Result (its own hits are used)")
        params, hits = stage2.params, stage2.hits
    elif isinstance(stage2, BodyParams):
        params = stage2
    else:
        raise TypeError(f"stage2: expected a Stage2Result or BodyParams, got {type(stage2).__name__}")
    pb = Stage3Problem(params, keypoints, contact_probs, scene_cam, K, dist, body_model, config, stage2_config,
                       hits, segmenter)
    cfg = pb.cfg
    t_prepare = time.perf_counter() - start

    var = pb.variables()
    groups = [{"params": var.trainable(), "lr": cfg.lr}]
    if cfg.optimize_shape:
        groups.append({"params": [var.shape], "lr": cfg.shape_lr})
    opt = torch.optim.Adam(groups)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.lr_step, gamma=cfg.lr_gamma)
    shape_lo, shape_hi = body_model.shape_bounds
    # A sequence Stage 2 could not place (no usable hit in any frame) has no contact to deform the
    # scene with or to refine the pose against: it is left as it came.
    placed = not pb.fallback.all()
    iterations = cfg.iterations if placed else 0
    history = np.zeros(iterations)
    t_arap = 0.0
    t_loop = time.perf_counter()
    for it in range(iterations):
        if it % cfg.arap_every == 0:
            t0 = time.perf_counter()
            pb.update_scene(var)
            t_arap += time.perf_counter() - t0
        opt.zero_grad(set_to_none=True)
        history[it] = pb.backward(var, refresh=it % cfg.arap_every != 0 and it % cfg.nearest_every == 0)
        opt.step()
        sched.step()
        if cfg.optimize_shape:
            with torch.no_grad():
                var.shape.clamp_(shape_lo, shape_hi)
    if placed and (cfg.final_arap or cfg.iterations == 0):
        t0 = time.perf_counter()
        pb.update_scene(var)
        t_arap += time.perf_counter() - t0
    t_pose = time.perf_counter() - t_loop - t_arap

    with torch.no_grad():
        losses = {k: v.detach().cpu().numpy().astype(np.float64) for k, v in pb.terms(var).items()}
        final = var.params(0, pb.T).detach()
    for f in fields(BodyParams):
        if not torch.isfinite(getattr(final, f.name)).all():
            raise FloatingPointError(f"Stage 3: non-finite {f.name} in the result")
    stats = pb.frame_stats(pb.body_vertices(var))
    scene_vertices = pb.scene_vertices()
    deformed = np.array([fr.displaced for fr in pb.frames])
    flags = []
    for t in range(pb.T):
        ft = []
        if not deformed[t]:
            ft.append("no_deformable_contact")
        if pb.n_unanchored[t]:
            ft.append("unanchored_movable_area")
        if pb.fallback[t]:
            ft.append("stage2_fallback")
        flags.append(ft)
    regions = list(pb.regions.values())
    n_faces = max(len(pb.scene.faces), 1)
    diag = Stage3Diagnostics(
        n_movable=np.array([len(fr.region.movable_ids) for fr in pb.frames]),
        n_unanchored=pb.n_unanchored,
        n_controls=np.array(pb.control_log, dtype=np.int64),
        arap_iterations=np.array(pb.arap_log, dtype=np.int64),
        n_colliding=stats["n_colliding"],
        n_flipped=stats["n_flipped"],
        flipped_fraction=stats["n_flipped"] / n_faces,
        max_displacement=stats["max_displacement"],
        losses=losses,
        history=history,
        solver_builds=sum(r.builds for r in regions),
        solver_reuses=sum(r.reuses for r in regions),
        n_clean_faces_removed=pb.scene.n_faces_removed,
        timings=Stage3Timings(prepare=t_prepare, arap=t_arap, pose=t_pose, total=time.perf_counter() - start,
                              n_frames=pb.T),
    )
    return Stage3Result(params=final, scene_vertices=scene_vertices, deformed=deformed, flags=flags,
                        diagnostics=diag)
