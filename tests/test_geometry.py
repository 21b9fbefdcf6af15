"""mcd.geometry: meshes, ray casting, nearest neighbours, inside tests, DBSCAN, Procrustes."""
from collections import deque

import numpy as np
import open3d as o3d
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from mcd import geometry as g


def _plane(z, half=5.0):
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def _box(lo, hi):
    m = trimesh.creation.box(bounds=np.array([lo, hi], dtype=float))
    return np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64)


# ----------------------------------------------------------------------------- mesh
def test_clean_mesh_removes_duplicates_and_degenerates():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0],
                  [1, 0, 0],          # 4: duplicate of 1
                  [2, 0, 0],          # 5: collinear with 0, 1
                  [9, 9, 9]], float)  # 6: unreferenced
    f = np.array([[0, 1, 2],   # kept
                  [1, 3, 2],   # kept
                  [0, 4, 2],   # duplicate of face 0 after merging 4 -> 1
                  [2, 1, 0],   # duplicate with opposite orientation
                  [0, 1, 5],   # zero area (collinear)
                  [0, 0, 3]])  # repeated index
    r = g.clean_mesh(v, f)
    assert (r.n_merged_vertices, r.n_degenerate_faces, r.n_duplicate_faces) == (1, 2, 2)
    assert r.n_unreferenced_vertices == 2  # 5 (only in a dropped face) and 6
    np.testing.assert_array_equal(r.face_source, [0, 1])
    np.testing.assert_array_equal(r.vertices[r.faces], v[f[[0, 1]]])
    assert r.vertex_map[4] == r.vertex_map[1] and r.vertex_map[6] == -1
    np.testing.assert_array_equal(r.vertices, v[r.vertex_source])
    back = r.to_input_vertices(r.vertices + 1.0, v)
    np.testing.assert_array_equal(back[[0, 1, 4]], v[[0, 1, 4]] + 1.0)
    np.testing.assert_array_equal(back[6], v[6])


def test_clean_mesh_keeps_a_clean_mesh():
    m = trimesh.creation.icosphere(subdivisions=2)
    r = g.clean_mesh(m.vertices, m.faces)
    np.testing.assert_array_equal(r.faces, m.faces)
    np.testing.assert_array_equal(r.vertex_map, np.arange(len(m.vertices)))


def test_k_ring_matches_bfs():
    m = trimesh.creation.icosphere(subdivisions=2)
    f = np.asarray(m.faces)
    n = len(m.vertices)
    nbrs = [set() for _ in range(n)]
    for a, b in g.edges(f):
        nbrs[a].add(b)
        nbrs[b].add(a)
    rng = np.random.default_rng(0)
    seed = np.zeros(n, bool)
    seed[rng.choice(n, 3, replace=False)] = True
    for k in (0, 1, 2, 4):
        dist = np.full(n, np.inf)
        q = deque(np.flatnonzero(seed))
        dist[seed] = 0
        while q:
            i = q.popleft()
            for j in nbrs[i]:
                if dist[j] == np.inf:
                    dist[j] = dist[i] + 1
                    q.append(j)
        np.testing.assert_array_equal(g.k_ring(f, seed, k), dist <= k)
    adj = g.vertex_adjacency(f, n)
    np.testing.assert_array_equal(g.k_ring(f, seed, 3, adjacency=adj), g.k_ring(f, seed, 3))
    with pytest.raises(ValueError, match="seed_mask"):
        g.k_ring(f, np.zeros(n, int), 1)


def test_edges_closed_and_subdivide():
    m = trimesh.creation.icosphere(subdivisions=1)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    e = g.edges(f)
    assert len(e) == 3 * len(f) // 2 and g.is_closed(f)
    assert not g.is_closed(f[1:]) and len(g.boundary_edges(f[1:])) == 3
    s = g.subdivide(v, f, iterations=2)
    assert len(s.faces) == 16 * len(f) and g.is_closed(s.faces)
    np.testing.assert_array_equal(s.vertices[: len(v)], v)
    area = lambda vv, ff: trimesh.Trimesh(vv, ff, process=False).area  # noqa: E731
    np.testing.assert_allclose(area(s.vertices, s.faces), area(v, f), rtol=1e-12)  # planar refinement


