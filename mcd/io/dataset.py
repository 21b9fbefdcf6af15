"""Dataset format v1: writer, validating reader and dataset manifest (docs/dataset-format.md).

A dataset root holds ``dataset.json`` and one folder per sequence::

    <root>/dataset.json
    <root>/<name>/sequence.json          header: version, fps, T, camera, scene sizes, meta
    <root>/<name>/scene.npz              rest scene mesh, labels, deformable flags, part ids
    <root>/<name>/scene.ply              viewing copy of the mesh (not read back)
    <root>/<name>/frames/000000_{rgb,depth,mask,occluder}.png, 000000_keypoints.json
    <root>/<name>/gt/body_params.npz, arrays.npz, certificates.json, sim_meta.json

A sequence folder is written into a hidden temporary sibling and renamed into place, so it
either exists complete or not at all. Every read problem is a DatasetFormatError naming the
file, the field, what was expected and what was found.
"""
from __future__ import annotations

import colorsys
import functools
from collections import Counter
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from mcd.io._checks import (
    TOP_LEVEL, ArraySpec, check_array, check_arrays, check_format_version, check_index_range, check_intrinsics,
    check_name, check_rigid, get_field, json_array, json_positive, json_type, read_json_object,
)
from mcd.io._files import (
    WHOLE_FILE, atomic_directory, is_temporary, load_npz, read_image, read_json, save_npz, to_jsonable,
    write_image, write_json, atomic_write_bytes,
)
from mcd.io.body_params import check_body_params, read_body_params
from mcd.io.errors import DatasetFormatError
from mcd.io.lazy import LazyFrames
from mcd.io.openpose import NUM_BODY25, read_frame_keypoints, validate_keypoints, write_openpose_json
from mcd.io.structures import (
    FORMAT_VERSION, CameraInfo, FrameInputs, GroundTruth, SceneMesh, Sequence,
)
from mcd.io.versions import package_versions
from mcd.tolerances import RIGID_TRANSFORM_TOL

DATASET_JSON = "dataset.json"
SEQUENCE_JSON = "sequence.json"
SCENE_NPZ = "scene.npz"
SCENE_PLY = "scene.ply"
FRAMES_DIR = "frames"
GT_DIR = "gt"
GT_BODY_PARAMS = "body_params.npz"
GT_ARRAYS = "arrays.npz"
GT_CERTIFICATES = "certificates.json"
GT_SIM_META = "sim_meta.json"
FRAME_SUFFIXES = ("rgb.png", "depth.png", "mask.png", "occluder.png", "keypoints.json")
#: Depth is stored as 16-bit PNG in millimetres: 0 = no surface, at most 65.535 m.
DEPTH_SCALE_M = 1e-3
DEPTH_MAX_M = 65535 * DEPTH_SCALE_M

_FRAME_RE = re.compile(r"^(\d{6})_(.+)$")

SCENE_SPECS = (
    ArraySpec("vertices", ("N", 3), np.float64, "fiu"),
    ArraySpec("faces", ("F", 3), np.int64, "iu"),
    ArraySpec("labels", ("N",), np.int32, "iu"),
    ArraySpec("deformable", ("N",), np.bool_, "b"),
    ArraySpec("part_ids", ("N",), np.int32, "iu"),
)
# Keys of gt/arrays.npz are the GroundTruth field names.
GT_SPECS = (
    ArraySpec("joints", ("T", "J", 3), np.float32, "fiu"),
    ArraySpec("vertices", ("T", "V", 3), np.float32, "fiu"),
    ArraySpec("scene_vertices", ("T", "N", 3), np.float32, "fiu"),
    ArraySpec("body_contact", ("T", "V"), np.bool_, "b"),
    ArraySpec("scene_contact", ("T", "N"), np.bool_, "b"),
    ArraySpec("contact_forces", ("T",), np.float64, "fiu"),
    ArraySpec("occlusion_fraction", ("T",), np.float64, "fiu", optional=True),
)


