"""Results produced elsewhere: per-frame body meshes of any topology, or PROX/POSA SMPL-X pickles.

The layout (docs/results-format.md, "External results")::

    RESULTS/method.json                          {"kind": "external-results", "method": NAME,
                                                  "coord_frame": "world" | "camera", "smplx_gender": ...}
    RESULTS/<sequence>/meshes/<frame>.ply        one body mesh per frame (.ply or .obj, any topology), or
    RESULTS/<sequence>/meshes/<frame>/000.ply    PROX's fitting-output layout (what ``mcd export`` writes), or
    RESULTS/<sequence>/results/<frame>/000.pkl   SMPL-X parameters per frame (PROX/POSA's fitting output)
    RESULTS/<sequence>/joints.npz                optional: ``joints`` (T, J, 3) and ``joint_set`` (JOINT_SETS)
    RESULTS/<sequence>/joints.json               the same as JSON: {"joint_set": ..., "joints": [[[x, y, z], ...], ...]}
    RESULTS/<sequence>/scenes/<frame>.ply        optional: the deformed scene, in the rest mesh's vertex order

``<frame>`` is the sequence's PROX frame name (``validation.export.frame_stem``) or the frame index
(``12`` or ``000012``); every frame needs its file. Metres, in the frame ``coord_frame`` names.
"""
from __future__ import annotations

import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mcd.body import BODY25_NAMES
from mcd.body.smplx_body import SMPLX_JOINTS
from mcd.io import BodyParamsNP, DatasetFormatError, Sequence
from mcd.io._files import WHOLE_FILE, read_json
from mcd.io.prox import load_mesh_file
from validation.export import frame_stem

__all__ = ["EXTERNAL_KIND", "JOINT_SETS", "METHOD_JSON", "ExternalMethod", "ExternalResult", "is_external_results",
           "read_external_method", "read_external_result", "sequence_dirs"]

METHOD_JSON = "method.json"
EXTERNAL_KIND = "external-results"
#: Named joint sets a method may supply, in their order: OpenPose BODY_25, the 22 SMPL-X body joints.
JOINT_SETS: dict[str, tuple[str, ...]] = {"body25": BODY25_NAMES, "smplx22": SMPLX_JOINTS[:22]}
MESH_SUFFIXES = (".ply", ".obj")
#: PROX writes one file per detected person; the first person is the one scored.
PROX_PERSON = "000"
#: The SMPL-X parameters read from a PROX/POSA pickle; others (hands, jaw, expression, camera_*) are ignored.
PICKLE_KEYS = {"betas": None, "global_orient": 3, "transl": 3, "body_pose": 63}
_METHOD_FIELDS = {"kind", "method", "coord_frame", "smplx_gender"}


@dataclass(frozen=True)
class ExternalMethod:
    """``method.json``: the method's name (its report row), the frame of its files, and the SMPL-X
    model gender its pickles were fitted with."""

    name: str
    coord_frame: str
    smplx_gender: str = "neutral"


@dataclass
class ExternalResult:
    """One sequence of external results (T frames), in the method's coordinate frame.

    vertices, faces: lists of T (V_t, 3) float64 and (F_t, 3) int64 arrays (body meshes), or None when
    the result is SMPL-X parameters; body: those parameters (model "smplx"), or None.
    joints: (T, J, 3) of the named ``joint_set`` (JOINT_SETS), or None. scene_vertices: (T, N, 3) or None.
    """

    method: ExternalMethod
    sequence: str
    vertices: list[np.ndarray] | None
    faces: list[np.ndarray] | None
    body: BodyParamsNP | None
    joints: np.ndarray | None
    joint_set: str | None
    scene_vertices: np.ndarray | None


def is_external_results(root: Path) -> bool:
    """Whether ``root`` holds external results (a ``method.json``)."""
    return (Path(root) / METHOD_JSON).is_file()


