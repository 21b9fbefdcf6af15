"""``mcd export``: a dataset written in the layout the field's tools read (PROX-style recordings).

Every sequence becomes one PROX root (its own camera and scene, as PROX has one Kinect and one
scan per scene)::

    OUT/<scene>/recordings/<scene>_00000_01/Color/<stem>.jpg          mirrored, as the Kinect stores them
    OUT/<scene>/recordings/<scene>_00000_01/BodyIndexColor/<stem>.png mirrored; body 0, background 255
    OUT/<scene>/recordings/<scene>_00000_01/keypoints/<stem>_keypoints.json   of the unmirrored frame
    OUT/<scene>/calibration/Color.json        {"camera_mtx": K, "k": dist}
    OUT/<scene>/PROX.yaml                     the same intrinsics as PROX's fitting config keys
    OUT/<scene>/cam2world/<scene>.json        camera-to-world
    OUT/<scene>/scenes/<scene>.ply            rest scene, world frame, float64 vertices
    OUT/<scene>/scenes_semantics/<scene>_withlabels.ply   PROX-E labels (mpcat40 index x 5 in red)
    OUT/<scene>/scene_semantics/<scene>.npz   our exact labels and deformable flags
    OUT/<scene>/gt/<rec>/body_params.npz      ground truth beside it (generated data): body params,
    OUT/<scene>/gt/<rec>/meshes/<stem>/000.ply    per-frame body meshes (PROX's fitting-output layout),
    OUT/<scene>/gt/<rec>/scenes/<stem>.ply        per-frame deformed scenes
    OUT/<scene>/export_source.json            the sequence and data fingerprint it came from

``<scene>`` is the sequence name with '_' turned into '-' (PROX names a recording
``<scene>_<subject>_<take>``); ``<stem>`` is PROX's ``s001_frame_00001__00.00.00.033`` with the
frame's time. ``mcd fit OUT/<scene>/recordings/<rec> --method M --intrinsics calibration`` reads
one back to the same inputs (docs/dataset-format.md, "PROX-style recordings").
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mcd.io import Sequence, read_dataset, read_sequence, write_body_params
from mcd.io._files import atomic_directory, atomic_write_bytes, read_json, save_npz, write_image, write_json
from mcd.io.dataset import write_ply
from mcd.io.openpose import write_openpose_json
from mcd.io.prox import KEYPOINT_SUFFIX, MPCAT40, MPCAT40_RED_STEP

__all__ = ["export_prox", "frame_stem", "mpcat40_index", "prox_names", "write_prox_recording",
           "write_proxe_semantics"]

#: Per exported root: the sequence folder and the data fingerprint it was written from (resume check).
EXPORT_SOURCE = "export_source.json"
#: Our scene labels -> mpcat40 classes, by name prefix (the first that matches); others are "misc".
_MPCAT40_OF_PREFIX = (("sofa", "sofa"), ("bed", "bed"), ("mattress", "bed"), ("stool", "stool"), ("beanbag", "seating"),
                      ("floor", "floor"), ("wall", "wall"), ("table", "table"), ("cabinet", "cabinet"),
                      ("chair", "chair"), ("box", "objects"))


def frame_stem(t: int, fps: float, times: np.ndarray | None = None) -> str:
    """PROX's name of frame t: ``s001_frame_<t+1>__<h>.<m>.<s>.<ms>`` at ``times[t]`` (or t / fps) s."""
    seconds = float(times[t]) if times is not None else t / fps
    ms = int(round(1000 * seconds))
    h, rest = divmod(ms, 3_600_000)
    m, rest = divmod(rest, 60_000)
    return f"s001_frame_{t + 1:05d}__{h:02d}.{m:02d}.{rest // 1000:02d}.{rest % 1000:03d}"


def mpcat40_index(label_names: list[str]) -> np.ndarray:
    """(L,) the mpcat40 class index of each of our label names (by prefix; "misc" otherwise)."""
    def one(name: str) -> int:
        for prefix, cls in _MPCAT40_OF_PREFIX:
            if name.lower().startswith(prefix):
                return MPCAT40.index(cls)
        return MPCAT40.index("misc")

    return np.array([one(n) for n in label_names], np.int64)


def write_proxe_semantics(path: Path, vertices: np.ndarray, faces: np.ndarray, classes: np.ndarray) -> Path:
    """A PROX-E labels mesh: vertices (N, 3), faces (F, 3), classes (N,) mpcat40 indices in the red channel."""
    colors = np.zeros((len(vertices), 3), np.uint8)
    colors[:, 0] = MPCAT40_RED_STEP * np.asarray(classes)
    return write_ply(path, vertices, faces, colors, double=True)


def prox_names(seq: Sequence) -> tuple[str, str]:
    """(scene, recording) names of a sequence in the export."""
    scene = seq.name.replace("_", "-")
    return scene, f"{scene}_00000_01"


