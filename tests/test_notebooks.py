"""Every notebook in notebooks/ runs top to bottom at tiny sizes (DQJAX_QUICK=1), so none can rot,
and is committed with its outputs (``make notebooks``), so a reader sees them without running it.

The kernel is the current interpreter's ipykernel (jupyter_client starts the native ``python3``
kernel with ``sys.executable``), so a fresh ``.venv`` needs no kernel installation.
"""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient
from test_experiments import _run  # the same runner and output checks (tests/ is on sys.path)

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
# A code cell that produces no output by design (imports, definitions) carries this tag in its
# metadata ("tags": ["no-output"]); every other code cell must be committed with its outputs.
NO_OUTPUT_TAG = "no-output"


def test_notebooks_are_found():
    names = {p.name for p in NOTEBOOKS}
    assert {"quickstart.ipynb", "sweep_exploration.ipynb"} <= names


def test_gain_tuning_experiment(tmp_path):
    """experiments/gain_tuning.py at its --quick size writes its outputs. It runs here, in this
    file's worker and before the notebooks: gain_tuning.ipynb's quick programs are the same
    (dt, steps, plant, weights, batch), and the notebook reads them from the cache this writes
    (52 s alone, 26 s after it, on the 2-core CPU)."""
    out, _ = _run("gain_tuning", tmp_path)
    assert (out / "summary.json").is_file()


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(path, tmp_path, monkeypatch):
    monkeypatch.setenv("DQJAX_QUICK", "1")
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.delenv("DQJAX_RESULTS", raising=False)
    nb = nbformat.read(path, as_version=4)
    # The kernel reads and writes the suite's compilation cache (conftest's DQJAX_CACHE_DIR, in
    # its environment), as dqjax's command line and experiments do: programs that a test or
    # another notebook compiled are not compiled again. It runs with float64 enabled, as the
    # suite does (conftest; every array has an explicit dtype): JAX's cache key holds that
    # setting, and gain_tuning.ipynb's quick programs are those of the gain-tuning experiment
    # (test_gain_tuning_experiment, above), compiled once for both. Only this in-memory copy gets
    # the cell; `make notebooks` runs the committed notebooks as a user does.
    setup = (
        "import jax\njax.config.update('jax_enable_x64', True)\n"
        "from dqjax.parallel import enable_compilation_cache\nenable_compilation_cache()"
    )
    nb.cells.insert(0, nbformat.v4.new_code_cell(setup))
    client = NotebookClient(
        nb,
        kernel_name="python3",
        timeout=600,
        resources={"metadata": {"path": str(tmp_path)}},
    )
    client.execute()
    errors = [
        out
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.get("outputs", [])
        if out.get("output_type") == "error"
    ]
    assert not errors
    # every code cell ran and the plots were produced
    assert all(c.get("execution_count") for c in nb.cells if c.cell_type == "code")
    images = [
        o
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.get("outputs", [])
        if "image/png" in o.get("data", {})
    ]
    assert images, "the notebook should show at least one figure"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_committed_notebook_has_outputs(path):
    """Every code cell of the committed file has outputs (a figure, a table, printed numbers),
    unless it is tagged ``no-output``; and no cell has an error output."""
    nb = nbformat.read(path, as_version=4)
    missing = [
        i
        for i, cell in enumerate(nb.cells)
        if cell.cell_type == "code"
        and cell.source.strip()
        and not cell.get("outputs")
        and NO_OUTPUT_TAG not in cell.metadata.get("tags", [])
    ]
    assert not missing, (
        f"{path.name}: code cells {missing} have no outputs: run `make notebooks` "
        f"(notebooks/execute.py) and commit the result, or tag a cell {NO_OUTPUT_TAG!r}"
    )
    errors = [
        i
        for i, cell in enumerate(nb.cells)
        if cell.cell_type == "code"
        and any(o.get("output_type") == "error" for o in cell.get("outputs", []))
    ]
    assert not errors, f"{path.name}: cells {errors} were committed with an error"
