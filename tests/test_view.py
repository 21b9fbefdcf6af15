"""mcd view: the .rrd of a quick dataset read back with Rerun's own reader (every entity, every frame),
and clear errors for bad input."""
import argparse
import json
import shutil

import numpy as np
import pytest
import torch
from rerun.chunk import RrdReader

from mcd.body import BodyParams, load_body_model, transform_params
from mcd.io import BodyParamsNP, MethodResult, read_sequence, write_dataset_manifest, write_results, write_sequence
from tests.fixtures import seated_sequence
from validation.cli import view as view_cli
from validation.view import error_colors, to_world, write_recording, write_view

# Methods: one writes world-frame results without a scene, one camera-frame results with everything.
PLAIN, FULL = "smplifyx", "mcd_full"


def _full_res_labels(seq) -> np.ndarray:
    from mcd.body.transfer import model_for_vertex_count, transfer_vertex_labels

    labels = np.asarray(seq.gt.body_contact, bool)
    return transfer_vertex_labels(labels, model_for_vertex_count("anny", labels.shape[1]),
                                  load_body_model("anny", "full"))


def _results(seq, out_root):
    """Two methods' results on ``seq``: PLAIN = ground truth moved 5 cm (world frame, contacts only);
    FULL = exactly the ground truth in the camera frame (body, deformed scene, contacts, hits)."""
    T, gt = len(seq.frames), seq.gt
    w2c = np.asarray(seq.camera.world_to_camera, np.float64)
    R, t = w2c[:3, :3], w2c[:3, 3]
    contacts = _full_res_labels(seq)
    shifted = BodyParamsNP(**{**vars(gt.body), "transl": gt.body.transl + [0.05, 0.0, 0.0]})
    diag = [{"flags": []} for _ in range(T)]
    write_results(out_root / PLAIN, MethodResult(method=PLAIN, sequence=seq.name, body=shifted, diagnostics=diag,
                                                 config={}, body_contacts=contacts))
    model = load_body_model("anny", "full")
    params = BodyParams(*(torch.as_tensor(getattr(gt.body, k)) for k in ("shape", "pose", "global_orient", "transl")))
    cam = transform_params(model, params, torch.as_tensor(R), torch.as_tensor(t))
    cam_body = BodyParamsNP(model="anny", model_version=gt.body.model_version, shape=gt.body.shape,
                            pose=gt.body.pose, global_orient=cam.global_orient.numpy(), transl=cam.transl.numpy())
    scene_cam = (np.asarray(gt.scene_vertices, np.float64) @ R.T + t).astype(np.float32)
    hit_frames = np.arange(T, dtype=np.int32).repeat(3)
    hits = np.asarray(seq.scene.vertices[:3], np.float64)[np.tile(np.arange(3), T)] @ R.T + t
    write_results(out_root / FULL, MethodResult(
        method=FULL, sequence=seq.name, body=cam_body, diagnostics=diag, config={}, coord_frame="camera",
        scene_vertices=scene_cam, body_contacts=contacts, hit_points=hits.astype(np.float32),
        hit_frames=hit_frames, hit_vertex_ids=np.zeros(3 * T, np.int32)))
    return [out_root / PLAIN, out_root / FULL]


def _dataset(root, generated: bool):
    """A dataset of the seated fixture (after one tiny generated ``quick`` sequence if ``generated``) with
    both methods' results on every sequence: (data, [PLAIN root, FULL root], sequence names)."""
    data = root / "data"
    if generated:
        from synth.config import load_config
        from synth.generate import generate

        tiny = {"sequences": 1, "motion": {"frames": 2}, "render": {"width": 160, "height": 120}}
        generate(load_config("quick", tiny), data, progress=False)
    else:
        write_dataset_manifest(data, config={"fixture": "seated"}, seed=0)
    write_sequence(data, seated_sequence(T=2))
    names = sorted(p.name for p in data.iterdir() if (p / "sequence.json").is_file() and p.name != "seated")
    names.append("seated")
    for name in names:
        _results(read_sequence(data / name), root / "results")
    return data, [root / "results" / PLAIN, root / "results" / FULL], names


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    return _dataset(tmp_path_factory.mktemp("quick"), generated=True)


@pytest.fixture(scope="module")
def seated(tmp_path_factory):
    return _dataset(tmp_path_factory.mktemp("seated"), generated=False)


