"""``mcd evaluate``: score method results against a dataset's ground truth.

Pose metrics pool every frame of every sequence (mm). A method that does not
deform the scene is scored against the rest mesh; ``undeformed`` gives the rest
mesh's own deformation error, the floor every deforming method must beat.
Without ground truth (real recordings) only non-collision and timings are
reported, and ``needs_ground_truth`` lists what could not be scored.

External results (``validation.external``: body meshes of any topology, or SMPL-X pickles) have no
vertex correspondence with the ground truth: they are scored by the point-to-surface V2V
(``v2v_p2s_mm``) and, with joints of a named set, ``pje_supplied_mm``; their ``v2v_mm``, ``pje_mm``
and the Procrustes figures stay null, so the two kinds are never mixed.
"""
from __future__ import annotations

import functools
import sys
import warnings

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from mcd.body import BodyParams, load_body_model
from mcd.body import MAIN_JOINTS
from mcd.body.smplx_body import MAIN_FROM_SMPLX
from mcd.body.transfer import model_for_vertex_count, transfer_vertex_labels
from mcd.io import MethodResult, Sequence, list_results, read_results
from mcd.io.results import FAILED_FLAGS
from mcd.stages.scene_repair import SceneRepair, SceneRepairWarning, part_name, repair_scene
from validation import metrics
from validation.external import (
    ExternalResult, is_external_results, read_external_method, read_external_result, sequence_dirs,
)

#: Keys of each method's entry in the JSON report (issue 5 section 3).
#: ``v2v_p2s_mm`` and ``pje_supplied_mm`` are the external results' replacements of V2V and PJE (issue 18 section 2).
METRIC_KEYS = ("pje_mm", "v2v_mm", "pa_pje_mm", "pa_v2v_mm", "v2v_p2s_mm", "pje_supplied_mm", "non_collision_pct",
               "deform_err_mm", "deform_err_region_mm", "contact_precision", "contact_recall",
               "contact_precision_supported", "contact_recall_supported", "hit_err_mm", "support_height_err_mm",
               "seconds_per_frame", "frames", "failed_frames")
GT_KEYS = ("pje_mm", "v2v_mm", "pa_pje_mm", "pa_v2v_mm", "v2v_p2s_mm", "pje_supplied_mm", "deform_err_mm",
           "deform_err_region_mm", "contact_precision", "contact_recall", "contact_precision_supported",
           "contact_recall_supported", "hit_err_mm", "support_height_err_mm")
#: A frame counts as seated or lying ("supported") when furniture, not the floor, carries at least
#: this fraction of the contact force on the ground-truth body (from its simulation certificate).
SUPPORTED_FORCE_FRACTION = 0.5


def params_np_to_torch(body) -> BodyParams:
    return BodyParams(*(torch.as_tensor(np.asarray(getattr(body, k)), dtype=torch.float32)
                        for k in ("shape", "pose", "global_orient", "transl")))


def to_world(points: np.ndarray, coord_frame: str, world_to_camera: np.ndarray) -> np.ndarray:
    """(..., 3) points of a result's ``coord_frame`` ("world" or "camera") in the world frame, float64."""
    points = np.asarray(points, np.float64)
    if coord_frame != "camera":
        return points
    cam_to_world = np.linalg.inv(world_to_camera)
    return points @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]


@dataclass
class PosedBody:
    """T posed bodies, world frame, float64: main_joints (T, 20, 3) (MAIN_JOINTS), keypoints (T, 25, 3)
    (BODY_25), joints (T, J, 3) (the model's skeleton), vertices (T, V, 3); faces (F, 3) int64."""

    main_joints: np.ndarray
    keypoints: np.ndarray
    joints: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray


