"""Stage 2: raycast scene contacts and global pose optimisation (paper section 3.3, DESIGN.md section 5).

E2 = lJ E_J + lobs E_obs + lun E_un + lrigid E_rigid + temporal terms + priors, summed over the T frames
of a sequence and minimised jointly (the temporal terms couple consecutive frames):

* E_J: the Stage-1 reprojection term (``mcd.stages.losses.reprojection_term``, px^2), keypoints with
  confidence <= ``keypoint_min_confidence`` ignored;
* E_obs: mean over a frame's raycast hits of GM(|v_i - h_i|; 0.05 m), v_i the body vertex whose ray
  gave hit h_i (``mcd.stages.raycast_contacts``);
* E_un: mean over the frame's other contact vertices of GM(distance to the nearest scene point;
  0.05 m), the one-sided Chamfer, nearest points from an index built once per scene and re-queried
  during the optimisation (point-to-plane on the nearest face, or point-to-point to the nearest
  vertex with ``nearest="vertices"``);
* E_rigid (not in the paper): mean over the body's vertices of relu(-d)^2, d their signed distance
  to the scene's rigid parts (a grid sampled once, :mod:`mcd.geometry.sdf`); the deformable parts,
  which a body sinks into, are left to Stage 3. Full pass only: in the translation pass the body is
  rigid, and lifting it out of the floor by its feet would lift its contacts off the seat;
* E_t (translation, orientation, pose): squared L2 of the change of translation, global
  orientation and body pose between consecutive frames (the paper's E_tgamma and E_ttheta, plus the
  reference code's orientation term);
* priors: the Stage-1 joint-limit box, neutral-pose pull and shape L2 (``mcd.stages.priors``).

Before the passes, the Stage-1 bodies are rescaled about the camera centre by the sequence's depth
ratio (``rescale``): scaling about the camera centre is the null space of E_J, Stage 1's depth error
is mostly this one scale (its body size is a guess near the neutral shape, and the image only fixes
size / depth), and the raycast hits measure it. Then two Adam passes: translation only (the body is
rigid, so vertices move with the translation and no body-model evaluation is needed), then
translation, orientation, pose and one shape shared by the sequence. A frame whose raycast gives no usable hit (``FrameHits.status`` != "ok") keeps only
E_J, E_rigid, the temporal terms and the priors — Stage 1 plus temporal coupling — and is flagged (E_un
too is off there: without hits the Stage-1 depth may be far off, and nearest points from there
are not contacts). A sequence without a single usable frame keeps its Stage-1 bodies unchanged.

Shapes: T frames, V body vertices, P pose joints, S shape size, H x W image, M hits.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, fields

import numpy as np
import open3d as o3d
import torch

from mcd.body import load_body_model
from mcd.body.base import BodyModel, BodyParams
from mcd.config import DictConfig
from mcd.geometry.mesh import face_normals
from mcd.geometry.raycast import build_o3d_scene
from mcd.geometry.sdf import SceneSDF, grid_bounds_around, sdf_from_scene
from mcd.io.structures import SceneMesh
from mcd.stages.inputs import as_tensor, check_sequence_inputs
from mcd.stages.losses import geman_mcclure_unscaled, reprojection_term
from mcd.stages.priors import PosePrior, joint_limit_term, neutral_pull_term, pose_prior_for, shape_prior_term
from mcd.stages.raycast_contacts import FrameHits, RaycastConfig, SceneIndex, empty_hits, raycast_contacts
from mcd.stages.terms import temporal_terms, temporal_weights
from mcd.tolerances import EPS_LENGTH

__all__ = ["Stage2Config", "Stage2Timings", "Stage2Result", "run_stage2", "sequence_depth_ratio", "temporal_outliers"]

_TERMS = ("reprojection", "obs", "un", "rigid_pen", "temporal_transl", "temporal_orient", "temporal_pose", "prior", "total")


@dataclass(frozen=True)
class Stage2Config(DictConfig):
    """Stage 2 settings; the reference implementation's values, converted to our normalisation.

    raycast: raycast contact estimation (:class:`RaycastConfig`).
    keypoint_min_confidence: keypoints with confidence <= this are ignored (reference 0.3).
    rho_px: Geman-McClure scale of E_J (px, reference 100). rho_contact_m: of E_obs and E_un (m, 0.05).
    reprojection_weight: lJ = 0.01 (reference), on E_J in px^2 summed over keypoints.
    obs_weight, un_weight: lobs = lun = 100, on the mean GM over a frame's hits (unseen contacts), so
        the balance does not depend on the body mesh's resolution or on how many contacts the mask
        shows. A mean contact error of 5 cm (GM 0.5) then costs as much as ~20 px of reprojection
        error on every keypoint: the contacts fix the depth, E_J the image alignment and, through the
        shared shape, the body's size. The reference sums GM over a few hundred hits with weight 10,
        i.e. weighs the contacts 10-30x more against E_J; on an 8-frame synthetic seated sequence
        (Stage 1 fitted to noisy keypoints: PJE 168, PA-PJE 26.5 mm) 1000 gave PJE 38 / PA-PJE
        25.7 mm and 100 gave 34 / 23.6 mm, the depth within 2-4 cm either way.
    temporal_transl_weight, temporal_orient_weight, temporal_pose_weight: 10, 100, 10 (reference), on
        squared differences (m^2, rad^2) summed over the T - 1 pairs.
    rigid_pen_weight: weight of E_rigid, the mean over the body's vertices of relu(-d)^2 (m^2), d the
        signed distance to the scene's rigid parts (PROX's penetration term, without the deformable
        parts, which the body may sink into: Stage 3 deforms them). Not in the paper. The contacts
        place the body where it touches the furniture, but nothing kept the other parts out of the
        floor and the furniture's frame: on `standard` the feet of a seated body ended below the
        floor in most frames (by a median 1 cm, up to 15). 1e6 (1% of the vertices 1 cm deep cost
        as much as a 3 cm mean contact error); on the seed-1 `standard` set Stage 1+2 reached
        non-collision 97.6 / 98.3 / 98.4 / 98.8% at 0 / 3e5 / 1e6 / 3e7 (PROX's weight), with PJE
        144.3 / 143.8 / 143.9 / 146.8 mm and PA-PJE 37.0 / 37.4 / 37.9 / 38.7 mm: at 3e7 the shared
        shape and the poses bend to clear the floor. 0 gives the paper's objective.
    rigid_sdf_voxel_m, rigid_sdf_margin_m: E_rigid's signed-distance grid
        (:func:`mcd.geometry.sdf.sdf_from_scene`, built once per call): its spacing, and the margin
        around the bodies the translation pass starts from that it covers.
    joint_limit_weight, pose_prior_weight, shape_prior_weight: the Stage-1 priors scaled by lJ (Stage 1
        weights its E_J by 1): 1e4 x 0.01 = 100 on the joint-limit excess; 5 x 0.01 = 0.05 on the
        neutral-pose pull and on the shape L2 (Stage 1's last annealing step).
    pose_anchor_weight: weight of the squared distance (rad^2) of the pose to the Stage-1 pose, 100 (not
        in the paper). Stage 2 adds no information on the root-relative pose beyond what Stage 1 fitted
        except through the contacts, whose labels are imperfect; on generated sofa sequences
        (seated_shift, sit_down, default contact estimator) the pose moved by the unanchored full pass
        made PA-PJE 4-9% worse than Stage 1, with the anchor it stays within +-2% (PJE 0.2-0.25x of
        Stage 1 either way). 0 gives the paper's objective.
    transl_iterations, transl_lr: translation-only Adam pass, 100 iterations at 0.1 (reference). It
        starts, in a usable frame, from Stage 1 moved by the median offset of the contact vertices to
        their hits (the closed-form translation of E_obs), well inside the 5 cm basin of the robustifier
        even when Stage 1 is 0.6 m off.
    full_iterations, full_lr: full Adam pass on translation, orientation and pose, 100 at 1e-3
        (reference); shape_lr: Adam rate of the shared shape, 3e-3 (Anny phenotypes: 0.1 is about 6% of
        the height, so 100 iterations can correct the ~10% size error behind a depth error; faster
        rates let the contacts bend the other phenotypes).
    lr_milestones, lr_gamma: step decay, the rate is multiplied by 0.3 at 50% and 75% of each pass
        (the reference decays the full pass; we decay the translation pass too so that Adam settles
        to millimetres instead of hovering at the 0.1 m step size).
    optimize_shape: optimise the shared shape in the full pass.
    rescale: before the passes, replace the Stage-1 bodies by the shape and translations that best
        match them scaled by the sequence's depth ratio about the camera centre (the median over the
        usable frames of their hits' median hit distance / Stage-1 vertex distance). Scaling about the
        camera centre leaves every projection unchanged, so E_J does not resist it, while the
        gradient passes can only creep along it against E_J through the shape: on `standard` Stage 1's
        body sizes are off by -12% to +26% (phenotypes near neutral, ground truth spread over the
        phenotype box), and without this step Stage 2 recovered a third of that (PJE stuck at
        0.4-0.6 m on the sequences of tall people). The shape is fitted by Adam (``rescale_iterations``
        at ``rescale_lr``, inside the shape bounds) to the scaled vertices of ``rescale_frames``
        evenly spaced frames, centred per frame; each frame's translation then matches the scaled
        centroid. When the fitted shape's size (mean distance of the vertices to their centroid) misses
        the ratio by more than ``rescale_tolerance`` (5%), no body of the model is that large or small:
        the hits are not contacts (with 5% of the body's vertices mislabelled as contacts at random,
        the front-most hits of a sofa sequence lay on the wall behind and asked for 1.69x), and every
        frame falls back ("implausible_scale") instead of being registered to them. The same happens
        outside ``rescale_range`` (0.7-1.4): Stage 1 fits a body near the neutral phenotype (about
        1.7 m), so that is 1.2-2.4 m, while Anny's phenotype box reaches from a baby to a giant
        (0.33x and 1.6x were both fitted); on `standard` the true ratios are 0.89-1.26.
    outlier_window, outlier_distance: a frame whose start of the translation pass (its hits' closed-form
        translation) lies more than ``outlier_distance`` (m) from the median of the usable frames within
        ``outlier_window`` frames on either side (at least two of them) has mislabelled or misselected
        hits: it falls back ("temporal_outlier") and starts from that median. 0.15 m is about three
        times the fastest motion between two frames of the generated sequences at 5 fps and half
        the depth error a wrong cluster typically makes (on `standard`, isolated frames 0.3-0.4 m
        off between neighbours within 5 cm).
    pose_joints: pose joints optimised in the full pass; None = the pose prior's joints (the same
        default as Stage 1's ``fit_joints``). Others keep their Stage-1 value.
    nearest: nearest scene points of E_un: "surface" (closest point on the triangles) or "vertices"
        (nearest scene vertex, the paper's Chamfer); both from an index built once per scene.
    nearest_every: E_un's nearest points are re-queried every this many iterations, 5. With "surface"
        the residual is point-to-plane on the queried face (the first-order distance to the surface),
        which stays right while the body slides along the surface between queries; the queries are
        the only per-iteration cost that grows with the scene (about 3x from 18k to 1.2M vertices),
        and re-using them for five iterations left the recovered depth unchanged (to 0.1 mm) in
        benchmarks/bench_stage2.py.
    chunk_frames: the full pass evaluates the body model on at most this many frames at a time
        (gradients accumulate, so the result is the same as one batch; bounds memory).
    fit_resolution: Anny topology the passes evaluate ("low", 1,229 vertices: a body evaluation is
        about 20x cheaper than "full", Stage 2 as a whole about 2x; the parameters are the same, as
        in Stage 1); None = the input model. The raycast uses the input model, and each of its vertices is carried by the
        fit model's surface (barycentric point of the nearest rest triangle plus the offset along
        its normal; median error 0.4 mm on seated contact regions). Ignored for SMPL-X.
    """

    raycast: RaycastConfig = field(default_factory=RaycastConfig)
    keypoint_min_confidence: float = 0.3
    rho_px: float = 100.0
    rho_contact_m: float = 0.05
    reprojection_weight: float = 0.01
    obs_weight: float = 100.0
    un_weight: float = 100.0
    temporal_transl_weight: float = 10.0
    temporal_orient_weight: float = 100.0
    temporal_pose_weight: float = 10.0
    rigid_pen_weight: float = 1.0e6
    rigid_sdf_voxel_m: float = 0.03
    rigid_sdf_margin_m: float = 0.1
    joint_limit_weight: float = 100.0
    pose_prior_weight: float = 0.05
    pose_anchor_weight: float = 100.0
    shape_prior_weight: float = 0.05
    transl_iterations: int = 100
    transl_lr: float = 0.1
    full_iterations: int = 100
    full_lr: float = 1e-3
    shape_lr: float = 3e-3
    lr_milestones: tuple[float, ...] = (0.5, 0.75)
    lr_gamma: float = 0.3
    optimize_shape: bool = True
    rescale: bool = True
    rescale_frames: int = 8
    rescale_iterations: int = 60
    rescale_lr: float = 0.03
    rescale_tolerance: float = 0.05
    rescale_range: tuple[float, float] = (0.7, 1.4)
    outlier_window: int = 2
    outlier_distance: float = 0.15
    pose_joints: tuple[str, ...] | None = None
    nearest: str = "surface"
    nearest_every: int = 5
    chunk_frames: int = 64
    fit_resolution: str | None = "low"

    def __post_init__(self) -> None:
        if not isinstance(self.raycast, RaycastConfig):
            raise TypeError(f"Stage2Config.raycast: expected a RaycastConfig, got {type(self.raycast).__name__}")
        if not 0.0 <= self.keypoint_min_confidence < 1.0:
            raise ValueError(
                f"Stage2Config.keypoint_min_confidence: expected in [0, 1), got {self.keypoint_min_confidence}")
        for name in ("rho_px", "rho_contact_m", "transl_lr", "full_lr", "shape_lr", "lr_gamma", "rescale_lr",
                     "outlier_distance", "rescale_tolerance", "rigid_sdf_voxel_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"Stage2Config.{name}: expected > 0, got {getattr(self, name)}")
        for name in ("reprojection_weight", "obs_weight", "un_weight", "temporal_transl_weight",
                     "temporal_orient_weight", "temporal_pose_weight", "joint_limit_weight",
                     "pose_prior_weight", "pose_anchor_weight", "shape_prior_weight", "rigid_pen_weight",
                     "rigid_sdf_margin_m"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"Stage2Config.{name}: expected >= 0, got {getattr(self, name)}")
        for name in ("transl_iterations", "full_iterations"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 0:
                raise ValueError(f"Stage2Config.{name}: expected an integer >= 0, got {getattr(self, name)}")
        for name in ("nearest_every", "chunk_frames", "rescale_frames", "rescale_iterations", "outlier_window"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ValueError(f"Stage2Config.{name}: expected an integer >= 1, got {getattr(self, name)}")
        if not 0.0 < self.rescale_range[0] <= 1.0 <= self.rescale_range[1]:
            raise ValueError(f"Stage2Config.rescale_range: expected (low, high) with 0 < low <= 1 <= high, got "
                             f"{self.rescale_range}")
        if any(not 0.0 < m < 1.0 for m in self.lr_milestones):
            raise ValueError(f"Stage2Config.lr_milestones: expected fractions in (0, 1), got {self.lr_milestones}")
        if self.nearest not in ("surface", "vertices"):
            raise ValueError(f"Stage2Config.nearest: expected 'surface' or 'vertices', got {self.nearest!r}")
        if self.fit_resolution not in (None, "low", "full"):
            raise ValueError(
                f"Stage2Config.fit_resolution: expected None, 'low' or 'full', got {self.fit_resolution!r}")


@dataclass
class Stage2Timings:
    """Wall-clock seconds: index_build (the one-off scene index, 0 when one was passed in), raycast,
    translation_pass (with the sampling of E_rigid's grid, which depends on the bodies), full_pass,
    total (everything, index build included); n_frames: T."""

    index_build: float
    raycast: float
    translation_pass: float
    full_pass: float
    total: float
    n_frames: int

    @property
    def per_frame(self) -> float:
        """Seconds per frame, amortised over the sequence, without the one-off index build."""
        return (self.total - self.index_build) / max(self.n_frames, 1)


@dataclass
class Stage2Result:
    """Stage-2 bodies and diagnostics of T frames.

    params: BodyParams (T, ...) in the camera frame; shape is the same row for every frame (Stage 1's
        rows when no frame was usable: then params are Stage 1's).
    hits: T FrameHits, the scene contacts each frame was registered to.
    fallback: (T,) bool, frames without usable hits (Stage 1 + temporal terms only).
    flags: T strings, ``FrameHits.status`` ("ok" or why the frame fell back).
    losses: term name -> (T,) final per-frame values (weighted; temporal terms of the pair (t-1, t)
        are reported on frame t); names "reprojection", "obs", "un", "temporal_transl",
        "temporal_orient", "temporal_pose", "prior", "total".
    history: pass name ("translation", "full") -> (iterations,) total energy at each iteration.
    timings: Stage2Timings.
    """

    params: BodyParams
    hits: list[FrameHits]
    fallback: np.ndarray
    flags: list[str]
    losses: dict[str, np.ndarray]
    history: dict[str, np.ndarray]
    timings: Stage2Timings

    def frame_flags(self) -> list[list[str]]:
        """T lists of diagnostic flags: ["stage2_fallback", "stage2_<status>"] for fallback frames, [] otherwise."""
        return [[] if not fb else ["stage2_fallback", f"stage2_{flag}"] for fb, flag in zip(self.fallback, self.flags)]

    def frame_losses(self) -> list[dict[str, float]]:
        """T dicts of floats: "stage2_<term>" final weighted energies and "stage2_hits" (kept raycast hits)."""
        return [{**{f"stage2_{k}": float(v[t]) for k, v in self.losses.items()},
                 "stage2_hits": float(self.hits[t].n_hits)} for t in range(len(self.hits))]


# ----------------------------------------------------------------------------- inputs
def _check_inputs(stage1_params, keypoints, person_masks, contact_probs, scene_cam, K, dist, body_model):
    seq = check_sequence_inputs(stage1_params, keypoints, scene_cam, K, dist, body_model)
    T = seq.params.batch_size
    masks = np.asarray(person_masks.cpu() if isinstance(person_masks, torch.Tensor) else person_masks)
    if masks.ndim != 3 or len(masks) != T or masks.dtype != bool:
        raise ValueError(f"person_masks: expected a ({T}, H, W) bool array, got shape {masks.shape} "
                         f"dtype {masks.dtype}")
    probs = as_tensor(contact_probs, "contact_probs", torch.float64).cpu().numpy()
    if probs.shape != (T, body_model.num_vertices):
        raise ValueError(f"contact_probs: expected shape ({T}, {body_model.num_vertices}) (T, V), "
                         f"got {probs.shape}")
    return seq.params, seq.keypoints, masks, probs, seq.K, seq.dist


# ----------------------------------------------------------------------------- fit model
def _fit_model(body_model: BodyModel, cfg: Stage2Config) -> BodyModel:
    """The model the passes evaluate: Anny at ``cfg.fit_resolution`` (same parameters), else the input."""
    if cfg.fit_resolution is not None and body_model.name == "anny" and body_model.resolution != cfg.fit_resolution:
        fit = load_body_model("anny", resolution=cfg.fit_resolution)
        # The loaded model is shared process-wide: never convert it, use it only when dtypes agree.
        if fit.dtype == body_model.dtype:
            return fit
    return body_model


@dataclass
class _SurfaceMap:
    """Vertices of the input model as points on the fit model's surface.

    tri: (V, 3) long fit-model vertices of the carrying triangle; bary: (V, 3) barycentric weights;
    offset: (V,) distance along the triangle's unit normal, or None when the models are the same.
    """

    tri: torch.Tensor
    bary: torch.Tensor
    offset: torch.Tensor | None

    @staticmethod
    def build(model: BodyModel, fit: BodyModel) -> "_SurfaceMap":
        dt = fit.dtype
        if fit is model:
            V = model.num_vertices
            bary = torch.zeros(V, 3, dtype=dt)
            bary[:, 0] = 1.0
            return _SurfaceMap(torch.arange(V)[:, None].expand(V, 3), bary, None)
        with torch.no_grad():
            rest = model(model.default_params(1)).vertices[0].double().cpu().numpy()
            rest_fit = fit(fit.default_params(1)).vertices[0].double().cpu().numpy()
        faces = fit.faces.cpu().numpy()
        near = build_o3d_scene(rest_fit, faces).compute_closest_points(o3d.core.Tensor(rest.astype(np.float32)))
        fid = near["primitive_ids"].numpy().astype(np.int64)
        uv = near["primitive_uvs"].numpy().astype(np.float64)
        bary = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
        tri = faces[fid]
        foot = (bary[:, :, None] * rest_fit[tri]).sum(1)
        offset = ((rest - foot) * face_normals(rest_fit, faces)[fid]).sum(1)
        return _SurfaceMap(torch.as_tensor(tri), torch.as_tensor(bary, dtype=dt), torch.as_tensor(offset, dtype=dt))

    def points(self, vertices: torch.Tensor, frame: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        """(M, 3) positions of input vertices ids (M,) on the fit bodies vertices (B, Vf, 3), rows frame (M,)."""
        corners = vertices[frame[:, None], self.tri[ids]]  # (M, 3, 3)
        p = (self.bary[ids, :, None] * corners).sum(1)
        if self.offset is None:
            return p
        n = torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0], dim=-1)
        return p + self.offset[ids, None] * n / n.norm(dim=-1, keepdim=True).clamp(min=EPS_LENGTH**2)


# ----------------------------------------------------------------------------- correspondences
@dataclass
class _Pairs:
    """Rows (body vertex of a frame, scene target), sorted by frame.

    frame, vertex: (M,) long; target: (M, 3); splits: (T+1,) rows of frame t are splits[t]:splits[t+1];
    normal: (M, 3) target surface normals when the residual is point-to-plane, else None.
    """

    frame: torch.Tensor
    vertex: torch.Tensor
    target: torch.Tensor
    splits: np.ndarray
    normal: torch.Tensor | None = None

    @staticmethod
    def build(per_frame: list[tuple[np.ndarray, np.ndarray]], dtype) -> "_Pairs":
        frame = np.concatenate([np.full(len(v), t, np.int64) for t, (v, _) in enumerate(per_frame)])
        vertex = np.concatenate([v for v, _ in per_frame]).astype(np.int64)
        target = np.concatenate([p for _, p in per_frame]).reshape(-1, 3)
        splits = np.r_[0, np.cumsum([len(v) for v, _ in per_frame])].astype(np.int64)
        return _Pairs(torch.as_tensor(frame), torch.as_tensor(vertex), torch.as_tensor(target, dtype=dtype), splits)

    def rows(self, a: int, b: int) -> slice:
        return slice(int(self.splits[a]), int(self.splits[b]))


def _contact_pairs(hits: list[FrameHits], probs: np.ndarray, threshold: float, dtype) -> tuple[_Pairs, _Pairs]:
    """E_obs pairs (vertex, its hit) and E_un rows (the other contacts) of the usable frames."""
    obs, un = [], []
    for t, h in enumerate(hits):
        if not h.usable:
            obs.append((np.zeros(0, np.int64), np.zeros((0, 3))))
            un.append((np.zeros(0, np.int64), np.zeros((0, 3))))
            continue
        obs.append((h.vertex_ids, h.points))
        others = np.setdiff1d(np.flatnonzero(probs[t] >= threshold), h.vertex_ids)
        un.append((others, np.zeros((len(others), 3))))
    return _Pairs.build(obs, dtype), _Pairs.build(un, dtype)


def _per_frame_mean(values: torch.Tensor, frame: torch.Tensor, splits: np.ndarray, a: int, b: int) -> torch.Tensor:
    """(b - a,) mean of the rows' values per frame (0 for frames without rows)."""
    out = torch.zeros(b - a, dtype=values.dtype).index_add(0, frame - a, values)
    counts = torch.as_tensor(np.diff(splits[a:b + 1]), dtype=values.dtype)
    return out / counts.clamp(min=1)


# ----------------------------------------------------------------------------- energy
@dataclass
class _Problem:
    """Constant inputs of the energy: keypoints (T, 25, 3) with ignored ones at confidence 0,
    K, dist, the pairs, the input model's vertices on the fit model, the pose prior, the neutral
    shape, the rigid scene's signed distance (None: E_rigid off) with the (T, V) fit-model vertices
    E_rigid queries (:func:`_rigid_term`), and the config."""

    keypoints: torch.Tensor
    K: torch.Tensor
    dist: torch.Tensor | None
    obs: _Pairs
    un: _Pairs
    surface: _SurfaceMap
    prior: PosePrior
    neutral_shape: torch.Tensor
    rigid_sdf: SceneSDF | None
    rigid_near: torch.Tensor | None
    cfg: Stage2Config


def _data_terms(pb: _Problem, a: int, b: int, vert_obs: torch.Tensor, vert_un: torch.Tensor,
                keypoints3d: torch.Tensor) -> dict[str, torch.Tensor]:
    """Weighted per-frame (b - a,) E_J, E_obs, E_un of frames a..b-1.

    vert_obs, vert_un: body vertices of the pair rows of these frames; keypoints3d: (b - a, 25, 3).
    """
    cfg = pb.cfg
    rho2 = cfg.rho_contact_m
    ro, ru = pb.obs.rows(a, b), pb.un.rows(a, b)
    gm_obs = geman_mcclure_unscaled((vert_obs - pb.obs.target[ro]).square().sum(-1), rho2)
    d_un = vert_un - pb.un.target[ru]
    sq_un = d_un.square().sum(-1) if pb.un.normal is None else (d_un * pb.un.normal[ru]).sum(-1).square()
    gm_un = geman_mcclure_unscaled(sq_un, rho2)
    return {
        "reprojection": cfg.reprojection_weight * reprojection_term(
            keypoints3d, pb.keypoints[a:b], pb.K, pb.dist, rho=cfg.rho_px),
        "obs": cfg.obs_weight * _per_frame_mean(gm_obs, pb.obs.frame[ro], pb.obs.splits, a, b),
        "un": cfg.un_weight * _per_frame_mean(gm_un, pb.un.frame[ru], pb.un.splits, a, b),
    }


def _rigid_term(pb: _Problem, vertices: torch.Tensor, a: int, refresh: bool) -> torch.Tensor:
    """Weighted (B,) E_rigid of the fit-model vertices (B, V, 3) of frames a..a+B-1.

    Only the vertices that lay within a grid cell of the rigid scene, or inside it, at the last
    refresh are queried (``refresh`` re-selects them): between refreshes a vertex moves by
    millimetres, and querying all of them made the full pass 50% slower.
    """
    out = vertices.new_zeros(len(vertices))
    if pb.rigid_sdf is None:
        return out
    rows = slice(a, a + len(vertices))
    if refresh:
        with torch.no_grad():
            pb.rigid_near[rows] = pb.rigid_sdf.query(vertices) < pb.rigid_sdf.voxel_size
    frame, vertex = pb.rigid_near[rows].nonzero(as_tuple=True)
    depth2 = torch.relu(-pb.rigid_sdf.query(vertices[frame, vertex])).square()
    return pb.cfg.rigid_pen_weight * out.index_add(0, frame, depth2) / vertices.shape[1]


def _temporal_terms(pb: _Problem, transl, orient, pose) -> dict[str, torch.Tensor]:
    """Weighted (T,) temporal terms (:func:`mcd.stages.terms.temporal_terms`, chordal orientation change)."""
    return temporal_terms(transl, orient, pose, temporal_weights(pb.cfg), orientation="chordal")


def _prior_term(pb: _Problem, pose: torch.Tensor, shape: torch.Tensor, pose1: torch.Tensor) -> torch.Tensor:
    """Weighted (B,) priors of B frames; the shared shape's prior is counted once per frame.

    pose, pose1: (B, P, 3) current and Stage-1 poses.
    """
    cfg = pb.cfg
    return (cfg.joint_limit_weight * joint_limit_term(pose, pb.prior)
            + cfg.pose_prior_weight * neutral_pull_term(pose, pb.prior)
            + cfg.pose_anchor_weight * (pose - pose1).square().flatten(1).sum(-1)
            + cfg.shape_prior_weight * shape_prior_term(shape, pb.neutral_shape))


def _check_finite(value: torch.Tensor, what: str, iteration: int) -> None:
    if not torch.isfinite(value).all():
        raise FloatingPointError(f"Stage 2 {what}: non-finite energy at iteration {iteration}; "
                                 "the optimisation diverged (inputs were finite)")


def _scheduler(opt: torch.optim.Optimizer, cfg: Stage2Config, iterations: int):
    milestones = sorted({max(1, int(round(m * iterations))) for m in cfg.lr_milestones})
    return torch.optim.lr_scheduler.MultiStepLR(opt, milestones=milestones, gamma=cfg.lr_gamma)


def _refresh_un_targets(pb: _Problem, rows: slice, vert_un: torch.Tensor, index: SceneIndex) -> None:
    """Re-query the nearest scene points of E_un's rows from their current vertices (M_rows, 3).

    With surface normals the residual is point-to-plane: its gradient equals the distance-to-surface
    gradient at the query, and, unlike the point-to-point one, it stays right while the body slides
    along a flat surface between two queries.
    """
    if len(vert_un) == 0:
        return
    near = index.nearest(vert_un.detach().cpu().numpy())
    dt = pb.un.target.dtype
    pb.un.target[rows] = torch.as_tensor(near.points, dtype=dt)
    if near.normals is not None:
        if pb.un.normal is None:
            pb.un.normal = torch.zeros_like(pb.un.target)
        pb.un.normal[rows] = torch.as_tensor(near.normals, dtype=dt)


# ----------------------------------------------------------------------------- passes
def sequence_depth_ratio(hits: list[FrameHits]) -> float | None:
    """The sequence's depth correction: median over usable frames of their hits' median depth ratio
    (hit distance / Stage-1 vertex distance; rays through body gaps excluded), None without any."""
    ratios = [float(np.median(h.depth_ratio[~h.through_gap])) for h in hits
              if h.usable and (~h.through_gap).any()]
    return float(np.median(ratios)) if ratios else None


def _rescaled_start(model: BodyModel, params: BodyParams, ratio: float, cfg: Stage2Config) -> BodyParams | None:
    """Bodies of one shared shape closest to ``params`` (T, ...) scaled by ``ratio`` about the camera centre,
    or None when no shape of the model reaches that size (within ``cfg.rescale_tolerance``).

    Pose and orientation are kept; the shape is fitted on the centred vertices of ``cfg.rescale_frames``
    evenly spaced frames, then each frame's translation matches the scaled centroid.
    """
    T = params.batch_size
    frames = np.unique(np.linspace(0, T - 1, min(T, cfg.rescale_frames)).round().astype(np.int64))
    sub = params.index(torch.as_tensor(frames))
    with torch.no_grad():
        target = ratio * model(sub).vertices
    target = target - target.mean(1, keepdim=True)
    shape = params.shape[0].clone().requires_grad_(True)
    opt = torch.optim.Adam([shape], lr=cfg.rescale_lr)
    lo, hi = model.shape_bounds
    for it in range(cfg.rescale_iterations):
        v = model(sub.replace(shape=shape.expand(len(frames), -1))).vertices
        loss = (v - v.mean(1, keepdim=True) - target).square().sum(-1).mean()
        _check_finite(loss, "rescale", it)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            shape.clamp_(lo, hi)
    with torch.no_grad():
        v = model(sub.replace(shape=shape.expand(len(frames), -1))).vertices
        reached = float((v - v.mean(1, keepdim=True)).norm(dim=-1).mean() / target.norm(dim=-1).mean()) * ratio
    if abs(reached / ratio - 1.0) > cfg.rescale_tolerance:
        return None
    shape = shape.detach().expand(T, -1).clone()
    with torch.no_grad():
        centroid_old = torch.cat([model(params.index(slice(a, a + cfg.chunk_frames))).vertices.mean(1)
                                  for a in range(0, T, cfg.chunk_frames)])
        moved = params.replace(shape=shape)
        centroid_new = torch.cat([model(moved.index(slice(a, a + cfg.chunk_frames))).vertices.mean(1)
                                  for a in range(0, T, cfg.chunk_frames)])
    return moved.replace(transl=params.transl + ratio * centroid_old - centroid_new)


def _initial_translation(pb: _Problem, vertices: torch.Tensor, transl: torch.Tensor) -> torch.Tensor:
    """(T, 3) start of the translation pass: a frame with hits moves by the median offset from its
    contact vertices to their hits (the robust closed-form translation of E_obs), others stay.

    vertices: (T, V_fit, 3) fit-model bodies of translations transl (T, 3).
    """
    out = transl.clone()
    v_obs = pb.surface.points(vertices, pb.obs.frame, pb.obs.vertex)
    for t in range(len(out)):
        rows = pb.obs.rows(t, t + 1)
        if rows.stop > rows.start:
            out[t] += (pb.obs.target[rows] - v_obs[rows]).median(0).values
    return out


def temporal_outliers(transl: np.ndarray, usable: np.ndarray, window: int, distance: float) -> np.ndarray:
    """(T,) bool: usable frames whose translation (T, 3) is farther than ``distance`` from the median of the
    usable frames within ``window`` frames on either side (frames with fewer than two such neighbours are
    kept)."""
    T = len(transl)
    out = np.zeros(T, dtype=bool)
    for t in np.flatnonzero(usable):
        near = [u for u in range(max(0, t - window), min(T, t + window + 1)) if u != t and usable[u]]
        if len(near) >= 2:
            out[t] = np.linalg.norm(transl[t] - np.median(transl[near], axis=0)) > distance
    return out


def _translation_pass(pb: _Problem, params: BodyParams, vertices: torch.Tensor, keypoints3d: torch.Tensor,
                      index: SceneIndex, start: torch.Tensor) -> tuple[torch.Tensor, np.ndarray]:
    """Adam on (T, 3) translations of rigid bodies, from start (T, 3).

    params: the bodies that gave vertices (T, V, 3) and keypoints3d (T, 25, 3).
    """
    cfg = pb.cfg
    T = params.batch_size
    transl0 = params.transl
    v_obs0 = pb.surface.points(vertices, pb.obs.frame, pb.obs.vertex)
    v_un0 = pb.surface.points(vertices, pb.un.frame, pb.un.vertex)
    transl = start.clone().requires_grad_(True)
    opt = torch.optim.Adam([transl], lr=cfg.transl_lr)
    sched = _scheduler(opt, cfg, cfg.transl_iterations)
    history = np.zeros(cfg.transl_iterations)
    for it in range(cfg.transl_iterations):
        delta = transl - transl0
        v_obs = v_obs0 + delta[pb.obs.frame]
        v_un = v_un0 + delta[pb.un.frame]
        if it % cfg.nearest_every == 0:
            _refresh_un_targets(pb, pb.un.rows(0, T), v_un, index)
        terms = _data_terms(pb, 0, T, v_obs, v_un, keypoints3d + delta[:, None])
        temporal = _temporal_terms(pb, transl, params.global_orient, params.pose)
        loss = sum(x.sum() for x in terms.values()) + temporal["temporal_transl"].sum()
        _check_finite(loss, "translation pass", it)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        history[it] = float(loss.detach())
    return transl.detach(), history


@dataclass
class _Variables:
    """Optimised tensors of the full pass: transl (T, 3), orient (T, 3), pose_sel (T, J, 3) of the
    optimised joints (indices pose_index into the P pose joints), shape (S,) shared, or (T, S) when
    Stage 1's bodies are kept as they are."""

    transl: torch.Tensor
    orient: torch.Tensor
    pose_sel: torch.Tensor
    shape: torch.Tensor
    pose_index: torch.Tensor
    pose_base: torch.Tensor

    def pose(self, a: int, b: int) -> torch.Tensor:
        """(b - a, P, 3) full pose of frames a..b-1."""
        return self.pose_base[a:b].index_copy(1, self.pose_index, self.pose_sel[a:b])

    def shape_rows(self, a: int, b: int) -> torch.Tensor:
        return self.shape.expand(b - a, -1) if self.shape.ndim == 1 else self.shape[a:b]

    def params(self, a: int, b: int) -> BodyParams:
        return BodyParams(shape=self.shape_rows(a, b), pose=self.pose(a, b),
                          global_orient=self.orient[a:b], transl=self.transl[a:b])


def _chunk_energy(pb: _Problem, var: _Variables, model: BodyModel, a: int, b: int, index: SceneIndex | None):
    """Weighted per-frame data + prior terms of frames a..b-1; refreshes E_un's targets when index is given."""
    out = model(var.params(a, b))
    ro, ru = pb.obs.rows(a, b), pb.un.rows(a, b)
    v_obs = pb.surface.points(out.vertices, pb.obs.frame[ro] - a, pb.obs.vertex[ro])
    v_un = pb.surface.points(out.vertices, pb.un.frame[ru] - a, pb.un.vertex[ru])
    if index is not None:
        _refresh_un_targets(pb, ru, v_un, index)
    terms = _data_terms(pb, a, b, v_obs, v_un, out.keypoints)
    terms["rigid_pen"] = _rigid_term(pb, out.vertices, a, refresh=index is not None)
    terms["prior"] = _prior_term(pb, var.pose(a, b), var.shape_rows(a, b), var.pose_base[a:b])
    return terms


def _full_pass(pb: _Problem, var: _Variables, model: BodyModel, index: SceneIndex) -> np.ndarray:
    cfg = pb.cfg
    T = var.transl.shape[0]
    groups = [{"params": [var.transl, var.orient, var.pose_sel], "lr": cfg.full_lr}]
    if cfg.optimize_shape:
        groups.append({"params": [var.shape], "lr": cfg.shape_lr})
    opt = torch.optim.Adam(groups)
    sched = _scheduler(opt, cfg, cfg.full_iterations)
    history = np.zeros(cfg.full_iterations)
    shape_min, shape_max = model.shape_bounds
    for it in range(cfg.full_iterations):
        opt.zero_grad(set_to_none=True)
        refresh = index if it % cfg.nearest_every == 0 else None
        total = 0.0
        for a in range(0, T, cfg.chunk_frames):
            b = min(T, a + cfg.chunk_frames)
            loss = sum(x.sum() for x in _chunk_energy(pb, var, model, a, b, refresh).values())
            _check_finite(loss, "full pass", it)
            loss.backward()
            total += float(loss.detach())
        temporal = _temporal_terms(pb, var.transl, var.orient, var.pose(0, T))
        loss = sum(x.sum() for x in temporal.values())
        loss.backward()
        total += float(loss.detach())
        opt.step()
        sched.step()
        with torch.no_grad():
            var.shape.clamp_(shape_min, shape_max)
        history[it] = total
    return history


def _rigid_sdf(scene_cam: SceneMesh, vertices: torch.Tensor, cfg: Stage2Config) -> SceneSDF | None:
    """E_rigid's grid around (T, V, 3) bodies: the signed distance of the scene without its deformable
    faces; None when E_rigid is off or nothing is rigid."""
    faces = scene_cam.faces[~scene_cam.deformable[scene_cam.faces].any(1)]
    if cfg.rigid_pen_weight == 0 or len(faces) == 0:
        return None
    # Only negative values are read: a cap of two cells keeps the interpolation exact at the surface.
    return sdf_from_scene(scene_cam.vertices, faces, scene_cam.part_ids, voxel_size=cfg.rigid_sdf_voxel_m,
                          truncation=2 * cfg.rigid_sdf_voxel_m,
                          bounds=grid_bounds_around(vertices, cfg.rigid_sdf_margin_m))


# ----------------------------------------------------------------------------- entry point
def run_stage2(
    stage1_params: BodyParams,
    keypoints,
    person_masks,
    contact_probs,
    scene_cam: SceneMesh,
    K,
    dist,
    body_model: BodyModel,
    config: Stage2Config | None = None,
    scene_index: SceneIndex | None = None,
) -> Stage2Result:
    """Stage 2 on a sequence of T frames, everything in the camera frame.

    stage1_params: BodyParams (T, ...) of Stage 1 (camera frame). keypoints: (T, 25, 3) BODY_25 (u, v,
    confidence). person_masks: (T, H, W) bool. contact_probs: (T, V) body-contact probabilities.
    scene_cam: the rest scene in the camera frame (:func:`world_to_camera_scene`). K: (3, 3);
    dist: (5,) or None. body_model: the model of stage1_params and contact_probs (V vertices).
    scene_index: a prebuilt :class:`SceneIndex` of scene_cam (built here when None; pass one to reuse
    it across sequences of the same scene). Deterministic: same inputs and config, same result.
    """
    start = time.perf_counter()
    cfg = Stage2Config() if config is None else config
    if not isinstance(cfg, Stage2Config):
        raise TypeError(f"config: expected a Stage2Config, got {type(cfg).__name__}")
    params, kp, masks, probs, K_t, dist_t = _check_inputs(
        stage1_params, keypoints, person_masks, contact_probs, scene_cam, K, dist, body_model)
    T = params.batch_size
    dt = body_model.dtype

    build = 0.0
    if scene_index is None:
        scene_index = SceneIndex.from_scene(scene_cam, nearest=cfg.nearest)
        build = scene_index.build_seconds
    elif not isinstance(scene_index, SceneIndex):
        raise TypeError(f"scene_index: expected a SceneIndex or None, got {type(scene_index).__name__}")
    elif scene_index.nearest_kind != cfg.nearest:
        raise ValueError(f"scene_index: built with nearest={scene_index.nearest_kind!r}, config asks "
                         f"nearest={cfg.nearest!r}")

    t0 = time.perf_counter()
    with torch.no_grad():
        body1_vertices = torch.cat([body_model(params.index(slice(a, a + cfg.chunk_frames))).vertices
                                    for a in range(0, T, cfg.chunk_frames)]).cpu().numpy()
    faces = body_model.faces.cpu().numpy()
    hits = raycast_contacts(body1_vertices, faces, probs, masks, K_t.cpu().numpy(),
                            None if dist_t is None else dist_t.cpu().numpy(), scene_index, cfg.raycast)
    t_raycast = time.perf_counter() - t0

    kp = kp.clone()
    kp[..., 2] = torch.where(kp[..., 2] > cfg.keypoint_min_confidence, kp[..., 2], torch.zeros_like(kp[..., 2]))
    fit_model = _fit_model(body_model, cfg)
    prior = pose_prior_for(fit_model).to(dt)
    surface = _SurfaceMap.build(body_model, fit_model)

    def problem(hits):
        obs, un = _contact_pairs(hits, probs, cfg.raycast.contact_threshold, dt)
        return _Problem(keypoints=kp, K=K_t, dist=dist_t, obs=obs, un=un, surface=surface, prior=prior,
                        neutral_shape=fit_model.default_shape().to(dt), rigid_sdf=None, rigid_near=None, cfg=cfg)

    pb = problem(hits)
    # One shape for the sequence: the translation pass moves rigid bodies of that shape.
    t0 = time.perf_counter()
    start_params = params.replace(shape=params.shape.mean(0).expand(T, -1).clone())
    ratio = sequence_depth_ratio(hits) if cfg.rescale else None
    plausible = ratio is not None and cfg.rescale_range[0] <= ratio <= cfg.rescale_range[1]
    rescaled = _rescaled_start(fit_model, start_params, ratio, cfg) if plausible else None
    if rescaled is not None:
        start_params = rescaled
    elif ratio is not None:
        # The hits ask for a body size no shape has: they are not contacts (mislabelled vertices seen
        # against the walls behind), so no frame is registered to them.
        hits = [empty_hits("implausible_scale", h.counts) if h.usable else h for h in hits]
        pb = problem(hits)
    shape = start_params.shape[0]
    with torch.no_grad():
        body_shared = fit_model(start_params)
    init = _initial_translation(pb, body_shared.vertices, start_params.transl)
    usable = np.array([h.usable for h in hits])
    outliers = temporal_outliers(init.cpu().numpy(), usable, cfg.outlier_window, cfg.outlier_distance)
    if outliers.any():
        for t in np.flatnonzero(outliers):
            hits[t] = empty_hits("temporal_outlier", hits[t].counts)
            near = [u for u in range(max(0, t - cfg.outlier_window), min(T, t + cfg.outlier_window + 1))
                    if usable[u] and not outliers[u]]
            init[t] = init[near].median(0).values if near else start_params.transl[t]
        pb = problem(hits)
    joints = list(prior.joint_names) if cfg.pose_joints is None else list(cfg.pose_joints)
    pose_index = torch.as_tensor(fit_model.pose_index(joints), dtype=torch.long)
    if not any(h.usable for h in hits):
        # Without a single scene contact the passes only smooth Stage 1 over time and average its
        # shape, which does not fix its depth: on the 10 px keypoint-noise stress level that made
        # PJE 2.6% worse than Stage 1. The sequence keeps Stage 1's bodies, every frame flagged.
        var = _Variables(transl=params.transl, orient=params.global_orient, pose_sel=params.pose[:, pose_index],
                         shape=params.shape, pose_index=pose_index, pose_base=params.pose)
        hist_t, hist_f, t_full = np.zeros(0), np.zeros(0), 0.0
        t_transl = time.perf_counter() - t0
    else:
        pb.rigid_sdf = _rigid_sdf(scene_cam, body_shared.vertices + (init - start_params.transl)[:, None], cfg)
        pb.rigid_near = torch.ones(body_shared.vertices.shape[:2], dtype=torch.bool)
        transl, hist_t = _translation_pass(pb, start_params, body_shared.vertices, body_shared.keypoints,
                                           scene_index, init)
        t_transl = time.perf_counter() - t0
        t0 = time.perf_counter()
        var = _Variables(transl=transl.clone().requires_grad_(True),
                         orient=params.global_orient.clone().requires_grad_(True),
                         pose_sel=params.pose[:, pose_index].clone().requires_grad_(True),
                         shape=shape.clone().requires_grad_(cfg.optimize_shape),
                         pose_index=pose_index, pose_base=params.pose)
        hist_f = _full_pass(pb, var, fit_model, scene_index)
        t_full = time.perf_counter() - t0

    with torch.no_grad():
        final = var.params(0, T).detach()
        chunks = [_chunk_energy(pb, var, fit_model, a, min(T, a + cfg.chunk_frames), scene_index)
                  for a in range(0, T, cfg.chunk_frames)]
        losses = {k: torch.cat([c[k] for c in chunks]) for k in chunks[0]}
        losses.update(_temporal_terms(pb, var.transl, var.orient, var.pose(0, T)))
        losses["total"] = sum(losses[k] for k in _TERMS[:-1])
    for f in fields(BodyParams):
        if not torch.isfinite(getattr(final, f.name)).all():
            raise FloatingPointError(f"Stage 2: non-finite {f.name} in the result")
    flags = [h.status for h in hits]
    return Stage2Result(
        params=final,
        hits=hits,
        fallback=np.array([not h.usable for h in hits]),
        flags=flags,
        losses={k: losses[k].detach().cpu().numpy().astype(np.float64) for k in _TERMS},
        history={"translation": hist_t, "full": hist_f},
        timings=Stage2Timings(index_build=build, raycast=t_raycast, translation_pass=t_transl, full_pass=t_full,
                              total=time.perf_counter() - start, n_frames=T),
    )
