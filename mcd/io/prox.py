"""Reader for PROX-style recordings (Hassan et al., ICCV 2019), so real data runs through
the same pipeline as generated sequences. Layout (docs/dataset-format.md, "PROX-style")::

    <root>/recordings/<rec>/keypoints/*_keypoints.json   OpenPose BODY_25 per frame (or
                                                         <root>/keypoints/<rec>/)
    <root>/recordings/<rec>/Color/<stem>.jpg             optional colour frames
    <root>/recordings/<rec>/BodyIndexColor/<stem>.png    optional person masks (or BodyIndex/)
    <root>/calibration/Color.json                        {"camera_mtx": 3x3, "k": [k1, k2, p1, p2, k3]}
    <root>/cam2world/<scene>.json                        4x4 camera-to-world
    <root>/scenes/<scene>.ply                            scene mesh, world frame
    <root>/scene_semantics/<scene>.npz                   optional: labels, label_names[, deformable]

``<scene>`` is the recording name up to its first '_' (``N3OpenArea_00157_01`` ->
``N3OpenArea``) unless given. The result is a Sequence with gt=None.
"""
from __future__ import annotations

import functools
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Literal

import numpy as np

from mcd.io._checks import check_array, check_intrinsics, check_name, check_rigid, get_field, json_array
from mcd.io._files import WHOLE_FILE, load_npz, read_image, read_json
from mcd.io.dataset import check_scene
from mcd.io.errors import DatasetFormatError
from mcd.io.lazy import LazyFrames
from mcd.io.openpose import read_openpose_json
from mcd.io.structures import CameraInfo, FrameInputs, SceneMesh, Sequence
from mcd.tolerances import RIGID_TRANSFORM_TOL

KEYPOINT_SUFFIX = "_keypoints.json"
MASK_FOLDERS = ("BodyIndexColor", "BodyIndex")
COLOR_SUFFIXES = (".jpg", ".png")
#: Mask pixels darker than this are the person for mask_foreground="dark" (Kinect body
#: index: 0-5 = body, 255 = background); brighter ones for "bright".
MASK_THRESHOLD = 128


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


def read_prox_camera(calibration_json: Path, cam2world_json: Path, width: int, height: int) -> CameraInfo:
    """CameraInfo from PROX's Color.json (``camera_mtx``, ``k``) and a cam2world 4x4 JSON.

    ``k`` may hold 4 (k1, k2, p1, p2) or 5 (k1, k2, p1, p2, k3) values; k3 defaults to 0.
    """
    src = str(calibration_json)
    calib = read_json(calibration_json)
    K = json_array(get_field(calib, "camera_mtx", src), src, "camera_mtx", (3, 3))
    check_intrinsics(K, src, "camera_mtx")
    k = get_field(calib, "k", src)
    n = len(k) if isinstance(k, list) else None
    if n not in (4, 5):
        raise DatasetFormatError(src, "k", "a list of 4 or 5 distortion values (k1, k2, p1, p2[, k3])",
                                 f"{n} values" if n is not None else repr(k)[:60])
    dist = np.zeros(5)
    dist[:n] = json_array(k, src, "k", (n,))
    src2 = str(cam2world_json)
    cam2world = json_array(read_json(cam2world_json), src2, "(top level)", (4, 4))
    check_rigid(cam2world, src2, "(top level)", RIGID_TRANSFORM_TOL)
    return CameraInfo(K=K, dist=dist, world_to_camera=np.linalg.inv(cam2world), width=width, height=height)


def _connected_components(num_vertices: int, faces: np.ndarray) -> np.ndarray:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    edges = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    adj = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(num_vertices, num_vertices))
    return connected_components(adj, directed=False)[1].astype(np.int32)


