"""synth.detectors and synth.occlusion: error statistics, visibility and occlusion control."""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
import trimesh

from mcd.body import BODY25_FLIP
from mcd.camera import intrinsics_from_fov, project_points, world_to_camera_points
from mcd.io.openpose import read_openpose_json, validate_keypoints, write_openpose_json
from mcd.io.structures import CameraInfo, SceneMesh
from synth.config import KeypointConfig, MaskConfig, RenderConfig
from synth.detectors import (
    OKS_SIGMAS_BODY25, degrade_mask, detect_keypoints, keypoint_occlusion, oks_noise_process, person_scale,
)
from synth.occlusion import body_occlusion_fraction, plan_occluder, points_occlusion_fraction
from synth.appearance import sample_appearance
from synth.cameras import look_at_world_to_camera
from synth.render import LABEL_PLACED_OCCLUDER, Renderer

W, H = 640, 480
CAM = CameraInfo(K=intrinsics_from_fov(W, H, 60.0), dist=np.zeros(5),
                 world_to_camera=look_at_world_to_camera((0.0, -3.0, 1.2), (0.0, 0.0, 1.0)), width=W, height=H)


def _keypoints(rng) -> np.ndarray:
    """(25, 3) points around the world origin, well inside the view."""
    return np.stack([rng.uniform(-0.6, 0.6, 25), rng.uniform(-0.2, 0.2, 25), rng.uniform(0.4, 1.6, 25)], axis=1)


def _clean(**changes) -> KeypointConfig:
    base = dict(sigma_px=0.0, dropout=0.0, swap_probability=0.0)
    base.update(changes)
    return dataclasses.replace(KeypointConfig(), **base)


def _run(cfg, frames=400, depth=None, seed=0, kp=None):
    rng = np.random.default_rng(seed)
    kp = _keypoints(np.random.default_rng(99)) if kp is None else kp
    return kp, [detect_keypoints(kp, CAM, depth, cfg, rng) for _ in range(frames)]


def test_noise_sigma_and_zero_mean():
    kp, dets = _run(_clean(sigma_px=3.0))
    err = np.stack([d.keypoints[:, :2] - d.projected for d in dets]).reshape(-1, 2)
    assert np.abs(err.mean(0)).max() < 0.1
    np.testing.assert_allclose(err.std(0), 3.0, rtol=0.04)


def test_oks_noise_sigma_follows_the_oks_factors_and_the_person_scale():
    cfg = _clean(noise_model="oks", oks_scale=0.5)
    T, scale = 3000, 180.0
    oks = oks_noise_process(T, 30.0, outliers=0.0, correlation_s=0.0, rng=np.random.default_rng(1))
    kp = _keypoints(np.random.default_rng(99))
    rng = np.random.default_rng(0)
    dets = [detect_keypoints(kp, CAM, None, cfg, rng, (oks.unit[t], oks.source[t], scale)) for t in range(T)]
    err = np.stack([d.keypoints[:, :2] - d.projected for d in dets])  # (T, K, 2)
    sigma = err.std(axis=(0, 2))
    np.testing.assert_allclose(sigma / scale, 0.5 * OKS_SIGMAS_BODY25, rtol=0.05)  # per joint, as COCO's ratios
    with pytest.raises(ValueError, match="oks: expected this frame's OKS noise exactly when"):
        detect_keypoints(kp, CAM, None, cfg, rng)


def test_oks_noise_outlier_share_and_time_correlation():
    fps, tau, share = 30.0, 0.3, 0.04
    oks = oks_noise_process(4000, fps, outliers=share, correlation_s=tau, rng=np.random.default_rng(2))
    assert abs(oks.outlier.mean() - share) < 0.01  # within 1 percentage point
    own = np.arange(25)
    flips = np.asarray(BODY25_FLIP)
    sided = flips != own
    swaps = (oks.source == flips[None]) & oks.outlier & sided[None]
    assert abs(swaps.sum() / (oks.outlier & sided[None]).sum() - 0.5) < 0.05  # half of the sided ones swap
    u = oks.unit
    np.testing.assert_allclose(u.std(axis=0), 1.0, atol=0.12)  # unit variance in every frame's marginal
    lag1 = (u[1:] * u[:-1]).mean() / (u * u).mean()
    assert lag1 == pytest.approx(np.exp(-1.0 / (fps * tau)), abs=0.02)
    again = oks_noise_process(4000, fps, outliers=share, correlation_s=tau, rng=np.random.default_rng(2))
    np.testing.assert_array_equal(again.unit, oks.unit)
    assert person_scale(np.ones((20, 5), bool)) == pytest.approx(10.0)


