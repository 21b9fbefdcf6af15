"""synth.physics: body proxies, settling, certificates and simulated ground truth.

Oracles: closed-form volumes and forces (m g), brute-force sphere-union distances, the
MuJoCo compiler's own bounding-volume tree, and Open3D/trimesh inside tests on the
ground-truth meshes (independent of the code under test).
"""
import dataclasses

import mujoco
import numpy as np
import open3d as o3d
import pytest
import torch
import trimesh

from mcd.body import PART_NAMES, load_body_model
from mcd.geometry import inside_mask
from mcd.tolerances import CONTACT_DISTANCE, PROXY_MEAN_DISTANCE, SIM_FORCE_RATIO_TOL, SIM_PENETRATION_P99
from synth.motion import Motion, MotionAnchor, make_motion
from synth.physics.certificate import SimulationError, body_contact_forces
from synth.physics.proxies import (
    FIT_TOLERANCE, MIN_RADIUS, ProxyBuilder, body_mass_properties, farthest_point_sampling, midpoint_subdivision,
    proxy_signed_distance,
)
from synth.physics.config import MjcfOptions, SettleConfig, SimConfig
from synth.physics.settle import BodyHandle, settle_frame
from synth.physics.simulate import simulate_sequence
from synth.scenes import Beanbag, Room, SceneRecipe, Sofa, build_scene, default_recipe
from synth.scenes.recipes import MATERIAL_RANGES

#: An adult of about 67 kg and 1.8 m at Anny's scale.
ADULT = np.array([0.5, 0.75, 0.5, 0.5, 0.45, 0.5])
COARSE = 0.05  # soft-part edge length (m) of the test scenes


@pytest.fixture(scope="module")
def full():
    return load_body_model("anny", resolution="full")


@pytest.fixture(scope="module")
def sofa():
    return build_scene(default_recipe("sofa", occluders=False), edge_length=COARSE)


@pytest.fixture(scope="module")
def sit(full, sofa):
    motion = make_motion("sit_down", full, MotionAnchor.from_scene(sofa, "seat_0"), num_frames=4, seed=0, shape=ADULT)
    config = SimConfig()
    return motion, config, simulate_sequence(sofa, full, motion, config, seed=0, support="seat_0")


def _seated_pose(full, sofa):
    """The final seated frame of a sit-down, as a one-frame motion."""
    m = make_motion("sit_down", full, MotionAnchor.from_scene(sofa, "seat_0"), num_frames=4, seed=0, shape=ADULT)
    return Motion("held", m.fps, m.shape, m.pose[-1:], m.global_orient[-1:], m.transl[-1:], "seat_0")


# ----------------------------------------------------------------------------- proxies
def test_mass_matches_closed_form_volume():
    ball = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    mp = body_mass_properties(ball.vertices, ball.faces, density=1000.0)
    assert mp.mass == pytest.approx(1000.0 * 4 / 3 * np.pi * 0.1**3, rel=5e-3)
    np.testing.assert_allclose(mp.com, 0.0, atol=1e-9)
    with pytest.raises(ValueError, match="watertight"):
        body_mass_properties(ball.vertices, ball.faces[:-1])


def test_adult_mass_from_body_volume(full):
    b = ProxyBuilder(full, ADULT, n_spheres=200)
    p = full.default_params(1)
    p.shape = torch.as_tensor(ADULT[None], dtype=torch.float32)
    v = full(p).vertices[0].double().numpy()
    volume = trimesh.Trimesh(v, full.faces.numpy(), process=False).volume
    assert b.mass == pytest.approx(1000.0 * volume, rel=1e-9)
    assert 60.0 < b.mass < 80.0


