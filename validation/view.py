"""``mcd view``: a sequence and every method's results in 3D over time, as a Rerun recording (.rrd).

One recording holds the chosen sequences, each under its own name; the entity tree of one
sequence ``<seq>`` (docs/viewing.md says what each holds and how to open the file)::

    <seq>/info                                   text: sequence, methods, colour scale
    <seq>/world                                  world frame, z up (docs/conventions.md)
    <seq>/world/camera                           camera pose (camera to world)
    <seq>/world/camera/image                     pinhole and the input image, per frame
    <seq>/world/camera/image/keypoints           2D detections (BODY_25), per frame
    <seq>/world/scene/rest                       rest scene, coloured by label
    <seq>/world/gt/scene                         ground-truth deformed scene, coloured by its displacement
    <seq>/world/gt/body                          ground-truth body mesh
    <seq>/world/gt/contacts                      ground-truth body contact vertices
    <seq>/world/gt/scene_contacts                ground-truth scene contact vertices
    <seq>/world/methods/<m>/body                 the method's body mesh
    <seq>/world/methods/<m>/scene                its deformed scene, coloured by deformation error
    <seq>/world/methods/<m>/contacts             its body contact vertices
    <seq>/world/methods/<m>/hits                 its raycast hits (scene_hits.npz)
    <seq>/plots/pje_mm/<m>                       PJE per frame (mm)
    <seq>/plots/deform_err_mm/<m>                deformation error per frame, all vertices (mm)
    <seq>/plots/deform_err_region_mm/<m>         the same over the deformed region (mm)

Everything per frame lies on the ``frame`` timeline (and ``time``, seconds). The ground truth,
the plots and the scene colours need a sequence with ground truth; ``undeformed`` in the plots
is the rest scene scored as a method, the score of every method without a deformed scene.
Shapes: T frames, V body vertices, N scene vertices, F faces, J joints, M hits.
"""
from __future__ import annotations

import subprocess
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from matplotlib import colormaps

from mcd.body import BODY25_NAMES, load_body_model
from mcd.body.transfer import model_for_vertex_count, transfer_vertex_labels
from mcd.geometry import vertex_normals
from mcd.io import DatasetFormatError, MethodResult, Sequence, list_results, read_results
from mcd.io._files import _temp_sibling
from validation import metrics
from validation.evaluate import posed_points
from validation.fit import iter_sequence_dirs, load_sequence, reader_config_of
from validation.report import display_name, method_color, ordered_methods

#: OpenPose BODY_25 limbs (keypoint index pairs), drawn between the 2D detections.
BODY25_LIMBS = ((1, 8), (1, 2), (1, 5), (2, 3), (3, 4), (5, 6), (6, 7), (8, 9), (9, 10), (10, 11), (8, 12),
                (12, 13), (13, 14), (1, 0), (0, 15), (15, 17), (0, 16), (16, 18), (14, 19), (19, 20), (14, 21),
                (11, 22), (22, 23), (11, 24))
#: The error colour scale never spans less than this (mm), so a sequence without a dent is not all red.
MIN_COLOR_SCALE_MM = 1.0
#: JPEG quality of the logged input images (Rerun's default is 95): close to the input, a fraction of its size.
JPEG_QUALITY = 90
_GT_BODY_COLOR = (0.35, 0.35, 0.35)
_GT_CONTACT_COLOR = (0.0, 0.0, 0.0)
_POINT_RADIUS_M = 0.008
_KEYPOINT_COLOR = (1.0, 0.85, 0.0)
_UNDEFORMED_COLOR = (0.5, 0.5, 0.5)
_ERROR_CMAP = "jet"  # the report's deformation-error maps use the same map


@dataclass
class ViewSummary:
    """What :func:`write_recording` wrote.

    path: the .rrd file. sequences: their names, in order. methods: {sequence: [method, ...]}.
    entities: {entity path: number of frames it was logged on; 0 for static-only entities}.
    frames: {sequence: T}. num_bytes: file size. seconds: wall-clock time of the write (with
    :func:`write_view`, reading the inputs included).
    """

    path: Path
    sequences: list[str]
    methods: dict[str, list[str]]
    entities: dict[str, int]
    frames: dict[str, int]
    num_bytes: int = 0
    seconds: float = 0.0


