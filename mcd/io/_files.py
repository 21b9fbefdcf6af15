"""File primitives shared by the ``mcd.io`` formats: atomic writes, deterministic npz,
checked JSON / npz / PNG reads. Every read failure is a DatasetFormatError naming the file."""
from __future__ import annotations

import contextlib
import json
import math
import os
import secrets
import shutil
import zipfile
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np

from mcd.io.errors import DatasetFormatError

WHOLE_FILE = "(file)"
# A fixed zip timestamp keeps npz files byte-identical across runs (determinism).
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


def _temp_sibling(path: Path, tag: str) -> Path:
    return path.with_name(f".{path.name}.{tag}-{os.getpid()}-{secrets.token_hex(4)}")


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to a temporary sibling of ``path``, then os.replace it into place."""
    path = Path(path)
    tmp = _temp_sibling(path, "tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


@contextlib.contextmanager
def atomic_directory(final: Path, overwrite: bool) -> Iterator[Path]:
    """Yield a temporary sibling directory of ``final``; rename it to ``final`` on success.

    On any exception the temporary directory is removed, so ``final`` is either absent,
    the previous complete version, or the new complete version. Stale temporaries of the
    same name left by a killed process are removed first (one writer per name).
    """
    final = Path(final)
    if final.exists() and not overwrite:
        raise FileExistsError(f"{final} already exists; pass overwrite=True to replace it")
    final.parent.mkdir(parents=True, exist_ok=True)
    for stale in final.parent.glob(f".{final.name}.tmp-*"):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = _temp_sibling(final, "tmp")
    tmp.mkdir()
    try:
        yield tmp
        if final.exists():
            # A non-empty directory cannot be os.replace'd: move the old one aside first.
            old = _temp_sibling(final, "old")
            os.rename(final, old)
            os.rename(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def is_temporary(path: Path) -> bool:
    """True for the hidden temporaries that ``atomic_directory`` / ``atomic_write_bytes`` use."""
    return path.name.startswith(".")


# ----------------------------------------------------------------------------- JSON


def to_jsonable(obj: Any, source: str, field: str) -> Any:
    """Convert NumPy scalars/arrays, tuples and paths to plain JSON values; reject NaN/inf."""
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise DatasetFormatError(source, field, "string keys", f"key {k!r} of type {type(k).__name__}")
            out[k] = to_jsonable(v, source, f"{field}.{k}" if field else k)
        return out
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v, source, f"{field}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist(), source, field)
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        raise DatasetFormatError(source, field, "a finite number", repr(obj))
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise DatasetFormatError(source, field, "a JSON-serialisable value", type(obj).__name__)


def write_json(path: str | os.PathLike, obj: Any, source: str | None = None) -> Path:
    """Atomically write ``obj`` as indented JSON (NumPy values converted, NaN rejected)."""
    path = Path(path)
    text = json.dumps(to_jsonable(obj, source or str(path), ""), indent=1, allow_nan=False)
    return atomic_write_bytes(path, (text + "\n").encode("utf-8"))


def read_json(path: str | os.PathLike, allow_nan: bool = False) -> Any:
    """Parse a JSON file; a missing, unreadable or invalid file is a DatasetFormatError.

    allow_nan: accept the non-standard NaN/Infinity literals (so that a caller can report
    them per field); otherwise they are an error for the whole file.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DatasetFormatError(path, WHOLE_FILE, "an existing file", "no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetFormatError(path, WHOLE_FILE, "a readable UTF-8 text file", str(e)) from None
    try:
        return json.loads(text, parse_constant=None if allow_nan else _reject_constant)
    except json.JSONDecodeError as e:
        raise DatasetFormatError(
            path, WHOLE_FILE, "valid JSON", f"{e.msg} at line {e.lineno} column {e.colno}"
        ) from None
    except ValueError as e:  # NaN / Infinity literals
        raise DatasetFormatError(path, WHOLE_FILE, "valid JSON with finite numbers", str(e)) from None


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-finite literal {name}")


# ----------------------------------------------------------------------------- npz


def save_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> Path:
    """Write a compressed ``.npz`` that ``np.load`` reads, byte-identical for equal inputs."""
    path = Path(path)
    tmp = _temp_sibling(path, "tmp")
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
            for key, arr in arrays.items():
                info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_EPOCH)
                info.compress_type = zipfile.ZIP_DEFLATED
                with zf.open(info, "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, np.asanyarray(arr), allow_pickle=False)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def load_npz(
    path: str | os.PathLike, required: tuple[str, ...], optional: tuple[str, ...] = ()
) -> dict[str, np.ndarray]:
    """Read the ``required`` (and present ``optional``) arrays of an npz, fully into memory."""
    path = Path(path)
    if not path.is_file():
        raise DatasetFormatError(path, WHOLE_FILE, "an existing .npz file", "no such file")
    try:
        with np.load(path, allow_pickle=False) as npz:
            keys = set(npz.files)
            missing = [k for k in required if k not in keys]
            if missing:
                raise DatasetFormatError(
                    path, missing[0], "an array under this key", f"missing (keys present: {sorted(keys)})"
                )
            return {k: npz[k] for k in (*required, *optional) if k in keys}
    except DatasetFormatError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as e:
        raise DatasetFormatError(path, WHOLE_FILE, "a valid .npz archive", f"{type(e).__name__}: {e}") from None


# ----------------------------------------------------------------------------- images


def write_image(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Write (H, W) uint8/uint16 or (H, W, 3) uint8 RGB as PNG (or JPEG by suffix)."""
    path = Path(path)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(path.suffix, image)
    if not ok:
        raise OSError(f"{path}: OpenCV could not encode a {image.dtype} image of shape {image.shape}")
    return atomic_write_bytes(path, buf.tobytes())


def read_image(path: str | os.PathLike, field: str = WHOLE_FILE) -> np.ndarray:
    """Decode an image file unchanged: (H, W) gray (uint8/uint16) or (H, W, 3) RGB."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DatasetFormatError(path, field, "an existing image file", "no such file") from None
    image = None
    if data:
        try:
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        except cv2.error:
            image = None
    if image is None:
        raise DatasetFormatError(
            path, field, f"a decodable {path.suffix} image", f"undecodable data ({len(data)} bytes)"
        )
    if image.ndim == 3:
        if image.shape[2] == 4:
            image = image[:, :, :3]
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return image
