"""mcd.camera against OpenCV, autograd, and the OpenGL convention."""
import cv2
import numpy as np
import pytest
import torch

from mcd import camera as cam

K = np.array([[1050.0, 0.0, 955.3], [0.0, 1040.0, 538.7], [0.0, 0.0, 1.0]])
# Realistic wide-angle lens (Kinect-like): barrel distortion with a little tangential.
DIST = np.array([-0.28, 0.09, 1.2e-3, -8e-4, -0.012])
W, H = 1920, 1080


def _points_in_view(rng, n):
    """Camera-frame points whose projections lie inside the image."""
    uv = rng.uniform([0, 0], [W - 1, H - 1], size=(n, 2))
    xy = (uv - K[:2, 2]) / np.diag(K)[:2]
    z = rng.uniform(0.5, 6.0, size=(n, 1))
    return np.concatenate([xy * z, z], axis=1)


def test_project_points_matches_opencv():
    rng = np.random.default_rng(0)
    p = _points_in_view(rng, 500)
    ref, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), K, DIST)
    ours = cam.project_points(p, K, DIST)
    assert isinstance(ours, np.ndarray) and ours.shape == (500, 2)
    np.testing.assert_allclose(ours, ref[:, 0], atol=1e-6)
    # torch path, batched leading dims
    ours_t = cam.project_points(torch.tensor(p).reshape(5, 100, 3), torch.tensor(K), torch.tensor(DIST))
    np.testing.assert_allclose(ours_t.reshape(-1, 2).numpy(), ref[:, 0], atol=1e-6)


def test_project_world_points_matches_opencv():
    rng = np.random.default_rng(1)
    rvec, tvec = np.array([0.3, -0.2, 0.1]), np.array([0.1, -0.3, 3.0])
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec
    pw = rng.uniform(-1, 1, size=(200, 3))
    ref, _ = cv2.projectPoints(pw, rvec, tvec, K, DIST)
    ours = cam.project_points(cam.world_to_camera_points(pw, T), K, DIST)
    np.testing.assert_allclose(ours, ref[:, 0], atol=1e-6)


def test_undistort_matches_opencv_and_inverts_projection():
    rng = np.random.default_rng(2)
    p = _points_in_view(rng, 500)
    uv = cam.project_points(p, K, DIST)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-10)
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, DIST, criteria=crit)[:, 0]
    ours = cam.undistort_pixels(uv, K, DIST)
    np.testing.assert_allclose(ours, ref, atol=1e-8)
    np.testing.assert_allclose(ours, p[:, :2] / p[:, 2:], atol=1e-8)
    rays = cam.pixels_to_rays(uv, K, DIST)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(rays, p / np.linalg.norm(p, axis=1, keepdims=True), atol=1e-8)


def test_no_distortion_paths():
    rng = np.random.default_rng(3)
    p = _points_in_view(rng, 50)
    uv = cam.project_points(p, K)
    np.testing.assert_allclose(uv, (p[:, :2] / p[:, 2:]) * np.diag(K)[:2] + K[:2, 2], atol=1e-9)
    np.testing.assert_allclose(cam.undistort_pixels(uv, K), p[:, :2] / p[:, 2:], atol=1e-12)


def test_gradcheck_project_and_undistort():
    rng = np.random.default_rng(4)
    p = torch.tensor(_points_in_view(rng, 6), requires_grad=True)
    Kt = torch.tensor(K, requires_grad=True)
    dt = torch.tensor(DIST, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b, c: cam.project_points(a, b, c), (p, Kt, dt))
    uv = torch.tensor(cam.project_points(p.detach().numpy(), K, DIST), requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, c: cam.pixels_to_rays(a, torch.tensor(K), c), (uv, dt))


def test_float32_keeps_dtype():
    p = torch.tensor([[0.1, -0.2, 2.0]], dtype=torch.float32, requires_grad=True)
    uv = cam.project_points(p, K, DIST)
    assert uv.dtype == torch.float32
    uv.sum().backward()
    assert torch.isfinite(p.grad).all()
    assert cam.pixels_to_rays(uv.detach(), K, DIST).dtype == torch.float32


def test_points_behind_camera_stay_finite():
    p = torch.tensor([[0.1, 0.1, 0.0], [0.1, 0.1, -1.0]], requires_grad=True)
    uv = cam.project_points(p, K)
    assert torch.isfinite(uv).all()
    assert (uv.abs() > 1e4).all()  # far outside the image, not mirrored into it