def error_colors(errors_mm: np.ndarray, scale_mm: float) -> np.ndarray:
    """(..., 3) uint8 RGB of errors (..., any shape, mm) on the jet map over [0, scale_mm]; above saturates."""
    if not scale_mm > 0:
        raise ValueError(f"scale_mm: expected a positive number, got {scale_mm}")
    rgba = colormaps[_ERROR_CMAP](np.clip(np.asarray(errors_mm, np.float64) / scale_mm, 0.0, 1.0))
    return (255 * rgba[..., :3] + 0.5).astype(np.uint8)


def to_world(points: np.ndarray, coord_frame: str, world_to_camera: np.ndarray) -> np.ndarray:
    """(..., 3) float64 world-frame points of (..., 3) points given in ``coord_frame`` ("world" or
    "camera"): x_world = R^T (x_cam - t) for camera-frame results (docs/results-format.md)."""
    p = np.asarray(points, np.float64)
    if coord_frame == "world":
        return p
    if coord_frame != "camera":
        raise ValueError(f"coord_frame: expected 'world' or 'camera', got {coord_frame!r}")
    R, t = world_to_camera[:3, :3], world_to_camera[:3, 3]
    return (p - t) @ R


def select_sequences(dirs: list[Path], sequence: str | None, data: Path) -> list[Path]:
    """``dirs`` (the sequence folders of ``data``), or the one named ``sequence``."""
    if sequence is None:
        return dirs
    chosen = [d for d in dirs if d.name == sequence]
    if not chosen:
        raise ValueError(f"sequence {sequence!r} is not in {data}; its sequences: {[d.name for d in dirs]}")
    return chosen


def results_for_sequences(data: Path, results: list[Path], sequences: dict[str, Sequence],
                          dataset_names: list[str]) -> dict[str, dict[str, MethodResult]]:
    """{sequence: {method: MethodResult}} of the ``sequences`` found in the results folders.

    results: method results roots written by ``mcd fit`` (or one per-sequence folder each).
    dataset_names: every sequence of ``data``; a result of a sequence the dataset does not have, or
    whose frame count or scene size differs from the sequence's, is results of another dataset.
    """
    out: dict[str, dict[str, MethodResult]] = {name: {} for name in sequences}
    origin: dict[tuple[str, str], Path] = {}
    for root in map(Path, results):
        if not root.is_dir():
            raise ValueError(f"{root}: expected a results folder written by mcd fit, found no such folder")
        dirs = [root] if (root / "result.json").is_file() else list_results(root)
        if not dirs:
            raise ValueError(f"{root}: expected a results folder written by mcd fit, found no <sequence>/result.json")
        foreign = [d.name for d in dirs if d.name not in dataset_names]
        if foreign:
            raise ValueError(f"{root}: results of sequence(s) {foreign} that {data} does not have (its sequences: "
                             f"{dataset_names}): results of another dataset?")
        for d in dirs:
            seq = sequences.get(d.name)
            if seq is None:
                continue
            try:
                result = read_results(d, num_frames=len(seq.frames), num_scene_vertices=len(seq.scene.vertices))
            except DatasetFormatError as exc:
                raise ValueError(f"{d}: does not match sequence {seq.name!r} of {data}: results of another "
                                 f"dataset? ({exc})") from exc
            if result.sequence != seq.name:
                raise ValueError(f"{d}: results of sequence {result.sequence!r}, expected {seq.name!r} of {data}")
            key = (seq.name, result.method)
            if key in origin:
                raise ValueError(f"method {result.method!r} on {seq.name!r}: given twice ({origin[key]} and {d})")
            origin[key] = d
            out[seq.name][result.method] = result
    return out