def read_external_method(root: Path) -> ExternalMethod:
    """Read and check ``root/method.json``."""
    path = Path(root) / METHOD_JSON
    data = read_json(path)
    if not isinstance(data, dict):
        raise DatasetFormatError(path, WHOLE_FILE, "a JSON object", type(data).__name__)
    if data.get("kind") != EXTERNAL_KIND:
        raise DatasetFormatError(path, "kind", repr(EXTERNAL_KIND), repr(data.get("kind")))
    unknown = sorted(set(data) - _METHOD_FIELDS)
    if unknown:
        raise DatasetFormatError(path, unknown[0], f"only the fields {sorted(_METHOD_FIELDS)}", "an unknown field")
    name = data.get("method")
    if not isinstance(name, str) or not name:
        raise DatasetFormatError(path, "method", "the method's name (a non-empty string)", repr(name))
    if data.get("coord_frame") not in ("world", "camera"):
        raise DatasetFormatError(path, "coord_frame", "'world' or 'camera'", repr(data.get("coord_frame")))
    gender = data.get("smplx_gender", "neutral")
    if gender not in ("neutral", "male", "female"):
        raise DatasetFormatError(path, "smplx_gender", "'neutral', 'male' or 'female'", repr(gender))
    return ExternalMethod(name=name, coord_frame=data["coord_frame"], smplx_gender=gender)


def sequence_dirs(root: Path) -> list[Path]:
    """The per-sequence folders of an external results folder, sorted (hidden ones skipped)."""
    return sorted(d for d in Path(root).iterdir() if d.is_dir() and not d.name.startswith("."))


def _frame_files(folder: Path, seq: Sequence, suffixes: tuple[str, ...], person_dirs: bool) -> list[Path]:
    """The T per-frame files of ``folder``, in frame order: ``<frame><suffix>`` or, with person_dirs, also
    ``<frame>/000<suffix>``, where ``<frame>`` is the PROX frame name or the frame index."""
    T = seq.num_frames
    stems = {frame_stem(t, seq.fps, seq.frame_times): t for t in range(T)}
    found: dict[int, Path] = {}
    for entry in sorted(folder.iterdir()):
        if entry.is_dir() and person_dirs:
            files = [entry / f"{PROX_PERSON}{s}" for s in suffixes if (entry / f"{PROX_PERSON}{s}").is_file()]
            name = entry.name
        elif entry.is_file() and entry.suffix.lower() in suffixes:
            files, name = [entry], entry.stem
        else:
            continue
        t = stems.get(name, int(name) if name.isdigit() else None)
        if t is None or not 0 <= t < T:
            raise DatasetFormatError(entry, WHOLE_FILE, f"a frame named by its PROX frame name ({next(iter(stems))}, "
                                     f"...) or its index in [0, {T})", repr(name))
        if not files:
            raise DatasetFormatError(entry, WHOLE_FILE, f"a file {PROX_PERSON}{'|'.join(suffixes)}", "none")
        if t in found:
            raise DatasetFormatError(entry, WHOLE_FILE, f"one file for frame {t}", f"also {found[t]}")
        found[t] = files[0]
    missing = sorted(set(range(T)) - set(found))
    if missing:
        raise DatasetFormatError(folder, WHOLE_FILE, f"one file per frame of sequence {seq.name!r} (T={T})",
                                 f"none for frame(s) {missing[:5]}{', ...' if len(missing) > 5 else ''}")
    return [found[t] for t in range(T)]


