"""mcd bench and its report: metrics, run info, Markdown table in the paper's layout, figures that decode."""
import json
import re

import cv2
import numpy as np
import pytest
import trimesh

from mcd.io import write_dataset_manifest, write_sequence
from tests.fixtures import seated_sequence
from validation.cli import main
from validation.evaluate import METRIC_KEYS
from validation.report import (
    FIGURES, choose_frame, extra_table, ordered_methods, paint_mesh, paper_table, zoom_intrinsics,
)


@pytest.fixture(scope="module")
def bench_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    data = root / "data"
    write_sequence(data, seated_sequence(T=2))
    write_dataset_manifest(data, config={"fixture": "seated"}, seed=0)
    out = root / "out"
    rc = main(["bench", "--data", str(data), "--methods", "smplifyx", "--seed", "3", "--out", str(out),
               "--no-progress"])
    return rc, out


@pytest.mark.slow
def test_bench_writes_metrics_in_the_evaluate_schema(bench_run):
    rc, out = bench_run
    assert rc == 0
    metrics = json.loads((out / "metrics.json").read_text())
    row = metrics["methods"]["smplifyx"]
    assert set(METRIC_KEYS) <= set(row)
    assert row["frames"] == 2 and row["failed_frames"] == 0
    assert all(np.isfinite(row[k]) for k in ("pje_mm", "v2v_mm", "pa_pje_mm", "pa_v2v_mm", "non_collision_pct"))
    assert "undeformed" in metrics


@pytest.mark.slow
def test_bench_stores_config_seed_and_versions(bench_run):
    _, out = bench_run
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "done" and run["failures"] == []
    assert run["seed"] == 3 and run["fit_config"]["seed"] == 3
    assert run["methods"] == ["smplifyx"]
    assert {"torch", "numpy", "anny", "mcd"} <= set(run["package_versions"])
    stored = json.loads((out / "results" / "smplifyx" / "seated" / "config.json").read_text())
    assert stored["seed"] == 3


@pytest.mark.slow
def test_report_lists_the_method_and_links_decodable_figures(bench_run):
    _, out = bench_run
    text = (out / "report.md").read_text()
    assert "| Method | PJE | V2V | p.PJE | p.V2V | non-col |" in text
    assert re.search(r"^\| SMPLify-X \| [\d.]+ \| [\d.]+ \| [\d.]+ \| [\d.]+ \| [\d.]+% \|$", text, re.M)
    assert "rest scene (no deformation)" in text
    for name in FIGURES:
        assert f"]({name}.png)" in text
        image = cv2.imread(str(out / f"{name}.png"))
        assert image is not None and image.shape[0] > 100 and image.shape[1] > 100
        assert image.std() > 5  # not a blank canvas


def _row(pje, nc, region=None):
    return {"pje_mm": pje, "v2v_mm": pje + 5, "pa_pje_mm": pje / 2, "pa_v2v_mm": pje / 2 + 1,
            "non_collision_pct": nc, "deform_err_mm": 1.0, "deform_err_region_mm": region,
            "contact_precision": None, "contact_recall": None, "seconds_per_frame": 1.5, "frames": 4,
            "failed_frames": 0}


