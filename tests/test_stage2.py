"""Stage 2: raycast contacts (hit selection, mask filter, denoising) and the global pose optimisation.

Oracles: closed-form box geometry (hit depths known exactly), the camera module's projection and
unprojection, and a body placed at a known depth with the Stage-1 body at the depth-ambiguous
alternative (taller and further away, matching the image).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import pytest
import roma
import torch

from mcd.body import BodyModel, BodyParams, load_body_model
from mcd.camera import intrinsics_from_fov, pixels_to_rays, project_points
from mcd.geometry import MeshRaycaster, SurfaceIndex, subdivide
from mcd.io.results import FLAG_FALLBACK_STAGE1
from mcd.io.structures import SceneMesh
from mcd.pipeline import _stage2_output
from mcd.stages.raycast_contacts import (
    FRAME_STATUSES,
    FrameHits,
    RaycastConfig,
    SceneIndex,
    raycast_contacts,
    raycast_frame,
    _select_clusters,
    world_to_camera_scene,
)
from mcd.stages.stage1 import Stage1Result
from mcd.stages.stage2 import run_stage2
from mcd.stages.start_perturbation import perturb_start_params
from mcd.stages.stage2_start import interpolated_offsets, realigned_start, rescaled_start, sequence_depth_ratio, temporal_outliers
from mcd.stages.stage2_config import Stage2Config
from mcd.energy.weights import EnergyWeights
from mcd.config import config_from_dict

# ----------------------------------------------------------------------------- scene helpers


def box_mesh(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Closed axis-aligned box, outward faces: vertices (8, 3), faces (12, 3)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[(lo, hi)[i & 1][0], (lo, hi)[(i >> 1) & 1][1], (lo, hi)[(i >> 2) & 1][2]] for i in range(8)])
    f = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                  [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    return v, f


def merge_meshes(parts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Concatenate (vertices, faces) parts; returns vertices, faces, part id per vertex."""
    vs, fs, ids, offset = [], [], [], 0
    for i, (v, f) in enumerate(parts):
        vs.append(v)
        fs.append(f + offset)
        ids.append(np.full(len(v), i))
        offset += len(v)
    return np.concatenate(vs), np.concatenate(fs), np.concatenate(ids)


