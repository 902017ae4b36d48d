"""The hand-fused CPU gradient kernel (``atmom_cpu``) against ``jax.value_and_grad``.

The kernel computes the Gaussian NLL of the 5x100 Linear -> LayerNorm -> ReLU policy and all its
gradients for a batch of models in one XLA FFI call (``atmom_cpu/kernel.cc``). This times it in
the harness of ``grad_step_batching.py`` (fixed batch of 32, SGD update in XLA, N models
vmapped) against flax's autodiff, the repeats alternating, per process CPU second, and compares
their losses and gradients.

    python benchmarks/cpu_grad_kernel.py --models 50 200 --steps 200 --repeats 5
"""

from __future__ import annotations

import os
import platform

import grad_step_batching as gsb  # benchmarks/grad_step_batching.py, beside this script
import jax

import atmom_cpu
from atmom_cpu import _build


def main(argv=None) -> None:
    args = gsb.parse_args(__doc__.split("\n")[0], argv, [50, 200], 5)
    _build.check_usable()
    print(f"jax {jax.__version__}, {os.cpu_count()} CPU cores, "
          f"{platform.processor() or platform.machine()}; load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
    # The kernel's loss and gradients alone (make_step wraps them with the optimizer's update).
    variants = {"flax": gsb.flax_value_and_grad, "kernel": atmom_cpu._value_and_grad}

    def line(n, r):
        xla, ker = r["flax_model_steps_per_cpu_s"], r["kernel_model_steps_per_cpu_s"]
        return (f"models {n:5d}  XLA {xla:8.0f}  kernel {ker:8.0f} model-steps per CPU second "
                f"({ker / xla:.2f}x); grad rel diff median {r['kernel_median_rel_grad_diff']:.1e}, "
                f"max {r['kernel_max_rel_grad_diff']:.1e} ({r['kernel_models_over_1e-4']} models "
                f"over 1e-4), loss {r['kernel_max_rel_loss_diff']:.1e}")

    gsb.run(args.models, args.steps, args.repeats, variants, line, args.out)


if __name__ == "__main__":
    main()
