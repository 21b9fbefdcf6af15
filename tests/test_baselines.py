"""PROX and POSA baselines (mcd.baselines): the SDF grid, the penetration and contact terms, the fits.

Scenes are closed boxes whose signed distance has a closed form; bodies are the low-resolution
Anny in a seated pose, seen by a camera whose keypoints are the exact projections of the body.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from mcd.baselines import (
    PROX_CONTACT_PARTS,
    BaselineProblem,
    BaselineScene,
    PosaConfig,
    ProxConfig,
    contact_term,
    fit_baseline,
    posa_contact_sets,
    prox_contact_sets,
    run_posa,
    run_prox,
)
from mcd.energy.penetration import sdf_penetration_term
from mcd.energy.temporal import check_frame_gaps, temporal_terms
from mcd.geometry.nearest import ScenePoints
from mcd.body import load_body_model, transform_params
from mcd.camera import project_points
from mcd.contacts import make_contact_estimator
from mcd.geometry import InsideIndex, signed_distance
from mcd.geometry.sdf import exposed_points, grid_bounds_around, sdf_from_scene
from mcd.io import SceneMesh
from mcd.stages.raycast_contacts import world_to_camera_scene

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
SEAT_TOP = 0.45


def box_sdf(points: np.ndarray, centre, extents) -> np.ndarray:
    """Closed-form signed distance of an axis-aligned box."""
    d = np.abs(points - np.asarray(centre)) - 0.5 * np.asarray(extents)
    return np.linalg.norm(np.maximum(d, 0.0), axis=-1) + np.minimum(d.max(-1), 0.0)


def boxes_scene(boxes) -> SceneMesh:
    """SceneMesh of closed boxes [(centre, extents)], one part each (world frame)."""
    verts, faces, parts = [], [], []
    for i, (centre, extents) in enumerate(boxes):
        b = trimesh.creation.box(extents=extents)
        faces.append(b.faces + sum(len(v) for v in verts))
        verts.append(b.vertices + np.asarray(centre))
        parts.append(np.full(len(b.vertices), i, np.int32))
    v = np.concatenate(verts)
    return SceneMesh(vertices=v, faces=np.concatenate(faces).astype(np.int64), labels=np.zeros(len(v), np.int32),
                     label_names=["box"], deformable=np.zeros(len(v), bool), part_ids=np.concatenate(parts))


def look_at(eye, target) -> np.ndarray:
    """(4, 4) world_to_camera of an OpenCV camera at eye looking at target (z-up world)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z])
    T[:3, 3] = -T[:3, :3] @ eye
    return T


@pytest.fixture(scope="module")
def model():
    return load_body_model("anny", "low")


def seated_case(model, gap: float):
    """A seated body whose lowest gluteus point is ``gap`` above a box seat (negative: sunk in).

    Returns (params (1, ...) camera frame, keypoints (1, 25, 3), camera-frame scene, world_to_camera).
    """
    p = model.default_params(1)
    hips, knees = model.pose_index(["upperleg01.L", "upperleg01.R"]), model.pose_index(["lowerleg01.L", "lowerleg01.R"])
    p.pose[:, hips, 0] = -1.5
    p.pose[:, knees, 0] = 1.5
    p.global_orient[:] = torch.tensor([0.0, 0.0, np.pi])  # face +y, toward the camera
    glute = model.part_mask("gluteus")
    with torch.no_grad():
        v = model(p).vertices[0].numpy()
    p.transl[0, 2] += SEAT_TOP + gap - v[glute, 2].min()
    centre = v[glute, :2].mean(0)
    scene = boxes_scene([((centre[0], centre[1], SEAT_TOP / 2), (0.6, 0.5, SEAT_TOP)),
                         ((0.0, 0.0, -0.05), (3.0, 3.0, 0.1))])
    w2c = look_at([0.5, 3.0, 1.2], [centre[0], centre[1], 0.6])
    R, t = torch.tensor(w2c[:3, :3], dtype=torch.float32), torch.tensor(w2c[:3, 3], dtype=torch.float32)
    pc = transform_params(model, p, R, t)
    with torch.no_grad():
        kp3 = model(pc).keypoints
    kp = torch.cat([project_points(kp3, torch.as_tensor(K, dtype=torch.float32)), torch.ones(1, 25, 1)], -1)
    return pc, kp, world_to_camera_scene(scene, w2c), w2c


