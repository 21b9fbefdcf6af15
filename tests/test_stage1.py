"""Stage 1 (mcd.stages.stage1), its priors, losses and config.

Oracles: a synthetic camera view of posed Anny bodies (poses from ``synth.motion``'s
postures, the full-resolution model's keypoints projected with OpenCV), SciPy's
optimiser for the batched L-BFGS, cv2.projectPoints for the reprojection term, mirror
symmetry for the prior.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np
import pytest
import roma
import torch
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from mcd.body import BodyParams, load_body_model
from mcd.stages.config import AnnealStep, Stage1Config
from mcd.body.pose_prior import GROUP_NAMES, MODE_NAMES
from mcd.energy.priors import (
    anatomical_components,
    hyperbend_term,
    joint_limit_term,
    neutral_pull_term,
    shape_prior_term,
)
from mcd.energy.reprojection import reprojection_term
from mcd.energy.robust import geman_mcclure, geman_mcclure_unscaled
from mcd.optim.lbfgs import batched_lbfgs
from mcd.stages.keypoints import check_keypoints_2d
from mcd.stages.stage1 import FLAG_FLIP_TRIED, FLAG_NO_KEYPOINTS, fit_stage1
from synth.posture import Posture, posture_to_pose
from validation.metrics import pa_pje

WIDTH, HEIGHT = 640, 480
_SUPPORT_HEIGHT = {"standing": 0.0, "seated": 0.45, "lying": 0.5}


# ----------------------------------------------------------------------------- synthetic views
@dataclass
class SyntheticView:
    """T frames of posed bodies seen by one camera (all in the camera frame).

    keypoints: (T, 25, 3) detections; K: (3, 3); dist: (5,); params: ground-truth BodyParams;
    main_joints: (T, 20, 3) ground-truth main joints (full-resolution model); postures: T names.
    """

    keypoints: np.ndarray
    K: np.ndarray
    dist: np.ndarray
    params: BodyParams
    main_joints: np.ndarray
    postures: list[str]


def _posture_config(posture: str, rng: np.random.Generator) -> Posture:
    deg = np.radians
    u = rng.uniform
    if posture == "standing":
        return Posture(hip=deg(u(0, 25)), knee=deg(u(0, 30)), shoulder=deg(u(0, 60)),
                          arm_down=deg(u(0, 40)), elbow=deg(u(10, 90)))
    if posture == "seated":
        return Posture(hip=deg(u(80, 92)), knee=deg(u(70, 95)), trunk=deg(u(0, 10)), lean=deg(u(-5, 20)),
                          abduction=deg(u(3, 10)), shoulder=deg(u(15, 40)), arm_down=deg(u(25, 40)),
                          elbow=deg(u(40, 90)))
    if posture == "lying":
        # On a bed with the lower legs over its edge (as synth's lie_down), or stretched out.
        hanging = rng.random() < 0.5
        return Posture(hip=deg(u(0, 10)), knee=deg(u(75, 90) if hanging else u(0, 20)),
                          ankle=None if hanging else deg(u(0, 20)), lean=deg(u(85, 90)), neck=deg(u(5, 15)),
                          shoulder=deg(u(-5, 5)), arm_down=deg(u(25, 35)), elbow=deg(u(5, 20)))
    raise ValueError(posture)


def _look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(3, 3) world -> OpenCV camera rotation of a camera at ``centre`` looking at ``target`` (z up)."""
    z = (target - centre) / np.linalg.norm(target - centre)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def synthetic_view(postures, seed: int = 0, noise_px: float = 0.0, dropout: float = 0.0, shape=None,
                   yaw_deg=None, azimuth_deg=(-75.0, 75.0)) -> SyntheticView:
    """Posed bodies (one per posture) in front of a camera at 2-4 m, 640x480, 50-70 deg FOV.

    Like ``synth``'s cameras: azimuth relative to the body's facing, height 0.8-2 m, looking at
    the body. yaw_deg: body azimuth relative to the camera per frame (overrides azimuth_deg).
    """
    rng = np.random.default_rng(seed)
    full = load_body_model("anny", resolution="full")
    T = len(postures)
    shape = rng.uniform([0.0, 0.65, 0.3, 0.3, 0.3, 0.4], [1.0, 0.9, 0.7, 0.7, 0.6, 0.6]) if shape is None else shape
    f = 0.5 * HEIGHT / np.tan(0.5 * np.radians(rng.uniform(50, 70)))
    K = np.array([[f, 0.0, (WIDTH - 1) / 2], [0.0, f, (HEIGHT - 1) / 2], [0.0, 0.0, 1.0]])
    dist = np.array([0.02, -0.01, 0.0, 0.0, 0.0])
    poses, orients = zip(*(posture_to_pose(_posture_config(p, rng), full) for p in postures))
    params = full.default_params(T)
    params.shape[:] = torch.as_tensor(shape, dtype=params.shape.dtype)
    params.pose[:] = torch.as_tensor(np.stack(poses), dtype=params.pose.dtype)
    go_cam, transl_cam = [], []
    with torch.no_grad():
        rest = full(params.replace(global_orient=torch.as_tensor(np.stack(orients), dtype=params.pose.dtype)))
    for t, posture in enumerate(postures):
        v = rest.vertices[t].double().numpy()
        # Feet on the floor, buttocks on a 45 cm seat, or lying on a 50 cm bed.
        support = full.part_mask("gluteus") if posture == "seated" else np.ones(len(v), dtype=bool)
        root = np.array([0.0, 0.0, _SUPPORT_HEIGHT[posture] - v[support, 2].min()])
        centre = v.mean(0) + root
        if yaw_deg is None:
            azimuth = np.radians(rng.uniform(*azimuth_deg))
        else:
            azimuth = np.radians(yaw_deg[t])
        distance, height = rng.uniform(2.0, 4.0), rng.uniform(0.8, 2.0)
        facing = np.array([0.0, -1.0, 0.0])  # the body's facing direction in its frame
        cam_dir = Rotation.from_rotvec([0.0, 0.0, azimuth]).apply(facing)
        cam = centre + distance * cam_dir
        cam[2] = height
        R_wc = _look_at(cam, centre)
        go_cam.append((Rotation.from_matrix(R_wc) * Rotation.from_rotvec(orients[t])).as_rotvec())
        transl_cam.append(R_wc @ (root - cam))
    params.global_orient[:] = torch.as_tensor(np.stack(go_cam), dtype=params.pose.dtype)
    params.transl[:] = torch.as_tensor(np.stack(transl_cam), dtype=params.pose.dtype)
    with torch.no_grad():
        out = full(params)
    kp3 = out.keypoints.double().numpy()
    uv = cv2.projectPoints(kp3.reshape(-1, 3), np.zeros(3), np.zeros(3), K, dist)[0].reshape(T, -1, 2)
    uv = uv + rng.normal(0.0, noise_px, uv.shape)
    conf = rng.uniform(0.6, 0.95, uv.shape[:2]) if noise_px > 0 else np.full(uv.shape[:2], 0.95)
    conf[rng.random(conf.shape) < dropout] = 0.0
    inside = (uv[..., 0] >= -0.5) & (uv[..., 0] <= WIDTH - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] <= HEIGHT - 0.5)
    conf[~inside] = 0.0
    kp = np.concatenate([np.where(conf[..., None] > 0, uv, 0.0), conf[..., None]], -1)
    return SyntheticView(keypoints=kp, K=K, dist=dist, params=params, main_joints=out.main_joints.double().numpy(),
                         postures=list(postures))


