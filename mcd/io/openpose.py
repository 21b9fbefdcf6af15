"""OpenPose JSON keypoints (format version 1.3): BODY_25 body, optional hands and face.

A file holds ``{"version": 1.3, "people": [{"pose_keypoints_2d": [x0, y0, c0, x1, ...],
"hand_left_keypoints_2d": [...], "hand_right_keypoints_2d": [...], "face_keypoints_2d": [...],
...}]}``; each block is flat (x, y, confidence) triplets in pixels, confidence 0 = missing.
Pixel coordinates follow OpenCV: pixel centres at integers, so the image spans
[-0.5, W - 0.5] x [-0.5, H - 0.5].
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mcd.io._checks import get_field, json_type
from mcd.io._files import atomic_write_bytes, read_json
from mcd.io.errors import DatasetFormatError

OPENPOSE_JSON_VERSION = 1.3
NUM_BODY25 = 25
NUM_HAND = 21
NUM_FACE = 70
BODY25_NAMES = (
    "Nose", "Neck", "RShoulder", "RElbow", "RWrist", "LShoulder", "LElbow", "LWrist",
    "MidHip", "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "REye",
    "LEye", "REar", "LEar", "LBigToe", "LSmallToe", "LHeel", "RBigToe", "RSmallToe", "RHeel",
)
_BLOCKS = (  # (attribute, JSON key, keypoint count)
    ("body", "pose_keypoints_2d", NUM_BODY25),
    ("hand_left", "hand_left_keypoints_2d", NUM_HAND),
    ("hand_right", "hand_right_keypoints_2d", NUM_HAND),
    ("face", "face_keypoints_2d", NUM_FACE),
)
_EMPTY_3D = ("pose_keypoints_3d", "face_keypoints_3d", "hand_left_keypoints_3d", "hand_right_keypoints_3d")


@dataclass
class OpenPosePerson:
    """One detected person. body: (25, 3) BODY_25 (x, y, c) float32; hand_left, hand_right:
    (21, 3) or None when absent; face: (70, 3) or None."""

    body: np.ndarray
    hand_left: np.ndarray | None = None
    hand_right: np.ndarray | None = None
    face: np.ndarray | None = None

    @property
    def score(self) -> float:
        """Summed body confidence, used to pick the most confident person."""
        return float(self.body[:, 2].sum())


def _point_name(field: str, i: int, count: int) -> str:
    """``field[i]``, with the BODY_25 joint name for a 25-point body block."""
    return f"{field}[{i}]" + (f" ({BODY25_NAMES[i]})" if count == NUM_BODY25 else "")


def confident_outside(keypoints: np.ndarray, width: int, height: int) -> np.ndarray:
    """(K,) bool: keypoints (K, 3) with confidence > 0 outside the image [-0.5, W - 0.5] x [-0.5, H - 0.5]."""
    x, y, conf = keypoints[:, 0], keypoints[:, 1], keypoints[:, 2]
    return (conf > 0) & ((x < -0.5) | (x > width - 0.5) | (y < -0.5) | (y > height - 0.5))


def validate_keypoints(
    keypoints: np.ndarray,
    width: int | None,
    height: int | None,
    source: str | os.PathLike,
    field: str = "pose_keypoints_2d",
) -> np.ndarray:
    """Check (K, 3) keypoints (x, y, confidence) in pixels; return them unchanged.

    Raises DatasetFormatError naming ``source``, ``field`` and the keypoint for: a wrong
    shape, NaN/inf anywhere, a confidence outside [0, 1], and (when width/height are given)
    a point with confidence > 0 outside the image [-0.5, W - 0.5] x [-0.5, H - 0.5].
    """
    source = str(source)
    if not isinstance(keypoints, np.ndarray) or keypoints.dtype.kind not in "fiu":
        raise DatasetFormatError(source, field, "a numeric (K, 3) array", type(keypoints).__name__)
    if keypoints.ndim != 2 or keypoints.shape[1] != 3:
        raise DatasetFormatError(source, field, "shape (K, 3) of (x, y, confidence)", f"shape {keypoints.shape}")
    bad = ~np.isfinite(keypoints)
    if bad.any():
        i, j = (int(v) for v in np.argwhere(bad)[0])
        raise DatasetFormatError(
            source, _point_name(field, i, len(keypoints)), "finite (x, y, confidence)",
            f"{'xyc'[j]} = {keypoints[i, j]} ({int(bad.any(axis=1).sum())} keypoints with NaN/inf)",
        )
    conf = keypoints[:, 2]
    out = np.flatnonzero((conf < 0) | (conf > 1))
    if out.size:
        i = int(out[0])
        raise DatasetFormatError(source, _point_name(field, i, len(keypoints)), "confidence in [0, 1]", f"{conf[i]}")
    if width is not None and height is not None:
        x, y = keypoints[:, 0], keypoints[:, 1]
        outside = confident_outside(keypoints, width, height)
        if outside.any():
            i = int(np.flatnonzero(outside)[0])
            raise DatasetFormatError(
                source, _point_name(field, i, len(keypoints)),
                f"a point inside the {width}x{height} image ([-0.5, {width - 0.5}] x [-0.5, {height - 0.5}])",
                f"(x, y) = ({x[i]:.2f}, {y[i]:.2f}) with confidence {conf[i]:.3f} "
                f"({int(outside.sum())} such keypoints)",
            )
    return keypoints


def read_openpose_people(
    path: str | os.PathLike, image_size: tuple[int, int] | None = None
) -> list[OpenPosePerson]:
    """Every person of an OpenPose JSON file, validated.

    image_size: (width, height); when given, confident points outside the image are errors.
    """
    path = Path(path)
    src = str(path)
    data = read_json(path, allow_nan=True)  # NaN literals are reported per keypoint below
    people = json_type(get_field(data, "people", src), src, "people", list, "a list of people")
    width, height = image_size if image_size is not None else (None, None)
    result = []
    for p, person in enumerate(people):
        prefix = f"people[{p}]"
        json_type(person, src, prefix, dict, "a JSON object")
        blocks = {}
        for attr, key, count in _BLOCKS:
            field = f"{prefix}.{key}"
            if attr == "body":
                values = get_field(person, key, src, prefix)
            else:
                values = person.get(key, [])
            json_type(values, src, field, list, "a flat list of numbers")
            if attr != "body" and not values:
                blocks[attr] = None
                continue
            if len(values) != 3 * count:
                hint = " (COCO-18 output; BODY_25 is required)" if attr == "body" and len(values) == 54 else ""
                raise DatasetFormatError(
                    src, field, f"{3 * count} values ({count} x (x, y, confidence))", f"{len(values)} values{hint}"
                )
            for i, v in enumerate(values):
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    name = _point_name(field, i // 3, count)
                    raise DatasetFormatError(src, name, "numbers", f"{type(v).__name__} {v!r}")
            kps = np.asarray(values, dtype=np.float32).reshape(count, 3)
            blocks[attr] = validate_keypoints(kps, width, height, src, field)
        result.append(OpenPosePerson(**blocks))
    return result


def read_openpose_person(
    path: str | os.PathLike, image_size: tuple[int, int] | None = None
) -> OpenPosePerson:
    """The most confident person (largest summed body confidence) of an OpenPose JSON file,
    with hands/face where present; all-zero body and no hands/face when nobody is detected."""
    people = read_openpose_people(path, image_size)
    if not people:
        return OpenPosePerson(body=np.zeros((NUM_BODY25, 3), np.float32))
    return max(people, key=lambda person: person.score)  # max keeps the first of equal scores


def read_openpose_json(path: str | os.PathLike, image_size: tuple[int, int] | None = None) -> np.ndarray:
    """(25, 3) float32 BODY_25 keypoints of the most confident person; zeros when none."""
    return read_openpose_person(path, image_size).body


@dataclass
class FrameKeypoints:
    """The BODY_25 keypoints a frame is fitted with. keypoints: (25, 3) float32; outside: how many
    confident points of that person lay outside the image and were dropped (confidence set to 0)."""

    keypoints: np.ndarray
    outside: int

    @property
    def flags(self) -> list[str]:
        """The frame's input flags (docs/results-format.md): ``keypoints_outside_image`` or none."""
        return ["keypoints_outside_image"] if self.outside else []


