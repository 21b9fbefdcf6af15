"""Real-scan scene meshes (issue 21 section 3): repaired once at input, for every stage and the evaluator."""
import dataclasses
import io
import warnings

import numpy as np
import open3d as o3d
import pytest
import trimesh

from mcd.geometry.mesh import is_closed
from mcd.io import SceneMesh
from mcd.pipeline import FitConfig, fit_sequence
from mcd.stages.config import AnnealStep, Stage1Config
from mcd.stages.scene_repair import SceneRepairWarning, repair_scene
from mcd.stages.stage2_config import Stage2Config
from mcd.stages.stage3_config import Stage3Config
from tests.fixtures import box_scene, seated_sequence
from validation.evaluate import _Pool, score_sequence

SEAT = 1  # the soft seat's part id (and label) in box_scene
N_DUPLICATED, N_DEGENERATE, N_DUPLICATE_FACES = 3, 2, 2


def scan_scene(scene: SceneMesh, fin: bool) -> tuple[SceneMesh, np.ndarray]:
    """``scene`` with scan defects on its soft seat, written and read back as a PLY by trimesh.

    Three faces use copies of a seat vertex (cracks), two zero-area faces (a collinear one, one with a
    repeated corner), two duplicated faces (one reversed) and, with ``fin``, a flap on a seat edge (that
    edge then joins three faces). Returns the scene and (3, 2) (copy, original) vertex ids.
    """
    v, f = scene.vertices.copy(), scene.faces.copy()
    n = len(v)
    seat_faces = np.flatnonzero(scene.part_ids[f[:, 0]] == SEAT)
    copied = f[seat_faces[[10, 40, 70]], 0].copy()
    f[seat_faces[[10, 40, 70]], 0] = n + np.arange(3)
    a, b = f[seat_faces[100], :2]
    c, d = f[seat_faces[5], :2]
    v = np.concatenate([v, v[copied], [0.5 * (v[a] + v[b])], [0.5 * (v[c] + v[d]) + [0.0, 0.0, 0.05]]])
    extra = [[a, n + 3, b], [a, a, b], f[seat_faces[20]], f[seat_faces[30]][::-1]] + ([[c, d, n + 4]] if fin else [])
    f = np.concatenate([f, np.asarray(extra)])
    ply = trimesh.Trimesh(v, f, process=False).export(file_type="ply")
    mesh = trimesh.load(io.BytesIO(ply), file_type="ply", process=False)

    def grow(x, value):
        return np.concatenate([x, np.full(5, value, x.dtype)])

    out = SceneMesh(vertices=np.asarray(mesh.vertices, np.float64), faces=np.asarray(mesh.faces, np.int64),
                    labels=grow(scene.labels, SEAT), label_names=scene.label_names,
                    deformable=grow(scene.deformable, True), part_ids=grow(scene.part_ids, SEAT))
    return out, np.stack([n + np.arange(3), copied], axis=1)


def o3d_nonmanifold_edges(scene: SceneMesh) -> int:
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(scene.vertices),
                                     o3d.utility.Vector3iVector(scene.faces.astype(np.int32)))
    return len(np.asarray(mesh.get_non_manifold_edges(allow_boundary_edges=True)))


def test_the_repair_counts_the_defects_built_in_and_keeps_the_vertices():
    scan, copies = scan_scene(box_scene(), fin=True)
    with pytest.warns(SceneRepairWarning, match=r"scan: .*3 duplicated vertices merged; 2 degenerate faces dropped; "
                      r"2 duplicate faces dropped; deformable part seat \(part 1\) has 1 non-manifold"):
        rep = repair_scene(scan, "scan")
    assert (rep.n_merged_vertices, rep.n_degenerate_faces, rep.n_duplicate_faces) == (
        N_DUPLICATED, N_DEGENERATE, N_DUPLICATE_FACES)
    assert rep.n_nonmanifold_edges == 1 == o3d_nonmanifold_edges(rep.scene)
    assert rep.rigid_parts == ("seat (part 1)",) and rep.open_parts == (SEAT,) and not rep.part_ids_recomputed
    out = rep.scene
    assert out.vertices is scan.vertices and len(out.faces) == len(scan.faces) - N_DEGENERATE - N_DUPLICATE_FACES
    assert not np.isin(copies[:, 0], out.faces).any()  # the copies' faces use the originals now
    assert not out.deformable[out.part_ids == SEAT].any() and np.array_equal(out.labels, scan.labels)
    assert rep.counts()["rigid_parts"] == ["seat (part 1)"]


