"""The course notebooks (notebooks/*.ipynb): committed without outputs, each imports the chapter it
teaches, and each runs top to bottom, hermetically.

The committed .ipynb files are the source: edit them in Jupyter, then clear the outputs before
committing (Edit -> Clear All Outputs); every run regenerates them, and leaving them out keeps diffs
readable and the repository small. New notebooks are picked up by the glob below without changes here.

Hermetic means a notebook shows the same thing whatever earlier runs left in runs/ or data/ (a notebook
that picked up a checkpoint from runs/ would show that run, not its own). Each notebook runs with
a guard installed in its kernel before its first cell: an audit hook (PEP 578) that records every
file or folder the kernel opens, lists, globs, creates or removes inside the repository, other than
Python sources and bytecode (the chapters it imports) and the venv. The test fails if anything was
recorded, even when the notebook caught the error the guard raises. TMPDIR points at the test's own
temporary folder, so what a notebook writes with tempfile goes there and is cleaned up by pytest.
"""

import glob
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
CELL_TIMEOUT_S = 300  # per cell; a whole notebook should take well under a minute or two
KERNEL_ENV = {"MPLBACKEND": "Agg", "TQDM_DISABLE": "1"}  # no GUI windows, no progress bars in test logs

# Runs in the kernel before the notebook's first cell. sys.addaudithook cannot be undone, so a
# notebook cannot switch it off by accident; the hook must not itself open files (it would recurse).
GUARD = r"""
import os as _os, sys as _sys

_REPO, _NOTEBOOKS, _PACKAGES = {root!r}, {notebooks!r}, {packages!r}
_repo_touches = []

def _repo_guard(event, args):
    if event not in ("open", "os.listdir", "os.scandir", "glob.glob", "os.mkdir", "os.remove", "os.rename",
                     "os.rmdir", "shutil.rmtree"):
        return
    if not args or args[0] is None or isinstance(args[0], int):  # an open file descriptor
        return
    path = _os.path.abspath(_os.fsdecode(args[0]))
    if not (path == _REPO or path.startswith(_REPO + _os.sep)):
        return
    parts = path[len(_REPO):].split(_os.sep)
    if path.endswith((".py", ".pyc")) or "__pycache__" in parts or parts[1:2] == [".venv"]:
        return  # importing the chapters (and writing their bytecode) is what a notebook is for
    if event in ("os.listdir", "os.scandir") and path in (_REPO, _NOTEBOOKS, *_PACKAGES):
        return  # the import system lists sys.path's folders and the packages; listing names reads nothing
    _repo_touches.append([event, path])
    raise PermissionError(f"notebooks must not touch the repository beyond its chapters: {{event}} {{path}}")

_sys.addaudithook(_repo_guard)
"""
REPORT = "import json as _json; print(_json.dumps(_repo_touches))"


class ThisInterpreterKernel(KernelManager):
    """Every kernel is ipykernel on the interpreter running pytest (argv[0] = sys.executable), so the
    notebooks see this venv's packages whatever kernelspecs the machine has registered; nothing is
    installed anywhere. As nbclient's kernel_manager_class, it is shut down after each notebook."""

    @property
    def kernel_spec(self):
        return KernelSpec(**get_kernel_dict())


def execute(nb, tmp_dir):
    """Run nb in a fresh kernel with notebooks/ as its working directory (as a student's Jupyter has)
    and TMPDIR = tmp_dir; raises on the first error."""
    client = NotebookClient(
        nb,
        kernel_name="python3",
        kernel_manager_class=ThisInterpreterKernel,
        timeout=CELL_TIMEOUT_S,
        allow_errors=False,
        resources={"metadata": {"path": NOTEBOOK_DIR}},
    )
    client.execute(env=dict(os.environ, **KERNEL_ENV, TMPDIR=str(tmp_dir)))
    return nb


