"""``mcd_elastic``'s refinement: Stage 3's alternation with a volumetric elastic model of the soft parts.

Beyond the paper (docs/method.md, "mcd_elastic"). The loop, the energy and the optimiser are Stage 3's
(:class:`mcd.stages.stage3.Stage3Problem`, :func:`mcd.stages.stage3.solve_stage3`); three things differ:

* **The deformation.** Every scene update presses each frame's current body onto the soft parts'
  linear-elastic tetrahedral model (:mod:`mcd.elastic`: TetGen tets, a nominal Poisson's ratio, the
  vertices resting on the rigid scene fixed, frictionless contact keeping the soft surface outside the
  body). The whole soft part moves, so the dent spreads past the contact as foam does.
* **Support.** The dent's vertical reaction must carry the body's weight (body volume x
  ``body_density`` x g). The material is not known: any sink between those that the stiffest and the
  softest modulus of ``young_range`` give is accepted, with between ``soft_share`` of the weight on the
  soft parts (feet on the floor carry the rest). The lower edge holds only on frames where the body
  rests on what it sits or lies on (at least ``min_seated_contacts`` estimated contacts of the gluteus,
  back or thighs): a body half way down to a seat touches the cushion while its feet carry it.
  A body sunk deeper than the upper edge allows dents the parts only as deep as the upper edge (the
  dent is made with the body raised to it), so a placement error does not carve the cushion.
  Outside that band, E_support pulls the translation
  along gravity to the sink that the dent's first-order stiffness predicts for the nearest edge of
  the band; inside it, the term is zero.
* **Hits on soft parts are upper bounds.** A visible contact's ray hit on a soft part lies on the rest
  surface, which the body dents: the vertex may lie deeper along its ray, never in front of the hit.
  Its E_obs target slides along the ray to the vertex's depth when the vertex is behind the hit. Hits
  on rigid parts stay targets.

M tetrahedron nodes, T frames, V body vertices, N scene vertices.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from mcd.body.base import BodyModel, BodyParams
from mcd.config import DictConfig, bounds, span
from mcd.elastic import BodySurface, ElasticPart, soft_part_meshes
from mcd.io.structures import SceneMesh
from mcd.stages.deformable import DeformableSegmenter, deformable_mask
from mcd.stages.raycast_contacts import FrameHits
from mcd.stages.scene_state import FrameScene, MovableRegion, RestScene
from mcd.stages.stage2_config import Stage2Config
from mcd.stages.stage2_result import Stage2Result
from mcd.stages.stage3 import Stage3Problem, solve_stage3, stage3_start
from mcd.stages.stage3_config import Stage3Config
from mcd.stages.stage3_result import TERMS, Stage3Result

__all__ = ["ElasticConfig", "ElasticScene", "ElasticProblem", "run_stage3_elastic", "body_volume"]

GRAVITY = 9.81


@dataclass(frozen=True)
class ElasticConfig(DictConfig):
    """Settings of ``mcd_elastic``'s refinement (:func:`run_stage3_elastic`).

    refine: the Stage-3 loop and energy (iterations, rates, weights, scene-update period
        ``arap_every``; the ARAP-only settings are unused). Stage 3's own defaults: 60 iterations at
        twice the rate moved the pose further from the truth on a sofa (PJE +14 mm) and gained
        nothing on a beanbag.
    poisson: the nominal Poisson's ratio of every soft part (upholstery foam 0.2-0.4).
    young_range: the prior range of Young's modulus (Pa) of the soft parts; not any dataset's value.
    soft_share: the range of the body's weight the soft parts may carry.
    body_density: kg/m^3, the body's mass is its mesh volume times this.
    support_weight: weight of E_support, ((sink - target) / support_scale)^2 per frame outside the band.
    support_scale: m. max_support_step: the largest sink change (m) one update asks for (the stiffness
        is a first-order model). min_seated_contacts: estimated contacts of the gluteus, back and
        thighs that make a frame seated (lying), where the lower edge of the band holds.
    support_step: after each scene update, move the translation along gravity by the sink E_support
        asks for at once (the term then holds it there).
    lift_steps: Newton steps that raise a body sunk deeper than its weight allows to the band's upper
        edge before the dent is made (0: the dent follows the body wherever it is).
    soft_hits: "upper_bound" (a hit on a soft part bounds its vertex from the camera's side) or
        "target" (as Stage 3).
    """

    refine: Stage3Config = field(default_factory=Stage3Config)
    poisson: float = field(default=0.3, metadata=bounds(0.0, 0.5, hi_open=True))
    young_range: tuple[float, float] = field(default=(15e3, 80e3), metadata=span(1.0, None))
    soft_share: tuple[float, float] = field(default=(0.5, 1.0), metadata=span(0.0, 1.0))
    body_density: float = field(default=1000.0, metadata=bounds(0.0, lo_open=True))
    support_weight: float = field(default=10.0, metadata=bounds(0.0))
    support_scale: float = field(default=0.01, metadata=bounds(0.0, lo_open=True))
    max_support_step: float = field(default=0.03, metadata=bounds(0.0, lo_open=True))
    min_seated_contacts: int = field(default=50, metadata=bounds(0))
    lift_steps: int = field(default=2, metadata=bounds(0))
    support_step: bool = True
    soft_hits: Literal["upper_bound", "target"] = "upper_bound"


def body_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Volume (m^3) enclosed by a closed, outward-oriented body mesh (V, 3) / (F, 3) (divergence theorem)."""
    tri = vertices[faces]
    return float(np.einsum("fi,fi->f", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


@dataclass
class ElasticFrame:
    """One frame's elastic solve: clean_ids (K,) scene vertices it moved to positions (K, 3); the
    support force (N) and stiffness (N/m) at 1 Pa summed over the parts; contact nodes; whether every
    part's contact converged; inverted tets."""

    clean_ids: np.ndarray
    positions: np.ndarray
    support_force: float
    support_stiffness: float
    n_contacts: int
    passes: int
    converged: bool
    inverted_tets: int


class ElasticScene:
    """The elastic model of a scene's soft parts, in the camera frame.

    scene_cam: the input scene; rest: its cleaned RestScene (the clean ids the frames move); the
    deformable mask is ``segmenter``'s. A part's node is fixed where its clean vertex rests on the
    rigid scene (``rest.supported``) or was merged with a rigid vertex. Raises
    TetrahedralisationError naming a part that cannot be meshed.
    """

    def __init__(self, scene_cam: SceneMesh, rest: RestScene, segmenter: DeformableSegmenter | None,
                 poisson: float):
        soft = deformable_mask(scene_cam, segmenter)
        labels = np.asarray(scene_cam.labels)
        names = {}
        for p in np.unique(np.asarray(scene_cam.part_ids)[soft]):
            first = np.flatnonzero(np.asarray(scene_cam.part_ids) == p)[0]
            names[int(p)] = f"{scene_cam.label_names[labels[first]]} (part {int(p)})"
        self.parts: list[tuple[ElasticPart, np.ndarray]] = []
        for mesh in soft_part_meshes(scene_cam.vertices, scene_cam.faces, soft, scene_cam.part_ids, names):
            clean = rest.vertex_map[mesh.scene_index]
            held = (clean < 0) | ~rest.deformable[np.maximum(clean, 0)] | rest.supported[np.maximum(clean, 0)]
            fixed = np.zeros(len(mesh.nodes), dtype=bool)
            fixed[:mesh.n_surface] = held
            self.parts.append((ElasticPart(mesh, fixed, poisson), clean))

    def deform(self, body_vertices: np.ndarray, body_faces: np.ndarray, up: np.ndarray) -> ElasticFrame:
        """Press the body (V, 3) / (F, 3) onto every part, lowering it along -up (3,)."""
        body = BodySurface(body_vertices, body_faces)
        ids, pos = [], []
        force = stiffness = 0.0
        contacts = passes = inverted = 0
        converged = True
        for part, clean in self.parts:
            sol = part.solve(body, approach=up)
            keep = clean >= 0
            ids.append(clean[keep])
            pos.append(part.mesh.nodes[:part.mesh.n_surface][keep] + sol.displacement[:part.mesh.n_surface][keep])
            force += sol.support_force
            stiffness += sol.support_stiffness
            contacts += int(sol.in_contact.sum())
            passes = max(passes, sol.passes)
            inverted += sol.inverted_tets
            converged &= sol.converged
        if not ids:
            return ElasticFrame(np.zeros(0, dtype=np.int64), np.zeros((0, 3)), 0.0, 0.0, 0, 0, True, 0)
        return ElasticFrame(np.concatenate(ids), np.concatenate(pos), force, stiffness, contacts, passes,
                            converged, inverted)


class ElasticProblem(Stage3Problem):
    """Stage 3's problem with the elastic deformation, E_support and one-sided soft hits.

    Arguments as :func:`run_stage3_elastic`. Per frame, after each scene update: support_target (T,)
    the sink (m, along gravity, from the translation at the update) E_support asks for, and support_on
    (T,) whether the frame is outside the band.
    """

    TERMS = TERMS[:-1] + ("support", "total")

    def __init__(self, params: BodyParams, keypoints, contact_probs, scene_cam: SceneMesh, K, dist,
                 body_model: BodyModel, gravity_cam, config: ElasticConfig | None = None,
                 stage2_config: Stage2Config | None = None, hits: list[FrameHits] | None = None,
                 segmenter: DeformableSegmenter | None = None, frame_gaps: np.ndarray | None = None):
        self.ecfg = ElasticConfig() if config is None else config
        if not isinstance(self.ecfg, ElasticConfig):
            raise TypeError(f"config: expected an ElasticConfig, got {type(self.ecfg).__name__}")
        g = np.asarray(gravity_cam, dtype=np.float64).reshape(3)
        if not np.linalg.norm(g) > 0:
            raise ValueError(f"gravity_cam: expected a non-zero (3,) direction, got {g}")
        self.down = g / np.linalg.norm(g)
        self._scene_cam, self._segmenter = scene_cam, segmenter
        super().__init__(params, keypoints, contact_probs, scene_cam, K, dist, body_model, self.ecfg.refine,
                         stage2_config, hits, segmenter, frame_gaps)

    def _build_frames(self, verts0: np.ndarray) -> None:
        cfg, T = self.cfg, self.T
        self.elastic = ElasticScene(self._scene_cam, self.scene, self._segmenter, self.ecfg.poisson)
        movable = np.zeros(self.scene.n_vertices, dtype=bool)
        for _, clean in self.elastic.parts:
            movable[clean[clean >= 0]] = True
        region = MovableRegion(self.scene, movable, self.cfg2.nearest, cfg.arap_min_weight, cfg.solver_cache)
        self.regions = {b"elastic": region}
        self.frames = [FrameScene(region, self.cfg2.nearest) for _ in range(T)]
        self.n_unanchored = np.zeros(T, dtype=np.int64)
        weight = self.ecfg.body_density * GRAVITY * float(np.median([body_volume(v, self.body_faces) for v in verts0]))
        lo_share, hi_share = self.ecfg.soft_share
        lo_e, hi_e = self.ecfg.young_range
        self.weight = weight
        seat = self.model.part_mask("gluteus", "back", "thigh_left", "thigh_right")
        self.seated = (self.contact & seat).sum(axis=1) >= self.ecfg.min_seated_contacts
        self.band = (lo_share * weight / hi_e, hi_share * weight / lo_e)   # support force at 1 Pa
        dt = self.model.dtype
        self.support_target = torch.zeros(T, dtype=dt)
        self.support_on = torch.zeros(T, dtype=torch.bool)
        self.support_ref = self.params0.transl.detach().clone()
        soft_hit = [None if h is None else self.scene.deformable[np.maximum(h.corners, 0)].any(axis=1)
                    for h in self.hits]
        self.soft_hit = soft_hit if self.ecfg.soft_hits == "upper_bound" else [None] * T

    def update_scene(self, var) -> None:
        self.support_ref = var.transl.detach().clone()
        super().update_scene(var)
        if self.ecfg.support_step and bool(self.support_on.any()):
            # Adam moves a coordinate by about its rate per iteration, far less than a cushion's
            # centimetres: the sink E_support asks for is taken at once, the term then holds it.
            down = torch.as_tensor(self.down, dtype=var.transl.dtype)
            with torch.no_grad():
                var.transl += (self.support_on.to(down.dtype) * self.support_target)[:, None] * down
            self.support_ref = var.transl.detach().clone()
            self.support_target.zero_()

    def _deform(self, t: int, b: np.ndarray, bn: np.ndarray) -> tuple[int, int]:
        frame, region = self.frames[t], self.frames[t].region
        if self.failed[t]:
            return 0, 0
        try:
            res, lift = self._weighed_dent(b)
            if not np.isfinite(res.positions).all():
                raise FloatingPointError("non-finite displacement")
        except (np.linalg.LinAlgError, FloatingPointError, ValueError):
            # The frame keeps the rest scene and, at the end, the Stage-2 body (flagged solve_failed).
            self.failed[t] = True
            self.support_on[t] = False
            if frame.displaced:
                frame.reset()
            return 0, 0
        if not res.n_contacts:
            if frame.displaced:
                frame.reset()
            self.support_on[t] = False
            return 0, res.passes
        moved = self.scene.vertices[region.movable_ids].copy()
        moved[region.slot[res.clean_ids]] = res.positions
        frame.set_moved(moved)
        lo = self.band[0] if self.seated[t] else 0.0
        f, k = res.support_force, res.support_stiffness
        if lift > 0:
            step = -lift                                   # up to where the dent carries the weight
        elif f < lo and k > 0:
            step = (lo - f) / k
        else:
            step = None
        self.support_on[t] = step is not None
        if step is not None:
            self.support_target[t] = float(np.clip(step, -self.ecfg.max_support_step, self.ecfg.max_support_step))
        return res.n_contacts, res.passes

    def _weighed_dent(self, b: np.ndarray) -> tuple[ElasticFrame, float]:
        """(the dent of body b (V, 3), the lift it was made at). A body deeper than its weight can sink
        it (the reaction above the band even at the softest modulus: a placement error) dents the parts
        only as deep as that: the dent is solved with the body raised until the reaction is back at the
        band's upper edge (Newton steps on the contact stiffness)."""
        up, hi = -self.down, self.band[1]
        res, lift = self.elastic.deform(b, self.body_faces, up), 0.0
        for _ in range(self.ecfg.lift_steps):
            if not (res.support_force > hi and res.support_stiffness > 0):
                break
            lift += (res.support_force - hi) / res.support_stiffness
            res = self.elastic.deform(b + lift * up, self.body_faces, up)
        return res, lift

    def _refresh(self, t: int, verts: np.ndarray) -> None:
        super()._refresh(t, verts)
        soft = self.soft_hit[t]
        if soft is None or not soft.any():
            return
        # A soft hit bounds its vertex from the camera's side only: behind the hit along the ray, the
        # target slides with the vertex (the camera is the origin of the camera frame).
        hits = self.hits[t]
        target = hits.positions(self.frames[t]) if self.cfg.obs_on_deformed else hits.rest.copy()
        vid = hits.vertex_ids
        ray = target[soft] / np.linalg.norm(target[soft], axis=1, keepdims=True)
        behind = np.maximum(np.einsum("ij,ij->i", verts[vid[soft]] - target[soft], ray), 0.0)
        target[soft] += behind[:, None] * ray
        self.obs_target[t] = torch.as_tensor(target, dtype=self.model.dtype)

    def chunk_terms(self, var, a: int, b: int, refresh: bool = False) -> dict[str, torch.Tensor]:
        terms = super().chunk_terms(var, a, b, refresh)
        down = torch.as_tensor(self.down, dtype=var.transl.dtype)
        sink = (var.transl[a:b] - self.support_ref[a:b]) @ down
        r = (sink - self.support_target[a:b]) / self.ecfg.support_scale
        terms["support"] = self.ecfg.support_weight * self.support_on[a:b].to(r.dtype) * r ** 2
        return terms


def run_stage3_elastic(
    stage2: Stage2Result | BodyParams,
    keypoints,
    contact_probs,
    scene_cam: SceneMesh,
    K,
    dist,
    body_model: BodyModel,
    gravity_cam,
    config: ElasticConfig | None = None,
    stage2_config: Stage2Config | None = None,
    hits: list[FrameHits] | None = None,
    segmenter: DeformableSegmenter | None = None,
    frame_gaps: np.ndarray | None = None,
) -> Stage3Result:
    """``mcd_elastic``'s refinement on T frames in the camera frame; arguments as
    :func:`mcd.stages.stage3.run_stage3`, plus gravity_cam (3,), gravity's direction in the camera frame.
    The result's scene_vertices (T, N, 3) are the elastic dents over the input topology.
    """
    start = time.perf_counter()
    params, hits = stage3_start(stage2, hits)
    pb = ElasticProblem(params, keypoints, contact_probs, scene_cam, K, dist, body_model, gravity_cam, config,
                        stage2_config, hits, segmenter, frame_gaps)
    return solve_stage3(pb, start)
