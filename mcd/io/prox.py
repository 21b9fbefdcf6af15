"""Reader for PROX-style recordings (Hassan et al., ICCV 2019), so real data runs through
the same pipeline as generated sequences. Layout and conventions (docs/dataset-format.md,
"PROX-style", cites the public PROX / POSA code they come from)::

    <root>/recordings/<rec>/Color/<stem>.jpg             colour frames, stored mirrored (Kinect)
    <root>/recordings/<rec>/keypoints/<stem>_keypoints.json  OpenPose BODY_25 of the unmirrored
                                                         frame (or <root>/keypoints/<rec>/)
    <root>/recordings/<rec>/BodyIndexColor/<stem>.png    optional person masks (or BodyIndex/)
    <root>/calibration/Color.json                        {"camera_mtx": 3x3, "k": [k1, k2, p1, p2, k3]}
    <root>/cam2world/<scene>.json                        4x4 camera-to-world
    <root>/scenes/<scene>.ply                            scene mesh, world frame
    <root>/scenes_semantics/<scene>_withlabels.ply       optional PROX-E labels: mpcat40 index
                                                         x 5 in each vertex's red channel
    <root>/scene_semantics/<scene>.npz                   optional, ours: labels, label_names[, deformable]

``<stem>`` is PROX's ``s001_frame_00001__00.00.00.029``: the part after ``__`` is the frame's
time (h.m.s.ms), used as the frame time because real recordings drop frames. ``<scene>`` is the
recording name up to its first '_' (``N3OpenArea_00157_01`` -> ``N3OpenArea``) unless given.
How a recording is read (mirroring, intrinsics, labels, frames) is a :class:`ProxRecordingConfig`;
its defaults are PROX's own choices. The result is a Sequence with gt=None.
"""
from __future__ import annotations

import functools
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from mcd.config import DictConfig, bounds, load_config_file
from mcd.io._checks import check_array, check_intrinsics, check_name, check_rigid, get_field, json_array
from mcd.io._files import WHOLE_FILE, load_npz, read_image, read_json
from mcd.io.dataset import check_frame_times, check_scene
from mcd.io.errors import DatasetFormatError
from mcd.io.lazy import LazyFrames
from mcd.io.openpose import NUM_BODY25, read_frame_keypoints
from mcd.io.structures import CameraInfo, FrameInputs, SceneMesh, Sequence
from mcd.tolerances import CAM2WORLD_REPAIR_TOL, RIGID_TRANSFORM_TOL, SEMANTICS_TRANSFER_DIST

KEYPOINT_SUFFIX = "_keypoints.json"
MASK_FOLDERS = ("BodyIndexColor", "BodyIndex")
COLOR_SUFFIXES = (".jpg", ".png")
#: Mask pixels darker than this are the person for mask_foreground="dark" (Kinect body
#: index: 0-5 = body, 255 = background); brighter ones for "bright".
MASK_THRESHOLD = 128
#: The intrinsics PROX fits with (its cfg_files/PROX.yaml), for its 1920 x 1080 Kinect colour
#: frames, without distortion.
PROX_YAML_INTRINSICS = {"focal_length_x": 1060.53, "focal_length_y": 1060.38,
                        "camera_center_x": 951.30, "camera_center_y": 536.77}
PROX_IMAGE_SIZE = (1920, 1080)
#: Matterport3D's mpcat40 classes by index, the labels of PROX-E's scenes_semantics meshes.
MPCAT40 = (
    "void", "wall", "floor", "chair", "door", "table", "picture", "cabinet", "cushion", "window", "sofa", "bed",
    "curtain", "chest_of_drawers", "plant", "sink", "stairs", "ceiling", "toilet", "stool", "towel", "mirror",
    "tv_monitor", "shower", "column", "bathtub", "counter", "fireplace", "lighting", "beam", "railing", "shelving",
    "blinds", "gym_equipment", "seating", "board_panel", "furniture", "appliances", "clothes", "objects", "misc",
    "unlabeled",
)
#: PROX-E stores a vertex's mpcat40 index times this in its red channel.
MPCAT40_RED_STEP = 5
_TIMESTAMP_RE = re.compile(r"__(\d+)\.(\d{2})\.(\d{2})\.(\d{3})$")


