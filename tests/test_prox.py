"""PROX-style recording reader, on a small fixture the test builds itself."""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from mcd.io import dataset as ds
from mcd.io.errors import DatasetFormatError
from mcd.io.lazy import LazyFrames
from mcd.io.openpose import write_openpose_json
from mcd.io.prox import is_prox_recording, read_prox_recording

W, H, T = 40, 30, 4
REC = "N0Sofa_00034_01"
STEMS = [f"s001_frame_{i + 1:05d}__00.00.00.{33 * i:03d}" for i in range(T)]
K = [[50.0, 0.0, 19.5], [0.0, 51.0, 14.5], [0.0, 0.0, 1.0]]
DIST5 = [0.1, -0.05, 0.001, -0.002, 0.01]


def cam2world_matrix() -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_euler("xyz", [100, 5, 30], degrees=True).as_matrix()
    m[:3, 3] = [1.0, -2.0, 1.2]
    return m


def scene_mesh() -> trimesh.Trimesh:
    """Two disjoint boxes: a 'sofa' and a 'floor' slab."""
    sofa = trimesh.creation.box(extents=[2.0, 1.0, 0.5])
    floor = trimesh.creation.box(extents=[5.0, 5.0, 0.1])
    floor.apply_translation([0, 0, -0.4])
    return trimesh.util.concatenate([sofa, floor])