def scene_mesh(vertices, faces, part_ids, deformable=None) -> SceneMesh:
    n = len(vertices)
    return SceneMesh(vertices=vertices, faces=faces, labels=np.zeros(n, np.int32), label_names=["rigid"],
                     deformable=np.zeros(n, bool) if deformable is None else deformable,
                     part_ids=part_ids.astype(np.int32))


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) world -> OpenCV camera transform of a camera at eye looking at target."""
    eye, target, up = (np.asarray(a, float) for a in (eye, target, up))
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z])
    T[:3, 3] = -T[:3, :3] @ eye
    return T


def render_person_mask(body_vertices, body_faces, scene: SceneMesh, K, width: int, height: int) -> np.ndarray:
    """(H, W) bool: pixels whose first hit (body and scene together, camera frame) is the body."""
    v = np.concatenate([body_vertices, scene.vertices])
    f = np.concatenate([body_faces, scene.faces + len(body_vertices)])
    u, w = np.meshgrid(np.arange(width), np.arange(height))
    dirs = np.linalg.solve(K, np.stack([u.ravel(), w.ravel(), np.ones(u.size)])).T
    first = MeshRaycaster(v, f).first_hit(np.zeros(3), dirs)
    return (first.hit & (first.face_ids < len(body_faces))).reshape(height, width)


# ----------------------------------------------------------------------------- a seated body


@dataclass
class SeatedScene:
    """A seated Anny body on a box chair (seat, low backrest, floor) seen by a camera 2.5 m away.

    gt: the body (camera frame) whose contacts touch the chair; stage1: the depth-ambiguous
    alternative (neutral, taller shape, further along the camera ray, matching the image);
    keypoints (T, 25, 3), masks (T, H, W), probs (T, V) contacts within 1 cm of the chair.
    """

    model: BodyModel
    gt: BodyParams
    stage1: BodyParams
    scene_cam: SceneMesh
    K: np.ndarray
    keypoints: np.ndarray
    masks: np.ndarray
    probs: np.ndarray


def seated_pose(model: BodyModel, batch: int, height: float) -> BodyParams:
    """Hips flexed -1.45 rad and knees +1.5 rad about x; Anny height phenotype ``height``."""
    p = model.default_params(batch)
    hips = model.pose_index(["upperleg01.L", "upperleg01.R"])
    knees = model.pose_index(["lowerleg01.L", "lowerleg01.R"])
    p.pose[:, hips, 0] = -1.45
    p.pose[:, knees, 0] = 1.5
    p.shape[:, 4] = height
    return p


def seated_scene(model: BodyModel, frames: int = 1, height: float = 0.32, width: int = 320,
                 image_height: int = 240, subdivisions: int = 0, floor_raise: float = 0.0,
                 deformable_floor: bool = False) -> SeatedScene:
    """floor_raise: the floor's top lies this far (m) above the soles (the true feet then sink into it);
    deformable_floor: the floor is marked deformable."""
    p = seated_pose(model, frames, height)
    with torch.no_grad():
        v_world = model(p.index(slice(0, 1))).vertices[0].double().numpy()
    seat = v_world[model.part_mask("gluteus"), 2].min()
    floor = v_world[model.part_mask("sole_left", "sole_right"), 2].min()
    back = v_world[model.part_mask("back"), 1].max()
    front = v_world[model.part_mask("lower_leg_left", "lower_leg_right"), 1].max() + 0.01  # behind the calves
    parts = [box_mesh([-0.3, front, floor], [0.3, back, seat]),
             box_mesh([-0.3, back, seat], [0.3, back + 0.1, 0.3]),
             box_mesh([-1.0, -1.0, floor - 0.05], [1.0, 1.0, floor + floor_raise])]
    v, f, ids = merge_meshes(parts)
    if subdivisions:
        sub = subdivide(v, f, subdivisions)
        ids = np.concatenate([ids, np.zeros(len(sub.vertices) - len(v), int)])
        v, f = sub.vertices, sub.faces
    world_to_camera = look_at([0.4, -2.4, 1.0], [0.0, 0.0, 0.05])
    scene_cam = world_to_camera_scene(scene_mesh(v, f, ids, (ids == 2) & deformable_floor), world_to_camera)
    K = intrinsics_from_fov(width, image_height, 50.0)
    R = torch.as_tensor(world_to_camera[:3, :3])
    t = torch.as_tensor(world_to_camera[:3, 3])
    gt = p.replace(global_orient=roma.rotmat_to_rotvec(R).float().expand(frames, 3).clone(),
                   transl=t.float().expand(frames, 3).clone())
    with torch.no_grad():
        body = model(gt)
    verts = body.vertices.double().numpy()
    faces = model.faces.numpy()
    mask = render_person_mask(verts[0], faces, scene_cam, K, width, image_height)
    probs = (SurfaceIndex(scene_cam.vertices, scene_cam.faces).closest(verts[0]).distances < 0.01).astype(float)
    uv = project_points(body.keypoints.double().numpy(), K)
    keypoints = np.concatenate([uv, np.ones((frames, 25, 1))], axis=-1)

    # Stage 1: the neutral (taller) body along the root's camera ray, at the depth that matches the image.
    neutral = gt.shape.clone()
    neutral[:, 4] = 0.5
    ray = gt.transl[0].double() / gt.transl[0].double().norm()
    offsets = torch.linspace(0.0, 0.6, 121, dtype=torch.float64)
    cands = gt.index([0] * len(offsets)).replace(
        shape=neutral[:1].expand(len(offsets), -1), transl=(gt.transl[0].double() + offsets[:, None] * ray).float())
    with torch.no_grad():
        projected = project_points(model(cands).keypoints.double(), torch.as_tensor(K))
        err = (projected - torch.as_tensor(uv[:1])).norm(dim=-1)
    best = int(err.mean(-1).argmin())
    stage1 = gt.replace(shape=neutral, transl=cands.transl[best].expand(frames, 3).clone())
    return SeatedScene(model, gt, stage1, scene_cam, K, keypoints, np.repeat(mask[None], frames, 0),
                       np.repeat(probs[None], frames, 0))


@pytest.fixture(scope="module")
def low_body() -> BodyModel:
    return load_body_model("anny", "low")


@pytest.fixture(scope="module")
def seated(low_body) -> SeatedScene:
    return seated_scene(low_body)


# ----------------------------------------------------------------------------- raycast selection


def _grid_box(lo, hi, subdivisions: int = 4) -> tuple[np.ndarray, np.ndarray]:
    mesh = subdivide(*box_mesh(lo, hi), subdivisions)
    return mesh.vertices, mesh.faces


def _quad(x0, x1, y0, y1, z) -> tuple[np.ndarray, np.ndarray]:
    """A rectangle at depth z facing the camera (normal -z)."""
    v = np.array([[x0, y0, z], [x1, y0, z], [x0, y1, z], [x1, y1, z]], float)
    return v, np.array([[0, 2, 1], [1, 2, 3]])


@dataclass
class BoxWorld:
    """Camera at the origin looking along +z. 'Body': a thigh box B (z 2.4..2.6) whose back face touches
    a scene wall at z = 2.6, and a shin box A (z 2.0..2.1) in front of B's left half; the scene has a
    panel in the gap between A and B (z = 2.25, left half only). Contacts: B's back-face vertices."""

    body_v: np.ndarray
    body_f: np.ndarray
    probs: np.ndarray
    scene_cam: SceneMesh
    K: np.ndarray
    mask: np.ndarray


