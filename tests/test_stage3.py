"""Stage 3 (mcd.stages.deformable, controls, stage3): deformable parts, movable area, control
selection, the E3 energy and the alternation with ARAP. ARAP itself is tested in test_arap.py."""
import dataclasses

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.distance import cdist
from scipy.spatial.transform import Rotation

from mcd.body import load_body_model
from mcd.camera import project_points
from mcd.geometry import InsideIndex, PointIndex, SurfaceIndex, k_ring, subdivide, vertex_normals
from mcd.io.structures import SceneMesh
from mcd.stages.controls import movable_area, nearest_vertices, select_controls, supported_vertices
from mcd.stages.deformable import LabelSegmenter, deformable_mask
from mcd.stages.raycast_contacts import FrameHits
from mcd.stages.stage2_result import Stage2Result, Stage2Timings
from mcd.stages.stage2_config import Stage2Config
from mcd.stages.stage3 import Stage3Problem, run_stage3
from mcd.stages.stage3_result import TERMS
from mcd.stages.stage3_config import Stage3Config

# Camera looking along world +y from 2.5 m in front of the body; world z up.
R_CW = Rotation.from_rotvec([np.pi / 2, 0.0, 0.0]).as_matrix()
T_CW = -R_CW @ np.array([0.0, -2.5, 0.0])
K = np.array([[1000.0, 0.0, 319.5], [0.0, 1000.0, 239.5], [0.0, 0.0, 1.0]])
#: The paper's control tests: opposed normals (cosine below -0.8), no margin, targets on the body vertices.
PAPER = {"normal_dot_max": -0.8, "collision_margin": 0.0, "target_offset": 0.0, "target": "body_vertex"}


@pytest.fixture(scope="module")
def body():
    return load_body_model("anny", "low")


def _box(lo, hi, iterations):
    m = trimesh.creation.box(bounds=np.array([lo, hi], dtype=float))
    sub = subdivide(np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64), iterations)
    return sub.vertices, sub.faces


def _scene(parts, names, soft):
    """SceneMesh (camera frame) from world-frame closed parts [(vertices, faces)]."""
    vs, fs, labels, off = [], [], [], 0
    for i, (v, f) in enumerate(parts):
        vs.append(v)
        fs.append(f + off)
        labels.append(np.full(len(v), i, np.int32))
        off += len(v)
    labels = np.concatenate(labels)
    return SceneMesh(vertices=np.concatenate(vs) @ R_CW.T + T_CW, faces=np.concatenate(fs), labels=labels,
                     label_names=names, deformable=np.isin(labels, soft), part_ids=labels.copy())


def _seated(body, depth=0.03, lift=0.0, frames=1):
    """A seated low-res body sunk ``depth`` into a soft box seat, its soles 1 cm into a rigid floor.

    Returns (scene_cam, params (T, ...), keypoints (T, 25, 3), contact_probs (T, V)); frame t is
    lifted by t * lift (m) above the first.
    """
    p = body.default_params(1)
    hips = body.pose_index(["upperleg01.L", "upperleg01.R"])
    knees = body.pose_index(["lowerleg01.L", "lowerleg01.R"])
    p.pose[0, hips, 0] = -1.45
    p.pose[0, knees, 0] = 1.5
    v = body(p).vertices[0].detach().double().numpy()
    under = (np.abs(v[:, 0]) < 0.3) & (v[:, 1] > -0.25) & (v[:, 1] < 0.18)
    top = v[under, 2].min() + depth
    floor = v[:, 2].min() + 0.01
    scene = _scene([_box([-0.35, -0.27, top - 0.15], [0.35, 0.20, top], 5),
                    _box([-0.6, -0.8, floor - 0.1], [0.6, 0.3, floor], 3)], ["seat_cushion", "floor"], [0])
    dt = p.pose.dtype
    up_cam = R_CW @ np.array([0.0, 0.0, 1.0])
    transl = torch.tensor(np.stack([T_CW + t * lift * up_cam for t in range(frames)]), dtype=dt)
    params = p.index([0] * frames).replace(
        global_orient=torch.tensor([[np.pi / 2, 0.0, 0.0]] * frames, dtype=dt), transl=transl)
    out = body(params)
    uv = project_points(out.keypoints.detach(), torch.as_tensor(K, dtype=dt))
    keypoints = torch.cat([uv, torch.ones_like(uv[..., :1])], -1)
    inside = InsideIndex(scene.vertices, scene.faces, part_ids=scene.part_ids)
    probs = np.stack([(inside.signed_distance(x) < 0.01).astype(float) for x in out.vertices.detach().numpy()])
    return scene, params, keypoints, probs


