"""Execute every notebook in ``notebooks/`` end to end; any cell error fails the test.

The kernel is this interpreter (the project's venv): a throw-away kernelspec pointing at
``sys.executable`` is written to a temporary directory, so a ``python3`` kernel registered
elsewhere on the machine cannot be picked up by mistake. Each notebook runs in its own temporary
working directory, so files it saves do not litter the repository.
"""

import json
import sys
from pathlib import Path

import nbformat
import pytest
from jupyter_client.kernelspec import KernelSpecManager
from jupyter_client.manager import KernelManager
from nbclient import NotebookClient

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
KERNEL = "hybrid-ppl-test"


def test_notebooks_found():
    assert NOTEBOOKS, f"no notebooks in {NOTEBOOK_DIR}"


@pytest.fixture(scope="module")
def kernel_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("kernels")
    spec_dir = root / KERNEL
    spec_dir.mkdir()
    spec = {
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "hybrid-ppl test kernel",
        "language": "python",
        "env": {"MPLBACKEND": "Agg"},  # headless: nothing may need a display
    }
    (spec_dir / "kernel.json").write_text(json.dumps(spec))
    return root


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, kernel_dir, tmp_path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), (
        f"{path.name}: store the notebook without outputs (clear them before committing)"
    )
    # A first cell that proves the kernel runs this interpreter's environment.
    check = nbformat.v4.new_code_cell(
        f"import sys\nassert sys.prefix == {sys.prefix!r}, sys.prefix"
    )
    nb.cells.insert(0, check)
    km = KernelManager(kernel_name=KERNEL,
                       kernel_spec_manager=KernelSpecManager(kernel_dirs=[str(kernel_dir)]))
    client = NotebookClient(nb, km=km, timeout=600, kernel_name=KERNEL,
                            resources={"metadata": {"path": str(tmp_path)}})
    try:
        client.execute(cwd=str(tmp_path))  # raises CellExecutionError on the first failing cell
    finally:
        # nbclient shuts down only the kernels it created: this one would idle on, holding its
        # memory (~1 GB with the compiled programs), until the suite ends
        if km.has_kernel:
            km.shutdown_kernel(now=True)
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors
