"""The PROX baseline (Hassan et al. 2019, RGB-only): Stage 1 refined against a rigid, static scene.

Starting from the Stage-1 bodies, PROX minimises, jointly over the T frames of a sequence,

    E = lJ E_J + priors + lpen E_pen + lc E_contact + ltt E_tt + lto E_to + ltp E_tp

* E_J: the reprojection term of Stages 1 and 2 (``mcd.energy.reprojection.reprojection_term``, px^2),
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

from mcd.baselines.config import PROX_CONTACT_PARTS, BaselineConfig, ProxConfig
from mcd.baselines.scene import BaselineScene
from mcd.geometry.sdf import grid_bounds_around
from mcd.body import BodyModel, BodyParams
from mcd.body.transfer import transfer_vertex_labels
from mcd.geometry import vertex_normals
from mcd.geometry.nearest import ScenePoints
from mcd.io.structures import SceneMesh
from mcd.stages.inputs import check_model_and_params, check_sequence_inputs, confident_keypoints
from mcd.stages.report import FrameReport
from mcd.energy.contact import contact_term as contact_term_mean
from mcd.energy.penetration import sdf_penetration_term
from mcd.energy.prior_sum import PriorWeights, prior_sum
from mcd.energy.reprojection import reprojection_term
from mcd.optim.loop import chunked_adam, milestone_scheduler
from mcd.stages.variables import SequenceVariables
from mcd.energy.temporal import check_frame_gaps, temporal_terms, temporal_weights

__all__ = [
    "BaselineTimings",
    "BaselineResult",
    "BaselineProblem",
    "contact_term",
    "ContactTerm",
    "fit_baseline",
    "prox_contact_sets",
    "run_prox",
]

#: Frame flags of :class:`BaselineResult`.
FLAG_NO_CONTACT = "no_contact"  # no active contact at the end (E_contact did not act on this frame)
FLAG_PENETRATING = "penetrating"  # some vertex still deeper than ``penetration_flag_m`` in the scene
FLAG_OUTSIDE_SDF = "outside_sdf"  # some vertex left the SDF grid near the scene (penetration unseen there)

_TERMS = ("reprojection", "prior", "penetration", "contact", "temporal_transl", "temporal_orient",
          "temporal_pose", "total")


# ----------------------------------------------------------------------------- terms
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
    with torch.no_grad():
        facing = -(normals * tgt_n).sum(-1)
        active = ((points - tgt).square().sum(-1) < radius**2) & (facing > math.cos(math.radians(angle_deg)))
    return ContactTerm(energy=contact_term_mean(points[active], tgt[active], frame[active], n_frames, rho),
                       active=active)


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
    method: the baseline's name (its config's ``method``), the prefix of its report keys.
    """

    params: BodyParams
    contact_sets: np.ndarray
    active_contacts: np.ndarray
    flags: list[tuple[str, ...]]
    losses: dict[str, np.ndarray]
    max_penetration_m: np.ndarray
    history: np.ndarray
    timings: BaselineTimings
    method: str

    def frame_reports(self) -> list[FrameReport]:
        """T reports: flags "<method>_<flag>", losses "<method>_<term>" (final weighted values)."""
        return [FrameReport(flags=[f"{self.method}_{f}" for f in self.flags[t]],
                            losses={f"{self.method}_{k}": float(v[t]) for k, v in self.losses.items()})
                for t in range(len(self.flags))]


# ----------------------------------------------------------------------------- inputs
def _check_inputs(stage1_params, keypoints, scene_cam, K, dist, body_model, contact_sets):
    seq = check_sequence_inputs(stage1_params, keypoints, scene_cam, K, dist, body_model)
    T = seq.params.batch_size
    sets = np.asarray(contact_sets)
    if sets.shape != (T, body_model.num_vertices) or sets.dtype != bool:
        raise ValueError(f"contact sets: expected a ({T}, {body_model.num_vertices}) (T, V) bool array, "
                         f"got shape {sets.shape} dtype {sets.dtype}")
    return seq.keypoints, seq.K, seq.dist