def frame_path(seq_dir: str | os.PathLike, t: int, suffix: str) -> Path:
    """Path of frame ``t``'s file with ``suffix`` (one of FRAME_SUFFIXES)."""
    return Path(seq_dir) / FRAMES_DIR / f"{t:06d}_{suffix}"


# ----------------------------------------------------------------------------- shared checks


def check_scene(scene: SceneMesh, source: str, dims: dict[str, int], prefix: str = "scene.") -> dict[str, np.ndarray]:
    """Validate an in-memory SceneMesh (binding N, F); return the scene.npz arrays."""
    if not isinstance(scene, SceneMesh):
        raise DatasetFormatError(source, prefix.rstrip("."), "a SceneMesh", type(scene).__name__)
    arrays = check_arrays(vars(scene), SCENE_SPECS, source, dims, strict=False, prefix=prefix)
    names = scene.label_names
    if not isinstance(names, (list, tuple)) or not all(isinstance(n, str) and n for n in names):
        raise DatasetFormatError(source, prefix + "label_names", "a list of non-empty strings", repr(names)[:80])
    arrays["label_names"] = np.array(list(names), dtype=str) if names else np.zeros(0, "<U1")
    _check_scene_values(arrays, source, dims, prefix)
    return arrays


def _check_scene_values(arrays: dict[str, np.ndarray], source: str, dims: dict[str, int], prefix: str) -> None:
    check_index_range(arrays["faces"], source, prefix + "faces", dims["N"], "vertex indices")
    check_index_range(arrays["labels"], source, prefix + "labels", len(arrays["label_names"]), "label_names entries")
    if arrays["part_ids"].size and arrays["part_ids"].min() < 0:
        raise DatasetFormatError(source, prefix + "part_ids", "non-negative ids", f"min {arrays['part_ids'].min()}")
    if len(set(arrays["label_names"].tolist())) != len(arrays["label_names"]):
        raise DatasetFormatError(source, prefix + "label_names", "unique names", str(arrays["label_names"].tolist()))


def check_camera(camera: CameraInfo, source: str, prefix: str = "camera.") -> None:
    """Validate a CameraInfo: K (3, 3) pinhole, dist (5,), rigid world_to_camera, positive size."""
    if not isinstance(camera, CameraInfo):
        raise DatasetFormatError(source, prefix.rstrip("."), "a CameraInfo", type(camera).__name__)
    dims: dict[str, int] = {}
    K = check_array(np.asarray(camera.K, np.float64), source, prefix + "K", (3, 3), dims, finite=True)
    check_array(np.asarray(camera.dist, np.float64), source, prefix + "dist", (5,), dims, finite=True)
    w2c = np.asarray(camera.world_to_camera, np.float64)
    check_array(w2c, source, prefix + "world_to_camera", (4, 4), dims, finite=True)
    check_intrinsics(K, source, prefix + "K")
    check_rigid(w2c, source, prefix + "world_to_camera", RIGID_TRANSFORM_TOL)
    for key in ("width", "height"):
        json_positive(_py(getattr(camera, key)), source, prefix + key, integer=True)


def _py(value: Any) -> Any:
    """NumPy scalar -> Python scalar, so that type checks treat them alike."""
    return value.item() if isinstance(value, np.generic) else value


def _check_gt(gt: GroundTruth, source: str, dims: dict[str, int]) -> tuple[dict, dict[str, np.ndarray]]:
    if not isinstance(gt, GroundTruth):
        raise DatasetFormatError(source, "gt", "a GroundTruth or None", type(gt).__name__)
    body = check_body_params(gt.body, source, dims, prefix="gt.body.")
    arrays = check_arrays(vars(gt), GT_SPECS, source, dims, strict=False, prefix="gt.")
    _check_certificates(gt.certificates, source, "gt.certificates", dims["T"])
    json_type(gt.sim_meta, source, "gt.sim_meta", dict, "a dict")
    return body, arrays