def box_world(extra_parts=(), extra_scene=()) -> BoxWorld:
    thigh = _grid_box([-0.3, -0.3, 2.4], [0.3, 0.3, 2.6])
    shin = _grid_box([-0.3, -0.3, 2.0], [0.0, 0.3, 2.1])
    body_v, body_f, part = merge_meshes([thigh, shin, *extra_parts])
    probs = ((part == 0) & np.isclose(body_v[:, 2], 2.6)).astype(float)
    for i in range(len(extra_parts)):
        probs[part == 2 + i] = (body_v[part == 2 + i, 2] == body_v[part == 2 + i, 2].max()).astype(float)
    sv, sf, sid = merge_meshes([_quad(-0.4, 0.4, -0.4, 0.4, 2.6), _quad(-0.35, -0.02, -0.35, 0.35, 2.25),
                                *extra_scene])
    K = np.array([[500.0, 0.0, 159.5], [0.0, 500.0, 119.5], [0.0, 0.0, 1.0]])
    return BoxWorld(body_v, body_f, probs, scene_mesh(sv, sf, sid), K, np.ones((240, 320), bool))


def test_direct_rays_take_front_hit_and_gap_rays_the_hit_behind_the_body():
    w = box_world()
    index = SceneIndex.from_scene(w.scene_cam)
    hits = raycast_frame(w.body_v, w.body_f, w.probs, w.mask, w.K, None, index)
    assert hits.status == "ok"
    x = w.body_v[hits.vertex_ids, 0]
    # Every ray ends on the wall touching the contacts, including those of the left half, whose
    # front-most scene hit is the panel in the body gap (a first-hit rule would give z = 2.25 there).
    np.testing.assert_allclose(hits.points[:, 2], 2.6, atol=1e-5)
    assert hits.through_gap[x < -0.01].all() and not hits.through_gap[x > 0.01].any()
    assert hits.counts["gap_kept"] == int((x < -0.01).sum()) > 20
    np.testing.assert_allclose(hits.points, w.body_v[hits.vertex_ids], atol=1e-5)
    np.testing.assert_allclose(hits.depth_ratio, 1.0, atol=1e-5)
    np.testing.assert_allclose(hits.pixels, project_points(w.body_v[hits.vertex_ids], w.K), atol=1e-9)
    # The scene faces reported are those of the wall (faces 0, 1).
    assert set(hits.face_ids.tolist()) <= {0, 1}


def test_hit_choice_is_invariant_under_the_depth_ambiguity():
    """The Stage-1 body scaled by 1.15 about the camera: same image, same body crossings; the hits
    stay on the wall and the depth ratio is the correction 1 / 1.15."""
    w = box_world()
    index = SceneIndex.from_scene(w.scene_cam)
    hits = raycast_frame(1.15 * w.body_v, w.body_f, w.probs, w.mask, w.K, None, index)
    assert hits.status == "ok" and hits.counts["gap_kept"] > 20
    np.testing.assert_allclose(hits.points[:, 2], 2.6, atol=1e-5)
    np.testing.assert_allclose(hits.depth_ratio, 1 / 1.15, atol=1e-5)


def test_frame_seen_only_through_a_body_gap_uses_the_sequence_depth_ratio():
    """Frame 1 shows only the thigh behind the shin: no direct ray, so alone it is "all_filtered";
    in a sequence it borrows the depth ratio of frame 0 and its gap rays reach the wall."""
    w = box_world()
    index = SceneIndex.from_scene(w.scene_cam)
    left = np.zeros_like(w.mask)
    left[:, :150] = True
    alone = raycast_frame(w.body_v, w.body_f, w.probs, left, w.K, None, index)
    assert alone.status == "all_filtered" and alone.counts["direct"] == 0 and alone.counts["hit"] > 20
    seq = raycast_contacts(np.stack([w.body_v, w.body_v]), w.body_f, np.stack([w.probs, w.probs]),
                           np.stack([w.mask, left]), w.K, None, index)
    assert [h.status for h in seq] == ["ok", "ok"]
    assert seq[1].counts["sequence_ratio"] == 1 and seq[1].through_gap.all()
    np.testing.assert_allclose(seq[1].points[:, 2], 2.6, atol=1e-5)