def _outside_fraction(scene, scene_vertices, body_vertices, part):
    """Fraction of body vertices outside one part of the scene (the non-collision score of that part)."""
    faces = scene.faces[scene.labels[scene.faces[:, 0]] == part]
    return 1.0 - InsideIndex(scene_vertices, faces).contains(body_vertices).mean()


# ----------------------------------------------------------------------------- deformable parts
def test_label_segmenter_flags_and_patterns():
    v, f = _box([0, 0, 0], [1, 1, 1], 0)
    scene = SceneMesh(vertices=v, faces=f, labels=np.array([0, 0, 1, 1, 2, 2, 0, 1], np.int32),
                      label_names=["floor", "Sofa_Seat", "bed_mattress"],
                      deformable=np.array([0, 0, 1, 1, 0, 0, 0, 1], bool), part_ids=np.zeros(8, np.int32))
    np.testing.assert_array_equal(deformable_mask(scene), scene.deformable)
    by_name = LabelSegmenter(("sofa_*", "bed*")).deformable_mask(scene)
    np.testing.assert_array_equal(by_name, scene.labels > 0)
    with pytest.raises(TypeError, match="tuple of label patterns"):
        LabelSegmenter("sofa")

    class Broken:
        def deformable_mask(self, scene):
            return np.ones(3, bool)

    with pytest.raises(ValueError, match=r"expected a \(8,\) bool array"):
        deformable_mask(scene, Broken())


# ----------------------------------------------------------------------------- movable area and controls
def _slab(iterations=5):
    """A closed soft slab, top face z = 0 over [-0.5, 0.5]^2 (about 3 cm edges), 10 cm thick."""
    return _box([-0.5, -0.5, -0.1], [0.5, 0.5, 0.0], iterations)


def test_movable_area_is_grown_nearest_vertices_on_deformable_parts():
    v, f = _slab()
    body = np.array([[0.0, 0.0, 0.02], [0.2, 0.1, 0.05], [0.3, -0.3, 0.5]])  # the last is too far
    soft = v[:, 0] < 0.15
    area = movable_area(body, PointIndex(v), f, soft, k=2, radius=0.1)
    seeds = np.zeros(len(v), bool)
    d = cdist(body, v)
    near = d.min(1) <= 0.1
    seeds[d.argmin(1)[near]] = True
    np.testing.assert_array_equal(area.seeds, seeds)
    np.testing.assert_array_equal(area.mask, k_ring(f, seeds, 2) & soft)
    assert area.n_unanchored == 0 and area.mask.any() and not area.mask[~soft].any()
    # A whole closed soft part covered by the area has nothing holding it: it stays fixed.
    cover = movable_area(v, PointIndex(v), f, np.ones(len(v), bool), k=1, radius=0.1)
    assert cover.n_movable == 0 and cover.n_unanchored == len(v)


