"""Each notebook executes headless (nbclient, the venv's python3 kernel) on a tiny run and shows figures.

The run is trained here the way ``tests/test_svi.py`` does (simulated crowd, tiny config, 2+2 SVI steps)
and forecast with ``inference.predict``; ``BNSP_RUN`` points the kernel at it. Notebooks are committed
without outputs; this test is what executes them.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
NAMES = ("force_confidence.ipynb", "uncertainty_diagnostics.ipynb")
CELL_TIMEOUT_S = 600  # a hang guard only: nbclient stops a cell that runs longer

pytestmark = pytest.mark.filterwarnings("ignore:.*requires_grad=False")


def _make_tiny_run():
    spec = importlib.util.spec_from_file_location("_diag_tests", Path(__file__).with_name("test_diagnostics.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.make_tiny_run


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return _make_tiny_run()(tmp_path_factory.mktemp("nb"))


@pytest.mark.parametrize("name", NAMES)
def test_notebook_is_committed_without_outputs(name):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert not cell.outputs and cell.execution_count is None, f"{name}: commit it without outputs"


@pytest.mark.parametrize("name", NAMES)
def test_notebook_executes_and_shows_figures(name, run_dir, monkeypatch):
    monkeypatch.setenv("BNSP_RUN", str(run_dir))  # the kernel inherits the environment
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    client = nbclient.NotebookClient(nb, kernel_name="python3", timeout=CELL_TIMEOUT_S,
                                     resources={"metadata": {"path": str(NOTEBOOKS)}})
    client.execute()  # raises CellExecutionError on the first failing cell
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, errors
    images = sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert images >= 3, f"{name}: only {images} figures in the outputs"
