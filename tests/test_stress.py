"""mcd stress: the perturbations (against closed forms) and a run on the fixture (JSON + PNG, no NaN)."""
import json
import math

import cv2
import numpy as np
import pytest
import roma
import torch

import mcd.pipeline as pipeline
from mcd.body import load_body_model
from mcd.io import write_dataset_manifest, write_sequence
from mcd.config import config_from_dict
from mcd.pipeline import FitConfig
from synth.config import GeneratorConfig
from tests.fixtures import seated_sequence
from validation.cli import main
from validation.stress import (
    AXES, check_levels, data_overrides, level_fit_config, occlusion_overrides, perturb_keypoints,
    perturb_keypoints_oks, perturb_sequence, run_stress, sequence_rng,
)
from mcd.stages.start_perturbation import perturb_start_params


def test_keypoint_noise_has_the_requested_sigma_and_leaves_missing_points_alone():
    rng = np.random.default_rng(0)
    kp = np.zeros((400, 25, 3), np.float32)
    kp[..., 0], kp[..., 1], kp[..., 2] = 320.0, 240.0, 0.8
    kp[:, 3, 2] = 0.0  # missing
    out = perturb_keypoints(kp, 4.0, (640, 480), rng)
    d = (out[..., :2] - kp[..., :2])[kp[..., 2] > 0]
    assert abs(d.std() - 4.0) < 0.1 and abs(d.mean()) < 0.1  # 19,200 draws: std error ~0.02
    np.testing.assert_array_equal(out[:, 3], kp[:, 3])
    np.testing.assert_array_equal(out[..., 2], kp[..., 2])
    np.testing.assert_array_equal(perturb_keypoints(kp, 0.0, (640, 480), rng), kp)


def test_oks_keypoint_noise_scales_with_the_person_and_the_joint():
    from synth.detectors import OKS_SIGMAS_BODY25

    kp = np.zeros((3000, 25, 3), np.float32)
    kp[..., 0], kp[..., 1], kp[..., 2] = 320.0, 240.0, 0.8
    kp[:, 3, 2] = 0.0  # missing stays missing
    scales = np.where(np.arange(3000) % 2 == 0, 100.0, 200.0)
    out = perturb_keypoints_oks(kp, scales, 0.5, 30.0, (640, 480), np.random.default_rng(0))
    d = out[..., :2] - kp[..., :2]
    np.testing.assert_array_equal(out[:, 3], kp[:, 3])
    moved = np.abs(d).max(-1) > 0
    assert moved[:, [0, 1, 2, 4]].all()
    for parity, s in ((0, 100.0), (1, 200.0)):  # robust sigma (outliers land at the same place here)
        mad = np.median(np.abs(d[parity::2]), axis=(0, 2)) / 0.6745
        keep = np.arange(25) != 3
        np.testing.assert_allclose(mad[keep] / s, 0.5 * OKS_SIGMAS_BODY25[keep], rtol=0.08)
    np.testing.assert_array_equal(perturb_keypoints_oks(kp, scales, 0.0, 30.0, (640, 480),
                                                        np.random.default_rng(0)), kp)
    with pytest.raises(ValueError, match=r"scales: expected \(3000,\) finite person scales"):
        perturb_keypoints_oks(kp, scales[:5], 0.5, 30.0, (640, 480), np.random.default_rng(0))


def test_keypoints_pushed_out_of_the_image_become_missing():
    kp = np.zeros((1, 25, 3), np.float32)
    kp[0, :, :2], kp[0, :, 2] = (1.0, 1.0), 0.9
    out = perturb_keypoints(kp, 50.0, (64, 48), np.random.default_rng(1))
    x, y, c = out[0].T
    inside = (x >= -0.5) & (x <= 63.5) & (y >= -0.5) & (y <= 47.5)
    assert inside.all()
    assert (c == 0).any() and (c[c > 0] == np.float32(0.9)).all()