def test_a_soft_slab_on_a_rigid_floor_is_held_by_its_base():
    slab_v, slab_f = _slab()
    floor_v, floor_f = _box([-1.0, -1.0, -0.3], [1.0, 1.0, -0.1 - 0.004], 1)  # 4 mm under the slab
    v = np.concatenate([slab_v, floor_v])
    f = np.concatenate([slab_f, floor_f + len(slab_v)])
    soft = np.arange(len(v)) < len(slab_v)
    base = soft & (v[:, 2] < -0.1 + 1e-9)
    np.testing.assert_array_equal(supported_vertices(v, f, soft, 0.005), base)
    assert not supported_vertices(v, f, soft, 0.003).any()
    # An area over the whole slab is anchored by the base and moves everything else.
    area = movable_area(slab_v, PointIndex(v), f, soft, k=50, radius=0.1, supported=base)
    np.testing.assert_array_equal(area.mask, soft & ~base)
    assert area.n_unanchored == 0
    free = movable_area(slab_v, PointIndex(v), f, soft, k=50, radius=0.1)
    assert free.n_movable == 0 and free.n_unanchored == soft.sum()
    with pytest.raises(ValueError, match="distance: expected >= 0"):
        supported_vertices(v, f, soft, -1.0)


def test_control_selection_on_a_blob_pushed_into_a_slab():
    v, f = _slab()
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    b = np.asarray(sphere.vertices) + [0.01, -0.02, 0.1 - 0.015]  # 1.5 cm into the slab
    bn = vertex_normals(b, np.asarray(sphere.faces))
    contact = b[:, 2] < 0.01
    sn = vertex_normals(v, f)
    movable = movable_area(b, PointIndex(v), f, np.ones(len(v), bool), k=3).mask
    near = nearest_vertices(b, PointIndex(v), 0.1)
    sel = select_controls(b, bn, contact, v, sn, movable, near, **PAPER)

    # Oracle: every penetrating vertex is a contact and faces down (cap angle acos(0.85) < acos(0.8)).
    penetrating = b[:, 2] < 0.0
    assert (bn[penetrating, 2] < -0.8).all() and contact[penetrating].all()
    d = cdist(b[penetrating], v)
    np.testing.assert_array_equal(sel.scene_ids, np.unique(d.argmin(1)))
    np.testing.assert_array_equal(sel.candidate, penetrating)
    # Each target is the body vertex nearest to its control among those that chose it.
    pen_ids = np.flatnonzero(penetrating)
    for c, target, bid in zip(sel.scene_ids, sel.targets, sel.body_ids):
        chose = pen_ids[d.argmin(1) == c]
        assert bid == chose[np.argmin(np.linalg.norm(b[chose] - v[c], axis=1))]
        np.testing.assert_array_equal(target, b[bid])
    offset = select_controls(b, bn, contact, v, sn, movable, near, **{**PAPER, "target_offset": 0.002})
    np.testing.assert_allclose(offset.targets, sel.targets + 0.002 * bn[sel.body_ids])
    # "normal": each control moves along its own normal (straight down here) to its body vertex's depth.
    along = select_controls(b, bn, contact, v, sn, movable, near,
                            **{**PAPER, "target_offset": 0.002, "target": "normal"})
    np.testing.assert_array_equal(along.scene_ids, sel.scene_ids)
    n_c = sn[sel.scene_ids]
    depth = np.einsum("ij,ij->i", b[sel.body_ids] - v[sel.scene_ids], n_c) - 0.002
    np.testing.assert_allclose(along.targets, v[sel.scene_ids] + depth[:, None] * n_c, atol=1e-12)
    np.testing.assert_allclose(np.cross(along.targets - v[sel.scene_ids], n_c), 0.0, atol=1e-12)

    # Test by test: no contact, not colliding (lifted above), rigid slab -> no controls.
    assert select_controls(b, bn, np.zeros(len(b), bool), v, sn, movable, near, **PAPER).n_controls == 0
    lifted = b + [0.0, 0.0, 0.02]
    assert select_controls(lifted, bn, contact, v, sn, movable, nearest_vertices(lifted, PointIndex(v), 0.1),
                           **PAPER).n_controls == 0
    assert select_controls(b, bn, contact, v, sn, np.zeros(len(v), bool), near, **PAPER).n_controls == 0
    # Normals not opposed: a vertex facing sideways is rejected even when it collides.
    side = bn.copy()
    side[:, 2] = 0.0
    assert select_controls(b, side, contact, v, sn, movable, near, **PAPER).n_controls == 0