def exact_sd(scene: SceneMesh, vertices: torch.Tensor) -> np.ndarray:
    return InsideIndex(scene.vertices, scene.faces, part_ids=scene.part_ids).signed_distance(vertices.numpy())


# ----------------------------------------------------------------------------- SDF grid
def test_sdf_grid_matches_signed_distance_within_interpolation_error():
    boxes = [((0.0, 0.0, 0.2), (1.0, 0.6, 0.4)), ((0.3, 0.1, 0.5), (0.4, 0.4, 0.4))]  # overlapping parts
    scene = boxes_scene(boxes)
    h, trunc = 0.02, 0.2
    sdf = sdf_from_scene(scene.vertices, scene.faces, scene.part_ids, voxel_size=h, truncation=trunc)
    q = np.random.default_rng(0).uniform([-0.7, -0.5, -0.2], [0.7, 0.5, 0.9], size=(4000, 3))
    exact = signed_distance(scene.vertices, scene.faces, q, part_ids=scene.part_ids)
    closed_form = np.minimum(box_sdf(q, *boxes[0]), box_sdf(q, *boxes[1]))
    np.testing.assert_allclose(exact, closed_form, atol=1e-5)  # the oracle itself
    interp = sdf.query(torch.as_tensor(q)).numpy()
    band = exact < trunc - np.sqrt(3) * h  # away from the cap
    err = np.abs(interp - exact)[band]
    # Trilinear interpolation of a 1-Lipschitz function errs by at most the cell diagonal; it is exact
    # where the distance is linear over the cell (most cells near a face).
    assert err.max() <= np.sqrt(3) * h
    assert np.quantile(err, 0.9) < 0.1 * h
    assert np.all(interp[~band] >= trunc - 2 * np.sqrt(3) * h)


def test_sdf_query_is_differentiable_with_the_face_normal_as_gradient():
    scene = boxes_scene([((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))])
    sdf = sdf_from_scene(scene.vertices, scene.faces, scene.part_ids, voxel_size=0.05)
    p = torch.tensor([[0.1, -0.2, 0.45], [0.05, 0.1, 0.6]], dtype=torch.float64, requires_grad=True)
    d = sdf.query(p)
    d.sum().backward()
    np.testing.assert_allclose(d.detach().numpy(), [-0.05, 0.1], atol=1e-6)
    np.testing.assert_allclose(p.grad.numpy(), [[0, 0, 1.0], [0, 0, 1.0]], atol=1e-6)