def test_proxy_stays_within_1cm_of_the_skin(full):
    """Mean distance from the skin (gluteus, thighs, back, soles) to the sphere union, seated."""
    builder = ProxyBuilder(full, ADULT, n_spheres=2000)
    p = full.default_params(1)
    p.shape = torch.as_tensor(ADULT[None], dtype=torch.float32)
    for joints, angle in ((("upperleg01.L", "upperleg01.R"), -1.5), (("lowerleg01.L", "lowerleg01.R"), 1.4)):
        p.pose[0, full.pose_index(list(joints)), 0] = angle
    v = full(p).vertices[0].double().numpy()
    proxy = builder.proxy(v)
    labels = full.part_labels.numpy()
    regions = ("gluteus", "thigh_left", "thigh_right", "back", "sole_left", "sole_right")
    mask = np.isin(labels, [PART_NAMES.index(r) for r in regions])
    sd = proxy_signed_distance(v[mask], proxy)
    # Oracle: brute force over all spheres on a subset.
    sub = np.flatnonzero(mask)[::37]
    brute = np.min(np.linalg.norm(v[sub, None] - proxy.centers[None], axis=-1) - proxy.radii[None], axis=1)
    np.testing.assert_allclose(proxy_signed_distance(v[sub], proxy), brute, atol=1e-12)
    assert np.abs(sd).mean() <= PROXY_MEAN_DISTANCE
    for r in regions:
        assert np.abs(sd[labels[mask] == PART_NAMES.index(r)]).mean() <= PROXY_MEAN_DISTANCE, r
    # Every sphere touches its own vertex from inside.
    np.testing.assert_allclose(np.linalg.norm(v[proxy.vertex_ids] - proxy.centers, axis=1), proxy.radii, atol=1e-9)


@pytest.mark.parametrize("kwargs", [{"n_spheres": 2000}, {}])
def test_posed_spheres_stay_inside_the_posed_skin(full, kwargs):
    """Radii fitted at rest reach centimetres past a seated body's folds; the posed refit keeps
    every sphere inside the posed skin within FIT_TOLERANCE of its radius (oracle: Open3D)."""
    builder = ProxyBuilder(full, ADULT, **kwargs)
    assert len(builder.vertex_ids) == kwargs.get("n_spheres", len(builder.part_labels))
    p = full.default_params(1)
    p.shape = torch.as_tensor(ADULT[None], dtype=torch.float32)
    for joints, angle in ((("upperleg01.L", "upperleg01.R"), -1.5), (("lowerleg01.L", "lowerleg01.R"), 1.4)):
        p.pose[0, full.pose_index(list(joints)), 0] = angle
    v = full(p).vertices[0].double().numpy()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(full.faces.numpy().astype(np.uint32)))

    def reach_past_skin(centers, radii):
        """How far each sphere reaches past the skin; NaN where its centre is not inside (a
        flexed joint's skin folds through itself, and inside and outside are ambiguous there)."""
        q = o3d.core.Tensor(centers.astype(np.float32))
        d = scene.compute_distance(q).numpy()
        inside = scene.compute_occupancy(q, nsamples=3).numpy() > 0.5
        return np.where(inside, radii - d, np.nan)

    proxy = builder.proxy(v)
    normals = (v[proxy.vertex_ids] - proxy.centers) / proxy.radii[:, None]
    at_rest_radii = v[proxy.vertex_ids] - builder.radii[:, None] * normals
    assert np.nanmax(reach_past_skin(at_rest_radii, builder.radii)) > 0.02  # the defect the refit removes
    reach = reach_past_skin(proxy.centers, proxy.radii)
    assert np.isnan(reach).mean() < 0.05
    # Spheres at the smallest radius (fingers, ears) cannot shrink further.
    fitted = (proxy.radii > MIN_RADIUS) & ~np.isnan(reach)
    assert np.all(reach[fitted] <= FIT_TOLERANCE * proxy.radii[fitted] + 1e-4)
    assert np.nanmax(reach[~fitted], initial=0.0) <= 2 * MIN_RADIUS
    assert np.all(proxy.radii <= builder.radii + 1e-12)


def test_midpoint_subdivision_keeps_the_surface(full):
    v = full(full.default_params(1)).vertices[0].double().numpy()
    f = full.faces.numpy()
    sub = midpoint_subdivision(f, len(v))
    vs = sub.operator @ v
    assert vs.shape == (len(v) + len(sub.edges), 3) and sub.faces.shape == (4 * len(f), 3)
    a, b = trimesh.Trimesh(v, f, process=False), trimesh.Trimesh(vs, sub.faces, process=False)
    assert b.is_watertight and b.volume == pytest.approx(a.volume, rel=1e-12) and b.area == pytest.approx(a.area)
    np.testing.assert_allclose(vs[len(v):], 0.5 * (v[sub.edges[:, 0]] + v[sub.edges[:, 1]]))


