"""Shared test setup: CPU-only JAX, offscreen MuJoCo rendering, deterministic hypothesis, and a
persistent XLA compilation cache.

Most of the fast tier's time is XLA compiling small programs, and a developer re-runs the tier
after every change, so compiled executables are kept on disk between runs (``.jax_cache/`` at the
repository root; ``ATMOM_TEST_JAX_CACHE=<dir>`` moves it, ``ATMOM_TEST_JAX_CACHE=off`` turns it
off). A cached executable is the same binary XLA would build, so results do not change; the
environment variables also reach the CLIs the tests start as subprocesses.
"""

import os
from pathlib import Path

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

from hypothesis import settings  # noqa: E402

settings.register_profile("ci", deadline=None, derandomize=True, print_blob=True)
settings.load_profile("ci")
