"""Does the fused step (``TrainConfig(fused_step=True)``) train like the XLA step on this machine?

On a GPU the fused step runs as Triton kernels, which the CPU tests (Pallas' interpreter) do not
compile; this script is the check to run there before timing it with ``bc_train.py
--fused-step``. For each optimizer the fused step implements it trains the same seeds twice with
``make_train``, once per step, on ``bc_train.py``'s synthetic 12 -> 4 data and the paper's network,
and reports how far the curves are apart:

    python benchmarks/fused_step_check.py                      # 64 seeds x 500 steps each
    python benchmarks/fused_step_check.py --seeds 2 --steps 100 --out check.json

The two steps agree to float32 rounding, not bit for bit, and training amplifies rounding a
little, so the report gives the largest differences of validation NLL and training loss over all
seeds and records, and the share of seeds whose best step is the same.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import numpy as np
from bc_train import synthetic_data  # benchmarks/bc_train.py, beside this script

from atmom._io import atomic_write_bytes
from atmom.bc.train import make_train, seed_keys
from atmom.cli import positive_int
from experiments.rows import PAPER_ROWS, train_config

OPTIMIZERS = tuple(PAPER_ROWS)


def check(name: str, seeds: int, steps: int, data) -> dict:
    eval_every = max(steps // 2, 1)
    cfg = train_config(PAPER_ROWS[name], num_steps=2 * eval_every, eval_every=eval_every,
                       log_dof_every=eval_every, chunk_size=2 * eval_every, obs_noise=0.03)
    keys = seed_keys(range(1, seeds + 1))
    runs, seconds = {}, {}
    for fused in (False, True):
        t0 = time.perf_counter()
        train = jax.jit(jax.vmap(make_train(dataclasses.replace(cfg, fused_step=fused), data)))
        runs[fused] = jax.block_until_ready(train(keys))
        seconds[fused] = time.perf_counter() - t0
    xla, fused = runs[False], runs[True]
    val_x, val_f = np.asarray(xla.metrics.val_nll), np.asarray(fused.metrics.val_nll)
    loss_x, loss_f = np.asarray(xla.metrics.train_loss), np.asarray(fused.metrics.train_loss)
    return dict(
        optimizer=name,
        seeds=seeds,
        steps=cfg.num_steps,
        final_val_nll_xla=float(val_x[:, -1].mean()),
        final_val_nll_fused=float(val_f[:, -1].mean()),
        max_abs_val_nll_diff=float(np.abs(val_x - val_f).max()),
        max_abs_train_loss_diff=float(np.abs(loss_x - loss_f).max()),
        same_best_step=float(np.mean(np.asarray(xla.best_step) == np.asarray(fused.best_step))),
        xla_s=seconds[False],
        fused_s=seconds[True],
    )


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=positive_int, default=64)
    p.add_argument("--steps", type=positive_int, default=500,
                   help="training steps per run (rounded down to an even number, at least 2)")
    p.add_argument("--optimizers", nargs="+", choices=OPTIMIZERS, default=list(OPTIMIZERS))
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    args = p.parse_args(argv)
    data = synthetic_data(2_000, 400)
    print(f"jax {jax.__version__} on {jax.default_backend()} ({jax.devices()[0].device_kind})")
    rows = []
    for name in args.optimizers:
        rows.append(check(name, args.seeds, args.steps, data))
        r = rows[-1]
        print(f"{name:>14}  val NLL xla {r['final_val_nll_xla']:.4f} fused "
              f"{r['final_val_nll_fused']:.4f}  max |d val NLL| {r['max_abs_val_nll_diff']:.2e}  "
              f"max |d train loss| {r['max_abs_train_loss_diff']:.2e}  same best step "
              f"{100 * r['same_best_step']:.0f} %", flush=True)
    if args.out:
        out = {"device": jax.devices()[0].device_kind, "jax": jax.__version__, "rows": rows}
        atomic_write_bytes(args.out, json.dumps(out, indent=1).encode())


if __name__ == "__main__":
    main()