def _read_back(path) -> dict[str, set[int]]:
    """{entity path: frames with data on the 'frame' timeline}, from Rerun's RRD reader."""
    frames: dict[str, set[int]] = {}
    reader = RrdReader(path)
    (store,) = reader.recordings()
    for chunk in reader.stream(store=store):
        entry = frames.setdefault(chunk.entity_path.lstrip("/"), set())
        if not chunk.is_static and "frame" in chunk.timeline_names:
            entry.update(chunk.to_record_batch().column("frame").to_pylist())
    assert reader.blueprints(), "the default blueprint is missing"
    return frames


def _expected(seq: str) -> tuple[set[str], set[str]]:
    """(per-frame entities, static-only entities) of one sequence with both methods."""
    per_frame = {"world/camera/image", "world/camera/image/keypoints", "world/gt/scene", "world/gt/body",
                 "world/gt/contacts", "world/gt/scene_contacts",
                 "plots/deform_err_mm/undeformed", "plots/deform_err_region_mm/undeformed"}
    for m in (PLAIN, FULL):
        per_frame |= {f"world/methods/{m}/body", f"world/methods/{m}/contacts", f"plots/pje_mm/{m}",
                      f"plots/deform_err_mm/{m}"}
    per_frame |= {f"world/methods/{FULL}/scene", f"world/methods/{FULL}/hits"}
    static = {"world", "world/camera", "world/scene/rest", "info"}
    return {f"{seq}/{e}" for e in per_frame}, {f"{seq}/{e}" for e in static}


@pytest.fixture(scope="module")
def one_sequence(quick, tmp_path_factory):
    data, results, names = quick
    out = tmp_path_factory.mktemp("one") / "view.rrd"
    return write_view(data, results, names[0], out), names[0], data


@pytest.mark.slow
def test_every_entity_and_frame_is_in_the_file(one_sequence):
    summary, name, _ = one_sequence
    found = _read_back(summary.path)
    per_frame, static = _expected(name)
    stored = {p for p in found if p.startswith(name)}
    missing = (per_frame | static) - stored
    assert not missing, f"entities missing from the .rrd: {sorted(missing)}"
    T = summary.frames[name]
    assert T == 2
    for path in per_frame:
        if "deform_err_region_mm" not in path:  # frames without a deformed region have no value
            assert found[path] == set(range(T)), path
    assert set(summary.entities) == stored
    assert summary.sequences == [name] and summary.methods[name] == [PLAIN, FULL]
    assert summary.num_bytes == summary.path.stat().st_size > 0
    assert not [p for p in summary.path.parent.iterdir() if p.name.startswith(".")]  # no temporary left


@pytest.mark.slow
def test_camera_frame_results_land_in_the_world_frame(one_sequence):
    """FULL is the ground truth in camera coordinates: its PJE and deformation error read back as 0."""
    summary, name, data = one_sequence
    reader = RrdReader(summary.path)
    values = {}
    for chunk in reader.stream():
        path = chunk.entity_path.lstrip("/")
        if "/plots/" in path and not chunk.is_static:
            values.setdefault(path, []).extend(v[0] for v in chunk.to_record_batch().column("Scalars:scalars")
                                               .to_pylist())
        if path == f"{name}/world/methods/{FULL}/hits" and not chunk.is_static:
            hits = np.concatenate([np.asarray(p, np.float64).reshape(-1, 3)
                                   for p in chunk.to_record_batch().column("Points3D:positions").to_pylist()])
    assert max(values[f"{name}/plots/pje_mm/{FULL}"]) < 1.0
    assert max(values[f"{name}/plots/deform_err_mm/{FULL}"]) < 1e-3
    assert min(values[f"{name}/plots/pje_mm/{PLAIN}"]) > 40.0  # moved by 5 cm
    rest = read_sequence(data / name, load_frames="lazy").scene.vertices
    assert np.allclose(hits, np.tile(rest[:3], (summary.frames[name], 1)), atol=1e-5)


@pytest.mark.slow
def test_the_command_writes_every_sequence_by_default(quick, tmp_path, capsys, monkeypatch):
    import validation.view as view

    data, results, names = quick
    spawned = []
    monkeypatch.setattr(view.subprocess, "Popen", lambda cmd, **kw: spawned.append(cmd))
    parser = argparse.ArgumentParser()
    view_cli.add_parser(parser.add_subparsers())
    out = tmp_path / "all.rrd"
    args = parser.parse_args(["view", str(data), str(results[1]), "--out", str(out), "--spawn"])
    assert args.func(args) == 0
    assert f"rerun {out}" in capsys.readouterr().out
    assert spawned and spawned[0][-2:] == ["rerun_cli", str(out)]  # the viewer opens the finished file
    found = _read_back(out)
    for name in names:
        assert f"{name}/world/methods/{FULL}/scene" in found and f"{name}/world/methods/{PLAIN}/body" not in found
        assert found[f"{name}/world/gt/body"] == {0, 1}