def test_noise_free_detection_is_the_projection():
    kp, dets = _run(_clean(), frames=1)
    uv = project_points(world_to_camera_points(kp, CAM.world_to_camera), CAM.K)
    np.testing.assert_allclose(dets[0].keypoints[:, :2], uv, atol=1e-4)  # float32 storage
    assert np.all(dets[0].keypoints[:, 2] == pytest.approx(KeypointConfig().confidence[1]))


def test_confidence_falls_with_error_and_stays_in_range():
    cfg = _clean(sigma_px=2.0)
    _, dets = _run(cfg)
    k = np.concatenate([d.keypoints for d in dets])
    err = np.linalg.norm(k[:, :2] - np.concatenate([d.projected for d in dets]), axis=1)
    lo, hi = cfg.confidence
    assert k[:, 2].min() >= lo - 1e-6 and k[:, 2].max() <= hi + 1e-6
    assert np.corrcoef(err, k[:, 2])[0, 1] < -0.9


def test_dropout_rate():
    _, dets = _run(_clean(sigma_px=1.0, dropout=0.2))
    missing = np.stack([d.keypoints[:, 2] == 0 for d in dets])
    dropped = np.stack([d.dropped for d in dets])
    np.testing.assert_array_equal(missing, dropped)
    assert abs(missing.mean() - 0.2) < 0.015  # binomial sd 0.004 over 10,000 draws
    assert np.all(np.stack([d.keypoints for d in dets])[missing] == 0)


def test_left_right_swap():
    kp = _keypoints(np.random.default_rng(99))
    plain = detect_keypoints(kp, CAM, None, _clean(sigma_px=1.0), np.random.default_rng(5))
    swapped = detect_keypoints(kp, CAM, None, _clean(sigma_px=1.0, swap_probability=1.0), np.random.default_rng(5))
    assert swapped.swapped and not plain.swapped
    np.testing.assert_array_equal(swapped.keypoints, plain.keypoints[list(BODY25_FLIP)])
    # The right shoulder (2) now holds the left shoulder's (5) detection.
    np.testing.assert_array_equal(swapped.keypoints[2], plain.keypoints[5])
    _, dets = _run(_clean(swap_probability=0.25), frames=2000)
    assert abs(np.mean([d.swapped for d in dets]) - 0.25) < 0.03


def test_out_of_view_and_behind_camera_are_missing():
    kp = _keypoints(np.random.default_rng(99))
    kp[0] = (10.0, 0.0, 1.0)  # far outside the field of view
    kp[1] = (0.0, -5.0, 1.2)  # behind the camera
    det = detect_keypoints(kp, CAM, None, _clean(), np.random.default_rng(0))
    assert not det.in_view[:2].any() and det.in_view[2:].all()
    assert np.all(det.keypoints[:2] == 0)
    validate_keypoints(det.keypoints, W, H, "test")


def _render_nonperson_depth(boxes: list[trimesh.Trimesh]):
    tm = trimesh.util.concatenate(boxes)
    n = len(tm.vertices)
    scene = SceneMesh(np.asarray(tm.vertices, float), np.asarray(tm.faces, np.int64), np.zeros(n, np.int32),
                      ["wall"], np.zeros(n, bool), np.zeros(n, np.int32))
    ball = trimesh.creation.icosphere(1, 0.01)
    ball.apply_translation((0.0, -20.0, 0.0))
    app = sample_appearance(np.random.default_rng(0), scene.label_names, RenderConfig())
    with Renderer(CAM, scene, ball.faces, np.zeros(len(ball.vertices), int), ("torso_front",), app) as r:
        return r.render(ball.vertices, scene.vertices)


