import json

import numpy as np
import pytest

from mcd.io import write_dataset_manifest, write_sequence
from tests.fixtures import seated_sequence
from validation.cli import main


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    write_sequence(root, seated_sequence(T=3))
    write_dataset_manifest(root, config={"fixture": "seated"}, seed=0)
    return root


@pytest.mark.slow
def test_fit_and_evaluate_smplifyx_end_to_end(dataset, tmp_path):
    out = tmp_path / "res"
    assert main(["fit", str(dataset), "--method", "smplifyx", "--out", str(out)]) == 0
    assert (out / "seated" / "result.json").is_file()
    report_path = tmp_path / "m.json"
    assert main(["evaluate", str(dataset), str(out), "--json", str(report_path)]) == 0
    report = json.loads(report_path.read_text())
    row = report["methods"]["smplifyx"]
    for key in ("pje_mm", "v2v_mm", "pa_pje_mm", "pa_v2v_mm", "non_collision_pct", "deform_err_mm",
                "deform_err_region_mm", "contact_precision", "contact_recall", "seconds_per_frame",
                "frames", "failed_frames"):
        assert key in row
    assert row["frames"] == 3 and row["failed_frames"] == 0
    assert all(np.isfinite(row[k]) for k in ("pje_mm", "v2v_mm", "pa_pje_mm", "pa_v2v_mm"))
    assert row["pa_pje_mm"] <= row["pje_mm"]
    assert 0.0 <= row["non_collision_pct"] <= 100.0
    assert report["undeformed"]["deform_err_mm"] < 1e-3  # GT scene stored as float32
    # Resuming into a folder of another method's results is refused, the results kept.
    before = (out / "seated" / "body_params.npz").read_bytes()
    assert main(["fit", str(dataset), "--method", "mcd_s1s2", "--out", str(out)]) == 2
    assert (out / "seated" / "body_params.npz").read_bytes() == before


