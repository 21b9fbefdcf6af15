"""The method registry: each method composes the stages into a MethodResult.

Methods: ``smplifyx`` (Stage 1), ``mcd_s1s2`` (Stages 1+2),
``mcd_full`` (Stages 1+2+3), ``mcd_elastic`` (Stages 1+2, then Stage 3's loop with an
elastic model of the soft parts, weight support and one-sided soft hits; beyond the paper),
``prox`` and ``posa`` (baselines on the Stage-1 start). All run in the camera frame; results are written with
``coord_frame="camera"`` (the evaluator maps them to the world). Any other name is a plug-in
(``module:attr`` or an entry point, :mod:`mcd.methods`, docs/methods.md): :func:`resolve_method`.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Callable, Literal

import numpy as np
import torch

from mcd.baselines import BaselineResult, PosaConfig, ProxConfig, run_posa, run_prox
from mcd.body import BodyModel, BodyParams, load_body_model
from mcd.body.transfer import model_for_vertex_count, transfer_vertex_labels
from mcd.config import DictConfig, bounds, choices, config_to_dict
from mcd.io import BodyParamsNP, MethodResult, SceneMesh, Sequence, package_versions
from mcd.methods import MethodInputs, PluginMethod, check_estimate, load_plugin
from mcd.contacts import (
    ESTIMATORS,
    GeometricContactConfig,
    NoisyOracleConfig,
    contact_labels,
    make_contact_estimator,
    spatial_support,
    temporal_mean,
)
from mcd.stages.config import Stage1Config
from mcd.stages.inputs import check_scene_scale
from mcd.stages.stage1 import Stage1Result, fit_stage1
from mcd.stages.raycast_contacts import world_to_camera_scene
from mcd.stages.report import FrameReport, merge_reports
from mcd.stages.scene_repair import SceneRepair, repair_scene
from mcd.stages.start_perturbation import InitPerturbation, perturb_start_params, start_rng
from mcd.stages.stage2 import run_stage2
from mcd.stages.stage2_start import stage2_realigned
from mcd.stages.stage2_result import Stage2Result
from mcd.stages.stage2_config import Stage2Config
from mcd.stages.stage3 import run_stage3
from mcd.stages.stage3_config import Stage3Config
from mcd.stages.stage3_elastic import ElasticConfig, run_stage3_elastic


@dataclass(frozen=True)
class BodyModelConfig(DictConfig):
    """Which body model the methods fit: ``kind`` "anny" or "smplx" (``model_path`` needed)."""

    kind: Literal["anny", "smplx"] = "anny"
    model_path: str | None = None


@dataclass(frozen=True)
class ContactsConfig(DictConfig):
    """The body-centric contact estimator: ``kind`` one of ``mcd.contacts.ESTIMATORS``.

    temporal_window: the estimator's probabilities are averaged over this many frames on either
        side (:func:`mcd.contacts.temporal_mean`; 0: per frame), 2: Stage 1's poses jitter from
        frame to frame while contacts change slowly, and a label that a detector gets wrong in one
        frame is outvoted by its neighbours (docs/method.md). The exact ``oracle`` is left as it is.
    spatial_rings, spatial_share: then each vertex's probability fades where the mean probability
        of the vertices within ``spatial_rings`` edges of it on the body mesh is below
        ``spatial_share`` (:func:`mcd.contacts.spatial_support`; 0: none): a contact is a patch of
        skin, and labels its neighbours do not share (a detector's specks) go (docs/method.md).
    """

    kind: str = field(default="default", metadata=choices(*ESTIMATORS))
    geometric: GeometricContactConfig = field(default_factory=GeometricContactConfig)
    noisy: NoisyOracleConfig = field(default_factory=NoisyOracleConfig)
    temporal_window: int = field(default=2, metadata=bounds(0))
    spatial_rings: int = field(default=2, metadata=bounds(0))
    spatial_share: float = field(default=0.35, metadata=bounds(0.0, 1.0))


@dataclass(frozen=True)
class FitConfig(DictConfig):
    """Everything a method run depends on; stored with every result."""

    body: BodyModelConfig = field(default_factory=BodyModelConfig)
    stage1: Stage1Config = field(default_factory=Stage1Config)
    contacts: ContactsConfig = field(default_factory=ContactsConfig)
    stage2: Stage2Config = field(default_factory=Stage2Config)
    stage3: Stage3Config = field(default_factory=Stage3Config)
    elastic: ElasticConfig = field(default_factory=ElasticConfig)
    prox: ProxConfig = field(default_factory=ProxConfig)
    posa: PosaConfig = field(default_factory=PosaConfig)
    init_perturbation: InitPerturbation = field(default_factory=InitPerturbation)
    seed: int = 0


@dataclass
class FitInputs:
    """A sequence prepared for the methods, in the camera frame.

    keypoints: (T, 25, 3); person_masks: (T, H, W) bool; scene_cam: the rest scene in the
    camera frame; gravity_cam: (3,) unit gravity direction in the camera frame.
    gt_body_contacts: (T, V) bool ground-truth contacts (oracle estimators only), or None.
    frame_gaps: (T,) time from the previous frame in nominal frame periods (``Sequence.frame_gaps``).
    scene_repair: what the input scene's repair did (``mcd.stages.scene_repair``); ``sequence``
        holds the repaired scene.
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
    frame_gaps: np.ndarray
    scene_repair: SceneRepair


def prepare_inputs(seq: Sequence, cfg: FitConfig) -> FitInputs:
    check_scene_scale(seq.scene, f"sequence {seq.name!r}")
    # Every stage sees the repaired scan (same vertices; faces and flags fixed, with a warning).
    repair = repair_scene(seq.scene, f"sequence {seq.name!r}")
    if repair.scene is not seq.scene:
        seq = replace(seq, scene=repair.scene)
    cam = seq.camera
    w2c = np.asarray(cam.world_to_camera, dtype=np.float64)
    masks = np.stack([np.asarray(f.person_mask, dtype=bool) for f in seq.frames])
    body_model = load_body_model(cfg.body.kind, "full", model_path=cfg.body.model_path)
    # Ground-truth contacts (for the oracle estimators only) carry over between resolutions of one
    # model; ground truth of another body model has no vertex map to the fitted one.
    same_model = seq.gt is not None and seq.gt.body.model == body_model.name
    gt_contacts = np.asarray(seq.gt.body_contact, dtype=bool) if same_model else None
    if gt_contacts is not None and gt_contacts.shape[1] != body_model.num_vertices:
        gt_contacts = transfer_vertex_labels(
            gt_contacts, model_for_vertex_count(seq.gt.body.model, gt_contacts.shape[1]), body_model)
    return FitInputs(
        sequence=seq, keypoints=seq.keypoints_array(), K=np.asarray(cam.K, np.float64),
        dist=np.asarray(cam.dist, np.float64), image_size=(int(cam.width), int(cam.height)),
        person_masks=masks, scene_cam=world_to_camera_scene(seq.scene, w2c),
        gravity_cam=w2c[:3, :3] @ np.array([0.0, 0.0, -1.0]), body_model=body_model, gt_body_contacts=gt_contacts,
        frame_gaps=seq.frame_gaps(), scene_repair=repair)


@dataclass
class MethodOutput:
    """What a method function returns before it is packed into a MethodResult.

    params: (T, ...) bodies in the camera frame; reports: T FrameReports, the merged per-frame
    flags and losses of the stages that ran (each result names its own keys);
    stage_seconds: {stage: seconds for the whole sequence};
    scene_vertices: (T, N, 3) deformed scene in the camera frame, or None;
    body_contacts: (T, V) bool contact labels, or None.
    hits: the Stage-2 raycast hits (``mcd.stages.raycast_contacts.FrameHits`` per frame), or None.
    """

    params: BodyParams
    reports: list[FrameReport]
    stage_seconds: dict[str, float]
    scene_vertices: np.ndarray | None = None
    body_contacts: np.ndarray | None = None
    hits: list | None = None


def _stage1(inputs: FitInputs, cfg: FitConfig) -> Stage1Result:
    """Stage 1, then ``cfg.init_perturbation`` (a deliberately wrong start) when it is set."""
    s1 = fit_stage1(inputs.keypoints, inputs.K, inputs.dist, inputs.image_size, inputs.body_model, cfg.stage1)
    p = cfg.init_perturbation
    if not p.active:
        return s1
    rng = start_rng(p.seed, inputs.sequence.name)
    return replace(s1, params=perturb_start_params(s1.params, p.rotation_deg, p.translation_m, rng))


def _stage1_output(s1: Stage1Result) -> MethodOutput:
    return MethodOutput(params=s1.params, reports=s1.frame_reports(),
                        stage_seconds={"stage1": float(s1.timings.get("total", 0.0))})


def estimate_contacts(inputs: FitInputs, cfg: FitConfig, params: BodyParams) -> np.ndarray:
    """(T, V) contact probabilities of the posed bodies, from the configured estimator."""
    c = cfg.contacts
    config = {"default": c.geometric, "oracle": None, "noisy_oracle": c.noisy}[c.kind]
    estimator = make_contact_estimator(c.kind, inputs.body_model, gt_contacts=inputs.gt_body_contacts,
                                       config=config)
    with torch.no_grad():
        body = inputs.body_model(params)
    probs = estimator.estimate(body, inputs.gravity_cam).detach().cpu().numpy()
    if c.kind != "oracle" and c.temporal_window:
        probs = temporal_mean(probs, c.temporal_window).astype(probs.dtype)
    if c.kind != "oracle" and c.spatial_rings:
        probs = spatial_support(probs, inputs.body_model.faces, c.spatial_rings,
                                c.spatial_share).astype(probs.dtype)
    return probs


def run_smplifyx(inputs: FitInputs, cfg: FitConfig) -> MethodOutput:
    """SMPLify-X style baseline: Stage 1 alone."""
    s1 = _stage1(inputs, cfg)
    out = _stage1_output(s1)
    out.body_contacts = contact_labels(estimate_contacts(inputs, cfg, s1.params))
    return out


def _stage2_start(inputs: FitInputs, cfg: FitConfig, s1: Stage1Result) -> Stage1Result:
    """Stage 1 realigned onto the image as Stage 2 starts (``Stage2Config.realign_iterations``), before
    the contacts are estimated: a posture-based estimator judges a body turned away from the image by
    its wrong posture (a seated start turned 60 deg got no contact at all)."""
    dt = inputs.body_model.dtype
    params = stage2_realigned(inputs.body_model, s1.params, torch.as_tensor(inputs.keypoints, dtype=dt),
                              torch.as_tensor(inputs.K, dtype=dt), torch.as_tensor(inputs.dist, dtype=dt), cfg.stage2)
    return s1 if params is s1.params else replace(s1, params=params)


def _stage2(inputs: FitInputs, cfg: FitConfig, s1: Stage1Result, probs: np.ndarray) -> Stage2Result:
    """Stage 2 from ``s1`` as :func:`_stage2_start` realigned it (``run_stage2`` does not realign again)."""
    return run_stage2(s1.params, inputs.keypoints, inputs.person_masks, probs, inputs.scene_cam, inputs.K,
                      inputs.dist, inputs.body_model, replace(cfg.stage2, realign_iterations=0),
                      frame_gaps=inputs.frame_gaps)


def _stage2_output(s1: Stage1Result, s2: Stage2Result, probs: np.ndarray) -> MethodOutput:
    out = _stage1_output(s1)
    out.params = s2.params
    out.reports = merge_reports(out.reports, s2.frame_reports())
    out.stage_seconds["stage2"] = float(s2.timings.total)
    out.body_contacts = contact_labels(probs)
    out.hits = s2.hits
    return out


def run_mcd_s1s2(inputs: FitInputs, cfg: FitConfig) -> MethodOutput:
    """MoCapDeform Stages 1 + 2: raycast scene contacts fix the global pose."""
    s1 = _stage1(inputs, cfg)
    start = time.perf_counter()
    s1 = _stage2_start(inputs, cfg, s1)
    probs = estimate_contacts(inputs, cfg, s1.params)
    out = _stage2_output(s1, _stage2(inputs, cfg, s1, probs), probs)
    out.stage_seconds["contacts"] = time.perf_counter() - start - out.stage_seconds["stage2"]
    return out


def _refined(inputs: FitInputs, cfg: FitConfig, refine: Callable, stage: str) -> MethodOutput:
    """Stages 1 + 2, then ``refine(s2, probs)`` (a Stage3Result), reported under ``stage``."""
    s1 = _stage1(inputs, cfg)
    start = time.perf_counter()
    s1 = _stage2_start(inputs, cfg, s1)
    probs = estimate_contacts(inputs, cfg, s1.params)
    s2 = _stage2(inputs, cfg, s1, probs)
    out = _stage2_output(s1, s2, probs)
    s3 = refine(s2, probs)
    out.params = s3.params
    out.reports = merge_reports(out.reports, s3.frame_reports(stage))
    out.stage_seconds[stage] = float(s3.diagnostics.timings.total)
    out.stage_seconds["contacts"] = (time.perf_counter() - start - out.stage_seconds["stage2"]
                                     - out.stage_seconds[stage])
    out.scene_vertices = s3.scene_vertices
    return out


def run_mcd_full(inputs: FitInputs, cfg: FitConfig) -> MethodOutput:
    """MoCapDeform: Stages 1 + 2, then joint ARAP scene deformation and pose refinement."""
    return _refined(inputs, cfg, lambda s2, probs: run_stage3(
        s2, inputs.keypoints, probs, inputs.scene_cam, inputs.K, inputs.dist, inputs.body_model, cfg.stage3,
        cfg.stage2, frame_gaps=inputs.frame_gaps), "stage3")


def run_mcd_elastic(inputs: FitInputs, cfg: FitConfig) -> MethodOutput:
    """Beyond the paper: Stages 1 + 2, then Stage 3's loop with the soft parts' elastic model, weight
    support and one-sided soft hits (:mod:`mcd.stages.stage3_elastic`)."""
    return _refined(inputs, cfg, lambda s2, probs: run_stage3_elastic(
        s2, inputs.keypoints, probs, inputs.scene_cam, inputs.K, inputs.dist, inputs.body_model,
        inputs.gravity_cam, cfg.elastic, cfg.stage2, frame_gaps=inputs.frame_gaps), "elastic")


def _baseline_output(s1: Stage1Result, res: BaselineResult) -> MethodOutput:
    out = _stage1_output(s1)
    out.params = res.params
    out.reports = merge_reports(out.reports, res.frame_reports())
    out.stage_seconds[res.method] = float(res.timings.total)
    return out


def run_prox_method(inputs: FitInputs, cfg: FitConfig) -> MethodOutput:
    """PROX-style baseline: Stage 1, then a static-scene penetration term and fixed-part contacts."""
    s1 = _stage1(inputs, cfg)
    res = run_prox(s1.params, inputs.keypoints, inputs.scene_cam, inputs.K, inputs.dist, inputs.body_model,
                   cfg.prox, frame_gaps=inputs.frame_gaps)
    out = _baseline_output(s1, res)
    out.body_contacts = contact_labels(estimate_contacts(inputs, cfg, res.params))
    return out


def run_posa_method(inputs: FitInputs, cfg: FitConfig) -> MethodOutput:
    """POSA-style baseline: as PROX, with contacts from the body-centric estimator."""
    s1 = _stage1(inputs, cfg)
    probs = estimate_contacts(inputs, cfg, s1.params)
    res = run_posa(s1.params, inputs.keypoints, probs, inputs.scene_cam, inputs.K, inputs.dist,
                   inputs.body_model, cfg.posa, frame_gaps=inputs.frame_gaps)
    out = _baseline_output(s1, res)
    out.body_contacts = contact_labels(probs)
    return out


#: name -> method function.
METHODS: dict[str, Callable[[FitInputs, FitConfig], MethodOutput]] = {
    "smplifyx": run_smplifyx,
    "mcd_s1s2": run_mcd_s1s2,
    "mcd_full": run_mcd_full,
    "mcd_elastic": run_mcd_elastic,
    "prox": run_prox_method,
    "posa": run_posa_method,
}


@dataclass(frozen=True)
class ResolvedMethod:
    """A method name and what runs it: ``run(inputs, cfg) -> MethodOutput``; ``plugin`` for a plug-in."""

    name: str
    run: Callable[[FitInputs, FitConfig], MethodOutput]
    plugin: PluginMethod | None = None


def resolve_method(name: str) -> ResolvedMethod:
    """A built-in method of ``METHODS``, else a plug-in (``module:attr`` or an entry point of
    ``mcd.methods.ENTRY_POINT_GROUP``); ValueError naming the method when it cannot be loaded."""
    if name in METHODS:
        return ResolvedMethod(name, METHODS[name])
    try:
        plugin = load_plugin(name)
    except ValueError as exc:
        raise ValueError(f"{exc}; built-in methods: {sorted(METHODS)}") from None
    return ResolvedMethod(name, lambda inputs, cfg: _run_plugin(plugin, inputs, cfg), plugin)


def resolve_methods(names: list[str] | None) -> list[str]:
    """The requested method names, each resolved (:func:`resolve_method`), duplicates dropped;
    default: every built-in method."""
    if not names:
        return list(METHODS)
    return [resolve_method(name).name for name in dict.fromkeys(names)]


def method_inputs(inputs: FitInputs) -> MethodInputs:
    """What a plug-in sees of the prepared inputs: no ground truth, not even its contact labels."""
    seq = inputs.sequence
    return MethodInputs(
        sequence=seq.name, frames=seq.frames, keypoints=inputs.keypoints, person_masks=inputs.person_masks,
        K=inputs.K, dist=inputs.dist, image_size=inputs.image_size,
        world_to_camera=np.asarray(seq.camera.world_to_camera, np.float64), scene=inputs.scene_cam,
        gravity=inputs.gravity_cam, frame_gaps=inputs.frame_gaps, fps=float(seq.fps), body_model=inputs.body_model)


def _run_plugin(plugin: PluginMethod, inputs: FitInputs, cfg: FitConfig) -> MethodOutput:
    """Call the plug-in with its inputs, config and seed, check its estimate, report it like a built-in."""
    view = method_inputs(inputs)
    start = time.perf_counter()
    estimate = check_estimate(plugin.function(view, cfg, cfg.seed), view, plugin.name)
    seconds = time.perf_counter() - start
    T = view.num_frames
    flags = estimate.flags or [[] for _ in range(T)]
    losses = estimate.losses or [{} for _ in range(T)]
    return MethodOutput(
        params=estimate.body,
        reports=[FrameReport(flags=list(f), losses={k: float(v) for k, v in l.items()}) for f, l in zip(flags, losses)],
        stage_seconds={"method": seconds},
        scene_vertices=None if estimate.scene_vertices is None else estimate.scene_vertices.astype(np.float32),
        body_contacts=estimate.body_contacts)


def _params_to_np(model: BodyModel, params: BodyParams) -> BodyParamsNP:
    p = params.detach()
    return BodyParamsNP(model=model.name, model_version=model.version,
                        shape=p.shape.double().numpy(), pose=p.pose.double().numpy(),
                        global_orient=p.global_orient.double().numpy(), transl=p.transl.double().numpy())


def _result_config(method: ResolvedMethod, cfg: FitConfig) -> dict:
    """The result's config.json: the method's name (and a plug-in's ``module:attr``) and the FitConfig."""
    target = {} if method.plugin is None else {"target": method.plugin.target}
    return {"method": method.name, **target, **config_to_dict(cfg)}


def fit_sequence(seq: Sequence, method: str, cfg: FitConfig | None = None) -> MethodResult:
    """Run ``method`` (:func:`resolve_method`) on one sequence; raise ValueError for a method that cannot
    be loaded, ``mcd.methods.PluginOutputError`` for a plug-in's estimate outside the protocol."""
    resolved = resolve_method(method)
    cfg = cfg or FitConfig()
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    fingerprint = seq.fingerprint()  # of the inputs as given, before any stage touches them
    start = time.perf_counter()
    inputs = prepare_inputs(seq, cfg)
    out = resolved.run(inputs, cfg)
    T = len(seq.frames)
    total = time.perf_counter() - start
    per_frame = {f"{k}": v / T for k, v in out.stage_seconds.items()}
    per_frame["other"] = max(total / T - sum(per_frame.values()), 0.0)
    # The reader's flags (a missing file, dropped keypoints) go with the stages' own.
    diagnostics = [{"flags": sorted(set(r.flags) | set(seq.frame_flags.get(t, ()))), "losses": r.losses,
                    "timings_s": per_frame} for t, r in enumerate(out.reports)]
    if inputs.scene_repair.scene is not seq.scene:  # a scan was repaired: say how, with the results
        for d in diagnostics:
            d["scene_repair"] = inputs.scene_repair.counts()
    for name, value in (("params.pose", out.params.pose), ("params.transl", out.params.transl)):
        if not torch.isfinite(value).all():
            raise FloatingPointError(f"{method} on {seq.name}: non-finite {name} in the output")
    hits = {}
    if out.hits is not None:
        hits = {"hit_points": np.concatenate([h.points for h in out.hits]).reshape(-1, 3),
                "hit_frames": np.concatenate([np.full(h.n_hits, t) for t, h in enumerate(out.hits)]).astype(np.int32),
                "hit_vertex_ids": np.concatenate([h.vertex_ids for h in out.hits]).astype(np.int32)}
    return MethodResult(
        method=method, sequence=seq.name, body=_params_to_np(inputs.body_model, out.params),
        diagnostics=diagnostics, config=_result_config(resolved, cfg), seed=cfg.seed,
        package_versions=package_versions(), scene_vertices=out.scene_vertices, coord_frame="camera",
        body_contacts=out.body_contacts, data_fingerprint=fingerprint, **hits)
