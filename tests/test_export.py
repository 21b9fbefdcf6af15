"""``mcd export --format prox``: a dataset read back through the PROX reader gives the same inputs and fits."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from mcd.io import read_body_params, read_results, read_sequence, write_dataset_manifest, write_sequence
from mcd.io.prox import MPCAT40, ProxRecordingConfig, read_prox_recording
from tests.fixtures import seated_sequence
from tests.prox_fixture import person_mask
from validation.cli import main
from validation.export import frame_stem

T = 3
READ_BACK = ProxRecordingConfig(intrinsics="calibration")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    seq = seated_sequence(T=T)
    rng = np.random.default_rng(0)
    for t, frame in enumerate(seq.frames):  # inputs that mirroring would change
        frame.person_mask = person_mask(seq, t)
        frame.rgb = rng.integers(0, 256, frame.rgb.shape, dtype=np.uint8)
    write_sequence(root / "data", seq)
    write_dataset_manifest(root / "data", config={"fixture": "seated"}, seed=0)
    assert main(["export", str(root / "data"), "--format", "prox", "--out", str(root / "prox"),
                 "--image-format", "png"]) == 0
    return root, read_sequence(root / "data" / seq.name)


def test_frame_stems_carry_the_time():
    assert frame_stem(0, 30.0) == "s001_frame_00001__00.00.00.000"
    assert frame_stem(29, 30.0) == "s001_frame_00030__00.00.00.967"
    assert frame_stem(1, 30.0, np.array([0.0, 3725.5])) == "s001_frame_00002__01.02.05.500"


def test_export_reads_back_to_the_same_inputs(exported):
    root, seq = exported
    rec = root / "prox" / "seated" / "recordings" / "seated_00000_01"
    assert json.loads((root / "prox" / "export.json").read_text())["recordings"] == [str(rec.relative_to(root / "prox"))]
    back = read_prox_recording(rec, READ_BACK, load_frames=True)
    np.testing.assert_array_equal(back.keypoints_array(), seq.keypoints_array())
    for a, b in zip(back.frames, seq.frames):
        np.testing.assert_array_equal(a.person_mask, b.person_mask)
        np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(back.camera.K, seq.camera.K)
    np.testing.assert_array_equal(back.camera.dist, seq.camera.dist)
    np.testing.assert_allclose(back.camera.world_to_camera, seq.camera.world_to_camera, atol=1e-12)
    for key in ("vertices", "faces", "labels", "deformable", "part_ids"):
        np.testing.assert_array_equal(getattr(back.scene, key), getattr(seq.scene, key))
    assert back.scene.label_names == seq.scene.label_names and back.fps == seq.fps
    np.testing.assert_array_equal(back.frame_gaps(), np.ones(T))
    # PROX-E labels for the tools that read those (our "seat" has no mpcat40 class: "misc").
    sem = trimesh.load(root / "prox" / "seated" / "scenes_semantics" / "seated_withlabels.ply", process=False)
    red = np.asarray(sem.visual.vertex_colors)[:, 0]
    names = np.array(seq.scene.label_names)[seq.scene.labels]
    assert set(red[names == "floor"]) == {5 * MPCAT40.index("floor")}
    # The ground truth beside it: PROX's fitting-output layout of meshes, our body params.
    gt = root / "prox" / "seated" / "gt" / "seated_00000_01"
    mesh = trimesh.load(gt / "meshes" / frame_stem(1, seq.fps) / "000.ply", process=False)
    np.testing.assert_allclose(mesh.vertices, seq.gt.vertices[1], atol=1e-6)
    np.testing.assert_array_equal(read_body_params(gt / "body_params.npz").pose, seq.gt.body.pose)
    assert len(list((gt / "scenes").glob("*.ply"))) == T


def test_export_resumes_only_its_own_data(exported, tmp_path, capsys):
    root, seq = exported
    assert main(["export", str(root / "data"), "--format", "prox", "--out", str(root / "prox"),
                 "--image-format", "png"]) == 0  # done already: kept
    other = seated_sequence(T=2)  # another dataset, the same sequence name
    write_sequence(tmp_path / "other", other)
    write_dataset_manifest(tmp_path / "other", config={}, seed=1)
    assert main(["export", str(tmp_path / "other"), "--format", "prox", "--out", str(root / "prox")]) == 2
    assert "holds an export of other data" in capsys.readouterr().err


@pytest.mark.slow
def test_mcd_full_on_the_export_matches_the_original(exported):
    root, seq = exported
    rec = root / "prox" / "seated" / "recordings" / "seated_00000_01"
    assert main(["fit", str(root / "data"), "--method", "mcd_full", "--out", str(root / "fit_a")]) == 0
    assert main(["fit", str(rec), "--method", "mcd_full", "--out", str(root / "fit_b"),
                 "--intrinsics", "calibration"]) == 0
    a, b = read_results(root / "fit_a" / seq.name), read_results(root / "fit_b" / rec.name)
    for key in ("shape", "pose", "global_orient", "transl"):
        np.testing.assert_allclose(getattr(b.body, key), getattr(a.body, key), atol=1e-5, err_msg=key)
    np.testing.assert_allclose(b.scene_vertices, a.scene_vertices, atol=1e-5)
