"""synth.scenes and synth.physics.mjcf: recipes, meshes, flex correspondence, MuJoCo stepping.

Oracles: MuJoCo itself (its flex shell and flexvert_xpos), trimesh (watertightness, volume by
the divergence theorem), closed-form lattice counts, and physics (stiffer sinks less).
"""
import mujoco
import numpy as np
import pytest
import trimesh

from mcd.tolerances import EPS_AREA, SCENE_REST_MATCH
from synth.physics.config import MjcfOptions
from synth.physics.mjcf import (
    BODY_CONAFFINITY, BODY_CONTYPE, compile_scene, flex_id, indentation_probe, scene_to_mjcf,
    soft_max_speed, soft_surface_positions, warning_counts,
)
from synth.scenes import (
    MATERIAL_RANGES, Beanbag, Occluder, Room, SceneRecipe, Slab, SoftMaterial, Sofa, Stool, build_scene,
    default_recipe,
)
from synth.scenes.tetmesh import lattice_tets, tet_mesh_from_lattice, tet_volumes

TYPES = ["sofa", "beanbag", "bed", "stool", "slab"]
ALL_LABELS = {"sofa": {"sofa_frame", "sofa_seat", "sofa_back_cushion"}, "beanbag": {"beanbag"},
              "bed": {"bed_frame", "mattress"}, "stool": {"stool_legs", "stool_top"}, "slab": {"slab"}}


@pytest.fixture(scope="module")
def builds():
    return {t: build_scene(default_recipe(t)) for t in TYPES}


@pytest.fixture(scope="module")
def models(builds):
    """(model, data) of each scene at rest, default options, compiled once."""
    return {t: compile_scene(scene_to_mjcf(b)) for t, b in builds.items()}


def _part_mesh(mesh, part_id):
    vi = np.flatnonzero(mesh.part_ids == part_id)
    remap = np.full(len(mesh.vertices), -1)
    remap[vi] = np.arange(len(vi))
    faces = remap[mesh.faces[np.all(np.isin(mesh.faces, vi), axis=1)]]
    return mesh.vertices[vi], faces


# ----------------------------------------------------------------------------- MuJoCo
@pytest.mark.parametrize("furniture", TYPES)
def test_scene_compiles_matches_rest_and_steps_without_warnings(builds, models, furniture):
    build = builds[furniture]
    model, _ = models[furniture]
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert model.nflex == len(build.soft_parts) > 0
    rest = soft_surface_positions(model, data, build)
    assert np.abs(rest - build.mesh.vertices).max() < SCENE_REST_MATCH
    assert soft_max_speed(model, data, build) == 0.0
    for _ in range(100):
        mujoco.mj_step(model, data)
    assert all(n == 0 for n in warning_counts(data).values()), warning_counts(data)
    assert 0.0 < soft_max_speed(model, data, build) < 0.5
    moved = soft_surface_positions(model, data, build)
    rigid = ~build.mesh.deformable
    np.testing.assert_array_equal(moved[rigid], build.mesh.vertices[rigid])
    # Unloaded, pinned parts only sag a little under their own weight.
    assert np.abs(moved - build.mesh.vertices).max() < 0.02


@pytest.mark.parametrize("furniture", TYPES)
def test_flex_shell_is_the_scene_surface(builds, models, furniture):
    """MuJoCo's own boundary of each flex equals the part's scene faces, orientation included."""
    build = builds[furniture]
    model, _ = models[furniture]
    for part in build.soft_parts:
        fid = flex_id(model, part)
        adr, n = model.flex_shelldataadr[fid], model.flex_shellnum[fid]
        shell = model.flex_shell[adr:adr + 3 * n].reshape(-1, 3)
        ours = part.tet.surface_nodes[part.tet.surface_faces]

        def cyclic(faces):
            return {tuple(np.roll(f, -np.argmin(f))) for f in faces}

        assert len(shell) == len(ours) and cyclic(shell) == cyclic(ours)
        # And the scene mesh holds those faces at this part's vertex ids.
        local = np.searchsorted(part.tet.surface_nodes, shell)
        mine = build.mesh.faces[np.isin(build.mesh.faces[:, 0], part.vertex_index)]
        assert cyclic(part.vertex_index[local]) == cyclic(mine)


