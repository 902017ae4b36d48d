"""A hand-fused CPU kernel for the policy's loss and gradient against ``jax.value_and_grad``.

``cpu_grad_kernel.cc`` (beside this script) computes the Gaussian NLL of the 5x100
Linear -> LayerNorm -> ReLU policy and all its gradients for a batch of models in one XLA FFI
call: register-blocked AVX2/FMA products on feature-major activations, LayerNorm, ReLU and the
NLL fused into the passes over each model's activations, the models spread over XLA's intra-op
threads. It is built here with g++ (``-O3 -march=native``) and timed in the harness of
``grad_step_batching.py`` (fixed batch of 32, SGD update in XLA, N models vmapped), against flax's
autodiff, the repeats interleaved, per process CPU second.

    python benchmarks/cpu_grad_kernel.py --models 50 200 --steps 200 --repeats 5
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import subprocess
import tempfile

import grad_step_batching as gsb  # benchmarks/grad_step_batching.py, beside this script
import jax
import jax.numpy as jnp
import numpy as np

from atmom._io import atomic_write_bytes
from atmom.bc.policy import Policy

_SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "cpu_grad_kernel.cc")
_TARGET = "atmom_bc_grad_proto"
_LN_EPS = 1e-6  # flax.linen.LayerNorm's default epsilon


def build(defines: dict | None = None) -> str:
    """Compile the kernel into a temporary shared library and return its path."""
    out = os.path.join(tempfile.mkdtemp(prefix="atmom_grad_"), "kernel.so")
    flags = [f"-D{k}={v}" for k, v in (defines or {}).items()]
    subprocess.run(["g++", "-O3", "-march=native", "-std=c++17", "-shared", "-fPIC",
                    "-isystem", jax.ffi.include_dir(), *flags, _SOURCE, "-o", out], check=True)
    return out


def register(path: str, target: str = _TARGET) -> None:
    lib = ctypes.cdll.LoadLibrary(path)
    jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(lib.AtmomBcGrad), platform="cpu")


def kernel_value_and_grad(policy: Policy, target: str = _TARGET):
    """``(net, x, y[, w]) -> (loss, grads)`` of one model through the kernel; vmap gives the
    kernel a leading model axis."""
    n_hidden = len(policy.hidden_sizes)

    def vg(net, x, y, w=None):
        w = jnp.ones(x.shape[:-1], x.dtype) if w is None else w
        leaves = []
        for i in range(n_hidden):
            d, ln = net[f"Dense_{i}"], net[f"LayerNorm_{i}"]
            leaves += [d["kernel"], d["bias"], ln["scale"], ln["bias"]]
        head = net[f"Dense_{n_hidden}"]
        leaves += [head["kernel"], head["bias"]]
        types = [jax.ShapeDtypeStruct(x.shape[:-2], jnp.float32)]
        types += [jax.ShapeDtypeStruct(leaf.shape, jnp.float32) for leaf in leaves]
        call = jax.ffi.ffi_call(target, types, vmap_method="broadcast_all")
        loss, *g = call(x, y, w, *leaves, log_std_min=np.float32(policy.log_std_min),
                        log_std_max=np.float32(policy.log_std_max), eps=np.float32(_LN_EPS))
        grads = {}
        for i in range(n_hidden):
            grads[f"Dense_{i}"] = {"kernel": g[4 * i], "bias": g[4 * i + 1]}
            grads[f"LayerNorm_{i}"] = {"scale": g[4 * i + 2], "bias": g[4 * i + 3]}
        grads[f"Dense_{n_hidden}"] = {"kernel": g[-2], "bias": g[-1]}
        return loss, grads

    return vg


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--models", type=int, nargs="+", default=[50, 200])
    p.add_argument("--steps", type=int, default=200, help="gradient steps per timed run")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    args = p.parse_args(argv)
    if min(args.models) < 1 or args.steps < 1 or args.repeats < 1:
        p.error("--models, --steps and --repeats must be >= 1")
    register(build())
    variants = {"flax": gsb.flax_value_and_grad, "kernel": kernel_value_and_grad}
    rows = []
    for n in args.models:
        r = gsb.bench(n, args.steps, args.repeats, variants)
        rows.append(r)
        xla, ker = r["flax_model_steps_per_cpu_s"], r["kernel_model_steps_per_cpu_s"]
        print(f"models {n:5d}  XLA {xla:8.0f}  kernel {ker:8.0f} model-steps per CPU second "
              f"({ker / xla:.2f}x); grad rel diff median {r['kernel_median_rel_grad_diff']:.1e}, "
              f"max {r['kernel_max_rel_grad_diff']:.1e} ({r['kernel_models_over_1e-4']} models "
              f"over 1e-4), loss {r['kernel_max_rel_loss_diff']:.1e}", flush=True)
    if args.out:
        atomic_write_bytes(args.out, json.dumps({"jax": jax.__version__, "rows": rows},
                                                indent=2).encode())


if __name__ == "__main__":
    main()
