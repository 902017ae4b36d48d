"""The notebooks in notebooks/: committed executed (small), and each runs top to bottom.

The committed notebooks are executed in full mode on the committed results (so a code host shows
their figures and printed tables), with figures as PNG at a modest dpi and without volatile
metadata, so re-executing them changes a diff only where a number or a figure changed:

    python tests/test_notebooks.py --execute notebooks/*.ipynb

The tests execute each notebook again, headless with nbclient in a fresh kernel of *this*
interpreter (a kernel spec written to a temporary folder, so no user-installed "python3" kernel
can be picked up) with ``ATMOM_QUICK=1``, which makes it choose small sizes, on a copy in memory:
the committed files are only read. A failing cell, including the notebooks' own checks of their
claims, fails the test with the cell's traceback.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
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
# A committed notebook must stay readable on a code host and cheap to clone.
MAX_NOTEBOOK_BYTES = 300_000
# What 03_results runs (experiments.tiny's configs) when its results folder holds no results.
NOTEBOOK_03_TINY = ("qbchain_amateur_advantage", "qbchain_dof")
# Figures in the committed notebooks: PNG at this dpi (matplotlib's default is 100).
FIGURE_DPI = 72
# Cell metadata that changes on every execution (nbclient's timestamps) or with the viewer.
VOLATILE_CELL_METADATA = ("execution", "collapsed", "scrolled")


def normalize(nb) -> None:
    """Drop what changes on every execution without changing what a reader sees: the cells'
    execution timestamps, and of the kernel's language_info all but its name."""
    for cell in nb.cells:
        for key in VOLATILE_CELL_METADATA:
            cell.metadata.pop(key, None)
    nb.metadata["language_info"] = {"name": "python"}
    nb.metadata.pop("widgets", None)