def fitted_main_joints(params: BodyParams) -> np.ndarray:
    with torch.no_grad():
        return load_body_model("anny", resolution="full")(params).main_joints.double().numpy()


@pytest.fixture(scope="module")
def low():
    return load_body_model("anny", resolution="low")


# ----------------------------------------------------------------------------- losses
def test_geman_mcclure_closed_form():
    r2 = torch.tensor([0.0, 1.0, 100.0**2, 1e8])
    np.testing.assert_allclose(geman_mcclure(r2, 100.0).numpy(), [0.0, 1e4 / 10001, 5000.0, 1e4 * 1e8 / (1e8 + 1e4)],
                               rtol=1e-6)
    np.testing.assert_allclose(geman_mcclure_unscaled(r2, 0.05).numpy(),
                               (r2 / (r2 + 0.0025)).numpy(), rtol=1e-6)
    with pytest.raises(ValueError, match="rho"):
        geman_mcclure(r2, 0.0)


def test_reprojection_term_matches_opencv_projection():
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform(-0.5, 0.5, (2, 25, 2)), rng.uniform(2, 4, (2, 25, 1))], -1)
    K = np.array([[500.0, 0, 320], [0, 510.0, 240], [0, 0, 1]])
    dist = np.array([0.05, -0.02, 0.001, -0.001, 0.003])
    uv = cv2.projectPoints(pts.reshape(-1, 3), np.zeros(3), np.zeros(3), K, dist)[0].reshape(2, 25, 2)
    det = uv + rng.normal(0, 30, uv.shape)
    conf = rng.uniform(0, 1, (2, 25))
    kp = np.concatenate([det, conf[..., None]], -1)
    r2 = ((uv - det) ** 2).sum(-1)
    expected = (conf * 100.0**2 * r2 / (r2 + 100.0**2)).sum(-1)
    got = reprojection_term(torch.as_tensor(pts), torch.as_tensor(kp), torch.as_tensor(K), torch.as_tensor(dist))
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-6)
    with pytest.raises(ValueError, match="keypoints"):
        reprojection_term(torch.as_tensor(pts), torch.as_tensor(kp[:, :3]), torch.as_tensor(K), None)


