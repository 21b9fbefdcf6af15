"""synth.physics: the convergence measure of the ground truth, the MuJoCo arena bound, the
balance certificate and the background-grid pins of interpolated flexes.

Oracles: closed-form displacements, a square support polygon, and MuJoCo itself (a model whose
default arena overflows steps with the bound; the grid nodes a compiled flex holds fixed).
"""
import dataclasses

import mujoco
import numpy as np
import pytest

from mcd.body import load_body_model
from mcd.tolerances import GT_CONVERGENCE_ABS, GT_CONVERGENCE_REL
from synth.motion import MotionAnchor, make_motion
from synth.physics.certificate import ContactForces, balance
from synth.physics.config import MjcfOptions, SimConfig
from synth.physics.convergence import MOVED_DISTANCE, STUDIED, surface_change
from synth.physics.mjcf import (compile_scene, contact_pinned_grid_nodes, flex_id, part_cellcount, scene_to_mjcf,
                                warning_counts)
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


def _pinned_grid_nodes(model, part, options):
    """(nx, ny, nz) bool: the background-grid nodes of ``part``'s compiled flex that MuJoCo holds
    fixed (attached to the part's static frame body instead of a body of their own)."""
    fid = flex_id(model, part)
    adr, num = model.flex_nodeadr[fid], model.flex_nodenum[fid]
    frame = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{part.name}_frame")
    shape = tuple(options.order * c + 1 for c in part_cellcount(part, options))
    assert num == np.prod(shape)
    return (model.flex_nodebodyid[adr:adr + num] == frame).reshape(shape)


def test_contact_grid_pins_hold_the_beanbag_footprint():
    """``grid_pins="contact"`` holds the beanbag's grid on its floor footprint only; the shipped
    "face" holds the whole bottom plane of the grid, also under the rim that curves off the floor."""
    build = build_scene(default_recipe("beanbag", occluders=False), edge_length=0.03)
    (part,) = build.soft_parts
    face_o, contact_o = MjcfOptions(), MjcfOptions(grid_pins="contact")
    face = _pinned_grid_nodes(compile_scene(scene_to_mjcf(build, face_o)).model, part, face_o)
    model, data = compile_scene(scene_to_mjcf(build, contact_o))
    contact = _pinned_grid_nodes(model, part, contact_o)
    mask = contact_pinned_grid_nodes(part, contact_o)
    assert mask.shape == face.shape and (contact[mask]).all()  # MuJoCo holds every node asked for
    assert (face[:, :, 0]).all()  # "face": the whole bottom plane
    # Beyond the mask MuJoCo pins only nodes it pins itself under "face" too (nodes of empty cells
    # alone), and the mask lies on the bottom plane: no node above the floor is held by it.
    assert not (contact & ~mask & ~face).any() and not mask[:, :, 1:].any()
    assert contact[:, :, 0].sum() < 0.75 * face[:, :, 0].sum()
    # Heights: the tet nodes the floor holds lie within the recipe's pin height of it, and every
    # held grid node lies within one cell (horizontally) of one of them, at floor height.
    lo, hi = part.tet.nodes.min(axis=0), part.tet.nodes.max(axis=0)
    cells = np.array(part_cellcount(part, contact_o))
    held = part.tet.nodes[part.pinned_nodes]
    assert held[:, 2].max() <= 0.02 + 1e-9 and lo[2] == 0.0
    ijk = np.argwhere(mask)
    xyz = lo + ijk / cells * (hi - lo)
    assert np.allclose(xyz[:, 2], 0.0)
    gap = np.abs(xyz[:, None, :2] - held[None, :, :2]).max(axis=2).min(axis=1)
    assert (gap <= ((hi - lo) / cells)[:2].max() + 1e-9).all()
    # ...and every cell with a held tet node has its four bottom nodes held.
    cell = np.clip(np.floor((held - lo) / (hi - lo) * cells).astype(int), 0, cells - 1)
    for i, j, _ in np.unique(cell, axis=0):
        assert mask[i:i + 2, j:j + 2, 0].all()
    for _ in range(10):
        mujoco.mj_step(model, data)
    assert not any(warning_counts(data).values())


@pytest.mark.parametrize("furniture_type", ["stool", "sofa"])
def test_contact_grid_pins_on_box_parts_are_the_face(furniture_type):
    """On a cushion every cell along a pinned face holds pinned tet nodes: "contact" pins what
    "face" pins, and the scene compiles and steps without MuJoCo warnings."""
    build = build_scene(default_recipe(furniture_type, occluders=False), edge_length=0.03)
    face_o, contact_o = MjcfOptions(), MjcfOptions(grid_pins="contact")
    face_model = compile_scene(scene_to_mjcf(build, face_o)).model
    model, data = compile_scene(scene_to_mjcf(build, contact_o))
    for part in build.soft_parts:
        assert (_pinned_grid_nodes(model, part, contact_o) == _pinned_grid_nodes(face_model, part, face_o)).all()
    for _ in range(10):
        mujoco.mj_step(model, data)
    assert not any(warning_counts(data).values())
    assert np.isfinite(data.qpos).all()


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