def shrink_figures(nb, colors: int = 128) -> None:
    """Re-encode each PNG figure with a palette of ``colors`` (no dithering), where that is
    smaller: a matplotlib figure has few distinct colours, and its antialiased edges make a
    truecolour PNG several times larger than it needs to be."""
    import base64
    import io

    from PIL import Image

    for cell in nb.cells:
        for out in cell.get("outputs", []):
            data = out.get("data", {})
            if "image/png" not in data:
                continue
            raw = base64.b64decode(data["image/png"])
            with Image.open(io.BytesIO(raw)) as im:
                small = im.convert("RGB").quantize(
                    colors=colors, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
            buf = io.BytesIO()
            small.save(buf, "PNG", optimize=True)
            if buf.tell() < len(raw):
                data["image/png"] = base64.b64encode(buf.getvalue()).decode("ascii")


def _write_atomic(nb, path: Path) -> None:
    import nbformat

    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        nbformat.write(nb, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _kernel_spec(folder: Path) -> Path:
    """A kernel spec running this interpreter in ``folder``; returns ``folder``."""
    spec = folder / KERNEL_NAME
    spec.mkdir(parents=True, exist_ok=True)
    argv = [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"]
    (spec / "kernel.json").write_text(
        json.dumps({"argv": argv, "display_name": "atmom tests", "language": "python"}))
    return folder


def _execute(nb, kernel_dir: Path, env: dict[str, str]) -> None:
    """Run every cell of ``nb`` in place (outputs filled in), with cwd notebooks/."""
    import nbclient
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import AsyncKernelManager

    ksm = KernelSpecManager(kernel_dirs=[str(kernel_dir)])
    km = AsyncKernelManager(kernel_name=KERNEL_NAME, kernel_spec_manager=ksm)
    client = nbclient.NotebookClient(
        nb, km=km, timeout=CELL_TIMEOUT_S, kernel_name=KERNEL_NAME,
        resources={"metadata": {"path": str(NOTEBOOK_DIR)}},
    )
    # A kernel manager passed in is the caller's to stop: without cleanup_kc nbclient leaves the
    # kernel (and its compiled programs, GBs) running until the test process exits.
    client.execute(env=env, cleanup_kc=True)


def execute_file(path: Path) -> int:
    """Execute a notebook in full mode (reading the committed results) and write it back
    normalized, atomically; returns its size in bytes. A failing cell raises, and leaves the
    file as it was."""
    import nbformat

    path = Path(path)
    if path.suffix != ".ipynb" or not path.is_file():
        raise ValueError(f"not a notebook file: {path}")
    if path.name in RENDERING:
        from envs.render import gl_unavailable

        no_gl = gl_unavailable()
        if no_gl:  # committed without its frames, the notebook would show only "skipped"
            raise RuntimeError(f"{path.name} renders frames, but {no_gl}")
    nb = nbformat.read(path, as_version=4)
    with tempfile.TemporaryDirectory(prefix="atmom_nb_") as folder:
        folder = Path(folder)
        # Figures at a modest dpi keep the file small; the reader's own matplotlibrc is not read.
        (folder / "matplotlibrc").write_text(f"figure.dpi: {FIGURE_DPI}\n")
        env = _base_env()
        env.pop("ATMOM_QUICK", None)
        env.pop("ATMOM_RESULTS_DIR", None)
        env["MATPLOTLIBRC"] = str(folder / "matplotlibrc")
        _execute(nb, _kernel_spec(folder / "kernels"), env)
    normalize(nb)
    shrink_figures(nb)
    _write_atomic(nb, path)
    return path.stat().st_size


def _base_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")
    env.setdefault("MUJOCO_GL", "osmesa")
    env.setdefault("PYOPENGL_PLATFORM", "osmesa")
    # The project may be importable only from its checkout (not installed).
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    # Let ipykernel choose its inline backend, so figures are drawn as in a browser.
    env.pop("MPLBACKEND", None)
    return env


def _kernel_env(results_dir: Path) -> dict[str, str]:
    env = _base_env()
    env["ATMOM_QUICK"] = "1"
    # A folder without experiment results: 03_results then runs its tiny experiments instead of
    # reading whatever a developer's results hold, so the test is the same everywhere.
    env["ATMOM_RESULTS_DIR"] = str(results_dir)
    return env


def _quick_results_dir(folder: Path) -> Path:
    """``folder`` with copies of the committed studies that 03 reads beside the experiments'
    JSON files (decisive/, training_length/), so the test runs those cells on real files."""
    for sub in ("decisive", "training_length"):
        shutil.copytree(ROOT / "docs" / "results" / sub, folder / sub)
    return folder


def strip_outputs(nb) -> None:
    """Remove outputs and execution counts from an nbformat notebook in place."""
    for cell in nb.cells:
        if cell.cell_type == "code":
            cell.outputs = []
            cell.execution_count = None


@pytest.fixture(scope="module")
def kernel_dir(tmp_path_factory) -> Path:
    """A kernel spec running this interpreter, in a folder of its own."""
    pytest.importorskip("ipykernel")
    return _kernel_spec(tmp_path_factory.mktemp("kernels"))


def _read(name: str):
    import nbformat

    path = NOTEBOOK_DIR / name
    if not path.is_file():
        raise FileNotFoundError(f"missing notebook {path}")
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    return nb


def _text(output) -> str:
    if output.output_type == "stream":
        return output.text
    return output.get("data", {}).get("text/plain", "")


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_committed_executed_and_small(name):
    pytest.importorskip("nbformat")
    nb = _read(name)
    fix = f"run python tests/test_notebooks.py --execute notebooks/{name}"
    size = (NOTEBOOK_DIR / name).stat().st_size
    assert size < MAX_NOTEBOOK_BYTES, f"{name}: {size} bytes, over {MAX_NOTEBOOK_BYTES}"
    code = [c for c in nb.cells if c.cell_type == "code"]
    # One run, top to bottom: counts 1, 2, 3, ... in cell order.
    counts = [c.execution_count for c in code]
    assert counts == list(range(1, len(code) + 1)), f"{name}: execution counts {counts}; {fix}"
    outputs = [o for c in code for o in c.outputs]
    errors = [o for o in outputs if o.output_type == "error"]
    assert not errors, f"{name}: committed with an error ({errors[0].ename}); {fix}"
    first = "".join(_text(o) for o in code[0].outputs)
    assert "QUICK=False" in first, f"{name}: not executed in full mode ({first[:80]!r}); {fix}"
    figures = [o for o in outputs if o.output_type in ("display_data", "execute_result")
               and any(k.startswith("image/") for k in o.get("data", {}))]
    assert figures, f"{name}: no figure in the committed outputs; {fix}"
    kinds = {k for o in figures for k in o.data if k.startswith("image/")}
    assert kinds == {"image/png"}, f"{name}: figures as {sorted(kinds)}, expected PNG only"
    if name in RENDERING:
        skipped = [o for o in outputs if "skipped" in _text(o)]
        assert not skipped, f"{name}: committed with its rendering cells skipped; {fix}"
    volatile = [i for i, c in enumerate(nb.cells)
                if any(k in c.metadata for k in VOLATILE_CELL_METADATA)]
    assert not volatile, f"{name}: cells {volatile} carry execution timestamps; {fix}"
    assert nb.metadata.get("language_info") == {"name": "python"}, f"{name}: {fix}"


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_has_quick_switch(name):
    pytest.importorskip("nbformat")
    code = next(c.source for c in _read(name).cells if c.cell_type == "code")
    assert 'QUICK = os.environ.get("ATMOM_QUICK", "0") == "1"' in code, (
        f"{name}: the first code cell must define QUICK from ATMOM_QUICK")


def test_normalize_drops_only_volatile_metadata():
    nbformat = pytest.importorskip("nbformat")
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("print(1)")])
    nb.cells[0].outputs = [nbformat.v4.new_output("stream", name="stdout", text="1\n")]
    nb.cells[0].execution_count = 1
    nb.cells[0].metadata["execution"] = {"iopub.execute_input": "2026-12-18T14:00:00Z"}
    nb.cells[0].metadata["tags"] = ["keep"]
    nb.metadata["language_info"] = {"name": "python", "version": "3.11.9"}
    normalize(nb)
    assert nb.cells[0].metadata == {"tags": ["keep"]}
    assert nb.metadata["language_info"] == {"name": "python"}
    assert nb.cells[0].outputs[0].text == "1\n" and nb.cells[0].execution_count == 1
    with pytest.raises(ValueError, match="not a notebook"):
        execute_file(Path("missing.ipynb"))


def _reuse_tiny_rows(request, results_dir: Path) -> dict[Path, bytes]:
    """Put the rows and datasets of the suite's tiny runs of 03's fallback experiments
    (``conftest.tiny_results``, the configs ``experiments.tiny`` gives 03 too) into
    ``results_dir``, so 03 loads its rows instead of training them; returns the row files."""
    get = request.getfixturevalue("tiny_results")
    shutil.copytree(Path(get.out) / "datasets", results_dir / "datasets")
    for exp in NOTEBOOK_03_TINY:
        get(exp)
        shutil.copytree(Path(get.out) / exp / "rows", results_dir / exp / "rows")
    return {p: p.read_bytes() for p in sorted(results_dir.glob("*/rows/*.json"))}


@pytest.mark.slow
@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs(name, kernel_dir, tmp_path, request):
    pytest.importorskip("nbclient")
    nbformat = pytest.importorskip("nbformat")

    no_gl = None
    if name in RENDERING:
        from envs.render import gl_unavailable

        no_gl = gl_unavailable()
        if no_gl and gl_required():  # CI: fail now rather than pass without the frames
            pytest.fail(f"{name} renders; {REQUIRE_ENV}=1 but {no_gl}", pytrace=False)
    committed = (NOTEBOOK_DIR / name).read_bytes()
    nb = _read(name)
    strip_outputs(nb)  # the committed outputs must not pass for this run's
    try:
        results_dir = _quick_results_dir(tmp_path / "results")
        rows = _reuse_tiny_rows(request, results_dir) if name == "03_results.ipynb" else {}
        _execute(nb, kernel_dir, _kernel_env(results_dir))
    finally:
        # Kept for inspection when a cell fails (pytest keeps the last few tmp folders).
        nbformat.write(nb, tmp_path / name)
    assert (NOTEBOOK_DIR / name).read_bytes() == committed, f"the test changed {name}"
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
              if o.output_type == "error"]
    assert not errors, f"{name}: {errors[0].ename}: {errors[0].evalue}"
    if rows:  # 03 ran its fallback on the tiny configs, so every row was there to load
        now = {p: p.read_bytes() for p in sorted(results_dir.glob("*/rows/*.json"))}
        assert now == rows, (f"{name} trained rows of its own: its fallback experiments are no "
                             f"longer {NOTEBOOK_03_TINY} on experiments.tiny's configs")
        for exp in NOTEBOOK_03_TINY:
            assert (results_dir / f"{exp}.json").is_file(), f"{name} wrote no {exp}.json"
    if no_gl:
        pytest.skip(f"{name} ran, its rendering cells skipped: {no_gl}")


def main(argv: list[str]) -> int:
    if len(argv) < 2 or argv[0] != "--execute":
        print("usage: python tests/test_notebooks.py --execute NOTEBOOK.ipynb ...",
              file=sys.stderr)
        return 2
    if str(ROOT) not in sys.path:  # envs.render, from this checkout even when not installed
        sys.path.insert(0, str(ROOT))
    for arg in argv[1:]:
        print(f"{arg}: executed, {execute_file(Path(arg)) / 1000:.0f} kB", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