def test_a_scan_with_cracks_only_keeps_its_seat_soft_and_closed():
    scan, _ = scan_scene(box_scene(), fin=False)
    with pytest.warns(SceneRepairWarning, match="3 duplicated vertices merged"):
        rep = repair_scene(scan, "scan")
    assert rep.n_nonmanifold_edges == 0 == o3d_nonmanifold_edges(rep.scene) and rep.rigid_parts == ()
    assert rep.open_parts == () and np.array_equal(rep.scene.deformable, scan.deformable)
    seat = rep.scene.faces[rep.scene.part_ids[rep.scene.faces[:, 0]] == SEAT]
    assert is_closed(seat) and not is_closed(scan.faces[scan.part_ids[scan.faces[:, 0]] == SEAT])


def test_a_clean_scene_comes_back_as_it_was():
    scene = box_scene()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rep = repair_scene(scene, "clean")
    assert rep.scene is scene and rep.counts() == {
        "merged_vertices": 0, "degenerate_faces": 0, "duplicate_faces": 0, "nonmanifold_edges": 0,
        "rigid_parts": [], "part_ids_recomputed": False}
    assert rep.open_parts == ()


def test_touching_parts_are_not_merged_and_a_face_joining_parts_recomputes_them():
    scene = box_scene()
    seat_v = np.flatnonzero(scene.part_ids == SEAT)
    # A floor vertex exactly under a seat vertex: coincident, but of another part, so kept apart.
    touching = dataclasses.replace(scene, vertices=scene.vertices.copy())
    floor_top = np.flatnonzero((scene.part_ids == 0) & np.isclose(scene.vertices[:, 2], 0.0))
    seat_bottom = seat_v[np.isclose(scene.vertices[seat_v, 2], 0.0)]
    gap = np.linalg.norm(scene.vertices[floor_top][:, None] - scene.vertices[seat_bottom][None], axis=2)
    i, j = np.unravel_index(np.argmin(gap), gap.shape)
    touching.vertices[floor_top[i]] = scene.vertices[seat_bottom[j]]
    assert repair_scene(touching, "touching").scene is touching
    joined = dataclasses.replace(scene, part_ids=scene.part_ids.copy())
    joined.part_ids[seat_v[0]] = 0
    with pytest.warns(SceneRepairWarning, match="part_ids recomputed"):
        rep = repair_scene(joined, "joined")
    assert rep.part_ids_recomputed and np.array_equal(rep.scene.part_ids, scene.part_ids)


def test_repair_input_errors_name_what_was_expected():
    scene = box_scene()
    with pytest.raises(TypeError, match="where: expected a SceneMesh"):
        repair_scene(scene.vertices, "where")
    with pytest.raises(ValueError, match=r"where: scene.part_ids: expected shape \(\d+,\)"):
        repair_scene(dataclasses.replace(scene, part_ids=scene.part_ids[:-1]), "where")


def _scan_sequence(fin: bool):
    seq = seated_sequence(T=2, width=160, height=120, name="scan")
    scan, copies = scan_scene(seq.scene, fin=fin)
    gt = dataclasses.replace(seq.gt, scene_vertices=np.repeat(scan.vertices[None], 2, 0).astype(np.float32),
                             scene_contact=np.zeros((2, len(scan.vertices)), bool))
    return dataclasses.replace(seq, scene=scan, gt=gt), copies


QUICK = FitConfig(stage1=Stage1Config(anneal=(AnnealStep(pose_prior_weight=5.0, shape_prior_weight=5.0,
                                                         hyperbend_weight=1.0, iterations=3),),
                                      camera_iterations=3, shape_iterations=2),
                  stage2=Stage2Config(transl_iterations=3, full_iterations=2, rescale_iterations=2),
                  stage3=Stage3Config(iterations=2, arap_every=1))


def test_mcd_full_fits_and_evaluate_scores_a_scan_with_every_defect():
    seq, _ = _scan_sequence(fin=True)
    with pytest.warns(SceneRepairWarning, match=r"seat \(part 1\) has 1 non-manifold edges .* rigid"):
        result = fit_sequence(seq, "mcd_full", QUICK)
    assert np.isfinite(result.scene_vertices).all()
    pool = _Pool()
    with pytest.warns(SceneRepairWarning, match=r"open scene parts left out of non-collision.*seat \(part 1\)"):
        score_sequence(seq, result, pool)
    row = pool.summary(with_gt=True)
    assert np.isfinite(row["pje_mm"]) and 0.0 <= row["non_collision_pct"] <= 100.0


def test_merged_vertices_follow_their_survivor_in_the_deformed_scene():
    seq, copies = _scan_sequence(fin=False)
    with pytest.warns(SceneRepairWarning, match="3 duplicated vertices merged"):
        result = fit_sequence(seq, "mcd_full", QUICK)
    w2c = seq.camera.world_to_camera
    moved = np.linalg.norm(result.scene_vertices - (seq.scene.vertices @ w2c[:3, :3].T + w2c[:3, 3]), axis=2)
    assert moved[:, copies[:, 1]].max() > 1e-4  # the seat deformed where the copies are
    assert np.array_equal(result.scene_vertices[:, copies[:, 0]], result.scene_vertices[:, copies[:, 1]])
