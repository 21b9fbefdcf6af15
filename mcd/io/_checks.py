"""Shape/dtype/value checks shared by the readers and writers of ``mcd.io``.

Shapes are given with symbolic dimensions (``("T", "V", 3)``) bound in a shared ``dims``
dict, so one set of letters stays consistent across all the files of a sequence.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from mcd.io._files import read_json
from mcd.io.errors import DatasetFormatError

Shape = tuple[int | str | None, ...]
TOP_LEVEL = "(top level)"
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


def check_name(value: Any, source: str, field: str) -> str:
    """A sequence name usable as a folder name: letters, digits, '_', '.', '-', not hidden."""
    if not isinstance(value, str) or not _NAME_RE.match(value):
        raise DatasetFormatError(
            source, field, "a folder name of letters, digits, '_', '.', '-' (not starting with '.')", repr(value)
        )
    return value


def _fmt_shape(shape: Shape, dims: dict[str, int]) -> str:
    parts = []
    for s in shape:
        if isinstance(s, str):
            parts.append(f"{s}={dims[s]}" if s in dims else s)
        else:
            parts.append("*" if s is None else str(s))
    return "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"


def check_array(
    value: Any,
    source: str,
    field: str,
    shape: Shape,
    dims: dict[str, int],
    *,
    dtype: np.dtype | type | None = None,
    kinds: str | None = None,
    finite: bool = False,
) -> np.ndarray:
    """Check one array and bind its symbolic dimensions; return it unchanged.

    dtype: exact dtype required (readers: the documented on-disk dtype).
    kinds: allowed ``dtype.kind`` letters instead (writers: anything castable, e.g. "fiu").
    finite: reject NaN/inf.
    """
    if not isinstance(value, np.ndarray):
        raise DatasetFormatError(source, field, "a NumPy array", type(value).__name__)
    expected = _fmt_shape(shape, dims)
    if value.ndim != len(shape):
        raise DatasetFormatError(source, field, f"shape {expected}", f"shape {value.shape}")
    bound = {}
    for size, spec in zip(value.shape, shape):
        want = dims.get(spec, bound.get(spec)) if isinstance(spec, str) else spec
        if want is not None and size != want:
            raise DatasetFormatError(source, field, f"shape {expected}", f"shape {value.shape}")
        if isinstance(spec, str):
            bound[spec] = size
    if dtype is not None and value.dtype != np.dtype(dtype):
        raise DatasetFormatError(source, field, f"dtype {np.dtype(dtype)}", f"dtype {value.dtype}")
    if kinds is not None and value.dtype.kind not in kinds:
        names = {"f": "float", "i": "int", "u": "uint", "b": "bool", "U": "str"}
        want = " or ".join(names.get(k, k) for k in kinds)
        raise DatasetFormatError(source, field, f"a {want} array", f"dtype {value.dtype}")
    if finite and value.dtype.kind in "fc":
        bad = ~np.isfinite(value)
        if bad.any():
            first = tuple(int(i) for i in np.argwhere(bad)[0])
            raise DatasetFormatError(
                source, field, "finite values", f"{int(bad.sum())} NaN/inf values (first at index {first})"
            )
    dims.update(bound)
    return value


@dataclass(frozen=True)
class ArraySpec:
    """One documented array: ``key`` in its file, symbolic ``shape``, on-disk ``dtype``;
    a writer accepts any of ``kinds`` and casts to ``dtype``."""

    key: str
    shape: Shape
    dtype: type
    kinds: str
    optional: bool = False


def check_arrays(
    values: Mapping[str, Any],
    specs: tuple[ArraySpec, ...],
    source: str,
    dims: dict[str, int],
    strict: bool,
    prefix: str = "",
) -> dict[str, np.ndarray]:
    """Check ``values[spec.key]`` for every spec; return them in the documented dtypes.

    strict (readers): the exact dtype is required. Otherwise (writers) any dtype of the
    spec's kinds is cast. Optional arrays may be absent or None and are then left out.
    Floats must be finite. ``prefix`` is prepended to field names ("gt." for in-memory GT).
    """
    out = {}
    for spec in specs:
        value = values.get(spec.key)
        if value is None:
            if spec.optional:
                continue
            raise DatasetFormatError(source, prefix + spec.key, "an array", "None / missing")
        check_array(
            value, source, prefix + spec.key, spec.shape, dims,
            dtype=spec.dtype if strict else None, kinds=None if strict else spec.kinds, finite=True,
        )
        out[spec.key] = value.astype(spec.dtype, copy=False)
    return out


def check_index_range(value: np.ndarray, source: str, field: str, upper: int, what: str) -> None:
    """Integer array with every entry in [0, upper)."""
    if value.size and (value.min() < 0 or value.max() >= upper):
        raise DatasetFormatError(
            source, field, f"indices in [0, {upper}) ({what})", f"range [{value.min()}, {value.max()}]"
        )


def check_intrinsics(K: np.ndarray, source: str, field: str) -> None:
    """(3, 3) pinhole intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0."""
    if not (K[0, 0] > 0 and K[1, 1] > 0 and K[1, 0] == 0 and np.array_equal(K[2], [0.0, 0.0, 1.0])):
        raise DatasetFormatError(
            source, field, "[[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0", str(K.tolist())
        )


def check_rigid(T: np.ndarray, source: str, field: str, tol: float) -> None:
    """(4, 4) homogeneous rigid transform: rotation block orthonormal with det +1."""
    R = T[:3, :3]
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=tol):
        raise DatasetFormatError(source, field, "last row [0, 0, 0, 1]", str(T[3].tolist()))
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if err > tol or abs(det - 1.0) > tol:
        raise DatasetFormatError(
            source, field, f"a rotation block (R R^T = I, det = +1, tolerance {tol})",
            f"max |R R^T - I| = {err:.3g}, det = {det:.6g}",
        )


# ----------------------------------------------------------------------------- JSON values


def get_field(obj: Any, key: str, source: str, prefix: str = "") -> Any:
    """``obj[key]`` of a JSON object, with an error naming ``prefix.key`` when it is absent."""
    path = f"{prefix}.{key}" if prefix else key
    if not isinstance(obj, dict):
        raise DatasetFormatError(source, prefix or TOP_LEVEL, "a JSON object", type(obj).__name__)
    if key not in obj:
        raise DatasetFormatError(source, path, "this field to be present", f"missing (fields present: {sorted(obj)})")
    return obj[key]


def read_json_object(path) -> dict[str, Any]:
    """Parse a JSON file whose top level must be an object."""
    return json_type(read_json(path), str(path), TOP_LEVEL, dict, "a JSON object")


def check_format_version(data: dict[str, Any], source: str, supported: int) -> int:
    """The ``format_version`` field must be the integer this reader supports."""
    version = json_type(get_field(data, "format_version", source), source, "format_version", int, "an integer")
    if version != supported:
        raise DatasetFormatError(
            source, "format_version", f"{supported} (the version this reader supports)", repr(version)
        )
    return version


def json_type(value: Any, source: str, field: str, types: type | tuple[type, ...], what: str) -> Any:
    """Check a JSON value's Python type (bool is not accepted as a number)."""
    if isinstance(value, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise DatasetFormatError(source, field, what, f"bool {value!r}")
    if not isinstance(value, types):
        raise DatasetFormatError(source, field, what, f"{type(value).__name__} {_short(value)}")
    return value


def json_positive(value: Any, source: str, field: str, integer: bool) -> int | float:
    """A positive int (``integer``) or a positive finite number."""
    what = "a positive integer" if integer else "a positive number"
    json_type(value, source, field, int if integer else (int, float), what)
    if not (value > 0 and math.isfinite(value)):
        raise DatasetFormatError(source, field, what, repr(value))
    return value


def json_array(value: Any, source: str, field: str, shape: tuple[int, ...]) -> np.ndarray:
    """Nested JSON number lists of exactly ``shape``, as float64."""
    expected = f"nested number lists of shape {shape}"
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in _leaves(value)):
        raise DatasetFormatError(source, field, expected, _short(value))
    try:
        arr = np.asarray(value, dtype=np.float64)
    except ValueError:  # ragged
        raise DatasetFormatError(source, field, expected, _short(value)) from None
    if arr.shape != shape:
        raise DatasetFormatError(source, field, f"shape {shape}", f"shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise DatasetFormatError(source, field, "finite numbers", _short(value))
    return arr


def _leaves(value: Any):
    if isinstance(value, list):
        for v in value:
            yield from _leaves(v)
    else:
        yield value


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."
