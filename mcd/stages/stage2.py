"""Stage 2: raycast scene contacts and global pose optimisation (paper section 3.3; docs/method.md).

E2 = lJ E_J + lobs E_obs + lun E_un + lrigid E_rigid + temporal terms + priors, summed over the T frames
of a sequence and minimised jointly (the temporal terms couple consecutive frames):

* E_J: the Stage-1 reprojection term (``mcd.energy.reprojection.reprojection_term``, px^2), keypoints with
  confidence <= ``energy.keypoint_min_confidence`` ignored;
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
* priors: the Stage-1 joint-limit box, neutral-pose pull and shape L2 (``mcd.energy.priors``).

Before the passes, the Stage-1 bodies are rescaled about the camera centre by the sequence's depth
ratio (``rescale``): scaling about the camera centre is the null space of E_J, Stage 1's depth error
is mostly this one scale (its body size is a guess near the neutral shape, and the image only fixes
size / depth), and the raycast hits measure it. Then two Adam passes: translation only (the body is
rigid, so vertices move with the translation and no body-model evaluation is needed), then
translation, orientation, pose and one shape shared by the sequence. A frame whose raycast gives no usable hit (``FrameHits.status`` != "ok") keeps only
E_J, E_rigid, the temporal terms and the priors — Stage 1 plus temporal coupling, started from Stage 1
moved by the correction interpolated from the frames with hits — and is flagged (E_un
too is off there: without hits the Stage-1 depth may be far off, and nearest points from there
are not contacts). A sequence without a single usable frame keeps its Stage-1 bodies unchanged.

Shapes: T frames, V body vertices, P pose joints, S shape size, H x W image, M hits.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, fields

import numpy as np
import torch

from mcd.body.base import BodyModel, BodyParams
from mcd.body.topology import SurfaceMap
from mcd.geometry.sdf import SceneSDF, grid_bounds_around, sdf_from_scene
from mcd.io.structures import SceneMesh
from mcd.stages.inputs import check_contact_probs, check_sequence_inputs, confident_keypoints
from mcd.body.pose_prior import PosePrior
from mcd.energy.contact import contact_term
from mcd.energy.penetration import sdf_penetration_term
from mcd.energy.prior_sum import prior_sum
from mcd.energy.reprojection import reprojection_term
from mcd.energy.temporal import check_frame_gaps, temporal_terms, temporal_weights
from mcd.stages.raycast_contacts import SceneIndex, empty_hits, raycast_contacts
from mcd.stages.stage2_config import Stage2Config
from mcd.stages.contact_pairs import ContactPairs, contact_pairs
from mcd.stages.stage2_result import Stage2Result, Stage2Timings
from mcd.stages.stage2_start import (interpolated_offsets, rescaled_start, sequence_depth_ratio, stage2_realigned,
                                     temporal_outliers)
from mcd.stages.variables import SequenceVariables
from mcd.optim.loop import chunked_adam, milestone_scheduler

__all__ = ["run_stage2"]

_TERMS = ("reprojection", "obs", "un", "rigid_pen", "temporal_transl", "temporal_orient", "temporal_pose", "prior", "total")


# ----------------------------------------------------------------------------- inputs
def _check_inputs(stage1_params, keypoints, person_masks, contact_probs, scene_cam, K, dist, body_model):
    seq = check_sequence_inputs(stage1_params, keypoints, scene_cam, K, dist, body_model)
    T = seq.params.batch_size
    masks = np.asarray(person_masks.cpu() if isinstance(person_masks, torch.Tensor) else person_masks)
    if masks.ndim != 3 or len(masks) != T or masks.dtype != bool:
        raise ValueError(f"person_masks: expected a ({T}, H, W) bool array, got shape {masks.shape} "
                         f"dtype {masks.dtype}")
    probs = check_contact_probs(contact_probs, T, body_model.num_vertices)
    return seq.params, seq.keypoints, masks, probs, seq.K, seq.dist


# ----------------------------------------------------------------------------- energy
@dataclass
class _EnergyInputs:
    """Constant inputs of E2 (the optimised tensors are a SequenceVariables): keypoints (T, 25, 3)
    with ignored ones at confidence 0, K, dist, the pairs, the input model's vertices on the fit model, the pose prior, the neutral
    shape, the rigid scene's signed distance (None: E_rigid off) with the (T, V) fit-model vertices
    E_rigid queries (:func:`_rigid_term`), and the config."""

    keypoints: torch.Tensor
    K: torch.Tensor
    dist: torch.Tensor | None
    obs: ContactPairs
    un: ContactPairs
    surface: SurfaceMap
    prior: PosePrior
    neutral_shape: torch.Tensor
    rigid_sdf: SceneSDF | None
    rigid_near: torch.Tensor | None
    cfg: Stage2Config
    gaps: torch.Tensor | None = None


def _data_terms(pb: _EnergyInputs, a: int, b: int, vert_obs: torch.Tensor, vert_un: torch.Tensor,
                keypoints3d: torch.Tensor) -> dict[str, torch.Tensor]:
    """Weighted per-frame (b - a,) E_J, E_obs, E_un of frames a..b-1.

    vert_obs, vert_un: body vertices of the pair rows of these frames; keypoints3d: (b - a, 25, 3).
    """
    w = pb.cfg.energy
    ro, ru = pb.obs.rows(a, b), pb.un.rows(a, b)
    normals = None if pb.un.normal is None else pb.un.normal[ru]
    return {
        "reprojection": w.reprojection_weight * reprojection_term(
            keypoints3d, pb.keypoints[a:b], pb.K, pb.dist, rho=w.rho_px),
        "obs": w.obs_weight * contact_term(vert_obs, pb.obs.target[ro], pb.obs.frame[ro] - a, b - a,
                                           w.rho_contact_m),
        "un": w.un_weight * contact_term(vert_un, pb.un.target[ru], pb.un.frame[ru] - a, b - a, w.rho_contact_m,
                                         normals),
    }


def _rigid_term(pb: _EnergyInputs, vertices: torch.Tensor, a: int, refresh: bool) -> torch.Tensor:
    """Weighted (B,) E_rigid of the fit-model vertices (B, V, 3) of frames a..a+B-1.

    Only the vertices that lay within a grid cell of the rigid scene, or inside it, at the last
    refresh are queried (``refresh`` re-selects them): between refreshes a vertex moves by
    millimetres, and querying all of them made the full pass 50% slower.
    """
    if pb.rigid_sdf is None:
        return vertices.new_zeros(len(vertices))
    rows = slice(a, a + len(vertices))
    if refresh:
        with torch.no_grad():
            pb.rigid_near[rows] = pb.rigid_sdf.query(vertices) < pb.rigid_sdf.voxel_size
    return sdf_penetration_term(vertices, pb.rigid_sdf, pb.rigid_near[rows], pb.cfg.rigid_pen_weight)


def _temporal_terms(pb: _EnergyInputs, transl, orient, pose) -> dict[str, torch.Tensor]:
    """Weighted (T,) temporal terms (:func:`mcd.energy.temporal.temporal_terms`, chordal orientation change)."""
    return temporal_terms(transl, orient, pose, temporal_weights(pb.cfg.energy), orientation="chordal", gaps=pb.gaps)


def _prior_term(pb: _EnergyInputs, pose: torch.Tensor, shape: torch.Tensor, pose1: torch.Tensor) -> torch.Tensor:
    """Weighted (B,) priors of B frames; the shared shape's prior is counted once per frame.

    pose, pose1: (B, P, 3) current and Stage-1 poses.
    """
    return prior_sum(pose, pb.prior, pb.cfg.energy.priors(), anchor_pose=pose1, shape=shape,
                     neutral_shape=pb.neutral_shape)


def _refresh_un_targets(pb: _EnergyInputs, rows: slice, vert_un: torch.Tensor, index: SceneIndex) -> None:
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
def _initial_translation(pb: _EnergyInputs, vertices: torch.Tensor, transl: torch.Tensor) -> torch.Tensor:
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


def _translation_pass(pb: _EnergyInputs, params: BodyParams, vertices: torch.Tensor, keypoints3d: torch.Tensor,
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

    def loss(a: int, b: int, it: int) -> torch.Tensor:
        delta = transl - transl0
        v_obs = v_obs0 + delta[pb.obs.frame]
        v_un = v_un0 + delta[pb.un.frame]
        if it % cfg.nearest_every == 0:
            _refresh_un_targets(pb, pb.un.rows(0, T), v_un, index)
        terms = _data_terms(pb, 0, T, v_obs, v_un, keypoints3d + delta[:, None])
        temporal = _temporal_terms(pb, transl, params.global_orient, params.pose)
        return sum(x.sum() for x in terms.values()) + temporal["temporal_transl"].sum()

    history = chunked_adam([{"params": [transl], "lr": cfg.transl_lr}], cfg.transl_iterations,
                           milestone_scheduler(cfg.lr_milestones, cfg.lr_gamma, cfg.transl_iterations), T, T, loss,
                           what="Stage 2 translation pass")
    return transl.detach(), history


def _chunk_energy(pb: _EnergyInputs, var: SequenceVariables, model: BodyModel, a: int, b: int, index: SceneIndex | None):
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


def _full_pass(pb: _EnergyInputs, var: SequenceVariables, model: BodyModel, index: SceneIndex) -> np.ndarray:
    cfg = pb.cfg
    T = var.n_frames
    groups = [{"params": var.trainable(), "lr": cfg.full_lr}]
    if cfg.optimize_shape:
        groups.append({"params": [var.shape], "lr": cfg.shape_lr})
    shape_min, shape_max = model.shape_bounds

    def chunk_loss(a: int, b: int, it: int) -> torch.Tensor:
        refresh = index if it % cfg.nearest_every == 0 else None
        return sum(x.sum() for x in _chunk_energy(pb, var, model, a, b, refresh).values())

    def sequence_loss(it: int) -> torch.Tensor:
        return sum(x.sum() for x in _temporal_terms(pb, var.transl, var.orient, var.pose(0, T)).values())

    def clamp(it: int) -> None:
        with torch.no_grad():
            var.shape.clamp_(shape_min, shape_max)

    schedule = milestone_scheduler(cfg.lr_milestones, cfg.lr_gamma, cfg.full_iterations)
    return chunked_adam(groups, cfg.full_iterations, schedule, T, cfg.chunk_frames, chunk_loss, sequence_loss,
                        after_step=clamp, what="Stage 2 full pass")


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
    frame_gaps: np.ndarray | None = None,
) -> Stage2Result:
    """Stage 2 on a sequence of T frames, everything in the camera frame.

    stage1_params: BodyParams (T, ...) of Stage 1 (camera frame). keypoints: (T, 25, 3) BODY_25 (u, v,
    confidence). person_masks: (T, H, W) bool. contact_probs: (T, V) body-contact probabilities.
    scene_cam: the rest scene in the camera frame (:func:`world_to_camera_scene`). K: (3, 3);
    dist: (5,) or None. body_model: the model of stage1_params and contact_probs (V vertices).
    scene_index: a prebuilt :class:`SceneIndex` of scene_cam (built here when None; pass one to reuse
    it across sequences of the same scene). frame_gaps: (T,) time between frames in nominal periods
    (``Sequence.frame_gaps``) for the temporal terms; None: evenly spaced.
    Deterministic: same inputs and config, same result.
    """
    start = time.perf_counter()
    cfg = Stage2Config() if config is None else config
    if not isinstance(cfg, Stage2Config):
        raise TypeError(f"config: expected a Stage2Config, got {type(cfg).__name__}")
    params, kp, masks, probs, K_t, dist_t = _check_inputs(
        stage1_params, keypoints, person_masks, contact_probs, scene_cam, K, dist, body_model)
    T = params.batch_size
    dt = body_model.dtype
    gaps = check_frame_gaps(frame_gaps, T, dt)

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
    stage1_params = params
    params = stage2_realigned(body_model, params, kp, K_t, dist_t, cfg)
    kp = confident_keypoints(kp, cfg.energy.keypoint_min_confidence)
    fit_model = body_model.fitting_model(cfg.fit_resolution)
    with torch.no_grad():
        body1_vertices = torch.cat([body_model(params.index(slice(a, a + cfg.chunk_frames))).vertices
                                    for a in range(0, T, cfg.chunk_frames)]).cpu().numpy()
    faces = body_model.faces.cpu().numpy()
    hits = raycast_contacts(body1_vertices, faces, probs, masks, K_t.cpu().numpy(),
                            None if dist_t is None else dist_t.cpu().numpy(), scene_index, cfg.raycast,
                            ratio_range=tuple(cfg.rescale_range) if cfg.rescale else None)
    t_raycast = time.perf_counter() - t0

    prior = fit_model.pose_prior().to(dt)
    surface = SurfaceMap.build(body_model, fit_model)

    def problem(hits):
        obs, un = contact_pairs(hits, probs, cfg.raycast.contact_threshold, dt)
        return _EnergyInputs(keypoints=kp, K=K_t, dist=dist_t, obs=obs, un=un, surface=surface, prior=prior,
                        neutral_shape=fit_model.default_shape().to(dt), rigid_sdf=None, rigid_near=None, cfg=cfg,
                        gaps=gaps)

    pb = problem(hits)
    # One shape for the sequence: the translation pass moves rigid bodies of that shape.
    t0 = time.perf_counter()
    start_params = params.replace(shape=params.shape.mean(0).expand(T, -1).clone())
    ratio = sequence_depth_ratio(hits) if cfg.rescale else None
    plausible = ratio is not None and cfg.rescale_range[0] <= ratio <= cfg.rescale_range[1]
    rescaled = rescaled_start(fit_model, start_params, ratio, cfg) if plausible else None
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
    outliers = temporal_outliers(init.cpu().numpy(), usable, cfg.outlier_window, cfg.outlier_distance,
                                 cfg.outlier_scatter)
    if outliers.any():
        for t in np.flatnonzero(outliers):
            hits[t] = empty_hits("temporal_outlier", hits[t].counts)
        pb = problem(hits)
    # Frames without usable hits start where their neighbours' hits moved the neighbours: the
    # correction (mostly Stage 1's depth error, shared by a sequence) is interpolated over them.
    registered = usable & ~outliers
    offset = interpolated_offsets((init - start_params.transl).cpu().numpy(), registered)
    init = start_params.transl + torch.as_tensor(offset, dtype=init.dtype)
    joints = list(prior.joint_names) if cfg.pose_joints is None else list(cfg.pose_joints)
    pose_index = torch.as_tensor(fit_model.pose_index(joints), dtype=torch.long)
    if not any(h.usable for h in hits):
        # Without a single scene contact the passes only smooth Stage 1 over time and average its
        # shape, which does not fix its depth: on the 10 px keypoint-noise stress level that made
        # PJE 2.6% worse than Stage 1. The sequence keeps Stage 1's bodies, every frame flagged.
        var = SequenceVariables.start(stage1_params, pose_index)
        hist_t, hist_f, t_full = np.zeros(0), np.zeros(0), 0.0
        t_transl = time.perf_counter() - t0
    else:
        pb.rigid_sdf = _rigid_sdf(scene_cam, body_shared.vertices + (init - start_params.transl)[:, None], cfg)
        pb.rigid_near = torch.ones(body_shared.vertices.shape[:2], dtype=torch.bool)
        transl, hist_t = _translation_pass(pb, start_params, body_shared.vertices, body_shared.keypoints,
                                           scene_index, init)
        t_transl = time.perf_counter() - t0
        t0 = time.perf_counter()
        var = SequenceVariables.start(params.replace(transl=transl), pose_index, shape, cfg.optimize_shape)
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
