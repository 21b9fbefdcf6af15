"""The method registry: each method composes the stages into a MethodResult.

Methods (DESIGN.md section 6): ``smplifyx`` (Stage 1), ``mcd_s1s2`` (Stages 1+2),
``mcd_full`` (Stages 1+2+3), ``prox`` and ``posa`` (baselines on the Stage-1
start). All run in the camera frame; results are written with
``coord_frame="camera"`` (the evaluator maps them to the world).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from mcd.body import BodyModel, BodyParams, load_body_model
from mcd.config import config_to_dict
from mcd.io import BodyParamsNP, MethodResult, SceneMesh, Sequence, package_versions
from mcd.stages.config import Stage1Config
from mcd.stages.stage1 import Stage1Result, fit_stage1


@dataclass(frozen=True)
class BodyConfig:
    """Which body model the methods fit: ``kind`` "anny" or "smplx" (``model_path`` needed)."""

    kind: str = "anny"
    model_path: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("anny", "smplx"):
            raise ValueError(f"BodyConfig.kind: expected 'anny' or 'smplx', got {self.kind!r}")


@dataclass(frozen=True)
class FitConfig:
    """Everything a method run depends on; stored with every result."""

    body: BodyConfig = field(default_factory=BodyConfig)
    stage1: Stage1Config = field(default_factory=Stage1Config)
    seed: int = 0


@dataclass
class FitInputs:
    """A sequence prepared for the methods, in the camera frame.

    keypoints: (T, 25, 3); person_masks: (T, H, W) bool; scene_cam: the rest scene in the
    camera frame; gravity_cam: (3,) unit gravity direction in the camera frame.
    gt_body_contacts: (T, V) bool ground-truth contacts (oracle estimators only), or None.
    """

    sequence: Sequence
    keypoints: np.ndarray
    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int]
    person_masks: np.ndarray
    scene_cam: SceneMesh
    gravity_cam: np.ndarray
    body_model: BodyModel
    gt_body_contacts: np.ndarray | None


def scene_to_camera(scene: SceneMesh, world_to_camera: np.ndarray) -> SceneMesh:
    """The scene with vertices mapped into the camera frame (topology and labels shared)."""
    R, t = world_to_camera[:3, :3], world_to_camera[:3, 3]
    return SceneMesh(vertices=scene.vertices @ R.T + t, faces=scene.faces, labels=scene.labels,
                     label_names=scene.label_names, deformable=scene.deformable, part_ids=scene.part_ids)


def prepare_inputs(seq: Sequence, cfg: FitConfig) -> FitInputs:
    cam = seq.camera
    w2c = np.asarray(cam.world_to_camera, dtype=np.float64)
    masks = np.stack([np.asarray(f.person_mask, dtype=bool) for f in seq.frames])
    body_model = load_body_model(cfg.body.kind, "full", model_path=cfg.body.model_path)
    gt_contacts = None if seq.gt is None else np.asarray(seq.gt.body_contact, dtype=bool)
    return FitInputs(
        sequence=seq, keypoints=seq.keypoints_array(), K=np.asarray(cam.K, np.float64),
        dist=np.asarray(cam.dist, np.float64), image_size=(int(cam.width), int(cam.height)),
        person_masks=masks, scene_cam=scene_to_camera(seq.scene, w2c),
        gravity_cam=w2c[:3, :3] @ np.array([0.0, 0.0, -1.0]), body_model=body_model, gt_body_contacts=gt_contacts)


@dataclass
class MethodOutput:
    """What a method function returns before it is packed into a MethodResult.

    params: (T, ...) bodies in the camera frame; flags: T lists of strings;
    losses: T dicts; stage_seconds: {stage: seconds for the whole sequence};
    scene_vertices: (T, N, 3) deformed scene in the camera frame, or None;
    body_contacts: (T, V) bool contact labels, or None.
    """

    params: BodyParams
    flags: list[list[str]]
    losses: list[dict[str, float]]
    stage_seconds: dict[str, float]
    scene_vertices: np.ndarray | None = None
    body_contacts: np.ndarray | None = None


def _stage1(inputs: FitInputs, cfg: FitConfig) -> Stage1Result:
    return fit_stage1(inputs.keypoints, inputs.K, inputs.dist, inputs.image_size, inputs.body_model, cfg.stage1)


def _stage1_output(s1: Stage1Result) -> MethodOutput:
    return MethodOutput(
        params=s1.params, flags=[list(f) for f in s1.flags],
        losses=[{"stage1": float(v), "stage1_reprojection_px": float(r)} for v, r in zip(s1.loss, s1.reprojection_px)],
        stage_seconds={"stage1": float(s1.timings.get("total", 0.0))},
    )


def run_smplifyx(inputs: FitInputs, cfg: FitConfig) -> MethodOutput:
    """SMPLify-X style baseline: Stage 1 alone."""
    return _stage1_output(_stage1(inputs, cfg))


#: name -> method function; later stages register theirs below.
METHODS: dict[str, Callable[[FitInputs, FitConfig], MethodOutput]] = {
    "smplifyx": run_smplifyx,
}


def _params_to_np(model: BodyModel, params: BodyParams) -> BodyParamsNP:
    p = params.detach()
    return BodyParamsNP(model=model.name, model_version=model.version,
                        shape=p.shape.double().numpy(), pose=p.pose.double().numpy(),
                        global_orient=p.global_orient.double().numpy(), transl=p.transl.double().numpy())


def fit_sequence(seq: Sequence, method: str, cfg: FitConfig | None = None) -> MethodResult:
    """Run ``method`` on one sequence; raise ValueError for an unknown method."""
    if method not in METHODS:
        raise ValueError(f"method: expected one of {sorted(METHODS)}, got {method!r}")
    cfg = cfg or FitConfig()
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    start = time.perf_counter()
    inputs = prepare_inputs(seq, cfg)
    out = METHODS[method](inputs, cfg)
    T = len(seq.frames)
    total = time.perf_counter() - start
    per_frame = {f"{k}": v / T for k, v in out.stage_seconds.items()}
    per_frame["other"] = max(total / T - sum(per_frame.values()), 0.0)
    diagnostics = [{"flags": sorted(set(out.flags[t])), "losses": out.losses[t], "timings_s": per_frame}
                   for t in range(T)]
    for name, value in (("params.pose", out.params.pose), ("params.transl", out.params.transl)):
        if not torch.isfinite(value).all():
            raise FloatingPointError(f"{method} on {seq.name}: non-finite {name} in the output")
    return MethodResult(
        method=method, sequence=seq.name, body=_params_to_np(inputs.body_model, out.params),
        diagnostics=diagnostics, config={"method": method, **config_to_dict(cfg)}, seed=cfg.seed,
        package_versions=package_versions(), scene_vertices=out.scene_vertices, coord_frame="camera",
        body_contacts=out.body_contacts)