# ----------------------------------------------------------------------------- priors
def _mirror_pose(model, pose: torch.Tensor) -> torch.Tensor:
    """The left/right mirror image of a pose: swap .L/.R joints, keep x, negate y and z."""
    names = model.pose_joint_names
    swap = [names.index(n[:-2] + {".L": ".R", ".R": ".L"}[n[-2:]]) if n[-2:] in (".L", ".R") else i
            for i, n in enumerate(names)]
    return pose[:, swap] * torch.tensor([1.0, -1.0, -1.0], dtype=pose.dtype)


def test_pose_prior_is_zero_at_its_modes(low):
    prior = low.pose_prior()
    P = len(low.pose_joint_names)
    assert float(joint_limit_term(low.default_params(1).pose, prior)) == 0.0
    assert MODE_NAMES[:2] == ("standing", "seated") and GROUP_NAMES[0] == "body"
    standing = prior.mode_pose(MODE_NAMES.index("standing"), P)[None]
    seated = prior.mode_pose(MODE_NAMES.index("seated"), P)[None]
    for mode in [prior.mode_pose(m, P)[None] for m in range(len(MODE_NAMES))]:
        assert float(neutral_pull_term(mode, prior)) == pytest.approx(0.0, abs=1e-10)
        assert float(joint_limit_term(mode, prior)) == 0.0
    assert float(neutral_pull_term(low.default_params(1).pose, prior)) > 0.0  # the A-pose arms are not relaxed
    # Standing arms with one leg seated: each group takes its own nearest mode.
    half = standing.clone()
    left = low.pose_index(["upperleg01.L", "lowerleg01.L"])
    half[0, left] = seated[0, left]
    assert float(neutral_pull_term(half, prior)) == pytest.approx(0.0, abs=1e-10)


def test_pose_prior_is_mirror_symmetric_and_limits_hyperextension(low):
    prior = low.pose_prior()
    rng = torch.Generator().manual_seed(0)
    pose = torch.zeros(8, len(low.pose_joint_names), 3)
    pose[:, prior.pose_index] = 0.8 * torch.randn(8, len(prior.pose_index), 3, generator=rng)
    mirrored = _mirror_pose(low, pose)
    for term in (joint_limit_term, neutral_pull_term, hyperbend_term):
        np.testing.assert_allclose(term(mirrored, prior).numpy(), term(pose, prior).numpy(), rtol=2e-4, atol=1e-6)
    knee = low.pose_index(["lowerleg01.L"])[0]
    bent, hyper = low.default_params(1).pose, low.default_params(1).pose
    bent[0, knee, 0], hyper[0, knee, 0] = 1.0, -0.5  # +x flexes the knee (shin backwards)
    assert float(hyperbend_term(hyper, prior)) > float(hyperbend_term(low.default_params(1).pose, prior)) > float(
        hyperbend_term(bent, prior))
    assert float(joint_limit_term(hyper, prior)) > 0.0 and float(joint_limit_term(bent, prior)) == 0.0
    # The elbow's flexion axis is square to both arm segments: turning 0.8 rad about it bends
    # the elbow by exactly 0.8 rad more.
    elbow = low.pose_index(["lowerarm01.L"])[0]
    row = list(prior.joint_names).index("lowerarm01.L")
    flex = low.default_params(1)
    flex.pose[0, elbow] = prior.frames[row, 0] * 0.8

    def bend(params):
        with torch.no_grad():
            j = dict(zip(low.joint_names, low(params).joints[0].double()))
        upper, fore = j["lowerarm01.L"] - j["upperarm01.L"], j["wrist.L"] - j["lowerarm01.L"]
        return float(torch.arccos(upper @ fore / upper.norm() / fore.norm()))

    assert bend(flex) - bend(low.default_params(1)) == pytest.approx(0.8, abs=2e-3)
    assert float(anatomical_components(flex.pose, prior)[0, row, 0]) == pytest.approx(0.8, abs=1e-5)


