"""Our sparse ARAP (mcd.geometry.arap) against closed forms and Open3D."""
import numpy as np
import open3d as o3d
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from mcd.geometry import ArapSolver, arap_deform, k_ring


def _ellipsoid(subdivisions=3):
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(m.vertices) * [0.2, 0.2, 1.0], np.asarray(m.faces, dtype=np.int64)


def _open3d_arap(v, f, constrained, positions, iterations):
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
    out = mesh.deform_as_rigid_as_possible(
        o3d.utility.IntVector(np.asarray(constrained).tolist()), o3d.utility.Vector3dVector(positions),
        iterations, energy=o3d.geometry.DeformAsRigidAsPossibleEnergy.Spokes)
    return np.asarray(out.vertices)


def test_identity_no_displacement_no_change():
    v, f = _ellipsoid()
    movable = v[:, 2] > 0.0
    handles = np.flatnonzero(v[:, 2] > 0.8)
    res = arap_deform(v, f, movable, handles, v[handles])
    np.testing.assert_allclose(res.vertices, v, atol=1e-12)
    assert res.diagnostics.energy_history[0] < 1e-20 and res.diagnostics.converged


def test_rigid_motion_of_all_handles_is_rigid():
    v, f = _ellipsoid(subdivisions=2)
    rng = np.random.default_rng(0)
    handles = np.sort(rng.choice(len(v), 12, replace=False))
    R = Rotation.from_rotvec([0.2, -0.3, 0.25]).as_matrix()
    t = np.array([0.3, -0.1, 0.2])
    movable = np.ones(len(v), dtype=bool)  # every vertex is a handle or free
    res = arap_deform(v, f, movable, handles, v[handles] @ R.T + t, iterations=300, tol=1e-14)
    np.testing.assert_allclose(res.vertices, v @ R.T + t, atol=1e-6)
    assert res.diagnostics.energy_history[-1] < 1e-10


def test_bending_matches_open3d_on_a_submesh():
    """A patch of a larger mesh: our sub-mesh solve equals Open3D's whole-mesh solve
    with every non-movable vertex constrained at rest."""
    v, f = _ellipsoid(subdivisions=4)
    top = np.argmax(v[:, 2] + 0.0 * v[:, 0])
    seed = np.zeros(len(v), dtype=bool)
    seed[top] = True
    movable = k_ring(f, seed, 8)
    handles = np.flatnonzero(k_ring(f, seed, 2))
    targets = v[handles] + [0.08, 0.0, -0.12]  # push the tip down and sideways: bending
    iters = 20
    ours = arap_deform(v, f, movable, handles, targets, iterations=iters, tol=0.0)
    assert ours.diagnostics.n_submesh_vertices < 0.2 * len(v)
    fixed = np.flatnonzero(~movable)
    ref = _open3d_arap(v, f, np.r_[handles, fixed], np.r_[targets, v[fixed]], iters)
    max_disp = np.linalg.norm(targets - v[handles], axis=1).max()
    diff = np.linalg.norm(ours.vertices - ref, axis=1)
    assert diff.mean() < 0.1 * max_disp  # the brief's bound; in practice they agree to round-off
    assert diff.max() < 1e-9
    assert np.linalg.norm(ours.vertices[movable] - v[movable], axis=1).max() > 0.5 * max_disp


def test_vertices_outside_movable_never_move_and_energy_decreases():
    v, f = _ellipsoid()
    movable = v[:, 2] > 0.3
    handles = np.flatnonzero(v[:, 2] > 0.85)
    targets = v[handles] + [0.0, 0.1, -0.2]
    res = arap_deform(v, f, movable, handles, targets, iterations=30, tol=0.0)
    assert np.array_equal(res.vertices[~movable], v[~movable])  # bitwise
    np.testing.assert_array_equal(res.vertices[handles], targets)
    e = res.diagnostics.energy_history
    assert len(e) == 30 and np.all(np.diff(e) <= 1e-12 * e[0])


def test_solver_reuse_and_warm_start():
    v, f = _ellipsoid()
    movable = v[:, 2] > 0.3
    handles = np.flatnonzero(v[:, 2] > 0.85)
    solver = ArapSolver(v, f, movable, handles)
    a = solver.solve(v[handles] + [0.0, 0.0, -0.1], iterations=200, tol=1e-12)
    b = arap_deform(v, f, movable, handles, v[handles] + [0.0, 0.0, -0.1], iterations=200, tol=1e-12)
    np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-12)
    warm = solver.solve(v[handles] + [0.0, 0.0, -0.1], iterations=200, tol=1e-12, initial=a.vertices)
    assert warm.diagnostics.iterations < a.diagnostics.iterations
    np.testing.assert_allclose(warm.vertices, a.vertices, atol=1e-5)


def test_input_errors():
    v, f = _ellipsoid(subdivisions=1)
    movable = v[:, 2] > 0.0
    outside = np.flatnonzero(~movable)[:1]
    with pytest.raises(ValueError, match="outside the movable set"):
        ArapSolver(v, f, movable, outside)
    handles = np.flatnonzero(movable)[:2]
    with pytest.raises(ValueError, match=r"handle_targets: expected shape \(2, 3\)"):
        arap_deform(v, f, movable, handles, np.zeros((3, 3)))
    v_bad = v.copy()
    v_bad[f[0, 1]] = v_bad[f[0, 0]]  # collapse one triangle
    with pytest.raises(ValueError, match="degenerate triangles"):
        ArapSolver(v_bad, f, np.ones(len(v), bool), handles)
    with pytest.raises(ValueError, match="singular"):
        ArapSolver(v, f, np.ones(len(v), bool), [])  # nothing anchors the mesh