def test_clusters_asking_for_an_impossible_body_size_are_never_chosen():
    """Mislabelled contacts on the back of a 'chest' box near the camera see a panel behind it
    (depth ratio 2.5, and nearer the camera than the thigh's wall): the front-most-cluster rule takes
    them, unless clusters outside the plausible range of depth ratios are excluded."""
    chest = _grid_box([-0.1, -0.14, 0.5], [0.1, -0.08, 0.6])
    w = box_world(extra_parts=[chest], extra_scene=[_quad(-0.3, 0.3, -0.4, -0.19, 1.5)])
    index = SceneIndex.from_scene(w.scene_cam)
    free = raycast_frame(w.body_v, w.body_f, w.probs, w.mask, w.K, None, index)
    assert free.status == "ok"
    np.testing.assert_allclose(free.points[:, 2], 1.5, atol=1e-5)
    np.testing.assert_allclose(free.depth_ratio, 2.5, rtol=1e-4)
    plausible = raycast_frame(w.body_v, w.body_f, w.probs, w.mask, w.K, None, index, ratio_range=(0.7, 1.4))
    assert plausible.status == "ok" and len(plausible.points) > 20
    np.testing.assert_allclose(plausible.points[:, 2], 2.6, atol=1e-5)
    np.testing.assert_allclose(plausible.depth_ratio, 1.0, atol=1e-5)


def test_rays_through_vertices_are_rays_through_their_undistorted_pixels():
    """The raycast casts along v / |v|; that is the ray through the vertex's distorted pixel."""
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.8, -0.6, 1.5], [0.8, 0.6, 4.0], size=(200, 3))
    K = np.array([[520.0, 0.0, 318.0], [0.0, 515.0, 241.0], [0.0, 0.0, 1.0]])
    dist = np.array([-0.21, 0.05, 1e-3, -8e-4, -0.004])
    rays = pixels_to_rays(project_points(pts, K, dist), K, dist)
    np.testing.assert_allclose(rays, pts / np.linalg.norm(pts, axis=1, keepdims=True), atol=1e-9)


def test_mask_filter_keeps_only_contacts_projecting_inside_the_mask():
    w = box_world()
    mask = np.zeros_like(w.mask)
    mask[:, 165:] = True  # right of the image centre: the thigh's x > 0 half
    hits = raycast_frame(w.body_v, w.body_f, w.probs, mask, w.K, None, SceneIndex.from_scene(w.scene_cam))
    contacts = np.flatnonzero(w.probs >= 0.5)
    uv = np.rint(project_points(w.body_v[contacts], w.K)).astype(int)
    expected = contacts[mask[uv[:, 1], uv[:, 0]]]
    assert hits.counts["in_mask"] == len(expected) and 0 < len(expected) < len(contacts)
    np.testing.assert_array_equal(hits.vertex_ids, expected)
    assert not hits.through_gap.any()


def test_contacts_outside_the_image_are_dropped():
    w = box_world()
    K = w.K.copy()
    K[0, 2] = 0.0  # principal point at the left border: the left half projects off the image
    hits = raycast_frame(w.body_v, w.body_f, w.probs, w.mask, K, None, SceneIndex.from_scene(w.scene_cam))
    assert 0 < hits.counts["in_image"] < hits.counts["contacts"]
    assert (project_points(w.body_v[hits.vertex_ids], K)[:, 0] > -0.5).all()


def test_denoising_drops_an_injected_outlier_cluster():
    """Mislabelled contacts on a part far to the side, whose rays reach a wall 1.4 m behind it:
    a dense cluster at another depth. It is dropped; the true contacts are kept."""
    stray = _grid_box([0.5, -0.1, 2.45], [0.6, 0.0, 2.6], subdivisions=3)
    wall = _quad(0.6, 1.1, -0.3, 0.2, 4.0)
    w = box_world(extra_parts=[stray], extra_scene=[wall])
    index = SceneIndex.from_scene(w.scene_cam)
    hits = raycast_frame(w.body_v, w.body_f, w.probs, w.mask, w.K, None, index)
    n_stray = int(w.probs[len(w.body_v) - len(stray[0]):].sum())
    assert n_stray >= hits.counts["min_points"]  # dense enough to be a DBSCAN cluster on its own
    assert hits.status == "ok" and hits.counts["n_clusters"] >= 2
    np.testing.assert_allclose(hits.points[:, 2], 2.6, atol=1e-5)
    assert (w.body_v[hits.vertex_ids, 0] < 0.45).all()


def test_frame_statuses():
    w = box_world()
    index = SceneIndex.from_scene(w.scene_cam)
    none = np.zeros_like(w.mask)
    assert raycast_frame(w.body_v, w.body_f, w.probs, none, w.K, None, index).status == "no_mask"
    assert raycast_frame(w.body_v, w.body_f, 0 * w.probs, w.mask, w.K, None, index).status == "no_contacts"
    corner = none.copy()
    corner[:5, :5] = True
    assert raycast_frame(w.body_v, w.body_f, w.probs, corner, w.K, None, index).status == "no_visible_contacts"
    empty = SceneIndex.from_scene(scene_mesh(*merge_meshes([_quad(5.0, 6.0, 5.0, 6.0, 3.0)])))
    got = raycast_frame(w.body_v, w.body_f, w.probs, w.mask, w.K, None, empty)
    assert got.status == "no_hits" and got.n_hits == 0 and got.points.shape == (0, 3)
    strict = RaycastConfig(min_points_floor=10_000)
    assert raycast_frame(w.body_v, w.body_f, w.probs, w.mask, w.K, None, index, strict).status == "all_filtered"
    assert set(FRAME_STATUSES) >= {"ok", "no_mask", "no_contacts", "no_visible_contacts", "no_hits", "all_filtered"}