class ProxReadWarning(UserWarning):
    """Something in a PROX recording was accepted after a repair (a rounded cam2world) or will
    keep a method from doing its job (no deformable vertex)."""


@dataclass(frozen=True)
class ProxRecordingConfig(DictConfig):
    """How a PROX-style recording is read; the defaults are PROX's own choices.

    scene_name: the scene files' name; None = the recording name up to its first '_'.
    flip_images: un-mirror the stored colour frames and masks (PROX's Kinect frames are mirrored,
        and their OpenPose keypoints belong to the unmirrored frame, so keypoints are used as stored).
    intrinsics: "prox_config": the focal lengths and centre PROX fits with, no distortion (from
        ``prox_config``, else PROX.yaml's values for 1920 x 1080 frames); "calibration":
        calibration/Color.json's ``camera_mtx`` and distortion ``k``.
    prox_config: a PROX fitting config (YAML with focal_length_x/y, camera_center_x/y).
    deformable_labels: shell patterns of the scene labels that deform (PROX-E mpcat40 names:
        "sofa" and "bed" are MoCapDeform's soft classes), matched case-insensitively.
    semantics: a labels file to use instead of the ones looked for (a PROX-E ``*_withlabels.ply``
        or our ``.npz``).
    image_size: (width, height), needed only without a Color folder.
    mask_foreground: "dark" (Kinect body index, PROX) or "bright" person pixels.
    fps: the nominal frame rate; None = from the frame names' timestamps (1 / their median
        step), 30 without timestamps.
    start, stop, step: frame selection over the sorted frames (None = to the end).
    """

    scene_name: str | None = None
    flip_images: bool = True
    intrinsics: Literal["prox_config", "calibration"] = "prox_config"
    prox_config: str | None = None
    deformable_labels: tuple[str, ...] = ("sofa", "bed")
    semantics: str | None = None
    image_size: tuple[int, int] | None = field(default=None, metadata=bounds(1))
    mask_foreground: Literal["dark", "bright"] = "dark"
    fps: float | None = field(default=None, metadata=bounds(0.0, lo_open=True))
    start: int = field(default=0, metadata=bounds(0))
    stop: int | None = field(default=None, metadata=bounds(0))
    step: int = field(default=1, metadata=bounds(1))


def _keypoint_dir(rec: Path, root: Path) -> Path | None:
    for candidate in (rec / "keypoints", root / "keypoints" / rec.name):
        if candidate.is_dir():
            return candidate
    return None


def is_prox_recording(path: str | os.PathLike, prox_root: str | os.PathLike | None = None) -> bool:
    """True when ``path`` looks like a PROX-style recording folder (keypoints + calibration)."""
    rec = Path(path)
    root = Path(prox_root) if prox_root is not None else rec.parent.parent
    return rec.is_dir() and _keypoint_dir(rec, root) is not None and (root / "calibration" / "Color.json").is_file()


def read_cam2world(path: Path) -> tuple[np.ndarray, float]:
    """A PROX cam2world 4x4 JSON and how far its rotation block was from orthonormal.

    Files rounded to a few decimals miss RIGID_TRANSFORM_TOL; up to CAM2WORLD_REPAIR_TOL the
    rotation is replaced by the nearest one (SVD) and a ProxReadWarning says so.
    """
    src = str(path)
    cam2world = json_array(read_json(path), src, "(top level)", (4, 4))
    R = cam2world[:3, :3]
    err = max(float(np.abs(R @ R.T - np.eye(3)).max()), abs(float(np.linalg.det(R)) - 1.0))
    if RIGID_TRANSFORM_TOL < err <= CAM2WORLD_REPAIR_TOL and np.allclose(cam2world[3], [0, 0, 0, 1]):
        u, _, vt = np.linalg.svd(R)
        cam2world = cam2world.copy()
        cam2world[:3, :3] = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
        warnings.warn(f"{src}: rotation block off orthonormal by {err:.2g} (rounded file?); re-orthonormalised",
                      ProxReadWarning, stacklevel=3)
    check_rigid(cam2world, src, "(top level)", RIGID_TRANSFORM_TOL)
    return cam2world, err


