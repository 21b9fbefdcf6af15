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
from mcd.io.prox import (
    MPCAT40, PROX_YAML_INTRINSICS, ProxReadWarning, ProxRecordingConfig, frame_time, is_prox_recording, nominal_fps,
    read_prox_recording,
)

W, H, T = 40, 30, 4
REC = "N0Sofa_00034_01"
STEMS = [f"s001_frame_{i + 1:05d}__00.00.00.{33 * i:03d}" for i in range(T)]
K = [[50.0, 0.0, 19.5], [0.0, 51.0, 14.5], [0.0, 0.0, 1.0]]
DIST5 = [0.1, -0.05, 0.001, -0.002, 0.01]
pytestmark = pytest.mark.filterwarnings("ignore::mcd.io.prox.ProxReadWarning")  # asserted where meant
#: The reader before PROX's conventions were its defaults: Color.json's camera, frames as stored.
AS_STORED = ProxRecordingConfig(intrinsics="calibration", flip_images=False, deformable_labels=())


def read(rec, **changes):
    return read_prox_recording(rec, ProxRecordingConfig(**{**vars(AS_STORED), **changes}))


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
    with pytest.warns(ProxReadWarning, match=r"N0Sofa\.ply: no vertex is deformable"):
        seq = read(rec)
    assert seq.name == REC and seq.gt is None and seq.meta["scene"] == "N0Sofa"
    assert seq.fps == pytest.approx(1 / 0.033)  # from the names' timestamps
    np.testing.assert_allclose(seq.frame_times, [0.0, 0.033, 0.066, 0.099])
    assert seq.frame_flags == {}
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
    plain = read_prox_recording(rec, AS_STORED, load_frames=True)
    flipped = read_prox_recording(rec, ProxRecordingConfig(**{**vars(AS_STORED), "flip_images": True, "start": 1,
                                                              "step": 2}), load_frames=True)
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
    seq = read(rec, deformable_labels=("sofa",))
    assert seq.scene.label_names == ["floor", "sofa"]
    np.testing.assert_array_equal(seq.scene.deformable, labels == 1)
    with pytest.warns(ProxReadWarning, match=r"no vertex is deformable \(labels \['floor', 'sofa'\], deformable_labels \['bed'\]"):
        assert not read(rec, deformable_labels=("bed",)).scene.deformable.any()
    np.savez(root / "scene_semantics" / "N0Sofa.npz", labels=labels[:-1], label_names=np.array(["floor", "sofa"]))
    with pytest.raises(DatasetFormatError, match=r"N0Sofa\.npz: field 'labels': expected shape \(N=16,\), found shape \(15,\)"):
        read(rec)


def test_root_keypoints_layout_without_color_or_masks(tmp_path):
    rec, kps, _ = build_prox(tmp_path, keypoints_inside=False, with_color=False, with_masks=False)
    assert is_prox_recording(rec)
    with pytest.raises(DatasetFormatError, match=r"Color: field '\(file\)': expected a Color folder, or image_size"):
        read(rec)
    seq = read(rec, image_size=(W, H))
    frame = seq.frames[0]
    assert frame.rgb.shape == (H, W, 3) and not frame.rgb.any() and frame.person_mask.all()
    np.testing.assert_array_equal(seq.keypoints_array(), kps)


def test_prox_sequence_converts_to_dataset_format(prox, tmp_path):
    rec, _, _ = prox
    seq = read(rec)
    back = ds.read_sequence(ds.write_sequence(tmp_path / "out", seq))
    assert back.gt is None and back.meta == seq.meta and back.fingerprint() == seq.fingerprint()
    np.testing.assert_array_equal(back.frame_times, seq.frame_times)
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
        read(rec)


def test_four_distortion_values_are_padded(prox):
    rec, _, _ = prox
    edit_json(rec.parent.parent / "calibration" / "Color.json", lambda d: d.update(k=DIST5[:4]))
    np.testing.assert_array_equal(read(rec).camera.dist, DIST5[:4] + [0.0])


