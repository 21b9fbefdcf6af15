"""``mcd evaluate``: score method results against a dataset's ground truth.

Pose metrics pool every frame of every sequence (mm). A method that does not
deform the scene is scored against the rest mesh; ``undeformed`` gives the rest
mesh's own deformation error, the floor every deforming method must beat.
Without ground truth (real recordings) only non-collision and timings are
reported, and ``needs_ground_truth`` lists what could not be scored.
"""
from __future__ import annotations

import sys
import warnings

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from mcd.body import BodyParams, load_body_model
from mcd.body import MAIN_JOINTS
from mcd.body.transfer import model_for_vertex_count, transfer_vertex_labels
from mcd.io import MethodResult, Sequence, list_results, read_results
from mcd.io.results import FAILED_FLAGS
from mcd.stages.scene_repair import SceneRepair, SceneRepairWarning, part_name, repair_scene
from validation import metrics

#: Keys of each method's entry in the JSON report (issue 5 section 3).
METRIC_KEYS = ("pje_mm", "v2v_mm", "pa_pje_mm", "pa_v2v_mm", "non_collision_pct", "deform_err_mm",
               "deform_err_region_mm", "contact_precision", "contact_recall", "contact_precision_supported",
               "contact_recall_supported", "hit_err_mm", "support_height_err_mm", "seconds_per_frame", "frames",
               "failed_frames")
GT_KEYS = ("pje_mm", "v2v_mm", "pa_pje_mm", "pa_v2v_mm", "deform_err_mm", "deform_err_region_mm",
           "contact_precision", "contact_recall", "contact_precision_supported", "contact_recall_supported",
           "hit_err_mm", "support_height_err_mm")
#: A frame counts as seated or lying ("supported") when furniture, not the floor, carries at least
#: this fraction of the contact force on the ground-truth body (from its simulation certificate).
SUPPORTED_FORCE_FRACTION = 0.5


def params_np_to_torch(body) -> BodyParams:
    return BodyParams(*(torch.as_tensor(np.asarray(getattr(body, k)), dtype=torch.float32)
                        for k in ("shape", "pose", "global_orient", "transl")))


