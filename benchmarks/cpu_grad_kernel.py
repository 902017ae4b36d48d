"""The hand-fused CPU gradient kernel (``atmom.bc.cpu_grad``) against ``jax.value_and_grad``.

The kernel computes the Gaussian NLL of the 5x100 Linear -> LayerNorm -> ReLU policy and all its
gradients for a batch of models in one XLA FFI call (``atmom/bc/cpu_grad.cc``). This times it in
the harness of ``grad_step_batching.py`` (fixed batch of 32, SGD update in XLA, N models
vmapped) against flax's autodiff, the repeats alternating, per process CPU second, and compares
their losses and gradients.

    python benchmarks/cpu_grad_kernel.py --models 50 200 --steps 200 --repeats 5
"""

from __future__ import annotations

import argparse
import json
import os
import platform

import grad_step_batching as gsb  # benchmarks/grad_step_batching.py, beside this script
import jax

from atmom._io import atomic_write_bytes
from atmom.bc import cpu_grad


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--models", type=int, nargs="+", default=[50, 200])
    p.add_argument("--steps", type=int, default=200, help="gradient steps per timed run")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    args = p.parse_args(argv)
    if min(args.models) < 1 or args.steps < 1 or args.repeats < 1:
        p.error("--models, --steps and --repeats must be >= 1")
    cpu_grad.check_usable()
    print(f"jax {jax.__version__}, {os.cpu_count()} CPU cores, "
          f"{platform.processor() or platform.machine()}; load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
    variants = {"flax": gsb.flax_value_and_grad, "kernel": cpu_grad.value_and_grad}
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
