"""The PROX baseline (Hassan et al. 2019, RGB-only): Stage 1 refined against a rigid, static scene.

Starting from the Stage-1 bodies, PROX minimises, jointly over the T frames of a sequence,

    E = lJ E_J + priors + lpen E_pen + lc E_contact + ltt E_tt + lto E_to + ltp E_tp

* E_J: the reprojection term of Stages 1 and 2 (``mcd.stages.losses.reprojection_term``, px^2),
  keypoints with confidence <= ``keypoint_min_confidence`` ignored;
* priors: the Stage-1 joint-limit box, neutral-pose pull and elbow/knee hyper-bending penalty;
* E_pen: mean over the V body vertices of relu(-d(v))^2, d the scene's signed distance read by
  trilinear interpolation from a grid sampled once per scene (:mod:`mcd.geometry.sdf`), m^2;
* E_contact: mean over a frame's active contact vertices of the unscaled Geman-McClure
  GM(|v - s|^2; rho = 0.05 m), s the nearest scene point of v. The candidates are a FIXED set of
  body parts (PROX's: gluteus, back, thighs, lower legs, hands); a candidate is active when s is
  within ``contact_radius_m`` and the normals agree: the angle between the body normal at v and
  the reversed scene normal at s is below ``contact_angle_deg`` (45 deg);
* E_tt, E_to, E_tp: squared change of translation, global orientation and body pose between
  consecutive frames.

PROX does not raycast: nothing resolves the global depth of a body that neither penetrates the
scene nor comes within the contact radius, which is what the rigid-scene baseline is for. The
POSA baseline (:mod:`mcd.baselines.posa`) is the same optimisation with the contact candidates
of the body-centric contact estimator. Everything is in the camera frame.

Shapes: T frames, V body vertices, P pose joints, J optimised pose joints, S shape size,
N scene vertices, M contact candidate rows (frame, vertex) of a sequence.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields

import numpy as np
import torch

from mcd.geometry.sdf import SceneSDF, exposed_points, grid_bounds_around, sdf_from_scene
from mcd.body import BodyModel, BodyParams, load_body_model
from mcd.config import DictConfig
from mcd.geometry import PointIndex, SurfaceIndex, check_mesh, face_normals, vertex_normals
from mcd.io.structures import SceneMesh
from mcd.stages.inputs import check_sequence_inputs
from mcd.stages.losses import geman_mcclure_unscaled, reprojection_term
from mcd.stages.priors import hyperbend_term, joint_limit_term, neutral_pull_term, pose_prior_for
from mcd.stages.terms import temporal_terms, temporal_weights

__all__ = [
    "PROX_CONTACT_PARTS",
    "BaselineConfig",
    "ProxConfig",
    "BaselineScene",
    "ScenePoints",
    "BaselineTimings",
    "BaselineResult",
    "BaselineProblem",
    "penetration_term",
    "contact_term",
    "ContactTerm",
    "temporal_terms",
    "fit_baseline",
    "prox_contact_sets",
    "run_prox",
]

#: PROX's contact body parts (its SMPL-X segments L_Leg, R_Leg, L_Hand, R_Hand, gluteus, back, thighs).
PROX_CONTACT_PARTS: tuple[str, ...] = (
    "gluteus", "back", "thigh_left", "thigh_right", "lower_leg_left", "lower_leg_right", "hand_left", "hand_right",
)

#: Frame flags of :class:`BaselineResult`.
FLAG_NO_CONTACT = "no_contact"  # no active contact at the end (E_contact did not act on this frame)
FLAG_PENETRATING = "penetrating"  # some vertex still deeper than ``penetration_flag_m`` in the scene
FLAG_OUTSIDE_SDF = "outside_sdf"  # some vertex left the SDF grid near the scene (penetration unseen there)

_TERMS = ("reprojection", "prior", "penetration", "contact", "temporal_transl", "temporal_orient",
          "temporal_pose", "total")


# ----------------------------------------------------------------------------- config
@dataclass(frozen=True)
class BaselineConfig(DictConfig):
    """Settings shared by the PROX and POSA baselines (weights in Stage 2's normalisation).

    keypoint_min_confidence: keypoints with confidence <= this are ignored (0.3, as Stage 2).
    rho_px: Geman-McClure scale of E_J (px). reprojection_weight: lJ = 0.01, as Stage 2 (px^2 summed
        over keypoints), so that every method after Stage 1 balances its data term the same way.
    joint_limit_weight, pose_prior_weight, hyperbend_weight: Stage 1's last annealing step scaled by
        lJ: 1e4 x 0.01 = 100, 5 x 0.01 = 0.05, 1 x 0.01 = 0.01 (PROX keeps its angle prior).
    penetration_weight: lpen = 3e7 on E_pen (mean of squared depths over all V vertices, m^2): a
        penetration of 1 cm by 5% of the vertices costs 150, as much as lJ E_J of a body shifted
        about 15 cm across the image (25 keypoints, 3 m away, f = 500 px), so penetrations of
        centimetres are pushed out, mostly along the camera ray where E_J barely resists.
    contact_weight: lc = 100 on E_contact (mean GM over the active vertices, in [0, 1)). Stage 2
        weights its contact terms 1000, but PROX's fixed candidates include parts that touch
        nothing (hands, a back without backrest near a wall): at 1000 those wrong contacts outweigh
        E_J. (lpen, lc) = (3e7, 100) was the best, in PJE and non-collision, of the pairs tried
        (lpen in 1e6..1e8, lc in 100..1000, not a full grid) on 8-frame seated (sofa, stool) and
        lying (bed) synthetic sequences.
    rho_contact_m: GM scale of E_contact (0.05 m, PROX and Stage 2).
    contact_radius_m: candidates farther than this from the scene are inactive (0.1 m = 2 rho).
    contact_angle_deg: the largest angle between the body normal and the reversed scene normal of
        an active contact (45 deg, PROX).
    temporal_transl_weight, temporal_orient_weight, temporal_pose_weight: 10, 100, 10 (Stage 2's),
        on squared differences (m^2, rad^2) between consecutive frames.
    iterations, lr, pose_lr: Adam, 100 iterations; translation at lr 0.01 (PROX's body may need
        to move decimetres: no raycast pass has placed it first), orientation and pose at 1e-3
        (Stage 2's rate; at 0.01 Adam's unit-size steps bend weakly constrained joints and the
        Procrustes-aligned error grows).
    lr_milestones, lr_gamma: the rate is multiplied by 0.3 at 50% and 75% of the iterations.
    pose_joints: optimised pose joints; None = the pose prior's joints (Stage 1's default). Shape
        stays at Stage 1's value.
    nearest: nearest scene points of E_contact: "surface" (closest point on the triangles and that
        face's normal, exact on coarse meshes) or "vertices" (nearest scene vertex and its vertex
        normal, PROX's Chamfer). nearest_every: re-query every this many iterations.
    sdf_voxel_m, sdf_truncation_m, sdf_margin_m, sdf_max_points: the SDF grid spacing, the cap on
        positive distances, the margin around the Stage-1 bodies the grid covers, and the grid size
        cap (:func:`mcd.geometry.sdf.sdf_from_scene`).
    fit_resolution: Anny topology evaluated inside the optimisation ("low", as Stage 1; the
        parameters are the same at every resolution); ignored for other body models.
    chunk_frames: the body model runs on at most this many frames at a time (bounds memory).
    penetration_flag_m: frames whose deepest vertex lies deeper than this at the end are flagged.
    """

    keypoint_min_confidence: float = 0.3
    rho_px: float = 100.0
    reprojection_weight: float = 0.01
    joint_limit_weight: float = 100.0
    pose_prior_weight: float = 0.05
    hyperbend_weight: float = 0.01
    penetration_weight: float = 3.0e7
    contact_weight: float = 100.0
    rho_contact_m: float = 0.05
    contact_radius_m: float = 0.1
    contact_angle_deg: float = 45.0
    temporal_transl_weight: float = 10.0
    temporal_orient_weight: float = 100.0
    temporal_pose_weight: float = 10.0
    iterations: int = 100
    lr: float = 0.01
    pose_lr: float = 1e-3
    lr_milestones: tuple[float, ...] = (0.5, 0.75)
    lr_gamma: float = 0.3
    pose_joints: tuple[str, ...] | None = None
    nearest: str = "surface"
    nearest_every: int = 1
    sdf_voxel_m: float = 0.02
    sdf_truncation_m: float = 0.2
    sdf_margin_m: float = 0.3
    sdf_max_points: int = 4_000_000
    fit_resolution: str = "low"
    chunk_frames: int = 64
    penetration_flag_m: float = 0.02

    def __post_init__(self) -> None:
        name = type(self).__name__
        if not 0.0 <= self.keypoint_min_confidence < 1.0:
            raise ValueError(f"{name}.keypoint_min_confidence: expected in [0, 1), got {self.keypoint_min_confidence}")
        for f in ("rho_px", "rho_contact_m", "contact_radius_m", "lr", "pose_lr", "lr_gamma", "sdf_voxel_m",
                  "sdf_truncation_m", "penetration_flag_m"):
            if not getattr(self, f) > 0:
                raise ValueError(f"{name}.{f}: expected > 0, got {getattr(self, f)}")
        for f in ("reprojection_weight", "joint_limit_weight", "pose_prior_weight", "hyperbend_weight",
                  "penetration_weight", "contact_weight", "temporal_transl_weight", "temporal_orient_weight",
                  "temporal_pose_weight", "sdf_margin_m"):
            if not getattr(self, f) >= 0:
                raise ValueError(f"{name}.{f}: expected >= 0, got {getattr(self, f)}")
        if not 0.0 < self.contact_angle_deg <= 180.0:
            raise ValueError(f"{name}.contact_angle_deg: expected in (0, 180], got {self.contact_angle_deg}")
        for f, low in (("iterations", 0), ("nearest_every", 1), ("chunk_frames", 1), ("sdf_max_points", 8)):
            v = getattr(self, f)
            if isinstance(v, bool) or int(v) != v or v < low:
                raise ValueError(f"{name}.{f}: expected an integer >= {low}, got {v}")
        if any(not 0.0 < m < 1.0 for m in self.lr_milestones):
            raise ValueError(f"{name}.lr_milestones: expected fractions in (0, 1), got {self.lr_milestones}")
        if self.nearest not in ("surface", "vertices"):
            raise ValueError(f"{name}.nearest: expected 'surface' or 'vertices', got {self.nearest!r}")
        if self.fit_resolution not in ("low", "full"):
            raise ValueError(f"{name}.fit_resolution: expected 'low' or 'full', got {self.fit_resolution!r}")


@dataclass(frozen=True)
class ProxConfig(BaselineConfig):
    """PROX settings: :class:`BaselineConfig` plus contact_parts, the fixed contact body parts
    (names of ``mcd.body.PART_NAMES``; default :data:`PROX_CONTACT_PARTS`)."""

    contact_parts: tuple[str, ...] = PROX_CONTACT_PARTS

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.contact_parts or any(not isinstance(p, str) for p in self.contact_parts):
            raise ValueError(f"ProxConfig.contact_parts: expected a non-empty tuple of part names, "
                             f"got {self.contact_parts!r}")


# ----------------------------------------------------------------------------- scene
@dataclass
class ScenePoints:
    """Nearest scene points of Q queries: points (Q, 3), normals (Q, 3) outward unit, distances (Q,)."""

    points: np.ndarray
    normals: np.ndarray
    distances: np.ndarray


class BaselineScene:
    """What the baselines need of one static camera-frame scene, built once and reusable.

    sdf: the signed-distance grid (:class:`SceneSDF`). ``nearest`` answers E_contact's queries:
    "surface" (closest point on the triangles, the face's normal) or "vertices" (nearest vertex,
    its area-weighted vertex normal). Only the scene's outside counts: faces (vertices) buried in
    another closed part, such as a cushion's underside on its frame, are left out of the index
    (:func:`mcd.geometry.sdf.exposed_points`), else contacts would be pulled into the furniture.
    part_ids: (N,) or None, one closed surface per id. build_seconds: SDF sampling plus indexing.
    """

    def __init__(self, sdf: SceneSDF, vertices, faces, part_ids=None, nearest: str = "surface"):
        if not isinstance(sdf, SceneSDF):
            raise TypeError(f"sdf: expected a SceneSDF, got {type(sdf).__name__}")
        if nearest not in ("surface", "vertices"):
            raise ValueError(f"nearest: expected 'surface' or 'vertices', got {nearest!r}")
        start = time.perf_counter()
        v, f = check_mesh(vertices, faces)
        self.sdf = sdf
        self.nearest_kind = nearest
        if nearest == "surface":
            centroids = v[f].mean(1)
            keep = exposed_points(v, f, part_ids, centroids, face_normals(v, f))
            if not keep.any():
                raise ValueError("scene: every face is buried inside another closed part; nothing to touch")
            self._surface = SurfaceIndex(v, f[keep])
        else:
            normals = vertex_normals(v, f)
            keep = exposed_points(v, f, part_ids, v, normals) & np.isin(np.arange(len(v)), f)
            if not keep.any():
                raise ValueError("scene: every vertex is buried inside another closed part; nothing to touch")
            self._points = PointIndex(v[keep])
            self._normals = normals[keep]
        self.build_seconds = sdf.build_seconds + time.perf_counter() - start

    @classmethod
    def from_scene(cls, scene_cam: SceneMesh, bounds=None, config: BaselineConfig | None = None) -> "BaselineScene":
        """Sample the SDF of a camera-frame SceneMesh over ``bounds`` ((2, 3) box; None = the whole
        scene) with ``config``'s grid settings, and index the scene for nearest points."""
        if not isinstance(scene_cam, SceneMesh):
            raise TypeError(f"scene_cam: expected a SceneMesh (camera frame), got {type(scene_cam).__name__}")
        cfg = BaselineConfig() if config is None else config
        sdf = sdf_from_scene(scene_cam.vertices, scene_cam.faces, scene_cam.part_ids, bounds=bounds,
                             voxel_size=cfg.sdf_voxel_m, truncation=cfg.sdf_truncation_m,
                             max_points=cfg.sdf_max_points)
        return cls(sdf, scene_cam.vertices, scene_cam.faces, scene_cam.part_ids, nearest=cfg.nearest)

    def nearest(self, queries) -> ScenePoints:
        """Nearest scene points of (Q, 3) queries."""
        q = np.ascontiguousarray(queries, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 3:
            raise ValueError(f"queries: expected shape (Q, 3), got {q.shape}")
        if len(q) == 0:
            return ScenePoints(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
        if self.nearest_kind == "surface":
            c = self._surface.closest(q)
            return ScenePoints(c.points, c.face_normals, c.distances)
        res = self._points.query(q)
        return ScenePoints(self._points.points[res.indices], self._normals[res.indices], res.distances)


# ----------------------------------------------------------------------------- terms
def penetration_term(vertices: torch.Tensor, sdf: SceneSDF) -> torch.Tensor:
    """(B,) mean over the V vertices of relu(-d)^2 (m^2), d the SDF at (B, V, 3) vertices."""
    if vertices.ndim != 3 or vertices.shape[-1] != 3:
        raise ValueError(f"vertices: expected shape (B, V, 3), got {tuple(vertices.shape)}")
    return torch.relu(-sdf.query(vertices)).square().mean(-1)


@dataclass
class ContactTerm:
    """energy: (B,) mean unscaled GM over each frame's active rows (0 without any);
    active: (M,) bool, the rows that passed the distance and normal tests."""

    energy: torch.Tensor
    active: torch.Tensor


def contact_term(points: torch.Tensor, normals: torch.Tensor, frame: torch.Tensor, n_frames: int,
                 targets: ScenePoints, radius: float, angle_deg: float, rho: float) -> ContactTerm:
    """E_contact of M candidate rows.

    points: (M, 3) body vertices (differentiable); normals: (M, 3) their unit body normals;
    frame: (M,) long, the frame (in [0, B)) of each row, B = n_frames; targets: their nearest scene
    points and outward scene normals (M rows). A row is active when its target is within ``radius``
    (m) and the angle between the body normal and the reversed scene normal is below ``angle_deg``.
    """
    M = points.shape[0]
    if points.shape != (M, 3) or normals.shape != (M, 3) or frame.shape != (M,):
        raise ValueError(f"points, normals, frame: expected (M, 3), (M, 3), (M,), got {tuple(points.shape)}, "
                         f"{tuple(normals.shape)}, {tuple(frame.shape)}")
    if targets.points.shape != (M, 3):
        raise ValueError(f"targets: expected {M} rows, got {targets.points.shape[0]}")
    tgt = torch.as_tensor(targets.points, dtype=points.dtype)
    tgt_n = torch.as_tensor(targets.normals, dtype=points.dtype)
    sq = (points - tgt).square().sum(-1)
    facing = -(normals.detach() * tgt_n).sum(-1)
    active = (sq.detach() < radius**2) & (facing > math.cos(math.radians(angle_deg)))
    gm = torch.where(active, geman_mcclure_unscaled(sq, rho), torch.zeros_like(sq))
    total = torch.zeros(n_frames, dtype=points.dtype).index_add(0, frame, gm)
    count = torch.zeros(n_frames, dtype=points.dtype).index_add(0, frame, active.to(points.dtype))
    return ContactTerm(energy=total / count.clamp(min=1), active=active)


# ----------------------------------------------------------------------------- results
@dataclass
class BaselineTimings:
    """Wall-clock seconds: scene_build (SDF + index; 0 when a BaselineScene was passed in),
    optimisation, total (scene build included); n_frames: T."""

    scene_build: float
    optimisation: float
    total: float
    n_frames: int

    @property
    def per_frame(self) -> float:
        """Seconds per frame amortised over the sequence, without the one-off scene build."""
        return (self.total - self.scene_build) / max(self.n_frames, 1)


@dataclass
class BaselineResult:
    """Bodies and diagnostics of a baseline on T frames (camera frame).

    params: BodyParams (T, ...). contact_sets: (T, V) bool, the contact candidates of each frame
        (body_model's vertices). active_contacts: (T,) int, candidates active at the end (in the
        optimised topology). flags: T tuples of FLAG_* strings. losses: term name -> (T,) final
        weighted values ("reprojection", "prior", "penetration", "contact", "temporal_transl",
        "temporal_orient", "temporal_pose", "total"; temporal pairs (t-1, t) on frame t).
    max_penetration_m: (T,) deepest vertex inside the scene at the end (SDF grid value, 0 if none).
    history: (iterations,) total energy per iteration. timings: BaselineTimings.
    """

    params: BodyParams
    contact_sets: np.ndarray
    active_contacts: np.ndarray
    flags: list[tuple[str, ...]]
    losses: dict[str, np.ndarray]
    max_penetration_m: np.ndarray
    history: np.ndarray
    timings: BaselineTimings


# ----------------------------------------------------------------------------- inputs
def _check_inputs(stage1_params, keypoints, scene_cam, K, dist, body_model, contact_sets):
    seq = check_sequence_inputs(stage1_params, keypoints, scene_cam, K, dist, body_model)
    T = seq.params.batch_size
    sets = np.asarray(contact_sets)
    if sets.shape != (T, body_model.num_vertices) or sets.dtype != bool:
        raise ValueError(f"contact sets: expected a ({T}, {body_model.num_vertices}) (T, V) bool array, "
                         f"got shape {sets.shape} dtype {sets.dtype}")
    return seq.keypoints, seq.K, seq.dist


def _fit_model(body_model: BodyModel, cfg: BaselineConfig) -> BodyModel:
    if body_model.name == "anny" and body_model.resolution != cfg.fit_resolution:
        return load_body_model("anny", resolution=cfg.fit_resolution)
    return body_model


def _transfer_sets(sets: np.ndarray, source: BodyModel, target: BodyModel) -> np.ndarray:
    """(T, V_target) bool: each target vertex takes the value of its nearest source vertex at rest."""
    if source is target:
        return sets
    with torch.no_grad():
        rest_s = source(source.default_params(1)).vertices[0].double().cpu().numpy()
        rest_t = target(target.default_params(1)).vertices[0].double().cpu().numpy()
    nearest = PointIndex(rest_s).query(rest_t).indices
    return sets[:, nearest]


# ----------------------------------------------------------------------------- energy
class BaselineProblem:
    """The baseline energy of one sequence: its constant inputs and the weighted terms of given bodies.

    model: the body model evaluated (V vertices). keypoints: (T, 25, 3) BODY_25 (u, v, confidence);
    those at or below ``config.keypoint_min_confidence`` are ignored. K: (3, 3); dist: (5,) or None
    (tensors of the model's dtype). scene: the :class:`BaselineScene`. contact_sets: (T, V) bool
    candidates on ``model``'s vertices. The candidates' nearest scene points are kept between
    evaluations and re-queried when ``refresh`` is asked.
    """

    def __init__(self, model: BodyModel, keypoints: torch.Tensor, K: torch.Tensor, dist: torch.Tensor | None,
                 scene: BaselineScene, contact_sets: np.ndarray, config: BaselineConfig):
        self.model, self.K, self.dist, self.scene, self.cfg = model, K, dist, scene, config
        kp = keypoints.clone()
        kp[..., 2] = torch.where(kp[..., 2] > config.keypoint_min_confidence, kp[..., 2], torch.zeros_like(kp[..., 2]))
        self.keypoints = kp
        frame, vertex = np.nonzero(contact_sets)  # row-major: rows sorted by frame
        self.frame, self.vertex = torch.as_tensor(frame), torch.as_tensor(vertex)
        self.splits = np.searchsorted(frame, np.arange(len(contact_sets) + 1)).astype(np.int64)
        M = len(frame)
        self.targets = ScenePoints(np.zeros((M, 3)), np.zeros((M, 3)), np.full(M, np.inf))
        self.prior = pose_prior_for(model).to(model.dtype)

    @property
    def n_frames(self) -> int:
        return int(self.keypoints.shape[0])

    def frame_terms(self, params: BodyParams, start: int = 0, refresh: bool = True):
        """Weighted per-frame terms of frames start..start+B-1 given their BodyParams (B, ...).

        Returns (terms: name -> (B,) tensor for "reprojection", "prior", "penetration", "contact";
        active: (M_B,) bool of these frames' candidate rows; vertices: (B, V, 3)).
        """
        cfg = self.cfg
        end = start + params.batch_size
        out = self.model(params)
        rows = slice(int(self.splits[start]), int(self.splits[end]))
        frame = self.frame[rows] - start
        pts = out.vertices[frame, self.vertex[rows]]
        normals = vertex_normals(out.vertices.detach(), self.model.faces)[frame, self.vertex[rows]]
        if refresh:
            found = self.scene.nearest(pts.detach().cpu().numpy())
            for name in ("points", "normals", "distances"):
                getattr(self.targets, name)[rows] = getattr(found, name)
        targets = ScenePoints(self.targets.points[rows], self.targets.normals[rows], self.targets.distances[rows])
        contact = contact_term(pts, normals, frame, params.batch_size, targets, cfg.contact_radius_m,
                               cfg.contact_angle_deg, cfg.rho_contact_m)
        pose = params.pose
        terms = {
            "reprojection": cfg.reprojection_weight * reprojection_term(
                out.keypoints, self.keypoints[start:end], self.K, self.dist, rho=cfg.rho_px),
            "prior": (cfg.joint_limit_weight * joint_limit_term(pose, self.prior)
                      + cfg.pose_prior_weight * neutral_pull_term(pose, self.prior)
                      + cfg.hyperbend_weight * hyperbend_term(pose, self.prior)),
            "penetration": cfg.penetration_weight * penetration_term(out.vertices, self.scene.sdf),
            "contact": cfg.contact_weight * contact.energy,
        }
        return terms, contact.active, out.vertices

    def temporal(self, params: BodyParams) -> dict[str, torch.Tensor]:
        """Weighted (T,) temporal terms of the whole sequence's BodyParams (T, ...)."""
        return temporal_terms(params.transl, params.global_orient, params.pose, temporal_weights(self.cfg))

    def terms(self, params: BodyParams, refresh: bool = True) -> dict[str, torch.Tensor]:
        """Every weighted (T,) term of the sequence's BodyParams (T, ...), and their "total"."""
        if params.batch_size != self.n_frames:
            raise ValueError(f"params: expected {self.n_frames} frames, got {params.batch_size}")
        out: dict[str, list[torch.Tensor]] = {}
        for a in range(0, self.n_frames, self.cfg.chunk_frames):
            chunk = params.index(slice(a, a + self.cfg.chunk_frames))
            for k, v in self.frame_terms(chunk, a, refresh)[0].items():
                out.setdefault(k, []).append(v)
        terms = {k: torch.cat(v) for k, v in out.items()}
        terms.update(self.temporal(params))
        terms["total"] = sum(terms[k] for k in _TERMS[:-1])
        return terms


# ----------------------------------------------------------------------------- optimisation
@dataclass
class _Variables:
    """transl (T, 3), orient (T, 3), pose_sel (T, J, 3) optimised; pose_base (T, P, 3), shape (T, S) fixed."""

    transl: torch.Tensor
    orient: torch.Tensor
    pose_sel: torch.Tensor
    pose_index: torch.Tensor
    pose_base: torch.Tensor
    shape: torch.Tensor

    def params(self, a: int = 0, b: int | None = None) -> BodyParams:
        s = slice(a, b)
        pose = self.pose_base[s].index_copy(1, self.pose_index, self.pose_sel[s])
        return BodyParams(shape=self.shape[s], pose=pose, global_orient=self.orient[s], transl=self.transl[s])


def _optimise(pb: BaselineProblem, var: _Variables) -> np.ndarray:
    """Adam on the variables; the body model runs chunk by chunk (gradients accumulate). (iterations,) totals."""
    cfg = pb.cfg
    T = pb.n_frames
    opt = torch.optim.Adam([{"params": [var.transl], "lr": cfg.lr},
                            {"params": [var.orient, var.pose_sel], "lr": cfg.pose_lr}])
    milestones = sorted({max(1, int(round(m * cfg.iterations))) for m in cfg.lr_milestones})
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=milestones, gamma=cfg.lr_gamma)
    history = np.zeros(cfg.iterations)
    for it in range(cfg.iterations):
        opt.zero_grad(set_to_none=True)
        total = 0.0
        for a in range(0, T, cfg.chunk_frames):
            b = min(T, a + cfg.chunk_frames)
            terms, _, _ = pb.frame_terms(var.params(a, b), a, refresh=it % cfg.nearest_every == 0)
            loss = sum(v.sum() for v in terms.values())
            _check_finite(loss, it)
            loss.backward()
            total += float(loss.detach())
        loss = sum(v.sum() for v in pb.temporal(var.params()).values())
        _check_finite(loss, it)
        loss.backward()
        opt.step()
        sched.step()
        history[it] = total + float(loss.detach())
    return history


def _check_finite(value: torch.Tensor, iteration: int) -> None:
    if not torch.isfinite(value).all():
        raise FloatingPointError(f"baseline fit: non-finite energy at iteration {iteration}; the optimisation "
                                 "diverged (its inputs were finite)")


def fit_baseline(
    stage1_params: BodyParams,
    keypoints,
    scene_cam: SceneMesh,
    K,
    dist,
    body_model: BodyModel,
    contact_sets,
    config: BaselineConfig,
    scene: BaselineScene | None = None,
) -> BaselineResult:
    """The optimisation shared by PROX and POSA, with given contact candidates.

    stage1_params: BodyParams (T, ...) of Stage 1 (camera frame). keypoints: (T, 25, 3) BODY_25 (u, v,
    confidence). scene_cam: the rest scene in the camera frame. K: (3, 3); dist: (5,) or None.
    body_model: the model of stage1_params (V vertices). contact_sets: (T, V) bool candidates.
    config: a :class:`BaselineConfig` (or subclass). scene: a prebuilt :class:`BaselineScene` of
    scene_cam (built here around the Stage-1 bodies when None; pass one to share it between
    methods and sequences of a scene). Deterministic: same inputs and config, same result.
    """
    start = time.perf_counter()
    if not isinstance(config, BaselineConfig):
        raise TypeError(f"config: expected a BaselineConfig, got {type(config).__name__}")
    cfg = config
    kp, K_t, dist_t = _check_inputs(stage1_params, keypoints, scene_cam, K, dist, body_model, contact_sets)
    sets = np.asarray(contact_sets)
    model = _fit_model(body_model, cfg)
    params = stage1_params.detach().to(dtype=model.dtype)
    T = params.batch_size

    build = 0.0
    if scene is None:
        with torch.no_grad():
            bodies = torch.cat([model(params.index(slice(a, a + cfg.chunk_frames))).vertices
                                for a in range(0, T, cfg.chunk_frames)])
        scene = BaselineScene.from_scene(scene_cam, grid_bounds_around(bodies, cfg.sdf_margin_m), cfg)
        build = scene.build_seconds
    elif not isinstance(scene, BaselineScene):
        raise TypeError(f"scene: expected a BaselineScene or None, got {type(scene).__name__}")
    elif scene.nearest_kind != cfg.nearest:
        raise ValueError(f"scene: built with nearest={scene.nearest_kind!r}, config asks nearest={cfg.nearest!r}")

    t0 = time.perf_counter()
    pb = BaselineProblem(model, kp, K_t, dist_t, scene, _transfer_sets(sets, body_model, model), cfg)
    joints = list(pb.prior.joint_names) if cfg.pose_joints is None else list(cfg.pose_joints)
    pose_index = torch.as_tensor(model.pose_index(joints), dtype=torch.long)
    var = _Variables(transl=params.transl.clone().requires_grad_(True),
                     orient=params.global_orient.clone().requires_grad_(True),
                     pose_sel=params.pose[:, pose_index].clone().requires_grad_(True),
                     pose_index=pose_index, pose_base=params.pose, shape=params.shape)
    history = _optimise(pb, var)

    with torch.no_grad():
        final = var.params().detach()
        losses = pb.terms(final)
        active = np.zeros(T, np.int64)
        deepest = np.zeros(T)
        outside = np.zeros(T, bool)
        for a in range(0, T, cfg.chunk_frames):
            b = min(T, a + cfg.chunk_frames)
            _, act, verts = pb.frame_terms(final.index(slice(a, b)), a, refresh=False)
            rows = pb.frame[int(pb.splits[a]):int(pb.splits[b])]
            active[a:b] = np.bincount(rows[act].numpy() - a, minlength=b - a)
            deepest[a:b] = torch.relu(-scene.sdf.query(verts)).amax(-1).numpy()
            outside[a:b] = (~scene.sdf.covers(verts)).any(-1).numpy()
    for f in fields(BodyParams):
        if not torch.isfinite(getattr(final, f.name)).all():
            raise FloatingPointError(f"baseline fit: non-finite BodyParams.{f.name} in the result")
    flags = []
    for t in range(T):
        f = set()
        if active[t] == 0:
            f.add(FLAG_NO_CONTACT)
        if deepest[t] > cfg.penetration_flag_m:
            f.add(FLAG_PENETRATING)
        if outside[t]:
            f.add(FLAG_OUTSIDE_SDF)
        flags.append(tuple(sorted(f)))
    t_opt = time.perf_counter() - t0
    return BaselineResult(
        params=final.to(dtype=stage1_params.pose.dtype),
        contact_sets=sets.copy(),
        active_contacts=active,
        flags=flags,
        losses={k: losses[k].detach().cpu().numpy().astype(np.float64) for k in _TERMS},
        max_penetration_m=deepest,
        history=history,
        timings=BaselineTimings(scene_build=build, optimisation=t_opt, total=time.perf_counter() - start,
                                n_frames=T),
    )


# ----------------------------------------------------------------------------- PROX
def prox_contact_sets(body_model: BodyModel, n_frames: int, parts: tuple[str, ...] = PROX_CONTACT_PARTS) -> np.ndarray:
    """(T, V) bool: the fixed PROX contact candidates (vertices of ``parts``) repeated over T frames."""
    if int(n_frames) != n_frames or n_frames < 1:
        raise ValueError(f"n_frames: expected a positive integer, got {n_frames}")
    return np.repeat(body_model.part_mask(*parts)[None], int(n_frames), axis=0)


def run_prox(
    stage1_params: BodyParams,
    keypoints,
    scene_cam: SceneMesh,
    K,
    dist,
    body_model: BodyModel,
    config: ProxConfig | None = None,
    scene: BaselineScene | None = None,
) -> BaselineResult:
    """The PROX baseline on T frames (see the module docstring); arguments as :func:`fit_baseline`,
    the contact candidates being ``config.contact_parts`` in every frame."""
    cfg = ProxConfig() if config is None else config
    if not isinstance(cfg, ProxConfig):
        raise TypeError(f"config: expected a ProxConfig, got {type(cfg).__name__}")
    if not isinstance(body_model, BodyModel):
        raise TypeError(f"body_model: expected a BodyModel, got {type(body_model).__name__}")
    if not isinstance(stage1_params, BodyParams):
        raise TypeError(f"stage1_params: expected BodyParams, got {type(stage1_params).__name__}")
    sets = prox_contact_sets(body_model, stage1_params.batch_size, cfg.contact_parts)
    return fit_baseline(stage1_params, keypoints, scene_cam, K, dist, body_model, sets, cfg, scene)
