"""Raycast contact estimation of Stage 2 (paper section 3.3.1).

For each frame: the contact vertices of the Stage-1 body are projected into the
image and kept when they land inside the image and the person mask; a camera
ray through each kept vertex is cast into the rest scene (camera frame) keeping
every hit along the ray; one hit per ray is chosen; DBSCAN drops stray hits.

Choosing the hit. The ray through the undistorted pixel of a vertex is the ray
through the vertex itself, so rays are cast along ``v / |v|`` (exact, no
iterative undistortion). Along that ray the Stage-1 body is ray-cast too, to
count the body surfaces crossed before the vertex (a z-buffer with depth
layers). The count is invariant under the depth ambiguity (scaling the body
about the camera centre keeps every crossing on its ray), so it is reliable
even though the Stage-1 depth is not:

* 0 crossings (the vertex is seen) or 1 (it is the back of the first body part
  the ray enters, e.g. a buttock seen through the thigh): no scene surface can
  lie between the camera and the vertex — it would hide the body (the pixel is
  in the mask) or sit inside it — so the front-most scene hit is the contact
  (the paper's rule). These are the "direct" rays.
* 2 or more crossings: the ray leaves the body and re-enters it (a thigh seen
  through a gap behind the shin); scene surfaces in that gap are legitimate, so
  the front-most hit may be a surface in the gap rather than the contact. Such
  a ray takes the hit whose depth ratio (hit distance / Stage-1 vertex distance)
  is nearest the frame's ratio s* measured on the kept direct hits; s* is the
  depth correction Stage 2 is after, and it is nearly common to all contacts
  (a frame without direct hits uses the sequence's s*).

Denoising. DBSCAN (paper: eps = 0.5, MinPts = 50) on the direct hits, then the
dense cluster nearest the camera, among those not too small, is kept (the
reference rule) together with any other dense cluster whose median depth ratio
agrees with it. The extension keeps
contact regions that are far apart on the body but equally consistent with one
depth correction (seat and floor under the feet), which the paper's wide eps
kept implicitly; small clusters and clusters at another depth (rays grazing past
the body onto a wall behind it) are dropped. Stage 2 also passes the depth ratios
a body of the model can have (its ``rescale_range``): a cluster outside them is never
chosen. Mislabelled contacts on the front of a seated body see the wall behind it, nearer
the camera than the seat hidden under the thighs, and their ratio (1.7 on a ``quick``
sofa at a 5 % label flip rate) made every frame of the sequence fall back. See
:class:`RaycastConfig` for the defaults in metres.

Shapes: T frames, V body vertices, F body faces, N scene vertices, H x W image,
R rays of a frame, M kept hits of a frame.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
import torch
from scipy.spatial import cKDTree

from mcd.camera import project_points, world_to_camera_points
from mcd.config import DictConfig, bounds
from mcd.geometry.cluster import dbscan
from mcd.geometry.mesh import check_mesh
from mcd.geometry.nearest import NearestResult, PointIndex, ScenePoints
from mcd.geometry.raycast import MeshRaycaster, RayHits
from mcd.io.structures import SceneMesh
from mcd.tolerances import MIN_PROJECT_DEPTH, RAYCAST_BODY_LAYER_TOL, RAYCAST_DUPLICATE_HIT_TOL

__all__ = [
    "FRAME_STATUSES",
    "RaycastConfig",
    "FrameHits",
    "empty_hits",
    "SceneIndex",
    "world_to_camera_scene",
    "raycast_frame",
    "raycast_contacts",
]

#: Outcome of a frame, in funnel order; every status but "ok" makes Stage 2 fall back for that frame.
FRAME_STATUSES = ("ok", "no_mask", "no_contacts", "no_visible_contacts", "no_hits", "all_filtered",
                  "temporal_outlier", "implausible_scale")

_NEAREST_KINDS = ("surface", "vertices")


@dataclass(frozen=True)
class RaycastConfig(DictConfig):
    """Raycast contact estimation settings (metres).

    contact_threshold: body vertices with contact probability >= this are contacts (paper, POSA: 0.5).
    dbscan_eps: DBSCAN radius, 0.1 m. The paper's 0.5 was chosen for hits of SMPL-X contacts in metres,
        where it bridges a whole seated body; with the depth-ratio rule below keeping separate contact
        regions, the radius only has to bridge neighbouring hits inside one region (the body's vertex
        spacing, 1-4 cm for Anny full/low, stretched where rays meet the surface obliquely) with
        margin, and 0.1 m still separates hits that graze past the body onto surfaces behind it.
    dbscan_density: MinPts = this fraction of the median number of hits within eps of a hit (0.25):
        a hit is core when its neighbourhood is at least a quarter as dense as a typical hit's. The
        paper's 50 (eps 0.5 m, a few hundred in-mask SMPL-X hits, most within 0.5 m of each other) is
        a similar fraction; measuring the density on the hits themselves keeps the test independent of
        the body mesh's resolution and of how much of the contact region the mask shows. A cluster
        therefore holds MinPts hits or more (the reference code's ">= 50 hits").
    min_points_floor: lower bound on MinPts, 3.
    min_cluster_fraction: the cluster nearest the camera is chosen among those holding at least this
        fraction of the frame's direct hits, 0.1 (the paper's "drops small clusters"; the reference
        code's 50 hits are about a tenth of its in-mask hits). A few hits on a table in front of a
        foot that a degraded mask or a Stage-1 pose error lets through must not outvote the contacts.
    sequence_ratio_tolerance: in a sequence, the reference cluster is sought first among the large clusters
        whose depth ratio is within this relative amount of the sequence's ratio: 0.1, the spread of
        Stage 1's per-frame depth errors (a 0.3 m spread at 3 m) rather than of one frame's contacts.
    sequence_reject_tolerance: failing that, among those within this relative amount, 0.2; a frame whose
        large clusters all lie farther from the sequence's ratio keeps none (rays that left the body
        through a mislabelled contact onto a wall behind; on a generated bed sequence such a frame had
        ratio 1.7 against the sequence's 1.0 and pulled the body 1.4 m back).
    depth_ratio_tolerance: a cluster (or a ray through a body gap) is consistent with the kept cluster when
        its depth ratio differs by at most this relative amount: 0.05, i.e. about 15 cm at 3 m, wide
        enough for the spread of the ratio over a body-sized contact set under a translation error.
    layer_tolerance: body crossings within this distance (m) before the vertex count as the vertex
        itself (its own faces); the constant ``RAYCAST_BODY_LAYER_TOL``.
    """

    contact_threshold: float = field(default=0.5, metadata=bounds(0.0, 1.0, lo_open=True))
    dbscan_eps: float = field(default=0.1, metadata=bounds(0.0, lo_open=True))
    dbscan_density: float = field(default=0.25, metadata=bounds(0.0, lo_open=True))
    min_points_floor: int = field(default=3, metadata=bounds(1))
    min_cluster_fraction: float = field(default=0.1, metadata=bounds(0.0, 1.0))
    sequence_ratio_tolerance: float = field(default=0.1, metadata=bounds(0.0, lo_open=True))
    sequence_reject_tolerance: float = field(default=0.2, metadata=bounds(0.0, lo_open=True))
    depth_ratio_tolerance: float = field(default=0.05, metadata=bounds(0.0, lo_open=True))
    layer_tolerance: float = field(default=RAYCAST_BODY_LAYER_TOL, metadata=bounds(0.0, lo_open=True))


@dataclass
class FrameHits:
    """The scene contacts of one frame (camera frame).

    points: (M, 3) chosen ray hits on the rest scene; face_ids: (M,) int64 scene faces hit;
    vertex_ids: (M,) int64 body vertices whose rays gave them; pixels: (M, 2) their distorted pixels;
    depth_ratio: (M,) hit distance / Stage-1 vertex distance (> 1: the body must move away);
    through_gap: (M,) bool, the ray crossed a gap in the body (2+ crossings) and its hit was chosen by
    the depth ratio instead of as the front-most one.
    status: one of ``FRAME_STATUSES``; ``ok`` when M > 0.
    counts: the funnel, number of vertices/rays at each step: contacts, in_image, in_mask, hit,
    direct (hit with < 2 body crossings), clustered (kept after DBSCAN), gap_kept; plus
    min_points and n_clusters of the DBSCAN run, and sequence_ratio (1 when the gap rays were
    matched against the sequence's depth ratio, the frame having no direct hit of its own).
    """

    points: np.ndarray
    face_ids: np.ndarray
    vertex_ids: np.ndarray
    pixels: np.ndarray
    depth_ratio: np.ndarray
    through_gap: np.ndarray
    status: str
    counts: dict[str, int]

    @property
    def usable(self) -> bool:
        return self.status == "ok"

    @property
    def n_hits(self) -> int:
        return len(self.vertex_ids)


def empty_hits(status: str, counts: dict[str, int]) -> FrameHits:
    """No hits, with the reason ``status`` (a FRAME_STATUSES entry other than "ok")."""
    return FrameHits(points=np.zeros((0, 3)), face_ids=np.zeros(0, np.int64), vertex_ids=np.zeros(0, np.int64),
                     pixels=np.zeros((0, 2)), depth_ratio=np.zeros(0), through_gap=np.zeros(0, bool),
                     status=status, counts=counts)


def world_to_camera_scene(scene: SceneMesh, world_to_camera) -> SceneMesh:
    """The scene mesh moved into the OpenCV camera frame (faces, labels and parts unchanged).

    world_to_camera: (4, 4) rigid transform. A rigid motion keeps the face orientation.
    """
    if not isinstance(scene, SceneMesh):
        raise TypeError(f"scene: expected a SceneMesh, got {type(scene).__name__}")
    vertices = world_to_camera_points(np.asarray(scene.vertices, np.float64), np.asarray(world_to_camera, np.float64))
    return SceneMesh(vertices=vertices, faces=scene.faces, labels=scene.labels, label_names=scene.label_names,
                     deformable=scene.deformable, part_ids=scene.part_ids)


class SceneIndex:
    """Spatial indices of one rest scene mesh in the camera frame; build once, query per frame.

    vertices: (N, 3); faces: (F, 3). Holds a BVH for the multi-hit ray casts and for closest points on
    the surface (the same Open3D structure), and with ``nearest="vertices"`` a KD-tree over the
    vertices. ``nearest`` picks what :meth:`nearest` returns for the unseen-contact term:
    "surface" (closest point on the triangles; exact on coarse meshes whose flat faces hold few
    vertices) or "vertices" (the paper's one-sided Chamfer to the nearest scene vertex).
    build_seconds: time spent building the indices.
    """

    def __init__(self, vertices, faces, nearest: str = "surface"):
        if nearest not in _NEAREST_KINDS:
            raise ValueError(f"nearest: expected one of {_NEAREST_KINDS}, got {nearest!r}")
        start = time.perf_counter()
        self.vertices, self.faces = check_mesh(vertices, faces)
        self.raycaster = MeshRaycaster(self.vertices, self.faces)
        # Open3D builds its BVH at the first query: make that happen here, inside the one-off cost.
        self.raycaster.first_hit(self.vertices[:1] - 1.0, np.ones((1, 3)))
        self.nearest_kind = nearest
        self._points = PointIndex(self.vertices) if nearest == "vertices" else None
        self.build_seconds = time.perf_counter() - start

    @classmethod
    def from_scene(cls, scene_cam: SceneMesh, nearest: str = "surface") -> "SceneIndex":
        """Index a camera-frame SceneMesh (see :func:`world_to_camera_scene`)."""
        if not isinstance(scene_cam, SceneMesh):
            raise TypeError(f"scene_cam: expected a SceneMesh, got {type(scene_cam).__name__}")
        return cls(scene_cam.vertices, scene_cam.faces, nearest=nearest)

    def nearest(self, queries: np.ndarray) -> ScenePoints:
        """Nearest scene points (surface or vertices, see the class docstring) of (Q, 3) queries."""
        q = np.ascontiguousarray(queries, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 3:
            raise ValueError(f"queries: expected shape (Q, 3), got {q.shape}")
        if self._points is not None:
            near = self._points.query(q) if len(q) else NearestResult(np.zeros(0), np.zeros(0, np.int64))
            return ScenePoints(points=self._points.points[near.indices], normals=None, distances=near.distances)
        if len(q) == 0:
            return ScenePoints(points=np.zeros((0, 3)), normals=np.zeros((0, 3)), distances=np.zeros(0))
        out = self.raycaster.scene.compute_closest_points(o3d.core.Tensor(q.astype(np.float32)))
        points = out["points"].numpy().astype(np.float64)
        return ScenePoints(points=points, normals=out["primitive_normals"].numpy().astype(np.float64),
                           distances=np.linalg.norm(points - q, axis=1))


def _min_points(points: np.ndarray, config: RaycastConfig) -> int:
    """DBSCAN's MinPts for (M, 3) hits: a fraction of the median neighbour count within eps (self included)."""
    counts = cKDTree(points).query_ball_point(points, config.dbscan_eps, return_length=True)
    return max(config.min_points_floor, int(math.ceil(config.dbscan_density * float(np.median(counts)))))


def _select_clusters(points: np.ndarray, ratio: np.ndarray, config: RaycastConfig, min_points: int,
                     sequence_ratio: float | None,
                     ratio_range: tuple[float, float] | None = None) -> tuple[np.ndarray, int]:
    """(M,) bool hits kept by DBSCAN and the cluster rule, and the number of clusters.

    Clusters whose depth ratio lies outside ``ratio_range`` (when given) ask for a body size no
    shape has: they are rays past mislabelled vertices onto the scene behind, and are never chosen.
    The reference cluster is the one nearest the camera among the large ones, preferring those whose
    depth ratio agrees with sequence_ratio (within ``sequence_ratio_tolerance``) when given, else those
    within ``sequence_reject_tolerance``, else none; every dense cluster whose ratio agrees with the
    reference's is kept with it.
    """
    labels = dbscan(points, config.dbscan_eps, min_points)
    n_clusters = int(labels.max()) + 1 if len(labels) else 0
    dist = np.linalg.norm(points, axis=1)
    sizes = np.bincount(labels[labels >= 0], minlength=n_clusters)
    ratios = [float(np.median(ratio[labels == c])) for c in range(n_clusters)]
    dense = [c for c in range(n_clusters) if sizes[c] >= min_points]
    large = [c for c in dense if sizes[c] >= config.min_cluster_fraction * len(points)]
    if ratio_range is not None:
        large = [c for c in large if ratio_range[0] <= ratios[c] <= ratio_range[1]]
    if sequence_ratio is not None:
        def within(tolerance):
            return [c for c in large if abs(ratios[c] - sequence_ratio) <= tolerance * sequence_ratio]

        large = within(config.sequence_ratio_tolerance) or within(config.sequence_reject_tolerance)
    kept = np.zeros(len(points), dtype=bool)
    if not large:
        return kept, n_clusters
    front = min(large, key=lambda c: float(np.median(dist[labels == c])))
    ref = ratios[front]
    for c in dense:
        if abs(ratios[c] - ref) <= config.depth_ratio_tolerance * ref:
            kept |= labels == c
    return kept, n_clusters


def _body_crossings(body_hits: RayHits, t_vertex: np.ndarray, tolerance: float) -> np.ndarray:
    """(R,) number of body surfaces each ray crosses before its vertex (hits sorted by ray, then depth)."""
    r, t = body_hits.ray_ids, body_hits.t
    new = np.r_[True, (r[1:] != r[:-1]) | (t[1:] - t[:-1] > RAYCAST_DUPLICATE_HIT_TOL)] if len(r) else np.zeros(0, bool)
    before = new & (t < t_vertex[r] - tolerance)
    return np.bincount(r[before], minlength=len(t_vertex))


def _check_frame_inputs(vertices, faces, contact_probs, person_mask, K, dist):
    v = np.asarray(vertices.detach().cpu() if isinstance(vertices, torch.Tensor) else vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices: expected shape (V, 3), got {v.shape}")
    if not np.isfinite(v).all():
        raise ValueError("vertices: contain non-finite values")
    f = np.asarray(faces.detach().cpu() if isinstance(faces, torch.Tensor) else faces)
    p = np.asarray(contact_probs.detach().cpu() if isinstance(contact_probs, torch.Tensor) else contact_probs,
                   dtype=np.float64)
    if p.shape != (len(v),):
        raise ValueError(f"contact_probs: expected shape ({len(v)},) (V,), got {p.shape}")
    m = np.asarray(person_mask)
    if m.ndim != 2 or m.dtype != bool:
        raise ValueError(f"person_mask: expected a (H, W) bool array, got shape {m.shape} dtype {m.dtype}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K: expected shape (3, 3), got {K.shape}")
    dist = None if dist is None else np.asarray(dist, dtype=np.float64).reshape(-1)
    if dist is not None and dist.shape != (5,):
        raise ValueError(f"dist: expected shape (5,) = (k1, k2, p1, p2, k3), got {dist.shape}")
    return v, f, p, m, K, dist


@dataclass
class _Cast:
    """The rays of one frame before hit selection: status (a FRAME_STATUSES entry, "ok" = go on),
    counts, the in-mask contact ids (R,), their pixels (R, 2) and distances t_vertex (R,), the
    scene hits, and direct (R,) bool: hit and fewer than 2 body crossings."""

    status: str
    counts: dict[str, int]
    ids: np.ndarray | None = None
    uv: np.ndarray | None = None
    t_vertex: np.ndarray | None = None
    hits: RayHits | None = None
    direct: np.ndarray | None = None


def _cast(v, f, probs, mask, K, dist, scene_index: SceneIndex, cfg: RaycastConfig) -> _Cast:
    counts = dict.fromkeys(("contacts", "in_image", "in_mask", "hit", "direct", "clustered", "gap_kept",
                            "min_points", "n_clusters", "sequence_ratio"), 0)
    if not mask.any():
        return _Cast("no_mask", counts)
    ids = np.flatnonzero(probs >= cfg.contact_threshold)
    counts["contacts"] = len(ids)
    if len(ids) == 0:
        return _Cast("no_contacts", counts)

    H, W = mask.shape
    pts = v[ids]
    uv = project_points(pts, K, dist)
    px = np.rint(uv).astype(np.int64)
    in_image = (pts[:, 2] > MIN_PROJECT_DEPTH) & (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
    counts["in_image"] = int(in_image.sum())
    seen = np.zeros(len(ids), dtype=bool)
    seen[in_image] = mask[px[in_image, 1], px[in_image, 0]]
    counts["in_mask"] = int(seen.sum())
    if not seen.any():
        return _Cast("no_visible_contacts", counts)
    ids, pts, uv = ids[seen], pts[seen], uv[seen]

    t_vertex = np.linalg.norm(pts, axis=1)
    dirs = pts / t_vertex[:, None]
    crossings = _body_crossings(MeshRaycaster(v, f).all_hits(np.zeros(3), dirs), t_vertex, cfg.layer_tolerance)
    hits = scene_index.raycaster.all_hits(np.zeros(3), dirs)
    counts["hit"] = int((hits.counts > 0).sum())
    direct = (hits.counts > 0) & (crossings < 2)
    counts["direct"] = int(direct.sum())
    if counts["hit"] == 0:
        return _Cast("no_hits", counts)
    return _Cast("ok", counts, ids, uv, t_vertex, hits, direct)


def _select(c: _Cast, cfg: RaycastConfig, sequence_ratio: float | None,
            ratio_range: tuple[float, float] | None = None) -> FrameHits:
    """One hit per ray of a cast frame (see the module docstring), denoised."""
    counts = dict(c.counts)
    if c.status != "ok":
        return empty_hits(c.status, counts)
    hits, t_vertex = c.hits, c.t_vertex
    d_rays = np.flatnonzero(c.direct)
    first = hits.ray_splits[:-1][d_rays]
    d_points, d_faces = hits.points[first], hits.face_ids[first]
    d_ratio = hits.t[first] / t_vertex[d_rays]
    kept = np.zeros(len(d_rays), dtype=bool)
    if len(d_rays):
        min_points = _min_points(d_points, cfg)
        kept, n_clusters = _select_clusters(d_points, d_ratio, cfg, min_points, sequence_ratio, ratio_range)
        counts["min_points"], counts["n_clusters"], counts["clustered"] = min_points, n_clusters, int(kept.sum())
    if kept.any():
        s_star = float(np.median(d_ratio[kept]))
    elif sequence_ratio is not None:
        s_star = float(sequence_ratio)
        counts["sequence_ratio"] = 1
    else:
        # No front-most hit to trust, hence no depth ratio to match the gap rays against.
        return empty_hits("all_filtered", counts)

    ray_ids, points, faces_hit, ratio = [d_rays[kept]], [d_points[kept]], [d_faces[kept]], [d_ratio[kept]]
    gap_rays = np.flatnonzero((hits.counts > 0) & ~c.direct)
    if len(gap_rays):
        sel = np.isin(hits.ray_ids, gap_rays)
        r_ids = hits.ray_ids[sel]
        err = np.abs(hits.t[sel] / t_vertex[r_ids] - s_star)
        # Per gap ray: the hit whose ratio is nearest s*, if within tolerance.
        order = np.lexsort((err, r_ids))
        first_of = np.r_[True, r_ids[order][1:] != r_ids[order][:-1]]
        best = np.flatnonzero(sel)[order[first_of]]
        ok = np.abs(hits.t[best] / t_vertex[hits.ray_ids[best]] - s_star) <= cfg.depth_ratio_tolerance * s_star
        best = best[ok]
        counts["gap_kept"] = len(best)
        ray_ids.append(hits.ray_ids[best])
        points.append(hits.points[best])
        faces_hit.append(hits.face_ids[best])
        ratio.append(hits.t[best] / t_vertex[hits.ray_ids[best]])
    if not kept.any() and counts["gap_kept"] < cfg.min_points_floor:
        return empty_hits("all_filtered", counts)
    rays = np.concatenate(ray_ids)
    order = np.argsort(c.ids[rays], kind="stable")
    rays = rays[order]
    return FrameHits(
        points=np.concatenate(points)[order],
        face_ids=np.concatenate(faces_hit)[order],
        vertex_ids=c.ids[rays],
        pixels=c.uv[rays],
        depth_ratio=np.concatenate(ratio)[order],
        through_gap=~c.direct[rays],
        status="ok",
        counts=counts,
    )


def raycast_frame(vertices, faces, contact_probs, person_mask, K, dist, scene_index: SceneIndex,
                  config: RaycastConfig | None = None, sequence_ratio: float | None = None,
                  ratio_range: tuple[float, float] | None = None) -> FrameHits:
    """Scene contacts of one frame.

    vertices: (V, 3) Stage-1 body, camera frame; faces: (F, 3) body faces;
    contact_probs: (V,) per-vertex contact probability; person_mask: (H, W) bool;
    K: (3, 3); dist: (5,) or None; scene_index: the rest scene in the camera frame.
    sequence_ratio: the sequence's depth ratio (see :func:`raycast_contacts`) or None. When given,
    the reference cluster is sought first among the clusters that agree with it, and a frame with
    no kept direct hit matches its gap rays against it (it then needs ``min_points_floor`` of them,
    and its counts carry ``sequence_ratio`` = 1); without it such a frame is "all_filtered".
    ratio_range: (lo, hi) depth ratios a contact cluster may have (e.g. Stage 2's ``rescale_range``);
    clusters outside it are not chosen. None: any.
    """
    if not isinstance(scene_index, SceneIndex):
        raise TypeError(f"scene_index: expected a SceneIndex, got {type(scene_index).__name__}")
    cfg = RaycastConfig() if config is None else config
    v, f, probs, mask, K, dist = _check_frame_inputs(vertices, faces, contact_probs, person_mask, K, dist)
    return _select(_cast(v, f, probs, mask, K, dist, scene_index, cfg), cfg, sequence_ratio, ratio_range)


def raycast_contacts(vertices, faces, contact_probs, person_masks, K, dist, scene_index: SceneIndex,
                     config: RaycastConfig | None = None,
                     ratio_range: tuple[float, float] | None = None) -> list[FrameHits]:
    """Scene contacts of T frames.

    Two rounds over the cast rays: each frame alone (the paper's rule), then again with the
    sequence's depth ratio, the median over frames of their kept direct hits' ratios. Stage 1's depth
    error comes mostly from the body size, which the sequence shares, so a frame whose nearest
    cluster disagrees with the others (mislabelled contacts of a lifted foot hitting a table in
    front) takes the nearest cluster that agrees, and a frame whose contacts are seen only through
    body gaps gets a ratio to match them against.

    vertices: (T, V, 3) Stage-1 bodies, camera frame; faces: (F, 3); contact_probs: (T, V);
    person_masks: (T, H, W) bool; K: (3, 3); dist: (5,) or None. ratio_range: see :func:`raycast_frame`.
    """
    if not isinstance(scene_index, SceneIndex):
        raise TypeError(f"scene_index: expected a SceneIndex, got {type(scene_index).__name__}")
    if len(vertices) != len(contact_probs) or len(vertices) != len(person_masks):
        raise ValueError(f"vertices, contact_probs, person_masks: expected T frames each, got "
                         f"{len(vertices)}, {len(contact_probs)}, {len(person_masks)}")
    cfg = RaycastConfig() if config is None else config
    casts = []
    for t in range(len(vertices)):
        v, f, probs, mask, K_np, dist_np = _check_frame_inputs(vertices[t], faces, contact_probs[t],
                                                               person_masks[t], K, dist)
        casts.append(_cast(v, f, probs, mask, K_np, dist_np, scene_index, cfg))
    alone = [_select(c, cfg, None, ratio_range) for c in casts]
    ratios = [float(np.median(h.depth_ratio[~h.through_gap])) for h in alone if (~h.through_gap).any()]
    if not ratios:
        return alone
    sequence_ratio = float(np.median(ratios))
    return [_select(c, cfg, sequence_ratio, ratio_range) for c in casts]
