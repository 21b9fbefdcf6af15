"""SMPL-X ground truth (issue 18 section 4): the generator's SMPL-X bodies, from a generated
SMPL-X-format model (``tests.smplx_fixture``, no licensed data), and the cross-model evaluation
(Anny results against SMPL-X ground truth and the reverse: PJE on the main joints, point-to-surface V2V)."""
import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from mcd.body import MAIN_JOINTS, load_body_model
from mcd.config import ConfigError
from mcd.io import read_sequence, write_dataset_manifest, write_sequence
from mcd.io.results import MethodResult, write_results
from mcd.io.structures import BodyParamsNP
from synth.config import load_config
from synth.posture import Posture, posture_to_pose
from tests.fixtures import seated_sequence
from tests.smplx_fixture import write_fake_smplx
from validation.cli import main

#: A seated posture (hips and knees flexed) for the results posed by hand below.
SEATED = Posture(hip=np.radians(85), knee=np.radians(85))


@pytest.fixture(scope="module")
def smplx_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("smplx")
    write_fake_smplx(folder)
    return folder


@pytest.fixture(scope="module")
def models(smplx_dir):
    return {"anny": load_body_model("anny", "low"), "smplx": load_body_model("smplx", model_path=smplx_dir)}


def _main_joints(model, posture: Posture) -> dict[str, np.ndarray]:
    """{main joint: (3,) position relative to the pelvis} of a posture, in the motion's anchor frame
    (z up, the body facing -y, its left at +x)."""
    pose, go = posture_to_pose(posture, model)
    p = model.default_params(1)
    p.pose = torch.as_tensor(pose, dtype=torch.float32)[None]
    p.global_orient = torch.as_tensor(go, dtype=torch.float32)[None]
    with torch.no_grad():
        J = model(p).main_joints[0].double().numpy()
    return {n: J[i] - J[0] for i, n in enumerate(MAIN_JOINTS)}


# Each: posture, joint, anchor-frame axis it must move along (+) from the rest posture.
_SIGNS = [
    (Posture(hip=1.0), "knee_left", (0, -1, 0)),          # hip flexion: the knee comes forward
    (Posture(hip=1.0), "knee_right", (0, -1, 0)),
    (Posture(knee=1.0), "ankle_left", (0, 1, 0)),         # knee flexion: the ankle goes back
    (Posture(trunk=0.5), "head", (0, -1, 0)),             # trunk flexion: the head comes forward
    (Posture(side=0.4), "head", (1, 0, 0)),               # lateral lean to the body's left
    (Posture(lean=0.5), "head", (0, 1, 0)),               # reclining: the head goes back
    (Posture(shoulder=1.0), "wrist_left", (0, -1, 0)),    # arm flexion: the hand comes forward
    (Posture(shoulder=1.0), "wrist_right", (0, -1, 0)),
]


@pytest.mark.parametrize("name", ["anny", "smplx"])
@pytest.mark.parametrize("posture,joint,axis", _SIGNS)
def test_posture_signs_agree_between_models(models, name, posture, joint, axis):
    model = models[name]
    moved = _main_joints(model, posture)[joint] - _main_joints(model, Posture())[joint]
    assert moved @ np.asarray(axis, float) > 0.05, (name, joint, moved)


def test_smplx_rest_posture_stands_upright(models):
    J = _main_joints(models["smplx"], Posture())
    assert J["head"][2] > 0.4 and J["ankle_left"][2] < -0.4          # z up
    assert J["hip_left"][0] > 0 > J["hip_right"][0]                   # its left at +x