def test_start_perturbation_turns_about_the_root_joint_by_the_level():
    model = load_body_model("anny", "low")
    params = model.default_params(2)
    params.global_orient[:] = torch.tensor([[0.3, -0.2, 1.0], [0.0, 0.5, 0.0]])
    params.transl[:] = torch.tensor([[0.1, 0.2, 3.0], [0.0, -0.1, 2.5]])
    out = perturb_start_params(params, 30.0, 0.0, np.random.default_rng(3))
    R0, R1 = roma.rotvec_to_rotmat(params.global_orient), roma.rotvec_to_rotmat(out.global_orient)
    delta = R1 @ R0.transpose(1, 2)
    angle = torch.rad2deg(roma.rotmat_to_rotvec(delta).norm(dim=-1))
    torch.testing.assert_close(angle, torch.full((2,), 30.0), atol=1e-3, rtol=0)
    torch.testing.assert_close(delta[0], delta[1], atol=1e-5, rtol=0)  # one axis for the sequence
    with torch.no_grad():
        root0, root1 = model(params).joints[:, 0], model(out).joints[:, 0]
    torch.testing.assert_close(root1, root0, atol=1e-5, rtol=0)
    moved = perturb_start_params(params, 0.0, 0.25, np.random.default_rng(3))
    shift = moved.transl - params.transl
    torch.testing.assert_close(shift.norm(dim=-1), torch.full((2,), 0.25), atol=1e-6, rtol=0)
    torch.testing.assert_close(moved.global_orient, params.global_orient)


def test_the_init_hook_is_applied_after_stage1_and_recorded():
    seq = seated_sequence(T=2)
    plain = pipeline.fit_sequence(seq, "smplifyx", FitConfig())
    cfg = config_from_dict(FitConfig, {"init_perturbation": {"rotation_deg": 30.0, "translation_m": 0.25, "seed": 4}})
    turned = pipeline.fit_sequence(seq, "smplifyx", cfg)  # Stage 1 alone: its output is the perturbed start
    assert turned.config["init_perturbation"] == {"rotation_deg": 30.0, "translation_m": 0.25, "seed": 4}
    shift = np.linalg.norm(turned.body.transl - plain.body.transl, axis=-1)
    np.testing.assert_allclose(shift, 0.25, atol=1e-6)
    rel = roma.rotvec_to_rotmat(torch.as_tensor(turned.body.global_orient)) @ \
        roma.rotvec_to_rotmat(torch.as_tensor(plain.body.global_orient)).transpose(-1, -2)
    np.testing.assert_allclose(roma.rotmat_to_rotvec(rel).norm(dim=-1).numpy(), math.radians(30.0), atol=1e-5)
    assert level_fit_config(FitConfig(), "init_rotation", 15.0).init_perturbation.rotation_deg == 15.0
    assert level_fit_config(FitConfig(), "init_translation", 0.1).init_perturbation.translation_m == 0.1


def test_mask_noise_is_seeded_per_frame_and_exact_at_level_zero():
    seq = seated_sequence(T=2)
    for f in seq.frames:
        f.person_mask[:] = False
        f.person_mask[60:180, 120:200] = True
    same = perturb_sequence(seq, "mask_noise", 0.0, seed=0)
    assert all((a.person_mask == b.person_mask).all() for a, b in zip(same.frames, seq.frames))
    noisy = perturb_sequence(seq, "mask_noise", 4.0, seed=0)
    again = perturb_sequence(seq, "mask_noise", 4.0, seed=0)
    changed = [(a.person_mask != b.person_mask).mean() for a, b in zip(noisy.frames, seq.frames)]
    assert all(0 < c < 0.2 for c in changed)
    assert all((a.person_mask == b.person_mask).all() for a, b in zip(noisy.frames[::-1], again.frames[::-1]))
    np.testing.assert_array_equal(noisy.keypoints_array(), seq.keypoints_array())


def test_levels_configs_and_overrides():
    assert check_levels("init_rotation", [0, 15]) == [0.0, 15.0]
    for bad in ([-1.0], [math.nan], [2.0]):
        with pytest.raises(ValueError, match="occlusion takes levels"):
            check_levels("occlusion", bad)
    with pytest.raises(ValueError, match="axis: expected one of"):
        check_levels("blur", [1])
    cfg = level_fit_config(FitConfig(seed=4), "contact_noise", 0.2)
    assert cfg.contacts.kind == "noisy_oracle" and cfg.contacts.noisy.flip_rate == 0.2 and cfg.contacts.noisy.seed == 4
    assert level_fit_config(FitConfig(), "keypoint_noise", 3.0) == FitConfig()
    occ = occlusion_overrides({"sequences": 1, "occlusion": {"sides": ["left"]}}, 0.3)
    assert occ == {"sequences": 1, "occlusion": {"sides": ["left"], "probability": 1.0, "fraction": [0.3, 0.3],
                                                 "target": "contact"}}
    assert occlusion_overrides({}, 0.0)["occlusion"] == {"probability": 0.0}
    stiff = data_overrides("stiffness", {"sequences": 2, "scene": {"edge_length": 0.05}}, 2.0)
    assert stiff == {"sequences": 2, "scene": {"edge_length": 0.05, "young_scale": 2.0}}
    config_from_dict(GeneratorConfig, stiff)  # the generator accepts it
    with pytest.raises(ValueError, match="axis stiffness: expected a positive"):
        data_overrides("stiffness", {}, 0.0)
    assert set(AXES) == {"occlusion", "stiffness", "init_rotation", "init_translation", "keypoint_noise",
                         "keypoint_noise_oks",
                         "mask_noise", "contact_noise"}
    a, b = sequence_rng(0, "x", "s").random(3), sequence_rng(0, "x", "s").random(3)
    np.testing.assert_array_equal(a, b)