class _Log:
    """A Rerun recording stream that remembers on which frames each entity was logged."""

    def __init__(self, rec, fps: float):
        self.rec, self.fps = rec, fps
        self.frames: dict[str, set[int]] = {}

    def static(self, path: str, *archetypes) -> None:
        self.rec.log(path, *archetypes, static=True)
        self.frames.setdefault(path, set())

    def at(self, t: int, path: str, *archetypes) -> None:
        self.rec.set_time("frame", sequence=t)
        self.rec.set_time("time", duration=t / self.fps)
        self.rec.log(path, *archetypes)
        self.frames.setdefault(path, set()).add(t)


def _rgb8(color) -> np.ndarray:
    return (255 * np.asarray(color, np.float64) + 0.5).astype(np.uint8)


def _log_mesh(log: _Log, path: str, vertices: np.ndarray, faces: np.ndarray, color=None,
              vertex_colors: np.ndarray | None = None) -> None:
    """A mesh with static faces and per-frame vertices (T, n, 3), one colour or (T, n, 3) uint8 colours."""
    log.static(path, rr.Mesh3D.from_fields(triangle_indices=faces,
                                           albedo_factor=None if color is None else _rgb8(color)))
    normals = vertex_normals(vertices, faces)
    for t in range(len(vertices)):
        log.at(t, path, rr.Mesh3D.from_fields(vertex_positions=vertices[t], vertex_normals=normals[t],
                                              vertex_colors=None if vertex_colors is None else vertex_colors[t]))


def _log_points(log: _Log, path: str, per_frame: list[np.ndarray], color) -> None:
    """Per-frame (n_t, 3) points; frames without points are logged empty (so nothing stale shows)."""
    log.static(path, rr.Points3D.from_fields(colors=_rgb8(color), radii=_POINT_RADIUS_M))
    for t, points in enumerate(per_frame):
        log.at(t, path, rr.Points3D.from_fields(positions=np.asarray(points, np.float32).reshape(-1, 3)))


def _log_series(log: _Log, path: str, values: np.ndarray, name: str, color) -> None:
    """(T,) per-frame values; NaN frames (no deformed region) are left out."""
    log.static(path, rr.SeriesLines(colors=_rgb8(color), names=name))
    for t, v in enumerate(values):
        if np.isfinite(v):
            log.at(t, path, rr.Scalars(float(v)))


def _labels_on(labels: np.ndarray, model: str, num_vertices: int) -> np.ndarray:
    """(T, V) bool labels carried to the model resolution with ``num_vertices`` vertices."""
    labels = np.asarray(labels, bool)
    if labels.shape[1] == num_vertices:
        return labels
    return transfer_vertex_labels(labels, model_for_vertex_count(model, labels.shape[1]),
                                  model_for_vertex_count(model, num_vertices))


def _log_camera(log: _Log, base: str, seq: Sequence) -> None:
    cam = seq.camera
    c2w = np.linalg.inv(np.asarray(cam.world_to_camera, np.float64))
    log.static(f"{base}/world/camera", rr.Transform3D(translation=c2w[:3, 3], mat3x3=c2w[:3, :3]))
    K = np.asarray(cam.K, np.float64).copy()
    # Rerun puts pixel centres at +0.5 (the image spans [0, W]); ours are at integers (docs/conventions.md).
    K[:2, 2] += 0.5
    image = f"{base}/world/camera/image"
    log.static(image, rr.Pinhole(image_from_camera=K, resolution=[cam.width, cam.height],
                                 camera_xyz=rr.ViewCoordinates.RDF))
    kp_path = f"{image}/keypoints"
    log.static(kp_path, rr.AnnotationContext(rr.ClassDescription(
        info=rr.AnnotationInfo(id=0, label="BODY_25", color=_rgb8(_KEYPOINT_COLOR)),
        keypoint_annotations=[rr.AnnotationInfo(id=k, label=n) for k, n in enumerate(BODY25_NAMES)],
        keypoint_connections=BODY25_LIMBS)))
    keypoints = seq.keypoints_array()
    for t in range(len(seq.frames)):
        log.at(t, image, rr.Image(np.asarray(seq.frames[t].rgb)).compress(jpeg_quality=JPEG_QUALITY))
        kp = keypoints[t]
        seen = np.flatnonzero(kp[:, 2] > 0)
        log.at(t, kp_path, rr.Points2D(kp[seen, :2] + 0.5, class_ids=0, keypoint_ids=seen))


