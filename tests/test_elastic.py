"""The elastic soft-part model (mcd.elastic) against scikit-fem, closed forms and exact geometry."""
import numpy as np
import pytest
import scipy.sparse.linalg as spla
import trimesh

from mcd.elastic import (BodySurface, ElasticPart, PartTetMesh, TetrahedralisationError, lame_parameters,
                         soft_part_meshes, stiffness_matrix, strain, tet_volumes, tetrahedralise)
from mcd.geometry.inside import InsideIndex
from mcd.tolerances import ELASTIC_CONTACT_TOL


def _block(size=(0.4, 0.4, 0.1), edge=0.02):
    """A closed box surface (Ns, 3) / (F, 3) with edges of at most ``edge``, its base at z = 0."""
    m = trimesh.creation.box(extents=size)
    v, f = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge=edge)
    v = np.asarray(v) + [0.0, 0.0, size[2] / 2]
    m = trimesh.Trimesh(v, f, process=True)          # merges the split edges' duplicate vertices
    return np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64)


def _part(edge=0.02, size=(0.4, 0.4, 0.1)):
    v, f = _block(size, edge)
    nodes, tets = tetrahedralise(v, f, "block")
    return PartTetMesh("block", 0, nodes, tets, np.arange(len(v)), f)


def _sphere(centre, radius, subdivisions=4):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(s.vertices) + centre, np.asarray(s.faces, dtype=np.int64)


# ----------------------------------------------------------------------------- meshing
def test_tetrahedralise_keeps_the_surface_vertices_and_fills_the_volume():
    v, f = _block()
    nodes, tets = tetrahedralise(v, f, "block")
    np.testing.assert_array_equal(nodes[:len(v)], v)
    vol = tet_volumes(nodes, tets)
    assert vol.min() > 0
    assert vol.sum() == pytest.approx(0.4 * 0.4 * 0.1, rel=1e-9)
    assert len(nodes) > len(v)                       # interior nodes bound the tet size


def test_open_or_self_intersecting_parts_are_refused_by_name():
    v, f = _block()
    with pytest.raises(TetrahedralisationError, match="cushion: the surface is open"):
        tetrahedralise(v, f[:-1], "cushion")
    v2 = np.vstack([v, v + [0.1, 0.05, 0.03]])
    with pytest.raises(TetrahedralisationError, match="cushion: TetGen cannot fill the surface: TetGen crashed"):
        tetrahedralise(v2, np.vstack([f, f + len(v)]), "cushion")


def test_soft_part_meshes_maps_each_soft_part_to_its_scene_vertices():
    v1, f1 = _block()
    v2, f2 = _block(size=(0.2, 0.2, 0.2))
    v = np.vstack([v1, v2 + [1.0, 0.0, 0.0]])
    f = np.vstack([f1, f2 + len(v1)])
    part_ids = np.repeat([3, 7], [len(v1), len(v2)])
    deformable = part_ids == 7
    (mesh,) = soft_part_meshes(v, f, deformable, part_ids, names={7: "seat"})
    assert mesh.name == "seat" and mesh.part_id == 7
    np.testing.assert_array_equal(mesh.scene_index, np.arange(len(v1), len(v)))
    np.testing.assert_array_equal(mesh.nodes[:mesh.n_surface], v[mesh.scene_index])
    np.testing.assert_array_equal(mesh.scene_index[mesh.surface_faces], f[len(f1):])


# ----------------------------------------------------------------------------- assembly
def test_stiffness_matches_scikit_fem_entry_by_entry():
    import skfem  # a dev dependency: the oracle must be there, not skipped
    from skfem.models.elasticity import lame_parameters as sk_lame
    from skfem.models.elasticity import linear_elasticity
    part = _part(edge=0.05)
    E, nu = 3.0e4, 0.32
    basis = skfem.Basis(skfem.MeshTet(part.nodes.T.copy(), part.tets.T.copy()),
                        skfem.ElementVector(skfem.ElementTetP1()))
    assert np.array_equal(basis.nodal_dofs, np.arange(3 * len(part.nodes)).reshape(-1, 3).T)
    K_ref = linear_elasticity(*sk_lame(E, nu)).assemble(basis)
    K = stiffness_matrix(part.nodes, part.tets, E, nu)
    assert lame_parameters(E, nu) == pytest.approx(sk_lame(E, nu))
    assert abs(K - K_ref).max() <= 1e-9 * abs(K_ref).max()


def test_uniaxial_compression_matches_the_closed_form():
    """A block on rollers, its top pushed down by d: force E A d / H, lateral strain nu d / H."""
    L, W, H, d, E, nu = 0.4, 0.3, 0.1, 0.004, 2.0e4, 0.3
    part = _part(edge=0.05, size=(L, W, H))
    x = part.nodes
    K = stiffness_matrix(x, part.tets, E, nu)
    bottom, top = np.isclose(x[:, 2], 0.0), np.isclose(x[:, 2], H)
    prescribed = {}
    for i in np.flatnonzero(bottom):
        prescribed[3 * i + 2] = 0.0
    for i in np.flatnonzero(top):
        prescribed[3 * i + 2] = -d
    # Remove the rigid in-plane motions: the bottom centre node holds x and y, one more node holds y.
    c = np.flatnonzero(bottom)[np.argmin(np.linalg.norm(x[bottom, :2], axis=1))]
    e = np.flatnonzero(bottom & np.isclose(x[:, 1], x[c, 1]) & (x[:, 0] > x[c, 0] + 0.05))[0]
    prescribed.update({3 * c: 0.0, 3 * c + 1: 0.0, 3 * e + 1: 0.0})
    fixed = np.array(sorted(prescribed))
    free = np.setdiff1d(np.arange(3 * len(x)), fixed)
    u = np.zeros(3 * len(x))
    u[fixed] = [prescribed[k] for k in fixed]
    Kc = K.tocsr()
    u[free] = spla.spsolve(Kc[free][:, free].tocsc(), -Kc[free][:, fixed] @ u[fixed])
    reaction = Kc @ u
    top_force = reaction[3 * np.flatnonzero(top) + 2].sum()
    assert top_force == pytest.approx(-E * L * W * d / H, rel=1e-8)
    eps = strain(x, part.tets, u.reshape(-1, 3))
    np.testing.assert_allclose(eps[:, 2, 2], -d / H, rtol=1e-8)
    np.testing.assert_allclose(eps[:, 0, 0], nu * d / H, rtol=1e-6)
    np.testing.assert_allclose(eps[:, 1, 1], nu * d / H, rtol=1e-6)


