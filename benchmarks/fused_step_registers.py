"""Registers, spills, occupancy and compile time of the fused step's Triton kernels, without a GPU.

The fused step (``atmom.bc.fused_step``) runs one model's BC step as a forward kernel and one
backward kernel per hidden layer, one Triton program per model each, so how many registers a
program needs, how much ptxas spills to local memory and how many programs fit on one SM decide
its speed. This script lowers the step for CUDA on any machine, compiles each kernel's Triton IR
for an NVIDIA architecture with the ``triton`` package (``pip install triton``; not a dependency
of atmom, it bundles ``ptxas``) and reports, per kernel and number of warps, what ``ptxas -v``
says and how long Triton took to compile it:

    python benchmarks/fused_step_registers.py --warps 4 8 16
    python benchmarks/fused_step_registers.py --optimizer adam --warps 8 --out regs.json

Each compile takes a few seconds on one CPU core; ``--jobs`` runs that many at once. The IR comes
from the JAX installed here, the Triton passes and ptxas from the ``triton`` package, so the
numbers describe the kernel XLA builds on a GPU closely but not exactly (XLA carries its own
Triton). The occupancy column uses the register and shared-memory limits of compute capability
9.0 (65 536 registers, 228 KB shared memory, 64 warps per SM).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import math
import multiprocessing
import os
import re
import subprocess
import sys
import tempfile
import time

import _checkout  # noqa: F401  (envs/, experiments/ from the checkout)
import jax
import jax.numpy as jnp

from atmom._io import atomic_write_bytes
from atmom.bc.fused_step import make_fused_step
from atmom.cli import positive_int
from experiments.rows import PAPER_ROWS, train_config

OPTIMIZERS = tuple(PAPER_ROWS)
# Per-SM limits of compute capability 9.0 (CUDA C Programming Guide, "Compute Capabilities").
_SM_REGISTERS = 65536
_SM_SHARED = 228 * 1024
_SM_WARPS = 64
_BLOCK_SHARED_RESERVED = 1024
_REG_ALLOC_UNIT = 256  # registers are given to a warp in units of 256


def kernel_irs(name: str, obs_dim: int, action_dim: int) -> list[tuple[str, str]]:
    """``(kernel name, Triton IR as MLIR text)`` of each of the fused step's kernels, for one
    model of the paper's network."""
    # Private hook: Pallas does not expose the Triton module it builds, only its bytecode.
    from jax._src.pallas.triton import pallas_call_registration as registration

    cfg = train_config(PAPER_ROWS[name])
    policy = cfg.policy(obs_dim, action_dim)
    step = make_fused_step(policy, cfg.optimizer, cfg.optimizer_kwargs, cfg.learning_rate,
                           cfg.batch_size, interpret=False)
    net = policy.init_net(jax.random.PRNGKey(0))
    opt_state = cfg.make_optimizer().init(net)
    obs = jnp.zeros((cfg.batch_size, obs_dim))
    actions = jnp.zeros((cfg.batch_size, action_dim))
    captured = []
    lower = registration.lowering.lower_jaxpr_to_triton_module

    def capture(*args, **kwargs):
        result = lower(*args, **kwargs)
        captured.append(result.module.operation.get_asm(enable_debug_info=False))
        return result

    registration.lowering.lower_jaxpr_to_triton_module = capture
    try:
        jax.jit(step).trace(net, opt_state, obs, actions).lower(lowering_platforms=("cuda",))
    finally:
        registration.lowering.lower_jaxpr_to_triton_module = lower
    if not captured:
        raise RuntimeError("the fused step lowered to no Triton kernel")
    names = [re.search(r"tt\.func (?:public )?@([\w$.]+)", ir) for ir in captured]
    return [(m.group(1) if m else f"kernel{i}", ir)
            for i, (m, ir) in enumerate(zip(names, captured, strict=True))]


