"""Shared test setup: CPU-only JAX, offscreen MuJoCo rendering, deterministic hypothesis, a
persistent XLA compilation cache, XLA's quicker-to-compile CPU emitters, and what the end-to-end
experiment tests share in one process.

Most of the fast tier's time is XLA compiling small programs, and a developer re-runs the tier
after every change, so compiled executables are kept on disk between runs (``.jax_cache/`` at the
repository root; ``ATMOM_TEST_JAX_CACHE=<dir>`` moves it, ``ATMOM_TEST_JAX_CACHE=off`` turns it
off). A cached executable is the same binary XLA would build, so results do not change; the
environment variables also reach the CLIs the tests start as subprocesses.
"""

import os
import shutil
from pathlib import Path

import pytest

# Before jax / mujoco are imported by any test module.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

_cache = os.environ.get("ATMOM_TEST_JAX_CACHE", str(Path(__file__).parent.parent / ".jax_cache"))
if _cache.lower() not in ("off", "0", "none", ""):
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _cache)
    # Compiles under a tenth of a second are cheaper to redo than to read back.
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.1")
    try:  # jax caps the cache's size only with a file lock between processes
        import filelock  # noqa: F401

        os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", str(2 * 1024**3))
    except ImportError:
        pass

# Two XLA CPU settings that make the suite's programs quicker to build, as the suite compiles far
# more than it runs (ATMOM_TEST_FAST_COMPILE=off builds as XLA does by default):
# - its older loop emitters instead of the fusion emitters (its default): an MJX program compiles
#   in about half the time (on the 2-core CPU: a qbchain reset 13 s -> 6 s, a step 12 s -> 8 s,
#   the step then running 30 % slower), though a whole training run compiles slower (7 s against
#   4.5 s). Over the suite: 22 min 33 s -> 19 min 37 s (two workers, cold cache, 2026-12-20).
# - LLVM's optimization level 1 instead of 3 for the generated code: a training run's program
#   compiles about 2.3x faster (test_train's grid and dof tests: 29 s -> 13 s of compiling); an
#   MJX module's tests come out about even (test_qbchain at level 0: 77 s -> 50 s of compiling,
#   the module 138 s -> 143 s, its rollouts running slower). Added to the first: XLA compiling
#   1 079 s -> 518 s of the two workers' time, the suite 16 min 8 s -> 9 min 21 s (the same
#   clone, venv and cold compile cache, 2026-12-20). Level 0 compiles no faster than 1 (13 s,
#   12 s) and breaks the bitwise optax-equality tests (its code rounds some expressions
#   differently); 1 keeps them.
# The tests check properties and compare programs built alike in one process, not XLA's code
# generation.
_FAST_COMPILE_FLAGS = ("--xla_cpu_use_fusion_emitters=false", "--xla_backend_optimization_level=1")
if os.environ.get("ATMOM_TEST_FAST_COMPILE", "on").lower() not in ("off", "0", "none", ""):
    _flags = os.environ.get("XLA_FLAGS", "").split()
    for _flag in _FAST_COMPILE_FLAGS:
        if not any(f.startswith(_flag.split("=")[0]) for f in _flags):
            _flags.append(_flag)
    os.environ["XLA_FLAGS"] = " ".join(_flags)

from hypothesis import settings  # noqa: E402

settings.register_profile("ci", deadline=None, derandomize=True, print_blob=True)
settings.load_profile("ci")


# ----------------------------------------------------------------- end-to-end experiment tests
# test_experiments, test_experiments_study and test_dose run tiny experiments. Most of their time
# is compiling the same programs (a task's demo rollout, its evaluator, a training run per
# optimizer), so they share one runner.Cache (envs, demo generators, compiled evaluators) and the
# tiny datasets, and under pytest-xdist run in one worker (the xdist_group marks below).


@pytest.fixture(scope="session")
def experiment_cache(tmp_path_factory):
    """The runner.Cache of this process's end-to-end experiment tests, with XLA's persistent
    cache on (in a folder of its own when the one above is off), which serves a training program
    again on another same-shaped mix."""
    from experiments import cli, runner

    cli.enable_compilation_cache(str(tmp_path_factory.mktemp("experiment_jax_cache")))
    return runner.Cache()