@pytest.mark.parametrize("dof", ["full", "quadratic"])
def test_rest_correspondence_other_dofs_and_rotated_scene(dof):
    recipe = SceneRecipe(Stool(), Room(size=(3.0, 3.0), walls=()), position=(0.3, -0.2), yaw=0.7)
    build = build_scene(recipe, edge_length=0.04)
    model, data = compile_scene(scene_to_mjcf(build, MjcfOptions(dof=dof)))
    assert np.abs(soft_surface_positions(model, data, build) - build.mesh.vertices).max() < SCENE_REST_MATCH
    for _ in range(50):
        mujoco.mj_step(model, data)
    assert sum(warning_counts(data).values()) == 0


def test_body_hook_inserts_bodies_assets_and_sections(builds):
    build = builds["stool"]
    seat = build.supports["seat"].centre
    body = (f'<body name="ball" pos="{seat[0]} {seat[1]} {seat[2] + 0.1}"><freejoint/>'
            f'<geom type="mesh" mesh="ball_mesh" contype="{BODY_CONTYPE}" conaffinity="{BODY_CONAFFINITY}" '
            'mass="5"/></body>')
    octa = "0.05 0 0 -0.05 0 0 0 0.05 0 0 -0.05 0 0 0 0.05 0 0 -0.05"
    xml = scene_to_mjcf(build, body_xml=body, body_assets=f'<mesh name="ball_mesh" vertex="{octa}"/>',
                        extra={"sensor": '<framepos name="ball_pos" objtype="body" objname="ball"/>'})
    model, data = compile_scene(xml)
    assert model.nmesh == 1 and model.nsensor == 1
    for _ in range(150):
        mujoco.mj_step(model, data)
    assert sum(warning_counts(data).values()) == 0
    # The ball landed on the cushion (held by flex contacts, not passing through).
    assert data.ncon > 0 and data.sensordata[2] > seat[2] - 0.03


@pytest.mark.slow
@pytest.mark.parametrize("furniture, support", [("sofa", "seat_0"), ("bed", "lying"), ("beanbag", "seat"),
                                                ("stool", "seat")])
def test_default_furniture_holds_a_70kg_block(furniture, support):
    """With default options the block settles on the soft part (no tunnelling, force balance)."""
    # The beanbag settles fastest at its default resolution (its rounded top meshes finer).
    edge = 0.03 if furniture == "beanbag" else 0.04
    build = build_scene(default_recipe(furniture, occluders=False), edge_length=edge)
    r = indentation_probe(build, support=support, duration=3.0)
    assert r.settled and sum(r.warnings.values()) == 0
    assert abs(r.support_force / r.weight - 1.0) < 0.05
    # Supported by the soft part itself: it sank, and the block stayed above the support's base.
    assert 0.002 < r.sink < 0.3 and r.block_drop < r.sink + 0.03


def test_stiffer_slab_sinks_less():
    sinks = []
    for young in (15e3, 30e3, 60e3):
        slab = Slab(size=(0.5, 0.5, 0.12), material=SoftMaterial(young, 0.3, 45.0, 0.02))
        build = build_scene(SceneRecipe(slab, Room(size=(2.0, 2.0), walls=())), edge_length=0.04)
        r = indentation_probe(build, mass=70.0, block_size=(0.3, 0.3, 0.1), duration=2.0)
        assert r.settled and sum(r.warnings.values()) == 0
        assert abs(r.support_force / r.weight - 1.0) < 0.05
        assert r.penetration_p99 < 0.01
        sinks.append(r.sink)
    assert sinks[0] > sinks[1] > sinks[2] > 0
    # Linear elasticity: sink ~ 1 / E, so quadrupling E divides the sink by about 4.
    assert 2.5 < sinks[0] / sinks[2] < 5.5


