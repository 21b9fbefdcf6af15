"""Dataset format v1, OpenPose JSON and results format: round trips and error reports."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mcd.io import dataset as ds
from mcd.io import results as rs
from mcd.io.body_params import read_body_params, write_body_params
from mcd.io.errors import DatasetFormatError
from mcd.io.lazy import LazyFrames
from mcd.io.openpose import (
    read_openpose_json, read_openpose_people, read_openpose_person, validate_keypoints, write_openpose_json,
)
from mcd.io.structures import (
    BodyParamsNP, CameraInfo, FrameInputs, GroundTruth, SceneMesh, Sequence,
)

T, W, H, N, F, V, J, P, S = 3, 32, 24, 50, 40, 20, 5, 4, 6


def make_body(rng: np.random.Generator, frames: int = T) -> BodyParamsNP:
    return BodyParamsNP(
        model="anny", model_version="0.6.2",
        shape=rng.uniform(0, 1, (frames, S)), pose=rng.normal(0, 0.3, (frames, P, 3)),
        global_orient=rng.normal(0, 1, (frames, 3)), transl=rng.normal(0, 1, (frames, 3)),
    )


def make_keypoints(rng: np.random.Generator) -> np.ndarray:
    kps = np.stack([rng.uniform(0, W - 1, 25), rng.uniform(0, H - 1, 25), rng.uniform(0.05, 1, 25)], 1)
    kps[3] = 0.0  # one missing keypoint, written as OpenPose does
    return kps.astype(np.float32)


def make_sequence(seed: int = 0, name: str = "seq_a", with_gt: bool = True) -> Sequence:
    rng = np.random.default_rng(seed)
    w2c = np.eye(4)
    w2c[:3, :3] = Rotation.from_rotvec(rng.normal(0, 1, 3)).as_matrix()
    w2c[:3, 3] = rng.normal(0, 2, 3)
    camera = CameraInfo(
        K=np.array([[40.0, 0.0, 15.5], [0.0, 41.0, 11.5], [0.0, 0.0, 1.0]]),
        dist=np.array([0.01, -0.002, 0.0005, -0.0003, 0.0001]), world_to_camera=w2c, width=W, height=H,
    )
    scene = SceneMesh(
        vertices=rng.normal(0, 1, (N, 3)), faces=rng.integers(0, N, (F, 3)).astype(np.int64),
        labels=rng.integers(0, 3, N).astype(np.int32), label_names=["floor", "sofa_frame", "sofa_seat"],
        deformable=rng.random(N) < 0.5, part_ids=rng.integers(0, 2, N).astype(np.int32),
    )
    frames = [
        FrameInputs(
            rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
            depth=rng.uniform(0.5, 8.0, (H, W)).astype(np.float32) * (rng.random((H, W)) < 0.8),
            person_mask=rng.random((H, W)) < 0.3, occluder_mask=rng.random((H, W)) < 0.1,
            keypoints=make_keypoints(rng),
        )
        for _ in range(T)
    ]
    gt = None
    if with_gt:
        gt = GroundTruth(
            body=make_body(rng), joints=rng.normal(0, 1, (T, J, 3)).astype(np.float32),
            vertices=rng.normal(0, 1, (T, V, 3)).astype(np.float32),
            scene_vertices=rng.normal(0, 1, (T, N, 3)).astype(np.float32),
            body_contact=rng.random((T, V)) < 0.2, scene_contact=rng.random((T, N)) < 0.2,
            contact_forces=rng.uniform(500, 900, T),
            certificates=[{"force_ratio": 1.0 + 0.01 * t, "max_speed": 1e-4, "warnings": []} for t in range(T)],
            sim_meta={"timestep": 0.002, "solver": "CG", "materials": {"seat": {"young": 5e4}}},
            occlusion_fraction=rng.uniform(0, 1, T),
        )
    return Sequence(name=name, scene=scene, camera=camera, frames=frames, fps=5.0, gt=gt,
                    meta={"furniture": "sofa", "camera_distance_m": 2.5})


def assert_same_arrays(a, b, fields):
    for f in fields:
        x, y = getattr(a, f), getattr(b, f)
        assert x.dtype == y.dtype and x.shape == y.shape, f
        np.testing.assert_array_equal(x, y, err_msg=f)


def assert_sequences_equal(a: Sequence, b: Sequence):
    assert (a.name, a.fps, a.meta) == (b.name, b.fps, b.meta)
    assert_same_arrays(a.scene, b.scene, ["vertices", "faces", "labels", "deformable", "part_ids"])
    assert a.scene.label_names == b.scene.label_names
    for f in ("K", "dist", "world_to_camera"):
        np.testing.assert_array_equal(getattr(a.camera, f), getattr(b.camera, f))
    assert (a.camera.width, a.camera.height) == (b.camera.width, b.camera.height)
    assert len(a.frames) == len(b.frames)
    for fa, fb in zip(a.frames, b.frames):
        assert_same_arrays(fa, fb, ["rgb", "person_mask", "occluder_mask", "keypoints"])
        assert fb.depth.dtype == np.float32
        assert np.abs(fa.depth - fb.depth).max() <= 0.5e-3 + 1e-6  # mm quantisation
        assert np.array_equal(fa.depth == 0, fb.depth == 0)
    assert_same_arrays(a.gt.body, b.gt.body, ["shape", "pose", "global_orient", "transl"])
    assert (a.gt.body.model, a.gt.body.model_version) == (b.gt.body.model, b.gt.body.model_version)
    assert_same_arrays(a.gt, b.gt, ["joints", "vertices", "scene_vertices", "body_contact", "scene_contact",
                                    "contact_forces", "occlusion_fraction"])
    assert a.gt.certificates == b.gt.certificates and a.gt.sim_meta == b.gt.sim_meta


@pytest.fixture()
def written(tmp_path):
    seq = make_sequence()
    return seq, ds.write_sequence(tmp_path, seq)


# ----------------------------------------------------------------------------- round trips


def test_round_trip_eager_and_lazy(written):
    seq, seq_dir = written
    assert ds.sequence_complete(seq_dir)
    assert_sequences_equal(seq, ds.read_sequence(seq_dir))
    lazy = ds.read_sequence(seq_dir, load_frames="lazy")
    assert isinstance(lazy.frames, LazyFrames) and lazy.num_frames == T
    np.testing.assert_array_equal(lazy.keypoints_array(), np.stack([f.keypoints for f in seq.frames]))
    assert_sequences_equal(seq, lazy)
    np.testing.assert_array_equal(lazy.frames[-1].rgb, seq.frames[-1].rgb)


def test_round_trip_without_gt_and_deterministic_bytes(tmp_path):
    a = ds.write_sequence(tmp_path / "a", make_sequence(3, with_gt=False))
    b = ds.write_sequence(tmp_path / "b", make_sequence(3, with_gt=False))
    assert ds.read_sequence(a).gt is None
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel


def test_depth_png_is_16bit_millimetres(written):
    import cv2

    seq, seq_dir = written
    png = cv2.imread(str(ds.frame_path(seq_dir, 0, "depth.png")), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16
    np.testing.assert_array_equal(png, np.rint(seq.frames[0].depth.astype(np.float64) * 1000).astype(np.uint16))


def test_scene_ply_is_readable_by_trimesh(written):
    import trimesh

    seq, seq_dir = written
    mesh = trimesh.load(seq_dir / "scene.ply", process=False)
    np.testing.assert_allclose(mesh.vertices, seq.scene.vertices, atol=1e-6)
    np.testing.assert_array_equal(mesh.faces, seq.scene.faces)


def test_dataset_manifest_and_listing(tmp_path):
    versions = ds.package_versions()
    assert set(versions) == {"python", "numpy", "torch", "mujoco", "open3d", "anny", "pyrender", "mcd"}
    ds.write_dataset_manifest(tmp_path, {"preset": "quick", "fps": 5}, 7, versions)
    for name in ("s1", "s0"):
        ds.write_sequence(tmp_path, make_sequence(name=name, with_gt=False))
    (tmp_path / "previews").mkdir()
    assert [p.name for p in ds.read_dataset(tmp_path)] == ["s0", "s1"]
    manifest = ds.read_dataset_manifest(tmp_path)
    assert manifest.seed == 7 and manifest.generator_config == {"preset": "quick", "fps": 5}
    assert manifest.package_versions == versions
    with pytest.raises(DatasetFormatError, match="use read_sequence"):
        ds.read_dataset(tmp_path / "s0")


def test_overwrite_requires_flag(written):
    seq, seq_dir = written
    with pytest.raises(FileExistsError):
        ds.write_sequence(seq_dir.parent, seq)
    seq.meta = {"version": 2}
    ds.write_sequence(seq_dir.parent, seq, overwrite=True)
    assert ds.read_sequence(seq_dir, "lazy").meta == {"version": 2}
    assert [p.name for p in seq_dir.parent.iterdir()] == [seq.name]


def test_body_params_round_trip(tmp_path):
    body = make_body(np.random.default_rng(1), frames=4)
    back = read_body_params(write_body_params(tmp_path / "b.npz", body), num_frames=4)
    assert_same_arrays(body, back, ["shape", "pose", "global_orient", "transl"])
    with pytest.raises(DatasetFormatError, match=r"b\.npz: field 'shape': expected shape \(T=5"):
        read_body_params(tmp_path / "b.npz", num_frames=5)
    # float32 files (mcd.body.save_params writes the same keys from float32 tensors) read as float64.
    np.savez(tmp_path / "f32.npz", model=np.array("anny"), model_version=np.array("0.6.2"),
             **{k: getattr(body, k).astype(np.float32) for k in ("shape", "pose", "global_orient", "transl")})
    back32 = read_body_params(tmp_path / "f32.npz")
    assert back32.pose.dtype == np.float64
    np.testing.assert_array_equal(back32.pose, body.pose.astype(np.float32))


# ----------------------------------------------------------------------------- atomic writes


def test_crash_midway_leaves_no_sequence(tmp_path, monkeypatch):
    calls = []
    original = ds._write_frame

    def crash_on_second(frames_dir, t, *args):
        calls.append(t)
        if t == 1:
            raise RuntimeError("simulated crash")
        original(frames_dir, t, *args)

    monkeypatch.setattr(ds, "_write_frame", crash_on_second)
    with pytest.raises(RuntimeError, match="simulated crash"):
        ds.write_sequence(tmp_path, make_sequence())
    assert calls == [0, 1]
    assert list(tmp_path.iterdir()) == []  # neither the folder nor its temporary
    assert not ds.sequence_complete(tmp_path / "seq_a")


def test_killed_writer_temporary_is_ignored_and_cleaned(tmp_path):
    stale = tmp_path / ".seq_a.tmp-99999-dead"
    (stale / "frames").mkdir(parents=True)
    ds.write_dataset_manifest(tmp_path, {}, None)
    assert ds.read_dataset(tmp_path) == [] and not ds.sequence_complete(stale)
    ds.write_sequence(tmp_path, make_sequence(with_gt=False))
    assert not stale.exists() and [p.name for p in ds.read_dataset(tmp_path)] == ["seq_a"]


# ----------------------------------------------------------------------------- reader errors


def rewrite_json(path, edit):
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def test_truncated_json_names_file(written):
    _, seq_dir = written
    path = seq_dir / "sequence.json"
    path.write_text(path.read_text()[:40])
    with pytest.raises(DatasetFormatError, match=r"sequence\.json: field '\(file\)': expected valid JSON, found .* line"):
        ds.read_sequence(seq_dir)
    assert not ds.sequence_complete(seq_dir)


def test_garbage_png_names_file(written):
    _, seq_dir = written
    ds.frame_path(seq_dir, 1, "mask.png").write_bytes(b"\x89PNG garbage")
    lazy = ds.read_sequence(seq_dir, "lazy")  # images are decoded on access
    with pytest.raises(DatasetFormatError, match=r"000001_mask\.png: field '\(file\)': expected a decodable \.png"):
        lazy.frames[1]
    with pytest.raises(DatasetFormatError, match=r"000001_mask\.png"):
        ds.read_sequence(seq_dir)


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda d: d["camera"].pop("K"), r"sequence\.json: field 'camera\.K': expected this field to be present, found missing"),
        (lambda d: d.pop("fps"), r"field 'fps': expected this field to be present"),
        (lambda d: d.update(format_version=2), r"field 'format_version': expected 1 .*found 2"),
        (lambda d: d["camera"].update(dist=[0.0] * 4), r"field 'camera\.dist': expected shape \(5,\), found shape \(4,\)"),
        (lambda d: d["camera"]["world_to_camera"][0].__setitem__(0, 2.0), r"field 'camera\.world_to_camera': expected a rotation"),
        (lambda d: d.update(num_frames=2), r"field 'num_frames': expected frame files 000000\.\.000001 only, found extra file 000002"),
        (lambda d: d.update(num_frames=4), r"000003_rgb\.png: field '\(file\)': expected a file present"),
        (lambda d: d["scene"].update(num_vertices=51), r"scene\.npz: field 'vertices': expected shape \(N=51, 3\), found shape \(50, 3\)"),
    ],
)
def test_sequence_json_errors(written, edit, match):
    _, seq_dir = written
    rewrite_json(seq_dir / "sequence.json", edit)
    with pytest.raises(DatasetFormatError, match=match):
        ds.read_sequence(seq_dir)


def resave_npz(path, **changes):
    with np.load(path) as npz:
        data = {k: npz[k] for k in npz.files}
    for k, v in changes.items():
        if v is None:
            del data[k]
        else:
            data[k] = v
    np.savez(path, **data)


@pytest.mark.parametrize(
    "rel, changes, match",
    [
        ("gt/arrays.npz", {"scene_vertices": np.zeros((T, N + 1, 3), np.float32)},
         r"arrays\.npz: field 'scene_vertices': expected shape \(T=3, N=50, 3\), found shape \(3, 51, 3\)"),
        ("gt/arrays.npz", {"joints": np.zeros((T + 1, J, 3), np.float32)}, r"field 'joints': expected shape \(T=3, J, 3\)"),
        ("gt/arrays.npz", {"body_contact": np.zeros((T, V), np.uint8)}, r"field 'body_contact': expected dtype bool, found dtype uint8"),
        ("gt/arrays.npz", {"contact_forces": None}, r"arrays\.npz: field 'contact_forces': expected an array under this key, found missing"),
        ("gt/arrays.npz", {"vertices": np.full((T, V, 3), np.nan, np.float32)}, r"field 'vertices': expected finite values, found 180 NaN"),
        ("gt/body_params.npz", {"transl": np.zeros((T, 2))}, r"body_params\.npz: field 'transl': expected shape \(T=3, 3\)"),
        ("gt/body_params.npz", {"model": None}, r"field 'model': expected an array under this key"),
        ("scene.npz", {"faces": np.full((F, 3), N, np.int64)}, r"scene\.npz: field 'faces': expected indices in \[0, 50\)"),
        ("scene.npz", {"labels": np.zeros(N, np.int64)}, r"field 'labels': expected dtype int32, found dtype int64"),
    ],
)
def test_npz_errors(written, rel, changes, match):
    _, seq_dir = written
    resave_npz(seq_dir / rel, **changes)
    with pytest.raises(DatasetFormatError, match=match):
        ds.read_sequence(seq_dir, "lazy")


def test_corrupt_npz_and_certificates(written):
    _, seq_dir = written
    (seq_dir / "gt" / "certificates.json").write_text("[{}]")
    with pytest.raises(DatasetFormatError, match=r"certificates\.json: field '\(top level\)': expected T=3 entries"):
        ds.read_sequence(seq_dir, "lazy")
    (seq_dir / "gt" / "arrays.npz").write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(DatasetFormatError, match=r"arrays\.npz: field '\(file\)': expected a valid \.npz archive"):
        ds.read_sequence(seq_dir, "lazy")


def test_frame_image_errors(written):
    import cv2

    _, seq_dir = written
    cv2.imwrite(str(ds.frame_path(seq_dir, 2, "rgb.png")), np.zeros((H, W + 1, 3), np.uint8))
    with pytest.raises(DatasetFormatError, match=r"000002_rgb\.png: field 'image': expected shape \(H=24, W=32, 3\), found shape \(24, 33, 3\)"):
        ds.read_sequence(seq_dir)
    cv2.imwrite(str(ds.frame_path(seq_dir, 0, "occluder.png")), np.full((H, W), 7, np.uint8))
    with pytest.raises(DatasetFormatError, match=r"000000_occluder\.png: field 'image': expected binary values"):
        ds.read_sequence(seq_dir, "lazy").frames[0]


def test_keypoint_outside_the_image_is_dropped_and_flagged(written):
    seq, seq_dir = written
    path = ds.frame_path(seq_dir, 1, "keypoints.json")
    rewrite_json(path, lambda d: d["people"][0]["pose_keypoints_2d"].__setitem__(3, W - 0.5 + 0.7))
    back = ds.read_sequence(seq_dir, "lazy")
    assert back.frame_flags == {1: ["keypoints_outside_image"]}
    expected = seq.keypoints_array().copy()
    expected[1, 1] = [W - 0.5 + 0.7, expected[1, 1, 1], 0.0]  # the Neck, confidence dropped
    np.testing.assert_array_equal(back.keypoints_array(), expected)


def test_missing_frame_files_flag_the_frame(written):
    seq, seq_dir = written
    ds.frame_path(seq_dir, 1, "mask.png").unlink()
    ds.frame_path(seq_dir, 2, "keypoints.json").unlink()
    back = ds.read_sequence(seq_dir, "lazy")
    assert back.frame_flags == {1: ["missing_image_file"], 2: ["missing_keypoints_file"]}
    assert back.frames[1].person_mask.all()  # no mask: every pixel may be the person
    np.testing.assert_array_equal(back.frames[1].rgb, seq.frames[1].rgb)
    assert not back.keypoints_array()[2].any()
    for t in range(T):
        ds.frame_path(seq_dir, t, "keypoints.json").unlink(missing_ok=True)
    with pytest.raises(DatasetFormatError, match=r"keypoints\.json: field '\(file\)': expected a file present .*no frame has keypoints"):
        ds.read_sequence(seq_dir, "lazy")


def test_frame_times_and_flags_round_trip(written, tmp_path):
    seq, _ = written
    seq.frame_times = np.array([0.0, 0.2, 0.6])  # 5 fps, frame 2 after a dropped one
    seq.frame_flags = {2: ["missing_image_file"]}
    back = ds.read_sequence(ds.write_sequence(tmp_path / "rt", seq))
    np.testing.assert_array_equal(back.frame_times, seq.frame_times)
    assert back.frame_flags == seq.frame_flags
    np.testing.assert_allclose(back.frame_gaps(), [1.0, 1.0, 2.0])
    assert back.fingerprint() == seq.fingerprint() != ds.read_sequence(ds.write_sequence(
        tmp_path / "even", Sequence(**{**vars(seq), "frame_times": None}))).fingerprint()
    back.frame_times = np.array([0.0, 0.201, 0.599])  # times rounded in names: still whole periods
    np.testing.assert_array_equal(back.frame_gaps(), [1.0, 1.0, 2.0])
    seq.frame_times = np.array([0.0, 0.2, 0.1])
    with pytest.raises(DatasetFormatError, match=r"field 'frame_times': expected strictly increasing times"):
        ds.write_sequence(tmp_path / "bad", seq)


def test_keypoint_file_errors_name_the_keypoint(written):
    _, seq_dir = written
    path = ds.frame_path(seq_dir, 1, "keypoints.json")
    rewrite_json(path, lambda d: d["people"][0].update(pose_keypoints_2d=[0.0] * 54))
    with pytest.raises(DatasetFormatError, match=r"expected 75 values .*found 54 values \(COCO-18"):
        ds.read_sequence(seq_dir, "lazy")


# ----------------------------------------------------------------------------- writer errors


@pytest.mark.parametrize(
    "edit, exc, match",
    [
        (lambda s: setattr(s.gt, "scene_vertices", np.zeros((T, N - 1, 3))), DatasetFormatError,
         r"Sequence 'seq_a': field 'gt\.scene_vertices': expected shape \(T=3, N=50, 3\), found shape \(3, 49, 3\)"),
        (lambda s: setattr(s.frames[1], "depth", np.full((H, W), np.nan, np.float32)), DatasetFormatError,
         r"field 'frames\[1\]\.depth': expected finite values"),
        (lambda s: setattr(s.frames[0], "depth", np.full((H, W), 70.0, np.float32)), DatasetFormatError,
         r"field 'frames\[0\]\.depth': expected metres in \[0, 65\.535\]"),
        (lambda s: setattr(s.frames[2], "person_mask", np.zeros((H, W), np.uint8)), DatasetFormatError,
         r"field 'frames\[2\]\.person_mask': expected dtype bool"),
        (lambda s: s.frames[0].keypoints.__setitem__((5, 0), np.nan), DatasetFormatError,
         r"field 'frames\[0\]\.keypoints\[5\] \(LShoulder\)': expected finite"),
        (lambda s: setattr(s, "name", "../evil"), DatasetFormatError, r"field 'name': expected a folder name"),
        (lambda s: setattr(s.scene, "labels", np.full(N, 3, np.int32)), DatasetFormatError,
         r"field 'scene\.labels': expected indices in \[0, 3\)"),
        (lambda s: setattr(s.gt, "certificates", [{}]), DatasetFormatError, r"field 'gt\.certificates': expected T=3 entries"),
        (lambda s: setattr(s, "meta", {"x": float("nan")}), DatasetFormatError, r"field 'meta\.x': expected a finite number"),
    ],
)
def test_writer_rejects_invalid_sequences(tmp_path, edit, exc, match):
    seq = make_sequence()
    edit(seq)
    with pytest.raises(exc, match=match):
        ds.write_sequence(tmp_path, seq)
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- OpenPose JSON


def test_openpose_round_trip_and_real_layout(tmp_path):
    rng = np.random.default_rng(5)
    kps = make_keypoints(rng)
    hand = np.abs(rng.normal(5, 2, (21, 3))).astype(np.float32) % 1
    path = write_openpose_json(tmp_path / "f_keypoints.json", kps, hand_left=hand)
    doc = json.loads(path.read_text())
    assert doc["version"] == 1.3 and len(doc["people"]) == 1
    person = doc["people"][0]
    assert len(person["pose_keypoints_2d"]) == 75 and person["hand_right_keypoints_2d"] == []
    assert person["face_keypoints_2d"] == [] and len(person["hand_left_keypoints_2d"]) == 63
    back = read_openpose_person(path, image_size=(W, H))
    np.testing.assert_array_equal(back.body, kps)
    np.testing.assert_array_equal(back.hand_left, hand)
    assert back.hand_right is None and back.face is None
    # Nobody detected: OpenPose's empty people list, read back as zeros.
    empty = write_openpose_json(tmp_path / "e.json", np.zeros((25, 3)))
    assert json.loads(empty.read_text())["people"] == []
    np.testing.assert_array_equal(read_openpose_json(empty), np.zeros((25, 3), np.float32))


def test_openpose_picks_most_confident_person(tmp_path):
    low, high = np.full((25, 3), 0.2), np.full((25, 3), 0.9)
    doc = {"version": 1.3, "people": [{"pose_keypoints_2d": low.ravel().tolist()},
                                      {"pose_keypoints_2d": high.ravel().tolist(), "face_keypoints_2d": []}]}
    (tmp_path / "p.json").write_text(json.dumps(doc))
    assert len(read_openpose_people(tmp_path / "p.json")) == 2
    np.testing.assert_array_equal(read_openpose_json(tmp_path / "p.json"), high.astype(np.float32))


def test_openpose_nan_literal_is_reported_per_keypoint(tmp_path):
    values = np.full(75, 1.0).tolist()
    values[7] = float("nan")  # Python's json writes the NaN literal
    (tmp_path / "n.json").write_text(json.dumps({"version": 1.3, "people": [{"pose_keypoints_2d": values}]}))
    with pytest.raises(DatasetFormatError, match=r"n\.json: field 'people\[0\]\.pose_keypoints_2d\[2\] \(RShoulder\)': expected finite .* found y = nan"):
        read_openpose_json(tmp_path / "n.json")


def test_validate_keypoints():
    kps = np.zeros((25, 3), np.float32)
    kps[0] = [W - 0.5, H - 0.5, 0.9]  # the far pixel edge is inside
    kps[1] = [-50.0, 900.0, 0.0]  # outside but missing: ignored
    assert validate_keypoints(kps, W, H, "det") is kps
    kps[2] = [10.0, -0.6, 0.4]
    with pytest.raises(DatasetFormatError, match=r"det: field 'pose_keypoints_2d\[2\] \(RShoulder\)': expected a point inside the 32x24 image .* found \(x, y\) = \(10\.00, -0\.60\)"):
        validate_keypoints(kps, W, H, "det")
    kps[2] = [1, 1, 1.5]
    with pytest.raises(DatasetFormatError, match=r"confidence in \[0, 1\]"):
        validate_keypoints(kps, W, H, "det")
    with pytest.raises(DatasetFormatError, match=r"expected shape \(K, 3\)"):
        validate_keypoints(np.zeros((25, 2)), W, H, "det")


# ----------------------------------------------------------------------------- results format


def make_result(seed: int = 0, deform: bool = True) -> rs.MethodResult:
    rng = np.random.default_rng(seed)
    return rs.MethodResult(
        method="mcd_full", sequence="seq_a", body=make_body(rng),
        diagnostics=[{"flags": ["no_keypoints"] if t == 1 else [], "losses": {"stage1": 12.5 + t},
                      "timings_s": {"stage1": 0.25}} for t in range(T)],
        config={"stage1": {"iters": 30}, "seed": 3}, seed=3, package_versions=ds.package_versions(),
        scene_vertices=rng.normal(0, 1, (T, N, 3)).astype(np.float32) if deform else None,
        joints=rng.normal(0, 1, (T, J, 3)).astype(np.float32),
        vertices=rng.normal(0, 1, (T, V, 3)).astype(np.float32),
    )


def test_results_round_trip(tmp_path):
    res = make_result()
    out = rs.write_results(tmp_path, res)
    assert out == tmp_path / "seq_a" and rs.results_complete(out)
    back = rs.read_results(out, num_frames=T, num_scene_vertices=N)
    assert (back.method, back.sequence, back.seed, back.coord_frame) == ("mcd_full", "seq_a", 3, "world")
    assert back.config == res.config and back.diagnostics == res.diagnostics
    assert back.package_versions == res.package_versions
    assert_same_arrays(res.body, back.body, ["shape", "pose", "global_orient", "transl"])
    assert_same_arrays(res, back, ["scene_vertices", "joints", "vertices"])
    np.testing.assert_array_equal(back.failed_frames(), [1])
    assert rs.list_results(tmp_path) == [out]
    # A method that does not deform the scene.
    plain = rs.read_results(rs.write_results(tmp_path / "b", make_result(deform=False)))
    assert plain.scene_vertices is None


def test_results_errors(tmp_path):
    res = make_result()
    res.diagnostics[2]["losses"]["stage1"] = float("nan")
    with pytest.raises(DatasetFormatError, match=r"field 'diagnostics\[2\]\.losses\.stage1': expected a finite number"):
        rs.write_results(tmp_path, res)
    res = make_result()
    res.scene_vertices = res.scene_vertices[:2]
    with pytest.raises(DatasetFormatError, match=r"field 'scene_vertices': expected shape \(T=3, N, 3\)"):
        rs.write_results(tmp_path, res)
    assert list(tmp_path.iterdir()) == []
    out = rs.write_results(tmp_path, make_result())
    with pytest.raises(DatasetFormatError, match=r"scene_vertices\.npz: field 'scene_vertices': expected shape \(T=3, N=49, 3\)"):
        rs.read_results(out, num_scene_vertices=N - 1)
    rewrite_json(out / "diagnostics.json", lambda d: d.pop())
    with pytest.raises(DatasetFormatError, match=r"diagnostics\.json: field '\(top level\)': expected T=3 entries"):
        rs.read_results(out)
    rewrite_json(out / "result.json", lambda d: d.pop("method"))
    with pytest.raises(DatasetFormatError, match=r"result\.json: field 'method': expected this field to be present"):
        rs.read_results(out)
    assert not rs.results_complete(out)


def test_results_crash_midway_leaves_nothing(tmp_path, monkeypatch):
    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(rs, "save_npz", boom)
    with pytest.raises(OSError, match="disk full"):
        rs.write_results(tmp_path, make_result())
    assert os.listdir(tmp_path) == [] and not rs.results_complete(tmp_path / "seq_a")


def test_results_round_trip_keeps_body_contacts(tmp_path):
    from mcd.io import MethodResult, read_results, write_results
    from mcd.io.structures import BodyParamsNP

    T, V = 2, 7
    body = BodyParamsNP(model="anny", model_version="x", shape=np.zeros((T, 6)), pose=np.zeros((T, 3, 3)),
                        global_orient=np.zeros((T, 3)), transl=np.zeros((T, 3)))
    contacts = np.zeros((T, V), bool)
    contacts[0, 3] = True
    res = MethodResult(method="m", sequence="s", body=body, config={},
                       diagnostics=[{"flags": [], "losses": {}, "timings_s": {}}] * T, body_contacts=contacts)
    back = read_results(write_results(tmp_path, res))
    np.testing.assert_array_equal(back.body_contacts, contacts)


def test_results_scene_hits_round_trip_and_errors(tmp_path):
    res = make_result()
    res.hit_points = np.array([[0.0, 0.1, 2.0], [0.2, 0.1, 2.1], [0.1, 0.0, 2.2]], np.float32)
    res.hit_frames = np.array([0, 0, 2], np.int32)
    res.hit_vertex_ids = np.array([4, 9, 4], np.int32)
    back = rs.read_results(rs.write_results(tmp_path / "a", res))
    assert_same_arrays(res, back, ["hit_points", "hit_frames", "hit_vertex_ids"])
    res.hit_frames = np.array([0, 0, T], np.int32)
    with pytest.raises(DatasetFormatError, match=r"field 'hit_frames': expected indices in \[0, 3\)"):
        rs.write_results(tmp_path / "b", res)
    res.hit_frames = None
    with pytest.raises(DatasetFormatError, match=r"field 'hit_frames': expected present together with"):
        rs.write_results(tmp_path / "b", res)
    # Results written before the hits existed have no has_scene_hits key and read without hits.
    out = rs.write_results(tmp_path / "c", make_result())
    rewrite_json(out / "result.json", lambda d: d.pop("has_scene_hits"))
    assert rs.read_results(out).hit_points is None
