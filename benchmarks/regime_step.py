"""Seconds per training step of the regime map's programs at batch sizes 1, 4 and 32.

The regime map (``experiments.regime``) trains every batch size B on the same number of examples,
so B = 1 takes 32x the steps of B = 32; what that costs depends on how a step's time falls with
B. This times the experiments' own training program (``atmom.bc.train.make_train_fn`` of the
row's ``TrainConfig`` from ``experiments.rows``: sampling, state noise, forward, NLL, backward,
the update, a validation every tenth of the run), ``jax.jit(jax.vmap(...))`` over ``--models``
models (the regime's default: 4 dataset replicates x 8 models in one program) on synthetic
qbchain-sized data (obs 12, act 4; 2**17 training pairs as the experiments tile them, 1 000
validation pairs), for the rows Adam, At-Adam lambda=0.999 and, at B > 1, per-example At-Adam
lambda=0.999. Compilation is timed apart; a run's time is the best of ``--repeats``::

    python benchmarks/regime_step.py --steps 2000 --repeats 3 --out regime_step.json

Prints per case the seconds per step (all models together), model-steps per second and the
step time relative to the same row's at B = 32.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import platform
import sys
import time
import types

import _checkout  # noqa: F401  (experiments/ from the checkout)
import jax
import numpy as np

from atmom._io import atomic_write_bytes
from atmom.bc.arrays import train_arrays
from atmom.bc.train import make_train_fn, seed_keys
from experiments import rows as rowtable

DIMS = (12, 4)
ROWS = ("adam", "at_adam_0.999", "pe_at_adam_0.999")


def _data(n_train: int, n_val: int):
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n_train + n_val, DIMS[0])).astype(np.float32)
    actions = np.tanh(obs @ rng.normal(size=DIMS) / 3).astype(np.float32)
    return types.SimpleNamespace(obs=obs[:n_train], actions=actions[:n_train],
                                 val_obs=obs[n_train:], val_actions=actions[n_train:])


def bench(row_key: str, batch: int, models: int, steps: int, repeats: int, arrays) -> dict:
    tc = rowtable.train_config(rowtable.get(row_key), num_steps=steps, batch_size=batch,
                               eval_every=steps // 10, log_dof_every=steps // 10,
                               chunk_size=steps, obs_noise=0.03)
    fn = jax.jit(jax.vmap(make_train_fn(tc, DIMS), in_axes=(0, None)))
    keys = seed_keys(list(range(1, models + 1)))
    t0 = time.perf_counter()
    compiled = fn.lower(keys, arrays).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(keys, arrays))
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(keys, arrays))
        best = min(best, time.perf_counter() - t0)
    return {"row": row_key, "batch": batch, "models": models, "steps": steps,
            "compile_s": compile_s, "s_per_step": best / steps,
            "model_steps_per_s": models * steps / best}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batches", type=int, nargs="+", default=[32, 4, 1])
    p.add_argument("--rows", nargs="+", choices=ROWS, default=list(ROWS))
    p.add_argument("--models", type=int, default=32)
    p.add_argument("--steps", type=int, default=2000, help="a multiple of 10")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    args = p.parse_args(argv)
    if min(args.batches) < 1 or args.models < 1 or args.steps % 10 or args.repeats < 1:
        p.error("--batches, --models and --repeats must be >= 1, --steps a multiple of 10")
    device = jax.devices()[0]
    print(f"{device.platform} {device.device_kind}, jax {jax.__version__}", flush=True)
    arrays = train_arrays(_data(2**17, 1000))
    out = []
    for row in args.rows:
        ref = None
        for batch in sorted(args.batches, reverse=True):
            if row.startswith("pe_") and batch == 1:
                continue  # at B = 1 the per-example transform is its batch row
            r = bench(row, batch, args.models, args.steps, args.repeats, arrays)
            ref = r["s_per_step"] if batch == max(args.batches) else ref
            r["relative_to_largest_batch"] = None if ref is None else r["s_per_step"] / ref
            out.append(r)
            rel = r["relative_to_largest_batch"]
            print(f"{row:18s} B={batch:3d}  {1e3 * r['s_per_step']:8.3f} ms/step  "
                  f"{r['model_steps_per_s']:10.0f} model-steps/s  "
                  + ("" if rel is None else f"x{rel:.2f} of B={max(args.batches)}  ")
                  + f"compile {r['compile_s']:.1f} s", flush=True)
    if args.out:
        meta = {"jax": jax.__version__, "platform": device.platform,
                "device": device.device_kind, "host": platform.processor() or platform.machine(),
                "date": datetime.date.today().isoformat(), "command": " ".join(sys.argv),
                "rows": out}
        atomic_write_bytes(args.out, json.dumps(meta, indent=2).encode())


if __name__ == "__main__":
    main()