# ----------------------------------------------------------------------------- meshes
@pytest.mark.parametrize("furniture", TYPES)
def test_every_part_is_a_closed_outward_surface(builds, furniture):
    mesh = builds[furniture].mesh
    assert set(mesh.label_names) >= {"floor", "wall"} | ALL_LABELS[furniture]
    for pid in np.unique(mesh.part_ids):
        v, f = _part_mesh(mesh, pid)
        tm = trimesh.Trimesh(v, f, process=False)
        assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0, f"part {pid}"
        assert len(np.unique(np.sort(f, axis=1), axis=0)) == len(f)
        assert tm.area_faces.min() > EPS_AREA
        # One label and one deformable flag per part.
        ids = mesh.part_ids == pid
        assert len(np.unique(mesh.labels[ids])) == 1 and len(np.unique(mesh.deformable[ids])) == 1
    assert mesh.faces.min() == 0 and mesh.faces.max() == len(mesh.vertices) - 1


@pytest.mark.parametrize("furniture", TYPES)
def test_soft_parts_tets_and_vertex_order(builds, furniture):
    build = builds[furniture]
    soft_ids = set()
    for part in build.soft_parts:
        tet = part.tet
        assert tet_volumes(tet.nodes, tet.tets).min() > 0
        assert np.all(np.diff(tet.surface_nodes) > 0)
        np.testing.assert_allclose(build.mesh.vertices[part.vertex_index], part.nodes_world[tet.surface_nodes],
                                   atol=1e-12)
        surf = trimesh.Trimesh(tet.surface_vertices, tet.surface_faces, process=False)
        assert np.isclose(surf.volume, tet_volumes(tet.nodes, tet.tets).sum(), rtol=1e-9)
        assert build.mesh.deformable[part.vertex_index].all()
        assert len(part.pinned_nodes) > 0
        soft_ids |= set(part.vertex_index.tolist())
        # Surface edges near the requested soft-part edge length.
        e = surf.edges_unique_length
        assert 0.5 * build.edge_length < np.median(e) < 1.6 * build.edge_length
    assert soft_ids == set(np.flatnonzero(build.mesh.deformable).tolist())


def test_lattice_is_conforming_with_the_expected_boundary():
    counts = (3, 4, 5)
    mesh = tet_mesh_from_lattice(counts, lambda u: u * (0.3, 0.4, 0.5))
    nx, ny, nz = counts
    assert len(mesh.tets) == 6 * nx * ny * nz
    # Conforming: every interior face is shared by two tets, so only the box faces remain.
    assert len(mesh.surface_faces) == 4 * (nx * ny + ny * nz + nz * nx)
    assert len(mesh.surface_nodes) == (nx + 1) * (ny + 1) * (nz + 1) - (nx - 1) * (ny - 1) * (nz - 1)
    assert np.isclose(tet_volumes(mesh.nodes, mesh.tets).sum(), 0.3 * 0.4 * 0.5)
    with pytest.raises(ValueError, match="inverted or degenerate"):
        tet_mesh_from_lattice(counts, lambda u: np.where(u[:, :1] < 0.5, u, 1.5 - u) * (0.3, 0.4, 0.5))
    assert lattice_tets((1, 1, 1)).shape == (6, 4)


def test_beanbag_is_a_rounded_blob_not_a_box(builds):
    part = builds["beanbag"].soft_part("beanbag")
    v = part.tet.nodes
    hull = trimesh.Trimesh(part.tet.surface_vertices, part.tet.surface_faces, process=False)
    box = np.prod(v.max(axis=0) - v.min(axis=0))
    # An ellipsoid fills pi/6 ~ 0.52 of its bounding box; a box would fill 1.
    assert 0.45 < hull.volume / box < 0.75
    assert v[:, 2].min() == pytest.approx(0.0, abs=1e-12)
    assert len(part.pinned_nodes) > 10 and v[part.pinned_nodes, 2].max() <= Beanbag().pin_height