def test_occlusion_needs_the_generator(tmp_path):
    with pytest.raises(ValueError, match="give --preset, not --data"):
        run_stress("occlusion", [0.2], tmp_path, methods=["smplifyx"], data=tmp_path)


@pytest.mark.slow
def test_stress_keypoint_noise_on_the_fixture_writes_json_and_png_without_nan(tmp_path, capsys):
    data = tmp_path / "data"
    write_sequence(data, seated_sequence(T=2))
    write_dataset_manifest(data, config={"fixture": "seated"}, seed=0)
    out = tmp_path / "out"
    rc = main(["stress", "--axis", "keypoint_noise", "--levels", "0", "6", "--data", str(data), "--methods",
               "smplifyx", "--out", str(out), "--no-progress"])
    assert rc == 0
    text = (out / "stress_keypoint_noise.json").read_text()
    content = json.loads(text, parse_constant=lambda name: pytest.fail(f"{name} in the JSON"))
    assert content["levels"] == [0.0, 6.0] and content["failures"] == 0
    rows = content["results"]["smplifyx"]
    assert [r["level"] for r in rows] == [0.0, 6.0]
    for r in rows:
        assert r["failures"] == []
        assert all(math.isfinite(r[k]) for k in ("pje_mm", "v2v_mm", "pa_pje_mm", "non_collision_pct"))
        assert r["frames"] == 2
    assert rows[1]["pje_mm"] > rows[0]["pje_mm"]  # 6 px of noise on exact detections hurts
    image = cv2.imread(str(out / "stress_keypoint_noise.png"))
    assert image is not None and image.shape[0] > 200 and image.std() > 5
    assert "smplifyx" in capsys.readouterr().out


@pytest.mark.slow
def test_stress_on_the_first_sequences_with_oks_noise(tmp_path):
    data = tmp_path / "data"
    write_sequence(data, seated_sequence(T=2, name="a"))
    write_sequence(data, seated_sequence(T=3, name="b"))
    write_dataset_manifest(data, config={"fixture": "seated"}, seed=0)
    rc = main(["stress", "--axis", "keypoint_noise_oks", "--levels", "0", "0.5", "--data", str(data), "--methods",
               "smplifyx", "--out", str(tmp_path / "out"), "--sequences", "1", "--no-progress"])
    assert rc == 0
    content = json.loads((tmp_path / "out" / "stress_keypoint_noise_oks.json").read_text())
    assert content["sequences"] == 1 and content["failures"] == 0
    rows = content["results"]["smplifyx"]
    assert [r["frames"] for r in rows] == [2, 2]  # sequence "a" only
    assert rows[1]["pje_mm"] > rows[0]["pje_mm"]
    assert main(["stress", "--axis", "keypoint_noise", "--data", str(data), "--out", str(tmp_path / "o2"),
                 "--sequences", "0"]) == 2


def test_a_method_that_fails_is_recorded_per_level_and_the_run_goes_on(tmp_path, monkeypatch):
    def broken(inputs, cfg):
        raise FloatingPointError("diverged on purpose")

    monkeypatch.setitem(pipeline.METHODS, "broken", broken)
    data = tmp_path / "data"
    write_sequence(data, seated_sequence(T=1))
    write_dataset_manifest(data, config={"fixture": "seated"}, seed=0)
    report = run_stress("keypoint_noise", [0, 2], tmp_path / "out", methods=["broken"], data=data, progress=False)
    rows = report.content["results"]["broken"]
    assert report.failures == 2 and [r["level"] for r in rows] == [0.0, 2.0]
    for r in rows:
        assert r["pje_mm"] is None and r["non_collision_pct"] is None
        assert r["failures"][0]["sequence"] == "seated"
        assert "FloatingPointError: diverged on purpose" in r["failures"][0]["error"]
    json.loads(report.json_path.read_text(), parse_constant=lambda name: pytest.fail(f"{name} in the JSON"))
    assert cv2.imread(str(report.png_path)) is not None