def test_shape_prior():
    s = torch.tensor([[0.5, 0.5], [1.0, 0.0]])
    np.testing.assert_allclose(shape_prior_term(s, torch.tensor([0.5, 0.5])).numpy(), [0.0, 0.5])
    with pytest.raises(ValueError, match="shape"):
        shape_prior_term(s, torch.tensor([0.5]))


# ----------------------------------------------------------------------------- optimiser
def test_batched_lbfgs_matches_scipy_per_row():
    """Independent Rosenbrock problems per row: each row reaches SciPy's minimiser."""
    rng = np.random.default_rng(1)
    a = torch.as_tensor(rng.uniform(0.5, 1.5, 6))
    b = torch.as_tensor(rng.uniform(5, 50, 6))

    def energy(x, rows):
        return (a[rows] - x[:, 0]) ** 2 + b[rows] * (x[:, 1] - x[:, 0] ** 2) ** 2

    x0 = torch.as_tensor(rng.uniform(-1.5, 1.5, (6, 2)))
    fit = batched_lbfgs(energy, x0, iterations=200, history=10)
    x, f = fit.x, fit.energy
    for i in range(6):
        ref = minimize(lambda z: (a[i].item() - z[0]) ** 2 + b[i].item() * (z[1] - z[0] ** 2) ** 2, x0[i].numpy(),
                       method="L-BFGS-B", tol=1e-14)
        np.testing.assert_allclose(x[i].numpy(), ref.x, atol=1e-4)
        assert float(f[i]) < 1e-8


def test_low_and_full_keypoints_agree(low):
    """The fit evaluates the low-resolution Anny; its BODY_25 keypoints follow the full model's."""
    full = load_body_model("anny", resolution="full")
    view = synthetic_view(["standing", "seated", "lying", "seated"], seed=3)
    with torch.no_grad():
        d = (low(view.params).keypoints - full(view.params).keypoints).norm(dim=-1)
    assert float(d.mean()) < 0.005 and float(d.max()) < 0.015


# ----------------------------------------------------------------------------- config and inputs
def test_config_round_trip_and_validation():
    cfg = Stage1Config(shape_mode="per_frame", fit_joints=("upperleg01.L",),
                       anneal=(AnnealStep(10.0, 1.0, 1.0, 5),))
    assert Stage1Config.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown key"):
        Stage1Config.from_dict({"rho": 1.0})
    with pytest.raises(ValueError, match="shape_mode"):
        Stage1Config(shape_mode="sometimes")
    with pytest.raises(ValueError, match="iterations"):
        AnnealStep(1.0, 1.0, 1.0, 0)


def test_bad_keypoints_raise_naming_frame_and_keypoint(low):
    view = synthetic_view(["standing", "standing"], seed=0)
    kp = view.keypoints.copy()
    kp[1, 7, 0] = np.nan
    with pytest.raises(ValueError, match=r"frame 1, keypoint 7 \(left_wrist\)"):
        fit_stage1(kp, view.K, view.dist, (WIDTH, HEIGHT), low)
    kp = view.keypoints.copy()
    kp[0, 4, :2] = (WIDTH + 5.0, 10.0)
    with pytest.raises(ValueError, match=r"frame 0, keypoint 4 \(right_wrist\).*outside the 640x480 image"):
        fit_stage1(kp, view.K, view.dist, (WIDTH, HEIGHT), low)
    kp[0, 4, 2] = 0.0  # a missing keypoint may carry any finite coordinates
    check_keypoints_2d(kp, (WIDTH, HEIGHT))
    with pytest.raises(ValueError, match=r"shape \(T, 25, 3\)"):
        check_keypoints_2d(kp[:, :18], (WIDTH, HEIGHT))
    kp[0, 3, 2] = 1.5
    with pytest.raises(ValueError, match="confidence"):
        check_keypoints_2d(kp, (WIDTH, HEIGHT))