def test_vertex_normals_numpy_torch():
    m = trimesh.creation.icosphere(subdivisions=3)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    n = g.vertex_normals(v, f)
    assert np.einsum("ij,ij->i", n, v / np.linalg.norm(v, axis=1, keepdims=True)).min() > 0.999
    vt = torch.tensor(v, requires_grad=True)
    nt = g.vertex_normals(vt, torch.tensor(f))
    np.testing.assert_allclose(nt.detach().numpy(), n, atol=1e-12)
    nt[:, 0].sum().backward()
    assert torch.isfinite(vt.grad).all()
    nb = g.vertex_normals(np.stack([v, 2 * v]), f)  # batched
    np.testing.assert_allclose(nb[1], n, atol=1e-12)
    fn = g.face_normals(v, f)
    np.testing.assert_allclose(fn, np.asarray(m.face_normals), atol=1e-12)


# ----------------------------------------------------------------------------- raycast
def test_multi_hit_raycast_two_layers_in_depth_order():
    v1, f1 = _plane(1.0)
    v2, f2 = _plane(2.0)
    v = np.r_[v2, v1]  # the far layer first, so input order is not depth order
    f = np.r_[f2, f1 + 4]
    rng = np.random.default_rng(0)
    d = np.c_[rng.uniform(-0.5, 0.5, (50, 2)), np.ones(50)]
    d = np.r_[d, [[0.0, 0.0, -1.0]]]  # pointing away: no hit
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rc = g.MeshRaycaster(v, f)
    hits = rc.all_hits(np.zeros(3), d)
    np.testing.assert_array_equal(hits.counts, [2] * 50 + [0])
    t = hits.t.reshape(50, 2)
    np.testing.assert_allclose(t[:, 0], 1.0 / d[:50, 2], rtol=1e-6)  # closed form
    np.testing.assert_allclose(t[:, 1], 2.0 / d[:50, 2], rtol=1e-6)
    np.testing.assert_allclose(hits.points[:, 2].reshape(50, 2), [[1.0, 2.0]] * 50, atol=1e-6)
    layer = hits.face_ids.reshape(50, 2)
    assert set(layer[:, 0]) <= {2, 3} and set(layer[:, 1]) <= {0, 1}  # near faces first
    np.testing.assert_array_equal(hits.ray_ids, np.repeat(np.arange(50), 2))
    fh = g.first_hit(hits)
    fh2 = rc.first_hit(np.zeros(3), d)
    np.testing.assert_array_equal(fh.hit, fh2.hit)
    np.testing.assert_allclose(fh.points[fh.hit], fh2.points[fh2.hit], atol=1e-6)
    assert not fh.hit[-1] and fh.face_ids[-1] == -1 and np.isinf(fh.t[-1])
    near = rc.all_hits(np.zeros(3), d[:50], t_max=1.5)
    np.testing.assert_array_equal(near.counts, 1)
    with pytest.raises(ValueError, match="directions"):
        rc.all_hits(np.zeros(3), d[:, :2])


# ----------------------------------------------------------------------------- nearest
def test_point_index_and_surface_index():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(500, 3))
    q = rng.normal(size=(40, 3))
    idx = g.PointIndex(pts)
    r = idx.query(q)
    brute = np.linalg.norm(q[:, None] - pts[None], axis=-1)
    np.testing.assert_array_equal(r.indices, brute.argmin(1))
    np.testing.assert_allclose(r.distances, brute.min(1))
    r3 = idx.query(torch.tensor(q), k=3)
    assert r3.indices.shape == (40, 3)
    v, f = _box([0, 0, 0], [1, 1, 1])
    si = g.SurfaceIndex(v, f)
    qs = np.array([[0.5, 0.5, 1.3], [0.2, 0.5, 0.5], [1.5, 1.5, 0.5]])
    sp = si.closest(qs)
    np.testing.assert_allclose(sp.points, [[0.5, 0.5, 1.0], [0.0, 0.5, 0.5], [1.0, 1.0, 0.5]], atol=1e-6)
    np.testing.assert_allclose(sp.distances, [0.3, 0.2, np.sqrt(0.5)], atol=1e-6)
    np.testing.assert_allclose(sp.face_normals[:2], [[0, 0, 1], [-1, 0, 0]], atol=1e-6)


