"""Execute the walkthrough notebooks with small settings (their outputs stay out of git)."""
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    monkeypatch.setenv("MCD_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("MCD_NOTEBOOK_WORK", str(tmp_path))
    book = nbformat.read(path, as_version=4)
    assert all(not c.get("outputs") for c in book.cells if c.cell_type == "code"), "commit notebooks stripped"
    NotebookClient(book, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(path.parent.parent)}}).execute()