# ----------------------------------------------------------------------------- fits
FAST = Stage1Config(anneal=tuple(dataclasses.replace(s, iterations=max(5, s.iterations // 2))
                                 for s in Stage1Config().anneal))
# synthetic_view's frames are independent images (other postures, other cameras), not a motion: their
# second differences read as noise, and a temporal term would tie unrelated bodies together.
IMAGES = dataclasses.replace(FAST, temporal_factor=0.0)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 4])
def test_noise_free_fit_with_known_shape_recovers_pose_and_translation(low, seed):
    view = synthetic_view(["standing", "seated", "seated", "lying", "standing", "seated"], seed=seed)
    # The optimiser's exact recovery, without the robustness priors: these independent postures are
    # not a motion (their second differences in time read 29 px of "noise" on seed 4), and on exact
    # detections the depth anchor holds the depth where the strong-prior step left it (up to 10 cm
    # off at 2-4 m here; test_depth_anchor_* cover it).
    cfg = dataclasses.replace(Stage1Config(), optimize_shape=False, noise_reference_px=None, depth_anchor_weight=0.0)
    res = fit_stage1(view.keypoints, view.K, view.dist, (WIDTH, HEIGHT), low, cfg, shape=view.params.shape[0])
    err = pa_pje(fitted_main_joints(res.params), view.main_joints)
    assert err.mean_mm < 20.0, err.per_frame_mm
    transl_err = (res.params.transl - view.params.transl).norm(dim=-1)  # camera at 2-4 m
    assert float(transl_err.max()) < 0.08 and float(transl_err.mean()) < 0.04, transl_err
    torch.testing.assert_close(res.params.shape, view.params.shape.to(res.params.shape.dtype))
    assert np.all(res.reprojection_px < 2.0), res.reprojection_px


@pytest.mark.slow
def test_flip_check_picks_the_right_orientation(low):
    """Bodies seen from the side (shoulders aligned in the image), facing either way."""
    view = synthetic_view(["standing", "standing", "seated", "seated"], seed=5, yaw_deg=[90, -90, 90, -90])
    res = fit_stage1(view.keypoints, view.K, view.dist, (WIDTH, HEIGHT), low, IMAGES)
    assert all(FLAG_FLIP_TRIED in f for f in res.flags)
    angle = roma.rotvec_geodesic_distance(res.params.global_orient, view.params.global_orient.to(torch.float32))
    assert float(angle.max()) < np.radians(30), np.degrees(angle.numpy())
    assert pa_pje(fitted_main_joints(res.params), view.main_joints).mean_mm < 40.0


@pytest.mark.slow
def test_frames_without_keypoints_are_flagged_and_filled(low):
    view = synthetic_view(["standing"] * 5, seed=2)
    kp = view.keypoints.copy()
    kp[[0, 2], :, 2] = 0.0  # frame 0 (sequence start) and 2 (between two fitted frames)
    res = fit_stage1(kp, view.K, view.dist, (WIDTH, HEIGHT), low, FAST)
    for t in range(5):
        assert (FLAG_NO_KEYPOINTS in res.flags[t]) == (t in (0, 2))
    for name in ("shape", "pose", "global_orient", "transl"):
        assert torch.isfinite(getattr(res.params, name)).all()
    assert np.isfinite(res.loss).all() and res.loss[0] == 0.0
    torch.testing.assert_close(res.params.transl[0], res.params.transl[1])
    torch.testing.assert_close(res.params.transl[2], 0.5 * (res.params.transl[1] + res.params.transl[3]))
    # Nothing usable at all: every frame flagged, finite bodies in front of the camera.
    none = fit_stage1(np.zeros((3, 25, 3)), view.K, view.dist, (WIDTH, HEIGHT), low, FAST)
    assert all(FLAG_NO_KEYPOINTS in f for f in none.flags)
    assert torch.isfinite(none.params.transl).all() and float(none.params.transl[0, 2]) > 0


