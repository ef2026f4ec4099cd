"""Execute the notebooks in place, keeping their outputs, so that they are committed already run
(a reader on a code host sees the figures and tables without running anything).

    python notebooks/execute.py                        # notebooks/*.ipynb in place (make notebooks)
    python notebooks/execute.py notebooks/quickstart.ipynb
    python notebooks/execute.py --quick --out /tmp/nb  # tiny sizes, into copies: checks the script

Each notebook runs top to bottom with nbclient in the kernel ``python3`` (this interpreter's
ipykernel), in its own folder, at its full sizes: ``DQJAX_QUICK`` is removed from the kernel's
environment unless ``--quick`` is given (quick outputs are for checking, not for committing, so
``--quick`` needs ``--out``). A cell that fails stops the notebook and the file is left unchanged.

So that a second run diffs cleanly against the first, volatile metadata is removed before
writing: no execution timestamps (``cell.metadata.execution``), consecutive stream outputs merged,
the kernel fixed to ``python3`` and the Python version dropped from ``language_info``. The outputs
themselves stay: numbers are deterministic (fixed seeds), figures are PNGs of the same plots.

A code cell that produces no output by design (imports, definitions) carries the tag
``no-output`` (cell metadata ``"tags": ["no-output"]``); ``tests/test_notebooks.py`` fails if a
committed notebook has any other code cell without outputs.

Sizes: the notebooks' full sizes take about a minute each on the 2-core development CPU
(``gain_tuning`` the longest: 25 Adam iterations of 64 trials × 400 steps at 250 Hz); set
``JAX_PLATFORMS=cpu`` to keep them off a GPU.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import nbformat
from nbclient import NotebookClient

HERE = Path(__file__).resolve().parent
NO_OUTPUT_TAG = "no-output"
KERNELSPEC = {"display_name": "Python 3 (ipykernel)", "language": "python", "name": "python3"}


def strip_volatile(nb) -> None:
    """Remove what changes from run to run without changing what the notebook shows."""
    nb.metadata["kernelspec"] = dict(KERNELSPEC)
    info = nb.metadata.get("language_info")
    if isinstance(info, dict):
        info.pop("version", None)
    for cell in nb.cells:
        cell.metadata.pop("execution", None)
        cell.metadata.pop("ExecuteTime", None)  # written by some Jupyter extensions
        if cell.cell_type == "code":
            cell.outputs = _merge_streams(cell.get("outputs", []))


def _merge_streams(outputs: list) -> list:
    merged: list = []
    for out in outputs:
        prev = merged[-1] if merged else None
        if (
            prev is not None
            and out.get("output_type") == "stream"
            and prev.get("output_type") == "stream"
            and prev.get("name") == out.get("name")
        ):
            prev["text"] = prev["text"] + out["text"]
        else:
            merged.append(out)
    return merged


def cells_without_outputs(nb) -> list[int]:
    """Indices of the code cells that have source but no outputs and no ``no-output`` tag."""
    return [
        i
        for i, cell in enumerate(nb.cells)
        if cell.cell_type == "code"
        and cell.source.strip()
        and not cell.get("outputs")
        and NO_OUTPUT_TAG not in cell.metadata.get("tags", [])
    ]


def execute(path: Path, out: Path | None = None, *, quick: bool = False, timeout: int = 1800):
    """Run notebook ``path`` and write it with its outputs to ``out`` (default: in place)."""
    nb = nbformat.read(path, as_version=4)
    if quick:
        os.environ["DQJAX_QUICK"] = "1"
    else:
        os.environ.pop("DQJAX_QUICK", None)
    client = NotebookClient(
        nb,
        kernel_name="python3",
        timeout=timeout,
        record_timing=False,
        resources={"metadata": {"path": str(path.resolve().parent)}},
    )
    client.execute()
    strip_volatile(nb)
    target = out or path
    target.parent.mkdir(parents=True, exist_ok=True)
    nbformat.write(nb, target)
    return nb


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python notebooks/execute.py", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("notebooks", nargs="*", type=Path, help="default: notebooks/*.ipynb")
    parser.add_argument("--out", type=Path, help="write executed copies into this folder")
    parser.add_argument("--quick", action="store_true", help="DQJAX_QUICK=1 sizes (needs --out)")
    parser.add_argument("--timeout", type=int, default=1800, help="seconds per cell (1800)")
    args = parser.parse_args(argv)
    if args.quick and args.out is None:
        parser.error("--quick writes tiny-size outputs: give --out, not the committed notebooks")
    paths = args.notebooks or sorted(HERE.glob("*.ipynb"))
    for path in paths:
        t0 = time.perf_counter()
        target = args.out / path.name if args.out else None
        nb = execute(path, target, quick=args.quick, timeout=args.timeout)
        missing = cells_without_outputs(nb)
        note = f"; code cells without outputs (tag them {NO_OUTPUT_TAG!r}?): {missing}"
        print(
            f"{path.name}: {time.perf_counter() - t0:.0f} s -> {target or path}"
            + (note if missing else ""),
            file=sys.stderr,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
