"""A tiny replicated study through the runner, pooled (``experiments.pool``) and one arm at a time.

The tiny qbchain amateur-advantage experiment (``experiments.tiny``: 3 mixes) with the paper's
four rows, ``--replicates`` dataset replicates and fresh starts: every (arm, replicate) row is
computed once by the pool (the runner's path for replicated experiments) and once as before it
(``experiments.runner.compute_rows``, one arm's replicates in one program, arm after arm), each
in a process of its own from an empty row folder (the datasets made beforehand), so neither
reuses the other's compiled programs. Prints per mode the wall time of the rows and the XLA
compilations and lowerings they took::

    python benchmarks/pool_study.py --out /tmp/pool_study --replicates 3 --steps 200
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time

import _checkout  # noqa: F401  (experiments/ from the checkout)
import jax

from experiments import pool, runner, tiny

COMPILE_EVENTS = {"/jax/core/compile/backend_compile_duration": "compiles",
                  "/jax/core/compile/jaxpr_to_mlir_module_duration": "lowerings"}


def config(args, name: str):
    return tiny.config("qbchain_amateur_advantage", args.out, name=name,
                       dataset_seeds=tuple(range(args.replicates)), starts="fresh",
                       seeds=args.seeds, runs=args.runs, steps=args.steps,
                       optimizers=("adam", "at_adam_0.9", "at_adam_0.999", "t_adam"))


def one_arm_at_a_time(ctx, todo):
    """``experiments.pool.compute``'s results the runner's way before the pool."""
    for u, (i, row, seeds, missing) in enumerate(todo):
        yield u, runner.compute_rows(missing, i, row, seeds)


def measure(args) -> dict:
    if args.mode == "unpooled":
        pool.compute = one_arm_at_a_time
    counts = dict.fromkeys(COMPILE_EVENTS.values(), 0)

    def listen(event, *_, **__):
        if event in COMPILE_EVENTS:
            counts[COMPILE_EVENTS[event]] += 1

    cfg = config(args, f"pool_study_{args.mode}")
    ctx = runner.prepare(cfg, runner.Cache(), progress=False)
    units = [(i, row, (1, cfg.models(row.key, i))) for i in range(len(cfg.mixes))
             for row in cfg.rows]
    jax.monitoring.register_event_duration_secs_listener(listen)
    t0 = time.perf_counter()
    runner.run_units(ctx, units)
    wall = time.perf_counter() - t0
    rows = sum(len(r.done) for r in ctx.replicas)
    return {"mode": args.mode, "rows": rows, "rows_s": round(wall, 1), **counts}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="scratch folder (its rows are removed first)")
    p.add_argument("--replicates", type=int, default=3)
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--mode", choices=("pooled", "unpooled"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.mode:  # a child: one mode, its result as one JSON line
        print(json.dumps(measure(args)), flush=True)
        return 0
    for replicate in range(args.replicates):  # the datasets, made once, untimed
        runner.Context(config(args, "datasets"), runner.Cache(), False, False, replicate)
    flags = [f"--{k}={getattr(args, k)}" for k in ("out", "replicates", "seeds", "runs", "steps")]
    for mode in ("pooled", "unpooled"):
        shutil.rmtree(f"{args.out}/pool_study_{mode}", ignore_errors=True)
        child = subprocess.run([sys.executable, __file__, *flags, f"--mode={mode}"],
                               capture_output=True, text=True)
        if child.returncode:
            sys.exit(f"the {mode} run failed:\n{child.stderr[-3000:]}")
        print(child.stdout.strip().splitlines()[-1], flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
