"""A PROX-style recording written in PROX's real conventions from a sequence with known ground truth.

What a real PROX capture looks like to a reader (docs/dataset-format.md, "PROX-style"): colour frames
and masks stored mirrored (the Kinect's), OpenPose keypoints of the unmirrored frame with a second,
less confident person partly outside the image, the fitting intrinsics in a PROX.yaml-style config
(Color.json holds another camera with distortion), a cam2world rounded to 4 decimals, the labels in
a PROX-E ``scenes_semantics/<scene>_withlabels.ply`` (mpcat40 index x 5 in the red channel), and
timestamped frame names with one frame dropped.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import trimesh

from mcd.body import load_body_model
from mcd.camera import project_points
from mcd.io import Sequence
from mcd.io.openpose import NUM_BODY25
from mcd.io.prox import MPCAT40, MPCAT40_RED_STEP

SCENE = "N0Sofa"
RECORDING = f"{SCENE}_00034_01"
#: mpcat40 class of each of the fixture scene's labels.
PROX_LABELS = {"floor": "floor", "seat": "sofa"}


def stem(i: int, fps: float = 30.0) -> str:
    """PROX's frame name of frame i (1-based in the name) at time i / fps."""
    ms = int(round(1000 * i / fps))
    return f"s001_frame_{i + 1:05d}__00.00.{ms // 1000:02d}.{ms % 1000:03d}"


def person_mask(seq: Sequence, t: int) -> np.ndarray:
    """(H, W) bool silhouette of the ground-truth body in frame t (its triangles rasterised)."""
    model = load_body_model(seq.gt.body.model, "full")
    cam = seq.camera
    v = seq.gt.vertices[t].astype(np.float64)
    w2c = np.asarray(cam.world_to_camera)
    uv = project_points(v @ w2c[:3, :3].T + w2c[:3, 3], cam.K, cam.dist)
    mask = np.zeros((cam.height, cam.width), np.uint8)
    cv2.fillPoly(mask, list(np.round(uv[np.asarray(model.faces)]).astype(np.int32)), 1)
    return mask.astype(bool)


def write_prox_recording(root: Path, seq: Sequence, drop: int = 2, outside_frame: int = 0) -> Path:
    """Write ``seq`` (with ground truth) under ``root`` as PROX recording RECORDING; return its folder.

    drop: the frame left out (its name's timestamp is skipped, as a real dropped frame);
    outside_frame: the frame whose fitted person has one keypoint 0.7 px past the right border.
    The fitting intrinsics go to ``root/PROX.yaml``.
    """
    cam = seq.camera
    W, H = int(cam.width), int(cam.height)
    rec = root / "recordings" / RECORDING
    for sub in ("Color", "BodyIndexColor", "keypoints"):
        (rec / sub).mkdir(parents=True)
    kps = seq.keypoints_array()
    rng = np.random.default_rng(0)
    for t in range(seq.num_frames):
        if t == drop:
            continue
        name = stem(t)
        rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        cv2.imwrite(str(rec / "Color" / f"{name}.jpg"), cv2.cvtColor(rgb[:, ::-1], cv2.COLOR_RGB2BGR))
        body_index = np.where(person_mask(seq, t), 0, 255).astype(np.uint8)  # Kinect: body dark
        cv2.imwrite(str(rec / "BodyIndexColor" / f"{name}.png"), body_index[:, ::-1])
        main = kps[t].copy()
        if t == outside_frame:
            main[4] = [W - 0.5 + 0.7, main[4, 1], 0.8]
        other = np.column_stack([np.linspace(W - 20, W + 40, NUM_BODY25), np.linspace(10, 60, NUM_BODY25),
                                 np.full(NUM_BODY25, 0.3)])
        people = [{"person_id": [-1], "pose_keypoints_2d": k.astype(float).ravel().tolist()} for k in (other, main)]
        (rec / "keypoints" / f"{name}_keypoints.json").write_text(json.dumps({"version": 1.3, "people": people}))
    K = np.asarray(cam.K, np.float64)
    (root / "PROX.yaml").write_text(
        f"focal_length_x: {float(K[0, 0])!r}\nfocal_length_y: {float(K[1, 1])!r}\n"
        f"camera_center_x: {float(K[0, 2])!r}\ncamera_center_y: {float(K[1, 2])!r}\nflip: True\n")
    (root / "calibration").mkdir()
    other_K = (K * [[1.05, 1, 1.02], [1, 1.05, 0.98], [1, 1, 1]]).tolist()  # not what PROX fits with
    (root / "calibration" / "Color.json").write_text(json.dumps({"camera_mtx": other_K, "k": [0.05, -0.1, 0.0, 0.0, 0.0]}))
    (root / "cam2world").mkdir()
    cam2world = np.linalg.inv(np.asarray(cam.world_to_camera))
    (root / "cam2world" / f"{SCENE}.json").write_text(json.dumps(np.round(cam2world, 4).tolist()))
    scene = seq.scene
    (root / "scenes").mkdir()
    trimesh.Trimesh(scene.vertices, scene.faces, process=False).export(root / "scenes" / f"{SCENE}.ply")
    red = np.array([MPCAT40_RED_STEP * MPCAT40.index(PROX_LABELS[scene.label_names[i]]) for i in scene.labels])
    colors = np.column_stack([red, np.zeros((len(red), 2)), np.full(len(red), 255)]).astype(np.uint8)
    labelled = trimesh.Trimesh(scene.vertices, scene.faces, vertex_colors=colors, process=False)
    (root / "scenes_semantics").mkdir()
    labelled.export(root / "scenes_semantics" / f"{SCENE}_withlabels.ply")
    return rec


__all__ = ["PROX_LABELS", "RECORDING", "SCENE", "person_mask", "stem", "write_prox_recording"]