def posed_points(body, coord_frame: str, world_to_camera: np.ndarray, batch: int = 16):
    """World-frame main joints (T, 20, 3) and vertices (T, V, 3) of T frames of body params."""
    model = load_body_model(body.model, "full")
    params = params_np_to_torch(body)
    joints, vertices = [], []
    with torch.no_grad():
        for s in range(0, params.batch_size, batch):
            out = model(params.index(slice(s, s + batch)))
            joints.append(out.main_joints.numpy())
            vertices.append(out.vertices.numpy())
    J, V = np.concatenate(joints).astype(np.float64), np.concatenate(vertices).astype(np.float64)
    if coord_frame == "camera":
        cam_to_world = np.linalg.inv(world_to_camera)
        R, t = cam_to_world[:3, :3], cam_to_world[:3, 3]
        J, V = J @ R.T + t, V @ R.T + t
    return J, V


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
    frames: int = 0
    failed: int = 0
    per_frame_pje: dict = field(default_factory=dict)

    def summary(self, with_gt: bool) -> dict:
        def mean(xs):
            return float(np.mean(np.concatenate(xs))) if xs else None

        out = {
            "pje_mm": mean(self.pje), "v2v_mm": mean(self.v2v), "pa_pje_mm": mean(self.pa_pje),
            "pa_v2v_mm": mean(self.pa_v2v), "non_collision_pct": mean(self.non_collision),
            "deform_err_mm": self.deform_sum / self.deform_n if self.deform_n else None,
            "deform_err_region_mm": self.region_sum / self.region_n if self.region_n else None,
            "contact_precision": self.contacts.precision, "contact_recall": self.contacts.recall,
            "contact_precision_supported": self.contacts_supported.precision,
            "contact_recall_supported": self.contacts_supported.recall,
            "hit_err_mm": float(np.median(np.concatenate(self.hit_err))) if self.hit_err else None,
            "support_height_err_mm": (float(np.median(np.concatenate(self.support_height)))
                                      if self.support_height and sum(map(len, self.support_height)) else None),
            "seconds_per_frame": self.seconds / self.frames if self.frames else None,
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


def score_sequence(seq: Sequence, result: MethodResult, pool: _Pool) -> None:
    """Add one sequence's scores of one method to ``pool``."""
    T = len(seq.frames)
    if result.body.pose.shape[0] != T:
        raise ValueError(f"result {result.method}/{result.sequence}: {result.body.pose.shape[0]} frames, "
                         f"the sequence has {T}")
    J, V = posed_points(result.body, result.coord_frame, seq.camera.world_to_camera)
    repair = repair_scene(seq.scene, f"sequence {seq.name!r}")  # as the fit saw it
    scene = repair.scene
    pred_scene = result.scene_vertices
    if pred_scene is not None and result.coord_frame == "camera":
        c2w = np.linalg.inv(seq.camera.world_to_camera)
        pred_scene = pred_scene.astype(np.float64) @ c2w[:3, :3].T + c2w[:3, 3]
    T_scene = np.broadcast_to(scene.vertices, (T,) + scene.vertices.shape)
    scored_scene = pred_scene if pred_scene is not None else T_scene
    pool.non_collision.append(metrics.non_collision(V, scored_scene, _inside_test_faces(repair, seq.name),
                                                    part_ids=scene.part_ids).per_frame_pct)
    pool.seconds += _seconds(result)
    pool.frames += T
    pool.failed += sum(bool(FAILED_FLAGS & set(d.get("flags", []))) for d in result.diagnostics)
    gt = seq.gt
    if gt is None:
        return
    gJ, gV = posed_points(gt.body, "world", seq.camera.world_to_camera)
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
    deform = metrics.scene_deformation_error(scored_scene, gt.scene_vertices, scene.vertices)
    pool.deform_sum += float(deform.per_vertex_mm.sum())
    pool.deform_n += deform.per_vertex_mm.size
    pool.region_sum += float(deform.per_vertex_mm[deform.region_mask].sum())
    pool.region_n += deform.n_region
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
    if result.hit_points is not None and len(result.hit_points):
        hits = result.hit_points.astype(np.float64)
        if result.coord_frame == "camera":
            c2w = np.linalg.inv(seq.camera.world_to_camera)
            hits = hits @ c2w[:3, :3].T + c2w[:3, 3]
        gt_contact_v = np.asarray(gt.body_contact, dtype=bool)
        if gt_contact_v.shape[1] != gV.shape[1]:
            # Labelled on another resolution (the quick preset's low-res body): carry them to gV's.
            gt_contact_v = transfer_vertex_labels(
                gt_contact_v, model_for_vertex_count(gt.body.model, gt_contact_v.shape[1]),
                model_for_vertex_count(gt.body.model, gV.shape[1]))
        pool.hit_err.append(metrics.hit_error(hits, result.hit_frames, gV, gt_contact_v, scene.vertices,
                                              gt.scene_contact))


def _load_sequences(data: Path, results_roots: list[Path]) -> list[Sequence]:
    """The sequences of ``data``; a PROX recording read as its fits read it (``reader_config_of``)."""
    from validation.fit import iter_sequence_dirs, load_sequence, reader_config_of

    prox = reader_config_of(results_roots)
    return [load_sequence(d, prox) for d in iter_sequence_dirs(data)]


def evaluate(data: Path, results_roots: list[Path], allow_partial: bool = False) -> dict:
    """The evaluation report: ``{"methods": {NAME: {...}}, "undeformed": {...}, "missing": {NAME: [...]}}``.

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
    for root in results_roots:
        if not Path(root).is_dir():
            raise ValueError(f"{root}: expected a results folder written by mcd fit, not a file")
        dirs = list_results(root) if not (Path(root) / "result.json").is_file() else [Path(root)]
        if not dirs:
            if allow_partial:  # every fit of this method failed; its caller recorded why
                continue
            raise ValueError(f"{root}: no results in this folder (expected <sequence>/result.json written by mcd fit)")
        for d in dirs:
            if d.name not in sequences:
                raise ValueError(f"{d}: sequence {d.name!r} is not in the dataset {data}")
            seq = sequences[d.name]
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
            score_sequence(seq, result, pools.setdefault(result.method, _Pool()))
            scored.setdefault(result.method, set()).add(seq.name)
    if unverified:
        print(f"[mcd evaluate] warning: {len(unverified)} result(s) carry no data fingerprint (written before "
              f"fingerprints existed), so they cannot be checked against {data}: {unverified[0]}, ...", file=sys.stderr)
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
    """A plain-text table of the report, one row per method."""
    cols = ("pje_mm", "pa_pje_mm", "v2v_mm", "pa_v2v_mm", "non_collision_pct", "deform_err_region_mm",
            "contact_precision", "contact_recall", "hit_err_mm", "support_height_err_mm", "seconds_per_frame",
            "failed_frames")
    heads = ("PJE", "PA-PJE", "V2V", "PA-V2V", "non-coll%", "deform-reg", "c-prec", "c-rec", "hit-err", "sup-h-err",
             "s/frame", "failed")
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