def test_occlusion_by_rendered_depth():
    # A screen at y = -1.5 covering world x < 0 (camera at x = 0): a ray to a point at y = 0
    # crosses the screen's plane at x / 2, so exactly the points with x < 0 are hidden.
    screen = trimesh.creation.box(extents=(4.0, 0.05, 3.0))
    screen.apply_translation((-2.0, -1.5, 1.0))
    back_wall = trimesh.creation.box(extents=(6.0, 0.1, 4.0))
    back_wall.apply_translation((0.0, 1.5, 1.0))  # behind the keypoints: must not hide them
    frame = _render_nonperson_depth([screen, back_wall])
    rng = np.random.default_rng(4)
    kp = _keypoints(rng)
    kp[:, 0] = np.where(np.abs(kp[:, 0]) < 0.05, 0.1, kp[:, 0])
    kp[:, 1] = 0.0
    hidden = kp[:, 0] < 0
    assert 3 < hidden.sum() < 22
    cfg = _clean(sigma_px=1.0)
    det = detect_keypoints(kp, CAM, frame.depth_nonperson, cfg, np.random.default_rng(1))
    np.testing.assert_array_equal(det.occluded, hidden)
    lo, hi = cfg.occluded_confidence
    assert np.all((det.keypoints[hidden, 2] >= lo) & (det.keypoints[hidden, 2] <= hi))
    assert np.all(det.keypoints[~hidden, 2] >= cfg.confidence[0])
    det = detect_keypoints(kp, CAM, frame.depth_nonperson, dataclasses.replace(cfg, occluded="missing"),
                           np.random.default_rng(1))
    assert np.all(det.keypoints[hidden] == 0) and np.all(det.keypoints[~hidden, 2] > 0)


def test_keypoint_occlusion_tolerance():
    D = np.zeros((4, 4), np.float32)
    D[1, 1] = 2.0
    uv = np.array([[1.2, 0.9], [1.0, 1.0], [3.0, 3.0], [9.0, 9.0]])
    z = np.array([2.1, 2.01, 5.0, 5.0])
    np.testing.assert_array_equal(keypoint_occlusion(uv, z, D, 0.03), [True, False, False, False])


def test_openpose_json_round_trip(tmp_path):
    _, dets = _run(_clean(sigma_px=2.0, dropout=0.3), frames=1)
    path = write_openpose_json(tmp_path / "kp.json", dets[0].keypoints, image_size=(W, H))
    np.testing.assert_array_equal(read_openpose_json(path, image_size=(W, H)), dets[0].keypoints)


def test_bad_keypoint_input_raises():
    with pytest.raises(ValueError, match=r"\(25, 3\)"):
        detect_keypoints(np.zeros((24, 3)), CAM, None, KeypointConfig(), np.random.default_rng(0))
    with pytest.raises(ValueError, match="NaN"):
        detect_keypoints(np.full((25, 3), np.nan), CAM, None, KeypointConfig(), np.random.default_rng(0))
    with pytest.raises(ValueError, match="depth_nonperson"):
        detect_keypoints(np.ones((25, 3)), CAM, np.zeros((3, 3)), KeypointConfig(), np.random.default_rng(0))


