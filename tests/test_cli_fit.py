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


def test_fit_rejects_an_unknown_config_key(dataset, tmp_path):
    cfg = tmp_path / "bad.json"
    cfg.write_text(json.dumps({"stage1": {"rho_pix": 3}}))
    with pytest.raises(ValueError, match="stage1.rho_pix"):
        main(["fit", str(dataset), "--method", "smplifyx", "--out", str(tmp_path / "r"), "--config", str(cfg)])