def _check_certificates(certs: Any, source: str, field: str, T: int) -> None:
    json_type(certs, source, field, list, f"a list of T={T} dicts")
    if len(certs) != T:
        raise DatasetFormatError(source, field, f"T={T} entries (one per frame)", f"{len(certs)} entries")
    for t, c in enumerate(certs):
        json_type(c, source, f"{field}[{t}]", dict, "a dict")


def validate_sequence(seq: Sequence) -> None:
    """Check an in-memory Sequence as ``write_sequence`` will (frames included); raise
    DatasetFormatError naming the field. Frames of a LazyFrames are loaded one by one."""
    source, _, _, _ = _prepare(seq)
    for t, frame in enumerate(seq.frames):
        _check_frame(frame, seq.camera, source, t)


def _prepare(seq: Sequence) -> tuple[str, dict, dict, tuple | None]:
    """Validate everything but the frames; return (source, header, scene arrays, gt payload)."""
    if not isinstance(seq, Sequence):
        raise TypeError(f"expected an mcd.io.structures.Sequence, got {type(seq).__name__}")
    source = f"Sequence {seq.name!r}"
    check_name(seq.name, source, "name")
    fps = float(json_positive(_py(seq.fps), source, "fps", integer=False))
    T = len(seq.frames)
    if T < 1:
        raise DatasetFormatError(source, "frames", "at least one frame", "0 frames")
    dims = {"T": T}
    scene = check_scene(seq.scene, source, dims)
    check_camera(seq.camera, source)
    gt = _check_gt(seq.gt, source, dims) if seq.gt is not None else None
    cam = seq.camera
    header = {
        "format_version": FORMAT_VERSION,
        "name": seq.name,
        "fps": fps,
        "num_frames": T,
        "camera": {
            "K": np.asarray(cam.K, np.float64), "dist": np.asarray(cam.dist, np.float64),
            "world_to_camera": np.asarray(cam.world_to_camera, np.float64),
            "width": int(cam.width), "height": int(cam.height),
        },
        "scene": {"num_vertices": dims["N"], "num_faces": dims["F"]},
        "has_gt": gt is not None,
        "meta": to_jsonable(seq.meta, source, "meta"),
    }
    json_type(header["meta"], source, "meta", dict, "a dict")
    if seq.frame_times is not None:
        header["frame_times"] = check_frame_times(seq.frame_times, source, "frame_times", T).tolist()
    if seq.frame_flags:
        header["frame_flags"] = check_frame_flags(seq.frame_flags, source, "frame_flags", T)
    return source, header, scene, gt


def check_frame_times(times: Any, source: str, field: str, T: int) -> np.ndarray:
    """(T,) float64 frame times in seconds: finite and strictly increasing."""
    arr = check_array(np.asarray(times, np.float64), source, field, ("T",), {"T": T}, finite=True)
    if T > 1 and not (np.diff(arr) > 0).all():
        i = int(np.flatnonzero(np.diff(arr) <= 0)[0])
        raise DatasetFormatError(source, field, "strictly increasing times (s)",
                                 f"frame {i + 1} at {arr[i + 1]!r} s after frame {i} at {arr[i]!r} s")
    return arr


def check_frame_flags(flags: Any, source: str, field: str, T: int) -> dict[str, list[str]]:
    """{t: [flag, ...]} with 0 <= t < T and non-empty string flags, as JSON (string keys)."""
    json_type(flags, source, field, dict, "a mapping of frame index to a list of flags")
    out = {}
    for key, value in flags.items():
        t = int(key) if isinstance(key, int) or (isinstance(key, str) and key.isdigit()) else -1
        if not 0 <= t < T:
            raise DatasetFormatError(source, f"{field}[{key!r}]", f"a frame index in [0, {T})", repr(key))
        if not isinstance(value, (list, tuple)) or not all(isinstance(f, str) and f for f in value):
            raise DatasetFormatError(source, f"{field}[{key!r}]", "a list of non-empty strings", repr(value)[:80])
        out[str(t)] = list(value)
    return out


