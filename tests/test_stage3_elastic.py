"""mcd_elastic's refinement (mcd.stages.stage3_elastic) on a body pressed into a soft seat."""
import dataclasses

import numpy as np
import pytest
import torch
import trimesh

from mcd.body.base import transform_params
from mcd.elastic import TetrahedralisationError
from mcd.io.structures import SceneMesh
from mcd.pipeline import FitConfig, prepare_inputs
from mcd.stages.stage3_config import Stage3Config
from mcd.stages.stage3_elastic import ElasticConfig, ElasticProblem, body_volume, run_stage3_elastic
from tests.fixtures import seated_sequence
from validation.evaluate import params_np_to_torch

QUICK = ElasticConfig(refine=Stage3Config(iterations=3, arap_every=2))


def _fine_seat(scene: SceneMesh, edge: float = 0.04) -> SceneMesh:
    """The fixture's scene with its soft seat remeshed to edges of at most ``edge`` (its 15 cm
    triangles are coarser than a buttock)."""
    soft = scene.deformable
    keep_faces = scene.faces[~soft[scene.faces].all(axis=1)]
    rigid_ids = np.flatnonzero(~soft)
    remap = np.full(len(soft), -1)
    remap[rigid_ids] = np.arange(len(rigid_ids))
    seat = trimesh.Trimesh(scene.vertices[soft], np.searchsorted(np.flatnonzero(soft),
                                                                 scene.faces[soft[scene.faces].all(axis=1)]))
    v, f = trimesh.remesh.subdivide_to_size(seat.vertices, seat.faces, max_edge=edge)
    seat = trimesh.Trimesh(v, f, process=True)
    n = len(rigid_ids)
    return SceneMesh(vertices=np.concatenate([scene.vertices[rigid_ids], seat.vertices]),
                     faces=np.concatenate([remap[keep_faces], np.asarray(seat.faces) + n]).astype(np.int64),
                     labels=np.concatenate([scene.labels[rigid_ids], np.full(len(seat.vertices), 1, np.int32)]),
                     label_names=scene.label_names,
                     deformable=np.concatenate([np.zeros(n, bool), np.ones(len(seat.vertices), bool)]),
                     part_ids=np.concatenate([scene.part_ids[rigid_ids], np.full(len(seat.vertices), 1, np.int32)]))


@pytest.fixture(scope="module")
def pressed():
    """The seated fixture in the camera frame with the body 2 cm deep in its (remeshed) soft seat."""
    seq = seated_sequence(T=2, width=160, height=120)
    seq = dataclasses.replace(seq, scene=_fine_seat(seq.scene))
    inputs = prepare_inputs(seq, FitConfig())
    w2c = np.asarray(seq.camera.world_to_camera)
    R, t = (torch.as_tensor(x, dtype=torch.float32) for x in (w2c[:3, :3], w2c[:3, 3]))
    params = transform_params(inputs.body_model, params_np_to_torch(seq.gt.body), R, t)
    params.transl[:] += torch.as_tensor(inputs.gravity_cam * 0.02, dtype=params.transl.dtype)
    probs = np.zeros((2, inputs.body_model.num_vertices))
    probs[:, inputs.body_model.part_mask("gluteus", "thigh_left", "thigh_right", "sole_left", "sole_right")] = 1.0
    return inputs, params, probs


def _run(inputs, params, probs, cfg=QUICK):
    return run_stage3_elastic(params, inputs.keypoints, probs, inputs.scene_cam, inputs.K, inputs.dist,
                              inputs.body_model, inputs.gravity_cam, cfg)


def test_body_volume_of_a_cube():
    import trimesh
    box = trimesh.creation.box((0.2, 0.3, 0.5))
    assert body_volume(np.asarray(box.vertices), np.asarray(box.faces)) == pytest.approx(0.03, rel=1e-12)


@pytest.mark.slow
def test_the_seat_dents_under_the_body_and_nothing_rigid_moves(pressed):
    inputs, params, probs = pressed
    res = _run(inputs, params, probs)
    scene = inputs.scene_cam
    moved = np.linalg.norm(res.scene_vertices - scene.vertices, axis=-1)
    assert np.array_equal(res.scene_vertices[:, ~scene.deformable], np.broadcast_to(
        scene.vertices[~scene.deformable], (2, (~scene.deformable).sum(), 3)))
    down = inputs.gravity_cam / np.linalg.norm(inputs.gravity_cam)
    sink = (res.scene_vertices - scene.vertices) @ down
    assert sink[:, scene.deformable].max() > 0.01          # the 2 cm press shows as a dent
    assert res.deformed.all() and np.isfinite(res.scene_vertices).all()
    assert "support" in res.diagnostics.losses and np.isfinite(res.diagnostics.losses["total"]).all()
    # The seat's base rests on the floor and stays.
    base = scene.deformable & (np.abs(scene.vertices @ -down - (scene.vertices @ -down)[scene.deformable].min())
                               < 1e-6)
    assert base.any() and moved[:, base].max() == 0.0


@pytest.mark.slow
def test_elastic_refinement_is_deterministic(pressed):
    inputs, params, probs = pressed
    a, b = _run(inputs, params, probs), _run(inputs, params, probs)
    assert np.array_equal(a.scene_vertices, b.scene_vertices)
    assert torch.equal(a.params.transl, b.params.transl) and torch.equal(a.params.pose, b.params.pose)


def test_an_open_soft_part_is_named_not_treated_as_rigid(pressed):
    inputs, params, probs = pressed
    scene = inputs.scene_cam
    soft_faces = scene.deformable[scene.faces].all(axis=1)
    drop = np.flatnonzero(soft_faces)[0]
    broken = dataclasses.replace(inputs, scene_cam=dataclasses.replace(
        scene, faces=np.delete(scene.faces, drop, axis=0)))
    with pytest.raises(TetrahedralisationError, match=r"seat \(part 1\): the surface is open"):
        ElasticProblem(params, inputs.keypoints, probs, broken.scene_cam, inputs.K, inputs.dist,
                       inputs.body_model, inputs.gravity_cam, QUICK)


@pytest.mark.slow
def test_a_frame_whose_elastic_solve_fails_falls_back_to_its_start(pressed, monkeypatch):
    inputs, params, probs = pressed
    from mcd.elastic.contact import ElasticPart

    real = ElasticPart.solve
    calls = {"n": 0}

    def flaky(self, body, **kw):   # fault injection: the second frame's first solve breaks down
        calls["n"] += 1
        if calls["n"] == 2:
            raise np.linalg.LinAlgError("injected")
        return real(self, body, **kw)

    monkeypatch.setattr(ElasticPart, "solve", flaky)
    res = _run(inputs, params, probs)
    assert "solve_failed" in res.flags[1]
    assert "solve_failed" not in res.flags[0]
    assert torch.equal(res.params.transl[1], params.transl[1]) and torch.equal(res.params.pose[1], params.pose[1])
    np.testing.assert_array_equal(res.scene_vertices[1], inputs.scene_cam.vertices)
    assert np.isfinite(res.scene_vertices).all()