def read_prox_scene(
    ply_path: Path, semantics_path: Path | None = None, deformable_labels: Iterable[str] = ()
) -> SceneMesh:
    """Scene mesh (vertex order kept) with labels and deformable flags.

    Without a semantics file every vertex is labelled "unknown" and rigid. A semantics npz
    holds ``labels`` (N,) int, ``label_names`` (L,) str and optionally ``deformable`` (N,) bool.
    A vertex is deformable when the file marks it or its label is in ``deformable_labels``.
    part_ids are the mesh's connected components.
    """
    import trimesh

    if not ply_path.is_file():
        raise DatasetFormatError(ply_path, WHOLE_FILE, "an existing scene mesh (.ply)", "no such file")
    try:
        mesh = trimesh.load(ply_path, process=False, force="mesh")
    except Exception as e:  # trimesh raises many types for malformed files
        raise DatasetFormatError(ply_path, WHOLE_FILE, "a readable triangle mesh", f"{type(e).__name__}: {e}") from None
    vertices = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64).reshape(-1, 3)
    if len(vertices) == 0 or len(faces) == 0:
        raise DatasetFormatError(
            ply_path, "face", "a mesh with vertices and triangles", f"{len(vertices)} vertices, {len(faces)} faces"
        )
    n = len(vertices)
    if semantics_path is not None:
        src = str(semantics_path)
        data = load_npz(semantics_path, ("labels", "label_names"), ("deformable",))
        labels = check_array(data["labels"], src, "labels", ("N",), {"N": n}, kinds="iu").astype(np.int32)
        names = data["label_names"]
        if names.ndim != 1 or names.dtype.kind != "U":
            raise DatasetFormatError(src, "label_names", "a (L,) str array", f"shape {names.shape} dtype {names.dtype}")
        names = [str(x) for x in names]
        marked = (check_array(data["deformable"], src, "deformable", ("N",), {"N": n}, dtype=np.bool_)
                  if "deformable" in data else np.zeros(n, bool))
    else:
        labels, names, marked = np.zeros(n, np.int32), ["unknown"], np.zeros(n, bool)
    wanted = list(deformable_labels)
    unknown = [w for w in wanted if w not in names]
    if unknown:
        raise ValueError(f"deformable_labels: {unknown} are not labels of {ply_path.name} (labels: {names})")
    deformable = marked | np.isin(labels, [names.index(w) for w in wanted])
    scene = SceneMesh(vertices=vertices, faces=faces, labels=labels, label_names=names, deformable=deformable,
                      part_ids=_connected_components(n, faces))
    check_scene(scene, str(semantics_path or ply_path), {}, prefix="")
    return scene


def _frame_file(folder: Path, stem: str, suffixes: tuple[str, ...]) -> Path:
    for suffix in suffixes:
        path = folder / f"{stem}{suffix}"
        if path.is_file():
            return path
    raise DatasetFormatError(folder / f"{stem}{suffixes[0]}", WHOLE_FILE,
                             f"a file for frame {stem} (the folder exists, so every frame needs one)", "no such file")


def _load_prox_frame(
    color_files: list[Path] | None, mask_files: list[Path] | None, keypoints: np.ndarray,
    width: int, height: int, flip: bool, bright: bool, t: int,
) -> FrameInputs:
    dims = {"H": height, "W": width}
    if color_files is not None:
        rgb = check_array(read_image(color_files[t]), str(color_files[t]), "image", ("H", "W", 3), dims, dtype=np.uint8)
    else:
        rgb = np.zeros((height, width, 3), np.uint8)
    if mask_files is not None:
        path = mask_files[t]
        mask = check_array(read_image(path), str(path), "image", ("H", "W"), dims, kinds="u")
        person = mask >= MASK_THRESHOLD if bright else mask < MASK_THRESHOLD
    else:
        person = np.ones((height, width), bool)  # no mask: every pixel may show the person
    if flip:
        rgb, person = rgb[:, ::-1].copy(), person[:, ::-1].copy()
    return FrameInputs(rgb=rgb, depth=np.zeros((height, width), np.float32), person_mask=person,
                       occluder_mask=np.zeros((height, width), bool), keypoints=keypoints[t])


