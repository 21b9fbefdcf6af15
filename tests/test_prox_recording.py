"""A recording in PROX's real conventions runs through ``mcd fit --method mcd_full`` and deforms its sofa."""
from __future__ import annotations

import json

import numpy as np
import pytest

from mcd.io import read_results
from mcd.io.prox import ProxReadWarning, ProxRecordingConfig, read_prox_recording
from tests.fixtures import seated_sequence
from tests.prox_fixture import person_mask, write_real_prox_recording
from validation.cli import main
from validation.evaluate import posed_points

T, DROP = 6, 2
KEPT = [t for t in range(T) if t != DROP]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    root = tmp_path_factory.mktemp("prox") / "PROX"
    seq = seated_sequence(T=T)
    return seq, write_real_prox_recording(root, seq, drop=DROP, outside_frame=0), root / "PROX.yaml"


def test_the_reader_undoes_prox_conventions(recording):
    seq, rec, yaml = recording
    with pytest.warns(ProxReadWarning, match=r"re-orthonormalised"):
        read = read_prox_recording(rec, ProxRecordingConfig(prox_config=str(yaml)), load_frames=True)
    assert read.num_frames == len(KEPT)
    np.testing.assert_array_equal(read.camera.K, seq.camera.K)  # the PROX.yaml-style config, not Color.json
    assert not read.camera.dist.any()
    np.testing.assert_allclose(read.camera.world_to_camera, seq.camera.world_to_camera, atol=5e-4)
    np.testing.assert_allclose(read.frame_gaps(), [1, 1, 2, 1, 1], atol=0.05)
    assert read.frame_flags == {0: ["keypoints_outside_image"]}
    expected = seq.keypoints_array()[KEPT].copy()
    expected[0, 4, 2] = 0.0  # the point past the border is dropped
    np.testing.assert_allclose(read.keypoints_array()[:, :, 2], expected[:, :, 2], atol=1e-6)
    np.testing.assert_allclose(read.keypoints_array()[1:], expected[1:], atol=1e-4)
    for i, t in enumerate(KEPT):  # un-mirrored masks are the body's silhouette again
        np.testing.assert_array_equal(read.frames[i].person_mask, person_mask(seq, t))
    np.testing.assert_array_equal(read.scene.deformable, seq.scene.deformable)  # PROX-E labels, sofa on the seat


@pytest.mark.slow
def test_mcd_full_fits_the_recording_and_deforms_the_sofa(recording, tmp_path):
    seq, rec, yaml = recording
    out = tmp_path / "res"
    with pytest.warns(ProxReadWarning, match=r"re-orthonormalised"):
        code = main(["fit", str(rec), "--method", "mcd_full", "--out", str(out), "--prox-config", str(yaml)])
    assert code == 0
    assert json.loads((out / "run.json").read_text())["prox_reader"]["prox_config"] == str(yaml)
    res = read_results(out / rec.name)
    assert "keypoints_outside_image" in res.diagnostics[0]["flags"]
    # The deformed scene, back in the world frame: the sofa moved, the floor did not.
    c2w = np.linalg.inv(seq.camera.world_to_camera)
    world = res.scene_vertices @ c2w[:3, :3].T + c2w[:3, 3]
    moved = np.linalg.norm(world - seq.scene.vertices, axis=-1).max(0)
    soft = seq.scene.deformable
    assert moved[soft].max() > 5e-3 and moved[~soft].max() < 1e-3
    # The bodies land where the ground truth is (the conventions were undone, not guessed).
    joints, _ = posed_points(res.body, "camera", np.linalg.inv(np.round(c2w, 4)))
    gt_joints, _ = posed_points(seq.gt.body, "world", np.eye(4))
    pje = np.linalg.norm(joints - gt_joints[KEPT], axis=-1).mean()
    assert pje < 0.1, f"PJE {1000 * pje:.1f} mm"
    # Scored as it was read (run.json's prox_reader): without ground truth, non-collision.
    report = tmp_path / "report.json"
    assert main(["evaluate", str(rec), str(out), "--json", str(report)]) == 0
    row = json.loads(report.read_text())["methods"]["mcd_full"]
    assert row["frames"] == len(KEPT) and 0.0 <= row["non_collision_pct"] <= 100.0