def test_smplx_arm_chain_hangs_and_flexes_forward(models):
    """The fixture's arm joints sit inside its blob, so the arm is checked on the chain's rotations:
    arm_down 0.73 hangs the upper arm, elbow flexion of 90 degrees points the forearm forward."""
    model = models["smplx"]
    pose, go = posture_to_pose(Posture(shoulder=0.0, arm_down=0.73, elbow=np.pi / 2), model)
    chain = ("spine1", "spine2", "spine3", "{s}_collar", "{s}_shoulder", "{s}_elbow")
    for s, bone in (("left", [1.0, 0.0, 0.0]), ("right", [-1.0, 0.0, 0.0])):
        R = Rotation.from_rotvec(go)
        world = {}
        for j in chain:
            j = j.format(s=s)
            R = R * Rotation.from_rotvec(pose[model.pose_index([j])[0]])
            world[j] = R.apply(bone)
        np.testing.assert_allclose(world[f"{s}_shoulder"], [0.0, 0.0, -1.0], atol=0.02)
        np.testing.assert_allclose(world[f"{s}_elbow"], [0.0, -1.0, 0.0], atol=0.02)


def test_smplx_body_needs_its_model_folder():
    with pytest.raises(ConfigError, match="body.model_path"):
        load_config("quick", {"body": {"model": "smplx", "resolution": "full"}})
    with pytest.raises(ConfigError, match="body.resolution"):
        load_config("quick", {"body": {"model": "smplx", "model_path": "/models/smplx"}})


# ----------------------------------------------------------------------------- datasets and results
def _result(model, gt_body: BodyParamsNP, gt_model, posture: Posture) -> BodyParamsNP:
    """T frames of ``model`` in ``posture``, its pelvis on the ground truth's and turned as the ground
    truth's canonical axes are (gt_model: the model of ``gt_body``): a plausible result of another body model."""
    T = gt_body.pose.shape[0]
    gt_params = gt_model.default_params(T)
    for k in ("shape", "pose", "global_orient", "transl"):
        setattr(gt_params, k, torch.as_tensor(np.asarray(getattr(gt_body, k)), dtype=torch.float32))
    # The ground truth's Anny-axes frame in the world: its orientation after its canonical axes.
    gt_axes = Rotation.from_rotvec(gt_body.global_orient) * Rotation.from_matrix(gt_model.canonical_axes)
    pose, go = posture_to_pose(posture, model)
    orient = (gt_axes * Rotation.from_rotvec(go)).as_rotvec()
    p = model.default_params(T)
    p.pose = torch.as_tensor(np.broadcast_to(pose, (T,) + pose.shape).copy(), dtype=torch.float32)
    p.global_orient = torch.as_tensor(orient, dtype=torch.float32)
    with torch.no_grad():
        offset = gt_model(gt_params).main_joints[:, 0] - model(p).main_joints[:, 0]
    return BodyParamsNP(model=model.name, model_version=model.version, shape=p.shape.numpy().copy(),
                        pose=p.pose.numpy().copy(), global_orient=orient, transl=offset.double().numpy())


def _write(out, method: str, seq, body: BodyParamsNP):
    write_results(out, MethodResult(method=method, sequence=seq.name, body=body,
                                    diagnostics=[{"flags": []} for _ in seq.frames], config={},
                                    data_fingerprint=seq.fingerprint()))
    return out


def _evaluate(data, results, tmp_path, *extra) -> dict:
    out = tmp_path / "report.json"
    assert main(["evaluate", str(data), *map(str, results), "--json", str(out), *extra]) == 0
    return json.loads(out.read_text())["methods"]


def _assert_cross_model(row: dict) -> None:
    """A cross-model row: point-to-surface V2V and main-joint PJE, no correspondence figures."""
    for key in ("pje_mm", "v2v_mm", "pa_pje_mm", "pa_v2v_mm", "contact_precision", "support_height_err_mm"):
        assert row[key] is None, key
    assert row["pje_supplied_joint_set"] == "main20"
    assert 0 < row["v2v_p2s_mm"] < 1000 and 0 < row["pje_supplied_mm"] < 1000