def test_supports_follow_the_furniture_pose():
    recipe = SceneRecipe(Sofa(), Room(size=(5.0, 5.0), walls=()), position=(0.4, 0.2), yaw=0.6)
    build = build_scene(recipe, edge_length=0.04)
    seat = build.supports["seat_0"]
    np.testing.assert_allclose(seat.normal, [0, 0, 1])
    np.testing.assert_allclose(seat.facing, [-np.sin(0.6), np.cos(0.6), 0], atol=1e-12)
    np.testing.assert_allclose(build.mesh.vertices[seat.vertex_index, 2], Sofa().seat_height, atol=1e-12)
    assert seat.height == pytest.approx(Sofa().seat_height)
    assert {"seat", "seat_0", "seat_1", "backrest"} <= set(build.supports)
    back = build.supports["backrest"]
    np.testing.assert_allclose(back.normal, seat.facing, atol=1e-12)
    assert "lying" in build_scene(default_recipe("bed", occluders=False), edge_length=0.05).supports


def test_build_is_deterministic():
    a = build_scene(default_recipe("stool"))
    b = build_scene(default_recipe("stool"))
    for name in ("vertices", "faces", "labels", "deformable", "part_ids"):
        np.testing.assert_array_equal(getattr(a.mesh, name), getattr(b.mesh, name))
    assert scene_to_mjcf(a) == scene_to_mjcf(b)
    r1 = MATERIAL_RANGES["seat_foam"].sample(np.random.default_rng(3))
    r2 = MATERIAL_RANGES["seat_foam"].sample(np.random.default_rng(3))
    assert r1 == r2 and MATERIAL_RANGES["seat_foam"].young[0] <= r1.young <= MATERIAL_RANGES["seat_foam"].young[1]


# ----------------------------------------------------------------------------- bad inputs
@pytest.mark.parametrize("make, match", [
    (lambda: Sofa(width=-1.0), r"Sofa\.width.*-1"),
    (lambda: Sofa(cushion_thickness=0.5), r"cushion_thickness < seat_height"),
    (lambda: Sofa(n_seats=0), r"Sofa\.n_seats"),
    (lambda: SoftMaterial(young=0.0, poisson=0.3, density=40.0), r"young.*0\.0"),
    (lambda: SoftMaterial(young=3e4, poisson=0.5, density=40.0), r"poisson.*0\.5"),
    (lambda: SoftMaterial(young=3e4, poisson=-1.0, density=40.0), r"poisson.*-1"),
    (lambda: SoftMaterial(young=3e4, poisson=0.3, density=-5.0), r"density.*-5"),
    (lambda: Beanbag(height=0.2), r"centre_height < height"),
    (lambda: Stool(n_legs=2), r"Stool\.n_legs"),
    (lambda: Slab(size=(0.5, -0.1, 0.1)), r"Slab\.size"),
    (lambda: Room(walls=("ceiling",)), r"Room\.walls"),
    (lambda: Occluder("chair", (0.0, 0.0)), r"Occluder\.kind"),
    (lambda: build_scene(SceneRecipe(Sofa(), occluders=(Occluder("box", (0.0, 0.0)),))), r"overlap"),
    (lambda: build_scene(SceneRecipe(Sofa(), position=(9.0, 0.0))), r"leaves the free floor"),
    (lambda: build_scene(SceneRecipe(Stool()), edge_length=0.5), r"edge_length"),
    (lambda: MjcfOptions(solver="PGS"), r"solver"),
    (lambda: MjcfOptions(dof="cubic"), r"dof"),
])
def test_bad_recipes_and_options_raise_clear_errors(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_bad_mjcf_inputs_raise(builds, models):
    with pytest.raises(ValueError, match="body_xml"):
        scene_to_mjcf(builds["stool"], body_xml="<body name='x'>")
    with pytest.raises(ValueError, match="extra"):
        scene_to_mjcf(builds["stool"], extra={"bogus": "<a/>"})
    with pytest.raises(TypeError, match="SceneBuild"):
        scene_to_mjcf(builds["stool"].mesh)
    with pytest.raises(TypeError, match="SoftMaterial"):
        Sofa(seat_material=3e4)
    model, data = models["slab"]
    with pytest.raises(KeyError, match="no flex named"):
        soft_surface_positions(model, data, builds["stool"])


def test_probe_rejects_unknown_support(builds):
    with pytest.raises(ValueError, match="support"):
        indentation_probe(builds["stool"], support="lying")
