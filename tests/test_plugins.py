"""Plug-in methods (docs/methods.md): resolution by module:attr and entry point, what a plug-in
receives (never the ground truth), its config and seed, refusals naming method, frame and field with
nothing written, and the example plug-in beside the built-in methods in mcd bench and mcd regress."""
import json
from dataclasses import fields

import numpy as np
import pytest
import torch

from mcd.io import GroundTruth, Sequence, list_results, write_dataset_manifest, write_sequence
from mcd.methods import MethodEstimate, MethodInputs, PluginOutputError
from mcd.pipeline import FitConfig, fit_sequence, resolve_method, resolve_methods
from tests.fixtures import seated_sequence
from validation.cli import main
from validation.fit import fit_dataset

#: What the last call of :func:`recording` received.
RECEIVED: dict = {}


def recording(inputs, config, seed):
    """A plug-in that keeps its arguments and returns the model's rest bodies, contacts nowhere."""
    RECEIVED.update(inputs=inputs, config=config, seed=seed)
    T, model = inputs.num_frames, inputs.body_model
    return MethodEstimate(body=model.default_params(T), body_contacts=np.zeros((T, model.num_vertices), bool),
                          flags=[["my_flag"]] * T, losses=[{"mine": 1.0}] * T)


def nan_on_frame_1(inputs, config, seed):
    body = inputs.body_model.default_params(inputs.num_frames)
    body.transl[1, 2] = float("nan")
    return MethodEstimate(body=body)


def short_pose(inputs, config, seed):
    body = inputs.body_model.default_params(inputs.num_frames)
    return MethodEstimate(body=body.replace(pose=body.pose[:, 1:]))


def bad_scene(inputs, config, seed):
    return MethodEstimate(body=inputs.body_model.default_params(inputs.num_frames),
                          scene_vertices=np.zeros((inputs.num_frames, 3, 3)))


def infinite_loss(inputs, config, seed):
    T = inputs.num_frames
    return MethodEstimate(body=inputs.body_model.default_params(T), losses=[{"mine": 1.0}, {"mine": float("inf")}])


def optimising(inputs, config, seed):
    """What an optimising plug-in returns as it stands: tensors that still require grad, half precision."""
    T = inputs.num_frames
    body = inputs.body_model.default_params(T)
    body = body.replace(transl=body.transl.clone().requires_grad_(True) * 1.0)
    scene = torch.as_tensor(inputs.scene.vertices, dtype=torch.float16).repeat(T, 1, 1).requires_grad_(True)
    return MethodEstimate(body=body, scene_vertices=scene * 1.0)


def not_an_estimate(inputs, config, seed):
    return {"body": None}


not_callable = 3


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("plugin_data")
    write_sequence(root, seated_sequence(T=2, width=160, height=120))
    write_dataset_manifest(root, config={"fixture": "seated"}, seed=0)
    return root


def test_names_resolve_to_built_ins_module_attributes_and_entry_points():
    assert resolve_method("mcd_full").plugin is None
    plugin = resolve_method("tests.test_plugins:recording").plugin
    assert plugin.function is recording and plugin.target == "tests.test_plugins:recording"
    example = resolve_method("my_method").plugin  # installed by the Makefile's setup
    assert example.target == "my_method.fit:fit" and example.function.__module__ == "my_method.fit"
    assert resolve_methods(["smplifyx", "my_method", "smplifyx"]) == ["smplifyx", "my_method"]


@pytest.mark.parametrize("name, message", [
    ("no_such_pkg.module:fit", "cannot import module 'no_such_pkg.module' (ModuleNotFoundError"),
    ("tests.test_plugins:missing", "module 'tests.test_plugins' has no attribute 'missing'"),
    ("tests.test_plugins:not_callable", "is a int, expected a callable fit(inputs, config, seed)"),
    ("tests.test_plugins:", "expected 'package.module:function'"),
    ("no_such_method", "not an installed entry point of group 'mocapdeform.methods' (installed: ['my_method'"),
])
def test_a_method_that_cannot_be_loaded_is_refused_by_name(name, message):
    with pytest.raises(ValueError, match=r"^method '" + name.replace(".", r"\.")) as err:
        resolve_method(name)
    assert message in str(err.value) and "built-in methods: [" in str(err.value)