def test_raycast_input_errors_name_the_argument():
    w = box_world()
    index = SceneIndex.from_scene(w.scene_cam)
    with pytest.raises(ValueError, match="contact_probs"):
        raycast_frame(w.body_v, w.body_f, w.probs[:-1], w.mask, w.K, None, index)
    with pytest.raises(ValueError, match="person_mask"):
        raycast_frame(w.body_v, w.body_f, w.probs, w.mask.astype(np.uint8), w.K, None, index)
    with pytest.raises(TypeError, match="scene_index"):
        raycast_frame(w.body_v, w.body_f, w.probs, w.mask, w.K, None, w.scene_cam)
    with pytest.raises(ValueError, match="nearest"):
        SceneIndex(w.scene_cam.vertices, w.scene_cam.faces, nearest="chamfer")


def test_scene_index_nearest_points_surface_and_vertices():
    v, f = _quad(-1.0, 1.0, -1.0, 1.0, 2.0)
    q = np.array([[0.1, 0.2, 1.7], [0.9, -0.95, 2.4]])
    surface = SceneIndex(v, f).nearest(q)
    np.testing.assert_allclose(surface.points, [[0.1, 0.2, 2.0], [0.9, -0.95, 2.0]], atol=1e-6)
    np.testing.assert_allclose(np.abs(surface.normals), [[0.0, 0.0, 1.0]] * 2, atol=1e-6)
    vertices = SceneIndex(v, f, nearest="vertices").nearest(q)
    np.testing.assert_allclose(vertices.points, v[[3, 1]], atol=0)
    assert vertices.normals is None


def test_world_to_camera_scene_matches_the_transform():
    v, f = box_mesh([0, 0, 0], [1, 2, 3])
    T = look_at([3.0, -2.0, 1.5], [0.5, 1.0, 1.5])
    cam = world_to_camera_scene(scene_mesh(v, f, np.zeros(8, int)), T)
    np.testing.assert_allclose(cam.vertices, v @ T[:3, :3].T + T[:3, 3], atol=1e-12)
    assert cam.faces is f


# ----------------------------------------------------------------------------- optimisation


@pytest.mark.slow
def test_stage2_recovers_the_true_depth_of_a_seated_body(seated: SeatedScene):
    s = seated
    start_error = float((s.stage1.transl - s.gt.transl).norm())
    assert 0.25 < start_error < 0.4  # the depth-ambiguous start: ~0.3 m further along the ray
    res = run_stage2(s.stage1, s.keypoints, s.masks, s.probs, s.scene_cam, s.K, None, s.model)
    assert res.flags == ["ok"] and not res.fallback.any()
    assert float((res.params.transl - s.gt.transl).norm()) < 0.03
    assert res.hits[0].n_hits >= 10
    assert all(np.isfinite(v).all() for v in res.losses.values())
    # The shared shape moved toward the shorter true body.
    assert float(res.params.shape[0, 4]) < 0.5
    assert res.history["translation"][-1] < res.history["translation"][0]


@pytest.mark.slow
def test_rigid_penetration_term_lifts_the_feet_out_of_a_rigid_floor_only(low_body):
    def deepest(s: SeatedScene, **overrides) -> float:
        res = run_stage2(s.stage1, s.keypoints, s.masks, s.probs, s.scene_cam, s.K, None, s.model,
                         Stage2Config(**overrides))
        assert res.flags == ["ok"]
        floor = s.scene_cam.faces[(s.scene_cam.part_ids == 2)[s.scene_cam.faces].all(1)]
        oracle = o3d.t.geometry.RaycastingScene()
        oracle.add_triangles(o3d.core.Tensor(s.scene_cam.vertices.astype(np.float32)),
                             o3d.core.Tensor(floor.astype(np.uint32)))
        with torch.no_grad():
            v = s.model(res.params).vertices[0].numpy()
        return float(max(0.0, -oracle.compute_signed_distance(o3d.core.Tensor(v)).numpy().min()))

    # The true soles lie 3 cm inside the floor; Stage 1's body is the depth-ambiguous one above.
    # E_J holds them there (the keypoints are of the sunken pose): the weight sets the balance.
    s = seated_scene(low_body, floor_raise=0.03)
    unconstrained = deepest(s, rigid_pen_weight=0.0)
    assert unconstrained > 0.02
    assert deepest(s) < 0.7 * unconstrained
    assert deepest(s, rigid_pen_weight=3e7) < 0.01
    # A deformable floor may be sunk into: E_rigid leaves it out.
    s = seated_scene(low_body, floor_raise=0.03, deformable_floor=True)
    assert deepest(s) == pytest.approx(unconstrained, abs=1e-3)


