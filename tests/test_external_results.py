"""External results (issue 18 section 2): body meshes of any topology and PROX/POSA SMPL-X pickles scored
by ``mcd evaluate`` with the point-to-surface V2V and the supplied-joint PJE. Oracles: closed forms (a plane
shifted along its normal gives the shift, any tessellation of the same surface gives 0) and the ground truth
itself, remeshed."""
import json
import pickle

import numpy as np
import pytest
import torch
import trimesh

from mcd.body import MAIN_JOINTS, BodyParams, load_body_model
from mcd.body.smplx_body import MAIN_FROM_SMPLX
from mcd.io import read_sequence, write_dataset_manifest, write_sequence
from mcd.io.results import MethodResult, write_results
from tests.fixtures import seated_sequence
from tests.smplx_fixture import write_fake_smplx
from validation.cli import main
from validation.evaluate import METRIC_KEYS, evaluate
from validation.export import frame_stem
from validation.metrics import point_to_surface_v2v


def _grid(n: int, size: float = 1.0):
    """A flat square (size x size, z = 0.5) tessellated by an n x n vertex grid: vertices, faces."""
    x, y = np.meshgrid(np.linspace(0.0, size, n), np.linspace(0.0, size, n))
    v = np.stack([x.ravel(), y.ravel(), np.full(n * n, 0.5)], 1) + np.array([1.0, -2.0, 0.0])
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    return v, np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])


# ----------------------------------------------------------------------------- the metric, closed forms
def test_a_plane_shifted_along_its_normal_is_off_by_the_shift():
    v, f = _grid(6)
    err = point_to_surface_v2v(v + np.array([0.0, 0.0, 0.012]), f, v, f)
    assert err.mean_mm == pytest.approx(12.0, abs=1e-3)
    np.testing.assert_allclose(err.pred_to_gt_mm, 12.0, atol=1e-3)
    np.testing.assert_allclose(err.gt_to_pred_mm, 12.0, atol=1e-3)


def test_another_tessellation_of_the_same_surface_is_about_zero():
    v, f = _grid(6)
    v2, f2 = _grid(11)  # the same square, other vertices and faces
    assert point_to_surface_v2v(v2, f2, v, f).mean_mm < 1e-3
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    fine = sphere.subdivide()
    assert point_to_surface_v2v(fine.vertices, fine.faces, sphere.vertices, sphere.faces).mean_mm < 1e-3


def test_the_distance_is_symmetric_so_a_partial_mesh_is_not_perfect():
    v, f = _grid(11)  # rows of vertices 0.1 m apart
    half = f[v[f, 1].max(axis=1) <= v[:, 1].min() + 0.5 + 1e-9]  # the lower half of the square
    used = np.unique(half)
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    err = point_to_surface_v2v(v[used], remap[half], v, f)
    # The whole predicted half lies on the ground truth; the 5 rows of 11 ground-truth vertices above it
    # lie 0.1, ..., 0.5 m from it: a mean of 11 * 1.5 m / 121 vertices over the whole grid.
    assert err.pred_to_gt_mm[0] < 1e-3
    assert err.gt_to_pred_mm[0] == pytest.approx(1000 * 11 * 1.5 / 121, abs=1e-3)
    assert err.mean_mm == pytest.approx(0.5 * 1000 * 11 * 1.5 / 121, abs=1e-3)


def test_per_frame_topologies_and_bad_input():
    v, f = _grid(5)
    v2, f2 = _grid(7)
    err = point_to_surface_v2v([v, v2 + np.array([0.0, 0.0, 0.01])], [f, f2], np.stack([v, v]), f)
    np.testing.assert_allclose(err.per_frame_mm, [0.0, 10.0], atol=1e-3)
    with pytest.raises(ValueError, match="expected the ground truth's 2 frames, got 1"):
        point_to_surface_v2v(v, f, np.stack([v, v]), f)
    with pytest.raises(ValueError, match="pred mesh of frame 0"):
        point_to_surface_v2v(v, np.zeros((0, 3), int), v, f)


# ----------------------------------------------------------------------------- mcd evaluate, end to end
@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    write_sequence(root, seated_sequence(T=3))
    write_dataset_manifest(root, config={"fixture": "seated"}, seed=0)
    return root