@dataclass
class _Truth:
    """The ground truth the methods are scored against: main joints (T, J, 3), deformed scene (T, N, 3)
    (world frame) and the scene-error colour scale (mm)."""

    joints: np.ndarray
    scene: np.ndarray
    scale_mm: float


def _faces(model: str) -> np.ndarray:
    """(F, 3) faces of body model ``model`` at full resolution (the evaluator poses that one)."""
    return load_body_model(model, "full").faces.cpu().numpy()


def _log_ground_truth(log: _Log, base: str, seq: Sequence) -> _Truth:
    gt, rest, T = seq.gt, np.asarray(seq.scene.vertices, np.float64), len(seq.frames)
    w2c = np.asarray(seq.camera.world_to_camera, np.float64)
    gt_scene = np.asarray(gt.scene_vertices, np.float64)
    undeformed = metrics.scene_deformation_error(np.broadcast_to(rest, gt_scene.shape), gt_scene, rest)
    # The scale spans the deepest ground-truth dent: red means as wrong as ignoring it.
    scale = max(MIN_COLOR_SCALE_MM, float(undeformed.gt_displacement_mm.max()))
    _log_mesh(log, f"{base}/world/gt/scene", gt_scene, seq.scene.faces,
              vertex_colors=error_colors(undeformed.gt_displacement_mm, scale))
    joints, vertices = posed_points(gt.body, "world", w2c)
    _log_mesh(log, f"{base}/world/gt/body", vertices, _faces(gt.body.model), color=_GT_BODY_COLOR)
    body_contact, scene_contact = np.asarray(gt.body_contact, bool), np.asarray(gt.scene_contact, bool)
    _log_points(log, f"{base}/world/gt/contacts", [gt.vertices[t][body_contact[t]] for t in range(T)],
                _GT_CONTACT_COLOR)
    _log_points(log, f"{base}/world/gt/scene_contacts", [gt_scene[t][scene_contact[t]] for t in range(T)],
                _GT_CONTACT_COLOR)
    _log_deformation_series(log, base, "undeformed", undeformed, _UNDEFORMED_COLOR)
    return _Truth(joints=joints, scene=gt_scene, scale_mm=scale)


def _log_method(log: _Log, base: str, seq: Sequence, method: str, result: MethodResult,
                truth: _Truth | None) -> None:
    w2c = np.asarray(seq.camera.world_to_camera, np.float64)
    rest, T, color = np.asarray(seq.scene.vertices, np.float64), len(seq.frames), method_color(method)
    node = f"{base}/world/methods/{_part(method)}"
    joints, vertices = posed_points(result.body, result.coord_frame, w2c)
    _log_mesh(log, f"{node}/body", vertices, _faces(result.body.model), color=color)
    if result.body_contacts is not None:
        contacts = _labels_on(result.body_contacts, result.body.model, vertices.shape[1])
        _log_points(log, f"{node}/contacts", [vertices[t][contacts[t]] for t in range(T)], color)
    if result.hit_points is not None:
        hits = to_world(result.hit_points, result.coord_frame, w2c)
        _log_points(log, f"{node}/hits", [hits[result.hit_frames == t] for t in range(T)], color)
    scene = None if result.scene_vertices is None else to_world(result.scene_vertices, result.coord_frame, w2c)
    if truth is None:
        if scene is not None:
            _log_mesh(log, f"{node}/scene", scene, seq.scene.faces, color=color)
        return
    _log_series(log, f"{base}/plots/pje_mm/{_part(method)}", metrics.pje(joints, truth.joints).per_frame_mm,
                display_name(method), color)
    # Scored like the evaluator: a method without a deformed scene is scored with the rest scene.
    scored = scene if scene is not None else np.broadcast_to(rest, truth.scene.shape)
    deform = metrics.scene_deformation_error(scored, truth.scene, rest)
    _log_deformation_series(log, base, method, deform, color)
    if scene is not None:
        _log_mesh(log, f"{node}/scene", scene, seq.scene.faces,
                  vertex_colors=error_colors(deform.per_vertex_mm, truth.scale_mm))