# ----------------------------------------------------------------------------- masks
def _disk_mask(radius=60, size=(240, 320)):
    m = np.zeros(size, np.uint8)
    cv2.circle(m, (size[1] // 2, size[0] // 2), radius, 1, thickness=-1)
    return m.astype(bool)


def _mask_cfg(**changes) -> MaskConfig:
    base = dict(mode="degraded", morph_px=(0.0, 0.0), boundary_noise_px=0.0, holes=(0, 0))
    base.update(changes)
    return dataclasses.replace(MaskConfig(), **base)


def test_exact_mask_is_unchanged():
    m = _disk_mask()
    out = degrade_mask(m, dataclasses.replace(MaskConfig(), mode="exact"), np.random.default_rng(0))
    np.testing.assert_array_equal(out, m)
    np.testing.assert_array_equal(degrade_mask(m, _mask_cfg(), np.random.default_rng(0)), m)


@pytest.mark.parametrize("r", [-4.0, 3.0])
def test_erosion_and_dilation_move_the_boundary(r):
    R = 60
    out = degrade_mask(_disk_mask(R), _mask_cfg(morph_px=(r, r)), np.random.default_rng(0))
    expected = np.pi * (R + r) ** 2
    assert abs(out.sum() - expected) / expected < 0.03


def test_boundary_noise_displacement_amplitude():
    R, amp = 60, 2.0
    m = _disk_mask(R)
    out = degrade_mask(m, _mask_cfg(boundary_noise_px=amp, boundary_noise_scale_px=6.0), np.random.default_rng(1))
    changed = (out ^ m).sum()
    mean_abs_shift = changed / (2 * np.pi * R)  # area changed per boundary length
    # |N(0, amp)| has mean 0.8 amp; the field is only roughly normal along the boundary.
    assert 0.4 * amp < mean_abs_shift < 1.2 * amp
    assert abs(int(out.sum()) - int(m.sum())) < 0.3 * changed + 2 * np.pi * R * 0.3


def test_holes_are_cut_inside_the_mask():
    m = np.zeros((240, 320), bool)
    m[20:220, 30:290] = True
    out = degrade_mask(m, _mask_cfg(holes=(3, 3), hole_radius_px=(5.0, 5.0)), np.random.default_rng(2))
    assert not (out & ~m).any()
    removed = (m & ~out).sum()
    disk = (np.pi * 5.5 ** 2)
    assert 0.5 * disk < removed < 3.2 * disk


def test_degradation_is_deterministic():
    m = _disk_mask()
    a = degrade_mask(m, MaskConfig(), np.random.default_rng(8))
    b = degrade_mask(m, MaskConfig(), np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)


# ----------------------------------------------------------------------------- occlusion control
@pytest.mark.parametrize("side", ["left", "right", "bottom"])
@pytest.mark.parametrize("requested", [0.3, 0.6])
def test_occluder_hides_requested_body_fraction(side, requested):
    # A standing capsule "body" over a floor; ``±10 %`` is absolute: 0.3 -> [0.2, 0.4].
    body = trimesh.creation.capsule(height=1.3, radius=0.22, count=[24, 24])
    body.apply_translation((0.0, 0.0, 0.9))
    floor = trimesh.creation.box(extents=(6.0, 6.0, 0.1))
    floor.apply_translation((0.0, 0.0, -0.05))
    n = len(floor.vertices)
    scene = SceneMesh(np.asarray(floor.vertices, float), np.asarray(floor.faces, np.int64), np.zeros(n, np.int32),
                      ["floor"], np.zeros(n, bool), np.zeros(n, np.int32))
    app = sample_appearance(np.random.default_rng(0), scene.label_names, RenderConfig())
    frames = [body.vertices + [0.05 * t, 0.0, 0.0] for t in range(3)]  # a little motion
    with Renderer(CAM, scene, body.faces, np.zeros(len(body.vertices), int), ("torso_front",), app) as r:
        clear = [r.person_mask(v, scene.vertices) for v in frames]
        targets = [np.argwhere(m)[:, ::-1].astype(float) for m in clear]
        plan = plan_occluder(CAM, targets, np.stack(frames), requested, side, np.random.default_rng(3))
        r.set_occluders([plan.box])
        rendered = [r.render(v, scene.vertices) for v in frames]
    achieved = np.array([body_occlusion_fraction(c, f.person_mask) for c, f in zip(clear, rendered)])
    assert abs(achieved.mean() - requested) < 0.1
    np.testing.assert_allclose(achieved, plan.predicted, atol=0.01)  # the ray test is the render
    assert all((f.nonperson_labels == LABEL_PLACED_OCCLUDER).any() for f in rendered)
    # Contact-style target: points measured against the person-free render.
    pts = body.vertices[body.vertices[:, 2] < 0.5]
    cam_pts = world_to_camera_points(pts, CAM.world_to_camera)
    uv = project_points(cam_pts, CAM.K)
    frac = points_occlusion_fraction(uv, cam_pts[:, 2], rendered[0].depth_nonperson,
                                     rendered[0].nonperson_labels == LABEL_PLACED_OCCLUDER)
    assert 0.0 <= frac <= 1.0


def test_occluder_hides_requested_contact_fraction():
    rng = np.random.default_rng(11)
    pts = np.stack([rng.uniform(-0.3, 0.3, 400), rng.uniform(-0.1, 0.1, 400), rng.uniform(0.4, 0.6, 400)], axis=1)
    cam_pts = world_to_camera_points(pts, CAM.world_to_camera)
    uv = project_points(cam_pts, CAM.K)
    plan = plan_occluder(CAM, [uv], pts[None], 0.3, "left", np.random.default_rng(0))
    frame = _render_nonperson_depth([_box_mesh(plan.box)])
    achieved = points_occlusion_fraction(uv, cam_pts[:, 2], frame.depth_nonperson, frame.nonperson_labels > 0)
    assert abs(achieved - 0.3) < 0.1
    assert abs(achieved - plan.predicted[0]) < 0.02


def _box_mesh(box) -> trimesh.Trimesh:
    tm = trimesh.creation.box(extents=box.size)
    tm.apply_transform(box.pose())
    return tm


def test_plan_occluder_rejects_bad_requests():
    pts = np.zeros((1, 10, 3))
    with pytest.raises(ValueError, match="requested"):
        plan_occluder(CAM, [np.zeros((10, 2))], pts, 1.2, "left", np.random.default_rng(0))
    with pytest.raises(ValueError, match="side"):
        plan_occluder(CAM, [np.zeros((10, 2))], pts, 0.3, "top", np.random.default_rng(0))