def body_model_of(body, smplx_model: Path | None = None):
    """The full-resolution model that poses body params ``body`` (a BodyParamsNP): Anny, or SMPL-X from the
    folder ``smplx_model``, with the gender of the file its params were made with (``model_version`` ends in
    ``SMPLX_<GENDER>.npz``) and as many betas as they have."""
    if body.model != "smplx":
        return load_body_model(body.model, "full")
    if smplx_model is None or not Path(smplx_model).exists():
        raise ValueError(f"SMPL-X body params are posed with the SMPL-X model: expected its folder "
                         f"(--smplx-model DIR), got {smplx_model}")
    file = str(body.model_version).rsplit("/", 1)[-1]
    gender = file[len("SMPLX_"):-len(".npz")].lower() if file.startswith("SMPLX_") else "neutral"
    wanted = Path(smplx_model) / f"SMPLX_{gender.upper()}.npz"
    if Path(smplx_model).is_dir() and not wanted.is_file():
        raise ValueError(f"{smplx_model}: expected {wanted.name} (the params were made with the {gender} model), "
                         f"found {sorted(p.name for p in Path(smplx_model).glob('SMPLX_*'))}")
    return _smplx_model(str(smplx_model), gender, int(np.asarray(body.shape).shape[1]))


@functools.lru_cache(maxsize=4)
def _smplx_model(folder: str, gender: str, num_betas: int):
    """One SMPL-X model per file and betas for a whole evaluation (it only poses, under no_grad)."""
    return load_body_model("smplx", model_path=folder, gender=gender, num_betas=num_betas)


def posed_body(body, coord_frame: str, world_to_camera: np.ndarray, model=None, batch: int = 16,
               smplx_model: Path | None = None) -> PosedBody:
    """T frames of body params posed with ``model`` (default: the params' model at full resolution,
    :func:`body_model_of`)."""
    model = body_model_of(body, smplx_model) if model is None else model
    params = params_np_to_torch(body)
    chunks: dict[str, list] = {k: [] for k in ("main_joints", "keypoints", "joints", "vertices")}
    with torch.no_grad():
        for s in range(0, params.batch_size, batch):
            out = model(params.index(slice(s, s + batch)))
            for k, parts in chunks.items():
                parts.append(getattr(out, k).numpy())
    posed = {k: to_world(np.concatenate(v).astype(np.float64), coord_frame, world_to_camera) for k, v in chunks.items()}
    return PosedBody(**posed, faces=np.asarray(model.faces, np.int64))


def posed_points(body, coord_frame: str, world_to_camera: np.ndarray, batch: int = 16,
                 smplx_model: Path | None = None):
    """World-frame main joints (T, 20, 3) and vertices (T, V, 3) of T frames of body params."""
    posed = posed_body(body, coord_frame, world_to_camera, batch=batch, smplx_model=smplx_model)
    return posed.main_joints, posed.vertices


