"""Results format v1: what ``mcd fit`` writes per sequence (docs/results-format.md).

::

    <out>/<sequence>/result.json          version, method, sequence, T, frame, seed, versions
    <out>/<sequence>/config.json          the resolved method config
    <out>/<sequence>/body_params.npz      per-frame body parameters (layout of gt/body_params.npz)
    <out>/<sequence>/body.npz             optional: joints (T, J, 3), vertices (T, V, 3), body_contacts (T, V)
    <out>/<sequence>/scene_vertices.npz   optional: deformed scene (T, N, 3), rest-mesh order
    <out>/<sequence>/scene_hits.npz       optional: the scene contacts a method registered the body to
    <out>/<sequence>/diagnostics.json     T per-frame dicts: flags, losses, timings

Written atomically (temporary sibling folder, then rename), validated on read.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mcd.io._checks import (
    TOP_LEVEL, ArraySpec, check_arrays, check_format_version, check_index_range, check_name, get_field, json_positive, json_type,
    read_json_object,
)
from mcd.io._files import (
    WHOLE_FILE, atomic_directory, is_temporary, load_npz, read_json, save_npz, to_jsonable, write_json,
)
from mcd.io.body_params import check_body_params, read_body_params
from mcd.io.errors import DatasetFormatError
from mcd.io.structures import FORMAT_VERSION, BodyParamsNP
from mcd.io.versions import package_versions

RESULT_JSON = "result.json"
CONFIG_JSON = "config.json"
BODY_PARAMS_NPZ = "body_params.npz"
BODY_NPZ = "body.npz"
SCENE_VERTICES_NPZ = "scene_vertices.npz"
SCENE_HITS_NPZ = "scene_hits.npz"
DIAGNOSTICS_JSON = "diagnostics.json"
COORD_FRAMES = ("world", "camera")

#: Per-frame flags with a fixed meaning (methods may add their own strings).
FLAG_NO_KEYPOINTS = "no_keypoints"  # no usable keypoints: frame skipped, body copied/rest
FLAG_FALLBACK_STAGE1 = "fallback_stage1"  # a later stage failed; the Stage-1 body is reported
FLAG_FAILED = "failed"  # the method produced no meaningful estimate for this frame
#: A refinement's scene model failed on the frame, which reports the body the refinement started from.
FLAG_ELASTIC_FAILED = "elastic_solve_failed"
#: Frames carrying any of these flags count as failed frames in evaluation.
FAILED_FLAGS = frozenset({FLAG_NO_KEYPOINTS, FLAG_FAILED, FLAG_ELASTIC_FAILED})
#: Flags (or flag prefixes, before ":") of frames that failed or fell back to a weaker estimate:
#: ``mcd fit`` warns when most frames of a run carry one.
DEGRADED_FLAGS = frozenset({FLAG_NO_KEYPOINTS, FLAG_FAILED, FLAG_FALLBACK_STAGE1, FLAG_ELASTIC_FAILED,
                            "stage2_fallback", "diverged"})


def degraded_reasons(flags) -> list[str]:
    """The flags of one frame that say it failed or fell back (``DEGRADED_FLAGS``, by prefix)."""
    return sorted({f for f in flags if f.split(":")[0] in DEGRADED_FLAGS})

_BODY_SPECS = (
    ArraySpec("joints", ("T", "J", 3), np.float32, "fiu", optional=True),
    ArraySpec("vertices", ("T", "V", 3), np.float32, "fiu", optional=True),
    ArraySpec("body_contacts", ("T", "V"), np.bool_, "b", optional=True),
)
_SCENE_SPECS = (ArraySpec("scene_vertices", ("T", "N", 3), np.float32, "fiu", optional=True),)
_HIT_SPECS = (
    ArraySpec("hit_points", ("M", 3), np.float32, "fiu", optional=True),
    ArraySpec("hit_frames", ("M",), np.int32, "iu", optional=True),
    ArraySpec("hit_vertex_ids", ("M",), np.int32, "iu", optional=True),
)
_HIT_KEYS = tuple(spec.key for spec in _HIT_SPECS)


@dataclass
class MethodResult:
    """One method's output on one sequence of T frames.

    method: registry name ("smplifyx", "mcd_full", ...); sequence: the input sequence's name.
    body: fitted body parameters (T frames), finite for every frame (failed frames included).
    diagnostics: T dicts, each {"flags": [str, ...], "losses": {name: float}, "timings_s":
        {name: float}, ...}; further keys are free JSON values.
    config: the resolved method config; seed: the seed used; package_versions: see
        ``mcd.io.package_versions``.
    scene_vertices: (T, N, 3) float32 deformed scene in rest-mesh vertex order, or None for
        methods that do not deform the scene.
    joints: (T, J, 3), vertices: (T, V, 3) float32 posed body, or None.
    body_contacts: (T, V) bool, the method's body-contact labels (for contact precision/recall), or None.
    hit_points: (M, 3) float32 scene points the body was registered to (Stage 2's raycast hits, on the
        rest scene), hit_frames: (M,) int32 their frames, hit_vertex_ids: (M,) int32 the body vertices
        pulled to them; all three or none.
    coord_frame: "world" or "camera": the frame of body, joints, vertices and scene_vertices.
    data_fingerprint: ``Sequence.fingerprint()`` of the input the result was fitted on (64 hex
        characters), or None (results written before it existed, or by code that does not know it).
    """

    method: str
    sequence: str
    body: BodyParamsNP
    diagnostics: list[dict[str, Any]]
    config: dict[str, Any]
    seed: int | None = None
    package_versions: dict[str, str | None] = field(default_factory=package_versions)
    scene_vertices: np.ndarray | None = None
    joints: np.ndarray | None = None
    vertices: np.ndarray | None = None
    coord_frame: str = "world"
    body_contacts: np.ndarray | None = None
    hit_points: np.ndarray | None = None
    hit_frames: np.ndarray | None = None
    hit_vertex_ids: np.ndarray | None = None
    data_fingerprint: str | None = None

    @property
    def num_frames(self) -> int:
        return len(self.diagnostics)

    def failed_frames(self) -> np.ndarray:
        """Indices (int64) of frames flagged with any of FAILED_FLAGS."""
        return np.array([t for t, d in enumerate(self.diagnostics) if FAILED_FLAGS & set(d["flags"])], np.int64)


def _check_diagnostics(diags: Any, source: str, field: str, T: int | None) -> list[dict[str, Any]]:
    json_type(diags, source, field, list, "a list of per-frame dicts")
    if T is not None and len(diags) != T:
        raise DatasetFormatError(source, field, f"T={T} entries (one per frame)", f"{len(diags)} entries")
    for t, d in enumerate(diags):
        where = f"{field}[{t}]" if field != TOP_LEVEL else f"[{t}]"
        json_type(d, source, where, dict, "a dict")
        flags = get_field(d, "flags", source, where)
        if not isinstance(flags, list) or not all(isinstance(f, str) for f in flags):
            raise DatasetFormatError(source, f"{where}.flags", "a list of strings", repr(flags)[:80])
        for key in ("losses", "timings_s"):
            values = d.get(key, {})
            json_type(values, source, f"{where}.{key}", dict, "a dict of name -> number")
            for name, v in values.items():
                if v is not None:
                    json_type(v, source, f"{where}.{key}.{name}", (int, float), "a number or null")
    return diags


def _check_hits(arrays: dict[str, np.ndarray], source: str, T: int) -> None:
    """The three hit arrays come together, with frame indices in [0, T)."""
    present = [k for k in _HIT_KEYS if k in arrays]
    if present and len(present) != len(_HIT_KEYS):
        missing = sorted(set(_HIT_KEYS) - set(present))
        raise DatasetFormatError(source, missing[0], f"present together with {present}", "missing")
    if present:
        check_index_range(arrays["hit_frames"], source, "hit_frames", T, "frame indices")


def _check_fingerprint(value: Any, source: str, field: str) -> None:
    if value is not None and not (isinstance(value, str) and re.fullmatch(r"[0-9a-f]{64}", value)):
        raise DatasetFormatError(source, field, "null or a SHA-256 hex digest (64 characters 0-9a-f)", repr(value)[:80])


def _check_result(res: MethodResult) -> tuple[str, dict, dict, dict]:
    """Validate in memory; return (source, header, body npz arrays, optional arrays)."""
    if not isinstance(res, MethodResult):
        raise TypeError(f"expected a MethodResult, got {type(res).__name__}")
    source = f"MethodResult {res.method!r} on {res.sequence!r}"
    if not isinstance(res.method, str) or not res.method:
        raise DatasetFormatError(source, "method", "a non-empty string", repr(res.method))
    check_name(res.sequence, source, "sequence")
    if res.coord_frame not in COORD_FRAMES:
        raise DatasetFormatError(source, "coord_frame", f"one of {COORD_FRAMES}", repr(res.coord_frame))
    seed = res.seed.item() if isinstance(res.seed, np.generic) else res.seed
    if seed is not None:
        json_type(seed, source, "seed", int, "an integer or None")
    dims = {"T": len(res.diagnostics) if isinstance(res.diagnostics, list) else -1}
    # to_jsonable rejects NaN/inf anywhere, naming the path (e.g. diagnostics[2].losses.stage1).
    diagnostics = _check_diagnostics(to_jsonable(res.diagnostics, source, "diagnostics"), source, "diagnostics", None)
    if dims["T"] < 1:
        raise DatasetFormatError(source, "diagnostics", "one dict per frame (T >= 1)", f"{len(diagnostics)} entries")
    body = check_body_params(res.body, source, dims, prefix="body.")
    optional = check_arrays(vars(res), _BODY_SPECS + _SCENE_SPECS + _HIT_SPECS, source, dims, strict=False)
    _check_hits(optional, source, dims["T"])
    json_type(res.config, source, "config", dict, "a dict")
    to_jsonable(res.config, source, "config")
    json_type(res.package_versions, source, "package_versions", dict, "a dict")
    _check_fingerprint(res.data_fingerprint, source, "data_fingerprint")
    header = {
        "format_version": FORMAT_VERSION, "kind": "mcd-results", "method": res.method, "sequence": res.sequence,
        "num_frames": dims["T"], "coord_frame": res.coord_frame, "seed": seed,
        "package_versions": res.package_versions,
        "has_body_points": any(k in optional for k in ("joints", "vertices", "body_contacts")),
        "has_scene_vertices": "scene_vertices" in optional,
        "has_scene_hits": "hit_points" in optional,
        "data_fingerprint": res.data_fingerprint,
    }
    return source, {"header": header, "diagnostics": diagnostics}, body, optional


def write_results(out_root: str | os.PathLike, result: MethodResult, *, overwrite: bool = False) -> Path:
    """Validate ``result`` and write it atomically as ``out_root/<result.sequence>/``.

    Raises DatasetFormatError naming the field for invalid content (NaN in a loss, a wrong
    shape, ...), FileExistsError when the folder exists and not ``overwrite``.
    """
    source, docs, body, optional = _check_result(result)
    final = Path(out_root) / result.sequence
    with atomic_directory(final, overwrite) as tmp:
        save_npz(tmp / BODY_PARAMS_NPZ, body)
        body_points = {k: optional[k] for k in ("joints", "vertices", "body_contacts") if k in optional}
        if body_points:
            save_npz(tmp / BODY_NPZ, body_points)
        if "scene_vertices" in optional:
            save_npz(tmp / SCENE_VERTICES_NPZ, {"scene_vertices": optional["scene_vertices"]})
        if "hit_points" in optional:
            save_npz(tmp / SCENE_HITS_NPZ, {k: optional[k] for k in _HIT_KEYS})
        write_json(tmp / CONFIG_JSON, result.config, f"{source} config")
        write_json(tmp / DIAGNOSTICS_JSON, docs["diagnostics"], f"{source} diagnostics")
        write_json(tmp / RESULT_JSON, docs["header"], source)  # last
    return final


def _read_header(path: Path) -> dict[str, Any]:
    src = str(path)
    data = read_json_object(path)
    check_format_version(data, src, FORMAT_VERSION)
    if get_field(data, "kind", src) != "mcd-results":
        raise DatasetFormatError(src, "kind", "'mcd-results'", repr(data["kind"]))
    json_type(get_field(data, "method", src), src, "method", str, "a string")
    check_name(get_field(data, "sequence", src), src, "sequence")
    json_positive(get_field(data, "num_frames", src), src, "num_frames", integer=True)
    if get_field(data, "coord_frame", src) not in COORD_FRAMES:
        raise DatasetFormatError(src, "coord_frame", f"one of {COORD_FRAMES}", repr(data["coord_frame"]))
    if get_field(data, "seed", src) is not None:
        json_type(data["seed"], src, "seed", int, "an integer or null")
    json_type(get_field(data, "package_versions", src), src, "package_versions", dict, "a JSON object")
    for key in ("has_body_points", "has_scene_vertices"):
        json_type(get_field(data, key, src), src, key, bool, "true or false")
    # Added after v1 shipped: results written before them have no hits and no data fingerprint.
    data.setdefault("has_scene_hits", False)
    json_type(data["has_scene_hits"], src, "has_scene_hits", bool, "true or false")
    data.setdefault("data_fingerprint", None)
    _check_fingerprint(data["data_fingerprint"], src, "data_fingerprint")
    return data


def _missing_files(res_dir: Path, header: dict[str, Any]) -> list[Path]:
    wanted = [res_dir / n for n in (CONFIG_JSON, BODY_PARAMS_NPZ, DIAGNOSTICS_JSON)]
    if header["has_body_points"]:
        wanted.append(res_dir / BODY_NPZ)
    if header["has_scene_vertices"]:
        wanted.append(res_dir / SCENE_VERTICES_NPZ)
    if header["has_scene_hits"]:
        wanted.append(res_dir / SCENE_HITS_NPZ)
    return [p for p in wanted if not p.is_file()]


def results_complete(res_dir: str | os.PathLike) -> bool:
    """True when ``res_dir`` holds a valid result.json and every file it implies."""
    res_dir = Path(res_dir)
    if is_temporary(res_dir) or not (res_dir / RESULT_JSON).is_file():
        return False
    try:
        return not _missing_files(res_dir, _read_header(res_dir / RESULT_JSON))
    except DatasetFormatError:
        return False


def read_results(
    res_dir: str | os.PathLike, num_frames: int | None = None, num_scene_vertices: int | None = None
) -> MethodResult:
    """Read and validate one per-sequence results folder.

    num_frames, num_scene_vertices: T and N of the sequence the result belongs to; a result
    of another length or scene size is then a DatasetFormatError.
    """
    res_dir = Path(res_dir)
    if not res_dir.is_dir():
        raise DatasetFormatError(res_dir, WHOLE_FILE, "a results folder", "no such directory")
    header = _read_header(res_dir / RESULT_JSON)
    T = header["num_frames"]
    if num_frames is not None and num_frames != T:
        raise DatasetFormatError(res_dir / RESULT_JSON, "num_frames", f"T={num_frames} (the sequence's frames)", str(T))
    missing = _missing_files(res_dir, header)
    if missing:
        raise DatasetFormatError(missing[0], WHOLE_FILE, f"a file present (listed by {RESULT_JSON})", "missing")
    dims = {"T": T} if num_scene_vertices is None else {"T": T, "N": num_scene_vertices}
    body = read_body_params(res_dir / BODY_PARAMS_NPZ, dims=dims)
    arrays: dict[str, np.ndarray] = {}
    if header["has_body_points"]:
        path = res_dir / BODY_NPZ
        data = load_npz(path, (), ("joints", "vertices", "body_contacts"))
        if not data:
            raise DatasetFormatError(path, "joints", "'joints' and/or 'vertices' arrays", "neither")
        arrays.update(check_arrays(data, _BODY_SPECS, str(path), dims, strict=True))
    if header["has_scene_vertices"]:
        path = res_dir / SCENE_VERTICES_NPZ
        arrays.update(check_arrays(load_npz(path, ("scene_vertices",)), _SCENE_SPECS, str(path), dims, strict=True))
    if header["has_scene_hits"]:
        path = res_dir / SCENE_HITS_NPZ
        arrays.update(check_arrays(load_npz(path, _HIT_KEYS), _HIT_SPECS, str(path), dims, strict=True))
        _check_hits(arrays, str(path), T)
    config = read_json_object(res_dir / CONFIG_JSON)
    diag_path = res_dir / DIAGNOSTICS_JSON
    diagnostics = _check_diagnostics(read_json(diag_path), str(diag_path), TOP_LEVEL, T)
    return MethodResult(
        method=header["method"], sequence=header["sequence"], body=body, diagnostics=diagnostics, config=config,
        seed=header["seed"], package_versions=header["package_versions"], coord_frame=header["coord_frame"],
        data_fingerprint=header["data_fingerprint"], **arrays,
    )


def list_results(out_root: str | os.PathLike) -> list[Path]:
    """Per-sequence result folders under ``out_root`` (those with result.json), sorted by name;
    a folder with result.json but missing files is a DatasetFormatError."""
    out_root = Path(out_root)
    dirs = sorted(p for p in out_root.iterdir() if p.is_dir() and not is_temporary(p) and (p / RESULT_JSON).is_file())
    for d in dirs:
        missing = _missing_files(d, _read_header(d / RESULT_JSON))
        if missing:
            raise DatasetFormatError(missing[0], WHOLE_FILE, f"a file present (listed by {RESULT_JSON})", "missing")
    return dirs