def compile_and_count(ir_path: str, warps: int, arch: int) -> dict:
    """Compile the IR with Triton for ``sm_<arch>`` and parse ``ptxas -v``; ``compile_s`` is
    Triton's compile (its passes and ptxas) on this machine."""
    import triton
    from triton.backends.compiler import GPUTarget
    from triton.backends.nvidia.compiler import get_ptxas

    os.environ.setdefault("TRITON_DEFAULT_FP_FUSION", "1")  # Triton's and XLA's default
    start = time.perf_counter()
    kernel = triton.compile(ir_path, target=GPUTarget("cuda", arch, 32),
                            options={"num_warps": warps, "num_stages": 1})
    compile_s = time.perf_counter() - start
    with tempfile.TemporaryDirectory() as tmp:
        ptx = os.path.join(tmp, "kernel.ptx")
        with open(ptx, "w") as f:
            f.write(kernel.asm["ptx"])
        ptxas = get_ptxas(arch)
        suffix = "a" if arch >= 90 else ""
        out = subprocess.run([getattr(ptxas, "path", ptxas), "-v", f"--gpu-name=sm_{arch}{suffix}",
                              ptx, "-o", os.path.join(tmp, "kernel.cubin")],
                             capture_output=True, text=True, check=True).stderr
    regs = re.search(r"Used (\d+) registers", out)
    spill = re.search(r"(\d+) bytes stack frame, (\d+) bytes spill stores, (\d+) bytes spill "
                      r"loads", out)
    if regs is None or spill is None:
        raise RuntimeError(f"could not read ptxas' report: {out.strip()[:300]}")
    n_regs = int(regs.group(1))
    shared = int(kernel.metadata.shared)
    per_warp = math.ceil(n_regs * 32 / _REG_ALLOC_UNIT) * _REG_ALLOC_UNIT
    by_regs = _SM_REGISTERS // (per_warp * warps)
    by_shared = _SM_SHARED // (shared + _BLOCK_SHARED_RESERVED)
    return dict(warps=warps, compile_s=round(compile_s, 1), registers=n_regs,
                stack_bytes=int(spill.group(1)),
                spill_store_bytes=int(spill.group(2)), spill_load_bytes=int(spill.group(3)),
                shared_bytes=shared,
                programs_per_sm=min(by_regs, by_shared, _SM_WARPS // warps))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--optimizer", choices=OPTIMIZERS, default="at_adam_0.999")
    p.add_argument("--warps", type=positive_int, nargs="+", default=[4, 8, 16])
    p.add_argument("--arch", type=positive_int, default=90,
                   help="compute capability x 10 (90: H100 / H200)")
    p.add_argument("--obs-dim", type=positive_int, default=12)
    p.add_argument("--action-dim", type=positive_int, default=4)
    p.add_argument("--jobs", type=positive_int, default=os.cpu_count() or 1)
    p.add_argument("--out", help="write the rows as JSON here")
    args = p.parse_args(argv)
    bad = [w for w in args.warps if w & (w - 1)]
    if bad:
        p.error(f"--warps must be powers of two, got {bad}")
    try:
        import triton  # noqa: F401
    except ImportError:
        p.error("this script needs the triton package (pip install triton)")

    irs = kernel_irs(args.optimizer, args.obs_dim, args.action_dim)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        paths = {}
        for kernel, ir in irs:
            paths[kernel] = os.path.join(tmp, f"{kernel}.ttir")
            with open(paths[kernel], "w") as f:
                f.write(ir)
        print(f"{args.optimizer}: {len(irs)} Triton kernels ("
              + ", ".join(f"{k}: {len(ir):,} characters of IR" for k, ir in irs)
              + f"); compiling for sm_{args.arch} with {args.warps} warps", flush=True)
        # Processes, not threads: Triton's compiler holds the GIL. Spawned, since this process
        # runs JAX's threads.
        spawn = multiprocessing.get_context("spawn")
        jobs = [(k, w) for k, _ in irs for w in args.warps]
        with concurrent.futures.ProcessPoolExecutor(min(args.jobs, len(jobs)),
                                                    mp_context=spawn) as pool:
            futures = [pool.submit(compile_and_count, paths[k], w, args.arch) for k, w in jobs]
            for (kernel, _), future in zip(jobs, futures, strict=True):
                row = dict(optimizer=args.optimizer, kernel=kernel, arch=args.arch,
                           **future.result())
                rows.append(row)
                print(f"  {kernel} {row['warps']:2d} warps: {row['registers']} registers, "
                      f"{row['stack_bytes']} B stack, {row['spill_store_bytes']} B spill stores, "
                      f"{row['spill_load_bytes']} B spill loads, {row['shared_bytes']} B shared, "
                      f"{row['programs_per_sm']} program(s) per SM, compiled in "
                      f"{row['compile_s']} s", flush=True)
    if args.out:
        atomic_write_bytes(args.out, (json.dumps(rows, indent=1) + "\n").encode())


if __name__ == "__main__":
    sys.exit(main())
