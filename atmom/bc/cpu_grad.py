"""The policy's loss and gradient as one hand-fused CPU kernel (``TrainConfig(grad_kernel="cpu")``).

:func:`value_and_grad` is a drop-in for ``jax.value_and_grad`` of the policy's mean Gaussian NLL
(:meth:`atmom.bc.policy.Policy.nll` on normalised observations) with respect to ``params["net"]``.
It runs the forward and backward passes of the Linear -> LayerNorm -> ReLU blocks and the
tanh-squashed log-std head as one XLA FFI call into C++ (``cpu_grad.cc`` beside this module):
AVX2/FMA register tiles for the products, LayerNorm, ReLU and the NLL fused into the passes over
one model's activations, which stay in the core's caches. Under ``jax.vmap`` (over seeds) the
call sees a leading model axis and spreads the models over XLA's intra-op threads. The optimizer
update stays in XLA.

Its numbers equal autodiff's to float32 rounding (sums run in another order), not bit for bit; a
model with a pre-activation within rounding of ReLU's kink can see a few gradients differ by more.
On the 2-core AMD EPYC CPU it takes about half the CPU time of XLA's step
(``docs/benchmarks.md``, "A hand-fused gradient kernel").

The C++ source is compiled with g++ on first use (``-O3 -march=native``: for the CPU it runs on)
into ``$ATMOM_CACHE_DIR/cpu_grad`` (default ``~/.cache/atmom/cpu_grad``, or under
``$XDG_CACHE_HOME``), one library per source, compiler, JAX and CPU, written under a temporary
name and renamed, so concurrent first uses never load a half-written file. Installing atmom needs
no compiler; only this path does. It needs an x86-64 CPU with AVX2 and FMA and JAX's CPU backend.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import pathlib
import platform
import shutil
import subprocess
import threading

import jax
import jax.numpy as jnp
import numpy as np

from atmom._io import atomic_path
from atmom.bc.policy import Policy

SOURCE = pathlib.Path(__file__).with_name("cpu_grad.cc")
TARGET = "atmom_bc_cpu_grad"
COMPILER = "g++"
FLAGS = ("-O3", "-march=native", "-std=c++17", "-shared", "-fPIC")
_LN_EPS = 1e-6  # flax.linen.LayerNorm's default epsilon
_LANES = 8  # the kernel's batch is a multiple of this; other batches are padded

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
        return f"grad_kernel='cpu' needs an x86-64 CPU, not {platform.machine() or 'unknown'}"
    flags = _cpu_flags().split()
    if flags and not {"avx2", "fma"} <= set(flags):
        return "grad_kernel='cpu' needs a CPU with AVX2 and FMA"
    if shutil.which(COMPILER) is None:
        return (f"grad_kernel='cpu' needs {COMPILER} on PATH to build its kernel on first use; "
                "install it or leave grad_kernel unset")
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
            raise RuntimeError(f"building the grad_kernel='cpu' kernel failed: {' '.join(cmd)}: "
                               f"{err[0] if err else 'exit ' + str(done.returncode)}")
    return path


def register() -> None:
    """Build (or find) the kernel and register it with XLA's CPU backend, once per process."""
    global _registered
    with _lock:
        if _registered:
            return
        lib = ctypes.cdll.LoadLibrary(str(library()))
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.AtmomBcGrad), platform="cpu")
        _registered = True


def check_usable() -> None:
    """Raise a one-line ValueError unless the kernel can run in this process (platform, g++,
    JAX's default backend); build and register it otherwise."""
    backend = jax.default_backend()
    reason = unavailable_reason()
    if reason is None and backend != "cpu":
        reason = f"grad_kernel='cpu' runs on JAX's CPU backend; the default backend is {backend}"
    if reason is not None:
        raise ValueError(reason)
    try:
        register()
    except (RuntimeError, OSError, subprocess.SubprocessError) as e:
        raise ValueError(str(e).splitlines()[0]) from e


@functools.cache
def value_and_grad(policy: Policy):
    """``(net, obs, actions, weights=None) -> (loss, grads)``: the policy's mean NLL of
    ``actions`` at normalised ``obs (B, ds)`` (each sample's NLL times its weight, if given) and
    its gradient with respect to ``net``, as ``jax.value_and_grad`` of
    ``policy.nll`` gives them. vmap-able (over seeds: one call for all models)."""
    check_usable()
    n_hidden = len(policy.hidden_sizes)
    attrs = dict(log_std_min=np.float32(policy.log_std_min),
                 log_std_max=np.float32(policy.log_std_max), eps=np.float32(_LN_EPS))

    def vg(net, obs, actions, weights=None):
        batch = obs.shape[-2]
        weights = jnp.ones(obs.shape[:-1], obs.dtype) if weights is None else weights
        pad = -batch % _LANES
        if pad:
            # Zero-weight samples fill the batch to the kernel's lanes; the real ones are scaled
            # so that the kernel's mean over the padded batch is the mean over the real one.
            widths = [(0, 0)] * (obs.ndim - 2) + [(0, pad), (0, 0)]
            obs, actions = jnp.pad(obs, widths), jnp.pad(actions, widths)
            weights = jnp.pad(weights * ((batch + pad) / batch), widths[:-1])
        leaves = []
        for i in range(n_hidden):
            d, ln = net[f"Dense_{i}"], net[f"LayerNorm_{i}"]
            leaves += [d["kernel"], d["bias"], ln["scale"], ln["bias"]]
        head = net[f"Dense_{n_hidden}"]
        leaves += [head["kernel"], head["bias"]]
        f32 = jnp.float32
        types = [jax.ShapeDtypeStruct(obs.shape[:-2], f32)]
        types += [jax.ShapeDtypeStruct(leaf.shape, f32) for leaf in leaves]
        call = jax.ffi.ffi_call(TARGET, types, vmap_method="broadcast_all")
        loss, *g = call(obs.astype(f32), actions.astype(f32), weights.astype(f32),
                        *(leaf.astype(f32) for leaf in leaves), **attrs)
        grads = {}
        for i in range(n_hidden):
            grads[f"Dense_{i}"] = {"kernel": g[4 * i], "bias": g[4 * i + 1]}
            grads[f"LayerNorm_{i}"] = {"scale": g[4 * i + 2], "bias": g[4 * i + 3]}
        grads[f"Dense_{n_hidden}"] = {"kernel": g[-2], "bias": g[-1]}
        return loss, grads

    return vg
