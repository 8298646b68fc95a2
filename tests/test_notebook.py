"""The quickstart notebook runs top to bottom (so it cannot rot)."""

import pathlib

import nbformat
import pytest
from nbclient import NotebookClient

REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_quickstart_runs():
    from dpcgjax.api import WEIGHTS_DIR

    if not (WEIGHTS_DIR / "cpu.npz").exists():
        pytest.fail("shipped weights dpcgjax/weights/cpu.npz are missing")
    nb = nbformat.read(REPO / "notebooks" / "quickstart.ipynb", as_version=4)
    NotebookClient(
        nb,
        timeout=600,
        kernel_name="python3",
        resources={"metadata": {"path": str(REPO / "notebooks")}},
    ).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