# ----------------------------------------------------------------------------- energy
def _hits(body, params, probs, scene, offset=(0.0, 0.0, 0.0), every=4):
    """Ray hits of every ``every``-th contact vertex: its closest scene point (+ offset, camera frame)."""
    verts = body(params).vertices.detach().double().numpy()
    surf = SurfaceIndex(scene.vertices, scene.faces)
    hits = []
    for t in range(len(verts)):
        ids = np.flatnonzero(probs[t])[::every]
        sp = surf.closest(verts[t, ids])
        hits.append(FrameHits(points=sp.points + offset, face_ids=sp.face_ids, vertex_ids=ids,
                              pixels=np.zeros((len(ids), 2)), depth_ratio=np.ones(len(ids)),
                              through_gap=np.zeros(len(ids), bool), status="ok", counts={}))
    return hits


@pytest.mark.slow
def test_every_term_is_in_the_optimised_loss(body):
    scene, params, keypoints, probs = _seated(body, frames=2)
    params.transl[1] += torch.tensor([0.01, -0.005, 0.0])  # temporal terms non-zero
    params.global_orient[1, 1] += 0.02
    params.pose[1] += 0.01
    keypoints = keypoints + torch.tensor([4.0, -3.0, 0.0])  # reprojection off its optimum
    hits = _hits(body, params, probs, scene, offset=[0.0, 0.0, 0.01])
    weights = {
        "reprojection": ["reprojection_weight"], "obs": ["obs_weight"], "un": ["un_weight"], "pen": ["pen_weight"],
        "temporal_transl": ["temporal_transl_weight"], "temporal_orient": ["temporal_orient_weight"],
        "temporal_pose": ["temporal_pose_weight"],
        "prior": ["joint_limit_weight", "pose_prior_weight", "shape_prior_weight"],
    }
    assert set(weights) == set(TERMS[:-1])

    def gradient(cfg3, cfg2):
        pb = Stage3Problem(params, keypoints, probs, scene, K, None, body, cfg3, cfg2, hits)
        var = pb.variables()
        pb.update_scene(var)
        terms = pb.terms(var)
        # What the optimiser steps on: the per-frame terms of each chunk plus the temporal ones.
        chunk = sum(x.sum() for x in pb.chunk_terms(var, 0, pb.T).values())
        loss = chunk + sum(x.sum() for x in pb.temporal_terms(var).values())
        assert float(loss) == pytest.approx(float(terms["total"].sum()), rel=1e-5)
        loss.backward()
        return torch.cat([g.flatten() for g in var.grads()]), {k: v.detach() for k, v in terms.items()}

    cfg3, cfg2 = Stage3Config(), Stage2Config()
    full, terms = gradient(cfg3, cfg2)
    for name, fields in weights.items():
        assert float(terms[name].sum()) > 0, name
        zero = {f: 0.0 for f in fields}
        cfg3_zero = (dataclasses.replace(cfg3, **zero) if name == "pen"
                     else dataclasses.replace(cfg3, energy=dataclasses.replace(cfg3.energy, **zero)))
        g, _ = gradient(cfg3_zero, cfg2)
        assert (g - full).norm() > 1e-6 * full.norm(), f"{name} does not change the gradient"


