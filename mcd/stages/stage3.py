"""Stage 3: joint ARAP scene deformation and pose refinement (paper section 3.4; docs/method.md).

Alternation over the T frames of a sequence, all in the camera frame:

1. every ``arap_every`` pose iterations (and once after the last), per frame: pick the control
   vertices from the current body (:mod:`mcd.stages.controls`, tested against the rest mesh) and
   deform the rest scene with ARAP (:class:`mcd.geometry.ArapSolver`) over that frame's movable area
   only — its one-ring and everything else stay at rest. Each solve starts from the rest mesh, so
   the deformation is a function of the current body, not an accumulation of past steps;
2. Adam steps on E3 = E2 + pen_weight E_pen, every term evaluated on each frame's current deformed
   mesh M_s^k:

   * E_J, the priors and the temporal terms as Stage 2 computes them, with the weights of
     ``Stage3Config.energy`` (the pose anchor pulls toward the Stage-2 pose Stage 3 starts from);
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
from dataclasses import dataclass, fields

import numpy as np
import torch

from mcd.body.base import BodyModel, BodyParams
from mcd.geometry.mesh import vertex_normals
from mcd.io.structures import SceneMesh
from mcd.stages.controls import collides, movable_area, nearest_vertices, select_controls
from mcd.stages.deformable import DeformableSegmenter
from mcd.stages.inputs import check_contact_probs, check_sequence_inputs, confident_keypoints
from mcd.energy.contact import contact_term
from mcd.energy.penetration import tangent_plane_collisions
from mcd.energy.prior_sum import prior_sum
from mcd.energy.reprojection import reprojection_term
from mcd.energy.temporal import check_frame_gaps, temporal_terms, temporal_weights
from mcd.stages.raycast_contacts import FrameHits
from mcd.stages.stage3_result import TERMS, Stage3Diagnostics, Stage3Result, Stage3Timings
from mcd.stages.scene_state import CarriedHits, FrameScene, MovableRegion, RestScene
from mcd.stages.variables import SequenceVariables
from mcd.optim.loop import chunked_adam
from mcd.stages.stage2_result import Stage2Result
from mcd.stages.stage2_config import Stage2Config
from mcd.stages.stage3_config import Stage3Config

__all__ = ["Stage3Problem", "run_stage3", "solve_stage3", "stage3_start"]

# ----------------------------------------------------------------------------- the problem
class Stage3Problem:
    """Inputs, per-frame deformed scenes and the energy E3 of one Stage-3 run.

    :func:`run_stage3` drives it: :meth:`update_scene` (controls + ARAP for every frame) and
    :meth:`chunk_terms` (E3's per-frame terms of a chunk of frames, what the optimiser steps on)
    with :meth:`temporal_terms`.
    Arguments as :func:`run_stage3`.

    Per-frame state (T entries each): frames (the deformed scenes), obs_target ((M, 3) E_obs targets
    or None), un_ids ((U,) E_un body vertices), un_target and pen (their current nearest deformed
    points), candidates (body vertices ever tested for collision or control).

    A subclass changes how the scene deforms (:meth:`_build_frames`, :meth:`_deform`) and may add
    per-frame terms (:meth:`chunk_terms`, named in ``TERMS``); :func:`solve_stage3` drives any of them.
    """

    #: The per-frame terms of the energy, in report order; "total" is their sum.
    TERMS = TERMS

    def __init__(self, params: BodyParams, keypoints, contact_probs, scene_cam: SceneMesh, K, dist,
                 body_model: BodyModel, config: Stage3Config | None = None,
                 stage2_config: Stage2Config | None = None, hits: list[FrameHits] | None = None,
                 segmenter: DeformableSegmenter | None = None, frame_gaps: np.ndarray | None = None):
        cfg = Stage3Config() if config is None else config
        cfg2 = Stage2Config() if stage2_config is None else stage2_config
        if not isinstance(cfg, Stage3Config):
            raise TypeError(f"config: expected a Stage3Config, got {type(cfg).__name__}")
        if not isinstance(cfg2, Stage2Config):
            raise TypeError(f"stage2_config: expected a Stage2Config, got {type(cfg2).__name__}")
        seq = check_sequence_inputs(params, keypoints, scene_cam, K, dist, body_model, params_name="params")
        self.cfg, self.cfg2, self.model = cfg, cfg2, body_model
        T, V = seq.params.batch_size, body_model.num_vertices
        dt = body_model.dtype
        self.params0, self.K, self.dist = seq.params, seq.K, seq.dist
        self.gaps = check_frame_gaps(frame_gaps, T, dt)
        self.keypoints = confident_keypoints(seq.keypoints, cfg.energy.keypoint_min_confidence)
        probs = check_contact_probs(contact_probs, T, V)
        if hits is not None and len(hits) != T:
            raise ValueError(f"hits: expected {T} FrameHits (one per frame), got {len(hits)}")
        self.T, self.V = T, V
        self.contact = probs >= cfg2.raycast.contact_threshold
        self.body_faces = body_model.faces.cpu().numpy()
        self.prior = body_model.pose_prior().to(dt)
        self.neutral_shape = body_model.default_shape().to(dt)
        joints = list(self.prior.joint_names) if cfg2.pose_joints is None else list(cfg2.pose_joints)
        self.pose_index = torch.as_tensor(body_model.pose_index(joints), dtype=torch.long)

        self.scene = RestScene(scene_cam, segmenter, cfg.support_distance)
        self.fallback = np.array([h is not None and not h.usable for h in (hits or [None] * T)])
        self.hits = [None if hits is None or not hits[t].usable else CarriedHits.build(hits[t], self.scene)
                     for t in range(T)]
        self.un_ids = []
        for t in range(T):
            if self.fallback[t]:
                self.un_ids.append(np.zeros(0, dtype=np.int64))
            else:
                seen = self.hits[t].vertex_ids if self.hits[t] is not None else np.zeros(0, dtype=np.int64)
                self.un_ids.append(np.setdiff1d(np.flatnonzero(self.contact[t]), seen))
        self.obs_target = [torch.as_tensor(h.rest, dtype=dt) if h is not None else None for h in self.hits]

        verts0 = self.body_vertices(self.variables())
        self._build_frames(verts0)
        reach = max(cfg.pen_radius, cfg.movable_radius) + cfg.near_slack
        self.candidates = self.scene.near_vertices(verts0, reach)
        self.pen: list[_Targets | None] = [None] * T
        self.un_target: list[_Targets | None] = [None] * T
        self.control_log: list[list[int]] = [[] for _ in range(T)]
        self.arap_log: list[list[int]] = [[] for _ in range(T)]
        #: (T,) frames whose scene update failed (a variant's deformation model): they report the start body.
        self.failed = np.zeros(T, dtype=bool)

    def _build_frames(self, verts0: np.ndarray) -> None:
        """Movable areas from the Stage-2 bodies verts0 (T, V, 3); frames with equal areas share a region."""
        cfg, cfg2, T = self.cfg, self.cfg2, self.T
        self.regions: dict[bytes, MovableRegion] = {}
        self.frames: list[FrameScene] = []
        self.n_unanchored = np.zeros(T, dtype=np.int64)
        for t in range(T):
            area = movable_area(verts0[t], self.scene.index, self.scene.faces, self.scene.deformable,
                                k=cfg.k_ring, radius=cfg.movable_radius, adjacency=self.scene.adjacency,
                                supported=self.scene.supported)
            self.n_unanchored[t] = area.n_unanchored
            key = np.packbits(area.mask).tobytes()
            if key not in self.regions:
                self.regions[key] = MovableRegion(self.scene, area.mask, cfg2.nearest, cfg.arap_min_weight,
                                                  cfg.solver_cache)
            self.frames.append(FrameScene(self.regions[key], cfg2.nearest))

    # ------------------------------------------------------------------ variables and bodies
    def variables(self) -> SequenceVariables:
        """Fresh leaf tensors at the initial parameters."""
        p, shared = self.params0, self.cfg.optimize_shape
        return SequenceVariables.start(p, self.pose_index, p.shape.mean(0) if shared else None, shared)

    def body_vertices(self, var: SequenceVariables) -> np.ndarray:
        """(T, V, 3) float64 posed body vertices (no gradient)."""
        out = []
        with torch.no_grad():
            for a in range(0, self.T, self.cfg.chunk_frames):
                b = min(self.T, a + self.cfg.chunk_frames)
                out.append(self.model(var.params(a, b)).vertices.cpu().numpy().astype(np.float64))
        return np.concatenate(out)

    # ------------------------------------------------------------------ scene update
    def update_scene(self, var: SequenceVariables) -> None:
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
                              region.movable, near, normal_dot_max=cfg.normal_dot_max,
                              collision_margin=cfg.collision_margin, target_offset=cfg.control_offset,
                              target=cfg.control_target)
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
    def chunk_terms(self, var: SequenceVariables, a: int, b: int, refresh: bool = False) -> dict[str, torch.Tensor]:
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
                hit = tangent_plane_collisions(verts[i, pen.ids], pen.points, pen.normals)
                if hit.any():
                    rows["pen"].append((i, pen.ids[hit], pen.points[hit], pen.normals[hit]))
        # As Stage 2: with surface points the nearest-point residuals are point-to-plane (the first-order
        # distance to the surface, right while the body slides along it between two queries).
        plane = cfg2.nearest == "surface"
        rho = {"obs": cfg.energy.rho_contact_m, "un": cfg.energy.rho_contact_m, "pen": cfg.pen_rho}
        weight = {"obs": cfg.energy.obs_weight, "un": cfg.energy.un_weight, "pen": cfg.pen_weight}
        terms = {"reprojection": cfg.energy.reprojection_weight * reprojection_term(
            out.keypoints, self.keypoints[a:b], self.K, self.dist, rho=cfg.energy.rho_px)}
        for name, r in rows.items():
            if not r:
                terms[name] = verts.new_zeros(B)
                continue
            frame = torch.cat([torch.full((len(row[1]),), row[0], dtype=torch.long) for row in r])
            normals = torch.cat([row[3] for row in r]) if plane and name != "obs" else None
            terms[name] = weight[name] * contact_term(verts[frame, torch.cat([row[1] for row in r])],
                                                      torch.cat([row[2] for row in r]), frame, B, rho[name], normals)
        terms["prior"] = prior_sum(var.pose(a, b), self.prior, cfg.energy.priors(),
                                   anchor_pose=self.params0.pose[a:b],
                                   shape=var.shape_rows(a, b), neutral_shape=self.neutral_shape)
        return terms

    def temporal_terms(self, var: SequenceVariables) -> dict[str, torch.Tensor]:
        """Weighted (T,) temporal terms, the orientation change measured as Stage 2 does (chordal)."""
        return temporal_terms(var.transl, var.orient, var.pose(0, self.T), temporal_weights(self.cfg.energy),
                              orientation="chordal", gaps=self.gaps)

    def terms(self, var: SequenceVariables, refresh: bool = False) -> dict[str, torch.Tensor]:
        """Every weighted per-frame (T,) term of E3 and their sum "total" (graph kept)."""
        chunks = [self.chunk_terms(var, a, min(self.T, a + self.cfg.chunk_frames), refresh)
                  for a in range(0, self.T, self.cfg.chunk_frames)]
        out = {k: torch.cat([c[k] for c in chunks]) for k in chunks[0]}
        out.update(self.temporal_terms(var))
        out["total"] = sum(out[k] for k in self.TERMS[:-1])
        return out

    # ------------------------------------------------------------------ outputs
    def scene_vertices(self) -> np.ndarray:
        """(T, N, 3) deformed scenes over the input topology; only moved vertices differ from the rest."""
        return self.scene.input_vertices_of(self.frames)

    def frame_stats(self, verts: np.ndarray) -> dict[str, np.ndarray]:
        """(T,) n_colliding (normal test against the last refreshed nearest points), n_flipped,
        max_displacement of the current state, for the bodies verts (T, V, 3)."""
        n_col = np.zeros(self.T, dtype=np.int64)
        for t, pen in enumerate(self.pen):
            if pen is not None:
                n_col[t] = int(collides(verts[t][pen.ids.numpy()], pen.points.double().numpy(),
                                        pen.normals.double().numpy()).sum())
        return {"n_colliding": n_col, "n_flipped": np.array([f.n_flipped() for f in self.frames], dtype=np.int64),
                "max_displacement": np.array([f.max_displacement() for f in self.frames])}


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
    frame_gaps: np.ndarray | None = None,
) -> Stage3Result:
    """Stage 3 on a sequence of T frames, everything in the camera frame.

    stage2: a Stage2Result (its params and hits are used) or BodyParams (T, ...) to start from.
    keypoints: (T, 25, 3) BODY_25 (u, v, confidence). contact_probs: (T, V) body-contact probabilities.
    scene_cam: the rest scene in the camera frame. K: (3, 3); dist: (5,) or None.
    body_model: the model of the parameters (V vertices). config: Stage3Config.
    stage2_config: the Stage-2 settings Stage 3 continues with (contact threshold, optimised joints,
        nearest-point kind); default Stage2Config(). E2's weights are ``config.energy``.
    hits: T FrameHits for E_obs when ``stage2`` is BodyParams (None: no E_obs; every contact vertex
        goes to E_un); must be None when ``stage2`` is a Stage2Result.
    segmenter: which scene vertices are deformable (default: ``scene_cam.deformable``).
    frame_gaps: (T,) time between frames in nominal periods for the temporal terms; None: even.
    Deterministic: same inputs and config, same result.
    """
    start = time.perf_counter()
    params, hits = stage3_start(stage2, hits)
    pb = Stage3Problem(params, keypoints, contact_probs, scene_cam, K, dist, body_model, config, stage2_config,
                       hits, segmenter, frame_gaps)
    return solve_stage3(pb, start)


def stage3_start(stage2: Stage2Result | BodyParams, hits: list[FrameHits] | None) -> tuple[BodyParams, list | None]:
    """(params, hits) Stage 3 starts from: a Stage2Result's own, or BodyParams with the given hits."""
    if isinstance(stage2, Stage2Result):
        if hits is not None:
            raise ValueError("hits: pass None with a Stage2Result (its own hits are used)")
        return stage2.params, stage2.hits
    if isinstance(stage2, BodyParams):
        return stage2, hits
    raise TypeError(f"stage2: expected a Stage2Result or BodyParams, got {type(stage2).__name__}")


def solve_stage3(pb: Stage3Problem, start: float) -> Stage3Result:
    """The alternation of scene updates and Adam steps on ``pb``'s energy; ``start``: when the run began
    (``time.perf_counter()``), so the preparation counts in the timings."""
    cfg, body_model = pb.cfg, pb.model
    t_prepare = time.perf_counter() - start

    var = pb.variables()
    groups = [{"params": var.trainable(), "lr": cfg.lr}]
    if cfg.optimize_shape:
        groups.append({"params": [var.shape], "lr": cfg.shape_lr})
    shape_lo, shape_hi = body_model.shape_bounds
    # A sequence Stage 2 could not place (no usable hit in any frame) has no contact to deform the
    # scene with or to refine the pose against: it is left as it came.
    placed = not pb.fallback.all()
    t_arap = 0.0

    def update_scene(it: int | None = None) -> None:
        nonlocal t_arap
        if it is None or it % cfg.arap_every == 0:
            t0 = time.perf_counter()
            pb.update_scene(var)
            t_arap += time.perf_counter() - t0

    def chunk_loss(a: int, b: int, it: int) -> torch.Tensor:
        refresh = it % cfg.arap_every != 0 and it % cfg.nearest_every == 0
        return sum(x.sum() for x in pb.chunk_terms(var, a, b, refresh).values())

    def clamp(it: int) -> None:
        if cfg.optimize_shape:
            with torch.no_grad():
                var.shape.clamp_(shape_lo, shape_hi)

    t_loop = time.perf_counter()
    history = chunked_adam(groups, cfg.iterations if placed else 0,
                           lambda opt: torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.lr_step, gamma=cfg.lr_gamma),
                           pb.T, cfg.chunk_frames, chunk_loss,
                           lambda it: sum(x.sum() for x in pb.temporal_terms(var).values()),
                           before_iteration=update_scene, after_step=clamp, what="Stage 3")
    if placed and (cfg.final_arap or cfg.iterations == 0):
        update_scene()
    t_pose = time.perf_counter() - t_loop - t_arap

    with torch.no_grad():
        terms = pb.terms(var)
        losses = {k: terms[k].detach().cpu().numpy().astype(np.float64) for k in pb.TERMS}
        final = var.params(0, pb.T).detach()
        if pb.failed.any():
            # A frame whose scene update failed reports the body Stage 3 started from.
            rows = torch.as_tensor(np.flatnonzero(pb.failed))
            for f in fields(BodyParams):
                getattr(final, f.name)[rows] = getattr(pb.params0, f.name)[rows].to(getattr(final, f.name).dtype)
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
        if pb.failed[t]:
            ft.append("solve_failed")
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