@pytest.fixture(scope="module")
def truth(data):
    """The sequence and its ground-truth body posed: vertices (T, V, 3), faces, BODY_25 keypoints, main joints."""
    seq = read_sequence(data / "seated", load_frames="lazy")
    model = load_body_model("anny", "full")
    body = seq.gt.body
    params = BodyParams(*(torch.as_tensor(getattr(body, k), dtype=torch.float32)
                          for k in ("shape", "pose", "global_orient", "transl")))
    with torch.no_grad():
        out = model(params)
    return seq, out.vertices.double().numpy(), model.faces.numpy(), out.keypoints.double().numpy(), \
        out.main_joints.double().numpy()


def _method_json(root, **fields):
    root.mkdir(parents=True, exist_ok=True)
    (root / "method.json").write_text(json.dumps({"kind": "external-results", **fields}))


def _camera(seq, points):
    w2c = seq.camera.world_to_camera
    return points @ w2c[:3, :3].T + w2c[:3, 3]


def test_remeshed_ground_truth_in_prox_layout_scores_about_zero(data, truth, tmp_path, capsys):
    seq, V, F, keypoints, _ = truth
    res = tmp_path / "remeshed"
    _method_json(res, method="remeshed", coord_frame="world")
    for t in range(seq.num_frames):
        fine = trimesh.Trimesh(V[t], F, process=False).subdivide()  # another tessellation of the same surface
        stem = frame_stem(t, seq.fps, seq.frame_times)
        (res / "seated" / "meshes" / stem).mkdir(parents=True)
        fine.export(res / "seated" / "meshes" / stem / "000.ply")
    np.savez(res / "seated" / "joints.npz", joints=keypoints, joint_set="body25")
    report_path = tmp_path / "m.json"
    assert main(["evaluate", str(data), str(res), "--json", str(report_path)]) == 0
    out = capsys.readouterr()
    row = json.loads(report_path.read_text())["methods"]["remeshed"]
    assert set(METRIC_KEYS) <= set(row)
    assert row["v2v_p2s_mm"] < 2.0 and row["v2v_p2s_mm"] < 0.05  # float32 vertices
    assert row["pje_supplied_mm"] < 0.05 and row["pje_supplied_joint_set"] == "body25"
    # No correspondence: the correspondence-based figures are not made up.
    assert all(row[k] is None for k in ("pje_mm", "v2v_mm", "pa_pje_mm", "pa_v2v_mm", "seconds_per_frame"))
    assert row["frames"] == 3 and row["failed_frames"] == 0
    assert 0.0 <= row["non_collision_pct"] <= 100.0
    assert "V2V-p2s" in out.out and "PJE-supp" in out.out
    assert "carry no data fingerprint" in out.err  # results made elsewhere cannot be checked


def test_camera_frame_meshes_by_index_and_smplx22_joints(data, truth, tmp_path, capsys):
    seq, V, F, _, main_joints = truth
    res = tmp_path / "cam"
    _method_json(res, method="cam", coord_frame="camera")
    (res / "seated" / "meshes").mkdir(parents=True)
    smplx22 = np.zeros((seq.num_frames, 22, 3))
    smplx22[:, [MAIN_FROM_SMPLX[n] for n in MAIN_JOINTS]] = _camera(seq, main_joints)
    smplx22[:, [3, 9]] = 10.0  # spine1, spine3: no ground-truth counterpart, never scored
    for t in range(seq.num_frames):
        trimesh.Trimesh(_camera(seq, V[t]), F, process=False).export(res / "seated" / "meshes" / f"{t:06d}.obj")
    (res / "seated" / "joints.json").write_text(json.dumps({"joint_set": "smplx22", "joints": smplx22.tolist()}))
    shifted = tmp_path / "shifted"
    _method_json(shifted, method="shifted", coord_frame="world")
    (shifted / "seated" / "meshes").mkdir(parents=True)
    for t in range(seq.num_frames):
        trimesh.Trimesh(V[t] + np.array([0.0, 0.0, 0.05]), F, process=False).export(
            shifted / "seated" / "meshes" / f"{t}.ply")
    report = evaluate(data, [res, shifted])
    row = report["methods"]["cam"]
    assert row["v2v_p2s_mm"] < 0.05 and row["pje_supplied_mm"] < 0.05
    assert row["pje_supplied_joint_set"] == "smplx22"
    # A body 5 cm up is off by at most 5 cm, by more than the remeshing noise, and has no supplied PJE.
    moved = report["methods"]["shifted"]
    assert 1.0 < moved["v2v_p2s_mm"] <= 50.0 + 1e-3 and moved["pje_supplied_mm"] is None