def test_bad_shapes_and_types_raise():
    with pytest.raises(ValueError, match=r"points_cam: expected shape \(\.\.\., 3\), got \(4, 2\)"):
        cam.project_points(np.zeros((4, 2)), K, DIST)
    with pytest.raises(ValueError, match=r"K: expected shape \(3, 3\)"):
        cam.project_points(np.ones((4, 3)), K[:2], DIST)
    with pytest.raises(ValueError, match=r"dist: expected shape \(5,\)"):
        cam.project_points(np.ones((4, 3)), K, DIST[:4])
    with pytest.raises(ValueError, match=r"uv: expected shape"):
        cam.undistort_pixels(np.zeros((3,)), K, DIST)
    with pytest.raises(TypeError, match="expected a torch.Tensor or numpy.ndarray"):
        cam.project_points("abc", K, DIST)
    with pytest.raises(ValueError, match="world_to_camera"):
        cam.world_to_camera_points(np.zeros((2, 3)), np.eye(3))
    with pytest.raises(ValueError, match="did not converge"):
        cam.undistort_pixels(np.array([[-2e5, -2e5]]), K, np.array([0.8, 0.8, 0.0, 0.0, 0.8]))


def test_opengl_pose_convention():
    rng = np.random.default_rng(5)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rng.normal(size=3))[0]
    T[:3, 3] = rng.normal(size=3)
    pose = cam.opencv_to_opengl_camera_pose(T)
    pw = rng.normal(size=(20, 3))
    p_cv = cam.world_to_camera_points(pw, T)
    p_gl = (np.linalg.inv(pose) @ np.c_[pw, np.ones(20)].T).T[:, :3]
    # OpenGL camera: same x, y up (= -y_cv), looks along -z (z_gl = -z_cv)
    np.testing.assert_allclose(p_gl, p_cv * [1, -1, -1], atol=1e-12)
    np.testing.assert_allclose(pose[:3, 3], np.linalg.inv(T)[:3, 3], atol=1e-12)
    with pytest.raises(ValueError, match="rotation"):
        cam.opencv_to_opengl_camera_pose(np.diag([1.0, 1.0, -1.0, 1.0]))


def test_intrinsics_from_fov_and_pyrender_intrinsics():
    Kf = cam.intrinsics_from_fov(640, 480, 60.0)
    # a point on the top image edge of a 60 deg vertical FOV: half-angle 30 deg
    uv = cam.project_points(np.array([0.0, -np.tan(np.radians(30)), 1.0]), Kf)
    np.testing.assert_allclose(uv, [319.5, -0.5], atol=1e-9)  # the top edge of pixel row 0
    Kh = cam.intrinsics_from_fov(640, 480, 60.0, axis="horizontal")
    np.testing.assert_allclose(Kh[0, 0], 320.0 / np.tan(np.radians(30)))
    pr = cam.opencv_to_pyrender_intrinsics(Kf)
    assert (pr.cx, pr.cy) == (320.0, 240.0) and pr.fx == Kf[0, 0]


def test_pyrender_render_matches_opencv_projection():
    """A square rendered through the converted pose and intrinsics covers exactly the
    pixel centres that the OpenCV projection of its edges encloses."""
    import os

    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    pyrender = pytest.importorskip("pyrender")
    import trimesh

    Ks = np.array([[150.0, 0.0, 80.3], [0.0, 150.0, 50.7], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.2, 0.0]))[0]
    T[:3, 3] = [0.05, 0.0, 0.3]
    center_cam = np.array([0.1, -0.05, 2.0])
    half = 0.1
    box = trimesh.creation.box(extents=[2 * half, 2 * half, 0.001])
    box.apply_translation(center_cam)
    box.apply_transform(np.linalg.inv(T))  # the square sits in the world, facing the camera
    scene = pyrender.Scene()
    scene.add(pyrender.Mesh.from_trimesh(box))
    pr = cam.opencv_to_pyrender_intrinsics(Ks)
    scene.add(pyrender.IntrinsicsCamera(pr.fx, pr.fy, pr.cx, pr.cy, znear=0.1, zfar=10.0),
              pose=cam.opencv_to_opengl_camera_pose(T))
    renderer = pyrender.OffscreenRenderer(160, 120)
    try:
        depth = renderer.render(scene, flags=pyrender.RenderFlags.DEPTH_ONLY)
    finally:
        renderer.delete()
    ys, xs = np.nonzero(depth > 0)
    lo = cam.project_points(center_cam - [half, half, 0.0], Ks)
    hi = cam.project_points(center_cam + [half, half, 0.0], Ks)
    assert (xs.min(), xs.max()) == (np.ceil(lo[0]), np.floor(hi[0]))
    assert (ys.min(), ys.max()) == (np.ceil(lo[1]), np.floor(hi[1]))
    np.testing.assert_allclose(depth[ys, xs], 2.0, atol=1e-3)  # pyrender depth = OpenCV z