def test_sdf_of_an_open_part_takes_the_sign_of_its_normal():
    square = np.array([[-1.0, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])  # normal +z
    sdf = sdf_from_scene(square, faces, voxel_size=0.05, truncation=0.3)
    d = sdf.query(torch.tensor([[0.1, 0.2, 0.1], [0.1, 0.2, -0.1]], dtype=torch.float64)).numpy()
    np.testing.assert_allclose(d, [0.1, -0.1], atol=1e-6)


def test_exposed_points_drop_a_face_buried_in_another_part():
    # A cushion resting 2 cm deep in its frame: the cushion's underside lies inside the frame.
    scene = boxes_scene([((0.0, 0.0, 0.2), (1.0, 1.0, 0.4)), ((0.0, 0.0, 0.48), (0.8, 0.8, 0.2))])
    points = np.array([[0.0, 0.0, 0.38], [0.0, 0.0, 0.58], [0.45, 0.0, 0.4]])  # underside, top, frame top rim
    normals = np.array([[0, 0, -1.0], [0, 0, 1.0], [0, 0, 1.0]])
    assert exposed_points(scene.vertices, scene.faces, scene.part_ids, points, normals).tolist() == [False, True, True]


def test_sdf_bad_inputs_raise():
    scene = boxes_scene([((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))])
    with pytest.raises(ValueError, match="voxel_size"):
        sdf_from_scene(scene.vertices, scene.faces, voxel_size=0.0)
    with pytest.raises(ValueError, match="bounds"):
        sdf_from_scene(scene.vertices, scene.faces, bounds=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="part_ids"):
        sdf_from_scene(scene.vertices, scene.faces, part_ids=np.zeros(3))


# ----------------------------------------------------------------------------- terms
def test_each_term_contributes_to_the_gradient():
    scene = boxes_scene([((0.0, 0.0, -0.5), (2.0, 2.0, 1.0))])  # top face z = 0, normal +z
    sdf = sdf_from_scene(scene.vertices, scene.faces, scene.part_ids, bounds=[[-0.3, -0.3, -0.1], [0.3, 0.3, 0.1]],
                         voxel_size=0.02)
    # Penetration: only the vertex inside pulls, along +z, by d(mean relu(-d)^2)/dz = -2 d / V.
    v = torch.tensor([[[0.0, 0.0, -0.03], [0.2, 0.0, 0.05]]], dtype=torch.float64, requires_grad=True)
    sdf_penetration_term(v, sdf).sum().backward()
    np.testing.assert_allclose(v.grad[0].numpy(), [[0, 0, -0.03], [0, 0, 0]], atol=1e-6)

    # Contact: rows 0 (close, facing the surface) active; 1 (normal along the scene's), 2 (beyond radius) not.
    pts = torch.tensor([[0.0, 0.0, 0.02], [0.1, 0.0, 0.02], [0.2, 0.0, 0.3]], dtype=torch.float64, requires_grad=True)
    normals = torch.tensor([[0, 0, -1.0], [0, 0, 1.0], [0, 0, -1.0]], dtype=torch.float64)
    targets = ScenePoints(points=pts.detach().numpy() * [1, 1, 0], normals=np.tile([0, 0, 1.0], (3, 1)),
                          distances=pts.detach().numpy()[:, 2])
    ct = contact_term(pts, normals, torch.zeros(3, dtype=torch.long), 1, targets, radius=0.1, angle_deg=45.0,
                      rho=0.05)
    assert ct.active.tolist() == [True, False, False]
    ct.energy.sum().backward()
    assert pts.grad[0, 2] > 0 and torch.all(pts.grad[1:] == 0)  # pulls the active row down, and only it
    r2, rho2 = 0.02**2, 0.05**2
    np.testing.assert_allclose(float(ct.energy.detach()), r2 / (r2 + rho2), rtol=1e-9)

    # Temporal: the change between frames pulls both frames together.
    x = torch.tensor([[0.0, 0, 0], [0.1, 0, 0]], requires_grad=True)
    pose = torch.zeros(2, 4, 3, requires_grad=True)
    terms = temporal_terms(x, x * 0.5, pose + x[:, None] * 2)
    assert terms["temporal_transl"].tolist() == pytest.approx([0.0, 0.01])
    sum(t.sum() for t in terms.values()).backward()
    assert x.grad[0, 0] < 0 < x.grad[1, 0]
    # Over a dropped frame (a gap of 2 periods) the same step is a quarter of the cost: a velocity term.
    x3 = torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [0.3, 0, 0]])
    gapped = temporal_terms(x3, x3 * 0, torch.zeros(3, 4, 3), gaps=check_frame_gaps([1.0, 1.0, 2.0], 3, x3.dtype))
    assert gapped["temporal_transl"].tolist() == pytest.approx([0.0, 0.01, 0.01])
    with pytest.raises(ValueError, match=r"frame_gaps: expected finite positive frame periods"):
        check_frame_gaps([1.0, 0.0, 2.0], 3, x3.dtype)


