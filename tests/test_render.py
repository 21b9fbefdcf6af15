"""synth.render: depth, masks and projection against closed-form oracles."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import trimesh

from mcd.camera import intrinsics_from_fov, project_points, world_to_camera_points
from mcd.io.structures import CameraInfo, SceneMesh
from synth.config import CameraConfig, RenderConfig
from synth.appearance import OccluderBox, sample_appearance
from synth.cameras import body_facing_direction, look_at_world_to_camera, sample_camera
from synth.render import (
    LABEL_PLACED_OCCLUDER,
    LABEL_SCENE_OCCLUDER,
    Renderer,
)

W, H = 320, 240


def _scene(mesh: trimesh.Trimesh, name="floor") -> SceneMesh:
    n = len(mesh.vertices)
    return SceneMesh(vertices=np.asarray(mesh.vertices, float), faces=np.asarray(mesh.faces, np.int64),
                     labels=np.zeros(n, np.int32), label_names=[name], deformable=np.zeros(n, bool),
                     part_ids=np.zeros(n, np.int32))


def _camera(eye=(0.0, -3.0, 1.2), target=(0.0, 0.0, 1.0), fov=60.0, w=W, h=H) -> CameraInfo:
    return CameraInfo(K=intrinsics_from_fov(w, h, fov), dist=np.zeros(5),
                      world_to_camera=look_at_world_to_camera(eye, target), width=w, height=h)


def _renderer(camera, scene, body: trimesh.Trimesh):
    app = sample_appearance(np.random.default_rng(0), scene.label_names, RenderConfig())
    labels = np.zeros(len(body.vertices), np.int64)
    return Renderer(camera, scene, body.faces, labels, ("torso_front",), app)


def _far_plane():
    """A tiny box far below the view (keeps the scene non-empty without covering pixels)."""
    plane = trimesh.creation.box(extents=(0.1, 0.1, 0.01))
    plane.apply_translation((0.0, 0.0, -50.0))
    return plane


FAR = np.asarray(_far_plane().vertices, float)


def test_depth_equals_distance_to_tilted_plane():
    cam = _camera()
    # A large plane through p0 with normal n, tilted relative to the optical axis.
    n = np.array([0.3, -0.9, 0.35])
    n /= np.linalg.norm(n)
    p0 = np.array([0.2, 1.0, 1.0])
    plane = trimesh.creation.box(extents=(20.0, 20.0, 0.001))
    z_axis = np.array([0.0, 0.0, 1.0])
    plane.apply_transform(trimesh.geometry.align_vectors(z_axis, n))
    plane.apply_translation(p0 - 0.0005 * n)  # front face exactly through p0
    tiny_body = trimesh.creation.icosphere(1, 0.01)
    tiny_body.apply_translation((0.0, -10.0, 0.0))  # behind the camera
    with _renderer(cam, _scene(plane), tiny_body) as r:
        frame = r.render(tiny_body.vertices, plane.vertices)
    R, t = cam.world_to_camera[:3, :3], cam.world_to_camera[:3, 3]
    n_c, p_c = R @ n, R @ p0 + t
    K = cam.K
    rng = np.random.default_rng(1)
    us, vs = rng.integers(0, W, 200), rng.integers(0, H, 200)
    rays = np.stack([(us - K[0, 2]) / K[0, 0], (vs - K[1, 2]) / K[1, 1], np.ones(len(us))], axis=1)
    z_true = (n_c @ p_c) / (rays @ n_c)  # ray x = z * (x/z, y/z, 1) meets the plane
    z_rendered = frame.depth[vs, us].astype(np.float64)
    assert frame.depth.dtype == np.float32
    assert np.all(z_rendered > 0)
    assert np.abs(z_rendered - z_true).max() < 1e-3
    assert not frame.person_mask.any()


def _sphere_silhouette_area(center_cam: np.ndarray, radius: float, K: np.ndarray) -> float:
    """Closed-form image area (px^2) of a sphere: the ellipse d^T (c c^T - (|c|^2 - r^2) I) d >= 0."""
    c = center_cam
    M = np.outer(c, c) - (c @ c - radius**2) * np.eye(3)
    A, b, m = M[:2, :2], M[:2, 2], M[2, 2]
    s = m - b @ np.linalg.solve(A, b)
    area_normalized = np.pi * s / np.sqrt(np.linalg.det(-A))
    return float(area_normalized * K[0, 0] * K[1, 1])


@pytest.mark.parametrize("center", [(0.0, 0.0, 1.0), (0.9, 0.5, 1.5), (-0.8, 1.2, 0.6)])
def test_sphere_mask_area_matches_analytic_projection(center):
    cam = _camera(w=640, h=480)
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.3)
    sphere.apply_translation(center)
    with _renderer(cam, _scene(_far_plane()), sphere) as r:
        frame = r.render(sphere.vertices, FAR)
    c_cam = world_to_camera_points(np.asarray(center, float), cam.world_to_camera)
    expected = _sphere_silhouette_area(c_cam, 0.3, cam.K)
    area = frame.person_mask.sum()
    assert expected > 2000
    assert abs(area - expected) / expected < 0.02


def test_tiny_sphere_lands_where_project_points_says():
    cam = _camera(w=640, h=480)
    rng = np.random.default_rng(3)
    points = np.stack([rng.uniform(-0.8, 0.8, 6), rng.uniform(-0.5, 1.0, 6), rng.uniform(0.4, 1.6, 6)], axis=1)
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    with _renderer(cam, _scene(_far_plane()), ball) as r:
        for p in points:
            frame = r.render(ball.vertices + p, FAR)  # moved by the per-frame upload
            vs, us = np.nonzero(frame.person_mask)
            assert len(us) > 10
            uv = project_points(world_to_camera_points(p, cam.world_to_camera), cam.K)
            assert abs(us.mean() - uv[0]) < 0.15 and abs(vs.mean() - uv[1]) < 0.15


def test_vertex_updates_match_a_fresh_renderer():
    cam = _camera()
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.25)
    floor = trimesh.creation.box(extents=(4.0, 4.0, 0.1))
    floor.apply_translation((0.0, 0.0, -0.05))
    scene = _scene(floor)
    moved_floor = scene.vertices + np.array([0.0, 0.0, 0.3]) * (scene.vertices[:, 2:3] > 0)
    with _renderer(cam, scene, ball) as r:
        r.render(ball.vertices + [0.0, 0.0, 1.0], scene.vertices)
        updated = r.render(ball.vertices + [0.3, 0.2, 0.8], moved_floor)
    with _renderer(cam, scene, ball) as r:
        fresh = r.render(ball.vertices + [0.3, 0.2, 0.8], moved_floor)
    np.testing.assert_array_equal(updated.person_mask, fresh.person_mask)
    np.testing.assert_array_equal(updated.depth, fresh.depth)
    np.testing.assert_array_equal(updated.rgb, fresh.rgb)


def test_occluder_is_drawn_in_every_pass():
    cam = _camera()
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    ball.apply_translation((0.0, 0.0, 1.0))
    box = OccluderBox(center=np.array([-0.25, -1.5, 0.75]), size=np.array([0.5, 0.1, 1.5]), yaw=0.0,
                      color=np.array([0.2, 0.2, 0.8]))
    with _renderer(cam, _scene(_far_plane()), ball) as r:
        clear = r.render(ball.vertices, FAR)
        r.set_occluders([box])
        hidden = r.render(ball.vertices, FAR)
        unoccluded = r.person_mask(ball.vertices, FAR, with_occluders=False)
    np.testing.assert_array_equal(unoccluded, clear.person_mask)
    assert hidden.occluder_mask.any() and (hidden.nonperson_labels == LABEL_PLACED_OCCLUDER).any()
    assert 0 < hidden.person_mask.sum() < 0.8 * clear.person_mask.sum()
    assert not (hidden.person_mask & hidden.occluder_mask).any()
    # The occluder's front face at y = -1.55 is seen along the ray to a pixel it covers.
    v, u = np.argwhere(hidden.occluder_mask & clear.person_mask)[0]
    assert hidden.depth_nonperson[v, u] == pytest.approx(hidden.depth[v, u], abs=1e-6)
    assert 1.0 < hidden.depth[v, u] < clear.depth[v, u]


def test_sampled_camera_respects_ranges_and_frames_the_body():
    body = trimesh.creation.capsule(height=1.2, radius=0.25)
    body.apply_translation((0.5, 0.3, 0.85))
    cfg = CameraConfig()
    rng = np.random.default_rng(7)
    for _ in range(10):
        cam = sample_camera(rng, body.vertices, cfg, 640, 480, facing=np.array([0.0, -1.0, 0.0]))
        T = cam.world_to_camera
        eye = -T[:3, :3].T @ T[:3, 3]
        centre = 0.5 * (body.vertices.min(0) + body.vertices.max(0))
        assert cfg.distance[0] - 1e-6 <= np.linalg.norm(eye - centre) <= cfg.distance[1] + 1e-6
        assert cfg.height[0] <= eye[2] <= cfg.height[1]
        fov = np.degrees(2 * np.arctan(0.5 * cam.height / cam.K[1, 1]))
        assert cfg.fov_deg[0] <= fov <= cfg.fov_deg[1]
        azimuth = np.degrees(np.arctan2(eye[1] - centre[1], eye[0] - centre[0]))
        assert abs(((azimuth + 90.0) + 180.0) % 360.0 - 180.0) <= cfg.azimuth_deg[1] + 1e-6
        uv = project_points(world_to_camera_points(centre, T), cam.K)
        np.testing.assert_allclose(uv, [(cam.width - 1) / 2, (cam.height - 1) / 2], atol=1e-6)
        assert np.all(cam.dist == 0)


@pytest.mark.slow
def test_body_facing_direction_of_anny_rest_pose():
    # Anny faces -y at rest (mcd.body.anny_body); its keypoints must say so.
    from mcd.body import load_body_model

    model = load_body_model("anny", resolution="low")
    kp = model(model.default_params(1)).keypoints[0].detach().numpy()
    np.testing.assert_allclose(body_facing_direction(kp), [0.0, -1.0, 0.0], atol=1e-3)


def test_bad_inputs_raise():
    cam = _camera()
    ball = trimesh.creation.icosphere(1, 0.1)
    with pytest.raises(ValueError, match="pinhole"):
        _renderer(CameraInfo(cam.K, np.r_[0.1, 0, 0, 0, 0], cam.world_to_camera, W, H), _scene(_far_plane()), ball)
    with _renderer(cam, _scene(_far_plane()), ball) as r:
        with pytest.raises(ValueError, match="expected shape"):
            r.render(ball.vertices[:-1], FAR)
        with pytest.raises(ValueError, match="NaN"):
            r.render(np.full_like(ball.vertices, np.nan), FAR)
    app = sample_appearance(np.random.default_rng(0), ["floor"], RenderConfig())
    with pytest.raises(ValueError, match="render backend"):
        Renderer(cam, _scene(_far_plane()), ball.faces, np.zeros(len(ball.vertices), int), ("torso_front",), app,
                 backend="vulkan")


@pytest.mark.slow
def test_egl_backend_renders_the_same_depth():
    code = (
        "import numpy as np, trimesh\n"
        "from tests.test_render import _camera, _renderer, _scene, _far_plane\n"
        "import synth.render as sr\n"
        "from synth.appearance import sample_appearance\n"
        "from synth.config import RenderConfig\n"
        "cam = _camera()\n"
        "ball = trimesh.creation.icosphere(3, 0.3); ball.apply_translation((0, 0, 1))\n"
        "app = sample_appearance(np.random.default_rng(0), ['floor'], RenderConfig())\n"
        "r = sr.Renderer(cam, _scene(_far_plane()), ball.faces, np.zeros(len(ball.vertices), int),"
        " ('torso_front',), app, backend='{b}')\n"
        "f = r.render(ball.vertices, _far_plane().vertices)\n"
        "import OpenGL.platform\n"
        "print(type(OpenGL.platform.PLATFORM).__name__, f.depth[120, 160], f.person_mask.sum())\n"
    )
    env = {k: v for k, v in __import__("os").environ.items() if k != "PYOPENGL_PLATFORM"}
    outs = []
    for backend in ("egl", "osmesa"):
        res = subprocess.run([sys.executable, "-c", code.format(b=backend)], capture_output=True, text=True,
                             env=env, timeout=120, cwd=str(__import__("pathlib").Path(__file__).parents[1]))
        assert res.returncode == 0, res.stderr[-2000:]
        outs.append(res.stdout.split()[-3:])
    assert outs[0][0] == "EGLPlatform" and outs[1][0] == "OSMesaPlatform"
    assert float(outs[0][1]) == pytest.approx(float(outs[1][1]), abs=1e-4)
    assert abs(int(outs[0][2]) - int(outs[1][2])) <= 0.01 * int(outs[1][2])


def test_scene_occluder_objects_count_as_occluders():
    cam = _camera()
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    ball.apply_translation((0.0, 0.0, 1.0))
    table = trimesh.creation.box(extents=(1.0, 0.5, 1.0))
    table.apply_translation((0.0, -1.0, 0.5))  # in front of the ball's lower half
    floor = trimesh.creation.box(extents=(4.0, 4.0, 0.1))
    floor.apply_translation((0.0, 0.0, -0.05))
    tm = trimesh.util.concatenate([floor, table])
    n_floor = len(floor.vertices)
    labels = np.r_[np.zeros(n_floor, np.int32), np.ones(len(table.vertices), np.int32)]
    scene = SceneMesh(np.asarray(tm.vertices, float), np.asarray(tm.faces, np.int64), labels, ["floor", "table"],
                      np.zeros(len(labels), bool), labels)
    with _renderer(cam, scene, ball) as r:
        frame = r.render(ball.vertices, scene.vertices)
        clear = r.person_mask(ball.vertices, scene.vertices, with_scene=False)
    assert frame.occluder_mask.any()
    assert (frame.labels == LABEL_SCENE_OCCLUDER).sum() == frame.occluder_mask.sum()
    hidden = clear & ~frame.person_mask
    assert hidden.any() and frame.occluder_mask[hidden].all()  # only the table hides the ball
    assert (frame.labels[~frame.occluder_mask & (frame.depth > 0)] != LABEL_SCENE_OCCLUDER).all()