@pytest.mark.slow
def test_fallback_frames_are_flagged_and_finite(seated: SeatedScene):
    """Frame 0 is usable; frame 1 has an empty mask, frame 2 no contacts, frame 3 a mask away from the
    body, frame 4 contacts on the head only, whose rays pass over the low backrest and miss the scene."""
    s = seated
    T = 5
    params = s.stage1.index([0] * T)
    masks = np.repeat(s.masks[:1], T, 0)
    probs = np.repeat(s.probs[:1], T, 0)
    masks[1] = False
    probs[2] = 0.0
    masks[3] = False
    masks[3, :4, :4] = True
    probs[4] = s.model.part_mask("head")
    cfg = Stage2Config(transl_iterations=30, full_iterations=10)
    res = run_stage2(params, np.repeat(s.keypoints[:1], T, 0), masks, probs, s.scene_cam, s.K, None, s.model, cfg)
    assert res.flags == ["ok", "no_mask", "no_contacts", "no_visible_contacts", "no_hits"]
    np.testing.assert_array_equal(res.fallback, [False, True, True, True, True])
    reports = res.frame_reports()
    assert [r.flags for r in reports[:2]] == [[], ["stage2_fallback:no_mask"]]
    assert set(reports[0].losses) == {f"stage2_{k}" for k in res.losses}
    for name in ("obs", "un"):
        np.testing.assert_array_equal(res.losses[name][1:], 0.0)
    for field in ("shape", "pose", "global_orient", "transl"):
        assert torch.isfinite(getattr(res.params, field)).all()
    # The shape is one row for the sequence.
    assert torch.equal(res.params.shape, res.params.shape[:1].expand(T, -1))
    again = run_stage2(params, np.repeat(s.keypoints[:1], T, 0), masks, probs, s.scene_cam, s.K, None, s.model, cfg)
    assert torch.equal(again.params.transl, res.params.transl)  # deterministic


def test_all_frames_falling_back_keeps_stage1(seated: SeatedScene):
    """Without one usable frame there is nothing to register: Stage 1 comes back bitwise."""
    s = seated
    cfg = Stage2Config(transl_iterations=5, full_iterations=2)
    res = run_stage2(s.stage1, s.keypoints, np.zeros_like(s.masks), s.probs, s.scene_cam, s.K, None, s.model, cfg)
    assert res.flags == ["no_mask"] and res.fallback.all()
    for name in ("shape", "pose", "global_orient", "transl"):
        assert torch.equal(getattr(res.params, name), getattr(s.stage1, name).to(getattr(res.params, name).dtype))
    assert all(np.isfinite(v).all() for v in res.losses.values())
    assert len(res.history["translation"]) == len(res.history["full"]) == 0
    # The results say so with the format's flag; a sequence with a placed frame does not carry it.
    T = s.stage1.batch_size
    s1 = Stage1Result(params=s.stage1, loss=np.zeros(T), reprojection_px=np.zeros(T), flags=[()] * T)
    assert all(FLAG_FALLBACK_STAGE1 in r.flags for r in _stage2_output(s1, res, s.probs).reports)
    placed = run_stage2(s.stage1, s.keypoints, s.masks, s.probs, s.scene_cam, s.K, None, s.model, cfg)
    assert not any(FLAG_FALLBACK_STAGE1 in r.flags for r in _stage2_output(s1, placed, s.probs).reports)