def _prox_config_intrinsics(path: Path | None) -> dict[str, float]:
    if path is None:
        return dict(PROX_YAML_INTRINSICS)
    data = load_config_file(path)
    out = {}
    for key in PROX_YAML_INTRINSICS:
        value = get_field(data, key, str(path))
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
            raise DatasetFormatError(path, key, "a positive number (pixels)", repr(value))
        out[key] = float(value)
    return out


def read_prox_camera(root: Path, scene_name: str, width: int, height: int, cfg: ProxRecordingConfig,
                     image_source: Path) -> tuple[CameraInfo, dict]:
    """CameraInfo of a recording and what was used: intrinsics as ``cfg.intrinsics`` says, and
    the cam2world of its scene. Color.json's ``k`` may hold 4 (k1, k2, p1, p2) or 5 values."""
    calib_json = root / "calibration" / "Color.json"
    src = str(calib_json)
    if cfg.intrinsics == "calibration":
        calib = read_json(calib_json)
        K = json_array(get_field(calib, "camera_mtx", src), src, "camera_mtx", (3, 3))
        check_intrinsics(K, src, "camera_mtx")
        k = get_field(calib, "k", src)
        n = len(k) if isinstance(k, list) else None
        if n not in (4, 5):
            raise DatasetFormatError(src, "k", "a list of 4 or 5 distortion values (k1, k2, p1, p2[, k3])",
                                     f"{n} values" if n is not None else repr(k)[:60])
        dist = np.zeros(5)
        dist[:n] = json_array(k, src, "k", (n,))
        used = {"intrinsics": "calibration", "file": src}
    else:
        config_path = Path(cfg.prox_config) if cfg.prox_config is not None else None
        if config_path is None and (width, height) != PROX_IMAGE_SIZE:
            raise DatasetFormatError(
                image_source, "image", f"PROX's {PROX_IMAGE_SIZE[0]}x{PROX_IMAGE_SIZE[1]} Kinect frames for "
                "PROX.yaml's intrinsics (else give a prox_config, or intrinsics 'calibration')",
                f"size {(width, height)}")
        f = _prox_config_intrinsics(config_path)
        K = np.array([[f["focal_length_x"], 0.0, f["camera_center_x"]],
                      [0.0, f["focal_length_y"], f["camera_center_y"]], [0.0, 0.0, 1.0]])
        dist = np.zeros(5)
        used = {"intrinsics": "prox_config", "file": str(config_path) if config_path else "PROX.yaml (built in)"}
    cam2world, err = read_cam2world(root / "cam2world" / f"{scene_name}.json")
    used["cam2world_orthonormality_error"] = err
    camera = CameraInfo(K=K, dist=dist, world_to_camera=np.linalg.inv(cam2world), width=width, height=height)
    return camera, used


