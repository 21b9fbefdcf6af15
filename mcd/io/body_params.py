"""Body-parameter npz files (``gt/body_params.npz`` and results' ``body_params.npz``).

Keys: ``model`` and ``model_version`` (0-d str), ``shape`` (T, S), ``pose`` (T, P, 3),
``global_orient`` (T, 3), ``transl`` (T, 3), float64 (radians, metres); readers also accept
other real dtypes (mcd.body.save_params writes float32) and return float64.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mcd.io._checks import ArraySpec, check_arrays
from mcd.io._files import load_npz, save_npz
from mcd.io.errors import DatasetFormatError
from mcd.io.structures import BodyParamsNP

BODY_PARAM_SPECS = (
    ArraySpec("shape", ("T", "S"), np.float64, "fiu"),
    ArraySpec("pose", ("T", "P", 3), np.float64, "fiu"),
    ArraySpec("global_orient", ("T", 3), np.float64, "fiu"),
    ArraySpec("transl", ("T", 3), np.float64, "fiu"),
)


def check_body_params(
    params: BodyParamsNP, source: str, dims: dict[str, int], prefix: str = ""
) -> dict[str, np.ndarray]:
    """Validate an in-memory BodyParamsNP (binding T, S, P in ``dims``); return the npz arrays."""
    if not isinstance(params, BodyParamsNP):
        raise DatasetFormatError(source, prefix.rstrip(".") or "body", "a BodyParamsNP", type(params).__name__)
    for key in ("model", "model_version"):
        value = getattr(params, key)
        if not isinstance(value, str) or (key == "model" and not value):
            what = "a non-empty string" if key == "model" else "a string"
            raise DatasetFormatError(source, prefix + key, what, repr(value))
    arrays = check_arrays(vars(params), BODY_PARAM_SPECS, source, dims, strict=False, prefix=prefix)
    return {"model": np.array(params.model), "model_version": np.array(params.model_version), **arrays}


def write_body_params(path: str | os.PathLike, params: BodyParamsNP) -> Path:
    """Validate and atomically write T frames of body parameters as npz."""
    path = Path(path)
    return save_npz(path, check_body_params(params, str(path), {}))


def read_body_params(
    path: str | os.PathLike, num_frames: int | None = None, dims: dict[str, int] | None = None
) -> BodyParamsNP:
    """Read and validate a body-parameter npz.

    num_frames: expected T (error when different). dims: shared symbolic dimensions to
    check against and bind (T, S, P), for readers that validate several files together.
    """
    path = Path(path)
    dims = {} if dims is None else dims
    if num_frames is not None:
        dims.setdefault("T", num_frames)
    data = load_npz(path, ("model", "model_version") + tuple(s.key for s in BODY_PARAM_SPECS))
    names = {}
    for key in ("model", "model_version"):
        value = data[key]
        if value.shape != () or value.dtype.kind != "U":
            raise DatasetFormatError(path, key, "a 0-d str array", f"shape {value.shape} dtype {value.dtype}")
        names[key] = str(value)
    # Not strict: float32 files written by mcd.body.save_params share this layout.
    arrays = check_arrays(data, BODY_PARAM_SPECS, str(path), dims, strict=False)
    return BodyParamsNP(**names, **arrays)