@pytest.fixture(scope="session")
def tiny_datasets(experiment_cache, tmp_path_factory):
    """``put(task, out)``: the task's tiny dataset (``experiments.tiny.DATASETS``), generated once
    per process, copied into ``<out>/datasets/`` where an experiment writing to ``out`` looks."""
    from experiments import tiny

    folder = str(tmp_path_factory.mktemp("tiny_datasets"))

    def put(task: str, out) -> str:
        _, path = experiment_cache.dataset(folder, tiny.DATASETS[task], False)
        dst = os.path.join(str(out), "datasets")
        os.makedirs(dst, exist_ok=True)
        return shutil.copy(path, os.path.join(dst, os.path.basename(path)))

    return put


@pytest.fixture(scope="session")
def tiny_results(experiment_cache, tiny_datasets, tmp_path_factory):
    """``get(name)``: the payload of experiment ``name``'s tiny run (``experiments.tiny``), run
    once per process into one folder, ``get.out`` (with both tasks' tiny datasets), which
    test_experiments checks and notebook 03's test reuses rows from."""
    from experiments import tiny
    from experiments.specs import SPECS

    out = str(tmp_path_factory.mktemp("results"))
    for task in tiny.DATASETS:
        tiny_datasets(task, out)
    done: dict[str, dict] = {}

    def get(name: str) -> dict:
        if name not in done:
            cfg = tiny.config(name, out)
            done[name] = SPECS[name].run(cfg, progress=False, cache=experiment_cache)
        return done[name]

    get.out = out
    return get


@pytest.fixture
def v2_calibration(tmp_path, monkeypatch):
    """A v2 calibration file (experiments.config.V2_CALIBRATION) for the tests: 200 training
    steps and the registry's calibrated env config per task; returns its path."""
    import json

    from experiments import config

    path = tmp_path / "calibration.json"
    path.write_text(json.dumps({t: {"steps": 200, "env_config": config.calibrated_env(t)}
                                for t in ("qbchain", "dclaw")}, default=list))
    monkeypatch.setattr(config, "V2_CALIBRATION", str(path))
    return path


# ------------------------------------------------------------------------------ xdist groups
# The suite runs as `pytest -n 2 --dist loadgroup --no-loadscope-reorder` (README, .ci/run): a
# worker takes one xdist_group at a time, all its tests together. Each module is one group (as
# `--dist loadfile` would make it), except the end-to-end experiment modules and notebook 03
# (which reuses their tiny runs' rows), one group between them (the session fixtures above), and
# the other notebook executions, one group each (a fresh kernel each, nothing shared). On the
# workers, the groups are handed out longest first (HEAVY, by measured time on 2 cores; the rest
# in file order), so the two workers finish close together.
EXPERIMENT_MODULES = ("test_experiments.py", "test_experiments_study.py", "test_dose.py",
                      "test_v2_study.py")
EXPERIMENT_TESTS = ("tests/test_notebooks.py::test_notebook_runs[03_results.ipynb]",)
SPLIT_TESTS = ("tests/test_notebooks.py::test_notebook_runs",)
HEAVY = ("experiments", "test_qbchain.py", "test_mjx_impl.py",
         "test_faults.py", "test_family.py", "test_dclaw.py", "test_demos.py",
         "tests/test_notebooks.py::test_notebook_runs[01_at_momentum.ipynb]",
         "test_train.py", "test_atmom_cpu.py", "test_sharding.py",
         "tests/test_notebooks.py::test_notebook_runs[02_envs_and_demos.ipynb]",
         "test_optimizers.py", "test_tmomentum_fused.py")


def xdist_group_of(item) -> str:
    if item.path.name in EXPERIMENT_MODULES or item.nodeid in EXPERIMENT_TESTS:
        return "experiments"
    if item.nodeid.startswith(SPLIT_TESTS):
        return item.nodeid
    return item.path.name


def pytest_collection_modifyitems(config, items):
    for item in items:
        item.add_marker(pytest.mark.xdist_group(xdist_group_of(item)))
    if hasattr(config, "workerinput"):  # an xdist worker: every worker sorts alike
        rank = {g: i for i, g in enumerate(HEAVY)}
        items.sort(key=lambda item: rank.get(xdist_group_of(item), len(HEAVY)))
