"""The walkthrough notebooks are committed executed (notebooks/execute.py, small settings); a fresh
execution gives the same cells, each with the same kinds of output and no error."""
from pathlib import Path

import nbformat
import pytest

from notebooks.execute import execute

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


def _output_kinds(cell) -> tuple[bool, list[tuple[str, tuple[str, ...]]]]:
    """Whether the cell prints to stdout, and (output type, MIME types) of its results and displays.

    Text and numbers may differ between runs, and so may how stdout is chunked and what libraries
    log on stderr (compile caches, warnings).
    """
    outputs = cell.get("outputs", [])
    printed = any(o["output_type"] == "stream" and o.get("name") == "stdout" for o in outputs)
    return printed, [(o["output_type"], tuple(sorted(o.get("data", {})))) for o in outputs
                     if o["output_type"] in ("execute_result", "display_data")]


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_reexecutes_to_the_committed_cells(path, tmp_path):
    committed = nbformat.read(path, as_version=4)
    code = [c for c in committed.cells if c.cell_type == "code"]
    assert code and all(c.get("execution_count") for c in code), f"{path.name}: commit it executed (make notebooks)"
    fresh = execute(path, tmp_path / "out")
    for i, (new, old) in enumerate(zip(fresh.cells, committed.cells)):
        if new.cell_type != "code":
            continue
        assert not [o for o in new.outputs if o["output_type"] == "error"], f"{path.name} cell {i} raised"
        assert _output_kinds(new) == _output_kinds(old), f"{path.name} cell {i}: other outputs than committed"