# ----------------------------------------------------------------------------- energy
class BaselineProblem:
    """The baseline energy of one sequence: its constant inputs and the weighted terms of given bodies.

    model: the body model evaluated (V vertices). keypoints: (T, 25, 3) BODY_25 (u, v, confidence);
    those at or below ``config.keypoint_min_confidence`` are ignored. K: (3, 3); dist: (5,) or None
    (tensors of the model's dtype). scene: the :class:`BaselineScene`. contact_sets: (T, V) bool
    candidates on ``model``'s vertices. The candidates' nearest scene points are kept between
    evaluations and re-queried when ``refresh`` is asked. gaps: (T,) frame gaps of the temporal
    terms (:func:`mcd.energy.temporal.check_frame_gaps`) or None.
    """

    def __init__(self, model: BodyModel, keypoints: torch.Tensor, K: torch.Tensor, dist: torch.Tensor | None,
                 scene: BaselineScene, contact_sets: np.ndarray, config: BaselineConfig,
                 gaps: torch.Tensor | None = None):
        self.model, self.K, self.dist, self.scene, self.cfg, self.gaps = model, K, dist, scene, config, gaps
        self.keypoints = confident_keypoints(keypoints, config.keypoint_min_confidence)
        frame, vertex = np.nonzero(contact_sets)  # row-major: rows sorted by frame
        self.frame, self.vertex = torch.as_tensor(frame), torch.as_tensor(vertex)
        self.splits = np.searchsorted(frame, np.arange(len(contact_sets) + 1)).astype(np.int64)
        M = len(frame)
        self.targets = ScenePoints(np.zeros((M, 3)), np.zeros((M, 3)), np.full(M, np.inf))
        self.prior = model.pose_prior().to(model.dtype)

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
        weights = PriorWeights(cfg.joint_limit_weight, cfg.pose_prior_weight, hyperbend=cfg.hyperbend_weight)
        terms = {
            "reprojection": cfg.reprojection_weight * reprojection_term(
                out.keypoints, self.keypoints[start:end], self.K, self.dist, rho=cfg.rho_px),
            "prior": prior_sum(params.pose, self.prior, weights),
            "penetration": sdf_penetration_term(out.vertices, self.scene.sdf, weight=cfg.penetration_weight),
            "contact": cfg.contact_weight * contact.energy,
        }
        return terms, contact.active, out.vertices

    def temporal(self, params: BodyParams) -> dict[str, torch.Tensor]:
        """Weighted (T,) temporal terms of the whole sequence's BodyParams (T, ...)."""
        return temporal_terms(params.transl, params.global_orient, params.pose, temporal_weights(self.cfg),
                              gaps=self.gaps)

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
def _optimise(pb: BaselineProblem, var: SequenceVariables) -> np.ndarray:
    """Adam on the variables; the body model runs chunk by chunk (gradients accumulate). (iterations,) totals."""
    cfg = pb.cfg
    T = pb.n_frames
    groups = [{"params": [var.transl], "lr": cfg.lr}, {"params": [var.orient, var.pose_sel], "lr": cfg.pose_lr}]

    def chunk_loss(a: int, b: int, it: int) -> torch.Tensor:
        terms, _, _ = pb.frame_terms(var.params(a, b), a, refresh=it % cfg.nearest_every == 0)
        return sum(v.sum() for v in terms.values())

    return chunked_adam(groups, cfg.iterations, milestone_scheduler(cfg.lr_milestones, cfg.lr_gamma, cfg.iterations),
                        T, cfg.chunk_frames, chunk_loss,
                        lambda it: sum(v.sum() for v in pb.temporal(var.params(0, T)).values()), what="baseline fit")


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
    frame_gaps: np.ndarray | None = None,
) -> BaselineResult:
    """The optimisation shared by PROX and POSA, with given contact candidates.

    stage1_params: BodyParams (T, ...) of Stage 1 (camera frame). keypoints: (T, 25, 3) BODY_25 (u, v,
    confidence). scene_cam: the rest scene in the camera frame. K: (3, 3); dist: (5,) or None.
    body_model: the model of stage1_params (V vertices). contact_sets: (T, V) bool candidates.
    config: a :class:`BaselineConfig` (or subclass). scene: a prebuilt :class:`BaselineScene` of
    scene_cam (built here around the Stage-1 bodies when None; pass one to share it between
    methods and sequences of a scene). frame_gaps: (T,) time between frames in nominal periods for
    the temporal terms; None: evenly spaced. Deterministic: same inputs and config, same result.
    """
    start = time.perf_counter()
    if not isinstance(config, BaselineConfig):
        raise TypeError(f"config: expected a BaselineConfig, got {type(config).__name__}")
    cfg = config
    kp, K_t, dist_t = _check_inputs(stage1_params, keypoints, scene_cam, K, dist, body_model, contact_sets)
    sets = np.asarray(contact_sets)
    model = body_model.fitting_model(cfg.fit_resolution)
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
    pb = BaselineProblem(model, kp, K_t, dist_t, scene, transfer_vertex_labels(sets, body_model, model), cfg,
                         check_frame_gaps(frame_gaps, T, model.dtype))
    joints = list(pb.prior.joint_names) if cfg.pose_joints is None else list(cfg.pose_joints)
    pose_index = torch.as_tensor(model.pose_index(joints), dtype=torch.long)
    var = SequenceVariables.start(params, pose_index)
    history = _optimise(pb, var)

    with torch.no_grad():
        final = var.params(0, T).detach()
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
        method=cfg.method,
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
    frame_gaps: np.ndarray | None = None,
) -> BaselineResult:
    """The PROX baseline on T frames (see the module docstring); arguments as :func:`fit_baseline`,
    the contact candidates being ``config.contact_parts`` in every frame."""
    cfg = ProxConfig() if config is None else config
    if not isinstance(cfg, ProxConfig):
        raise TypeError(f"config: expected a ProxConfig, got {type(cfg).__name__}")
    check_model_and_params(body_model, stage1_params)  # before the contact sets use them
    sets = prox_contact_sets(body_model, stage1_params.batch_size, cfg.contact_parts)
    return fit_baseline(stage1_params, keypoints, scene_cam, K, dist, body_model, sets, cfg, scene, frame_gaps)
