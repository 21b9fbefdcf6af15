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
