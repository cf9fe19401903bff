"""Every notebook in notebooks/ runs from top to bottom, and ruff finds nothing to lint in them.

Each `notebooks/*.ipynb` becomes one test, so a new notebook is picked up without editing this
file. A notebook is executed by nbclient in a fresh IPython kernel, with the notebooks folder
as its working directory, matplotlib's non-interactive Agg backend (no display is needed) and
the test suite's XLA_FLAGS (conftest.py: MJX's CPU flag and a cheaper compile). Notebooks
check their own claims with `assert`, so a failed check fails the test.
"""

import os
import subprocess
import sys
from pathlib import Path

import nbformat
import pytest
from jupyter_client.kernelspec import KernelSpecManager
from jupyter_client.manager import KernelManager
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = ROOT / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
CELL_TIMEOUT_S = 300  # generous: a notebook is meant to run in well under a minute in total
KERNEL_ENV = {"MPLBACKEND": "Agg", "XLA_FLAGS": os.environ["XLA_FLAGS"]}  # set by conftest.py


def _kernel_manager() -> KernelManager:
    """A manager for ipykernel's own "python3" kernel, running this interpreter.

    With no kernel directories to search, the kernelspec manager falls back to ipykernel's
    native spec, whose command is built from `sys.executable`. So a fresh virtual environment
    with ipykernel installed needs no `ipykernel install`, and a "python3" kernelspec that
    points at some other Python (a user-wide one in ~/.local/share/jupyter) cannot hijack the
    run and import a different lagrax, or none.
    """
    specs = KernelSpecManager(kernel_dirs=[], ensure_native_kernel=True)
    return KernelManager(kernel_name="python3", kernel_spec_manager=specs)


def test_notebooks_are_found():
    assert NOTEBOOKS, f"no notebooks found in {NOTEBOOK_DIR}"


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path: Path):
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(
        nb,
        km=_kernel_manager(),
        timeout=CELL_TIMEOUT_S,
        resources={"metadata": {"path": str(NOTEBOOK_DIR)}},  # the kernel's working directory
    )
    # The kernel inherits this process's environment plus the settings above (overriding any
    # XLA_FLAGS or MPLBACKEND already set). Raises CellExecutionError, with the failing cell
    # and its traceback, if any cell fails.
    client.execute(env={**os.environ, **KERNEL_ENV})


def test_notebooks_pass_ruff_lint():
    # The lint rules are the project's own (pyproject.toml), found from the repository root.
    result = subprocess.run(
        [sys.executable, "-m", "ruff", "check", "--no-cache", "notebooks/"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, f"ruff check notebooks/ failed:\n{result.stdout}{result.stderr}"