def _log_sequence(log: _Log, base: str, seq: Sequence, results: dict[str, MethodResult]) -> None:
    """Every entity of one sequence (module docstring) under ``base``."""
    rest = np.asarray(seq.scene.vertices, np.float64)
    log.static(f"{base}/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP)
    _log_camera(log, base, seq)
    label_colors = (255 * colormaps["Pastel1"](np.asarray(seq.scene.labels) % 9)[:, :3]).astype(np.uint8)
    log.static(f"{base}/world/scene/rest", rr.Mesh3D(vertex_positions=rest, triangle_indices=seq.scene.faces,
                                                    vertex_normals=vertex_normals(rest, seq.scene.faces),
                                                    vertex_colors=label_colors))
    truth = _log_ground_truth(log, base, seq) if seq.gt is not None else None
    for method in ordered_methods(results):
        _log_method(log, base, seq, method, results[method], truth)
    _log_info(log, base, seq, results, truth)


def _log_deformation_series(log: _Log, base: str, method: str, deform: metrics.DeformationError, color) -> None:
    err, region = deform.per_vertex_mm, deform.region_mask
    counts = region.sum(1)
    region_mean = np.where(counts > 0, (err * region).sum(1) / np.maximum(counts, 1), np.nan)
    name = display_name(method)
    _log_series(log, f"{base}/plots/deform_err_mm/{_part(method)}", err.mean(1), name, color)
    _log_series(log, f"{base}/plots/deform_err_region_mm/{_part(method)}", region_mean, name, color)


def _log_info(log: _Log, base: str, seq: Sequence, results: dict[str, MethodResult], truth: _Truth | None) -> None:
    lines = [f"# {seq.name}", "", f"{len(seq.frames)} frames at {seq.fps:g} fps; ground truth: "
             f"{'yes' if seq.gt is not None else 'no'}.", "", "Methods: " +
             (", ".join(f"`{m}` ({display_name(m)})" for m in ordered_methods(results)) or "none") + "."]
    if truth is not None:
        lines += ["", f"Scene colours: distance to the ground-truth deformed scene, jet map over 0-{truth.scale_mm:.1f}"
                  " mm (the deepest ground-truth dent); `world/gt/scene` shows the ground-truth displacement."]
    log.static(f"{base}/info", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN))


def _part(name: str) -> str:
    return rr.escape_entity_path_part(name)


def sequence_blueprint(sequences: list[Sequence], methods: dict[str, list[str]]):
    """The default layout: one tab per sequence with the 3D world, the camera and the plots. The methods'
    scenes, and the rest scene where there is ground truth, start hidden: they coincide with the
    ground-truth scene (or the rest scene) outside the dent."""
    tabs = []
    for seq in sequences:
        name, base = seq.name, _part(seq.name)
        hidden = [f"{base}/world/methods/{_part(m)}/scene" for m in methods[name]]
        if seq.gt is not None:
            hidden.append(f"{base}/world/scene/rest")
        tabs.append(rrb.Horizontal(
            rrb.Spatial3DView(origin=f"{base}/world", name="world (z up)",
                              overrides={p: rrb.EntityBehavior(visible=False) for p in hidden}),
            rrb.Vertical(rrb.Spatial2DView(origin=f"{base}/world/camera/image", name="camera"),
                         rrb.TimeSeriesView(origin=f"{base}/plots/pje_mm", name="PJE (mm)"),
                         rrb.TimeSeriesView(origin=f"{base}/plots/deform_err_region_mm",
                                            name="deformation error, region (mm)"),
                         rrb.TextDocumentView(origin=f"{base}/info", name="info")),
            column_shares=[2, 1], name=name))
    return rrb.Blueprint(rrb.Tabs(*tabs), collapse_panels=False)