def execute_guarded(nb, tmp_dir):
    """Run nb with the guard before its first cell -> what it touched in the repository ([event, path])."""
    packages = [os.path.join(ROOT, name) for name in ("tasks", "support")]  # imported as packages
    guard = GUARD.format(root=ROOT, notebooks=NOTEBOOK_DIR, packages=packages)
    nb.cells.insert(0, nbformat.v4.new_code_cell(guard))
    nb.cells.append(nbformat.v4.new_code_cell(REPORT))
    execute(nb, tmp_dir)
    return json.loads(nb.cells[-1].outputs[0]["text"])


def test_kernel_runs_this_interpreter(tmp_path):
    nb = nbformat.v4.new_notebook(
        cells=[
            nbformat.v4.new_code_cell(
                "import os, sys, tempfile; "
                "print(sys.prefix, os.getcwd(), os.environ['MPLBACKEND'], tempfile.gettempdir())"
            )
        ]
    )
    prefix, cwd, backend, tmp = execute(nb, tmp_path).cells[0].outputs[0]["text"].split()
    assert (prefix, cwd, backend, tmp) == (sys.prefix, NOTEBOOK_DIR, "Agg", str(tmp_path))


def test_guard_records_what_a_notebook_reads_from_runs_and_data(tmp_path):
    """The guard can fail a notebook: reading a checkpoint from runs/ (as notebook 05 used to) or
    listing data/ is recorded, even when the notebook catches the error; importing a chapter is not."""
    cells = [
        "import importlib, os, sys\nsys.path.insert(0, os.path.dirname(os.getcwd()))\n"
        "planner = importlib.import_module('01_planner')",
        "checkpoint = os.path.join(os.path.dirname(os.getcwd()), 'runs', 'demo', 'full_s0', 'policy.pt')\n"
        "try:\n    open(checkpoint, 'rb')\nexcept OSError:\n    pass  # 'no checkpoint: train a tiny one'",
        "import glob\ntry:\n"
        "    glob.glob(os.path.join(os.path.dirname(os.getcwd()), 'data', 'demos', '*.npz'))\n"
        "except OSError:\n    pass",
    ]
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(c) for c in cells])
    touched = execute_guarded(nb, tmp_path)
    assert touched == [
        ["open", os.path.join(ROOT, "runs", "demo", "full_s0", "policy.pt")],
        ["glob.glob", os.path.join(ROOT, "data", "demos", "*.npz")],
    ]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=os.path.basename)
def test_notebook_runs_hermetically(path, tmp_path):
    nb = nbformat.read(path, as_version=4)
    start = time.perf_counter()
    touched = execute_guarded(nb, tmp_path)
    print(f"{os.path.basename(path)}: {time.perf_counter() - start:.1f} s")  # shown with pytest -s
    assert not touched, (
        f"{os.path.basename(path)} touched the repository beyond its chapters: {touched}; "
        "write into tempfile.mkdtemp() instead, and read nothing from runs/ or data/"
    )


@pytest.mark.parametrize("path", NOTEBOOKS, ids=os.path.basename)
def test_notebook_committed_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    with_outputs = [
        i
        for i, cell in enumerate(nb.cells)
        if cell.cell_type == "code" and (cell.outputs or cell.execution_count is not None)
    ]
    assert not with_outputs, (
        f"{os.path.basename(path)}: cells {with_outputs} carry outputs or execution "
        "counts; clear them (Edit -> Clear All Outputs) before committing"
    )


@pytest.mark.parametrize("path", NOTEBOOKS, ids=os.path.basename)
def test_notebook_imports_its_chapter(path):
    """notebooks/03_policy.ipynb teaches 03_policy.py, so it imports it (rather than copying its code)."""
    chapter = os.path.splitext(os.path.basename(path))[0]
    assert os.path.exists(os.path.join(ROOT, chapter + ".py")), (
        f"{chapter}.ipynb: no chapter {chapter}.py to teach"
    )
    source = "\n".join(
        cell.source for cell in nbformat.read(path, as_version=4).cells if cell.cell_type == "code"
    )
    assert f'importlib.import_module("{chapter}")' in source, f"{chapter}.ipynb does not import {chapter}.py"
