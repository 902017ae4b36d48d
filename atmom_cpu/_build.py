"""Building the C++ kernel (``kernel.cc`` beside this module) with g++ and registering it with
XLA's CPU backend.

The source is compiled on first use (``-O3 -march=native``: for the CPU it runs on) into
``$ATMOM_CACHE_DIR/cpu_grad`` (default ``~/.cache/atmom/cpu_grad``, or under ``$XDG_CACHE_HOME``),
one library per source, compiler, JAX and CPU, written under a temporary name and renamed, so
concurrent first uses never load a half-written file.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import pathlib
import platform
import shutil
import subprocess
import threading

import jax

from atmom._io import atomic_path

SOURCE = pathlib.Path(__file__).with_name("kernel.cc")
TARGET = "atmom_cpu_grad"
STEP_TARGET = "atmom_cpu_step"
COMPILER = "g++"
FLAGS = ("-O3", "-march=native", "-std=c++17", "-shared", "-fPIC")

_lock = threading.Lock()
_registered = False


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return line
    except OSError:
        pass
    return ""


def unavailable_reason() -> str | None:
    """Why the kernel cannot be built or run here (one line), or None."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return f"atmom_cpu needs an x86-64 CPU, not {platform.machine() or 'unknown'}"
    flags = _cpu_flags().split()
    if flags and not {"avx2", "fma"} <= set(flags):
        return "atmom_cpu needs a CPU with AVX2 and FMA"
    if shutil.which(COMPILER) is None:
        return (f"atmom_cpu needs {COMPILER} on PATH to build its kernel on first use; "
                "install it, or train with the built-in step")
    return None


def cache_dir() -> pathlib.Path:
    root = os.environ.get("ATMOM_CACHE_DIR")
    if not root:
        xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        root = os.path.join(xdg, "atmom")
    return pathlib.Path(root) / "cpu_grad"


def _build_key() -> str:
    version = subprocess.run([COMPILER, "--version"], capture_output=True, text=True,
                             check=True).stdout.splitlines()[0]
    parts = [SOURCE.read_bytes().hex(), version, " ".join(FLAGS), jax.__version__,
             platform.machine(), _cpu_flags()]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]


def library() -> pathlib.Path:
    """The compiled kernel, built now unless the cache holds it."""
    reason = unavailable_reason()
    if reason is not None:
        raise RuntimeError(reason)
    path = cache_dir() / f"cpu_grad-{_build_key()}.so"
    if path.exists():
        return path
    with atomic_path(path, suffix=".so", mode=0o755) as tmp:
        cmd = [COMPILER, *FLAGS, "-isystem", jax.ffi.include_dir(), str(SOURCE), "-o", tmp]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode:
            err = done.stderr.strip().splitlines()
            raise RuntimeError(f"building the atmom_cpu kernel failed: {' '.join(cmd)}: "
                               f"{err[0] if err else 'exit ' + str(done.returncode)}")
    return path


def check_usable() -> None:
    """Raise a one-line ValueError unless the kernel can run in this process (platform, g++,
    JAX's default backend); build and register it, once per process, otherwise."""
    global _registered
    backend = jax.default_backend()
    reason = unavailable_reason()
    if reason is None and backend != "cpu":
        reason = f"atmom_cpu runs on JAX's CPU backend; the default backend is {backend}"
    if reason is not None:
        raise ValueError(reason)
    with _lock:
        if _registered:
            return
        try:
            lib = ctypes.cdll.LoadLibrary(str(library()))
        except (RuntimeError, OSError, subprocess.SubprocessError) as e:
            raise ValueError(str(e).splitlines()[0]) from e
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.AtmomBcGrad), platform="cpu")
        jax.ffi.register_ffi_target(STEP_TARGET, jax.ffi.pycapsule(lib.AtmomBcStep),
                                    platform="cpu")
        _registered = True