def _check_frame(frame: FrameInputs, camera: CameraInfo, source: str, t: int) -> FrameInputs:
    prefix = f"frames[{t}]."
    if not isinstance(frame, FrameInputs):
        raise DatasetFormatError(source, prefix.rstrip("."), "a FrameInputs", type(frame).__name__)
    dims = {"H": int(camera.height), "W": int(camera.width)}
    check_array(frame.rgb, source, prefix + "rgb", ("H", "W", 3), dims, dtype=np.uint8)
    check_array(frame.depth, source, prefix + "depth", ("H", "W"), dims, kinds="f", finite=True)
    if frame.depth.size and (frame.depth.min() < 0 or frame.depth.max() > DEPTH_MAX_M):
        raise DatasetFormatError(
            source, prefix + "depth", f"metres in [0, {DEPTH_MAX_M}] (0 = no surface)",
            f"range [{frame.depth.min():.4g}, {frame.depth.max():.4g}]",
        )
    check_array(frame.person_mask, source, prefix + "person_mask", ("H", "W"), dims, dtype=np.bool_)
    check_array(frame.occluder_mask, source, prefix + "occluder_mask", ("H", "W"), dims, dtype=np.bool_)
    check_array(frame.keypoints, source, prefix + "keypoints", (25, 3), dims, kinds="fiu")
    validate_keypoints(frame.keypoints, dims["W"], dims["H"], source, prefix + "keypoints")
    return frame


# ----------------------------------------------------------------------------- writer


def _write_frame(frames_dir: Path, t: int, frame: FrameInputs, camera: CameraInfo, source: str) -> None:
    _check_frame(frame, camera, source, t)
    seq_dir = frames_dir.parent
    write_image(frame_path(seq_dir, t, "rgb.png"), frame.rgb)
    depth_mm = np.rint(frame.depth.astype(np.float64) / DEPTH_SCALE_M).astype(np.uint16)
    write_image(frame_path(seq_dir, t, "depth.png"), depth_mm)
    write_image(frame_path(seq_dir, t, "mask.png"), frame.person_mask.astype(np.uint8) * 255)
    write_image(frame_path(seq_dir, t, "occluder.png"), frame.occluder_mask.astype(np.uint8) * 255)
    write_openpose_json(frame_path(seq_dir, t, "keypoints.json"), np.asarray(frame.keypoints, np.float32))


def _label_colors(num_labels: int) -> np.ndarray:
    """(L, 3) uint8 distinct colours (golden-ratio hues) for the viewing PLY."""
    hues = (np.arange(num_labels) * 0.618033988749895) % 1.0
    rgb = np.array([colorsys.hsv_to_rgb(h, 0.65, 0.9) for h in hues], np.float64).reshape(-1, 3)
    return (rgb * 255).astype(np.uint8)