def scan_parts(vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(N,) int32 part ids of a scan: the connected components of its faces, coincident vertices of
    the same label (N,) joined first (``clean_mesh``'s merge), so that a crack does not split an
    object and a sofa resting on the floor is not joined to it."""
    from scipy.sparse.csgraph import connected_components

    from mcd.geometry.mesh import clean_mesh, vertex_adjacency

    merged = clean_mesh(vertices, faces, drop_unreferenced=False, groups=labels).vertex_map  # no -1: all kept
    adj = vertex_adjacency(merged[faces], int(merged.max()) + 1)
    return connected_components(adj, directed=False)[1][merged].astype(np.int32)


def load_mesh_file(path: Path, what: str):
    """A triangle mesh file (PLY/OBJ, vertex order kept) read with trimesh; DatasetFormatError naming
    the file and ``what`` it should be when it is missing or unreadable."""
    import trimesh

    if not path.is_file():
        raise DatasetFormatError(path, WHOLE_FILE, f"an existing {what} file (PLY or OBJ)", "no such file")
    try:
        return trimesh.load(path, process=False, force="mesh")
    except Exception as e:  # trimesh raises many types for malformed files
        raise DatasetFormatError(path, WHOLE_FILE, "a readable triangle mesh", f"{type(e).__name__}: {e}") from None


def read_proxe_labels(path: Path, vertices: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """(N,) int32 mpcat40 labels of the scene ``vertices`` (N, 3) from a PROX-E semantics mesh.

    The label of a semantics vertex is its red channel / MPCAT40_RED_STEP. PROX-E's meshes share
    the scans' coordinates but not always their vertices, so each scene vertex takes the label of
    the nearest semantics vertex within SEMANTICS_TRANSFER_DIST ("void" farther away).
    """
    from scipy.spatial import cKDTree

    mesh = load_mesh_file(path, "semantics mesh")
    if getattr(mesh.visual, "kind", None) != "vertex":
        raise DatasetFormatError(path, "vertex colors", "per-vertex colours (red = mpcat40 index x 5)", "none")
    red = np.asarray(mesh.visual.vertex_colors)[:, 0].astype(np.int64)
    index = np.rint(red / MPCAT40_RED_STEP).astype(np.int64)
    bad = np.flatnonzero(index >= len(MPCAT40))
    if bad.size:
        raise DatasetFormatError(path, f"vertex {bad[0]} red", f"an mpcat40 index x {MPCAT40_RED_STEP} "
                                 f"(at most {MPCAT40_RED_STEP * (len(MPCAT40) - 1)})", str(red[bad[0]]))
    dist, nearest = cKDTree(np.asarray(mesh.vertices, np.float64)).query(vertices, distance_upper_bound=SEMANTICS_TRANSFER_DIST)
    found = np.isfinite(dist)
    labels = np.zeros(len(vertices), np.int32)
    labels[found] = index[nearest[found]]
    return labels, list(MPCAT40)


def _read_npz_labels(path: Path, n: int) -> tuple[np.ndarray, list[str], np.ndarray, np.ndarray | None]:
    src = str(path)
    data = load_npz(path, ("labels", "label_names"), ("deformable", "part_ids"))
    labels = check_array(data["labels"], src, "labels", ("N",), {"N": n}, kinds="iu").astype(np.int32)
    names = data["label_names"]
    if names.ndim != 1 or names.dtype.kind != "U":
        raise DatasetFormatError(src, "label_names", "a (L,) str array", f"shape {names.shape} dtype {names.dtype}")
    marked = (check_array(data["deformable"], src, "deformable", ("N",), {"N": n}, dtype=np.bool_)
              if "deformable" in data else np.zeros(n, bool))
    parts = (check_array(data["part_ids"], src, "part_ids", ("N",), {"N": n}, kinds="iu").astype(np.int32)
             if "part_ids" in data else None)
    return labels, [str(x) for x in names], marked, parts


def read_prox_scene(
    ply_path: Path, semantics_path: Path | None = None, deformable_labels: tuple[str, ...] = ()
) -> SceneMesh:
    """Scene mesh (vertex order kept) with labels and deformable flags.

    semantics_path: a PROX-E ``.ply`` (see ``read_proxe_labels``) or our ``.npz`` holding
    ``labels`` (N,) int, ``label_names`` (L,) str and optionally ``deformable`` (N,) bool and
    ``part_ids`` (N,) int; None: every vertex "unknown". A vertex is deformable when the npz marks
    it or its label matches a pattern of ``deformable_labels``. part_ids: the npz's, else ``scan_parts``.
    A scene where nothing is deformable gets a ProxReadWarning: the deforming methods leave it as it is.
    """
    from mcd.stages.deformable import LabelSegmenter

    mesh = load_mesh_file(ply_path, "scene mesh")
    vertices = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64).reshape(-1, 3)
    if len(vertices) == 0 or len(faces) == 0:
        raise DatasetFormatError(
            ply_path, "face", "a mesh with vertices and triangles", f"{len(vertices)} vertices, {len(faces)} faces"
        )
    n = len(vertices)
    marked, parts = np.zeros(n, bool), None
    if semantics_path is None:
        labels, names = np.zeros(n, np.int32), ["unknown"]
    elif semantics_path.suffix.lower() == ".npz":
        labels, names, marked, parts = _read_npz_labels(semantics_path, n)
    else:
        labels, names = read_proxe_labels(semantics_path, vertices)
    scene = SceneMesh(vertices=vertices, faces=faces, labels=labels, label_names=names, deformable=marked,
                      part_ids=parts if parts is not None else scan_parts(vertices, faces, labels))
    if deformable_labels:
        scene.deformable = marked | LabelSegmenter(tuple(deformable_labels)).deformable_mask(scene)
    check_scene(scene, str(semantics_path or ply_path), {}, prefix="")
    if not scene.deformable.any():
        present = sorted({names[i] for i in np.unique(labels)})
        warnings.warn(f"{ply_path}: no vertex is deformable (labels {present}, deformable_labels "
                      f"{list(deformable_labels)}, semantics {semantics_path or 'none'}); methods that deform "
                      "the scene will leave it as it is", ProxReadWarning, stacklevel=2)
    return scene


def semantics_file(root: Path, scene_name: str) -> Path | None:
    """The labels file of a scene: our exact ``scene_semantics/<scene>.npz`` (``mcd export`` writes
    it beside PROX-E's), else PROX-E's ``scenes_semantics/<scene>_withlabels.ply``; None when neither."""
    for path in (root / "scene_semantics" / f"{scene_name}.npz",
                 root / "scenes_semantics" / f"{scene_name}_withlabels.ply"):
        if path.is_file():
            return path
    return None


def frame_time(stem: str) -> float | None:
    """Seconds encoded in a PROX frame name (``s001_frame_00001__00.00.00.029`` -> 0.029), or None."""
    m = _TIMESTAMP_RE.search(stem)
    if m is None:
        return None
    h, mi, sec, ms = (int(g) for g in m.groups())
    return 3600.0 * h + 60.0 * mi + sec + ms / 1000.0


def _frame_times(stems: list[str], source: Path) -> np.ndarray | None:
    times = [frame_time(s) for s in stems]
    if any(t is None for t in times):
        return None
    return check_frame_times(np.asarray(times) - times[0], str(source), "frame names (timestamps)", len(stems))


def nominal_fps(times: np.ndarray | None) -> float:
    """The frame rate of frame times (T,) s that may skip frames: the median step gives the period,
    every step is rounded to a whole number of periods, and fps = periods / elapsed time (so that
    millisecond names of 30 fps frames give 30, not 1 / 0.033). 30 without times or with one frame."""
    if times is None or len(times) < 2:
        return 30.0
    steps = np.diff(times)
    periods = np.maximum(np.rint(steps / np.median(steps)), 1.0)
    return float(periods.sum() / (times[-1] - times[0]))


def _load_prox_frame(
    color_files: list[Path] | None, mask_files: list[Path | None] | None, keypoints: np.ndarray,
    width: int, height: int, flip: bool, bright: bool, t: int,
) -> FrameInputs:
    dims = {"H": height, "W": width}
    if color_files is not None:
        rgb = check_array(read_image(color_files[t]), str(color_files[t]), "image", ("H", "W", 3), dims, dtype=np.uint8)
    else:
        rgb = np.zeros((height, width, 3), np.uint8)
    path = mask_files[t] if mask_files is not None else None
    if path is not None:
        mask = check_array(read_image(path), str(path), "image", ("H", "W"), dims, kinds="u")
        person = mask >= MASK_THRESHOLD if bright else mask < MASK_THRESHOLD
    else:
        person = np.ones((height, width), bool)  # no mask: every pixel may show the person
    if flip:
        rgb, person = rgb[:, ::-1].copy(), person[:, ::-1].copy()
    return FrameInputs(rgb=rgb, depth=np.zeros((height, width), np.float32), person_mask=person,
                       occluder_mask=np.zeros((height, width), bool), keypoints=keypoints[t])


def _list_frames(rec: Path, kp_dir: Path, cfg: ProxRecordingConfig) -> tuple[list[str], list[Path] | None]:
    """Frame stems (from Color/ as PROX lists them, else from the keypoint files) and colour files."""
    color_dir = rec / "Color"
    if color_dir.is_dir():
        files = sorted(p for p in color_dir.iterdir() if p.suffix.lower() in COLOR_SUFFIXES and not p.name.startswith("."))
        files = files[cfg.start:cfg.stop:cfg.step]
        if not files:
            raise DatasetFormatError(color_dir, WHOLE_FILE, "colour frames (*.jpg/*.png, after start/stop/step)", "none")
        return [p.stem for p in files], files
    kp_files = sorted(kp_dir.glob(f"*{KEYPOINT_SUFFIX}"))[cfg.start:cfg.stop:cfg.step]
    if not kp_files:
        raise DatasetFormatError(kp_dir, WHOLE_FILE, f"*{KEYPOINT_SUFFIX} files (after start/stop/step)", "none")
    return [p.name[: -len(KEYPOINT_SUFFIX)] for p in kp_files], None


def read_prox_recording(
    recording_dir: str | os.PathLike,
    config: ProxRecordingConfig | None = None,
    *,
    prox_root: str | os.PathLike | None = None,
    load_frames: bool | Literal["lazy"] = "lazy",
) -> Sequence:
    """Read a PROX-style recording folder into a Sequence (gt=None).

    config: how to read it (default: PROX's conventions, ``ProxRecordingConfig``).
    prox_root: the folder holding calibration/, cam2world/, scenes/ (default: two levels up).
    load_frames: "lazy" (default; decode a frame's images on access) or True.

    Frames are the Color folder's images (PROX lists them so), or the keypoint files without
    one. What a frame lacks is flagged in ``Sequence.frame_flags`` and the frame kept: a missing
    keypoint file reads as nobody detected (``missing_keypoints_file``), a missing mask as every
    pixel possibly the person (``missing_image_file``), a confident keypoint outside the image is
    dropped (``keypoints_outside_image``). Without a Color folder frames get black RGB; depth is
    all 0 (PROX depth is in the depth camera, not registered to colour); occluder masks are all
    False. Raises DatasetFormatError naming the file and field.
    """
    cfg = ProxRecordingConfig() if config is None else config
    if not isinstance(cfg, ProxRecordingConfig):
        raise TypeError(f"config: expected a ProxRecordingConfig, got {type(cfg).__name__}")
    if load_frames is not True and load_frames != "lazy":
        raise ValueError(f"load_frames: expected True or 'lazy', got {load_frames!r}")
    rec = Path(recording_dir)
    if not rec.is_dir():
        raise DatasetFormatError(rec, WHOLE_FILE, "a PROX recording folder", "no such directory")
    root = Path(prox_root) if prox_root is not None else rec.parent.parent
    name = check_name(rec.name, str(rec), "(recording folder name)")
    scene_name = cfg.scene_name or name.split("_")[0]

    kp_dir = _keypoint_dir(rec, root)
    if kp_dir is None:
        raise DatasetFormatError(rec / "keypoints", WHOLE_FILE,
                                 f"a keypoints folder (here or {root / 'keypoints' / name})", "no such directory")
    stems, color_files = _list_frames(rec, kp_dir, cfg)
    if color_files is not None:
        h, w = read_image(color_files[0]).shape[:2]
        if cfg.image_size is not None and tuple(cfg.image_size) != (w, h):
            raise DatasetFormatError(color_files[0], "image", f"size {tuple(cfg.image_size)} (image_size)", f"size {(w, h)}")
        size_source = color_files[0]
    elif cfg.image_size is not None:
        w, h = (int(v) for v in cfg.image_size)
        size_source = rec
    else:
        raise DatasetFormatError(rec / "Color", WHOLE_FILE, "a Color folder, or image_size=(width, height)", "neither")

    flags: dict[int, list[str]] = {}
    mask_dir = next((rec / m for m in MASK_FOLDERS if (rec / m).is_dir()), None)
    mask_files = None
    if mask_dir is not None:
        mask_files = [mask_dir / f"{s}.png" if (mask_dir / f"{s}.png").is_file() else None for s in stems]
        for t in (t for t, p in enumerate(mask_files) if p is None):
            flags.setdefault(t, []).append("missing_image_file")
        first = next((p for p in mask_files if p is not None), None)
        if first is not None:
            mh, mw = read_image(first).shape[:2]
            if (mw, mh) != (w, h):
                raise DatasetFormatError(
                    first, "image", f"the colour image size {(w, h)} (a colour-registered mask)", f"size {(mw, mh)}")

    camera, camera_used = read_prox_camera(root, scene_name, w, h, cfg, size_source)
    semantics = Path(cfg.semantics) if cfg.semantics is not None else semantics_file(root, scene_name)
    scene = read_prox_scene(root / "scenes" / f"{scene_name}.ply", semantics, cfg.deformable_labels)
    if cfg.deformable_labels != ProxRecordingConfig.deformable_labels:  # the user's: a typo should show
        from mcd.stages.deformable import LabelSegmenter

        unmatched = [p for p in cfg.deformable_labels if not LabelSegmenter((p,)).deformable_mask(scene).any()]
        if unmatched:
            warnings.warn(f"{scene_name}: deformable_labels {unmatched} match no vertex's label", ProxReadWarning,
                          stacklevel=2)

    keypoints = np.zeros((len(stems), NUM_BODY25, 3), np.float32)
    for t, stem in enumerate(stems):
        path = kp_dir / f"{stem}{KEYPOINT_SUFFIX}"
        if not path.is_file():
            flags.setdefault(t, []).append("missing_keypoints_file")
            continue
        read = read_frame_keypoints(path, (w, h))
        keypoints[t] = read.keypoints
        flags.setdefault(t, []).extend(read.flags)
    if all("missing_keypoints_file" in flags.get(t, ()) for t in range(len(stems))):
        raise DatasetFormatError(kp_dir, WHOLE_FILE, f"a <frame>{KEYPOINT_SUFFIX} for some frame", "none for any frame")
    times = _frame_times(stems, rec / "Color" if color_files is not None else kp_dir)
    fps = cfg.fps if cfg.fps is not None else nominal_fps(times)
    loader = functools.partial(_load_prox_frame, color_files, mask_files, keypoints, w, h, cfg.flip_images,
                               cfg.mask_foreground == "bright")
    frames = LazyFrames(loader, keypoints) if load_frames == "lazy" else [loader(t) for t in range(len(stems))]
    meta = {
        "source": "prox", "recording": name, "scene": scene_name, "prox_root": str(root), "frame_stems": stems,
        "has_rgb": color_files is not None, "has_person_mask": mask_files is not None,
        "mask_folder": mask_dir.name if mask_dir is not None else None, "flip_images": cfg.flip_images,
        "camera": camera_used, "semantics": str(semantics) if semantics is not None else None,
        "deformable_vertices": int(scene.deformable.sum()),
    }
    return Sequence(name=name, scene=scene, camera=camera, frames=frames, fps=float(fps), gt=None, meta=meta,
                    frame_times=times, frame_flags={t: sorted(set(v)) for t, v in flags.items() if v})