@pytest.mark.slow
def test_noisy_fit_accuracy(low):
    """sigma = 2 px detections with dropouts, unknown shape (the benchmark runs the full set)."""
    view = synthetic_view(["seated", "standing", "lying", "seated", "lying", "seated"], seed=21, noise_px=2.0,
                          dropout=0.05)
    res = fit_stage1(view.keypoints, view.K, view.dist, (WIDTH, HEIGHT), low, Stage1Config(temporal_factor=0.0))
    assert pa_pje(fitted_main_joints(res.params), view.main_joints).mean_mm < 60.0
    assert np.all(res.reprojection_px < 5.0)


def test_detection_noise_estimate_recovers_iid_noise_on_a_smooth_motion():
    from mcd.stages.keypoints import detection_noise_px

    rng = np.random.default_rng(4)
    t = np.arange(40)[:, None, None]
    clean = np.concatenate([200 + 30 * np.sin(0.05 * t + np.arange(25)[None, :, None] * [1.0, 0.5]),
                            np.ones((40, 25, 1))], -1)  # (T, K, 3), a slow motion
    usable = np.ones((40, 25), bool)
    assert detection_noise_px(clean, usable) < 0.1
    for sigma in (2.0, 10.0):
        noisy = clean.copy()
        noisy[..., :2] += sigma * rng.standard_normal((40, 25, 2))
        assert detection_noise_px(noisy, usable) == pytest.approx(sigma, rel=0.08)
    assert detection_noise_px(clean[:2], usable[:2]) is None  # no three consecutive frames


def test_noise_scaled_config_closed_form():
    from mcd.stages.stage1 import noise_scaled_config

    cfg = Stage1Config(noise_reference_px=4.0, max_prior_scale=16.0)
    assert noise_scaled_config(cfg, 3.0) == (cfg, 1.0) and noise_scaled_config(cfg, None) == (cfg, 1.0)
    scaled, scale = noise_scaled_config(cfg, 8.0)
    assert scale == 4.0
    for a, b in zip(cfg.anneal, scaled.anneal):
        assert (b.pose_prior_weight, b.hyperbend_weight) == (4 * a.pose_prior_weight, 4 * a.hyperbend_weight)
        assert (b.shape_prior_weight, b.iterations) == (a.shape_prior_weight, a.iterations)
    assert noise_scaled_config(cfg, 40.0)[1] == 16.0  # capped
    off = Stage1Config(noise_reference_px=None)
    assert noise_scaled_config(off, 40.0) == (off, 1.0)


def test_depth_anchor_term_closed_form(low):
    from mcd.stages.pose_steps import CandidateEnergy

    view = synthetic_view(["seated", "standing"], seed=23)
    cfg = Stage1Config(depth_anchor_weight=250.0)
    prior = low.pose_prior().to(low.dtype)
    free = torch.as_tensor(low.pose_index(list(prior.joint_names)), dtype=torch.long)
    kp = torch.as_tensor(view.keypoints, dtype=low.dtype)
    R0 = torch.eye(3, dtype=low.dtype).expand(2, 3, 3)
    problem = CandidateEnergy(low, prior, free, kp, torch.as_tensor(view.K, dtype=low.dtype),
                              torch.as_tensor(view.dist, dtype=low.dtype), R0, cfg, per_frame_shape=True)
    x = problem.pack(torch.zeros(2, 3), torch.tensor([[0.1, 0.0, 1.0], [0.0, 0.2, 1.2]]),
                     torch.zeros(2, len(free), 3), low.default_shape().expand(2, -1)).to(low.dtype)
    rows, step = torch.arange(2), cfg.anneal[-1]
    free_energy = problem.energy(x, rows, step)
    problem.depth_anchor = torch.tensor([0.9, 1.5], dtype=low.dtype)
    torch.testing.assert_close(problem.energy(x, rows, step) - free_energy,
                               250.0 * torch.tensor([0.1, -0.3], dtype=low.dtype).square())
    torch.testing.assert_close(problem.subset(torch.tensor([1])).depth_anchor, problem.depth_anchor[1:])


