"""A PROX-style recording with the quirks of a real capture, from a sequence with known ground truth.

``validation.export`` writes the PROX conventions (mirrored frames and masks, keypoints of the
unmirrored frame, a PROX.yaml-style config, PROX-E labels). On top of that, as in real PROX data:
a frame is dropped (its timestamp skipped), a second, less confident person stands partly outside
the image, one keypoint of the fitted person lies 0.7 px past the border, Color.json holds another
camera with distortion (PROX fits with PROX.yaml's), the cam2world is rounded to 4 decimals, and
only PROX-E's labels mesh is there.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np

from mcd.body import load_body_model
from mcd.camera import project_points
from mcd.io import Sequence
from mcd.io.openpose import NUM_BODY25
from mcd.io.prox import KEYPOINT_SUFFIX
from validation.export import frame_stem, prox_names, write_prox_recording


def person_mask(seq: Sequence, t: int) -> np.ndarray:
    """(H, W) bool silhouette of the ground-truth body in frame t (its triangles rasterised)."""
    model = load_body_model(seq.gt.body.model, "full")
    cam = seq.camera
    w2c = np.asarray(cam.world_to_camera)
    uv = project_points(seq.gt.vertices[t].astype(np.float64) @ w2c[:3, :3].T + w2c[:3, 3], cam.K, cam.dist)
    mask = np.zeros((cam.height, cam.width), np.uint8)
    cv2.fillPoly(mask, list(np.round(uv[np.asarray(model.faces)]).astype(np.int32)), 1)
    return mask.astype(bool)


def write_real_prox_recording(root: Path, seq: Sequence, drop: int = 2, outside_frame: int = 0) -> Path:
    """Write ``seq`` (with ground truth; its masks become the body's silhouettes, its "seat" label
    "sofa_seat") as a PROX root with the quirks above; return the recording folder. The fitting intrinsics are in ``root/PROX.yaml``."""
    for t, frame in enumerate(seq.frames):
        frame.person_mask = person_mask(seq, t)
    # The fixture's soft "seat" box is the sofa of the capture (mpcat40 has no "seat").
    seq.scene.label_names = ["sofa_seat" if n == "seat" else n for n in seq.scene.label_names]
    rec = write_prox_recording(root, seq)
    scene_name, _ = prox_names(seq)
    W = int(seq.camera.width)
    stems = [frame_stem(t, seq.fps) for t in range(seq.num_frames)]
    for folder, suffix in (("Color", ".jpg"), ("BodyIndexColor", ".png"), ("keypoints", KEYPOINT_SUFFIX)):
        (rec / folder / f"{stems[drop]}{suffix}").unlink()
    kps = seq.keypoints_array()
    other = np.column_stack([np.linspace(W - 20, W + 40, NUM_BODY25), np.linspace(10, 60, NUM_BODY25),
                             np.full(NUM_BODY25, 0.3)])
    for t in (t for t in range(seq.num_frames) if t != drop):
        main = kps[t].astype(np.float64)
        if t == outside_frame:
            main[4] = [W - 0.5 + 0.7, main[4, 1], 0.8]
        people = [{"person_id": [-1], "pose_keypoints_2d": k.ravel().tolist()} for k in (other, main)]
        (rec / "keypoints" / f"{stems[t]}{KEYPOINT_SUFFIX}").write_text(json.dumps({"version": 1.3, "people": people}))
    K = np.asarray(seq.camera.K)
    other_K = (K * [[1.05, 1, 1.02], [1, 1.05, 0.98], [1, 1, 1]]).tolist()  # not what PROX fits with
    (root / "calibration" / "Color.json").write_text(json.dumps({"camera_mtx": other_K, "k": [0.05, -0.1, 0, 0, 0]}))
    c2w = root / "cam2world" / f"{scene_name}.json"
    c2w.write_text(json.dumps(np.round(np.array(json.loads(c2w.read_text())), 4).tolist()))
    shutil.rmtree(root / "scene_semantics")
    return rec


__all__ = ["person_mask", "write_real_prox_recording"]