def test_patch_test_reproduces_a_linear_field_inside():
    part = _part(edge=0.04, size=(0.3, 0.3, 0.2))
    x = part.nodes
    A = np.array([[0.01, 0.02, -0.005], [0.003, -0.01, 0.004], [0.002, 0.001, -0.02]])
    b = np.array([0.001, -0.002, 0.003])
    exact = x @ A.T + b
    K = stiffness_matrix(x, part.tets, 5.0e4, 0.35).tocsr()
    boundary = np.arange(3 * part.n_surface)
    interior = np.arange(3 * part.n_surface, 3 * len(x))
    assert len(interior)
    u = exact.ravel().copy()
    u[interior] = spla.spsolve(K[interior][:, interior].tocsc(), -K[interior][:, boundary] @ u[boundary])
    np.testing.assert_allclose(u, exact.ravel(), atol=1e-12)
    eps = strain(x, part.tets, u.reshape(-1, 3))
    np.testing.assert_allclose(eps, np.broadcast_to(0.5 * (A + A.T), eps.shape), atol=1e-10)


# ----------------------------------------------------------------------------- contact
def _pressed(part, depth=0.015, radius=0.08):
    fixed = np.zeros(len(part.nodes), dtype=bool)
    fixed[:part.n_surface] = np.isclose(part.nodes[:part.n_surface, 2], 0.0)
    model = ElasticPart(part, fixed, poisson=0.3)
    body = _sphere([0.0, 0.0, 0.1 + radius - depth], radius)
    return model, body, fixed


def test_no_body_no_displacement():
    part = _part(edge=0.04)
    model, (bv, bf), _ = _pressed(part)
    sol = model.solve(BodySurface(bv + [0.0, 0.0, 0.05], bf), approach=[0, 0, 1])
    assert np.array_equal(sol.displacement, np.zeros_like(part.nodes))
    assert sol.converged and not sol.in_contact.any()


@pytest.mark.slow
def test_pressed_sphere_stays_outside_the_part_which_holds_its_base():
    part = _part(edge=0.015)
    model, (bv, bf), fixed = _pressed(part)
    sol = model.solve(BodySurface(bv, bf), approach=[0, 0, 1])
    assert sol.converged and sol.inverted_tets == 0
    assert np.array_equal(sol.displacement[fixed], np.zeros((fixed.sum(), 3)))
    deformed = part.nodes[:part.n_surface] + sol.displacement[:part.n_surface]
    # Body vertices inside the deformed part: at most the tolerance plus a surface triangle's sagitta.
    sd = InsideIndex(deformed, part.surface_faces).signed_distance(bv)
    sagitta = 0.015 ** 2 / (8 * 0.08)
    assert sd.min() >= -(ELASTIC_CONTACT_TOL + sagitta)
    # Surface nodes inside the body: at most the tolerance.
    assert InsideIndex(bv, bf).signed_distance(deformed).min() >= -ELASTIC_CONTACT_TOL
    # The dent reaches the sphere's depth under its centre, and the base carries what the sphere pushes.
    top = np.flatnonzero(np.isclose(part.nodes[:part.n_surface, 2], 0.1))
    centre = top[np.argmin(np.linalg.norm(part.nodes[top, :2], axis=1))]
    assert sol.displacement[centre, 2] == pytest.approx(-0.015, abs=ELASTIC_CONTACT_TOL)
    K = stiffness_matrix(part.nodes, part.tets, 1.0, 0.3)
    internal = (K @ sol.displacement.ravel()).reshape(-1, 3)
    np.testing.assert_allclose(internal[~fixed], sol.force[~fixed], atol=1e-9 * np.abs(sol.force).max())
    assert sol.force[:, 2].sum() < 0 and internal[fixed, 2].sum() == pytest.approx(-sol.force[:, 2].sum(),
                                                                                   rel=1e-6)


@pytest.mark.slow
def test_contact_solve_is_deterministic_whatever_the_cache_holds():
    part = _part(edge=0.02)
    model, (bv, bf), _ = _pressed(part)
    body = BodySurface(bv, bf)
    first = model.solve(body, approach=[0, 0, 1])
    model.solve(BodySurface(bv + [0.03, 0.02, 0.0], bf), approach=[0, 0, 1])   # fills the cache differently
    again = model.solve(body, approach=[0, 0, 1])
    fresh = _pressed(part)[0].solve(body, approach=[0, 0, 1])
    for other in (again, fresh):
        assert np.array_equal(other.displacement, first.displacement)
        assert np.array_equal(other.force, first.force)


def test_a_part_without_a_fixed_node_is_refused():
    part = _part(edge=0.05)
    with pytest.raises(ValueError, match="block: no fixed node"):
        ElasticPart(part, np.zeros(len(part.nodes), dtype=bool))