def test_every_weighted_term_acts_on_the_gradient(model):
    # Two frames, the second shifted, turned and bent, sunk in the seat, a knee past its limit:
    # every term is on.
    pc, kp, scene_cam, _ = seated_case(model, gap=-0.03)
    params = pc.index([0, 0]).detach()
    params.transl[1, 0] += 0.03
    params.global_orient[1, 2] += 0.05
    params.pose[1, model.pose_index(["spine03"])[0], 0] += 0.05
    params.pose[:, model.pose_index(["lowerleg01.L"])[0], 0] = 2.7  # the knee's limit is 2.6 rad
    cfg = ProxConfig()
    with torch.no_grad():
        bounds = grid_bounds_around(model(params).vertices, cfg.sdf_margin_m)
    problem = BaselineProblem(model, kp[[0, 0]], torch.as_tensor(K, dtype=torch.float32), None,
                              BaselineScene.from_scene(scene_cam, bounds, cfg), prox_contact_sets(model, 2), cfg)
    variables = [params.transl.requires_grad_(True), params.global_orient.requires_grad_(True),
                 params.pose.requires_grad_(True)]
    terms = problem.terms(params)
    grads = {}
    for name, value in terms.items():
        grads[name] = torch.autograd.grad(value.sum(), variables, retain_graph=True, allow_unused=True)
    for name in ("reprojection", "prior", "penetration", "contact", "temporal_transl", "temporal_orient",
                 "temporal_pose"):
        assert terms[name].sum() > 0, name
        assert sum(float(g.abs().sum()) for g in grads[name] if g is not None) > 0, name
    for k, g_total in enumerate(grads["total"]):  # the total's gradient is the sum of the terms'
        g_sum = sum(grads[n][k] for n in grads if n != "total" and grads[n][k] is not None)
        torch.testing.assert_close(g_total, g_sum, rtol=1e-4, atol=1e-3)


# ----------------------------------------------------------------------------- fits
@pytest.mark.slow
def test_penetration_term_pushes_a_sunk_body_out(model):
    pc, kp, scene_cam, _ = seated_case(model, gap=-0.03)
    with torch.no_grad():
        before = exact_sd(scene_cam, model(pc).vertices[0]).min()
    res = run_prox(pc, kp, scene_cam, K, None, model, ProxConfig(contact_weight=0.0))
    with torch.no_grad():
        after = exact_sd(scene_cam, model(res.params).vertices[0]).min()
    assert before == pytest.approx(-0.03, abs=2e-3)
    assert after > -0.01  # from 3 cm deep to less than 1 cm
    assert res.max_penetration_m[0] < 0.01
    assert res.losses["penetration"][0] < ProxConfig().penetration_weight * 0.03**2 / model.num_vertices


@pytest.mark.slow
def test_contact_term_pulls_a_hovering_seated_body_down_to_the_seat(model):
    pc, kp, scene_cam, _ = seated_case(model, gap=0.02)
    glute = model.part_mask("gluteus")
    with torch.no_grad():
        before = exact_sd(scene_cam, model(pc).vertices[0])[glute].min()
    res = run_prox(pc, kp, scene_cam, K, None, model)
    with torch.no_grad():
        after = exact_sd(scene_cam, model(res.params).vertices[0])[glute]
    assert before == pytest.approx(0.02, abs=1e-3)
    assert abs(after.min()) < 0.006  # touching the seat, not sunk in
    assert res.active_contacts[0] > 0 and "no_contact" not in res.flags[0]
    # Without the contact term nothing draws the body down: the rigid-scene baseline keeps the gap.
    free = run_prox(pc, kp, scene_cam, K, None, model, ProxConfig(contact_weight=0.0, iterations=30))
    with torch.no_grad():
        assert exact_sd(scene_cam, model(free.params).vertices[0])[glute].min() > 0.015


def test_posa_contacts_follow_the_estimator_and_differ_from_prox(model):
    pc, kp, scene_cam, w2c = seated_case(model, gap=0.0)
    gravity_cam = w2c[:3, :3] @ np.array([0.0, 0.0, -1.0])
    with torch.no_grad():
        probs = make_contact_estimator("default", model).estimate(model(pc), gravity_cam).numpy()
    sets = posa_contact_sets(probs)
    np.testing.assert_array_equal(sets, probs >= 0.5)
    prox_set = prox_contact_sets(model, 1)
    np.testing.assert_array_equal(prox_set[0], model.part_mask(*PROX_CONTACT_PARTS))
    soles = model.part_mask("sole_left", "sole_right")
    hands = model.part_mask("hand_left", "hand_right")
    assert sets[0, model.part_mask("gluteus")].any()  # seated: the estimator marks the buttocks
    # Seated feet: probable for the estimator (seated_feet < 0.5), never in PROX's fixed set.
    assert 0.0 < probs[0, soles].max() < 0.5 and not prox_set[0, soles].any()
    assert prox_set[0, hands].all() and not sets[0, hands].any()  # hands: PROX only
    res = run_posa(pc, kp, probs, scene_cam, K, None, model, PosaConfig(iterations=2))
    np.testing.assert_array_equal(res.contact_sets, sets)
    res_prox = run_prox(pc, kp, scene_cam, K, None, model, ProxConfig(iterations=2))
    np.testing.assert_array_equal(res_prox.contact_sets, prox_set)
    # The estimator's set at a higher threshold is a subset; the fit follows whatever set it gets.
    strict = run_posa(pc, kp, probs, scene_cam, K, None, model, PosaConfig(iterations=2, contact_threshold=0.9))
    assert strict.contact_sets.sum() < res.contact_sets.sum()
    assert not (strict.contact_sets & ~res.contact_sets).any()


