"""synth.physics: the convergence measure of the ground truth, the MuJoCo arena bound and the
balance certificate.

Oracles: closed-form displacements, a square support polygon, and MuJoCo itself (a model whose
default arena overflows steps with the bound).
"""
import dataclasses

import numpy as np
import pytest

from mcd.body import load_body_model
from mcd.tolerances import GT_CONVERGENCE_ABS, GT_CONVERGENCE_REL
from synth.motion import MotionAnchor, make_motion
from synth.physics.certificate import ContactForces, balance
from synth.physics.config import SimConfig
from synth.physics.convergence import MOVED_DISTANCE, STUDIED, surface_change
from synth.physics.mjcf import part_cellcount
from synth.physics.simulate import simulate_sequence
from synth.scenes import build_scene, default_recipe

ADULT = np.array([0.5, 0.75, 0.5, 0.5, 0.45, 0.5])


def _dent(n=200, depth=0.02, seed=0):
    rng = np.random.default_rng(seed)
    rest = rng.uniform(-1, 1, (n, 3))
    fine = rest.copy()
    fine[: n // 2, 2] -= depth  # half the vertices dented by ``depth``, the rest untouched
    return rest, fine


def test_surface_change_closed_form():
    rest, fine = _dent()
    soft = np.ones(len(rest), bool)
    coarse = fine.copy()
    coarse[:, 2] += 0.001  # every vertex 1 mm off, inside and outside the region
    ch = surface_change(rest, coarse, fine, soft)
    assert ch.n_region == 100  # only the dented half moved more than MOVED_DISTANCE
    assert ch.mean == pytest.approx(0.001) and ch.p95 == pytest.approx(0.001)
    assert ch.displacement == pytest.approx(0.02) and ch.relative == pytest.approx(0.05)
    assert ch.within == (0.001 <= GT_CONVERGENCE_REL * 0.02 + 1e-15 and 0.001 <= GT_CONVERGENCE_ABS)
    # Rigid vertices never count, even where they moved.
    soft[:50] = False
    assert surface_change(rest, coarse, fine, soft).n_region == 50
    # Nothing moved more than the threshold: an empty region, no change.
    small = rest + np.array([0.0, 0.0, -0.5 * MOVED_DISTANCE])
    empty = surface_change(rest, small, small, np.ones(len(rest), bool))
    assert (empty.n_region, empty.mean, empty.within) == (0, 0.0, True)


def test_surface_change_tolerance_and_errors():
    rest, fine = _dent(depth=0.1)
    coarse = fine + np.array([0.0, 0.0, 0.003])  # 3 % of the displacement, but above 2 mm
    soft = np.ones(len(rest), bool)
    ch = surface_change(rest, coarse, fine, soft)
    assert ch.relative == pytest.approx(0.03) and not ch.within
    assert ch.to_dict()["within"] is False
    with pytest.raises(ValueError, match="rest, coarse, fine"):
        surface_change(rest, coarse[:-1], fine, soft)
    with pytest.raises(ValueError, match="soft"):
        surface_change(rest, coarse, fine, soft[:-1])


def _forces(points, forces):
    points, forces = np.asarray(points, float), np.asarray(forces, float)
    return ContactForces(normal=forces.sum(0), total=forces.sum(0), normal_magnitude=float(forces[:, 2].sum()),
                         n_contacts=len(points), points=points, forces=forces)


def test_balance_of_a_square_support():
    W = 700.0
    corners = [[-0.2, -0.2, 0.0], [0.2, -0.2, 0.0], [0.2, 0.2, 0.0], [-0.2, 0.2, 0.0]]
    up = [[0.0, 0.0, W / 4]] * 4
    centred = balance(_forces(corners, up), [0.0, 0.0, 0.9], W)
    assert centred.support_margin == pytest.approx(0.2) and centred.torque_arm == pytest.approx(0.0, abs=1e-12)
    assert centred.horizontal_force_ratio == 0.0 and centred.balanced
    # The weight carried by the corners, the mass 0.3 m to the side: outside, and the contacts
    # leave a torque of W * 0.3 about it.
    off = balance(_forces(corners, up), [0.5, 0.0, 0.9], W)
    assert off.support_margin == pytest.approx(-0.3) and off.torque_arm == pytest.approx(0.5)
    assert not off.balanced
    # One contact point: no polygon, the margin is minus the distance to it.
    single = balance(_forces(corners[:1], [[0.0, 0.0, W]]), [0.0, 0.0, 0.9], W)
    assert single.support_margin == pytest.approx(-np.hypot(0.2, 0.2)) == -single.torque_arm
    assert balance(_forces(np.zeros((0, 3)), np.zeros((0, 3))), [0.0, 0.0, 0.9], W).support_margin is None
    with pytest.raises(ValueError, match="com, weight"):
        balance(_forces(corners, up), [0.0, 0.0], W)


@pytest.mark.slow
def test_quadratic_dofs_fit_the_arena():
    """Quadratic dofs overflow MuJoCo's own arena on the stool; the bound sized from the model holds."""
    body = load_body_model("anny", "full")
    stool = build_scene(default_recipe("stool", occluders=False), edge_length=0.03)
    motion = make_motion("sit_down", body, MotionAnchor.from_scene(stool, "seat"), num_frames=2, seed=0, shape=ADULT)
    config = SimConfig()
    config = dataclasses.replace(config, mjcf=dataclasses.replace(config.mjcf, dof="quadratic"))
    gt = simulate_sequence(stool, body, motion, config, seed=0, support="seat")
    assert all(c["passed"] for c in gt.certificates), [c["failures"] for c in gt.certificates]
    last = gt.certificates[-1]
    for key in ("com_support_margin", "torque_arm", "horizontal_force_ratio"):
        assert np.isfinite(last[key])
    assert isinstance(last["balanced"], bool)
    disc = gt.sim_meta["discretisation"]
    assert disc["dof"] == "quadratic" and disc["studied"] is None  # not the studied default
    assert disc["cells"] == {p.name: list(part_cellcount(p, config.mjcf)) for p in stool.soft_parts}


@pytest.mark.slow
def test_the_studys_cheapest_row():
    """The study's cheapest row (benchmarks/convergence_study.py): the stool's sit-down at the
    shipped settings against half the timestep, which the study found converged (0.20 mm mean,
    1.7 % of the region's displacement)."""
    body = load_body_model("anny", "full")
    stool = build_scene(default_recipe("stool", occluders=False), edge_length=0.03)
    motion = make_motion("sit_down", body, MotionAnchor.from_scene(stool, "seat"), num_frames=4, seed=0, shape=ADULT)
    shipped = SimConfig()
    finer = dataclasses.replace(shipped, mjcf=dataclasses.replace(shipped.mjcf, timestep=0.002))
    a, b = (simulate_sequence(stool, body, motion, c, seed=0, support="seat") for c in (shipped, finer))
    ch = surface_change(stool.mesh.vertices, a.scene_vertices[-1], b.scene_vertices[-1], stool.mesh.deformable)
    assert ch.n_region > 20 and 0.008 < ch.displacement < 0.02
    assert ch.within and ch.mean < 0.5e-3
    # The sequence records what it was discretised with, and the study's figure for a stool.
    disc = a.sim_meta["discretisation"]
    assert disc["studied"] == STUDIED["stool"] and disc["n_spheres"] is None
    assert b.sim_meta["discretisation"]["studied"] is None