def test_fit_rejects_an_unknown_config_key_and_a_file_as_out(dataset, tmp_path, capsys):
    cfg = tmp_path / "bad.json"
    cfg.write_text(json.dumps({"stage1": {"rho_pix": 3}}))
    assert main(["fit", str(dataset), "--method", "smplifyx", "--out", str(tmp_path / "r"), "--config", str(cfg)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "stage1.rho_pix" in err[0]
    assert not (tmp_path / "r").exists()
    (tmp_path / "file").write_text("x")
    assert main(["fit", str(dataset), "--method", "smplifyx", "--out", str(tmp_path / "file")]) == 2
    assert "--out is a file" in capsys.readouterr().err


def test_an_unwritable_out_is_one_line(dataset, tmp_path, capsys, monkeypatch):
    (tmp_path / "file").write_text("x")
    assert main(["fit", str(dataset), "--method", "smplifyx", "--out", str(tmp_path / "file" / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"[mcd fit] {tmp_path / 'file' / 'r'}: Not a directory"]
    # A read-only folder (root ignores permission bits, so the refusal is the file system's own).
    import pathlib

    def read_only(self, *args, **kwargs):
        raise PermissionError(30, "Read-only file system", str(self))

    monkeypatch.setattr(pathlib.Path, "mkdir", read_only)
    assert main(["fit", str(dataset), "--method", "smplifyx", "--out", str(tmp_path / "ro")]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [f"[mcd fit] {tmp_path / 'ro'}: Read-only file system"]


def _truth_result(seq, fingerprint):
    from mcd.io.results import MethodResult

    return MethodResult(method="smplifyx", sequence=seq.name, body=seq.gt.body,
                        diagnostics=[{"flags": []} for _ in seq.frames], config={}, data_fingerprint=fingerprint)


def _never_fit(*args, **kwargs):
    raise AssertionError("nothing should be fitted")


def test_fit_refuses_foreign_folders_and_writes_nothing_first(dataset, tmp_path, monkeypatch):
    import validation.fit as fit
    from mcd.io import read_sequence, write_results

    monkeypatch.setattr(fit, "fit_sequence", _never_fit)
    seq = read_sequence(dataset / "seated", load_frames="lazy")
    # Results without a run.json: which run wrote them is unknown.
    out = tmp_path / "orphans"
    write_results(out, _truth_result(seq, seq.fingerprint()))
    with pytest.raises(ValueError, match="no run.json"):
        fit.fit_dataset(dataset, "smplifyx", out, fit.FitConfig(), progress=False)
    assert not (out / "run.json").exists()
    # Data that does not exist: no results folder is started.
    with pytest.raises(ValueError, match="nowhere: no such file or directory"):
        fit.fit_dataset(tmp_path / "nowhere", "smplifyx", tmp_path / "new", fit.FitConfig(), progress=False)
    assert not (tmp_path / "new").exists()


def test_resume_checks_the_data_and_the_sequence_name(dataset, tmp_path, monkeypatch):
    import shutil

    import validation.fit as fit
    from mcd.io import read_sequence, write_results

    monkeypatch.setattr(fit, "fit_sequence", _never_fit)
    seq = read_sequence(dataset / "seated", load_frames="lazy")
    cfg = fit.FitConfig()
    # A completed result of the same data is kept, even from a folder renamed after it was written.
    renamed = tmp_path / "data"
    shutil.copytree(dataset, renamed)
    (renamed / "seated").rename(renamed / "renamed")
    out = tmp_path / "res"
    fit.fit_dataset(renamed / "renamed", "smplifyx", out, cfg, progress=False)  # fails: fitting is disabled
    write_results(out, _truth_result(seq, seq.fingerprint()), overwrite=True)
    assert fit.fit_dataset(renamed / "renamed", "smplifyx", out, cfg, progress=False) == []
    # A completed result of other data is not taken as done: the sequence is reported.
    write_results(out, _truth_result(seq, "0" * 64), overwrite=True)
    failures = fit.fit_dataset(renamed / "renamed", "smplifyx", out, cfg, progress=False)
    assert len(failures) == 1 and "fitted on other data" in failures[0]["error"]


def test_a_scene_in_millimetres_is_refused(tmp_path):
    import dataclasses

    from mcd.pipeline import FitConfig, fit_sequence

    seq = seated_sequence(T=2)
    mm = dataclasses.replace(seq, scene=dataclasses.replace(seq.scene, vertices=seq.scene.vertices * 1000.0))
    with pytest.raises(ValueError, match=r"sequence 'seated': scene extent .* expected metres.*millimetres"):
        fit_sequence(mm, "smplifyx", FitConfig())


def test_a_run_of_mostly_failed_frames_warns_and_strict_exits_3(tmp_path, capsys):
    from mcd.io import write_dataset_manifest, write_sequence

    seq = seated_sequence(T=2, name="blind")
    for f in seq.frames:
        f.keypoints = np.zeros_like(np.asarray(f.keypoints))  # a detector that saw nobody
    data = tmp_path / "data"
    write_sequence(data, seq)
    write_dataset_manifest(data, config={"fixture": "blind"}, seed=0)
    assert main(["fit", str(data), "--method", "smplifyx", "--out", str(tmp_path / "a")]) == 0
    err = capsys.readouterr().err
    assert "warning: smplifyx: 2 of 2 frames failed or fell back (no_keypoints 2)" in err
    assert main(["fit", str(data), "--method", "smplifyx", "--out", str(tmp_path / "b"), "--strict"]) == 3
    assert "--strict" in capsys.readouterr().err
    assert (tmp_path / "b" / "blind" / "result.json").is_file()  # written all the same


def test_evaluate_errors_are_one_line_with_exit_2(dataset, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["evaluate", str(dataset), str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no results in this folder" in err[0]


def test_prox_reader_options_build_its_config():
    from mcd.io.prox import ProxRecordingConfig
    from validation.cli import build_parser
    from validation.cli.fit import build_prox_config

    args = build_parser().parse_args(["fit", "rec", "--method", "mcd_full", "--out", "o", "--no-flip",
                                      "--intrinsics", "calibration", "--image-size", "640", "480",
                                      "--deformable-labels", "sofa", "cushion", "--fps", "15", "--start", "2"])
    assert build_prox_config(args) == ProxRecordingConfig(
        flip_images=False, intrinsics="calibration", image_size=(640, 480), deformable_labels=("sofa", "cushion"),
        fps=15.0, start=2)
    assert build_prox_config(build_parser().parse_args(["fit", "r", "--method", "smplifyx", "--out", "o"])) == \
        ProxRecordingConfig()