def write_prox_recording(root: Path, seq: Sequence, image_format: str = "jpg") -> Path:
    """Write ``seq`` as the PROX root ``root`` (layout in the module docstring); return the recording folder.

    image_format: "jpg" as PROX, or "png" (lossless: the colour frames read back exactly).
    The methods use masks and keypoints, never the colour, so either reads back to the same fits.
    """
    if image_format not in ("jpg", "png"):
        raise ValueError(f"image_format: expected 'jpg' or 'png', got {image_format!r}")
    scene_name, rec_name = prox_names(seq)
    rec = root / "recordings" / rec_name
    for sub in ("Color", "BodyIndexColor", "keypoints"):
        (rec / sub).mkdir(parents=True)
    stems = [frame_stem(t, seq.fps, seq.frame_times) for t in range(seq.num_frames)]
    for t, (stem, frame) in enumerate(zip(stems, seq.frames)):
        write_image(rec / "Color" / f"{stem}.{image_format}", np.ascontiguousarray(frame.rgb[:, ::-1]))
        body_index = np.where(frame.person_mask, 0, 255).astype(np.uint8)
        write_image(rec / "BodyIndexColor" / f"{stem}.png", np.ascontiguousarray(body_index[:, ::-1]))
        write_openpose_json(rec / "keypoints" / f"{stem}{KEYPOINT_SUFFIX}", np.asarray(frame.keypoints, np.float32))
    cam = seq.camera
    K = np.asarray(cam.K, np.float64)
    (root / "calibration").mkdir()
    write_json(root / "calibration" / "Color.json", {"camera_mtx": K.tolist(), "k": np.asarray(cam.dist).tolist()})
    atomic_write_bytes(root / "PROX.yaml", (
        f"focal_length_x: {float(K[0, 0])!r}\nfocal_length_y: {float(K[1, 1])!r}\n"
        f"camera_center_x: {float(K[0, 2])!r}\ncamera_center_y: {float(K[1, 2])!r}\nflip: True\n").encode())
    (root / "cam2world").mkdir()
    write_json(root / "cam2world" / f"{scene_name}.json", np.linalg.inv(np.asarray(cam.world_to_camera)).tolist())
    scene = seq.scene
    (root / "scenes").mkdir()
    write_ply(root / "scenes" / f"{scene_name}.ply", scene.vertices, scene.faces, double=True)
    (root / "scenes_semantics").mkdir()
    classes = mpcat40_index(scene.label_names)[np.asarray(scene.labels)]
    write_proxe_semantics(root / "scenes_semantics" / f"{scene_name}_withlabels.ply", scene.vertices, scene.faces,
                          classes)
    (root / "scene_semantics").mkdir()
    save_npz(root / "scene_semantics" / f"{scene_name}.npz",
             {"labels": np.asarray(scene.labels, np.int32), "label_names": np.array(scene.label_names, dtype=str),
              "deformable": np.asarray(scene.deformable, bool), "part_ids": np.asarray(scene.part_ids, np.int32)})
    if seq.gt is not None:
        _write_ground_truth(root / "gt" / rec_name, seq, stems)
    return rec


def _write_ground_truth(gt_dir: Path, seq: Sequence, stems: list[str]) -> None:
    from mcd.body import load_body_model

    gt = seq.gt
    faces = np.asarray(load_body_model(gt.body.model, "full").faces)
    gt_dir.mkdir(parents=True)
    write_body_params(gt_dir / "body_params.npz", gt.body)
    (gt_dir / "scenes").mkdir()
    for t, stem in enumerate(stems):
        (gt_dir / "meshes" / stem).mkdir(parents=True)
        write_ply(gt_dir / "meshes" / stem / "000.ply", gt.vertices[t], faces)
        write_ply(gt_dir / "scenes" / f"{stem}.ply", gt.scene_vertices[t], seq.scene.faces)


def export_prox(data: Path, out: Path, image_format: str = "jpg", progress: bool = True) -> list[Path]:
    """Export every sequence of a dataset (or one sequence folder) under ``out``; return the
    recording folders. Each sequence's root is written in a temporary folder and renamed into
    place, so an interrupted export leaves no half-written recording; finished ones are skipped."""
    data, out = Path(data), Path(out)
    dirs = [data] if (data / "sequence.json").is_file() else read_dataset(data)
    out.mkdir(parents=True, exist_ok=True)
    recordings = []
    for seq_dir in tqdm(dirs, desc="mcd export prox", disable=not progress, file=sys.stderr):
        seq = read_sequence(seq_dir, load_frames="lazy")
        scene_name, rec_name = prox_names(seq)
        final = out / scene_name
        source = {"sequence": str(seq_dir), "data_fingerprint": seq.fingerprint()}
        if final.is_dir():  # resume: only this very sequence counts as done
            if (final / EXPORT_SOURCE).is_file() and read_json(final / EXPORT_SOURCE) == source:
                recordings.append(final / "recordings" / rec_name)
                continue
            raise ValueError(f"{final}: holds an export of other data than {seq_dir}; use another --out or remove it")
        with atomic_directory(final, overwrite=False) as tmp:
            write_prox_recording(tmp, seq, image_format)
            write_json(tmp / EXPORT_SOURCE, source)
        recordings.append(final / "recordings" / rec_name)
    write_json(out / "export.json", {"format": "prox", "source": str(data), "image_format": image_format,
                                     "recordings": [str(r.relative_to(out)) for r in recordings],
                                     "read_with": "mcd fit RECORDING --intrinsics calibration"})
    return recordings