@pytest.mark.slow
def test_depth_anchor_keeps_noisy_bodies_from_drifting_toward_the_camera(low):
    """At 15 px detection noise the weak-prior steps pull an unanchored body nearer the camera."""
    view = synthetic_view(["seated", "standing", "seated", "lying", "seated", "standing"], seed=31, noise_px=15.0)
    depth_err = {}
    for w in (0.0, 1.0e4):
        res = fit_stage1(view.keypoints, view.K, view.dist, (WIDTH, HEIGHT), low,
                         dataclasses.replace(IMAGES, depth_anchor_weight=w))
        depth_err[w] = float((res.params.transl[:, 2] / view.params.transl[:, 2] - 1.0).abs().mean())
    # measured: 0.27 unanchored, 0.22 anchored
    assert depth_err[1.0e4] < depth_err[0.0] - 0.03, depth_err


def test_smoothing_strength_closed_form():
    from mcd.stages.keypoints import smoothing_strength

    assert smoothing_strength(None, 4.0) == 0.0 and smoothing_strength(3.0, 4.0) == 0.0
    assert smoothing_strength(8.0, 4.0) == pytest.approx((64.0 - 16.0) / (6.0 * 16.0))


def _noisy_motion(seed: int, T: int, noise_px: float):
    """One seated body drifting 3 cm per frame sideways (a smooth motion), its detections at noise_px."""
    view = synthetic_view(["seated"], seed=seed)
    full = load_body_model("anny", resolution="full")
    params = view.params.index(torch.zeros(T, dtype=torch.long))
    params.transl[:, 0] += 0.03 * torch.arange(T, dtype=params.transl.dtype)
    with torch.no_grad():
        out = full(params)
    kp3 = out.keypoints.double().numpy()
    uv = cv2.projectPoints(kp3.reshape(-1, 3), np.zeros(3), np.zeros(3), view.K, view.dist)[0].reshape(T, -1, 2)
    uv = uv + np.random.default_rng(seed).normal(0.0, noise_px, uv.shape)
    inside = (uv[..., 0] >= -0.5) & (uv[..., 0] <= WIDTH - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] <= HEIGHT - 0.5)
    kp = np.concatenate([np.where(inside[..., None], uv, 0.0), np.where(inside, 0.9, 0.0)[..., None]], -1)
    return view, params, kp, out.main_joints.double().numpy()


def test_temporal_pass_steadies_the_frames_of_a_noisy_motion(low):
    """At 12 px the per-frame fits of a steady seated body bend from frame to frame; the last pose
    step run on all frames with the temporal term (only for detections noisier than the reference)
    holds them to the motion."""
    view, truth, kp, joints = _noisy_motion(seed=24, T=8, noise_px=12.0)
    fits = {f: fit_stage1(kp, view.K, view.dist, (WIDTH, HEIGHT), low, dataclasses.replace(FAST, temporal_factor=f))
            for f in (0.0, 3.0)}
    assert fits[3.0].timings["temporal"] > 0.0 and fits[0.0].timings["temporal"] < 1e-3

    def jitter_mm(params):
        """Mean length of the second differences in time of the root-centred joints."""
        J = fitted_main_joints(params)
        c = J - J.mean(1, keepdims=True)
        return 1000.0 * np.linalg.norm(c[2:] - 2.0 * c[1:-1] + c[:-2], axis=-1).mean()

    # measured: jitter 220 -> 74 mm, PA-PJE 71.5 -> 52.0 mm (the truth's jitter is 0)
    assert jitter_mm(fits[3.0].params) < 0.5 * jitter_mm(fits[0.0].params)
    assert pa_pje(fitted_main_joints(fits[3.0].params), joints).mean_mm < pa_pje(
        fitted_main_joints(fits[0.0].params), joints).mean_mm - 5.0
    # Clean detections of the same motion read below the reference: every step per frame, the same fit.
    _, _, clean, _ = _noisy_motion(seed=24, T=8, noise_px=0.0)
    a, b = (fit_stage1(clean, view.K, view.dist, (WIDTH, HEIGHT), low, dataclasses.replace(FAST, temporal_factor=f))
            for f in (0.0, 3.0))
    torch.testing.assert_close(a.params.pose, b.params.pose, rtol=0, atol=0)