def test_ray_hits_move_with_their_triangles(body):
    scene, params, keypoints, probs = _seated(body, depth=0.03, frames=2)
    hits = _hits(body, params, probs, scene, every=1)
    hits[1] = dataclasses.replace(hits[1], status="no_hits")
    pb = Stage3Problem(params, keypoints, probs, scene, K, None, body, hits=hits)
    pb.update_scene(pb.variables())
    sv = pb.scene_vertices()[0]
    target = pb.obs_target[0].double().numpy()
    moved = np.linalg.norm(target - hits[0].points, axis=1) > 1e-9
    # Hits on the dent follow it and stay on the deformed surface; the others are kept bitwise.
    assert moved.sum() > 10 and np.linalg.norm(target - hits[0].points, axis=1).max() > 0.01
    np.testing.assert_allclose(SurfaceIndex(sv, scene.faces).closest(target).distances, 0.0, atol=1e-6)
    np.testing.assert_array_equal(target[~moved], hits[0].points[~moved])
    # A Stage-2 fallback frame has neither E_obs nor E_un, as in Stage 2.
    assert pb.obs_target[1] is None and len(pb.un_ids[1]) == 0 and len(pb.un_ids[0]) == 0
    rest = Stage3Problem(params, keypoints, probs, scene, K, None, body, Stage3Config(obs_on_deformed=False), hits=hits)
    rest.update_scene(rest.variables())
    np.testing.assert_array_equal(rest.obs_target[0].double().numpy(), hits[0].points)
    s2 = Stage2Result(params=params, hits=hits, fallback=np.array([False, True]), flags=["ok", "no_hits"],
                      losses={}, history={}, timings=Stage2Timings(0.0, 0.0, 0.0, 0.0, 0.0, 2))
    res = run_stage3(s2, keypoints, probs, scene, K, None, body, Stage3Config(iterations=1))
    assert res.flags[1] == ["stage2_fallback"] and res.flags[0] == []
    with pytest.raises(ValueError, match="pass None with a Stage2Result"):
        run_stage3(s2, keypoints, probs, scene, K, None, body, hits=hits)
    # A sequence Stage 2 placed nowhere is left as it came, though its bodies sink 3 cm into the seat.
    unplaced = dataclasses.replace(s2, hits=[dataclasses.replace(h, status="no_hits") for h in hits],
                                   fallback=np.array([True, True]), flags=["no_hits", "no_hits"])
    res = run_stage3(unplaced, keypoints, probs, scene, K, None, body, Stage3Config(iterations=3))
    for name in ("pose", "global_orient", "transl"):
        assert torch.equal(getattr(res.params, name), getattr(params, name))
    np.testing.assert_array_equal(res.scene_vertices, np.broadcast_to(scene.vertices, res.scene_vertices.shape))
    assert res.flags == [["no_deformable_contact", "stage2_fallback"]] * 2


# ----------------------------------------------------------------------------- the alternation
@pytest.mark.slow
def test_seated_body_deforms_the_seat_and_stops_colliding(body):
    scene, params, keypoints, probs = _seated(body, depth=0.03)
    res = run_stage3(params, keypoints, probs, scene, K, None, body)
    out = run_stage3(params, keypoints, probs, scene, K, None, body)
    np.testing.assert_array_equal(res.scene_vertices, out.scene_vertices)  # deterministic

    sv = res.scene_vertices[0]
    disp = np.linalg.norm(sv - scene.vertices, axis=1)
    assert res.deformed[0] and res.flags == [[]]
    # Rigid floor bitwise unchanged (the soles are 1 cm inside it and in contact); only the seat moves.
    np.testing.assert_array_equal(sv[~scene.deformable], scene.vertices[~scene.deformable])
    assert 0.02 < disp.max() < 0.05
    # The seat gives way under the body: straight down, strongest where the body is, nothing far away.
    v0 = body(params).vertices[0].detach().double().numpy()
    v3 = body(res.params).vertices[0].detach().double().numpy()
    down = -((sv - scene.vertices) @ R_CW)[:, 2]  # world z is up
    assert down.min() > -1e-4
    to_body = SurfaceIndex(v3, body.faces.numpy()).closest(sv).distances
    assert (disp > 0.02).sum() > 20 and (to_body[disp > 0.02] < 0.015).all()
    assert np.median(to_body[disp > 0.01]) < 0.01 and (to_body[disp > 0.005] < 0.1).all()
    before = _outside_fraction(scene, scene.vertices, v0, part=0)
    after = _outside_fraction(scene, sv, v3, part=0)
    assert before < 0.975 and after > 0.985
    d = res.diagnostics
    assert d.flipped_fraction[0] < 1e-3 and (d.n_controls > 0).all()
    assert np.abs((res.params.transl - params.transl).numpy()).max() < 0.015  # a refinement, not a jump
    assert np.isfinite(d.history).all() and len(d.history) == 30