def read_prox_recording(
    recording_dir: str | os.PathLike,
    *,
    prox_root: str | os.PathLike | None = None,
    scene_name: str | None = None,
    deformable_labels: Iterable[str] = (),
    semantics_path: str | os.PathLike | None = None,
    image_size: tuple[int, int] | None = None,
    flip_images: bool = False,
    mask_foreground: Literal["dark", "bright"] = "dark",
    fps: float = 30.0,
    start: int = 0,
    stop: int | None = None,
    step: int = 1,
    load_frames: bool | Literal["lazy"] = "lazy",
) -> Sequence:
    """Read a PROX-style recording folder into a Sequence (gt=None).

    prox_root: the folder holding calibration/, cam2world/, scenes/ (default: two levels up).
    scene_name: default the recording name up to its first '_'.
    deformable_labels / semantics_path: see ``read_prox_scene`` (default semantics file:
        <root>/scene_semantics/<scene>.npz when it exists).
    image_size: (width, height); needed only when there is no Color folder.
    flip_images: mirror colour frames and masks horizontally (PROX's Kinect frames are stored
        mirrored; PROX's own fitting configs set flip=True). Keypoints are used as stored.
    mask_foreground: "dark" (Kinect body index, PROX) or "bright" person pixels.
    start, stop, step: frame selection over the sorted keypoint files.
    load_frames: "lazy" (default; decode a frame's images on access) or True.

    Frames without a Color folder get black RGB; without masks an all-True person mask;
    depth is all 0 (PROX depth is in the depth camera, not registered to colour); occluder
    masks are all False. Raises DatasetFormatError naming the file and field.
    """
    if load_frames is not True and load_frames != "lazy":
        raise ValueError(f"load_frames: expected True or 'lazy', got {load_frames!r}")
    if mask_foreground not in ("dark", "bright"):
        raise ValueError(f"mask_foreground: expected 'dark' or 'bright', got {mask_foreground!r}")
    rec = Path(recording_dir)
    if not rec.is_dir():
        raise DatasetFormatError(rec, WHOLE_FILE, "a PROX recording folder", "no such directory")
    root = Path(prox_root) if prox_root is not None else rec.parent.parent
    name = check_name(rec.name, str(rec), "(recording folder name)")
    scene_name = scene_name or name.split("_")[0]

    kp_dir = _keypoint_dir(rec, root)
    if kp_dir is None:
        raise DatasetFormatError(rec / "keypoints", WHOLE_FILE,
                                 f"a keypoints folder (here or {root / 'keypoints' / name})", "no such directory")
    kp_files = sorted(kp_dir.glob(f"*{KEYPOINT_SUFFIX}"))[start:stop:step]
    if not kp_files:
        raise DatasetFormatError(kp_dir, WHOLE_FILE, f"*{KEYPOINT_SUFFIX} files (after start/stop/step)", "none")
    stems = [p.name[: -len(KEYPOINT_SUFFIX)] for p in kp_files]

    color_dir = rec / "Color"
    color_files = [_frame_file(color_dir, s, COLOR_SUFFIXES) for s in stems] if color_dir.is_dir() else None
    if color_files is not None:
        h, w = read_image(color_files[0]).shape[:2]
        if image_size is not None and tuple(image_size) != (w, h):
            raise DatasetFormatError(
                color_files[0], "image", f"size {tuple(image_size)} (image_size)", f"size {(w, h)}"
            )
    elif image_size is not None:
        w, h = (int(v) for v in image_size)
    else:
        raise DatasetFormatError(color_dir, WHOLE_FILE, "a Color folder, or image_size=(width, height)", "neither")

    mask_dir = next((rec / m for m in MASK_FOLDERS if (rec / m).is_dir()), None)
    mask_files = [_frame_file(mask_dir, s, (".png",)) for s in stems] if mask_dir is not None else None
    if mask_files is not None:
        mh, mw = read_image(mask_files[0]).shape[:2]
        if (mw, mh) != (w, h):
            raise DatasetFormatError(
                mask_files[0], "image", f"the colour image size {(w, h)} (a colour-registered mask)", f"size {(mw, mh)}"
            )

    camera = read_prox_camera(root / "calibration" / "Color.json", root / "cam2world" / f"{scene_name}.json", w, h)
    if semantics_path is None and (root / "scene_semantics" / f"{scene_name}.npz").is_file():
        semantics_path = root / "scene_semantics" / f"{scene_name}.npz"
    scene = read_prox_scene(root / "scenes" / f"{scene_name}.ply",
                            Path(semantics_path) if semantics_path is not None else None, deformable_labels)

    keypoints = np.stack([read_openpose_json(p, image_size=(w, h)) for p in kp_files])
    loader = functools.partial(_load_prox_frame, color_files, mask_files, keypoints, w, h, flip_images,
                               mask_foreground == "bright")
    frames = LazyFrames(loader, keypoints) if load_frames == "lazy" else [loader(t) for t in range(len(stems))]
    meta = {
        "source": "prox", "recording": name, "scene": scene_name, "prox_root": str(root), "frame_stems": stems,
        "has_rgb": color_files is not None, "has_person_mask": mask_files is not None,
        "mask_folder": mask_dir.name if mask_dir is not None else None, "flip_images": flip_images,
    }
    return Sequence(name=name, scene=scene, camera=camera, frames=frames, fps=float(fps), gt=None, meta=meta)