def write_ply(
    path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None,
    double: bool = False,
) -> Path:
    """Atomically write a binary little-endian PLY: vertices (N, 3) as float32 (float64 when
    ``double``: a scene that must read back exactly), faces (F, 3), optional per-vertex colors (N, 3) uint8."""
    n, f = len(vertices), len(faces)
    kind, name = ("<f8", "double") if double else ("<f4", "float")
    props = [("x", kind), ("y", kind), ("z", kind)]
    if colors is not None:
        props += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vert = np.empty(n, dtype=props)
    vert["x"], vert["y"], vert["z"] = np.asarray(vertices, kind).T
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property {name} {p}" for p in "xyz"]
    if colors is not None:
        vert["red"], vert["green"], vert["blue"] = np.asarray(colors, np.uint8).T
        header += [f"property uchar {c}" for c in ("red", "green", "blue")]
    face = np.empty(f, dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    face["n"] = 3
    face["idx"] = faces
    header += [f"element face {f}", "property list uchar int vertex_indices", "end_header"]
    data = ("\n".join(header) + "\n").encode("ascii") + vert.tobytes() + face.tobytes()
    return atomic_write_bytes(path, data)


def write_sequence(root_dir: str | os.PathLike, seq: Sequence, *, overwrite: bool = False) -> Path:
    """Validate ``seq`` and write it as ``root_dir/<seq.name>/`` (dataset format v1).

    The folder is built in a hidden temporary sibling and renamed into place, so an
    interrupted write leaves no sequence folder. Raises DatasetFormatError (a ValueError)
    naming the field for invalid content, FileExistsError when the folder exists and not
    ``overwrite``. Returns the sequence folder.
    """
    source, header, scene, gt = _prepare(seq)
    final = Path(root_dir) / seq.name
    with atomic_directory(final, overwrite) as tmp:
        save_npz(tmp / SCENE_NPZ, scene)
        colors = _label_colors(max(len(scene["label_names"]), 1))[scene["labels"]]
        write_ply(tmp / SCENE_PLY, scene["vertices"], scene["faces"], colors)
        (tmp / FRAMES_DIR).mkdir()
        for t, frame in enumerate(seq.frames):
            _write_frame(tmp / FRAMES_DIR, t, frame, seq.camera, source)
        if gt is not None:
            body, arrays = gt
            (tmp / GT_DIR).mkdir()
            save_npz(tmp / GT_DIR / GT_BODY_PARAMS, body)
            save_npz(tmp / GT_DIR / GT_ARRAYS, arrays)
            write_json(tmp / GT_DIR / GT_CERTIFICATES, seq.gt.certificates, f"{source} gt.certificates")
            write_json(tmp / GT_DIR / GT_SIM_META, seq.gt.sim_meta, f"{source} gt.sim_meta")
        write_json(tmp / SEQUENCE_JSON, header, source)  # last: marks the content as complete
    return final


# ----------------------------------------------------------------------------- reader


@dataclass
class _Header:
    name: str
    fps: float
    num_frames: int
    camera: CameraInfo
    num_vertices: int
    num_faces: int
    has_gt: bool
    meta: dict[str, Any]
    frame_times: np.ndarray | None
    frame_flags: dict[int, list[str]]


def _read_header(path: Path) -> _Header:
    src = str(path)
    data = read_json_object(path)
    check_format_version(data, src, FORMAT_VERSION)
    name = check_name(get_field(data, "name", src), src, "name")
    fps = json_positive(get_field(data, "fps", src), src, "fps", integer=False)
    T = json_positive(get_field(data, "num_frames", src), src, "num_frames", integer=True)
    cam = get_field(data, "camera", src)
    json_type(cam, src, "camera", dict, "a JSON object")
    camera = CameraInfo(
        K=json_array(get_field(cam, "K", src, "camera"), src, "camera.K", (3, 3)),
        dist=json_array(get_field(cam, "dist", src, "camera"), src, "camera.dist", (5,)),
        world_to_camera=json_array(
            get_field(cam, "world_to_camera", src, "camera"), src, "camera.world_to_camera", (4, 4)
        ),
        width=json_positive(get_field(cam, "width", src, "camera"), src, "camera.width", integer=True),
        height=json_positive(get_field(cam, "height", src, "camera"), src, "camera.height", integer=True),
    )
    check_camera(camera, src)
    scene = get_field(data, "scene", src)
    n = json_positive(get_field(scene, "num_vertices", src, "scene"), src, "scene.num_vertices", integer=True)
    f = json_positive(get_field(scene, "num_faces", src, "scene"), src, "scene.num_faces", integer=True)
    has_gt = json_type(get_field(data, "has_gt", src), src, "has_gt", bool, "true or false")
    meta = json_type(get_field(data, "meta", src), src, "meta", dict, "a JSON object")
    times = (check_frame_times(json_array(data["frame_times"], src, "frame_times", (T,)), src, "frame_times", T)
             if "frame_times" in data else None)
    flags = check_frame_flags(data.get("frame_flags", {}), src, "frame_flags", T)
    return _Header(name, float(fps), T, camera, n, f, has_gt, meta, times, {int(t): v for t, v in flags.items()})


def _read_scene(path: Path, dims: dict[str, int]) -> SceneMesh:
    data = load_npz(path, tuple(s.key for s in SCENE_SPECS) + ("label_names",))
    arrays = check_arrays(data, SCENE_SPECS, str(path), dims, strict=True)
    names = data["label_names"]
    if names.ndim != 1 or (names.size and names.dtype.kind != "U"):
        raise DatasetFormatError(path, "label_names", "a (L,) str array", f"shape {names.shape} dtype {names.dtype}")
    arrays["label_names"] = names
    _check_scene_values(arrays, str(path), dims, "")
    arrays["label_names"] = [str(n) for n in names]
    return SceneMesh(**arrays)


def _read_gt(gt_dir: Path, dims: dict[str, int]) -> GroundTruth:
    body = read_body_params(gt_dir / GT_BODY_PARAMS, dims=dims)
    path = gt_dir / GT_ARRAYS
    data = load_npz(
        path, tuple(s.key for s in GT_SPECS if not s.optional), tuple(s.key for s in GT_SPECS if s.optional)
    )
    arrays = check_arrays(data, GT_SPECS, str(path), dims, strict=True)
    certs = read_json(gt_dir / GT_CERTIFICATES)
    _check_certificates(certs, str(gt_dir / GT_CERTIFICATES), TOP_LEVEL, dims["T"])
    sim_meta = read_json_object(gt_dir / GT_SIM_META)
    return GroundTruth(body=body, certificates=certs, sim_meta=sim_meta, **arrays)


def _read_mask(path: Path, dims: dict[str, int]) -> np.ndarray:
    img = check_array(read_image(path), str(path), "image", ("H", "W"), dims, dtype=np.uint8)
    if not np.isin(img, (0, 255)).all():
        raise DatasetFormatError(path, "image", "binary values {0, 255}", f"values {np.unique(img)[:8].tolist()}...")
    return img == 255


def _read_frame(seq_dir: Path, camera: CameraInfo, keypoints: np.ndarray, t: int) -> FrameInputs:
    """Frame t's inputs; a missing image file (flagged by ``read_sequence``) reads as what a
    recording without it would give: black RGB, no depth, every pixel possibly the person, no
    occluder."""
    dims = {"H": camera.height, "W": camera.width}
    shape = (camera.height, camera.width)

    def image(suffix: str, read, absent):
        path = frame_path(seq_dir, t, suffix)
        return read(path) if path.is_file() else absent

    rgb = image("rgb.png", lambda p: check_array(read_image(p), str(p), "image", ("H", "W", 3), dims, dtype=np.uint8),
                np.zeros((*shape, 3), np.uint8))
    depth_mm = image("depth.png", lambda p: check_array(read_image(p), str(p), "image", ("H", "W"), dims,
                                                        dtype=np.uint16), np.zeros(shape, np.uint16))
    return FrameInputs(
        rgb=rgb,
        depth=depth_mm.astype(np.float32) * np.float32(DEPTH_SCALE_M),
        person_mask=image("mask.png", lambda p: _read_mask(p, dims), np.ones(shape, bool)),
        occluder_mask=image("occluder.png", lambda p: _read_mask(p, dims), np.zeros(shape, bool)),
        keypoints=keypoints[t],
    )


def _frame_file_flag(suffix: str) -> str:
    return "missing_keypoints_file" if suffix == "keypoints.json" else "missing_image_file"


def _missing_files(seq_dir: Path, header: _Header) -> list[Path]:
    wanted = [seq_dir / SCENE_NPZ]
    wanted += [frame_path(seq_dir, t, s) for t in range(header.num_frames) for s in FRAME_SUFFIXES]
    if header.has_gt:
        wanted += [seq_dir / GT_DIR / n for n in (GT_BODY_PARAMS, GT_ARRAYS, GT_CERTIFICATES, GT_SIM_META)]
    return [p for p in wanted if not p.is_file()]


def sequence_complete(seq_dir: str | os.PathLike) -> bool:
    """True when ``seq_dir`` is a finished sequence folder: a valid sequence.json and every
    file it implies present (contents are validated by ``read_sequence``)."""
    seq_dir = Path(seq_dir)
    if is_temporary(seq_dir) or not (seq_dir / SEQUENCE_JSON).is_file():
        return False
    try:
        header = _read_header(seq_dir / SEQUENCE_JSON)
    except DatasetFormatError:
        return False
    return not _missing_files(seq_dir, header)


def read_sequence(seq_dir: str | os.PathLike, load_frames: bool | Literal["lazy"] = True) -> Sequence:
    """Read and validate one sequence folder.

    load_frames: True decodes every frame now (all validated); "lazy" validates the header,
    scene, ground truth and keypoints now and returns ``frames`` as a LazyFrames that decodes
    (and validates) a frame's images when it is accessed.
    Raises DatasetFormatError naming the file and the field.
    """
    if load_frames is not True and load_frames != "lazy":
        raise ValueError(f"load_frames: expected True or 'lazy', got {load_frames!r}")
    seq_dir = Path(seq_dir)
    if not seq_dir.is_dir():
        raise DatasetFormatError(seq_dir, WHOLE_FILE, "a sequence folder", "no such directory")
    header = _read_header(seq_dir / SEQUENCE_JSON)
    T = header.num_frames
    missing = _missing_files(seq_dir, header)
    # A missing frame file costs that frame's input, not the sequence. The rest must be there, and
    # some file of every frame (a frame with none is a wrong num_frames), and some keypoints.
    frame_files = {frame_path(seq_dir, t, s): (t, s) for t in range(T) for s in FRAME_SUFFIXES}
    lost = Counter(frame_files[p][0] for p in missing if p in frame_files)
    required = [p for p in missing if p not in frame_files or lost[frame_files[p][0]] == len(FRAME_SUFFIXES)]
    no_keypoints = [p for p in missing if frame_files.get(p, (0, ""))[1] == "keypoints.json"]
    if required or len(no_keypoints) == T:
        first = required[0] if required else no_keypoints[0]
        raise DatasetFormatError(
            first, WHOLE_FILE, f"a file present ({SEQUENCE_JSON} lists T={T} frames)",
            f"missing ({len(missing)} files missing" + ("" if required else ", no frame has keypoints") + ")",
        )
    _check_no_extra_frames(seq_dir, T)
    dims = {"T": T, "N": header.num_vertices, "F": header.num_faces}
    scene = _read_scene(seq_dir / SCENE_NPZ, dims)
    gt = _read_gt(seq_dir / GT_DIR, dims) if header.has_gt else None
    cam = header.camera
    flags = {t: list(v) for t, v in header.frame_flags.items()}
    for p in missing:
        t, suffix = frame_files[p]
        flags.setdefault(t, []).append(_frame_file_flag(suffix))
    keypoints = np.zeros((T, NUM_BODY25, 3), np.float32)
    for t in range(T):
        path = frame_path(seq_dir, t, "keypoints.json")
        if path.is_file():
            read = read_frame_keypoints(path, (cam.width, cam.height))
            keypoints[t] = read.keypoints
            flags.setdefault(t, []).extend(read.flags)
    loader = functools.partial(_read_frame, seq_dir, cam, keypoints)
    frames = LazyFrames(loader, keypoints) if load_frames == "lazy" else [loader(t) for t in range(T)]
    return Sequence(name=header.name, scene=scene, camera=cam, frames=frames, fps=header.fps, gt=gt, meta=header.meta,
                    frame_times=header.frame_times, frame_flags={t: sorted(set(v)) for t, v in flags.items() if v})


def _check_no_extra_frames(seq_dir: Path, T: int) -> None:
    for p in (seq_dir / FRAMES_DIR).iterdir():
        m = _FRAME_RE.match(p.name)
        if m and m.group(2) in FRAME_SUFFIXES and int(m.group(1)) >= T:
            raise DatasetFormatError(
                seq_dir / SEQUENCE_JSON, "num_frames", f"frame files 000000..{T - 1:06d} only", f"extra file {p.name}"
            )


# ----------------------------------------------------------------------------- dataset


@dataclass
class DatasetManifest:
    """Content of dataset.json. generator_config: the generator's resolved config;
    seed: its seed (None when not generated); package_versions: see ``package_versions``."""

    format_version: int
    generator_config: dict[str, Any]
    seed: int | None
    package_versions: dict[str, str | None]


def write_dataset_manifest(
    root: str | os.PathLike,
    config: dict[str, Any],
    seed: int | None,
    versions: dict[str, str | None] | None = None,
) -> Path:
    """Atomically write ``root/dataset.json``; versions default to ``package_versions()``."""
    root = Path(root)
    src = str(root / DATASET_JSON)
    json_type(config, src, "generator_config", dict, "a dict")
    if seed is not None:
        seed = json_type(_py(seed), src, "seed", int, "an integer or None")
    versions = package_versions() if versions is None else versions
    json_type(versions, src, "package_versions", dict, "a dict")
    root.mkdir(parents=True, exist_ok=True)
    doc = {"format_version": FORMAT_VERSION, "kind": "mcd-dataset", "generator_config": config,
           "seed": seed, "package_versions": versions}
    return write_json(root / DATASET_JSON, doc, src)


def read_dataset_manifest(root: str | os.PathLike) -> DatasetManifest:
    """Read and validate ``root/dataset.json``."""
    path = Path(root) / DATASET_JSON
    src = str(path)
    data = read_json_object(path)
    version = check_format_version(data, src, FORMAT_VERSION)
    config = json_type(get_field(data, "generator_config", src), src, "generator_config", dict, "a JSON object")
    seed = get_field(data, "seed", src)
    if seed is not None:
        json_type(seed, src, "seed", int, "an integer or null")
    versions = json_type(get_field(data, "package_versions", src), src, "package_versions", dict, "a JSON object")
    return DatasetManifest(version, config, seed, versions)


def read_dataset(root: str | os.PathLike) -> list[Path]:
    """Validate ``root/dataset.json`` and return the sequence folders, sorted by name.

    Sub-folders without sequence.json (previews, hidden temporaries) are skipped; a folder
    with sequence.json but missing files is a DatasetFormatError.
    """
    root = Path(root)
    if not (root / DATASET_JSON).is_file() and (root / SEQUENCE_JSON).is_file():
        raise DatasetFormatError(root / DATASET_JSON, WHOLE_FILE, "a dataset root with dataset.json",
                                 "a single sequence folder (use read_sequence)")
    read_dataset_manifest(root)
    seq_dirs = sorted(p for p in root.iterdir() if p.is_dir() and not is_temporary(p) and (p / SEQUENCE_JSON).is_file())
    for seq_dir in seq_dirs:
        missing = _missing_files(seq_dir, _read_header(seq_dir / SEQUENCE_JSON))
        if missing:
            raise DatasetFormatError(missing[0], WHOLE_FILE, "a file present (listed by sequence.json)", "missing")
    return seq_dirs


__all__ = [
    "DATASET_JSON", "DEPTH_MAX_M", "DatasetManifest", "check_camera", "check_scene", "frame_path",
    "package_versions", "read_dataset", "read_dataset_manifest", "read_sequence", "sequence_complete",
    "validate_sequence", "write_dataset_manifest", "write_ply", "write_sequence",
]