def test_run_stage2_input_errors(seated: SeatedScene):
    s = seated
    with pytest.raises(ValueError, match="keypoints"):
        run_stage2(s.stage1, s.keypoints[:, :24], s.masks, s.probs, s.scene_cam, s.K, None, s.model)
    with pytest.raises(ValueError, match="contact_probs"):
        run_stage2(s.stage1, s.keypoints, s.masks, s.probs[:, :-1], s.scene_cam, s.K, None, s.model)
    with pytest.raises(ValueError, match="person_masks"):
        run_stage2(s.stage1, s.keypoints, s.masks[0], s.probs, s.scene_cam, s.K, None, s.model)
    with pytest.raises(TypeError, match="scene_cam"):
        run_stage2(s.stage1, s.keypoints, s.masks, s.probs, s.scene_cam.vertices, s.K, None, s.model)
    bad = s.keypoints.copy()
    bad[0, 3, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        run_stage2(s.stage1, bad, s.masks, s.probs, s.scene_cam, s.K, None, s.model)
    with pytest.raises(ValueError, match="EnergyWeights.obs_weight"):
        EnergyWeights(obs_weight=-1.0)
    with pytest.raises(ValueError, match="stage2.energy.obs_weight"):
        config_from_dict(Stage2Config, {"energy": {"obs_weight": -1.0}}, "stage2")


def test_stage2_config_round_trip():
    cfg = Stage2Config(raycast=RaycastConfig(dbscan_eps=0.2), pose_joints=("spine03",), lr_milestones=(0.6,))
    assert Stage2Config.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown key"):
        Stage2Config.from_dict({"obs_wieght": 1.0})


@pytest.mark.parametrize("degrees", [30.0, 60.0])
def test_a_turned_start_is_realigned_onto_the_image(seated: SeatedScene, degrees):
    """The Stage-1 body turned about its root, or moved 0.2 m: the realignment turns it back, or moves
    it back to where its keypoints fit the detections, pose and shape untouched."""
    s = seated
    dt = s.model.dtype
    kp, K = torch.as_tensor(s.keypoints, dtype=dt), torch.as_tensor(s.K, dtype=dt)
    turned = perturb_start_params(s.stage1, degrees, 0.0, np.random.default_rng(7))
    back = realigned_start(s.model, turned, kp, K, None, 30, 100.0, 0.5)
    R = roma.rotvec_to_rotmat(torch.stack([back.global_orient[0], s.stage1.global_orient[0].to(dt)]))
    assert np.degrees(float(roma.rotmat_geodesic_distance(R[0], R[1]))) < 2.0
    assert torch.equal(back.pose, turned.pose) and torch.equal(back.shape, turned.shape)
    moved = perturb_start_params(s.stage1, degrees, 0.2, np.random.default_rng(7))
    back = realigned_start(s.model, moved, kp, K, None, 30, 100.0, 0.5)
    with torch.no_grad():
        gap = s.model(back).joints[0, 0] - s.model(s.stage1).joints[0, 0].to(dt)
    assert float(gap.norm()) < 0.03, gap
    # A start at its best fit (the realigned one) is kept exactly: E_J cannot halve again.
    again = realigned_start(s.model, back, kp, K, None, 30, 100.0, 0.5)
    assert torch.equal(again.transl, back.transl) and torch.equal(again.global_orient, back.global_orient)


def test_temporal_orientation_term_ignores_rotation_vector_wrapping(seated: SeatedScene):
    """Two frames with the same rotation written as w and w (1 - 2 pi / |w|): no orientation change."""
    s = seated
    params = s.stage1.index([0, 0])
    w = params.global_orient[0]
    params.global_orient[1] = w * (1 - 2 * np.pi / w.norm())
    cfg = Stage2Config(realign_iterations=0, transl_iterations=0, full_iterations=0)  # the term as given
    two = (np.repeat(s.keypoints, 2, 0), np.repeat(s.masks, 2, 0), np.repeat(s.probs, 2, 0))
    res = run_stage2(params, *two, s.scene_cam, s.K, None, s.model, cfg)
    assert res.losses["temporal_orient"][1] < 1e-6
    turned = params.replace(global_orient=params.global_orient.clone())
    turned.global_orient[1] = w + torch.tensor([0.0, 0.0, 0.1])
    res = run_stage2(turned, *two, s.scene_cam, s.K, None, s.model, cfg)
    R = roma.rotvec_to_rotmat(torch.stack([w, turned.global_orient[1]]))
    angle = float(roma.rotmat_geodesic_distance(R[0], R[1]))
    expected = cfg.energy.temporal_orient_weight * 2 * (1 - np.cos(angle))
    assert res.losses["temporal_orient"][1] == pytest.approx(expected, rel=1e-3)


@pytest.mark.slow
def test_stage2_on_the_full_body_fits_on_the_low_topology():
    """The pipeline's case: contacts on Anny full (13,718 vertices), the passes evaluated on Anny low,
    each full-resolution contact vertex carried by the low mesh's surface."""
    s = seated_scene(load_body_model("anny", "full"))
    res = run_stage2(s.stage1, s.keypoints, s.masks, s.probs, s.scene_cam, s.K, None, s.model)
    assert res.flags == ["ok"] and res.hits[0].n_hits > 50
    assert float((res.params.transl - s.gt.transl).norm()) < 0.03
    with torch.no_grad():
        final = s.model(res.params).vertices[0, res.hits[0].vertex_ids].double().numpy()
    # The registered contact vertices of the full mesh end on their hits (GM scale 5 cm).
    assert np.median(np.linalg.norm(final - res.hits[0].points, axis=1)) < 0.02


# ----------------------------------------------------------------------------- rescale
def test_clusters_far_from_the_sequence_ratio_are_rejected():
    rng = np.random.default_rng(0)
    near = rng.normal([0.0, 0.0, 2.0], 0.02, (40, 3))
    cfg = RaycastConfig()
    for ratio, seq_ratio, kept in ((1.7, 1.0, 0), (1.15, 1.0, 40), (1.02, 1.0, 40)):
        sel, n = _select_clusters(near, np.full(40, ratio), cfg, 5, seq_ratio)
        assert n == 1 and int(sel.sum()) == kept
    # Without a sequence ratio (a frame on its own) the paper's rule keeps the cluster.
    assert _select_clusters(near, np.full(40, 1.7), cfg, 5, None)[0].all()


def test_sequence_depth_ratio_is_the_median_of_usable_frames():
    def frame(ratios, status="ok", gap=None):
        n = len(ratios)
        return FrameHits(points=np.zeros((n, 3)), face_ids=np.zeros(n, np.int64), vertex_ids=np.arange(n),
                         pixels=np.zeros((n, 2)), depth_ratio=np.asarray(ratios, float),
                         through_gap=np.zeros(n, bool) if gap is None else np.asarray(gap), status=status,
                         counts={})
    hits = [frame([1.1, 1.2, 1.3]), frame([]), frame([1.0, 9.0], gap=[False, True]), frame([1.25, 1.25])]
    hits[1] = frame([], status="no_hits")
    assert sequence_depth_ratio(hits) == pytest.approx(1.2)  # medians 1.2, 1.0, 1.25
    assert sequence_depth_ratio([frame([], status="no_hits")]) is None


def test_rescaled_start_scales_the_bodies_about_the_camera_centre(low_body):
    p = seated_pose(low_body, 3, 0.5)
    p.transl[:] = torch.tensor([[0.1, 0.2, 3.0], [0.0, 0.1, 3.1], [-0.1, 0.2, 2.9]])
    cfg = Stage2Config()
    with torch.no_grad():
        v0 = low_body(p).vertices.double()
    for ratio in (1.0, 1.15, 0.9):
        out = rescaled_start(low_body, p, ratio, cfg)
        with torch.no_grad():
            v1 = low_body(out).vertices.double()
        assert torch.equal(out.pose, p.pose) and torch.equal(out.global_orient, p.global_orient)
        assert (out.shape == out.shape[0]).all()  # one shape for the sequence
        torch.testing.assert_close(v1.mean(1), ratio * v0.mean(1), atol=1e-4, rtol=0)
        # The body itself grows by the ratio: vertices match the scaled ones to a few percent of its size.
        err = (v1 - ratio * v0).norm(dim=-1).mean()
        assert float(err) < 0.015, (ratio, float(err))
    # No phenotype makes the body twice as large: hits asking for it are not contacts.
    assert rescaled_start(low_body, p, 2.0, cfg) is None


def test_temporal_outliers_flag_an_isolated_jump_only():
    transl = np.zeros((8, 3))
    transl[:, 0] = np.linspace(0.0, 0.35, 8)  # a steady 5 cm per frame
    transl[4, 2] = 0.3  # one frame 0.3 m off its neighbours
    usable = np.ones(8, bool)
    np.testing.assert_array_equal(np.flatnonzero(temporal_outliers(transl, usable, 2, 0.15)), [4])
    usable[[3, 5, 6]] = False  # too few usable neighbours left to judge frame 4
    assert not temporal_outliers(transl, usable, 1, 0.15)[4]
    usable[:] = True
    np.testing.assert_array_equal(np.flatnonzero(temporal_outliers(transl, usable, 2, 0.15, 3.0)), [4])


def test_temporal_outliers_keep_a_uniformly_scattered_sequence():
    """Every start up to 10 % off in depth (noisy detections): no frame stands out, none falls back."""
    rng = np.random.default_rng(3)
    transl = np.zeros((10, 3))
    transl[:, 2] = 3.5 * (1.0 + rng.uniform(-0.1, 0.1, 10))
    usable = np.ones(10, bool)
    assert temporal_outliers(transl, usable, 2, 0.15).sum() >= 3  # the absolute bound alone drops them
    assert not temporal_outliers(transl, usable, 2, 0.15, 3.0).any()
    transl[6, 2] += 2.0  # one frame 2 m off still does
    np.testing.assert_array_equal(np.flatnonzero(temporal_outliers(transl, usable, 2, 0.15, 3.0)), [6])


def test_interpolated_offsets_closed_form():
    offset = np.array([[0.0, 0, 0], [9, 9, 9], [1.0, 2, 3], [9, 9, 9], [9, 9, 9], [4.0, 5, 0], [9, 9, 9]])
    known = np.array([False, False, True, False, False, True, False])
    out = interpolated_offsets(offset, known)
    np.testing.assert_allclose(out[[0, 1]], [[1, 2, 3]] * 2)  # held before the first known frame
    np.testing.assert_allclose(out[3], [2, 3, 2])  # a third of the way from frame 2 to frame 5
    np.testing.assert_allclose(out[4], [3, 4, 1])
    np.testing.assert_allclose(out[6], [4, 5, 0])  # held after the last
    np.testing.assert_array_equal(out[known], offset[known])
    np.testing.assert_array_equal(interpolated_offsets(offset, np.zeros(7, bool)), offset)