@pytest.fixture(scope="module")
def smplx_data(smplx_dir, tmp_path_factory):
    """A one-sequence SMPL-X-bodied quick dataset (2 frames, 160x120) made by ``mcd generate --smplx-model``.
    The fixture's one-hot skinning tears its blob at the joints when seated: one midpoint subdivision of
    the physics proxies keeps the scene out of the torn faces (penetration p99 10.5-14 mm without it)."""
    root = tmp_path_factory.mktemp("smplx_data")
    config = root / "config.json"
    config.write_text(json.dumps({"sequences": 1, "motion": {"frames": 2}, "render": {"width": 160, "height": 120},
                                  "physics": {"proxy_subdivisions": 1}}))
    data = root / "data"
    assert main(["generate", "--preset", "quick", "--config", str(config), "--smplx-model", str(smplx_dir),
                 "--out", str(data), "--no-progress"]) == 0
    return data


@pytest.mark.slow
def test_smplx_quick_dataset_is_certified_and_scored_against_anny(smplx_data, smplx_dir, models, tmp_path):
    seq = read_sequence(smplx_data / "seq0000_sofa_seated_shift")
    assert seq.meta["generator"]["body_model"]["name"] == seq.gt.body.model == "smplx"
    assert seq.meta["generator"]["shape_names"][0] == "beta0"
    assert seq.gt.sim_meta["all_certified"] and all(c["passed"] for c in seq.gt.certificates)
    assert seq.gt.vertices.shape[1] == models["smplx"].num_vertices
    furniture = sum(v for c in seq.gt.certificates for k, v in c["support_forces"].items() if k != "floor")
    assert furniture > 0.5 * sum(v for c in seq.gt.certificates for v in c["support_forces"].values())  # seated

    # SMPL-X's own truth scores zero through the correspondence figures; SMPL-X needs the model folder.
    truth = _write(tmp_path / "truth", "truth", seq, seq.gt.body)
    row = _evaluate(smplx_data, [truth], tmp_path, "--smplx-model", str(smplx_dir))["truth"]
    assert row["pje_mm"] < 1e-3 and row["v2v_mm"] < 1e-3 and row["v2v_p2s_mm"] is None
    assert main(["evaluate", str(smplx_data), str(truth)]) == 2

    anny = load_body_model("anny", "full")
    posed = _write(tmp_path / "anny", "anny_posed", seq, _result(anny, seq.gt.body, models["smplx"], SEATED))
    _assert_cross_model(_evaluate(smplx_data, [posed], tmp_path, "--smplx-model", str(smplx_dir))["anny_posed"])


@pytest.mark.slow
def test_mcd_fit_anny_on_smplx_ground_truth_is_scored_across_models(smplx_data, smplx_dir, tmp_path):
    """The acceptance path: an SMPL-X-bodied quick dataset, Anny fits by ``mcd fit``, ``mcd evaluate``.
    The fixture blob's BODY_25 keypoints are arbitrary vertices of an ellipsoid, so only the path and
    the report's form are asserted, not how close the fits come."""
    assert main(["fit", str(smplx_data), "--method", "smplifyx", "--out", str(tmp_path / "res")]) == 0
    row = _evaluate(smplx_data, [tmp_path / "res"], tmp_path, "--smplx-model", str(smplx_dir))["smplifyx"]
    for key in ("pje_mm", "v2v_mm", "pa_pje_mm", "pa_v2v_mm"):
        assert row[key] is None, key
    assert row["pje_supplied_joint_set"] == "main20" and row["frames"] == 2
    assert np.isfinite(row["v2v_p2s_mm"]) and np.isfinite(row["pje_supplied_mm"]) and row["v2v_p2s_mm"] > 0


def test_smplx_results_scored_against_anny_ground_truth(smplx_dir, models, tmp_path):
    data = tmp_path / "data"
    seq = seated_sequence(T=2, name="a")
    write_sequence(data, seq)
    write_dataset_manifest(data, config={"fixture": "seated"}, seed=0)
    seq = read_sequence(data / "a", load_frames="lazy")
    body = _result(models["smplx"], seq.gt.body, load_body_model("anny", "full"), SEATED)
    posed = _write(tmp_path / "smplx", "smplx_posed", seq, body)
    _assert_cross_model(_evaluate(data, [posed], tmp_path, "--smplx-model", str(smplx_dir))["smplx_posed"])