@dataclass
class ContactCounts:
    """Pooled contact-label counts; precision / recall are None until a result had labels."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    scored: bool = False

    def add(self, pred: np.ndarray, gt: np.ndarray) -> None:
        c = metrics.contact_precision_recall(pred, gt)
        self.tp, self.fp, self.fn, self.scored = self.tp + c.tp, self.fp + c.fp, self.fn + c.fn, True

    @property
    def precision(self) -> float | None:
        return self.tp / (self.tp + self.fp) if self.scored and self.tp + self.fp else None

    @property
    def recall(self) -> float | None:
        return self.tp / (self.tp + self.fn) if self.scored and self.tp + self.fn else None


def supported_frames(certificates: list[dict], parts=None) -> np.ndarray:
    """(T,) bool: frames where furniture carries at least SUPPORTED_FORCE_FRACTION of the contact force
    (the seated and lying frames), from the certificates' ``support_forces`` {scene part: N}.
    parts: count only these scene parts (e.g. the soft ones: ``sim_meta["materials"]``); default every
    part but the floor."""
    out = []
    for cert in certificates:
        forces = cert.get("support_forces", {})
        total = sum(forces.values())
        carried = sum(v for k, v in forces.items() if (k in parts if parts is not None else k != "floor"))
        out.append(total > 0 and carried >= SUPPORTED_FORCE_FRACTION * total)
    return np.array(out, dtype=bool)


@dataclass
class _Pool:
    """Per-frame numbers of one method, pooled over sequences."""

    pje: list = field(default_factory=list)
    v2v: list = field(default_factory=list)
    pa_pje: list = field(default_factory=list)
    pa_v2v: list = field(default_factory=list)
    v2v_p2s: list = field(default_factory=list)
    pje_supplied: list = field(default_factory=list)
    joint_sets: set = field(default_factory=set)
    non_collision: list = field(default_factory=list)
    deform_sum: float = 0.0
    deform_n: int = 0
    region_sum: float = 0.0
    region_n: int = 0
    contacts: ContactCounts = field(default_factory=ContactCounts)
    contacts_supported: ContactCounts = field(default_factory=ContactCounts)
    hit_err: list = field(default_factory=list)
    support_height: list = field(default_factory=list)
    seconds: float = 0.0
    timed_frames: int = 0
    frames: int = 0
    failed: int = 0
    per_frame_pje: dict = field(default_factory=dict)

    def summary(self, with_gt: bool) -> dict:
        def mean(xs):
            return float(np.mean(np.concatenate(xs))) if xs else None

        out = {
            "pje_mm": mean(self.pje), "v2v_mm": mean(self.v2v), "pa_pje_mm": mean(self.pa_pje),
            "pa_v2v_mm": mean(self.pa_v2v), "v2v_p2s_mm": mean(self.v2v_p2s),
            "pje_supplied_mm": mean(self.pje_supplied),
            "pje_supplied_joint_set": ", ".join(sorted(self.joint_sets)) or None,
            "non_collision_pct": mean(self.non_collision),
            "deform_err_mm": self.deform_sum / self.deform_n if self.deform_n else None,
            "deform_err_region_mm": self.region_sum / self.region_n if self.region_n else None,
            "contact_precision": self.contacts.precision, "contact_recall": self.contacts.recall,
            "contact_precision_supported": self.contacts_supported.precision,
            "contact_recall_supported": self.contacts_supported.recall,
            "hit_err_mm": float(np.median(np.concatenate(self.hit_err))) if self.hit_err else None,
            "support_height_err_mm": (float(np.median(np.concatenate(self.support_height)))
                                      if self.support_height and sum(map(len, self.support_height)) else None),
            "seconds_per_frame": self.seconds / self.timed_frames if self.timed_frames else None,
            "frames": self.frames, "failed_frames": self.failed,
            "per_frame_pje_mm": self.per_frame_pje,
        }
        if not with_gt:
            for k in GT_KEYS:
                out[k] = None
        return out


def _seconds(result: MethodResult) -> float:
    return float(sum(sum(d.get("timings_s", {}).values()) for d in result.diagnostics))


def _inside_test_faces(repair: SceneRepair, name: str) -> np.ndarray:
    """(F', 3) faces of the closed parts of a repaired scene: an inside test needs a watertight
    surface, so an open part (a scan's hole or fin) is left out of non-collision, with a warning."""
    scene = repair.scene
    if not repair.open_parts:
        return scene.faces
    closed = ~np.isin(np.asarray(scene.part_ids)[scene.faces[:, 0]], repair.open_parts)
    if not closed.any():
        raise ValueError(f"sequence {name!r}: no part of the scene mesh is closed; non-collision needs "
                         "watertight parts")
    warnings.warn(f"sequence {name!r}: open scene parts left out of non-collision (inside tests need closed "
                  f"surfaces): {', '.join(part_name(scene, p) for p in repair.open_parts)}", SceneRepairWarning,
                  stacklevel=3)
    return scene.faces[closed]


def _score_scene(seq: Sequence, vertices, pred_scene, coord_frame: str, pool: _Pool):
    """Add the scene scores of one sequence to ``pool``: non-collision of the world-frame body vertices
    ((T, V, 3), or a list of T (V_t, 3) for a topology that changes per frame) and, with ground truth, the
    deformation error of the scene the method is scored against (its (T, N, 3) ``pred_scene`` in
    ``coord_frame``, else the rest mesh). Returns the repaired scene (SceneMesh)."""
    T = seq.num_frames
    repair = repair_scene(seq.scene, f"sequence {seq.name!r}")  # as the fit saw it
    scene = repair.scene
    scored_scene = (to_world(pred_scene, coord_frame, seq.camera.world_to_camera) if pred_scene is not None
                    else np.broadcast_to(scene.vertices, (T,) + scene.vertices.shape))
    faces = _inside_test_faces(repair, seq.name)
    if isinstance(vertices, list):
        pct = np.concatenate([metrics.non_collision(v, s, faces, part_ids=scene.part_ids).per_frame_pct
                              for v, s in zip(vertices, scored_scene)])
    else:
        pct = metrics.non_collision(vertices, scored_scene, faces, part_ids=scene.part_ids).per_frame_pct
    pool.non_collision.append(pct)
    pool.frames += T
    if seq.gt is not None:
        deform = metrics.scene_deformation_error(scored_scene, seq.gt.scene_vertices, scene.vertices)
        pool.deform_sum += float(deform.per_vertex_mm.sum())
        pool.deform_n += deform.per_vertex_mm.size
        pool.region_sum += float(deform.per_vertex_mm[deform.region_mask].sum())
        pool.region_n += deform.n_region
    return scene


def score_sequence(seq: Sequence, result: MethodResult, pool: _Pool, smplx_model: Path | None = None) -> None:
    """Add one sequence's scores of one method to ``pool``. A result of another body model than the ground
    truth's (Anny against SMPL-X, or the reverse) is scored as :func:`_score_cross_model` says."""
    T = len(seq.frames)
    if result.body.pose.shape[0] != T:
        raise ValueError(f"result {result.method}/{result.sequence}: {result.body.pose.shape[0]} frames, "
                         f"the sequence has {T}")
    posed = posed_body(result.body, result.coord_frame, seq.camera.world_to_camera, smplx_model=smplx_model)
    J, V = posed.main_joints, posed.vertices
    scene = _score_scene(seq, V, result.scene_vertices, result.coord_frame, pool)
    pool.seconds += _seconds(result)
    pool.timed_frames += T
    pool.failed += sum(bool(FAILED_FLAGS & set(d.get("flags", []))) for d in result.diagnostics)
    gt = seq.gt
    if gt is None:
        return
    if result.body.model != gt.body.model:
        _score_cross_model(seq, result, posed, scene.vertices, pool, smplx_model)
        return
    gJ, gV = posed_points(gt.body, "world", seq.camera.world_to_camera, smplx_model=smplx_model)
    for name, fn, a, b in (("pje", metrics.pje, J, gJ), ("v2v", metrics.v2v, V, gV),
                           ("pa_pje", metrics.pa_pje, J, gJ), ("pa_v2v", metrics.pa_v2v, V, gV)):
        err = fn(a, b)
        getattr(pool, name).append(err.per_frame_mm)
        if name == "pje":
            pool.per_frame_pje[seq.name] = [round(float(x), 2) for x in err.per_frame_mm]
    # The pelvis' height error where soft parts carry the body: how well a method finds its sink.
    on_soft = supported_frames(gt.certificates, parts=set(gt.sim_meta.get("materials", {})))
    pelvis = MAIN_JOINTS.index("pelvis")
    pool.support_height.append(1000.0 * np.abs(J[on_soft, pelvis, 2] - gJ[on_soft, pelvis, 2]))
    contacts = result.body_contacts
    if contacts is not None:
        gt_contacts = np.asarray(gt.body_contact, dtype=bool)
        if contacts.shape != gt_contacts.shape:
            # Score at the ground truth's resolution (e.g. contacts labelled on the low-res body).
            contacts = transfer_vertex_labels(contacts, model_for_vertex_count(result.body.model, contacts.shape[1]),
                                              model_for_vertex_count(gt.body.model, gt_contacts.shape[1]))
        contacts = np.asarray(contacts, dtype=bool)
        pool.contacts.add(contacts, gt_contacts)
        supported = supported_frames(gt.certificates)
        pool.contacts_supported.add(contacts[supported], gt_contacts[supported])
    _score_hits(seq, result, gV, scene.vertices, pool)


def _score_hits(seq: Sequence, result: MethodResult, gV: np.ndarray, rest_scene: np.ndarray, pool: _Pool) -> None:
    """Add the hit error of a result's scene hits (3D points, any body model) against the ground-truth
    bodies' world-frame vertices ``gV`` (T, V, 3) and the repaired rest scene's (N, 3)."""
    if result.hit_points is None or not len(result.hit_points):
        return
    gt = seq.gt
    hits = to_world(result.hit_points, result.coord_frame, seq.camera.world_to_camera)
    gt_contact_v = np.asarray(gt.body_contact, dtype=bool)
    if gt_contact_v.shape[1] != gV.shape[1]:
        # Labelled on another resolution (the quick preset's low-res body): carry them to gV's.
        gt_contact_v = transfer_vertex_labels(
            gt_contact_v, model_for_vertex_count(gt.body.model, gt_contact_v.shape[1]),
            model_for_vertex_count(gt.body.model, gV.shape[1]))
    pool.hit_err.append(metrics.hit_error(hits, result.hit_frames, gV, gt_contact_v, rest_scene,
                                          gt.scene_contact))


def _score_cross_model(seq: Sequence, result: MethodResult, posed: PosedBody, rest_scene: np.ndarray, pool: _Pool,
                       smplx_model: Path | None) -> None:
    """Ground-truth scores of a result of another body model (``posed``: the result's bodies, world frame;
    rest_scene: (N, 3) the repaired rest scene's vertices).
    No vertex correspondence and no common joint definition: V2V is the point-to-surface ``v2v_p2s`` and PJE
    the main joints' ``pje_supplied`` (joint set "main20"), as for external results; the correspondence
    figures (``v2v_mm``, ``pje_mm``, Procrustes), the per-vertex contact labels and the pelvis-height error
    stay unscored. Hit points are 3D, so ``hit_err`` is scored as usual."""
    gt = posed_body(seq.gt.body, "world", seq.camera.world_to_camera, smplx_model=smplx_model)
    T = seq.num_frames
    pool.v2v_p2s.append(metrics.point_to_surface_v2v(list(posed.vertices), [posed.faces] * T, gt.vertices,
                                                     gt.faces).per_frame_mm)
    index, gt_joints = supplied_joint_pairs("main20", gt)
    pool.pje_supplied.append(metrics.pje(posed.main_joints[:, index], gt_joints).per_frame_mm)
    pool.joint_sets.add("main20")
    _score_hits(seq, result, gt.vertices, rest_scene, pool)


def supplied_joint_pairs(joint_set: str, gt: PosedBody) -> tuple[list[int], np.ndarray]:
    """The supplied joints of ``joint_set`` that have a ground-truth counterpart: (indices into the set,
    those ground-truth joints (T, J', 3)). BODY_25 is the ground-truth body's own BODY_25 (its keypoint
    regressor, the one the 2D detections come from): all 25. SMPL-X-22 maps to the 20 MAIN_JOINTS
    (as SMPL-X results are scored, ``spine`` is spine2); spine1 and spine3 have none and are left out.
    main20 is MAIN_JOINTS itself (the results of ``mcd fit`` with another body model than the ground truth's)."""
    if joint_set == "main20":
        return list(range(len(MAIN_JOINTS))), gt.main_joints
    if joint_set == "body25":
        return list(range(25)), gt.keypoints
    if joint_set == "smplx22":
        return [MAIN_FROM_SMPLX[n] for n in MAIN_JOINTS], gt.main_joints
    raise ValueError(f"joint_set: expected 'body25', 'smplx22' or 'main20', got {joint_set!r}")


def score_external_sequence(seq: Sequence, result: ExternalResult, pool: _Pool,
                            smplx_model: Path | None = None) -> None:
    """Add one sequence's scores of external results (``validation.external``) to ``pool``: non-collision,
    scene deformation, ``v2v_p2s`` against the ground-truth mesh and ``pje_supplied`` from the supplied
    joints (for SMPL-X pickles: the posed model's 22 body joints unless joints are supplied)."""
    w2c = seq.camera.world_to_camera
    frame = result.method.coord_frame
    joints = None if result.joints is None else to_world(result.joints, frame, w2c)
    joint_set = result.joint_set
    if result.body is not None:
        if smplx_model is None or not Path(smplx_model).exists():
            raise ValueError(f"{result.method.name}/{seq.name}: SMPL-X parameter pickles are posed with the SMPL-X "
                             f"model: expected its folder (--smplx-model DIR), got {smplx_model}")
        model = load_body_model("smplx", model_path=smplx_model, gender=result.method.smplx_gender,
                                num_betas=result.body.shape.shape[1])
        posed = posed_body(result.body, frame, w2c, model)
        vertices, faces = posed.vertices, [posed.faces] * seq.num_frames
        if joints is None:
            joints, joint_set = posed.joints[:, :22], "smplx22"
    else:
        vertices, faces = [to_world(v, frame, w2c) for v in result.vertices], result.faces
        if len({v.shape for v in vertices}) == 1:  # one topology: the scene is indexed once
            vertices = np.stack(vertices)
    _score_scene(seq, vertices, result.scene_vertices, frame, pool)
    if seq.gt is None:
        return
    gt = posed_body(seq.gt.body, "world", w2c, smplx_model=smplx_model)
    pool.v2v_p2s.append(metrics.point_to_surface_v2v(list(vertices), faces, gt.vertices, gt.faces).per_frame_mm)
    if joints is not None:
        index, gt_joints = supplied_joint_pairs(joint_set, gt)
        pool.pje_supplied.append(metrics.pje(joints[:, index], gt_joints).per_frame_mm)
        pool.joint_sets.add(joint_set)


def _load_sequences(data: Path, results_roots: list[Path]) -> list[Sequence]:
    """The sequences of ``data``; a PROX recording read as its fits read it (``reader_config_of``)."""
    from validation.fit import iter_sequence_dirs, load_sequence, reader_config_of

    prox = reader_config_of(results_roots)
    return [load_sequence(d, prox) for d in iter_sequence_dirs(data)]


def _check_kind(seen: dict[str, bool], method: str, external: bool, where: Path) -> None:
    """Refuse a method name used by both external and ``mcd fit`` results: their V2V and PJE differ in kind."""
    if seen.setdefault(method, external) != external:
        raise ValueError(f"{where}: method {method!r} names both external results (method.json) and results of "
                         "mcd fit; rename the external method in its method.json")


def evaluate(data: Path, results_roots: list[Path], allow_partial: bool = False,
             smplx_model: Path | None = None) -> dict:
    """The evaluation report: ``{"methods": {NAME: {...}}, "undeformed": {...}, "missing": {NAME: [...]}}``.

    A results folder holding a ``method.json`` is read as external results (``validation.external``);
    ``smplx_model`` is the SMPL-X model folder its parameter pickles are posed with, and the SMPL-X ground
    truth of a dataset generated with ``body.model: smplx`` or results of ``mcd fit`` with an SMPL-X body. External results
    carry no data fingerprint and are scored with the warning below; a method name may not be both
    external and one of ``mcd fit``'s, so their figures never pool.

    Every result must have been fitted on this data: a result whose data fingerprint
    (``Sequence.fingerprint``) differs from its sequence's is refused (another dataset's results
    carry the same sequence names). A results folder with no results is refused, and so is a
    method without results for some sequences unless ``allow_partial`` (the missing ones are
    listed under "missing" either way; with it, an empty folder is skipped). Results written before fingerprints existed are scored
    with a warning on stderr.
    """
    sequences = {s.name: s for s in _load_sequences(Path(data), results_roots)}
    with_gt = all(s.gt is not None for s in sequences.values())
    fingerprints: dict[str, str] = {}
    pools: dict[str, _Pool] = {}
    scored: dict[str, set[str]] = {}
    unverified: list[Path] = []
    external_names: dict[str, bool] = {}  # method name -> whether its results are external
    for root in results_roots:
        if not Path(root).is_dir():
            raise ValueError(f"{root}: expected a results folder written by mcd fit, not a file")
        external = read_external_method(root) if is_external_results(root) else None
        if external is not None:
            dirs = sequence_dirs(root)
        else:
            dirs = list_results(root) if not (Path(root) / "result.json").is_file() else [Path(root)]
        if not dirs:
            if allow_partial:  # every fit of this method failed; its caller recorded why
                continue
            raise ValueError(f"{root}: no results in this folder (expected <sequence>/result.json written by mcd fit, "
                             "or <sequence>/ folders beside a method.json: docs/results-format.md)")
        for d in dirs:
            if d.name not in sequences:
                raise ValueError(f"{d}: sequence {d.name!r} is not in the dataset {data}")
            seq = sequences[d.name]
            if external is not None:
                _check_kind(external_names, external.name, True, d)
                unverified.append(d)  # results made elsewhere carry no fingerprint of our inputs
                score_external_sequence(seq, read_external_result(d, seq, external),
                                        pools.setdefault(external.name, _Pool()), smplx_model)
                scored.setdefault(external.name, set()).add(seq.name)
                continue
            result = read_results(d, num_frames=len(seq.frames), num_scene_vertices=len(seq.scene.vertices))
            if result.data_fingerprint is None:
                unverified.append(d)
            else:
                if seq.name not in fingerprints:
                    fingerprints[seq.name] = seq.fingerprint()
                expected = fingerprints[seq.name]
                if result.data_fingerprint != expected:
                    raise ValueError(f"{d}: fitted on other data than sequence {seq.name!r} of {data} (data "
                                     f"fingerprint {result.data_fingerprint[:12]}... against {expected[:12]}...): "
                                     "results of another dataset or seed, or of an older version of this one")
            _check_kind(external_names, result.method, False, d)
            score_sequence(seq, result, pools.setdefault(result.method, _Pool()), smplx_model)
            scored.setdefault(result.method, set()).add(seq.name)
    if unverified:
        print(f"[mcd evaluate] warning: {len(unverified)} result(s) carry no data fingerprint (external results, or "
              f"written before fingerprints existed), so they cannot be checked against {data}: {unverified[0]}, ...",
              file=sys.stderr)
    missing = {m: sorted(set(sequences) - names) for m, names in scored.items() if set(sequences) - names}
    if missing and not allow_partial:
        m, names = next(iter(missing.items()))
        raise ValueError(f"{m}: no results for {len(names)} of the {len(sequences)} sequences of {data} "
                         f"({', '.join(names[:3])}{', ...' if len(names) > 3 else ''}); fit them, or score the others "
                         "with --allow-partial")
    report: dict = {"methods": {name: pool.summary(with_gt) for name, pool in pools.items()}, "missing": missing}
    if with_gt:
        total, n, region, n_region = 0.0, 0, 0.0, 0
        for seq in sequences.values():
            rest = np.broadcast_to(seq.scene.vertices, seq.gt.scene_vertices.shape)
            d = metrics.scene_deformation_error(rest, seq.gt.scene_vertices, seq.scene.vertices)
            total, n = total + float(d.per_vertex_mm.sum()), n + d.per_vertex_mm.size
            region, n_region = region + float(d.per_vertex_mm[d.region_mask].sum()), n_region + d.n_region
        report["undeformed"] = {"deform_err_mm": total / n if n else None,
                                "deform_err_region_mm": region / n_region if n_region else None}
    else:
        report["needs_ground_truth"] = list(GT_KEYS)
    return report


def format_table(report: dict) -> str:
    """A plain-text table of the report, one row per method; the external results' point-to-surface V2V
    and supplied-joint PJE get their own columns, shown when some method has them."""
    cols = ("pje_mm", "pa_pje_mm", "v2v_mm", "pa_v2v_mm", "non_collision_pct", "deform_err_region_mm",
            "contact_precision", "contact_recall", "hit_err_mm", "support_height_err_mm", "seconds_per_frame",
            "failed_frames")
    heads = ("PJE", "PA-PJE", "V2V", "PA-V2V", "non-coll%", "deform-reg", "c-prec", "c-rec", "hit-err", "sup-h-err",
             "s/frame", "failed")
    external = ("v2v_p2s_mm", "pje_supplied_mm")
    if any(row.get(k) is not None for row in report["methods"].values() for k in external):
        cols, heads = external + cols, ("V2V-p2s", "PJE-supp") + heads
    lines = [f"{'method':<10}" + "".join(f"{h:>11}" for h in heads)]

    def cell(v):
        return f"{'-':>11}" if v is None else (f"{v:>11d}" if isinstance(v, int) else f"{v:>11.2f}")

    for name, row in report["methods"].items():
        lines.append(f"{name:<10}" + "".join(cell(row.get(c)) for c in cols))
    if "undeformed" in report:
        lines.append(f"{'(rest)':<10}" + "".join(cell(report["undeformed"].get(c)) for c in cols))
    if "needs_ground_truth" in report:
        lines.append("no ground truth: " + ", ".join(report["needs_ground_truth"]) + " need it")
    return "\n".join(lines)
