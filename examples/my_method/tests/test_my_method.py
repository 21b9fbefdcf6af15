"""The example plug-in through its entry point, as a user's CI runs it (docs/ci.md): ``mcd regress
--method my_method --baseline baseline.json`` against the baseline committed beside this package."""
import json
import shutil
from pathlib import Path

import pytest

from mcd.io import write_dataset_manifest, write_sequence
from mcd.methods import installed_plugins
from tests.fixtures import seated_sequence
from validation.cli import main

BASELINE = Path(__file__).resolve().parents[1] / "baseline.json"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """The data the committed baseline was made on (its "data" field): 2 frames at 160 x 120."""
    root = tmp_path_factory.mktemp("my_method_data")
    write_sequence(root, seated_sequence(T=2, width=160, height=120))
    write_dataset_manifest(root, config={"fixture": "seated"}, seed=0)
    return root


def regress(dataset, baseline, *extra):
    return main(["regress", "--method", "my_method", "--baseline", str(baseline), "--data", str(dataset),
                 "--no-progress", *extra])


def test_the_entry_point_is_installed():
    assert installed_plugins()["my_method"] == "my_method.fit:fit"


def test_regress_passes_against_the_committed_baseline(dataset, capsys):
    assert regress(dataset, BASELINE) == 0
    assert "[mcd regress] PASS" in capsys.readouterr().out


def test_a_worse_baseline_fails_with_a_diff_and_update_accepts_the_change(dataset, tmp_path, capsys):
    strict = tmp_path / "baseline.json"
    shutil.copy(BASELINE, strict)
    content = json.loads(strict.read_text())
    content["methods"]["my_method"]["pje_mm"].update(value=1.0, tolerance=0.1)  # a PJE this method misses
    strict.write_text(json.dumps(content))
    assert regress(dataset, strict) == 1
    out = capsys.readouterr().out
    assert "[mcd regress] FAIL: 1 metric(s)" in out
    assert any(line.split()[:2] == ["my_method", "pje_mm"] and "WORSE" in line for line in out.splitlines())
    assert regress(dataset, strict, "--update") == 0
    assert regress(dataset, strict) == 0


@pytest.mark.slow
def test_the_example_runs_on_quick_through_the_entry_point(tmp_path):
    """The whole path on the `quick` preset (generated once into the regression cache, as
    ``mcd regress`` does): ``mcd fit --method my_method`` through the entry point, then ``mcd evaluate``."""
    from validation.regress import cached_dataset, default_cache_dir

    data, _ = cached_dataset("quick", 0, default_cache_dir(), progress=False)
    assert main(["fit", str(data), "--method", "my_method", "--out", str(tmp_path / "res")]) == 0
    assert main(["evaluate", str(data), str(tmp_path / "res"), "--json", str(tmp_path / "m.json")]) == 0
    row = json.loads((tmp_path / "m.json").read_text())["methods"]["my_method"]
    assert row["frames"] == 12 and row["failed_frames"] == 0 and 0 < row["pje_mm"] < 1000