def test_consecutive_triples_skip_gaps():
    from mcd.stages.pose_steps import consecutive_triples

    np.testing.assert_array_equal(consecutive_triples(np.array([0, 1, 2, 4, 5, 6, 7])), [0, 3, 4])
    assert len(consecutive_triples(np.array([0, 2, 4]))) == 0 and len(consecutive_triples(np.array([3]))) == 0


def test_a_failed_joint_step_falls_back_to_the_last_step_per_frame(low, monkeypatch):
    """Fault injection: the joint L-BFGS returns non-finite values; every frame still ends with its
    last step, fitted per frame, and nothing non-finite comes out."""
    import mcd.stages.pose_steps as pose_steps

    real = pose_steps.shared_lbfgs

    def broken(variable, energy, iterations, history):
        if variable.ndim == 2 and variable.shape[0] > 1:  # the joint step's (n, D) rows, not a (1, S) shape
            with torch.no_grad():
                variable.fill_(float("nan"))
            return
        real(variable, energy, iterations, history)

    view, truth, kp, joints = _noisy_motion(seed=26, T=6, noise_px=12.0)
    ok = fit_stage1(kp, view.K, view.dist, (WIDTH, HEIGHT), low, FAST)
    monkeypatch.setattr(pose_steps, "shared_lbfgs", broken)
    res = fit_stage1(kp, view.K, view.dist, (WIDTH, HEIGHT), low, FAST)
    assert all(torch.isfinite(getattr(res.params, k)).all() for k in ("pose", "transl", "global_orient"))
    assert not any("diverged" in f for f in res.flags)
    # per frame the last step fits the detections at least as closely as the temporally tied one
    assert res.reprojection_px.mean() <= ok.reprojection_px.mean() + 0.5


def test_fit_is_deterministic_and_fits_per_frame_shapes(low):
    view = synthetic_view(["seated", "standing"], seed=22, noise_px=2.0)
    tiny = Stage1Config(camera_iterations=5, anneal=(AnnealStep(100.0, 10.0, 3.0, 5),), shape_mode="per_frame")
    a = fit_stage1(view.keypoints, view.K, view.dist, (WIDTH, HEIGHT), low, tiny)
    b = fit_stage1(view.keypoints, view.K, view.dist, (WIDTH, HEIGHT), low, tiny)
    for name in ("shape", "pose", "global_orient", "transl"):
        torch.testing.assert_close(getattr(a.params, name), getattr(b.params, name), rtol=0, atol=0)
    assert a.params.shape.shape == (2, 6) and not torch.equal(a.params.shape[0], a.params.shape[1])
    assert set(a.timings) >= {"init", "rigid", "pose", "total", "per_frame"}


def test_smplx_prior_and_fit(tmp_path):
    """The same anatomy on SMPL-X's joints (a synthetic SMPL-X-format model, no licensed data)."""
    from tests.smplx_fixture import write_fake_smplx

    model = load_body_model("smplx", model_path=write_fake_smplx(tmp_path))
    prior = model.pose_prior()
    P = len(model.pose_joint_names)
    for m in range(len(MODE_NAMES)):
        mode = prior.mode_pose(m, P)[None]
        assert float(joint_limit_term(mode, prior)) == 0.0
        assert float(neutral_pull_term(mode, prior)) == pytest.approx(0.0, abs=1e-9)
    truth = model.default_params(2)
    truth.pose[:] = prior.mode_pose(MODE_NAMES.index("standing"), P)
    truth.global_orient[:] = torch.tensor([np.pi, 0.0, 0.0])  # y up -> the camera's y down
    truth.transl[:] = torch.tensor([[0.1, 0.2, 3.0], [-0.2, 0.0, 3.5]])
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    with torch.no_grad():
        kp3 = model(truth).keypoints.double().numpy()
    uv = cv2.projectPoints(kp3.reshape(-1, 3), np.zeros(3), np.zeros(3), K, None)[0].reshape(2, -1, 2)
    kp = np.concatenate([uv, np.full((2, 25, 1), 0.9)], -1)
    res = fit_stage1(kp, K, None, (WIDTH, HEIGHT), model, dataclasses.replace(FAST, optimize_shape=False))
    assert np.all(res.reprojection_px < 1.0)
    torch.testing.assert_close(res.params.transl, truth.transl, atol=0.05, rtol=0)