def _read_meshes(files: list[Path]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    meshes = [load_mesh_file(f, "body mesh") for f in files]
    for f, m in zip(files, meshes):
        if not len(m.faces) or not np.isfinite(m.vertices).all():
            raise DatasetFormatError(f, "faces", "a triangle mesh with finite vertices", f"{len(m.faces)} faces")
    return ([np.asarray(m.vertices, np.float64) for m in meshes], [np.asarray(m.faces, np.int64) for m in meshes])


def _pickle_array(path: Path, data: dict, key: str, size: int | None) -> np.ndarray:
    value = np.asarray(data.get(key, np.zeros(0)), np.float64).reshape(-1)
    if not value.size or (size is not None and value.size != size) or not np.isfinite(value).all():
        want = f"{size} finite values" if size is not None else "finite values"
        hint = " (axis-angle of the 21 body joints; decode a VPoser embedding first)" if key == "body_pose" else ""
        raise DatasetFormatError(path, key, want + hint, f"shape {np.shape(data.get(key))}")
    return value


def _read_pickles(files: list[Path], gender: str) -> BodyParamsNP:
    """SMPL-X parameters of T frames from PROX/POSA pickles (``PICKLE_KEYS``, each (1, n) or (n,))."""
    rows = []
    for f in files:
        try:
            with open(f, "rb") as fh:  # PROX pickles were written by Python 2 (protocol 2, numpy arrays)
                data = pickle.load(fh, encoding="latin1")
        except Exception as e:  # unpickling raises many types for a bad file
            raise DatasetFormatError(f, WHOLE_FILE, "a readable pickle", f"{type(e).__name__}: {e}") from None
        if not isinstance(data, dict):
            raise DatasetFormatError(f, WHOLE_FILE, "a dict of SMPL-X parameters", type(data).__name__)
        rows.append({k: _pickle_array(f, data, k, n) for k, n in PICKLE_KEYS.items()})
    betas = {len(r["betas"]) for r in rows}
    if len(betas) > 1:
        raise DatasetFormatError(files[0].parent.parent, "betas", "the same number of betas in every frame",
                                 f"{sorted(betas)}")
    return BodyParamsNP(model="smplx", model_version=f"external/{gender}", shape=np.stack([r["betas"] for r in rows]),
                        pose=np.stack([r["body_pose"].reshape(21, 3) for r in rows]),
                        global_orient=np.stack([r["global_orient"] for r in rows]),
                        transl=np.stack([r["transl"] for r in rows]))


def _read_joints(seq_dir: Path, T: int) -> tuple[np.ndarray | None, str | None]:
    npz, js = seq_dir / "joints.npz", seq_dir / "joints.json"
    if npz.is_file() and js.is_file():
        raise DatasetFormatError(seq_dir, WHOLE_FILE, "joints.npz or joints.json", "both")
    if npz.is_file():
        with np.load(npz, allow_pickle=False) as z:
            data, path = {k: z[k] for k in z.files}, npz
    elif js.is_file():
        data, path = read_json(js), js
        if not isinstance(data, dict):
            raise DatasetFormatError(js, WHOLE_FILE, "a JSON object", type(data).__name__)
    else:
        return None, None
    joint_set = str(data["joint_set"]) if "joint_set" in data else None  # a 0-d array in the npz
    if joint_set not in JOINT_SETS:
        raise DatasetFormatError(path, "joint_set", f"one of {sorted(JOINT_SETS)}", repr(joint_set))
    joints = np.asarray(data.get("joints", np.zeros(0)), np.float64)
    want = (T, len(JOINT_SETS[joint_set]), 3)
    if joints.shape != want:
        raise DatasetFormatError(path, "joints", f"shape (T={T}, J={want[1]}, 3) of {joint_set}", f"{joints.shape}")
    if not np.isfinite(joints).all():
        raise DatasetFormatError(path, "joints", "finite values", "non-finite ones")
    return joints, joint_set


def _read_scenes(folder: Path, seq: Sequence) -> np.ndarray:
    files = _frame_files(folder, seq, (".ply",), person_dirs=False)
    N = len(seq.scene.vertices)
    out = []
    for f in files:
        v = np.asarray(load_mesh_file(f, "deformed scene").vertices, np.float64)
        if v.shape != (N, 3) or not np.isfinite(v).all():
            raise DatasetFormatError(f, "vertices", f"N={N} finite vertices in the rest mesh's order (scene.npz)",
                                     f"shape {v.shape}")
        out.append(v)
    return np.stack(out)


def read_external_result(seq_dir: Path, seq: Sequence, method: ExternalMethod) -> ExternalResult:
    """Read one sequence's external results (module docstring) against the sequence they were made on.

    Errors (DatasetFormatError, a ValueError) name the file and what was expected.
    """
    seq_dir = Path(seq_dir)
    meshes, pickles = seq_dir / "meshes", seq_dir / "results"
    if meshes.is_dir() == pickles.is_dir():
        raise DatasetFormatError(seq_dir, WHOLE_FILE, "one of meshes/ (body meshes) or results/ (SMPL-X pickles)",
                                 "both" if meshes.is_dir() else "neither")
    vertices = faces = body = None
    if meshes.is_dir():
        vertices, faces = _read_meshes(_frame_files(meshes, seq, MESH_SUFFIXES, person_dirs=True))
    else:
        body = _read_pickles(_frame_files(pickles, seq, (".pkl",), person_dirs=True), method.smplx_gender)
    joints, joint_set = _read_joints(seq_dir, seq.num_frames)
    scenes = _read_scenes(seq_dir / "scenes", seq) if (seq_dir / "scenes").is_dir() else None
    return ExternalResult(method=method, sequence=seq.name, vertices=vertices, faces=faces, body=body, joints=joints,
                          joint_set=joint_set, scene_vertices=scenes)
