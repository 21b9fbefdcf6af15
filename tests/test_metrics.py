"""validation.metrics on cases with known answers."""
import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import procrustes as scipy_procrustes
from scipy.spatial.transform import Rotation

from validation import metrics as m


def _similar_copy(x, rng):
    T = len(x)
    R = Rotation.random(T, random_state=rng.integers(1 << 31)).as_matrix()
    s = rng.uniform(0.5, 2.0, size=T)
    t = rng.normal(size=(T, 3))
    return s[:, None, None] * np.einsum("tij,tpj->tpi", R, x) + t[:, None]


def test_pa_error_zero_for_similar_copy_and_plain_error_closed_form():
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(5, 25, 3))
    pred = _similar_copy(gt, rng)
    assert m.pa_pje(pred, gt).mean_mm < 1e-8
    assert m.pa_v2v(torch.tensor(pred), torch.tensor(gt)).mean_mm < 1e-8
    shifted = gt + [0.003, 0.004, 0.0]  # 5 mm everywhere
    np.testing.assert_allclose(m.pje(shifted, gt).mean_mm, 5.0, rtol=1e-12)
    np.testing.assert_allclose(m.v2v(shifted, gt).per_frame_mm, 5.0, rtol=1e-12)
    assert m.pa_pje(shifted, gt).mean_mm < 1e-8  # a translation is aligned away
    pm = m.pose_metrics(shifted, gt, pred, gt)
    assert pm.pje_mm == pytest.approx(5.0) and pm.pa_v2v_mm < 1e-8


def test_procrustes_disparity_matches_scipy():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(40, 3))
    b = _similar_copy(a[None], rng)[0] + rng.normal(scale=0.05, size=(40, 3))
    _, _, disparity = scipy_procrustes(a, b)

    def standardise(x):  # SciPy's normalisation: centred, unit Frobenius norm
        x = x - x.mean(0)
        return x / np.linalg.norm(x)

    sa, sb = standardise(a), standardise(b)
    err = m.point_error(sb, sa, procrustes=True).per_point_mm / 1000.0  # metres back
    np.testing.assert_allclose((err**2).sum(), disparity, rtol=1e-9)


def test_non_collision_sphere_half_inside_box():
    box = trimesh.creation.box(bounds=[[-1.0, -1.0, -2.0], [1.0, 1.0, 0.0]])
    rng = np.random.default_rng(2)
    body = rng.normal(size=(2, 5000, 3))
    body = 0.3 * body / np.linalg.norm(body, axis=-1, keepdims=True)  # sphere centred on the top face
    r = m.non_collision(body, box.vertices, box.faces)
    assert abs(r.score_pct - 50.0) < 1.0
    np.testing.assert_array_equal(r.inside, body[..., 2] < 0)
    np.testing.assert_allclose(r.penetration_mm[r.inside], -body[..., 2][r.inside] * 1000, atol=0.01)
    assert 290 < r.max_penetration_mm <= 300
    # per-frame deformed scenes: lift the box by 1 m in frame 1 -> everything inside there
    scenes = np.stack([box.vertices, box.vertices + [0, 0, 1.0]])
    r2 = m.non_collision(body, scenes, box.faces)
    assert abs(r2.per_frame_pct[0] - 50.0) < 1.5 and r2.per_frame_pct[1] == 0.0


def test_scene_deformation_error_closed_form():
    rest = np.zeros((10, 3))
    gt = rest.copy()
    gt[:4, 2] = -0.02  # 4 vertices pressed 20 mm
    gt[4, 2] = -0.004  # below the 5 mm region threshold
    pred = rest.copy()
    pred[:4, 2] = -0.015  # recovers 15 of 20 mm
    r = m.scene_deformation_error(pred, gt, rest)
    assert r.n_region == 4 and r.region_mask[0, :4].all()
    assert r.region_mm == pytest.approx(5.0)
    assert r.all_mm == pytest.approx((4 * 5.0 + 4.0) / 10)
    assert r.per_vertex_mm.shape == (1, 10)
    undeformed = m.scene_deformation_error(rest, gt, rest)
    assert undeformed.region_mm == pytest.approx(20.0)
    none = m.scene_deformation_error(rest, rest, rest)
    assert none.region_mm is None and none.n_region == 0 and none.all_mm == 0.0
    with pytest.raises(ValueError, match="rest_scene"):
        m.scene_deformation_error(pred, gt, rest[:5])


def test_contact_precision_recall_closed_form():
    gt = np.array([[1, 1, 1, 0, 0, 0, 0, 1]], dtype=bool)
    pred = np.array([[1, 1, 0, 1, 0, 0, 0, 0]], dtype=bool)
    s = m.contact_precision_recall(pred, gt)
    assert (s.tp, s.fp, s.fn) == (2, 1, 2)
    assert s.precision == pytest.approx(2 / 3) and s.recall == pytest.approx(0.5)
    assert s.f1 == pytest.approx(2 * (2 / 3) * 0.5 / (2 / 3 + 0.5))
    empty = m.contact_precision_recall(np.zeros(4, bool), np.zeros(4, bool))
    assert empty.precision is None and empty.recall is None
    with pytest.raises(TypeError, match="bool"):
        m.contact_precision_recall(pred.astype(int), gt)


def test_shape_errors():
    with pytest.raises(ValueError, match=r"pred_points: expected the ground truth's shape"):
        m.pje(np.zeros((2, 5, 3)), np.zeros((2, 6, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        m.v2v(np.full((1, 3, 3), np.nan), np.zeros((1, 3, 3)))


def test_hit_error_is_the_distance_to_the_frames_ground_truth_contact_surface():
    verts = np.zeros((2, 4, 3))
    verts[:, :, 0] = np.arange(4)
    body_contact = np.array([[True, True, False, False], [False, False, False, False]])
    rest = np.array([[0.0, 0.0, 1.0], [5.0, 0.0, 0.0]])
    scene_contact = np.array([[False, True], [False, False]])  # frame 0 touches the rest vertex at x = 5
    hits = np.array([[0.0, 0.003, 0.0], [1.0, 0.0, 0.004], [3.0, 0.0, 0.0], [5.0, 0.0, 0.002], [0.0, 0.0, 0.0]])
    frames = np.array([0, 0, 0, 0, 1])  # frame 1 has no ground-truth contact: left out
    err = m.hit_error(hits, frames, verts, body_contact, rest, scene_contact)
    np.testing.assert_allclose(err, [3.0, 4.0, 2000.0, 2.0])
    with pytest.raises(ValueError, match=r"hit_frames: expected frame indices in \[0, 2\)"):
        m.hit_error(hits, np.array([0, 0, 0, 0, 5]), verts, body_contact, rest, scene_contact)