# ----------------------------------------------------------------------------- inside
def test_inside_box_closed_form_and_sphere_half_inside():
    v, f = _box([-1, -1, -2], [1, 1, 0])
    rng = np.random.default_rng(2)
    q = rng.uniform(-1.5, 1.5, size=(2000, 3)) + [0, 0, -1]
    truth = (np.abs(q[:, :2]) < 1).all(1) & (q[:, 2] > -2) & (q[:, 2] < 0)
    index = g.InsideIndex(v, f)
    np.testing.assert_array_equal(index.contains(q), truth)
    sd = index.signed_distance(q)
    d_in = np.minimum.reduce([1 - np.abs(q[:, 0]), 1 - np.abs(q[:, 1]), -q[:, 2], q[:, 2] + 2])
    np.testing.assert_allclose(sd[truth], -d_in[truth], atol=1e-5)
    # a sphere centred on the top face: half of its (uniform) surface samples are inside
    s = rng.normal(size=(20000, 3))
    s = 0.4 * s / np.linalg.norm(s, axis=1, keepdims=True)
    frac = g.inside_mask(v, f, s).mean()
    assert abs(frac - 0.5) < 0.01


def test_inside_union_of_overlapping_parts():
    va, fa = _box([0, 0, 0], [2, 1, 1])
    vb, fb = _box([1, 0, 0], [3, 1, 1])  # overlaps a on x in [1, 2]
    v, f = np.r_[va, vb], np.r_[fa, fb + len(va)]
    parts = np.r_[np.zeros(len(va), int), np.ones(len(vb), int)]
    q = np.array([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5], [2.5, 0.5, 0.5], [3.5, 0.5, 0.5]])
    np.testing.assert_array_equal(g.inside_mask(v, f, q, part_ids=parts), [True, True, True, False])
    with pytest.raises(ValueError, match="not closed"):
        g.InsideIndex(va, fa[1:])


# ----------------------------------------------------------------------------- DBSCAN
def _blobs(rng):
    near = rng.normal([0.0, 0.0, 2.0], 0.02, size=(300, 3))
    far = rng.normal([0.3, 0.0, 3.5], 0.02, size=(300, 3))
    outlier = rng.normal([-0.4, 0.2, 1.2], 0.01, size=(15, 3))  # small cluster in front
    noise = rng.uniform([-1, -1, 1], [1, 1, 4], size=(30, 3))
    return np.r_[near, far, outlier, noise]


def test_dbscan_matches_open3d_partition():
    pts = _blobs(np.random.default_rng(3))
    ours = g.dbscan(pts, eps=0.03, min_points=10)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    ref = np.asarray(pc.cluster_dbscan(eps=0.03, min_points=10))
    assert ((ours == -1) == (ref == -1)).all()
    # same partition up to label names
    pairs = {(a, b) for a, b in zip(ours[ours >= 0], ref[ref >= 0])}
    assert len(pairs) == len(set(ours[ours >= 0])) == len(set(ref[ref >= 0]))


# ----------------------------------------------------------------------------- Procrustes
def test_similarity_procrustes_recovers_transform():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(4, 30, 3))
    R = Rotation.random(4, random_state=6).as_matrix()
    s = rng.uniform(0.5, 2.0, size=4)
    t = rng.normal(size=(4, 3))
    y = s[:, None, None] * np.einsum("bij,bpj->bpi", R, x) + t[:, None]
    r = g.similarity_procrustes(x, y)
    np.testing.assert_allclose(r.aligned, y, atol=1e-10)
    np.testing.assert_allclose(r.scale, s, rtol=1e-10)
    np.testing.assert_allclose(r.R, R, atol=1e-10)
    rt = g.similarity_procrustes(torch.tensor(x, dtype=torch.float32), torch.tensor(y, dtype=torch.float32))
    assert rt.aligned.dtype == torch.float32
    np.testing.assert_allclose(rt.aligned.numpy(), y, atol=1e-4)
    # a mirrored target: the best proper rotation, never a reflection
    mirrored = g.similarity_procrustes(x[0], x[0] * [1, 1, -1])
    assert np.linalg.det(mirrored.R) > 0
    with pytest.raises(ValueError, match="degenerate"):
        g.similarity_procrustes(np.ones((5, 3)), x[0, :5])