def build_prox(root, keypoints_inside=True, with_color=True, with_masks=True):
    rng = np.random.default_rng(0)
    rec = root / "recordings" / REC
    rec.mkdir(parents=True)
    kp_dir = rec / "keypoints" if keypoints_inside else root / "keypoints" / REC
    kp_dir.mkdir(parents=True)
    kps = []
    for i, stem in enumerate(STEMS):
        k = np.stack([rng.uniform(0, W - 1, 25), rng.uniform(0, H - 1, 25), rng.uniform(0.1, 1, 25)], 1)
        if i == 2:
            k[:] = 0.0  # nobody detected in this frame
        kps.append(k.astype(np.float32))
        write_openpose_json(kp_dir / f"{stem}_keypoints.json", kps[-1])
    if with_color:
        (rec / "Color").mkdir(parents=True)
        for stem in STEMS:
            cv2.imwrite(str(rec / "Color" / f"{stem}.jpg"), rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    if with_masks:
        (rec / "BodyIndexColor").mkdir(parents=True)
        for stem in STEMS:
            mask = np.full((H, W), 255, np.uint8)
            mask[5:20, 3:10] = 0  # Kinect body index: body dark, background 255
            cv2.imwrite(str(rec / "BodyIndexColor" / f"{stem}.png"), mask)
    (root / "calibration").mkdir()
    (root / "calibration" / "Color.json").write_text(json.dumps({"camera_mtx": K, "k": DIST5, "view_mtx": np.eye(4).tolist()}))
    (root / "cam2world").mkdir()
    (root / "cam2world" / "N0Sofa.json").write_text(json.dumps(cam2world_matrix().tolist()))
    (root / "scenes").mkdir()
    mesh = scene_mesh()
    mesh.export(root / "scenes" / "N0Sofa.ply")
    return rec, np.stack(kps), mesh


@pytest.fixture()
def prox(tmp_path):
    return build_prox(tmp_path)


def test_reads_prox_recording(prox):
    rec, kps, mesh = prox
    assert is_prox_recording(rec)
    seq = read_prox_recording(rec)
    assert seq.name == REC and seq.gt is None and seq.fps == 30.0 and seq.meta["scene"] == "N0Sofa"
    assert isinstance(seq.frames, LazyFrames) and seq.num_frames == T
    np.testing.assert_array_equal(seq.keypoints_array(), kps)
    np.testing.assert_array_equal(seq.camera.K, K)
    np.testing.assert_array_equal(seq.camera.dist, DIST5)
    np.testing.assert_allclose(seq.camera.world_to_camera @ cam2world_matrix(), np.eye(4), atol=1e-12)
    assert (seq.camera.width, seq.camera.height) == (W, H)
    np.testing.assert_allclose(seq.scene.vertices, mesh.vertices, atol=1e-6)  # PLY stores float32
    np.testing.assert_array_equal(seq.scene.faces, mesh.faces)
    assert seq.scene.label_names == ["unknown"] and not seq.scene.deformable.any()
    assert len(np.unique(seq.scene.part_ids)) == 2  # the two boxes
    frame = seq.frames[1]
    expected = cv2.cvtColor(cv2.imread(str(rec / "Color" / f"{STEMS[1]}.jpg")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(frame.rgb, expected)
    assert frame.person_mask.sum() == 15 * 7 and frame.person_mask[5:20, 3:10].all()
    assert not frame.depth.any() and not frame.occluder_mask.any()
    np.testing.assert_array_equal(frame.keypoints, kps[1])


def test_flip_selection_and_eager(prox):
    rec, kps, _ = prox
    plain = read_prox_recording(rec, load_frames=True)
    flipped = read_prox_recording(rec, flip_images=True, start=1, step=2, load_frames=True)
    assert isinstance(flipped.frames, list) and flipped.meta["frame_stems"] == [STEMS[1], STEMS[3]]
    np.testing.assert_array_equal(flipped.frames[1].rgb, plain.frames[3].rgb[:, ::-1])
    np.testing.assert_array_equal(flipped.frames[1].person_mask, plain.frames[3].person_mask[:, ::-1])
    np.testing.assert_array_equal(flipped.frames[0].keypoints, kps[1])  # keypoints are used as stored


def test_semantics_and_deformable_labels(prox):
    rec, _, mesh = prox
    root = rec.parent.parent
    n = len(mesh.vertices)
    labels = np.zeros(n, np.int32)
    labels[:8] = 1  # the sofa box comes first in the concatenation
    (root / "scene_semantics").mkdir()
    np.savez(root / "scene_semantics" / "N0Sofa.npz", labels=labels, label_names=np.array(["floor", "sofa"]))
    seq = read_prox_recording(rec, deformable_labels=["sofa"])
    assert seq.scene.label_names == ["floor", "sofa"]
    np.testing.assert_array_equal(seq.scene.deformable, labels == 1)
    with pytest.raises(ValueError, match=r"deformable_labels: \['bed'\] are not labels of N0Sofa\.ply"):
        read_prox_recording(rec, deformable_labels=["bed"])
    np.savez(root / "scene_semantics" / "N0Sofa.npz", labels=labels[:-1], label_names=np.array(["floor", "sofa"]))
    with pytest.raises(DatasetFormatError, match=r"N0Sofa\.npz: field 'labels': expected shape \(N=16,\), found shape \(15,\)"):
        read_prox_recording(rec)


def test_root_keypoints_layout_without_color_or_masks(tmp_path):
    rec, kps, _ = build_prox(tmp_path, keypoints_inside=False, with_color=False, with_masks=False)
    assert is_prox_recording(rec)
    with pytest.raises(DatasetFormatError, match=r"Color: field '\(file\)': expected a Color folder, or image_size"):
        read_prox_recording(rec)
    seq = read_prox_recording(rec, image_size=(W, H))
    frame = seq.frames[0]
    assert frame.rgb.shape == (H, W, 3) and not frame.rgb.any() and frame.person_mask.all()
    np.testing.assert_array_equal(seq.keypoints_array(), kps)


def test_prox_sequence_converts_to_dataset_format(prox, tmp_path):
    rec, _, _ = prox
    seq = read_prox_recording(rec)
    back = ds.read_sequence(ds.write_sequence(tmp_path / "out", seq))
    assert back.gt is None and back.meta == seq.meta
    np.testing.assert_array_equal(back.frames[3].rgb, seq.frames[3].rgb)
    np.testing.assert_array_equal(back.keypoints_array(), seq.keypoints_array())
    np.testing.assert_array_equal(back.scene.vertices, seq.scene.vertices)


def edit_json(path, edit):
    data = json.loads(path.read_text())
    data = edit(data) or data
    path.write_text(json.dumps(data))


@pytest.mark.parametrize(
    "rel, edit, match",
    [
        ("calibration/Color.json", lambda d: d.pop("camera_mtx") and None,
         r"Color\.json: field 'camera_mtx': expected this field to be present, found missing"),
        ("calibration/Color.json", lambda d: d.update(k=[0.0] * 8),
         r"Color\.json: field 'k': expected a list of 4 or 5 distortion values .* found 8 values"),
        ("calibration/Color.json", lambda d: d.update(camera_mtx=[[1, 0, 0], [0, 1, 0]]),
         r"field 'camera_mtx': expected shape \(3, 3\), found shape \(2, 3\)"),
        ("cam2world/N0Sofa.json", lambda d: [row[:3] for row in d],
         r"N0Sofa\.json: field '\(top level\)': expected shape \(4, 4\), found shape \(4, 3\)"),
        ("cam2world/N0Sofa.json", lambda d: [[2 * v for v in row] for row in d],
         r"N0Sofa\.json: field '\(top level\)': expected last row \[0, 0, 0, 1\]"),
    ],
)
def test_calibration_errors(prox, rel, edit, match):
    rec, _, _ = prox
    edit_json(rec.parent.parent / rel, edit)
    with pytest.raises(DatasetFormatError, match=match):
        read_prox_recording(rec)


def test_four_distortion_values_are_padded(prox):
    rec, _, _ = prox
    edit_json(rec.parent.parent / "calibration" / "Color.json", lambda d: d.update(k=DIST5[:4]))
    np.testing.assert_array_equal(read_prox_recording(rec).camera.dist, DIST5[:4] + [0.0])


def test_file_errors(prox):
    rec, _, _ = prox
    root = rec.parent.parent
    kp = rec / "keypoints" / f"{STEMS[0]}_keypoints.json"
    edit_json(kp, lambda d: d["people"][0]["pose_keypoints_2d"].__setitem__(0, float("nan")))
    with pytest.raises(DatasetFormatError, match=r"s001_frame_00001.*_keypoints\.json: field 'people\[0\]\.pose_keypoints_2d\[0\] \(Nose\)': expected finite"):
        read_prox_recording(rec)
    write_openpose_json(kp, np.zeros((25, 3)))
    (rec / "Color" / f"{STEMS[2]}.jpg").write_bytes(b"not a jpeg")
    seq = read_prox_recording(rec)
    with pytest.raises(DatasetFormatError, match=r"Color/s001_frame_00003.*\.jpg: field '\(file\)': expected a decodable \.jpg"):
        seq.frames[2]
    (rec / "BodyIndexColor" / f"{STEMS[3]}.png").unlink()
    with pytest.raises(DatasetFormatError, match=r"BodyIndexColor/s001_frame_00004.*\.png: field '\(file\)': expected a file for frame"):
        read_prox_recording(rec)
    shutil.rmtree(rec / "BodyIndexColor")
    (rec / "BodyIndex").mkdir()
    for stem in STEMS:  # depth-camera resolution, not registered to colour
        cv2.imwrite(str(rec / "BodyIndex" / f"{stem}.png"), np.zeros((H // 2, W // 2), np.uint8))
    with pytest.raises(DatasetFormatError, match=r"BodyIndex/.*: field 'image': expected the colour image size \(40, 30\)"):
        read_prox_recording(rec)
    shutil.rmtree(rec / "BodyIndex")
    (root / "scenes" / "N0Sofa.ply").unlink()
    with pytest.raises(DatasetFormatError, match=r"N0Sofa\.ply: field '\(file\)': expected an existing scene mesh"):
        read_prox_recording(rec)
    with pytest.raises(DatasetFormatError, match=r"no such directory"):
        read_prox_recording(root / "recordings" / "missing_rec")
