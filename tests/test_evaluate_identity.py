"""mcd evaluate checks that results belong to the data: a fingerprint of each sequence's inputs
travels with the results, a mismatch or a partial folder is refused (issue: silent scoring of the
wrong thing). Oracle: results made from the ground truth itself, written and read back."""
import dataclasses

import numpy as np
import pytest

from mcd.io import read_sequence, write_dataset_manifest, write_sequence
from mcd.io.results import MethodResult, write_results
from tests.fixtures import seated_sequence
from validation.cli import main
from validation.evaluate import evaluate


def _dataset(root, shift_px: float = 0.0):
    """Two seated sequences "a" and "b" (keypoints moved by ``shift_px`` in x)."""
    for name in ("a", "b"):
        seq = seated_sequence(T=2, name=name)
        for f in seq.frames:
            f.keypoints = np.asarray(f.keypoints, np.float64) + np.array([shift_px, 0.0, 0.0])
        write_sequence(root, seq)
    write_dataset_manifest(root, config={"fixture": "seated"}, seed=0)
    return root


def _fit_from_truth(data, out, names=("a", "b"), fingerprint=True):
    for name in names:
        seq = read_sequence(data / name, load_frames="lazy")
        write_results(out, MethodResult(method="truth", sequence=name, body=seq.gt.body,
                                        diagnostics=[{"flags": []} for _ in seq.frames], config={},
                                        data_fingerprint=seq.fingerprint() if fingerprint else None))
    return out


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return _dataset(tmp_path_factory.mktemp("data"))


def test_fingerprint_is_of_the_inputs_and_survives_the_files(data, tmp_path):
    seq = seated_sequence(T=2, name="a")
    assert seq.fingerprint() == read_sequence(data / "a").fingerprint() == read_sequence(data / "a", "lazy").fingerprint()
    moved = seated_sequence(T=2, name="a")
    moved.frames[1].keypoints = np.asarray(moved.frames[1].keypoints) + [0.5, 0.0, 0.0]
    assert moved.fingerprint() != seq.fingerprint()
    # The ground truth is not an input: a sequence without it has the same fingerprint.
    assert dataclasses.replace(seq, gt=None).fingerprint() == seq.fingerprint()
    # Field dtypes do not matter: integer intrinsics in memory hash as the floats a file holds.
    K_int = np.rint(seq.camera.K).astype(int)
    a = dataclasses.replace(seq, camera=dataclasses.replace(seq.camera, K=K_int))
    b = dataclasses.replace(seq, camera=dataclasses.replace(seq.camera, K=K_int.astype(np.float64)))
    assert a.fingerprint() == b.fingerprint()


def test_results_of_other_data_are_refused(data, tmp_path):
    out = _fit_from_truth(data, tmp_path / "res")
    report = evaluate(data, [out])
    assert report["methods"]["truth"]["pje_mm"] < 1e-3 and report["missing"] == {}
    other = _dataset(tmp_path / "other", shift_px=1.0)  # same names, other detections
    with pytest.raises(ValueError, match="fitted on other data than sequence 'a'"):
        evaluate(other, [out])


def test_partial_and_empty_results_folders(data, tmp_path, capsys):
    out = _fit_from_truth(data, tmp_path / "res", names=("a",))
    with pytest.raises(ValueError, match=r"truth: no results for 1 of the 2 sequences .*\(b\).*--allow-partial"):
        evaluate(data, [out])
    assert evaluate(data, [out], allow_partial=True)["missing"] == {"truth": ["b"]}
    assert main(["evaluate", str(data), str(out), "--allow-partial"]) == 0
    assert "truth: scored without 1 sequence(s): b" in capsys.readouterr().out
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no results in this folder"):
        evaluate(data, [tmp_path / "empty"])
    # Scoring partially (bench, stress), a method whose every fit failed is left out, not fatal.
    assert evaluate(data, [tmp_path / "empty", out], allow_partial=True)["methods"].keys() == {"truth"}


def test_results_without_a_fingerprint_are_scored_with_a_warning(data, tmp_path, capsys):
    out = _fit_from_truth(data, tmp_path / "res", fingerprint=False)
    assert evaluate(data, [out])["methods"]["truth"]["frames"] == 4
    assert "carry no data fingerprint" in capsys.readouterr().err
    bad = MethodResult(method="m", sequence="a", body=read_sequence(data / "a").gt.body,
                       diagnostics=[{"flags": []}] * 2, config={}, data_fingerprint="abc")
    with pytest.raises(ValueError, match="data_fingerprint"):
        write_results(tmp_path / "bad", bad)
    assert not (tmp_path / "bad" / "a").exists()


def test_support_height_error_is_the_pelvis_height_error_where_soft_parts_carry_the_body(tmp_path):
    seq = seated_sequence(T=2, name="a")
    # Frame 0 rests on the soft seat, frame 1 mostly on the floor (not counted).
    seq.gt.certificates = [{"support_forces": {"seat": 600.0, "floor": 100.0}},
                           {"support_forces": {"seat": 10.0, "floor": 600.0}}]
    seq.gt.sim_meta = {"materials": {"seat": {"young": 3.0e4}}}
    write_sequence(tmp_path / "data", seq)
    write_dataset_manifest(tmp_path / "data", config={"fixture": "seated"}, seed=0)
    body = dataclasses.replace(seq.gt.body, transl=np.asarray(seq.gt.body.transl) + [[0.0, 0.0, 0.02],
                                                                                       [0.0, 0.0, -0.05]])
    write_results(tmp_path / "res", MethodResult(method="lifted", sequence="a", body=body,
                                                 diagnostics=[{"flags": []} for _ in seq.frames], config={},
                                                 data_fingerprint=seq.fingerprint()))
    report = evaluate(tmp_path / "data", [tmp_path / "res"])
    assert report["methods"]["lifted"]["support_height_err_mm"] == pytest.approx(20.0, abs=1e-3)
