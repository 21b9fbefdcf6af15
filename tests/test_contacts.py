"""Body-centric contact estimators (mcd.contacts).

Oracles: bodies posed with ``synth.motion``'s body configurations resting on planes (floor,
a 45 cm seat, a 50 cm bed), whose ground-truth contacts are the vertices within 1 cm of a
plane; rigid motions of the whole scene (the estimate must not change); binomial bounds for
the noisy oracle's flip rate; mesh k-rings for its dilation and erosion.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from mcd.body import load_body_model
from mcd.contacts import (
    CONTACT_THRESHOLD,
    GeometricContactEstimator,
    NoisyOracleConfig,
    NoisyOracleContactEstimator,
    OracleContactEstimator,
    contact_labels,
    grow_contacts,
    make_contact_estimator,
    shrink_contacts,
    spatial_mean,
    spatial_support,
    temporal_mean,
)
from mcd.pipeline import ContactsConfig
from synth.posture import Posture, posture_to_pose
from validation.metrics import contact_precision_recall

DOWN = np.array([0.0, 0.0, -1.0])
#: Posture -> (body configuration, support plane height, body parts resting on it).
POSTURES = {
    "standing": (Posture(), 0.0, ("sole_left", "sole_right")),
    "seated": (Posture(hip=np.radians(88), knee=np.radians(88), shoulder=np.radians(20), arm_down=np.radians(30),
                          elbow=np.radians(60)), 0.45, ("gluteus", "thigh_left", "thigh_right")),
    "lying": (Posture(hip=np.radians(5), knee=np.radians(10), ankle=np.radians(10), lean=np.radians(88),
                         arm_down=np.radians(30), elbow=np.radians(10)), 0.5, None),
}


@pytest.fixture(scope="module")
def body():
    return load_body_model("anny", resolution="full")


@pytest.fixture(scope="module")
def posed(body):
    """Per posture: (V, 3) world vertices resting on their support, (V,) ground-truth contacts."""
    out = {}
    for name, (cfg, height, parts) in POSTURES.items():
        pose, go = posture_to_pose(cfg, body)
        p = body.default_params(1)
        p.pose[0] = torch.as_tensor(pose, dtype=p.pose.dtype)
        p.global_orient[0] = torch.as_tensor(go, dtype=p.pose.dtype)
        with torch.no_grad():
            v = body(p).vertices[0].double().numpy()
        resting = body.part_mask(*parts) if parts else np.ones(len(v), dtype=bool)
        v[:, 2] += height - v[resting, 2].min()
        gt = np.abs(v[:, 2] - height) < 0.01
        if name == "seated":  # the feet rest on a floor below the seat
            feet = body.part_mask("sole_left", "sole_right", "foot_left", "foot_right")
            gt |= np.abs(v[:, 2] - v[feet, 2].min()) < 0.01
        out[name] = (v, gt)
    return out


def _parts_share(body, labels: np.ndarray, *parts) -> float:
    """Fraction of the predicted contacts that lie on the given parts."""
    return float(labels[body.part_mask(*parts)].sum() / max(labels.sum(), 1))


def test_default_estimator_marks_the_supporting_regions(body, posed):
    est = GeometricContactEstimator(body)
    v = np.stack([posed[name][0] for name in POSTURES])
    probs = est.estimate(torch.as_tensor(v), DOWN)
    assert probs.shape == (3, body.num_vertices) and probs.dtype == torch.float32
    assert float(probs.min()) >= 0.0 and float(probs.max()) <= 1.0
    standing, seated, lying = contact_labels(probs)
    feet = ("sole_left", "sole_right", "foot_left", "foot_right")
    # Standing: the soles, nothing else.
    for side in ("left", "right"):
        assert standing[body.part_mask(f"sole_{side}")].sum() > 20
    assert _parts_share(body, standing, *feet) == 1.0
    # Seated: gluteus and the back of the thighs on the seat (plus the soles on the floor).
    assert seated[body.part_mask("gluteus")].sum() > 20
    for side in ("left", "right"):
        assert seated[body.part_mask(f"thigh_{side}")].sum() > 5
    assert _parts_share(body, seated, "gluteus", "thigh_left", "thigh_right", *feet) == 1.0
    # Seated feet may or may not reach the floor: probable, not labelled (seated_feet 0.45 < 0.5).
    soles = body.part_mask("sole_left", "sole_right")
    assert 0.1 < float(probs[1, soles].max()) <= est.config.seated_feet
    # Lying on the back: back and gluteus, nothing on the front.
    assert lying[body.part_mask("back")].sum() > 20 and lying[body.part_mask("gluteus")].sum() > 20
    assert not lying[body.part_mask("torso_front", "head", "hand_left", "hand_right")].any()


def test_default_estimator_against_plane_contacts(body, posed):
    """Bodies resting on rigid planes: the predicted contacts lie on the planes (within the
    estimator's gate band, 5 cm: a soft support takes in that much), and those on the seat / bed
    cover a good part of its 1 cm contacts."""
    est = GeometricContactEstimator(body)
    tol = est.config.gate_band
    feet = body.part_mask("sole_left", "sole_right", "foot_left", "foot_right")
    for name in ("seated", "lying", "standing"):
        v, gt = posed[name]
        pred = contact_labels(est.estimate(torch.as_tensor(v[None]), DOWN))[0]
        _, height, _ = POSTURES[name]
        near = np.abs(v[:, 2] - height) < tol
        if name == "seated":
            near |= np.abs(v[:, 2] - v[feet, 2].min()) < tol
        assert contact_precision_recall(pred, near).precision > 0.95, name
        if name != "standing":
            support = gt & ~feet
            assert contact_precision_recall(pred & ~feet, support).recall > 0.3, name


def test_default_estimator_is_frame_invariant(body, posed):
    """A rigid motion of bodies and gravity together (e.g. into a camera frame) changes nothing."""
    est = GeometricContactEstimator(body)
    v = np.stack([posed[name][0] for name in POSTURES])
    R = Rotation.from_rotvec([0.4, -1.2, 2.0]).as_matrix()
    moved = v @ R.T + np.array([0.3, -1.0, 2.5])
    a = est.estimate(torch.as_tensor(v), DOWN)
    b = est.estimate(torch.as_tensor(moved), R @ DOWN * 9.81)  # any length of gravity
    torch.testing.assert_close(a, b, atol=1e-4, rtol=0)


def test_estimator_input_checks(body, posed):
    est = GeometricContactEstimator(body)
    with pytest.raises(ValueError, match=r"\(B, 13718, 3\)"):
        est.estimate(torch.zeros(1, 10, 3), DOWN)
    with pytest.raises(ValueError, match="gravity_dir"):
        est.estimate(torch.as_tensor(posed["seated"][0][None]), np.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        est.estimate(torch.full((1, body.num_vertices, 3), float("nan")), DOWN)
    with pytest.raises(ValueError, match="threshold"):
        contact_labels(torch.zeros(1, 3), threshold=0.0)
    assert CONTACT_THRESHOLD == 0.5
    assert contact_labels(torch.tensor([[0.49, 0.5, 0.9]])).tolist() == [[False, True, True]]


def test_oracle_returns_the_ground_truth(body, posed):
    gt = np.stack([posed[name][1] for name in POSTURES])
    v = torch.as_tensor(np.stack([posed[name][0] for name in POSTURES]))
    est = make_contact_estimator("oracle", body, gt_contacts=gt)
    assert isinstance(est, OracleContactEstimator)
    np.testing.assert_array_equal(contact_labels(est.estimate(v, DOWN)), gt)
    with pytest.raises(ValueError, match="frames"):
        est.estimate(v[:2], DOWN)
    with pytest.raises(ValueError, match="ground-truth"):
        make_contact_estimator("noisy_oracle", body)
    with pytest.raises(ValueError, match="bool"):
        OracleContactEstimator(gt.astype(float))
    with pytest.raises(ValueError, match="expected one of"):
        make_contact_estimator("posa", body)


@pytest.mark.parametrize("rate", [0.02, 0.1, 0.3])
def test_noisy_oracle_reaches_its_flip_rate(body, posed, rate):
    gt = np.stack([posed[name][1] for name in POSTURES])
    est = NoisyOracleContactEstimator(gt, body.faces, NoisyOracleConfig(flip_rate=rate, seed=3))
    flipped = contact_labels(est.estimate(torch.as_tensor(np.stack([posed[n][0] for n in POSTURES])), DOWN)) != gt
    n = gt.size
    # Binomial(n, rate): five standard deviations either side.
    assert abs(flipped.sum() - rate * n) < 5 * np.sqrt(n * rate * (1 - rate))
    again = NoisyOracleContactEstimator(gt, body.faces, NoisyOracleConfig(flip_rate=rate, seed=3))
    np.testing.assert_array_equal(again.degraded, est.degraded)
    other = NoisyOracleContactEstimator(gt, body.faces, NoisyOracleConfig(flip_rate=rate, seed=4))
    assert (other.degraded != est.degraded).any()


def test_noisy_oracle_dilation_and_erosion_follow_mesh_rings(body, posed):
    gt = np.stack([posed[name][1] for name in POSTURES])
    faces = body.faces.numpy()
    grown = NoisyOracleContactEstimator(gt, faces, NoisyOracleConfig(dilation=2)).degraded
    shrunk = NoisyOracleContactEstimator(gt, faces, NoisyOracleConfig(erosion=1)).degraded
    assert (grown >= gt).all() and grown.sum() > gt.sum()
    assert (shrunk <= gt).all() and shrunk.sum() < gt.sum()
    np.testing.assert_array_equal(grown, grow_contacts(gt, faces, 2))
    # One ring by hand: a vertex joins when it shares an edge with a contact.
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    one = gt[1].copy()
    one[edges[gt[1][edges[:, 0]], 1]] = True
    one[edges[gt[1][edges[:, 1]], 0]] = True
    np.testing.assert_array_equal(grow_contacts(gt[1:2], faces, 1)[0], one)
    np.testing.assert_array_equal(shrink_contacts(gt, faces, 1), ~grow_contacts(~gt, faces, 1))
    with pytest.raises(ValueError, match="flip_rate"):
        NoisyOracleConfig(flip_rate=1.5)
    with pytest.raises(ValueError, match="faces"):
        NoisyOracleContactEstimator(gt, faces[:, :2])


def test_spatial_mean_is_the_k_ring_average_and_the_support_fades_isolated_labels():
    import trimesh

    from mcd.geometry import k_ring

    sphere = trimesh.creation.icosphere(subdivisions=3)
    faces, V = np.asarray(sphere.faces), len(sphere.vertices)
    rng = np.random.default_rng(1)
    p = rng.random((3, V))
    for rings in (1, 2):
        got = spatial_mean(p, faces, rings)
        for v in (0, 17, V - 1):
            seed = np.zeros(V, bool)
            seed[v] = True
            ring = k_ring(faces, seed, rings)  # the oracle: the vertices within `rings` edges
            np.testing.assert_allclose(got[:, v], p[:, ring].mean(1), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(spatial_mean(p, faces, 0), p)
    np.testing.assert_allclose(spatial_support(p, faces, 2, 0.5),
                               p * np.minimum(1.0, spatial_mean(p, faces, 2) / 0.5), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(spatial_support(p, faces, 0, 0.5), p)
    # A patch (a cap of the sphere) in 40 frames, 20 % of the labels flipped in each, voted over 5
    # frames as the pipeline does: the specks the temporal vote leaves fade, the patch stays.
    patch = np.repeat((sphere.vertices[:, 2] > 0.5)[None], 40, axis=0)
    voted = temporal_mean(patch ^ (rng.random(patch.shape) < 0.2), 2)
    kept = spatial_support(voted, faces, 2, 0.5) >= 0.5
    far = ~k_ring(faces, patch[0], 2)[None]  # specks beyond the patch's rim
    assert (kept & far).sum() < 0.2 * ((voted >= 0.5) & far).sum()
    assert (~kept & patch).sum() <= ((voted < 0.5) & patch).sum() + 0.02 * patch.sum()
    with pytest.raises(ValueError, match="rings"):
        spatial_mean(p, faces, -1)
    with pytest.raises(ValueError, match=r"\(T, V\)"):
        spatial_mean(p[0], faces, 1)
    with pytest.raises(ValueError, match="share"):
        spatial_support(p, faces, 2, 1.5)


def test_temporal_mean_is_the_windowed_average():
    rng = np.random.default_rng(0)
    p = rng.random((7, 5))
    for w in (0, 1, 2, 10):
        want = np.stack([p[max(0, t - w):t + w + 1].mean(0) for t in range(len(p))])
        np.testing.assert_allclose(temporal_mean(p, w), want, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="window"):
        temporal_mean(p, -1)
    with pytest.raises(ValueError, match=r"\(T, V\)"):
        temporal_mean(p[0], 1)
    with pytest.raises(ValueError, match="temporal_window"):
        ContactsConfig(temporal_window=1.5)


def test_the_pipeline_outvotes_speckled_labels_but_not_the_exact_oracle():
    """``ContactsConfig.spatial_rings``: on 20 % flipped ground-truth labels the estimate keeps far fewer
    spurious contacts; the exact oracle is passed as it is."""
    from mcd.body.base import transform_params
    from mcd.pipeline import FitConfig, estimate_contacts, prepare_inputs
    from tests.fixtures import seated_sequence
    from validation.evaluate import params_np_to_torch

    seq = seated_sequence(T=3, width=160, height=120)
    inputs = prepare_inputs(seq, FitConfig())
    w2c = np.asarray(seq.camera.world_to_camera)
    R, t = (torch.as_tensor(x, dtype=torch.float32) for x in (w2c[:3, :3], w2c[:3, 3]))
    params = transform_params(inputs.body_model, params_np_to_torch(seq.gt.body), R, t)
    # The buttocks and soles in contact (the fixture's own labels are empty).
    gt = np.repeat(inputs.body_model.part_mask("gluteus", "sole_left", "sole_right")[None], 3, axis=0)
    inputs = dataclasses.replace(inputs, gt_body_contacts=gt)

    def labels(kind, rings, flip=0.2):
        noisy = {"flip_rate": flip, "seed": 3} if kind == "noisy_oracle" else {}
        cfg = FitConfig.from_dict({"contacts": {"kind": kind, "noisy": noisy, "spatial_rings": rings}})
        return contact_labels(estimate_contacts(inputs, cfg, params))

    spurious = {r: int((labels("noisy_oracle", r) & ~gt).sum()) for r in (0, 2)}
    missed = {r: int((~labels("noisy_oracle", r) & gt).sum()) for r in (0, 2)}
    # measured (the default share 0.35): spurious 4,101 -> 1,425, missed 195 -> 195 of 2,340 true contacts
    assert spurious[2] < 0.5 * spurious[0], spurious
    assert missed[2] < 0.25 * gt.sum(), missed
    np.testing.assert_array_equal(labels("oracle", 2), gt)
