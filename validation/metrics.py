"""Evaluation metrics of the paper (section 4), the extras only synthetic ground truth allows
(scene deformation error, contact precision and recall, scene-hit error), and the point-to-surface
distance that replaces V2V between bodies of different topologies (external results).

Inputs in metres (NumPy or torch; torch is detached), outputs in millimetres.
Shapes: T frames, J joints, V body vertices, N scene vertices, F faces.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mcd.geometry import InsideIndex, SurfaceIndex, similarity_procrustes

__all__ = [
    "PointError",
    "point_error",
    "pje",
    "v2v",
    "pa_pje",
    "pa_v2v",
    "SurfaceError",
    "point_to_surface_v2v",
    "PoseMetrics",
    "pose_metrics",
    "NonCollision",
    "non_collision",
    "DeformationError",
    "scene_deformation_error",
    "ContactScores",
    "contact_precision_recall",
    "hit_error",
    "DEFORMED_REGION_THRESHOLD",
]

M_TO_MM = 1000.0
#: Scene vertices that ground truth displaces by more than this (m) form the "deformed region".
DEFORMED_REGION_THRESHOLD = 0.005


def _np(x, name: str) -> np.ndarray:
    a = np.asarray(x.detach().cpu() if isinstance(x, torch.Tensor) else x, dtype=np.float64)
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains non-finite values")
    return a


def _frames_of_points(x, name: str) -> np.ndarray:
    a = _np(x, name)
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (T, P, 3) or (P, 3), got {a.shape}")
    return a


def _pair(pred, gt, what: str) -> tuple[np.ndarray, np.ndarray]:
    p, g = _frames_of_points(pred, f"pred_{what}"), _frames_of_points(gt, f"gt_{what}")
    if p.shape != g.shape:
        raise ValueError(f"pred_{what}: expected the ground truth's shape {g.shape}, got {p.shape}")
    return p, g


# ----------------------------------------------------------------------------- pose errors
@dataclass
class PointError:
    """mean_mm: mean Euclidean error over all frames and points; per_frame_mm: (T,);
    per_point_mm: (T, P)."""

    mean_mm: float
    per_frame_mm: np.ndarray
    per_point_mm: np.ndarray


def point_error(pred, gt, procrustes: bool = False) -> PointError:
    """Mean per-point error in mm; with procrustes, after a per-frame similarity alignment
    (scale, rotation, translation) of pred onto gt.

    pred, gt: (T, P, 3) or (P, 3) metres, corresponding points.
    """
    p, g = _pair(pred, gt, "points")
    if procrustes:
        p = similarity_procrustes(p, g).aligned
    err = np.linalg.norm(p - g, axis=-1) * M_TO_MM
    return PointError(mean_mm=float(err.mean()), per_frame_mm=err.mean(axis=1), per_point_mm=err)


def pje(pred_joints, gt_joints) -> PointError:
    """Mean per-joint position error (mm). pred_joints, gt_joints: (T, J, 3)."""
    return point_error(pred_joints, gt_joints)


def v2v(pred_vertices, gt_vertices) -> PointError:
    """Mean vertex-to-vertex error (mm). pred_vertices, gt_vertices: (T, V, 3)."""
    return point_error(pred_vertices, gt_vertices)


def pa_pje(pred_joints, gt_joints) -> PointError:
    """PJE after per-frame similarity Procrustes (p.PJE of the paper). (T, J, 3) each."""
    return point_error(pred_joints, gt_joints, procrustes=True)


def pa_v2v(pred_vertices, gt_vertices) -> PointError:
    """V2V after per-frame similarity Procrustes (p.V2V of the paper). (T, V, 3) each."""
    return point_error(pred_vertices, gt_vertices, procrustes=True)


@dataclass
class SurfaceError:
    """Symmetric point-to-surface distance between two meshes per frame, mm.

    mean_mm: mean over frames of per_frame_mm; per_frame_mm: (T,) the mean of pred_to_gt_mm and
    gt_to_pred_mm; pred_to_gt_mm: (T,) mean distance of the predicted vertices to the ground-truth
    surface; gt_to_pred_mm: (T,) mean distance of the ground-truth vertices to the predicted surface.
    """

    mean_mm: float
    per_frame_mm: np.ndarray
    pred_to_gt_mm: np.ndarray
    gt_to_pred_mm: np.ndarray


def _mesh_frames(vertices, faces, name: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """T (vertices (V_t, 3), faces (F_t, 3)) pairs from (T, V, 3) / (V, 3) vertices with shared (F, 3)
    faces, or from lists of T per-frame arrays (a topology that changes from frame to frame)."""
    per_frame = isinstance(vertices, (list, tuple))
    verts = [_np(v, f"{name}_vertices[{t}]") for t, v in enumerate(vertices)] if per_frame else list(
        _frames_of_points(vertices, f"{name}_vertices"))
    faces_t = list(faces) if isinstance(faces, (list, tuple)) else [faces] * len(verts)
    if len(faces_t) != len(verts):
        raise ValueError(f"{name}_faces: expected one (F, 3) array per frame ({len(verts)}), got {len(faces_t)}")
    out = []
    for t, (v, f) in enumerate(zip(verts, faces_t)):
        f = np.asarray(f)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or not len(f):
            raise ValueError(f"{name} mesh of frame {t}: expected vertices (V, 3) and at least one face (F, 3), "
                             f"got {v.shape} and {f.shape}")
        out.append((v, f))
    return out


def point_to_surface_v2v(pred_vertices, pred_faces, gt_vertices, gt_faces) -> SurfaceError:
    """V2V without a vertex correspondence: per frame, the mean of (the predicted vertices' mean distance
    to the ground-truth surface) and (the ground-truth vertices' mean distance to the predicted surface), mm.

    Zero for any tessellation of the same surface; a plane shifted along its normal by d gives d. Symmetric,
    so a partial body (a missing limb) is not scored as perfect.
    pred_vertices: (T, V, 3) or (V, 3), or a list of T (V_t, 3) arrays; pred_faces: (F, 3), or a list of
    T (F_t, 3) arrays; the same for gt_vertices, gt_faces. Closest points: Open3D's BVH
    (mcd.geometry.SurfaceIndex, float32: sub-micrometre at room scale).
    """
    pred, gt = _mesh_frames(pred_vertices, pred_faces, "pred"), _mesh_frames(gt_vertices, gt_faces, "gt")
    if len(pred) != len(gt):
        raise ValueError(f"pred_vertices: expected the ground truth's {len(gt)} frames, got {len(pred)}")
    to_gt = np.array([SurfaceIndex(gv, gf).closest(pv).distances.mean() for (pv, _), (gv, gf) in zip(pred, gt)])
    to_pred = np.array([SurfaceIndex(pv, pf).closest(gv).distances.mean() for (pv, pf), (gv, _) in zip(pred, gt)])
    per_frame = 0.5 * (to_gt + to_pred) * M_TO_MM
    return SurfaceError(mean_mm=float(per_frame.mean()), per_frame_mm=per_frame, pred_to_gt_mm=to_gt * M_TO_MM,
                        gt_to_pred_mm=to_pred * M_TO_MM)


@dataclass
class PoseMetrics:
    """The paper's four pose metrics, mm."""

    pje_mm: float
    v2v_mm: float
    pa_pje_mm: float
    pa_v2v_mm: float


def pose_metrics(pred_joints, gt_joints, pred_vertices, gt_vertices) -> PoseMetrics:
    """PJE, V2V, PA-PJE, PA-V2V in mm. Joints (T, J, 3), vertices (T, V, 3)."""
    return PoseMetrics(
        pje_mm=pje(pred_joints, gt_joints).mean_mm,
        v2v_mm=v2v(pred_vertices, gt_vertices).mean_mm,
        pa_pje_mm=pa_pje(pred_joints, gt_joints).mean_mm,
        pa_v2v_mm=pa_v2v(pred_vertices, gt_vertices).mean_mm,
    )


# ----------------------------------------------------------------------------- collisions
@dataclass
class NonCollision:
    """score_pct: % of body vertices outside the scene, over all frames; per_frame_pct: (T,);
    inside: (T, V) bool, vertices inside the scene; penetration_mm: (T, V) depth below the
    surface (0 outside); max_penetration_mm: the deepest over all frames."""

    score_pct: float
    per_frame_pct: np.ndarray
    inside: np.ndarray
    penetration_mm: np.ndarray
    max_penetration_mm: float


def non_collision(body_vertices, scene_vertices, scene_faces, part_ids=None) -> NonCollision:
    """Non-collision score: the percentage of body vertices outside a closed scene mesh.

    body_vertices: (T, V, 3) or (V, 3).
    scene_vertices: (N, 3) static scene, or (T, N, 3) per-frame deformed scene (same faces).
    scene_faces: (F, 3). part_ids: optional (N,) int, one closed surface per id.
    Exact inside test by ray-crossing parity (mcd.geometry.InsideIndex).
    """
    body = _frames_of_points(body_vertices, "body_vertices")
    scene = _np(scene_vertices, "scene_vertices")
    if scene.ndim == 2:
        scenes = [scene] * len(body)
    elif scene.ndim == 3 and len(scene) == len(body):
        scenes = list(scene)
    else:
        raise ValueError(f"scene_vertices: expected (N, 3) or ({len(body)}, N, 3), got {scene.shape}")
    inside = np.zeros(body.shape[:2], dtype=bool)
    depth = np.zeros(body.shape[:2])
    index = None
    for t, sv in enumerate(scenes):
        if index is None or scene.ndim == 3:  # a static scene is indexed once
            index = InsideIndex(sv, scene_faces, part_ids=part_ids)
        inside[t] = index.contains(body[t])
        if inside[t].any():
            depth[t, inside[t]] = np.maximum(-index.signed_distance(body[t][inside[t]]), 0.0) * M_TO_MM
    outside = ~inside
    return NonCollision(score_pct=float(100.0 * outside.mean()), per_frame_pct=100.0 * outside.mean(axis=1),
                        inside=inside, penetration_mm=depth, max_penetration_mm=float(depth.max()))


# ----------------------------------------------------------------------------- scene deformation
@dataclass
class DeformationError:
    """Per-vertex distance between predicted and ground-truth deformed scenes.

    all_mm: mean over all vertices and frames. region_mm: mean over the (frame, vertex)
    pairs that ground truth displaces by more than the threshold; None when there are none.
    per_vertex_mm: (T, N) errors, for error maps. region_mask: (T, N) bool. n_region: its count.
    gt_displacement_mm: (T, N) ground-truth displacement from the rest scene.
    """

    all_mm: float
    region_mm: float | None
    per_vertex_mm: np.ndarray
    region_mask: np.ndarray
    n_region: int
    gt_displacement_mm: np.ndarray


def scene_deformation_error(pred_scene, gt_scene, rest_scene,
                            region_threshold: float = DEFORMED_REGION_THRESHOLD) -> DeformationError:
    """Scene deformation error in mm.

    pred_scene, gt_scene: (T, N, 3) or (N, 3) deformed scene vertices (rest-mesh vertex order);
    pass the rest scene as pred_scene to score "no deformation". rest_scene: (N, 3).
    region_threshold: metres of ground-truth displacement that define the deformed region.
    """
    p, g = _pair(pred_scene, gt_scene, "scene")
    rest = _np(rest_scene, "rest_scene")
    if rest.shape != g.shape[1:]:
        raise ValueError(f"rest_scene: expected shape {g.shape[1:]}, got {rest.shape}")
    err = np.linalg.norm(p - g, axis=-1) * M_TO_MM
    disp = np.linalg.norm(g - rest, axis=-1) * M_TO_MM
    region = disp > region_threshold * M_TO_MM
    n_region = int(region.sum())
    region_mm = float(err[region].mean()) if n_region else None
    return DeformationError(all_mm=float(err.mean()), region_mm=region_mm,
                            per_vertex_mm=err, region_mask=region, n_region=n_region, gt_displacement_mm=disp)


# ----------------------------------------------------------------------------- contacts
@dataclass
class ContactScores:
    """precision = tp / (tp + fp), recall = tp / (tp + fn), f1; None where the denominator is 0."""

    precision: float | None
    recall: float | None
    f1: float | None
    tp: int
    fp: int
    fn: int


def contact_precision_recall(pred, gt) -> ContactScores:
    """Contact labels scored against ground truth, pooled over all entries.

    pred, gt: bool arrays of one shape, e.g. (T, V) body contacts or (T, N) scene contacts.
    """
    p = np.asarray(pred.detach().cpu() if isinstance(pred, torch.Tensor) else pred)
    g = np.asarray(gt.detach().cpu() if isinstance(gt, torch.Tensor) else gt)
    if p.dtype != bool or g.dtype != bool:
        raise TypeError(f"pred, gt: expected bool arrays, got {p.dtype} and {g.dtype}")
    if p.shape != g.shape:
        raise ValueError(f"pred: expected the ground truth's shape {g.shape}, got {p.shape}")
    tp, fp, fn = int((p & g).sum()), int((p & ~g).sum()), int((~p & g).sum())
    precision = tp / (tp + fp) if tp + fp else None
    recall = tp / (tp + fn) if tp + fn else None
    f1 = 2 * tp / (2 * tp + fp + fn) if tp + fp + fn else None
    return ContactScores(precision=precision, recall=recall, f1=f1, tp=tp, fp=fp, fn=fn)


# ----------------------------------------------------------------------------- scene hits
def hit_error(hit_points, hit_frames, gt_body_vertices, gt_body_contact, rest_scene_vertices,
              gt_scene_contact) -> np.ndarray:
    """(M',) mm distance of each scene hit to the ground-truth contact surface of its frame.

    The hits lie on the rest scene (the raycast cannot see the deformation), so the contact surface
    is taken where the rest scene meets the body: the rest positions of the scene vertices the
    ground-truth body touches, plus the ground-truth body's own contact vertices (within 1 cm of the
    deformed scene), which sample rigid supports densely however coarse their mesh (a floor of large
    triangles has no vertex under a foot) and coincide with the rest surface there. Hits of frames
    without ground-truth contacts are left out (M' <= M).
    hit_points: (M, 3) world frame; hit_frames: (M,) int; gt_body_vertices: (T, V, 3);
    gt_body_contact: (T, V) bool; rest_scene_vertices: (N, 3); gt_scene_contact: (T, N) bool.
    """
    from scipy.spatial import cKDTree

    points = _np(hit_points, "hit_points").reshape(-1, 3)
    frames = np.asarray(hit_frames, dtype=np.int64)
    verts = _frames_of_points(gt_body_vertices, "gt_body_vertices")
    rest = _np(rest_scene_vertices, "rest_scene_vertices")
    body_contact = np.asarray(gt_body_contact, dtype=bool)
    scene_contact = np.asarray(gt_scene_contact, dtype=bool)
    if frames.shape != (len(points),):
        raise ValueError(f"hit_frames: expected shape ({len(points)},), got {frames.shape}")
    if body_contact.shape != verts.shape[:2]:
        raise ValueError(f"gt_body_contact: expected shape {verts.shape[:2]} (T, V), got {body_contact.shape}")
    if scene_contact.shape != (len(verts), len(rest)):
        raise ValueError(f"gt_scene_contact: expected shape {(len(verts), len(rest))} (T, N), got "
                         f"{scene_contact.shape}")
    if len(frames) and (frames.min() < 0 or frames.max() >= len(verts)):
        raise ValueError(f"hit_frames: expected frame indices in [0, {len(verts)}), got "
                         f"[{frames.min()}, {frames.max()}]")
    out = []
    for t in np.unique(frames):
        surface = np.concatenate([verts[t, body_contact[t]], rest[scene_contact[t]]])
        if len(surface):
            d, _ = cKDTree(surface).query(points[frames == t])
            out.append(d * M_TO_MM)
    return np.concatenate(out) if out else np.zeros(0)
