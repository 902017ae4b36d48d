"""The notebooks in notebooks/: committed without outputs, and each runs top to bottom.

Each notebook is executed headless with nbclient in a fresh kernel of *this* interpreter (a kernel
spec written to a temporary folder, so no user-installed "python3" kernel can be picked up) with
``ATMOM_QUICK=1``, which makes it choose small sizes. A failing cell, including the notebooks' own
checks of their claims, fails the test with the cell's traceback.

Stripping outputs before committing:

    python tests/test_notebooks.py --strip notebooks/*.ipynb
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest
from offscreen_gl import REQUIRE_ENV, gl_required

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = ROOT / "notebooks"
NOTEBOOKS = ("01_at_momentum.ipynb", "02_envs_and_demos.ipynb", "03_results.ipynb")
# Notebooks with cells that draw MuJoCo frames; without offscreen GL those cells print the reason
# and skip (NO_GL in their first cell), the rest still runs.
RENDERING = ("02_envs_and_demos.ipynb",)
CELL_TIMEOUT_S = 900  # per cell; quick mode needs a few minutes per notebook on 2 slow cores
KERNEL_NAME = "atmom-notebook-test"


def strip_outputs(nb) -> bool:
    """Remove outputs and execution counts from an nbformat notebook in place; True if changed."""
    changed = False
    for cell in nb.cells:
        if cell.cell_type != "code":
            continue
        if cell.get("outputs") or cell.get("execution_count") is not None:
            changed = True
        cell.outputs = []
        cell.execution_count = None
        for key in ("execution", "collapsed", "scrolled"):
            if key in cell.metadata:
                del cell.metadata[key]
                changed = True
    return changed


def strip_file(path: Path) -> bool:
    """Strip a notebook file in place (atomic rename); True if it changed."""
    import nbformat

    path = Path(path)
    if path.suffix != ".ipynb" or not path.is_file():
        raise ValueError(f"not a notebook file: {path}")
    nb = nbformat.read(path, as_version=4)
    if not strip_outputs(nb):
        return False
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        nbformat.write(nb, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return True


def _kernel_env(results_dir: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["ATMOM_QUICK"] = "1"
    # An empty folder: 03_results then runs its tiny experiment instead of reading whatever a
    # developer's results/ holds, so the test is the same everywhere.
    env["ATMOM_RESULTS_DIR"] = str(results_dir)
    env.setdefault("JAX_PLATFORMS", "cpu")
    env.setdefault("MUJOCO_GL", "osmesa")
    env.setdefault("PYOPENGL_PLATFORM", "osmesa")
    # The project may be importable only from its checkout (not installed).
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    # Let ipykernel choose its inline backend, so figures are drawn as in a browser.
    env.pop("MPLBACKEND", None)
    return env


@pytest.fixture(scope="module")
def kernel_dir(tmp_path_factory) -> Path:
    """A kernel spec running this interpreter, in a folder of its own."""
    pytest.importorskip("ipykernel")
    base = tmp_path_factory.mktemp("kernels")
    spec = base / KERNEL_NAME
    spec.mkdir()
    argv = [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"]
    (spec / "kernel.json").write_text(
        json.dumps({"argv": argv, "display_name": "atmom tests", "language": "python"}))
    return base


def _read(name: str):
    import nbformat

    path = NOTEBOOK_DIR / name
    if not path.is_file():
        raise FileNotFoundError(f"missing notebook {path}")
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    return nb


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_committed_without_outputs(name):
    pytest.importorskip("nbformat")
    nb = _read(name)
    dirty = [i for i, c in enumerate(nb.cells)
             if c.cell_type == "code" and (c.outputs or c.execution_count is not None)]
    assert not dirty, (f"{name}: cells {dirty} have outputs; run "
                       f"python tests/test_notebooks.py --strip notebooks/{name}")


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_has_quick_switch(name):
    pytest.importorskip("nbformat")
    code = next(c.source for c in _read(name).cells if c.cell_type == "code")
    assert 'QUICK = os.environ.get("ATMOM_QUICK", "0") == "1"' in code, (
        f"{name}: the first code cell must define QUICK from ATMOM_QUICK")


def test_strip_outputs_roundtrip(tmp_path):
    nbformat = pytest.importorskip("nbformat")
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("print(1)")])
    nb.cells[0].outputs = [nbformat.v4.new_output("stream", name="stdout", text="1\n")]
    nb.cells[0].execution_count = 3
    path = tmp_path / "x.ipynb"
    nbformat.write(nb, path)
    assert strip_file(path)
    back = nbformat.read(path, as_version=4)
    assert back.cells[0].outputs == [] and back.cells[0].execution_count is None
    assert back.cells[0].source == "print(1)"
    assert not strip_file(path)  # already clean: untouched
    with pytest.raises(ValueError, match="not a notebook"):
        strip_file(tmp_path / "missing.ipynb")


@pytest.mark.slow
@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs(name, kernel_dir, tmp_path):
    nbclient = pytest.importorskip("nbclient")
    nbformat = pytest.importorskip("nbformat")
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import AsyncKernelManager

    no_gl = None
    if name in RENDERING:
        from envs.render import gl_unavailable

        no_gl = gl_unavailable()
        if no_gl and gl_required():  # CI: fail now rather than pass without the frames
            pytest.fail(f"{name} renders; {REQUIRE_ENV}=1 but {no_gl}", pytrace=False)
    nb = _read(name)
    ksm = KernelSpecManager(kernel_dirs=[str(kernel_dir)])
    km = AsyncKernelManager(kernel_name=KERNEL_NAME, kernel_spec_manager=ksm)
    client = nbclient.NotebookClient(
        nb, km=km, timeout=CELL_TIMEOUT_S, kernel_name=KERNEL_NAME,
        resources={"metadata": {"path": str(NOTEBOOK_DIR)}},
    )
    try:
        results_dir = tmp_path / "results"
        results_dir.mkdir()
        client.execute(env=_kernel_env(results_dir))
    finally:
        # Kept for inspection when a cell fails (pytest keeps the last few tmp folders).
        nbformat.write(nb, tmp_path / name)
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
              if o.output_type == "error"]
    assert not errors, f"{name}: {errors[0].ename}: {errors[0].evalue}"
    if no_gl:
        pytest.skip(f"{name} ran, its rendering cells skipped: {no_gl}")


def main(argv: list[str]) -> int:
    if len(argv) < 2 or argv[0] != "--strip":
        print("usage: python tests/test_notebooks.py --strip NOTEBOOK.ipynb ...", file=sys.stderr)
        return 2
    for arg in argv[1:]:
        print(f"{arg}: {'stripped' if strip_file(Path(arg)) else 'clean'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
