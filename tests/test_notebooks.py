"""Every course notebook in notebooks/ runs top to bottom (issue 8), and is committed without outputs.

Outputs are stripped from the committed notebooks: every run regenerates them, and leaving them out
keeps diffs readable and the repository small (no embedded PNGs). notebooks/_build.py writes the
notebooks it knows from Python cell lists; for those, the committed file must match what it writes.
New notebooks (notebooks/*.ipynb) are picked up by the glob below without changes here.
"""
import glob
import importlib.util
import json
import os
import sys
import time

import nbformat
import pytest
from ipykernel.kernelspec import get_kernel_dict
from jupyter_client.kernelspec import KernelSpec
from jupyter_client.manager import KernelManager
from nbclient import NotebookClient

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NOTEBOOK_DIR = os.path.join(ROOT, "notebooks")
NOTEBOOKS = sorted(glob.glob(os.path.join(NOTEBOOK_DIR, "*.ipynb")))
CELL_TIMEOUT_S = 300  # per cell; a whole notebook should take well under a minute
KERNEL_ENV = {"MPLBACKEND": "Agg", "TQDM_DISABLE": "1"}  # no GUI windows, no progress bars in test logs


class ThisInterpreterKernel(KernelManager):
    """Every kernel is ipykernel on the interpreter running pytest (argv[0] = sys.executable), so the
    notebooks see this venv's packages whatever kernelspecs the machine has registered; nothing is
    installed anywhere. As nbclient's kernel_manager_class, it is shut down after each notebook."""

    @property
    def kernel_spec(self):
        return KernelSpec(**get_kernel_dict())


def execute(nb):
    """Run nb in a fresh kernel with notebooks/ as its working directory; raises on the first error."""
    client = NotebookClient(nb, kernel_name="python3", kernel_manager_class=ThisInterpreterKernel,
                            timeout=CELL_TIMEOUT_S, allow_errors=False, resources={"metadata": {"path": NOTEBOOK_DIR}})
    client.execute(env=dict(os.environ, **KERNEL_ENV))
    return nb


def test_kernel_runs_this_interpreter():
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(
        "import os, sys; print(sys.prefix); print(os.getcwd()); print(os.environ['MPLBACKEND'])")])
    prefix, cwd, backend = execute(nb).cells[0].outputs[0]["text"].split()
    assert (prefix, cwd, backend) == (sys.prefix, NOTEBOOK_DIR, "Agg")


@pytest.mark.parametrize("path", NOTEBOOKS, ids=os.path.basename)
def test_notebook_runs(path):
    nb = nbformat.read(path, as_version=4)
    start = time.perf_counter()
    execute(nb)
    print(f"{os.path.basename(path)}: {time.perf_counter() - start:.1f} s")  # shown with pytest -s


@pytest.mark.parametrize("path", NOTEBOOKS, ids=os.path.basename)
def test_notebook_committed_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    with_outputs = [i for i, cell in enumerate(nb.cells)
                    if cell.cell_type == "code" and (cell.outputs or cell.execution_count is not None)]
    assert not with_outputs, (f"{os.path.basename(path)}: cells {with_outputs} carry outputs; clear them "
                              "(Edit -> Clear All Outputs) or regenerate with python notebooks/_build.py")


def test_build_script_matches_committed_notebooks():
    spec = importlib.util.spec_from_file_location("notebook_build", os.path.join(NOTEBOOK_DIR, "_build.py"))
    build = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(build)
    for name, cells in build.NOTEBOOKS.items():
        with open(os.path.join(NOTEBOOK_DIR, name)) as f:
            committed = json.load(f)
        assert committed == json.loads(nbformat.writes(build.build(cells))), \
            f"notebooks/{name} differs from notebooks/_build.py: edit _build.py and run it"