def write_recording(sequences: list[Sequence], results: dict[str, dict[str, MethodResult]],
                    out: str | Path) -> ViewSummary:
    """Write the Rerun recording of loaded ``sequences`` and their results to ``out`` (.rrd).

    results: {sequence name: {method: MethodResult}} (a sequence may have none). The file is written
    under a temporary name and renamed when complete, so ``out`` is the old file or the new one.
    """
    out = Path(out)
    if out.suffix != ".rrd":
        raise ValueError(f"out: expected a file name ending in .rrd, got {out}")
    names = [seq.name for seq in sequences]
    if len(set(names)) != len(names):
        raise ValueError(f"sequences: expected distinct names, got {names}")
    unknown = sorted(set(results) - set(names))
    if unknown:
        raise ValueError(f"results: of sequence(s) {unknown}, expected only of {names}")
    for seq in sequences:
        for method, res in results.get(seq.name, {}).items():
            if res.sequence != seq.name or len(res.body.pose) != len(seq.frames):
                raise ValueError(f"results[{seq.name!r}][{method!r}]: expected a result of {seq.name!r} with "
                                 f"{len(seq.frames)} frames, got one of {res.sequence!r} with {len(res.body.pose)}")
    tic = time.perf_counter()
    methods = {n: ordered_methods(results.get(n, {})) for n in names}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_sibling(out, "tmp")
    strict = rr.strict_mode()
    rr.set_strict_mode(True)  # a logging error must fail the write, not become a warning
    entities: dict[str, int] = {}
    rec = rr.RecordingStream("mocapdeform", recording_id=uuid.uuid4())
    try:
        rec.save(tmp, default_blueprint=sequence_blueprint(sequences, methods))
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        for seq in sequences:
            log = _Log(rec, seq.fps)
            _log_sequence(log, _part(seq.name), seq, results.get(seq.name, {}))
            entities.update({path: len(frames) for path, frames in log.frames.items()})
        rec.flush()
        rec.disconnect()  # closes the file and writes its footer
        tmp.replace(out)
    except BaseException:
        rec.disconnect()
        tmp.unlink(missing_ok=True)
        raise
    finally:
        rr.set_strict_mode(strict)
    return ViewSummary(path=out, sequences=names, methods=methods, entities=entities,
                       frames={seq.name: len(seq.frames) for seq in sequences}, num_bytes=out.stat().st_size,
                       seconds=time.perf_counter() - tic)


def write_view(data: str | Path, results: list[str | Path] = (), sequence: str | None = None,
               out: str | Path = "view.rrd") -> ViewSummary:
    """Write the Rerun recording of ``data``'s sequences (or of ``sequence``) with the methods' results.

    data: dataset folder, sequence folder or PROX-style recording. results: results folders written by
    ``mcd fit`` (a method's root, or one sequence's folder); a sequence without a method's result shows
    without that method. out: the .rrd file (see :func:`write_recording`).
    Raises ValueError naming the sequence ``data`` lacks, or the results of another dataset (see
    :func:`results_for_sequences`).
    """
    tic = time.perf_counter()
    data = Path(data)
    dirs = iter_sequence_dirs(data)
    prox = reader_config_of(list(results))
    sequences = {d.name: load_sequence(d, prox) for d in select_sequences(dirs, sequence, data)}
    per_seq = results_for_sequences(data, list(results), sequences, [d.name for d in dirs])
    summary = write_recording(list(sequences.values()), per_seq, out)
    summary.seconds = time.perf_counter() - tic
    return summary


def open_viewer(path: str | Path) -> subprocess.Popen:
    """Start the native Rerun viewer on ``path`` (the ``rerun`` command of rerun-sdk), detached."""
    return subprocess.Popen([sys.executable, "-m", "rerun_cli", str(path)], start_new_session=True)
