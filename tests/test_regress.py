"""mcd regress: thresholds from a run, the comparison (10 % worse fails, 5 % better passes), the CLI."""
import copy
import json

import pytest

from mcd.io import write_dataset_manifest, write_sequence
from mcd.io._files import write_json
from mcd.tolerances import REGRESS_REL_TOL
from tests.fixtures import seated_sequence
from validation.cli import main
from validation.regress import (
    HEADLINE_METRICS, METRIC_RULES, baseline_from_report, check_baseline, compare, format_diff, load_baseline,
    tolerance_for,
)

#: A run with values like the paper's MoCapDeform rows (mm, %), contacts and deformation present.
ROW = {"pje_mm": 140.0, "v2v_mm": 141.0, "pa_pje_mm": 62.0, "pa_v2v_mm": 60.0, "non_collision_pct": 97.6,
       "deform_err_mm": 1.2, "deform_err_region_mm": 8.0, "contact_precision": 0.8, "contact_recall": 0.7,
       "seconds_per_frame": 1.9, "frames": 12, "failed_frames": 0, "per_frame_pje_mm": {}}


def report(**rows):
    return {"methods": {name: dict(row) for name, row in rows.items()}}


def worsened(row, metric, fraction):
    """``row`` with ``metric`` worse by ``fraction`` of its value."""
    out = dict(row)
    if METRIC_RULES[metric][0] == "higher":
        out[metric] = row[metric] * (1 - fraction)
    else:
        out[metric] = row[metric] * (1 + fraction)
    return out


@pytest.mark.parametrize("metric", HEADLINE_METRICS)
def test_a_ten_percent_worse_headline_metric_fails(metric):
    base = baseline_from_report(report(mcd_full=ROW, smplifyx=ROW))
    cmp = compare(report(mcd_full=worsened(ROW, metric, 0.10), smplifyx=ROW), base)
    assert not cmp.passed
    assert [(c.method, c.metric, c.status) for c in cmp.failures] == [("mcd_full", metric, "worse")]


@pytest.mark.parametrize("metric", HEADLINE_METRICS)
def test_a_small_worsening_within_tolerance_passes(metric):
    base = baseline_from_report(report(mcd_full=ROW))
    assert compare(report(mcd_full=worsened(ROW, metric, 0.5 * REGRESS_REL_TOL)), base).passed


def test_five_percent_better_everywhere_passes_and_is_reported_better():
    base = baseline_from_report(report(mcd_full=ROW))
    better = ROW
    for metric in ("pje_mm", "v2v_mm", "pa_pje_mm", "pa_v2v_mm", "non_collision_pct", "deform_err_mm",
                   "deform_err_region_mm", "contact_precision", "contact_recall"):
        better = worsened(better, metric, -0.05)
    cmp = compare(report(mcd_full=better), base)
    assert cmp.passed and {c.status for c in cmp.checks} <= {"ok", "better"}
    cmp = compare(report(mcd_full=worsened(ROW, "pje_mm", -0.2)), base)
    assert cmp.passed and {c.metric: c.status for c in cmp.checks}["pje_mm"] == "better"


def test_tolerances_follow_the_rules():
    assert tolerance_for("pje_mm", 140.0) == pytest.approx(REGRESS_REL_TOL * 140.0)
    assert tolerance_for("non_collision_pct", 97.6) == pytest.approx(REGRESS_REL_TOL * 97.6)
    assert tolerance_for("pje_mm", 0.0) == METRIC_RULES["pje_mm"][1]  # the floor
    assert tolerance_for("failed_frames", 3) == 0.0
    with pytest.raises(ValueError, match="metric: expected one of"):
        tolerance_for("pje", 1.0)


def test_counts_missing_methods_and_missing_values_fail():
    base = baseline_from_report(report(mcd_full=ROW, smplifyx=ROW))
    cmp = compare(report(mcd_full={**ROW, "failed_frames": 1}, smplifyx={**ROW, "frames": 11}), base)
    assert {(c.method, c.metric) for c in cmp.failures} == {("mcd_full", "failed_frames"), ("smplifyx", "frames")}
    cmp = compare(report(mcd_full={**ROW, "deform_err_region_mm": None}), base)
    failed = {(c.method, c.metric, c.status) for c in cmp.failures}
    assert ("mcd_full", "deform_err_region_mm", "missing") in failed
    assert ("smplifyx", "pje_mm", "missing") in failed


def test_new_methods_and_values_are_reported_not_failed():
    base = baseline_from_report(report(smplifyx={**ROW, "contact_precision": None}))
    cmp = compare(report(smplifyx=ROW, posa=ROW), base)
    assert cmp.passed
    new = {(c.method, c.metric) for c in cmp.checks if c.status == "new"}
    assert new == {("smplifyx", "contact_precision"), ("posa", "(all)")}


def test_diff_table_names_method_metric_expected_got_allowed():
    base = baseline_from_report(report(mcd_full=ROW))
    cmp = compare(report(mcd_full={**ROW, "pje_mm": 160.0}), base)
    text = format_diff(cmp, only=("worse", "missing"))
    head, rule, row = text.splitlines()
    assert head.split() == ["method", "metric", "expected", "got", "allowed", "status"]
    assert row.split() == ["mcd_full", "pje_mm", "140", "160", "<=", "147", "WORSE"]


def test_baseline_file_round_trip_and_validation(tmp_path):
    base = baseline_from_report(report(mcd_full=ROW), meta={"preset": "quick", "seed": 0})
    path = write_json(tmp_path / "quick.json", base)
    assert load_baseline(path) == base
    assert not list(tmp_path.glob(".*"))  # the atomic write left no temporary behind
    bad = copy.deepcopy(base)
    bad["methods"]["mcd_full"]["pje_mm"]["direction"] = "smaller"
    with pytest.raises(ValueError, match=r"methods\.mcd_full\.pje_mm\.direction"):
        check_baseline(bad)
    with pytest.raises(ValueError, match="kind"):
        check_baseline({"methods": {}})


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("regress_data")
    write_sequence(root, seated_sequence(T=1))
    write_dataset_manifest(root, config={"fixture": "seated"}, seed=0)
    return root


@pytest.mark.slow
def test_cli_update_then_pass_then_a_perturbed_loss_weight_fails(dataset, tmp_path, capsys):
    baseline = tmp_path / "baseline.json"
    common = ["--data", str(dataset), "--methods", "smplifyx", "--baseline", str(baseline), "--no-progress"]
    assert main(["regress", *common]) == 2  # no baseline yet
    assert "mcd regress --update" in capsys.readouterr().err
    assert main(["regress", "--update", *common]) == 0
    stored = json.loads(baseline.read_text())
    assert stored["methods"]["smplifyx"]["pje_mm"]["direction"] == "lower"
    assert stored["fit_config"]["stage1"]["rho_px"] == 100.0
    capsys.readouterr()
    assert main(["regress", *common]) == 0  # same seed and config: the same numbers
    assert "PASS" in capsys.readouterr().out
    # The Stage-1 reprojection robustifier 50x too tight: keypoints barely pull, the fit degrades.
    perturbed = tmp_path / "perturbed.json"
    perturbed.write_text(json.dumps({"stage1": {"rho_px": 2.0}}))
    assert main(["regress", *common, "--config", str(perturbed)]) == 1
    out = capsys.readouterr().out
    assert "FAIL" in out
    flagged = {line.split()[1] for line in out.splitlines() if line.startswith("smplifyx") and "WORSE" in line}
    assert flagged & set(HEADLINE_METRICS), out