def test_paper_table_rows_in_paper_order_best_bold_second_bold_italic():
    metrics = {"methods": {"mcd_full": _row(100.0, 99.0, 3.0), "smplifyx": _row(200.0, 92.0),
                           "mcd_s1s2": _row(120.0, 95.0), "custom": _row(300.0, 90.0)},
               "undeformed": {"deform_err_mm": 2.0, "deform_err_region_mm": 9.0}}
    assert ordered_methods(metrics["methods"]) == ["smplifyx", "mcd_s1s2", "mcd_full", "custom"]
    lines = paper_table(metrics).splitlines()
    assert lines[0] == "| Method | PJE | V2V | p.PJE | p.V2V | non-col |"
    assert [ln.split("|")[1].strip() for ln in lines[2:]] == [
        "SMPLify-X", "MoCapDeform (s1+s2)", "MoCapDeform (full)", "custom"]
    full, s1s2 = lines[4], lines[3]
    assert "**100.00**" in full and "***120.00***" in s1s2 and "**99.00%**" in full and "***95.00%***" in s1s2
    assert "*" not in lines[2] and "*" not in lines[5]
    extra = extra_table(metrics)
    assert "| rest scene (no deformation) | 2.00 | 9.00 |" in extra
    assert "**3.00**" not in extra  # a single value in a column is not ranked
    assert "**1.00**" not in extra and "***1.00***" not in extra  # all equal: nothing is ranked


def test_paint_mesh_covers_the_projected_box_and_culls_what_is_behind():
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    box = trimesh.creation.box((0.4, 0.3, 0.2))
    verts = box.vertices + [0.1, -0.05, 2.0]
    img = paint_mesh(np.zeros((240, 320, 3), np.uint8), verts, box.faces, K, np.zeros(5), (1.0, 0.5, 0.0))
    ys, xs = np.nonzero(img.any(2))
    uv, _ = cv2.projectPoints(verts, np.zeros(3), np.zeros(3), K, np.zeros(5))
    uv = uv[:, 0]
    assert abs(xs.min() - uv[:, 0].min()) <= 1.0 and abs(xs.max() - uv[:, 0].max()) <= 1.0
    assert abs(ys.min() - uv[:, 1].min()) <= 1.0 and abs(ys.max() - uv[:, 1].max()) <= 1.0
    behind = paint_mesh(np.zeros((240, 320, 3), np.uint8), verts * [1, 1, -1], box.faces[:, ::-1], K, np.zeros(5),
                        (1.0, 1.0, 1.0))
    assert not behind.any()
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        paint_mesh(np.zeros((4, 4)), verts, box.faces, K, np.zeros(5), (1, 1, 1))


def test_zoom_intrinsics_matches_cv2_resize_of_a_crop():
    K = np.array([[250.0, 0, 150], [0, 260.0, 110], [0, 0, 1]])
    box, s = (40, 30, 200, 150), 2.5
    pts = np.array([[0.1, 0.2, 2.0], [-0.3, 0.1, 3.0]])
    uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, np.zeros(5))
    uvz, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), zoom_intrinsics(K, box, s), np.zeros(5))
    expected = s * (uv[:, 0] - [box[0], box[1]] + 0.5) - 0.5
    np.testing.assert_allclose(uvz[:, 0], expected, atol=1e-9)


def test_choose_frame_takes_the_largest_ground_truth_deformation():
    seq = seated_sequence(T=3)
    assert choose_frame([seq]).frame == 1  # nothing deforms: the middle frame
    seq.gt.scene_vertices[2, :10, 2] -= 0.02
    seq.gt.scene_vertices[0, :10, 2] -= 0.01
    choice = choose_frame([seq])
    assert (choice.sequence, choice.frame) == (0, 2) and "20.0 mm" in choice.reason


def test_bench_config_sections_and_seed(tmp_path):
    from validation.bench import load_bench_config

    path = tmp_path / "bench.yaml"
    path.write_text("generator: {sequences: 3}\nfit: {stage1: {rho_px: 80.0}}\n")
    cfg = load_bench_config(path, seed=7)
    assert cfg.generator == {"sequences": 3} and cfg.seed == 7
    assert cfg.fit.stage1.rho_px == 80.0 and cfg.fit.seed == 7
    path.write_text("fitting: {}\n")
    with pytest.raises(ValueError, match=r"unknown section\(s\) \['fitting'\]"):
        load_bench_config(path)
    path.write_text("fit: {stage1: {rho_pix: 1}}\n")
    with pytest.raises(ValueError, match="stage1.rho_pix"):
        load_bench_config(path)