def test_frame_without_deformable_contact_is_unchanged_and_flagged(body):
    scene, params, keypoints, probs = _seated(body, depth=0.03, lift=0.3, frames=2)
    cfg = Stage3Config(iterations=2, arap_every=1)
    res = run_stage3(params, keypoints, probs, scene, K, None, body, cfg)
    assert res.deformed.tolist() == [True, False]
    assert res.flags[0] == [] and res.flags[1] == ["no_deformable_contact"]
    np.testing.assert_array_equal(res.scene_vertices[1], scene.vertices)
    # The same with the paper's nearest vertices (instead of surface points) for E_un and E_pen.
    by_vertex = run_stage3(params, keypoints, probs, scene, K, None, body, cfg, Stage2Config(nearest="vertices"))
    assert by_vertex.deformed.tolist() == [True, False] and by_vertex.diagnostics.losses["pen"][0] > 0
    # No deformable part at all: nothing moves anywhere, every frame is flagged.
    rigid = run_stage3(params, keypoints, probs, scene, K, None, body, cfg, segmenter=LabelSegmenter(("bed*",)))
    np.testing.assert_array_equal(rigid.scene_vertices, np.broadcast_to(scene.vertices, rigid.scene_vertices.shape))
    assert all("no_deformable_contact" in f for f in rigid.flags)


def test_duplicate_triangles_are_cleaned_and_output_keeps_the_input_topology(body):
    scene, params, keypoints, probs = _seated(body, depth=0.03)
    n = len(scene.vertices)
    # The seat vertex nearest the lowest gluteus vertex, one of its faces rotated to start with it.
    v = body(params).vertices[0].detach().double().numpy()[body.part_mask("gluteus")]
    c = int(cdist(v[np.argmin(v @ R_CW[:, 2])][None], scene.vertices).argmin())
    face = scene.faces[np.flatnonzero((scene.faces == c).any(1))[0]]
    face = np.roll(face, -int(np.flatnonzero(face == c)[0]))
    # Add the face reversed (a duplicate) and a coincident copy of c with a face that repeats ``face``.
    dirty = dataclasses.replace(
        scene, vertices=np.concatenate([scene.vertices, scene.vertices[c][None]]),
        faces=np.concatenate([scene.faces, face[None, ::-1], [[n, face[1], face[2]]]]),
        labels=np.r_[scene.labels, 0].astype(np.int32), deformable=np.r_[scene.deformable, True],
        part_ids=np.r_[scene.part_ids, 0].astype(np.int32))
    cfg = Stage3Config(iterations=1)
    res = run_stage3(params, keypoints, probs, dirty, K, None, body, cfg)
    assert res.scene_vertices.shape == (1, n + 1, 3) and res.diagnostics.n_clean_faces_removed == 2
    # The merged copy moves with its twin.
    assert np.linalg.norm(res.scene_vertices[0, c] - scene.vertices[c]) > 0.005
    np.testing.assert_array_equal(res.scene_vertices[0, n], res.scene_vertices[0, c])


def test_input_errors(body):
    scene, params, keypoints, probs = _seated(body)
    with pytest.raises(ValueError, match=r"contact_probs: expected shape \(1, 1229\)"):
        run_stage3(params, keypoints, probs[:, :10], scene, K, None, body)
    with pytest.raises(ValueError, match=r"keypoints: expected shape \(1, 25, 3\)"):
        run_stage3(params, keypoints[:, :10], probs, scene, K, None, body)
    with pytest.raises(TypeError, match="expected a Stage2Result or BodyParams"):
        run_stage3(params.transl, keypoints, probs, scene, K, None, body)
    with pytest.raises(ValueError, match="hits: expected 1 FrameHits"):
        run_stage3(params, keypoints, probs, scene, K, None, body, hits=[])
    with pytest.raises(ValueError, match="Stage3Config.arap_every"):
        Stage3Config(arap_every=0)
    with pytest.raises(ValueError, match="unknown key"):
        Stage3Config.from_dict({"lr": 1e-3, "bogus": 1})
    assert Stage3Config.from_dict(Stage3Config().to_dict()) == Stage3Config()