def test_farthest_point_sampling_spreads_and_is_deterministic():
    rng = np.random.default_rng(0)
    pts = rng.uniform(size=(3000, 3))
    a, b = farthest_point_sampling(pts, 50, start=7), farthest_point_sampling(pts, 50, start=7)
    np.testing.assert_array_equal(a, b)
    assert a[0] == 7 and len(np.unique(a)) == 50
    d = np.linalg.norm(pts[a][:, None] - pts[a][None], axis=-1) + np.eye(50)
    assert d.min() > 0.1  # random picks of 50 would come much closer


# ----------------------------------------------------------------------------- settling machinery
def _sphere_body_model(spheres: np.ndarray, mass: float = 20.0) -> mujoco.MjModel:
    geoms = "".join(f'<geom type="sphere" size="0.03" pos="{x} {y} {z}" density="0"/>' for x, y, z in spheres)
    xml = f"""<mujoco><option timestep="0.002"/><worldbody>
      <geom type="plane" size="3 3 .1"/><geom name="table" type="box" size=".3 .3 .05" pos="1 0 0.05"/>
      <body name="b" pos="0 0 0"><inertial pos="0 0 0" mass="{mass}" diaginertia="1 1 1"/>
      <joint name="z" type="slide" axis="0 0 1" damping="300"/>{geoms}</body></worldbody></mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


def test_moving_spheres_in_place_refits_the_midphase():
    grid = np.stack(np.meshgrid(np.linspace(-.1, .1, 4), np.linspace(-.1, .1, 4), [0.3]), -1).reshape(-1, 3)
    model = _sphere_body_model(grid)
    compiled = model.bvh_aabb.copy()
    data = mujoco.MjData(model)
    body = BodyHandle.from_model(model, "b", "z")
    body.set_spheres(model, grid)
    np.testing.assert_allclose(model.bvh_aabb, compiled, atol=1e-12)  # oracle: the compiler's tree
    # Moved over the table, the body must now rest on it (a stale tree would let it fall through).
    tight = SettleConfig(max_steps=5000, force_tol=1e-3, speed_tol=1e-4)
    res = settle_frame(model, data, body, grid, grid + [1.0, 0.0, 0.0], tight)
    assert res.converged
    lowest = data.geom_xpos[body.geoms.start:body.geoms.stop, 2].min() - 0.03
    assert lowest == pytest.approx(0.1, abs=2e-3)
    # Oracle: static equilibrium, the table carries m g.
    forces = body_contact_forces(model, data, body.geoms)
    assert forces.normal[2] == pytest.approx(body.weight, rel=1e-3)
    assert set(forces.by_target) == {"table"}


def test_divergence_and_unsupported_body_raise():
    grid = np.array([[0.0, 0.0, 0.5], [0.05, 0.0, 0.5]])
    model = _sphere_body_model(grid)
    data = mujoco.MjData(model)
    body = BodyHandle.from_model(model, "b", "z")
    data.qvel[:] = np.nan
    with pytest.raises(SimulationError, match="diverged"):
        settle_frame(model, data, body, grid, grid)
    mujoco.mj_resetData(model, data)
    with pytest.raises(SimulationError, match="fell"):
        settle_frame(model, data, body, grid, grid, SettleConfig(max_drop=0.1))


# ----------------------------------------------------------------------------- simulation
@pytest.mark.slow
def test_seated_frame_is_certified(sit, sofa):
    motion, config, gt = sit
    seated = gt.certificates[-1]
    assert seated["passed"], seated["failures"]
    assert abs(seated["force_ratio"] - 1.0) <= SIM_FORCE_RATIO_TOL
    assert all(v == 0 for v in seated["warnings"].values())
    assert "sofa_seat_0" in seated["support_forces"]
    assert all(c["passed"] for c in gt.certificates)
    # Plausibility: an adult on a sofa seat sinks 2-12 cm at the deepest point.
    assert 0.02 <= seated["sink"] <= 0.12
    T, V, N = 4, 13718, len(sofa.mesh.vertices)
    assert gt.vertices.shape == (T, V, 3) and gt.scene_vertices.shape == (T, N, 3)
    assert gt.body_contact.shape == (T, V) and gt.scene_contact.shape == (T, N)
    assert gt.joints.shape == (T, 104, 3) and gt.contact_forces.shape == (T,)
    assert gt.sim_meta["integrator"] == "discrete"
    # The settled body is the body model at the settled parameters.
    model = load_body_model("anny", resolution="full")
    p = model.default_params(1)
    for f in ("shape", "pose", "global_orient", "transl"):
        setattr(p, f, torch.as_tensor(getattr(gt.body, f)[-1:], dtype=torch.float32))
    np.testing.assert_allclose(model(p).vertices[0].numpy(), gt.vertices[-1], atol=1e-4)
    assert gt.body.transl[-1, 2] < motion.transl[-1, 2] + sofa.supports["seat_0"].centre[2]  # it sank
    # Rigid parts never move; the seat cushion is dented under the buttocks.
    rigid = ~sofa.mesh.deformable
    rest = np.broadcast_to(sofa.mesh.vertices[rigid], (T, rigid.sum(), 3))
    np.testing.assert_array_equal(gt.scene_vertices[:, rigid], rest)
    # Contact labels: the gluteus touches, and the touched scene vertices are on the seat or floor.
    glute = model.part_mask("gluteus")
    assert gt.body_contact[-1, glute].mean() > 0.3
    touched = np.unique(np.asarray(sofa.mesh.label_names)[sofa.mesh.labels[gt.scene_contact[-1]]])
    assert "sofa_seat" in touched and set(touched) <= {"sofa_seat", "floor", "sofa_back_cushion"}


@pytest.mark.slow
def test_penetration_consistency(sit, sofa, full):
    """Oracle: per closed part, inside test (ray parity) and unsigned distance to the part's
    surface, on the ground-truth meshes: the full-resolution body penetrates the deformed
    scene by <= 1 cm at the 99th percentile of its penetrating vertices."""
    _, _, gt = sit
    mesh = sofa.mesh
    for t in range(len(gt.vertices)):
        depth = np.zeros(len(gt.vertices[t]))
        for pid in np.unique(mesh.part_ids):
            faces = mesh.faces[mesh.part_ids[mesh.faces[:, 0]] == pid]
            inside = inside_mask(gt.scene_vertices[t], faces, gt.vertices[t])
            if inside.any():
                scene = o3d.t.geometry.RaycastingScene()
                scene.add_triangles(o3d.core.Tensor(gt.scene_vertices[t].astype(np.float32)),
                                    o3d.core.Tensor(faces.astype(np.uint32)))
                d = scene.compute_distance(o3d.core.Tensor(gt.vertices[t][inside].astype(np.float32))).numpy()
                depth[inside] = np.maximum(depth[inside], d)
        if not (depth > 0).any():
            continue
        depth = depth[depth > 0]
        assert np.percentile(depth, 99) <= SIM_PENETRATION_P99
        assert gt.certificates[t]["penetration_p99"] == pytest.approx(np.percentile(depth, 99), abs=1e-3)
    # Body contact labels: inside the deformed scene or within CONTACT_DISTANCE of it.
    sv, bv = gt.scene_vertices[-1], gt.vertices[-1]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(sv.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    near = scene.compute_distance(o3d.core.Tensor(bv.astype(np.float32))).numpy() <= CONTACT_DISTANCE
    oracle = near | inside_mask(sv, mesh.faces, bv, part_ids=mesh.part_ids)
    assert oracle.sum() > 100
    assert np.mean(oracle != gt.body_contact[-1]) < 1e-3  # float32 ties at the threshold


@pytest.mark.slow
def test_deterministic(sit, full, sofa):
    motion, config, gt = sit
    again = simulate_sequence(sofa, full, motion, config, seed=0, support="seat_0")
    for f in ("vertices", "joints", "scene_vertices", "body_contact", "scene_contact", "contact_forces"):
        np.testing.assert_array_equal(getattr(gt, f), getattr(again, f), err_msg=f)
    np.testing.assert_array_equal(gt.body.transl, again.body.transl)
    assert [c["steps"] for c in gt.certificates] == [c["steps"] for c in again.certificates]


@pytest.mark.slow
def test_stiffer_seat_sinks_less(full):
    lo, hi = MATERIAL_RANGES["seat_foam"].young
    sinks = []
    for young in (lo, 0.5 * (lo + hi), hi):
        mat = dataclasses.replace(Sofa().seat_material, young=young)
        recipe = dataclasses.replace(default_recipe("sofa", occluders=False), furniture=Sofa(seat_material=mat))
        build = build_scene(recipe, edge_length=COARSE)
        gt = simulate_sequence(build, full, _seated_pose(full, build), SimConfig(n_spheres=1000))
        sinks.append(gt.certificates[-1]["sink"])
    assert sinks[0] > sinks[1] > sinks[2] > 0.01, sinks


@pytest.mark.slow
def test_beanbag_sinks_more_than_the_sofa(full, sit):
    recipe = SceneRecipe(Beanbag(), Room(size=(5.0, 4.5), walls=("back", "left")), position=(0.0, -0.6))
    build = build_scene(recipe, edge_length=0.06)
    m = make_motion("sit_down", full, MotionAnchor.from_scene(build, "seat"), num_frames=4, seed=0, shape=ADULT)
    held = Motion("held", m.fps, m.shape, m.pose[-1:], m.global_orient[-1:], m.transl[-1:], "seat")
    bag = simulate_sequence(build, full, held, SimConfig(n_spheres=1000)).certificates[-1]
    assert bag["passed"], bag["failures"]
    assert bag["sink"] > 2 * sit[2].certificates[-1]["sink"]


def test_bad_inputs_give_clear_errors(full, sofa):
    motion = _seated_pose(full, sofa)
    with pytest.raises(ValueError, match="support"):
        simulate_sequence(sofa, full, motion, support="throne")
    # Anchor frame -y is forward: 6 m in front of the sofa is outside the room.
    far = dataclasses.replace(motion, transl=motion.transl + [0.0, -6.0, 0.0])
    with pytest.raises(ValueError, match="leaves the room"):
        simulate_sequence(sofa, full, far)
    inside = dataclasses.replace(motion, transl=motion.transl + [0.0, 0.45, 0.0])  # pushed into the sofa frame
    with pytest.raises(ValueError, match="rigid part 'sofa_"):
        simulate_sequence(sofa, full, inside)
    sunk = dataclasses.replace(motion, transl=motion.transl - [0.0, 0.0, 0.3])  # feet through the floor
    with pytest.raises(ValueError, match="rigid part 'floor'"):
        simulate_sequence(sofa, full, sunk)
    pose = motion.pose.copy()
    pose[0, 0, 0] = np.nan
    bad = dataclasses.replace(motion, pose=pose)
    with pytest.raises(ValueError, match="non-finite"):
        simulate_sequence(sofa, full, bad)
    with pytest.raises(TypeError, match="SceneBuild"):
        simulate_sequence(sofa.mesh, full, motion)
    with pytest.raises(TypeError, match="Motion"):
        simulate_sequence(sofa, full, 3)
    with pytest.raises(ValueError, match="on_failure"):
        simulate_sequence(sofa, full, motion, on_failure="ignore")
    with pytest.raises(ValueError, match="SimConfig.n_spheres"):
        SimConfig(n_spheres=0)
    with pytest.raises(ValueError, match="SettleConfig.max_steps"):
        SettleConfig(min_steps=50, max_steps=10)
    with pytest.raises(ValueError, match="MjcfOptions.contact_solref"):
        MjcfOptions(timestep=0.005)


@pytest.mark.slow
def test_no_equilibrium_within_budget_raises_or_is_recorded(full, sofa):
    motion = _seated_pose(full, sofa)
    tight = SettleConfig(min_steps=5, max_steps=10, first_max_steps=10)
    with pytest.raises(SimulationError, match="no equilibrium within"):
        simulate_sequence(sofa, full, motion, SimConfig(settle=tight, n_spheres=500))
    gt = simulate_sequence(sofa, full, motion, SimConfig(settle=tight, n_spheres=500), on_failure="record")
    assert not gt.certificates[0]["passed"] and not gt.sim_meta["all_certified"]