def test_the_plugin_gets_the_inputs_config_and_seed_but_no_ground_truth():
    seq = seated_sequence(T=2, width=160, height=120)
    cfg = FitConfig(seed=7)
    result = fit_sequence(seq, "tests.test_plugins:recording", cfg)
    inputs = RECEIVED["inputs"]
    assert isinstance(inputs, MethodInputs) and RECEIVED["config"] is cfg and RECEIVED["seed"] == 7
    assert not any(isinstance(getattr(inputs, f.name), (GroundTruth, Sequence)) for f in fields(MethodInputs))
    assert not any("gt" in f.name.split("_") for f in fields(MethodInputs))
    np.testing.assert_array_equal(inputs.keypoints, seq.keypoints_array())
    w2c = seq.camera.world_to_camera
    np.testing.assert_allclose(inputs.scene.vertices, seq.scene.vertices @ w2c[:3, :3].T + w2c[:3, 3])
    assert inputs.person_masks.shape == (2, 120, 160) and inputs.image_size == (160, 120)
    assert result.method == "tests.test_plugins:recording" and result.coord_frame == "camera"
    assert result.config["target"] == "tests.test_plugins:recording" and result.config["seed"] == 7
    assert result.seed == 7 and result.data_fingerprint == seq.fingerprint()
    assert [d["flags"] for d in result.diagnostics] == [["my_flag"]] * 2
    assert result.diagnostics[0]["losses"] == {"mine": 1.0} and "method" in result.diagnostics[0]["timings_s"]
    assert result.body.model == "anny" and result.body.transl.shape == (2, 3) and not result.body_contacts.any()


@pytest.mark.parametrize("function, message", [
    ("nan_on_frame_1", "frame 1, field 'body.transl': non-finite value nan"),
    ("short_pose", "every frame, field 'body.pose': expected shape (T=2, P="),
    ("bad_scene", "every frame, field 'scene_vertices': expected shape (T=2, N="),
    ("infinite_loss", "frame 1, field 'losses.mine': expected a finite number, got inf"),
    ("not_an_estimate", "expected a mcd.methods.MethodEstimate, got dict"),
])
def test_a_bad_estimate_names_method_frame_and_field_and_writes_no_result(dataset, tmp_path, function, message):
    method = f"tests.test_plugins:{function}"
    with pytest.raises(PluginOutputError, match=f"^method '{method}' on sequence 'seated'") as err:
        fit_sequence(seated_sequence(T=2, width=160, height=120), method)
    assert message in str(err.value)
    failures = fit_dataset(dataset, method, tmp_path / "out", FitConfig(), progress=False)
    assert [f["sequence"] for f in failures] == ["seated"] and message in failures[0]["error"]
    assert list_results(tmp_path / "out") == [] and not (tmp_path / "out" / "seated").exists()


def test_an_unimportable_method_stops_every_command_before_it_writes(dataset, tmp_path, capsys):
    method = "no_such_pkg.module:fit"
    assert main(["fit", str(dataset), "--method", method, "--out", str(tmp_path / "fit")]) == 2
    assert f"method '{method}': cannot import module" in capsys.readouterr().err
    assert main(["bench", "--data", str(dataset), "--methods", "smplifyx", method, "--out",
                 str(tmp_path / "bench"), "--no-progress"]) == 2
    assert main(["stress", "--axis", "keypoint_noise", "--levels", "0", "--data", str(dataset), "--method", method,
                 "--out", str(tmp_path / "stress"), "--no-progress"]) == 2
    assert main(["regress", "--method", method, "--update", "--baseline", str(tmp_path / "b.json"),
                 "--data", str(dataset), "--no-progress"]) == 2
    assert f"method '{method}': cannot import module" in capsys.readouterr().err
    assert not any((tmp_path / name).exists() for name in ("fit", "bench", "stress", "b.json"))


@pytest.mark.slow
def test_the_example_plugin_runs_through_bench_and_regress_beside_a_built_in(dataset, tmp_path):
    out = tmp_path / "bench"
    assert main(["bench", "--data", str(dataset), "--methods", "smplifyx", "my_method", "--out", str(out),
                 "--no-progress"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["methods"]) == {"smplifyx", "my_method"}
    assert all(metrics["methods"][m]["pje_mm"] > 0 for m in ("smplifyx", "my_method"))
    rows = [line for line in (out / "report.md").read_text().splitlines() if line.startswith("| ")]
    assert any("SMPLify-X" in r for r in rows) and any(r.startswith("| my_method ") for r in rows)
    baseline = tmp_path / "baseline.json"
    assert main(["regress", "--methods", "smplifyx", "my_method", "--update", "--baseline", str(baseline),
                 "--data", str(dataset), "--no-progress"]) == 0
    assert set(json.loads(baseline.read_text())["methods"]) == {"smplifyx", "my_method"}
    assert main(["regress", "--methods", "smplifyx", "my_method", "--baseline", str(baseline),
                 "--data", str(dataset), "--no-progress"]) == 0


def test_an_estimate_of_grad_requiring_half_tensors_is_taken_as_checked():
    seq = seated_sequence(T=2)
    result = fit_sequence(seq, "tests.test_plugins:optimising", FitConfig())
    assert result.scene_vertices.shape == (2, len(seq.scene.vertices), 3)
    assert result.scene_vertices.dtype == np.float32 and np.isfinite(result.body.transl).all()
