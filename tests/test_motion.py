"""synth.motion: procedural motions, checked with the body model's own forward kinematics."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from mcd.body import load_body_model
from synth.motion import CLEARANCE, MOTIONS, Motion, MotionAnchor, anchor_frame, make_motion
from synth.posture import HINGES, JOINT_LIMITS

SOFA = MotionAnchor(surface_height=0.45, half_depth=0.285, half_width=0.39, back_distance=0.295)
BED = MotionAnchor(surface_height=0.5, half_depth=0.98, half_width=0.69)
BEANBAG = MotionAnchor(surface_height=0.65, half_depth=0.21, half_width=0.22, front_edge=False)
ANCHORS = {"sit_down": SOFA, "seated_shift": SOFA, "get_up": SOFA, "lie_down": BED}


@pytest.fixture(scope="module")
def low():
    return load_body_model("anny", resolution="low")


def _vertices(model, motion: Motion) -> np.ndarray:
    """(T, V, 3) vertices of a motion in its anchor frame."""
    T = motion.num_frames
    p = model.default_params(T)
    p.shape = torch.as_tensor(np.tile(motion.shape, (T, 1)), dtype=torch.float32)
    p.pose = torch.as_tensor(motion.pose, dtype=torch.float32)
    p.global_orient = torch.as_tensor(motion.global_orient, dtype=torch.float32)
    p.transl = torch.as_tensor(motion.transl, dtype=torch.float32)
    with torch.no_grad():
        return model(p).vertices.double().numpy()


@pytest.mark.parametrize("name", sorted(MOTIONS))
def test_deterministic_per_seed_and_varied_across_seeds(low, name):
    a = make_motion(name, low, ANCHORS[name], num_frames=12, fps=15, seed=3)
    b = make_motion(name, low, ANCHORS[name], num_frames=12, fps=15, seed=3)
    c = make_motion(name, low, ANCHORS[name], num_frames=12, fps=15, seed=4)
    for field in ("shape", "pose", "global_orient", "transl"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert not np.allclose(a.pose, c.pose) and not np.allclose(a.shape, c.shape)
    assert a.pose.shape == (12, len(low.pose_joint_names), 3)
    assert a.global_orient.shape == a.transl.shape == (12, 3) and a.fps == 15.0 and a.num_frames == 12
    # Phases tile the sequence.
    spans = sorted(a.phases.values())
    assert spans[0][0] == 0 and spans[-1][1] == 12
    assert all(s1[1] == s2[0] for s1, s2 in zip(spans, spans[1:]))


@pytest.mark.parametrize("name", sorted(MOTIONS))
def test_within_joint_ranges(low, name):
    driven = low.pose_index(list(JOINT_LIMITS))
    limits = np.array(list(JOINT_LIMITS.values()))
    for seed in range(4):
        m = make_motion(name, low, ANCHORS[name], num_frames=20, seed=seed)
        angles = np.linalg.norm(m.pose, axis=-1)
        assert np.all(angles[:, driven] <= limits), f"{name} seed {seed}: a joint exceeds its limit"
        rest = np.setdiff1d(np.arange(len(low.pose_joint_names)), driven)
        assert np.all(m.pose[:, rest] == 0)
        for joint, (axis, lowest) in HINGES.items():
            flexion = m.pose[:, low.pose_index([joint])[0]] @ axis
            assert flexion.min() >= lowest, f"{name}: {joint} hyper-extends"
        assert np.all((m.shape >= 0) & (m.shape <= 1))


def test_sit_down_feet_planted_and_seated_on_the_surface(low):
    m = make_motion("sit_down", low, SOFA, num_frames=30, seed=1)
    v = _vertices(low, m)
    feet = low.part_mask("sole_left", "sole_right", "foot_left", "foot_right")
    seat = low.part_mask("gluteus", "thigh_left", "thigh_right")
    a, b = m.phases["sitting_down"]
    # Standing: soles on the floor; while sitting down the feet do not slide.
    np.testing.assert_allclose(v[:a + 1, feet, 2].min(axis=1), -SOFA.surface_height, atol=2e-3)
    centre = v[:, feet, :2].mean(axis=1)
    assert np.abs(centre[:b] - centre[b]).max() < 0.01
    # Seated: the buttocks just above the rest seat, shins clear of its front edge.
    np.testing.assert_allclose(v[b:, seat, 2].min(axis=1), CLEARANCE, atol=1e-6)
    shins = low.part_mask("lower_leg_left", "lower_leg_right")
    below = v[-1, shins, 2] < 0
    assert v[-1, shins][below, 1].max() < -SOFA.half_depth
    # The feet hang a little above the floor so that the cushion, not the floor, takes the weight first.
    gap = v[-1, feet, 2].min() + SOFA.surface_height
    assert 0.0 < gap < 0.07
    # get_up is the same person rising: seated first, standing last.
    g = _vertices(low, make_motion("get_up", low, SOFA, num_frames=30, seed=1))
    np.testing.assert_allclose(g[0, seat, 2].min(), CLEARANCE, atol=1e-6)
    np.testing.assert_allclose(g[-1, feet, 2].min(), -SOFA.surface_height, atol=2e-3)


def test_seated_shift_leans_against_the_backrest_not_through_it(low):
    m = make_motion("seated_shift", low, SOFA, num_frames=30, seed=2)
    v = _vertices(low, m)
    back = low.part_mask("back")
    top_back_y = v[:, back, 1].max(axis=1)
    assert top_back_y[-1] > top_back_y[0] + 0.02          # leaned back
    assert top_back_y.max() <= SOFA.back_distance + 1e-6  # stops at the backrest face
    assert np.ptp(m.transl[: m.phases["shifting"][1], 0]) > 0.03  # shifted sideways


@pytest.mark.parametrize("anchor, min_lean", [(BED, 80), (BEANBAG, 40)])
def test_lie_down_ends_reclined(low, anchor, min_lean):
    m = make_motion("lie_down", low, anchor, num_frames=20, seed=0)
    R_end = Rotation.from_rotvec(m.global_orient[-1]).as_matrix()
    up = R_end @ np.array([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(up[2])) > min_lean and up[1] > 0  # head goes back (+y)
    v = _vertices(low, m)
    trunk = low.part_mask("back", "gluteus", "head", "thigh_left", "thigh_right")
    np.testing.assert_allclose(v[:, trunk, 2].min(axis=1), CLEARANCE, atol=1e-6)


def test_anchor_frame_maps_canonical_facing_to_the_support():
    from synth.scenes import build_scene, default_recipe

    build = build_scene(default_recipe("sofa", occluders=False), edge_length=0.06)
    s = build.supports["seat_0"]
    R, o = anchor_frame(s)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(R @ [0.0, -1.0, 0.0], s.facing, atol=1e-12)
    np.testing.assert_allclose(o, s.centre)
    a = MotionAnchor.from_scene(build, "seat_0")
    assert a.surface_height == pytest.approx(build.recipe.furniture.seat_height)
    assert a.back_distance is not None and 0.1 < a.back_distance < 0.5


def test_to_world_matches_the_body_model(low):
    m = make_motion("sit_down", low, SOFA, num_frames=5, seed=0)
    R = Rotation.from_euler("z", 0.7).as_matrix()
    origin = np.array([1.0, -2.0, 0.45])
    go, tr = m.to_world(R, origin)
    world = Motion(m.name, m.fps, m.shape, m.pose, go, tr, m.support)
    np.testing.assert_allclose(_vertices(low, world), _vertices(low, m) @ R.T + origin, atol=2e-5)


def test_bad_inputs(low):
    with pytest.raises(ValueError, match="expected one of"):
        make_motion("moonwalk", low, SOFA)
    with pytest.raises(ValueError, match="num_frames"):
        make_motion("sit_down", low, SOFA, num_frames=1)
    with pytest.raises(ValueError, match="fps"):
        make_motion("sit_down", low, SOFA, fps=0.0)
    with pytest.raises(ValueError, match="shape"):
        make_motion("sit_down", low, SOFA, shape=np.zeros(3))
    with pytest.raises(TypeError, match="MotionAnchor"):
        make_motion("sit_down", low, {"surface_height": 0.45})
    with pytest.raises(ValueError, match="surface_height"):
        MotionAnchor(surface_height=-0.1, half_depth=0.3, half_width=0.3)
    with pytest.raises(ValueError, match="back_distance"):
        MotionAnchor(surface_height=0.4, half_depth=0.3, half_width=0.3, back_distance=0.0)
