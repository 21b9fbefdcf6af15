"""Execute the walkthrough notebooks in place with small settings, so they are committed with their
outputs and figures (``make notebooks``). tests/test_notebooks.py re-executes them and checks that
each cell gives the same kinds of output, without errors.

    python notebooks/execute.py [NOTEBOOK ...]     # default: every notebooks/*.ipynb
"""
from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import nbformat
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parent.parent


def execute(path: Path, work: Path) -> nbformat.NotebookNode:
    """The notebook at ``path`` executed from the repository root, its outputs under ``work``."""
    book = nbformat.read(path, as_version=4)
    saved = {k: os.environ.get(k) for k in ("MCD_NOTEBOOK_SMALL", "MCD_NOTEBOOK_WORK")}
    # The kernel inherits this process's environment; the settings are restored after it ran.
    os.environ.update(MCD_NOTEBOOK_SMALL="1", MCD_NOTEBOOK_WORK=str(work))
    try:
        NotebookClient(book, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(ROOT)}}).execute()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return book


def main(paths: list[str]) -> int:
    books = [Path(p) for p in paths] or sorted((ROOT / "notebooks").glob("*.ipynb"))
    for path in books:
        with tempfile.TemporaryDirectory(prefix="mcd-notebook-") as work:
            book = execute(path, Path(work) / "out")
        tmp = path.with_name(f".{path.name}.tmp")
        nbformat.write(book, tmp)
        tmp.replace(path)
        print(f"[notebooks] executed {path.relative_to(ROOT)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
