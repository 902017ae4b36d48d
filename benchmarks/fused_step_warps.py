"""The fused GPU step's speed at other warp counts than its defaults, against the XLA step.

``atmom.bc.fused_step`` runs its forward kernel at ``FORWARD_WARPS`` and its per-layer backward
kernels at ``LAYER_WARPS`` warps per program (8 and 16: the most that fit in registers without
spilling, ``benchmarks/fused_step_registers.py``). On one H200 the fused step ran at 0.70x the
XLA step with them (``docs/benchmarks.md``). This times ``make_train`` with ``fused_step=True``
for each ``FORWARD,LAYER`` pair given (the module constants set before tracing), and the XLA
step, in one process, best of ``--repeats``:

    python benchmarks/fused_step_warps.py --seeds 4000 --steps 500 --warps 8,16 4,8 4,4 8,8 16,16

Needs a GPU (off one, Pallas' interpreter runs instead and the timings mean nothing).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
from bc_train import synthetic_data  # beside this script

from atmom._io import atomic_write_bytes
from atmom.bc import fused_step
from atmom.bc.train import make_train, seed_keys
from experiments.rows import PAPER_ROWS, train_config


def _pair(text: str) -> tuple[int, int]:
    try:
        fw, lw = (int(x) for x in text.split(","))
    except ValueError:
        msg = f"--warps takes FORWARD,LAYER pairs, got {text!r}"
        raise argparse.ArgumentTypeError(msg) from None
    if fw not in (1, 2, 4, 8, 16, 32) or lw not in (1, 2, 4, 8, 16, 32):
        raise argparse.ArgumentTypeError(f"warp counts must be powers of two up to 32: {text!r}")
    return fw, lw


def _time(fn, keys, repeats: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    compiled = fn.lower(keys).compile()
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(keys))
        best = min(best, time.perf_counter() - t0)
    return compile_s, best


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, default=4000)
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--optimizer", default="at_adam_0.999", choices=list(PAPER_ROWS))
    p.add_argument("--warps", type=_pair, nargs="+", default=[(8, 16), (4, 8), (8, 8), (4, 4)])
    p.add_argument("--out", default=None, help="write the results as JSON here")
    args = p.parse_args(argv)
    if min(args.seeds, args.repeats) < 1 or args.steps < 5 or args.steps % 5:
        p.error("--seeds and --repeats must be >= 1, --steps a positive multiple of 5")
    device = jax.devices()[0]
    print(f"jax {jax.__version__} on {device.platform} ({device.device_kind})", flush=True)
    data = synthetic_data(20_000, 2_000)
    keys = seed_keys(range(1, args.seeds + 1))

    def config(fused: bool):
        return train_config(PAPER_ROWS[args.optimizer], num_steps=args.steps,
                            eval_every=args.steps, log_dof_every=args.steps // 5,
                            chunk_size=args.steps, obs_noise=0.03, fused_step=fused)

    rows = []
    compile_s, run_s = _time(jax.jit(jax.vmap(make_train(config(False), data))), keys, args.repeats)
    rows.append(dict(case="xla", compile_s=compile_s, run_s=run_s))
    defaults = fused_step.FORWARD_WARPS, fused_step.LAYER_WARPS
    try:
        for fw, lw in args.warps:
            fused_step.FORWARD_WARPS, fused_step.LAYER_WARPS = fw, lw
            train = jax.jit(jax.vmap(make_train(config(True), data)))
            compile_s, run_s = _time(train, keys, args.repeats)
            rows.append(dict(case=f"fused {fw},{lw}", forward_warps=fw, layer_warps=lw,
                             compile_s=compile_s, run_s=run_s))
    finally:
        fused_step.FORWARD_WARPS, fused_step.LAYER_WARPS = defaults
    for r in rows:
        r["model_steps_per_s"] = args.seeds * args.steps / r["run_s"]
        r["vs_xla"] = r["model_steps_per_s"] / rows[0]["model_steps_per_s"]
        print(f"{r['case']:>12}  compile {r['compile_s']:6.1f}s  run {r['run_s']:7.3f}s  "
              f"{r['model_steps_per_s']:12,.0f} model-steps/s  {r['vs_xla']:.2f}x XLA", flush=True)
    if args.out:
        report = dict(jax=jax.__version__, device=device.device_kind, args=vars(args), rows=rows)
        atomic_write_bytes(args.out, json.dumps(report, indent=2).encode())


if __name__ == "__main__":
    main()