def test_bad_external_results_are_refused_naming_the_file(data, truth, tmp_path, capsys):
    seq, V, F, _, _ = truth
    res = tmp_path / "bad"
    _method_json(res, method="bad", coord_frame="world")
    (res / "seated" / "meshes").mkdir(parents=True)
    for t in range(seq.num_frames - 1):  # the last frame is missing
        trimesh.Trimesh(V[t], F, process=False).export(res / "seated" / "meshes" / f"{t}.ply")
    assert main(["evaluate", str(data), str(res)]) == 2
    err = capsys.readouterr().err
    assert "meshes" in err and "none for frame(s) [2]" in err
    _method_json(res, method="bad", coord_frame="opengl")
    assert main(["evaluate", str(data), str(res)]) == 2
    assert "method.json: field 'coord_frame'" in capsys.readouterr().err
    # An external method may not take a name of mcd fit's results: their figures would pool.
    trimesh.Trimesh(V[2], F, process=False).export(res / "seated" / "meshes" / "2.ply")
    _method_json(res, method="truth", coord_frame="world")
    write_results(tmp_path / "fitted", MethodResult(
        method="truth", sequence="seated", body=seq.gt.body, diagnostics=[{"flags": []}] * 3, config={},
        data_fingerprint=seq.fingerprint()))
    assert main(["evaluate", str(data), str(tmp_path / "fitted"), str(res)]) == 2
    assert "names both external results" in capsys.readouterr().err


def _smplx_bodies(T: int):
    """T SMPL-X parameter sets, world frame, standing over the seat: betas (T, 10), pose (T, 21, 3), ..."""
    rng = np.random.default_rng(0)
    return {"betas": rng.normal(scale=0.5, size=(T, 10)), "body_pose": rng.normal(scale=0.1, size=(T, 63)),
            "global_orient": np.tile([np.pi / 2, 0.0, 0.0], (T, 1)),
            "transl": np.tile([0.0, 0.0, 1.0], (T, 1)) + rng.normal(scale=0.02, size=(T, 3))}


def test_smplx_pickles_in_prox_layout_score_as_their_meshes(data, truth, tmp_path, capsys):
    seq = truth[0]
    model_dir = tmp_path / "smplx"
    write_fake_smplx(model_dir)
    bodies = _smplx_bodies(seq.num_frames)
    pickles = tmp_path / "prox_out"
    _method_json(pickles, method="prox_pkl", coord_frame="world")
    for t in range(seq.num_frames):
        frame_dir = pickles / "seated" / "results" / frame_stem(t, seq.fps, seq.frame_times)
        frame_dir.mkdir(parents=True)
        row = {k: v[t][None].astype(np.float32) for k, v in bodies.items()}
        row.update(left_hand_pose=np.zeros((1, 12), np.float32), camera_translation=np.zeros((1, 3), np.float32))
        with open(frame_dir / "000.pkl", "wb") as fh:
            pickle.dump(row, fh, protocol=2)
    # The same bodies posed here, written as camera-frame meshes with their 22 body joints.
    model = load_body_model("smplx", model_path=model_dir)
    with torch.no_grad():
        out = model(BodyParams(torch.as_tensor(bodies["betas"], dtype=torch.float32),
                               torch.as_tensor(bodies["body_pose"], dtype=torch.float32).reshape(-1, 21, 3),
                               torch.as_tensor(bodies["global_orient"], dtype=torch.float32),
                               torch.as_tensor(bodies["transl"], dtype=torch.float32)))
    meshes = tmp_path / "meshes_out"
    _method_json(meshes, method="prox_mesh", coord_frame="camera")
    (meshes / "seated" / "meshes").mkdir(parents=True)
    for t in range(seq.num_frames):
        trimesh.Trimesh(_camera(seq, out.vertices[t].double().numpy()), model.faces.numpy(), process=False).export(
            meshes / "seated" / "meshes" / f"{t}.ply")
    np.savez(meshes / "seated" / "joints.npz", joints=_camera(seq, out.joints[:, :22].double().numpy()),
             joint_set="smplx22")
    assert main(["evaluate", str(data), str(pickles)]) == 2
    assert "--smplx-model" in capsys.readouterr().err
    report = evaluate(data, [pickles, meshes], smplx_model=model_dir)
    a, b = report["methods"]["prox_pkl"], report["methods"]["prox_mesh"]
    assert a["v2v_p2s_mm"] == pytest.approx(b["v2v_p2s_mm"], abs=0.01)
    assert a["pje_supplied_mm"] == pytest.approx(b["pje_supplied_mm"], abs=0.01)
    assert a["non_collision_pct"] == pytest.approx(b["non_collision_pct"], abs=0.5)
    assert a["pje_supplied_joint_set"] == "smplx22" and np.isfinite(a["v2v_p2s_mm"])