def test_a_sequence_that_does_not_exist_is_named(seated, tmp_path, capsys):
    data, results, _ = seated
    with pytest.raises(ValueError, match="'no_such_seq' is not in"):
        write_view(data, results, "no_such_seq", tmp_path / "v.rrd")
    parser = argparse.ArgumentParser()
    view_cli.add_parser(parser.add_subparsers())
    args = parser.parse_args(["view", str(data), "--sequence", "no_such_seq", "--out", str(tmp_path / "v.rrd")])
    assert args.func(args) == 2
    assert "no_such_seq" in capsys.readouterr().err
    assert not (tmp_path / "v.rrd").exists()


def test_results_of_another_dataset_are_named(seated, tmp_path):
    data, results, names = seated
    other = tmp_path / "other" / PLAIN
    shutil.copytree(results[0] / names[0], other / "seq9999_elsewhere")
    with pytest.raises(ValueError, match="seq9999_elsewhere.*another dataset"):
        write_view(data, [other], None, tmp_path / "v.rrd")
    longer = tmp_path / "longer" / PLAIN
    shutil.copytree(results[0] / names[0], longer / names[0])
    header = longer / names[0] / "result.json"
    header.write_text(json.dumps({**json.loads(header.read_text()), "num_frames": 7}))
    with pytest.raises(ValueError, match=f"{names[0]}.*another dataset.*num_frames"):
        write_view(data, [longer], names[0], tmp_path / "v.rrd")
    with pytest.raises(ValueError, match=f"method '{PLAIN}' on '{names[0]}': given twice"):
        write_view(data, [results[0], results[0]], names[0], tmp_path / "v.rrd")
    assert not (tmp_path / "v.rrd").exists()


def test_a_failed_write_leaves_no_file(seated, tmp_path, monkeypatch):
    import validation.view as view

    data, _, names = seated

    def broken(*args):
        raise RuntimeError("disk full")

    monkeypatch.setattr(view, "_log_sequence", broken)
    (tmp_path / "v.rrd").write_bytes(b"previous")
    with pytest.raises(RuntimeError, match="disk full"):
        write_view(data, [], names[0], tmp_path / "v.rrd")
    assert (tmp_path / "v.rrd").read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.rrd"]
    with pytest.raises(ValueError, match="ending in .rrd"):
        write_view(data, [], names[0], tmp_path / "v.txt")


def test_loaded_results_must_belong_to_their_sequence(seated, tmp_path):
    data, results, names = seated
    seq = read_sequence(data / names[0], load_frames="lazy")
    with pytest.raises(ValueError, match="of sequence\\(s\\) \\['elsewhere'\\]"):
        write_recording([seq], {"elsewhere": {}}, tmp_path / "v.rrd")
    from mcd.io import read_results

    result = read_results(results[0] / names[0])
    short = MethodResult(**{**vars(result), "body": BodyParamsNP(**{
        k: v[:1] if k not in ("model", "model_version") else v for k, v in vars(result.body).items()}),
        "diagnostics": result.diagnostics[:1], "body_contacts": None})
    with pytest.raises(ValueError, match=f"with 2 frames, got one of '{names[0]}' with 1"):
        write_recording([seq], {names[0]: {PLAIN: short}}, tmp_path / "v.rrd")
    assert not (tmp_path / "v.rrd").exists()


def test_error_colors_and_camera_to_world():
    c = error_colors(np.array([0.0, 5.0, 10.0, 50.0]), 10.0)
    assert c.dtype == np.uint8 and c.shape == (4, 3)
    assert (c[2] == c[3]).all() and c[0][2] > c[0][0] and c[2][0] > c[2][2]  # blue at 0, red at and above scale
    w2c = seated_sequence(T=1).camera.world_to_camera
    p = np.random.default_rng(0).normal(size=(5, 3))
    assert np.allclose(to_world(p @ w2c[:3, :3].T + w2c[:3, 3], "camera", w2c), p)
    assert to_world(p, "world", w2c) is not None and np.allclose(to_world(p, "world", w2c), p)
    with pytest.raises(ValueError, match="coord_frame"):
        to_world(p, "pixels", w2c)
