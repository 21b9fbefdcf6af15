"""In-memory structures of dataset format v1 (docs/dataset-format.md).

Arrays are NumPy. Shapes use the letters of docs/conventions.md: T frames, V body
vertices, N scene vertices, F faces, J joints, K keypoints, H x W images.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

FORMAT_VERSION = 1


@dataclass
class SceneMesh:
    """Rest scene mesh in world coordinates (z up).

    vertices: (N, 3) float64, metres.
    faces: (F, 3) int64, counter-clockwise seen from outside (outward normals).
    labels: (N,) int32, index into ``label_names`` (semantic class per vertex).
    label_names: list of semantic class names, e.g. ["floor", "sofa_frame", "sofa_seat"].
    deformable: (N,) bool, True on soft parts.
    part_ids: (N,) int32, the object instance each vertex belongs to (one closed surface each).
    """

    vertices: np.ndarray
    faces: np.ndarray
    labels: np.ndarray
    label_names: list[str]
    deformable: np.ndarray
    part_ids: np.ndarray


@dataclass
class CameraInfo:
    """Static pinhole camera with OpenCV distortion.

    K: (3, 3) intrinsics. dist: (5,) k1, k2, p1, p2, k3.
    world_to_camera: (4, 4) rigid transform, OpenCV camera frame (x right, y down, z forward).
    width, height: image size in pixels.
    """

    K: np.ndarray
    dist: np.ndarray
    world_to_camera: np.ndarray
    width: int
    height: int


@dataclass
class BodyParamsNP:
    """Body-model parameters for T frames (NumPy mirror of ``mcd.body.BodyParams``).

    model: body model name ("anny" or "smplx"); model_version: its package/file version.
    shape: (T, S) Anny phenotypes in [0, 1] or SMPL-X betas.
    pose: (T, J, 3) axis-angle per articulated joint (the root excluded).
    global_orient: (T, 3) axis-angle of the root. transl: (T, 3) metres.
    """

    model: str
    model_version: str
    shape: np.ndarray
    pose: np.ndarray
    global_orient: np.ndarray
    transl: np.ndarray


@dataclass
class FrameInputs:
    """What the method sees for one frame (all in image space of the camera).

    rgb: (H, W, 3) uint8. depth: (H, W) float32 metres (0 = no surface).
    person_mask: (H, W) bool (the detector's mask). occluder_mask: (H, W) bool.
    keypoints: (25, 3) float32 OpenPose BODY_25 (x, y, confidence); confidence 0 = missing.
    """

    rgb: np.ndarray
    depth: np.ndarray
    person_mask: np.ndarray
    occluder_mask: np.ndarray
    keypoints: np.ndarray


@dataclass
class GroundTruth:
    """Exact ground truth of a sequence, T frames.

    body: settled body parameters per frame.
    joints: (T, J, 3) and vertices: (T, V, 3) of the posed body, world frame.
    scene_vertices: (T, N, 3) deformed scene, same vertex order as the rest mesh.
    body_contact: (T, V) bool, body vertices within 1 cm of the deformed scene.
    scene_contact: (T, N) bool, scene vertices touched by the body.
    contact_forces: (T,) float, summed contact normal force on the body (N).
    certificates: per-frame dicts (force_ratio, max_speed, warnings, ...).
    sim_meta: simulation metadata (timestep, solver, materials, ...).
    occlusion_fraction: (T,) float, achieved fraction of the requested occlusion target.
    """

    body: BodyParamsNP
    joints: np.ndarray
    vertices: np.ndarray
    scene_vertices: np.ndarray
    body_contact: np.ndarray
    scene_contact: np.ndarray
    contact_forces: np.ndarray
    certificates: list[dict[str, Any]]
    sim_meta: dict[str, Any]
    occlusion_fraction: np.ndarray | None = None


@dataclass
class Sequence:
    """One recorded or generated sequence.

    frames: list of T FrameInputs (or an ``mcd.io.lazy.LazyFrames`` that reads each frame on
    access); fps: nominal frame rate. gt is None for real recordings.
    meta: free-form per-sequence metadata, stored in sequence.json (the dataset-wide generator
    config, seed and package versions are in dataset.json).
    frame_times: (T,) float64 seconds, strictly increasing, when the frames are not evenly spaced
    at ``fps`` (a recording that dropped frames); None: frame t is at t / fps.
    frame_flags: {t: [flag, ...]} what the reader found wrong with frame t's inputs and worked
    around (a missing file, keypoints outside the image; docs/results-format.md); the fit reports
    them in that frame's diagnostics.
    """

    name: str
    scene: SceneMesh
    camera: CameraInfo
    frames: list[FrameInputs]
    fps: float
    gt: GroundTruth | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    frame_times: np.ndarray | None = None
    frame_flags: dict[int, list[str]] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        """T, the number of frames."""
        return len(self.frames)

    def frame_gaps(self) -> np.ndarray:
        """(T,) float64 time from frame t-1 to frame t in nominal frame periods (1 / fps); frame 0
        and evenly spaced frames have 1. The temporal terms allow a longer step over a longer gap.
        A gap within FRAME_GAP_SNAP of a whole number of periods is that number: frame names
        round times to milliseconds, and a dropped frame is a whole period."""
        from mcd.tolerances import FRAME_GAP_SNAP

        T = self.num_frames
        if self.frame_times is None:
            return np.ones(T)
        times = np.asarray(self.frame_times, np.float64)
        if times.shape != (T,):
            raise ValueError(f"frame_times: expected shape ({T},) (T,), got {times.shape}")
        gaps = np.ones(T)
        gaps[1:] = np.diff(times) * float(self.fps)
        whole = np.rint(gaps)
        snap = (np.abs(gaps - whole) <= FRAME_GAP_SNAP) & (whole >= 1)
        gaps[snap] = whole[snap]
        return gaps

    def fingerprint(self) -> str:
        """SHA-256 (hex) of what a method is given: the name, frame count and rate (and frame times,
        when uneven), camera, scene (vertices, faces, labels, deformable mask) and every frame's
        keypoints; not the images, nor the ground truth. Results carry it, so that evaluation can tell results of another
        dataset whose sequences share these names (every generated dataset names them alike)."""
        import hashlib

        h = hashlib.sha256()
        h.update(f"{self.name}\0{self.num_frames}\0{float(self.fps)!r}\0".encode())
        c = self.camera
        h.update(f"{int(c.width)}x{int(c.height)}\0".encode())
        # One dtype per field, whatever the caller holds: files store keypoints as float32.
        keypoints = np.asarray(self.keypoints_array(), np.float32).astype(np.float64)
        floats = (c.K, c.dist, c.world_to_camera, self.scene.vertices, keypoints)
        ints = (self.scene.faces, self.scene.labels, self.scene.deformable)
        for a, dtype in [(a, "<f8") for a in floats] + [(a, "<i8") for a in ints]:
            a = np.ascontiguousarray(a, dtype=dtype)
            h.update(f"{a.shape}\0".encode())
            h.update(a.tobytes())
        if self.frame_times is not None:  # absent from the hash without times, so older results still match
            h.update(np.ascontiguousarray(self.frame_times, "<f8").tobytes())
        return h.hexdigest()

    def keypoints_array(self) -> np.ndarray:
        """(T, 25, 3) float32 BODY_25 keypoints of all frames, without decoding lazy images."""
        preloaded = getattr(self.frames, "keypoints", None)
        if preloaded is not None:
            return preloaded
        if not self.frames:
            return np.zeros((0, 25, 3), np.float32)
        return np.stack([np.asarray(f.keypoints, np.float32) for f in self.frames])