def test_file_errors(prox):
    rec, _, _ = prox
    root = rec.parent.parent
    kp = rec / "keypoints" / f"{STEMS[0]}_keypoints.json"
    edit_json(kp, lambda d: d["people"][0]["pose_keypoints_2d"].__setitem__(0, float("nan")))
    with pytest.raises(DatasetFormatError, match=r"s001_frame_00001.*_keypoints\.json: field 'people\[0\]\.pose_keypoints_2d\[0\] \(Nose\)': expected finite"):
        read(rec)
    write_openpose_json(kp, np.zeros((25, 3)))
    (rec / "Color" / f"{STEMS[2]}.jpg").write_bytes(b"not a jpeg")
    seq = read(rec)
    with pytest.raises(DatasetFormatError, match=r"Color/s001_frame_00003.*\.jpg: field '\(file\)': expected a decodable \.jpg"):
        seq.frames[2]
    shutil.rmtree(rec / "BodyIndexColor")
    (rec / "BodyIndex").mkdir()
    for stem in STEMS:  # depth-camera resolution, not registered to colour
        cv2.imwrite(str(rec / "BodyIndex" / f"{stem}.png"), np.zeros((H // 2, W // 2), np.uint8))
    with pytest.raises(DatasetFormatError, match=r"BodyIndex/.*: field 'image': expected the colour image size \(40, 30\)"):
        read(rec)
    shutil.rmtree(rec / "BodyIndex")
    for stem in STEMS:
        (rec / "keypoints" / f"{stem}_keypoints.json").unlink()
    with pytest.raises(DatasetFormatError, match=r"keypoints: field '\(file\)': expected a <frame>_keypoints\.json for some frame"):
        read(rec)
    (root / "scenes" / "N0Sofa.ply").unlink()
    with pytest.raises(DatasetFormatError, match=r"N0Sofa\.ply: field '\(file\)': expected an existing scene mesh"):
        read(rec)
    with pytest.raises(DatasetFormatError, match=r"no such directory"):
        read(root / "recordings" / "missing_rec")


def test_a_frame_missing_a_file_is_flagged_and_kept(prox):
    rec, kps, _ = prox
    (rec / "BodyIndexColor" / f"{STEMS[3]}.png").unlink()
    (rec / "keypoints" / f"{STEMS[1]}_keypoints.json").unlink()
    (rec / "keypoints" / "s001_frame_00099__00.00.03.267_keypoints.json").write_text("{}")  # no Color frame: not a frame
    seq = read(rec)
    assert seq.num_frames == T and seq.frame_flags == {1: ["missing_keypoints_file"], 3: ["missing_image_file"]}
    assert not seq.keypoints_array()[1].any() and seq.frames[3].person_mask.all()
    np.testing.assert_array_equal(seq.keypoints_array()[[0, 2, 3]], kps[[0, 2, 3]])


def test_dropped_frames_make_longer_gaps(prox):
    rec, _, _ = prox
    (rec / "Color" / f"{STEMS[2]}.jpg").unlink()
    seq = read(rec)
    assert seq.meta["frame_stems"] == [STEMS[0], STEMS[1], STEMS[3]]
    np.testing.assert_allclose(seq.frame_times, [0.0, 0.033, 0.099])
    # Two steps, one of them a drop, do not tell the period: give fps then.
    np.testing.assert_array_equal(read(rec, fps=1 / 0.033).frame_gaps(), [1.0, 1.0, 2.0])


def test_nominal_fps_counts_whole_periods():
    names = [f"s001_frame_{i + 1:05d}__00.00.{int(round(1000 * i / 30)) // 1000:02d}."
             f"{int(round(1000 * i / 30)) % 1000:03d}" for i in range(12) if i not in (4, 8, 9)]
    times = np.array([frame_time(n) for n in names])
    assert nominal_fps(times) == pytest.approx(30.0, rel=1e-3) and nominal_fps(None) == 30.0
    assert frame_time("s001_frame_00001__01.02.03.004") == pytest.approx(3723.004)


def test_several_people_and_points_just_outside(prox):
    rec, kps, _ = prox
    path = rec / "keypoints" / f"{STEMS[0]}_keypoints.json"
    main = kps[0].copy()
    main[4] = [W - 0.5 + 0.7, 3.0, 0.9]  # 0.7 px past the right border
    other = np.tile([[W + 30.0, 5.0, 0.05]], (25, 1))  # a second, less confident person leaving the frame
    people = [{"pose_keypoints_2d": k.ravel().tolist()} for k in (other, main)]
    path.write_text(json.dumps({"version": 1.3, "people": people}))
    seq = read(rec)
    assert seq.frame_flags == {0: ["keypoints_outside_image"]}
    expected = main.copy()
    expected[4, 2] = 0.0
    np.testing.assert_allclose(seq.keypoints_array()[0], expected, atol=1e-6)


def test_rounded_cam2world_is_reorthonormalised(prox):
    rec, _, _ = prox
    exact = cam2world_matrix()
    (rec.parent.parent / "cam2world" / "N0Sofa.json").write_text(json.dumps(np.round(exact, 4).tolist()))
    with pytest.warns(ProxReadWarning, match=r"N0Sofa\.json: rotation block off orthonormal by .*re-orthonormalised"):
        seq = read(rec)
    c2w = np.linalg.inv(seq.camera.world_to_camera)
    np.testing.assert_allclose(c2w[:3, :3] @ c2w[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(c2w, exact, atol=2e-4)
    assert 1e-5 < seq.meta["camera"]["cam2world_orthonormality_error"] < 1e-3


def write_color(rec, width, height):
    shutil.rmtree(rec / "Color")
    (rec / "Color").mkdir()
    for stem in STEMS:
        cv2.imwrite(str(rec / "Color" / f"{stem}.jpg"), np.zeros((height, width, 3), np.uint8))
    shutil.rmtree(rec / "BodyIndexColor")


def test_prox_intrinsics_are_the_default(prox, tmp_path):
    rec, _, _ = prox
    with pytest.raises(DatasetFormatError, match=r"expected PROX's 1920x1080 Kinect frames for PROX\.yaml's intrinsics"):
        read_prox_recording(rec)
    config = tmp_path / "PROX.yaml"
    config.write_text("focal_length_x: 48.0\nfocal_length_y: 49.0\ncamera_center_x: 20.0\ncamera_center_y: 15.5\nflip: True\n")
    with pytest.warns(ProxReadWarning):  # nothing labelled: nothing deforms
        seq = read_prox_recording(rec, ProxRecordingConfig(prox_config=str(config)))
    np.testing.assert_array_equal(seq.camera.K, [[48.0, 0, 20.0], [0, 49.0, 15.5], [0, 0, 1]])
    assert not seq.camera.dist.any() and seq.meta["flip_images"]
    write_color(rec, 1920, 1080)
    with pytest.warns(ProxReadWarning):
        seq = read_prox_recording(rec)
    f = PROX_YAML_INTRINSICS
    np.testing.assert_array_equal(seq.camera.K, [[f["focal_length_x"], 0, f["camera_center_x"]],
                                                 [0, f["focal_length_y"], f["camera_center_y"]], [0, 0, 1]])
    np.testing.assert_array_equal(seq.camera.dist, np.zeros(5))


def test_proxe_semantics_mesh_labels_the_sofa(prox):
    rec, _, mesh = prox
    root = rec.parent.parent
    # PROX-E's mesh: the same coordinates, another vertex order (and one extra, unlabelled-far vertex).
    order = np.random.default_rng(1).permutation(len(mesh.vertices))
    sem = trimesh.Trimesh(np.vstack([mesh.vertices[order], [[9.0, 9.0, 9.0]]]), np.argsort(order)[mesh.faces],
                          process=False)
    red = np.where(np.arange(len(mesh.vertices)) < 8, 5 * MPCAT40.index("sofa"), 5 * MPCAT40.index("floor"))
    colors = np.zeros((len(sem.vertices), 4), np.uint8)
    colors[:-1, 0], colors[:, 3] = red[order], 255
    sem.visual.vertex_colors = colors
    (root / "scenes_semantics").mkdir()
    sem.export(root / "scenes_semantics" / "N0Sofa_withlabels.ply")
    seq = read(rec, deformable_labels=("sofa", "bed"))
    assert seq.scene.label_names == list(MPCAT40)
    np.testing.assert_array_equal(np.array(MPCAT40)[seq.scene.labels], np.where(red == 50, "sofa", "floor"))
    np.testing.assert_array_equal(seq.scene.deformable, np.arange(len(mesh.vertices)) < 8)
    assert seq.meta["semantics"].endswith("N0Sofa_withlabels.ply") and seq.meta["deformable_vertices"] == 8