def read_frame_keypoints(path: str | os.PathLike, image_size: tuple[int, int]) -> FrameKeypoints:
    """The most confident person's BODY_25 keypoints of an OpenPose JSON file, for fitting.

    Unlike ``read_openpose_json(path, image_size)`` a confident point outside the
    (width, height) image is not an error: detectors place points a pixel or so past the border
    and on people who leave the frame. The point is dropped and counted, and only the person that
    is fitted is looked at (another one partly outside the image is no concern of the fit).
    Malformed files and NaN/inf still raise DatasetFormatError.
    """
    body = read_openpose_person(path).body.copy()
    outside = confident_outside(body, *image_size)
    body[outside, 2] = 0.0
    return FrameKeypoints(keypoints=body, outside=int(outside.sum()))


def write_openpose_json(
    path: str | os.PathLike,
    keypoints: np.ndarray,
    *,
    hand_left: np.ndarray | None = None,
    hand_right: np.ndarray | None = None,
    face: np.ndarray | None = None,
    image_size: tuple[int, int] | None = None,
) -> Path:
    """Atomically write one person as OpenPose JSON 1.3.

    keypoints: (25, 3) BODY_25 (x, y, c); hand_left/hand_right: (21, 3); face: (70, 3).
    All-zero keypoints with no hands/face write ``"people": []`` (what OpenPose writes when it
    detects nobody), which reads back as zeros. Values are stored as float32, exactly.
    image_size: (width, height) to also reject confident points outside the image.
    """
    path = Path(path)
    width, height = image_size if image_size is not None else (None, None)
    given = {"body": keypoints, "hand_left": hand_left, "hand_right": hand_right, "face": face}
    person: dict[str, list] = {"person_id": [-1]}
    for attr, key, count in _BLOCKS:
        if given[attr] is None:
            person[key] = []
            continue
        arr = validate_keypoints(np.asarray(given[attr]), width, height, path, key)
        if arr.shape[0] != count:
            raise DatasetFormatError(path, key, f"shape ({count}, 3)", f"shape {arr.shape}")
        person[key] = [float(v) for v in np.asarray(arr, np.float32).ravel()]
    for key in _EMPTY_3D:
        person[key] = []
    nobody = not np.any(np.asarray(keypoints)) and hand_left is None and hand_right is None and face is None
    doc = {"version": OPENPOSE_JSON_VERSION, "people": [] if nobody else [person]}
    return atomic_write_bytes(path, json.dumps(doc, allow_nan=False).encode("utf-8"))


__all__ = [
    "BODY25_NAMES", "OPENPOSE_JSON_VERSION", "FrameKeypoints", "confident_outside", "OpenPosePerson", "read_frame_keypoints",
    "read_openpose_json", "read_openpose_people", "read_openpose_person", "validate_keypoints", "write_openpose_json",
]