def test_posa_on_the_full_body_fits_the_low_resolution_one(model):
    # Contacts estimated on the full mesh reach the low-resolution fit through the nearest rest vertices.
    full = load_body_model("anny", "full")
    pc, kp, scene_cam, w2c = seated_case(model, gap=0.0)
    with torch.no_grad():
        probs = make_contact_estimator("default", full).estimate(full(pc), w2c[:3, :3] @ [0.0, 0.0, -1.0]).numpy()
    res = run_posa(pc, kp, probs, scene_cam, K, None, full, PosaConfig(iterations=0))
    assert res.contact_sets.shape == (1, full.num_vertices)
    assert res.active_contacts[0] > 0  # the buttocks on the seat
    torch.testing.assert_close(res.params.transl, pc.transl)  # no iteration: the Stage-1 start


def test_fit_is_deterministic_and_reports_everything(model):
    pc, kp, scene_cam, _ = seated_case(model, gap=0.01)
    cfg = ProxConfig(iterations=3)
    a = run_prox(pc, kp, scene_cam, K, None, model, cfg)
    b = run_prox(pc, kp, scene_cam, K, None, model, cfg)
    for name in ("shape", "pose", "global_orient", "transl"):
        assert torch.equal(getattr(a.params, name), getattr(b.params, name))
    assert set(a.losses) == {"reprojection", "prior", "penetration", "contact", "temporal_transl",
                             "temporal_orient", "temporal_pose", "total"}
    assert all(v.shape == (1,) and np.isfinite(v).all() for v in a.losses.values())
    assert a.history.shape == (3,) and a.timings.n_frames == 1 and a.timings.scene_build > 0
    assert torch.equal(a.params.shape, pc.shape)  # shape stays at Stage 1's


def test_config_round_trip_and_bad_inputs(model):
    cfg = ProxConfig(contact_parts=("gluteus",), lr_milestones=(0.5,))
    assert ProxConfig.from_dict(cfg.to_dict()) == cfg
    assert PosaConfig.from_dict(PosaConfig(contact_threshold=0.7).to_dict()).contact_threshold == 0.7
    with pytest.raises(ValueError, match="unknown key"):
        ProxConfig.from_dict({"contact_weigth": 1.0})
    with pytest.raises(ValueError, match="penetration_weight"):
        ProxConfig(penetration_weight=-1.0)
    with pytest.raises(ValueError, match="contact_threshold"):
        PosaConfig(contact_threshold=0.0)
    with pytest.raises(ValueError, match="unknown body part"):
        prox_contact_sets(model, 1, ("tail",))
    pc, kp, scene_cam, _ = seated_case(model, gap=0.0)
    with pytest.raises(ValueError, match=r"keypoints: expected shape \(1, 25, 3\)"):
        run_prox(pc, kp[:, :10], scene_cam, K, None, model)
    with pytest.raises(ValueError, match=r"contact_probs: expected finite probabilities"):
        run_posa(pc, kp, np.full((1, model.num_vertices), 2.0), scene_cam, K, None, model)
    with pytest.raises(ValueError, match=r"contact sets: expected a \(1, \d+\) \(T, V\) bool array"):
        fit_baseline(pc, kp, scene_cam, K, None, model, np.zeros((2, model.num_vertices), bool), ProxConfig())
    with pytest.raises(TypeError, match="SceneMesh"):
        run_prox(pc, kp, "scene", K, None, model)
