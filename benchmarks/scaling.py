"""How training and evaluation throughput grow with the number of seeds, on every local device.

For each seed count N of ``--seeds``, with a mesh over all local devices (``atmom.bc.sharding``):

* **train**: model-steps/s of BC training, the program ``fit`` runs per chunk: ``jit(vmap(train))``
  over N seed keys, the seed axis split over the mesh, the dataset replicated. One model-step is
  one optimizer step of one policy (batch, state noise, NLL, backward, update) plus its share of
  validation. The paper's heaviest optimizer (At-Adam, lambda = 0.999) on the 5x100 net, on a
  synthetic dataset with the task's observation/action sizes and ``--pairs`` training rows.
* **eval**: env-steps/s of evaluation, ``atmom.bc.evaluate.make_evaluate`` through
  ``atmom.bc.sharding.shard_evaluate``: N models x ``--runs`` runs x the task's budget, one MJX env
  step per (model, run, step). The policies are freshly initialised (throughput does not depend
  on what they learned, except through the physics of the states they reach). ``--impl warp``
  evaluates in the same env stepped by MuJoCo Warp, with ``--contacts-per-env`` contacts per
  evaluated env in its pool.

Timings exclude compilation (reported separately) and are the best of ``--repeats`` runs. A seed
count that is not a multiple of the device count is padded (the padded rows are computed and not
counted). Prints a table; ``--out`` also writes JSON.

    python benchmarks/scaling.py --seeds 1 16 --steps 100 --runs 2      # CPU smoke run
    python benchmarks/scaling.py --out scaling.json                      # GPU: 1 .. 4096 seeds
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import tempfile
import time
import types

import _checkout  # noqa: F401  (envs/, experiments/ from the checkout)
import jax
import numpy as np

from atmom.bc import sharding as shd
from atmom.bc.evaluate import eval_keys, make_evaluate
from atmom.bc.train import TrainConfig, make_train, seed_keys
from experiments.rows import PAPER_ROWS, train_config

DEFAULT_SEEDS = (1, 16, 256, 1024, 4096)


def synthetic_data(obs_dim: int, act_dim: int, n_train: int, n_val: int, seed: int = 0):
    """Noisy tanh of a random linear map; only the shapes matter for throughput."""
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(obs_dim, act_dim)) / np.sqrt(obs_dim)

    def draw(n):
        obs = rng.normal(size=(n, obs_dim))
        actions = np.tanh(obs @ w) + 0.05 * rng.normal(size=(n, act_dim))
        return obs.astype(np.float32), actions.astype(np.float32)

    obs, actions = draw(n_train)
    val_obs, val_actions = draw(n_val)
    return types.SimpleNamespace(obs=obs, actions=actions, val_obs=val_obs, val_actions=val_actions)


def _best_of(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def bench_train(args, mesh, obs_dim: int, act_dim: int, n: int) -> dict:
    config = train_config(
        PAPER_ROWS["at_adam_0.999"],
        num_steps=args.steps,
        eval_every=args.steps,
        log_dof_every=args.steps,
        chunk_size=args.steps,
        obs_noise=0.03,
    )
    data = synthetic_data(obs_dim, act_dim, args.pairs, args.val_pairs)
    rows = shd.row_sharding(mesh)
    keys, _ = shd.shard_rows(np.asarray(seed_keys(range(1, n + 1))), mesh)
    program = jax.jit(jax.vmap(make_train(config, data)), in_shardings=rows, out_shardings=rows)
    t0 = time.perf_counter()
    compiled = program.lower(keys).compile()
    compile_s = time.perf_counter() - t0
    run_s = _best_of(lambda: compiled(keys), args.repeats)
    return dict(
        case="train",
        seeds=n,
        padded_to=shd.leading_size(keys),
        steps=args.steps,
        compile_s=compile_s,
        run_s=run_s,
        model_steps_per_s=n * args.steps / run_s,
    )


def bench_eval(args, mesh, env, n: int) -> dict:
    if args.impl == "warp":
        import envs  # as in main

        # Warp's contact pool serves every env of one vmapped step: models (padded) x runs.
        pool = args.contacts_per_env * shd.padded_size(n, mesh) * args.runs
        env = envs.make(args.task, impl="warp", naconmax=pool)

    policy = TrainConfig().policy(env.observation_size, env.action_size)
    params = jax.vmap(policy.init)(seed_keys(range(1, n + 1)))
    evaluate = shd.shard_evaluate(make_evaluate(env, policy.act, budget=args.budget), mesh)
    keys = eval_keys(range(1, args.runs + 1))
    t0 = time.perf_counter()
    jax.block_until_ready(evaluate(params, keys))
    first_s = time.perf_counter() - t0
    run_s = _best_of(lambda: evaluate(params, keys), args.repeats)
    env_steps = n * args.runs * args.budget
    return dict(
        case="eval",
        seeds=n,
        padded_to=shd.padded_size(n, mesh),
        runs=args.runs,
        budget=args.budget,
        impl=args.impl,
        compile_s=max(first_s - run_s, 0.0),
        run_s=run_s,
        env_steps_per_s=env_steps / run_s,
    )


def _print(row: dict) -> None:
    rate = row.get("model_steps_per_s", row.get("env_steps_per_s"))
    unit = "model-steps/s" if row["case"] == "train" else "env-steps/s"
    print(
        f"{row['case']:5s} seeds={row['seeds']:5d} (padded {row['padded_to']:5d})  "
        f"compile {row['compile_s']:7.1f}s  run {row['run_s']:8.3f}s  {rate:12.4g} {unit}",
        flush=True,
    )


def _write_json(path: str, payload: dict) -> None:
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".scaling-", suffix=".json.tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(payload, f, indent=2)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=list(DEFAULT_SEEDS))
    p.add_argument("--steps", type=int, default=1000, help="training steps per model")
    p.add_argument("--pairs", type=int, default=2**14, help="training (s, a) rows")
    p.add_argument("--val-pairs", type=int, default=2048, help="validation rows")
    p.add_argument("--task", default="qbchain_pick_drop", help="env of the evaluation")
    p.add_argument("--runs", type=int, default=10, help="evaluation runs per model")
    p.add_argument("--budget", type=int, default=None, help="steps per run (default: the task's)")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--impl", default="jax", choices=("jax", "warp"),
                   help="MJX implementation of the evaluation's env (warp: MuJoCo Warp)")
    p.add_argument("--contacts-per-env", type=int, default=16,
                   help="with --impl warp: contact pool per evaluated env")
    p.add_argument("--skip", choices=("train", "eval"), action="append", default=[])
    p.add_argument("--out", default=None, help="also write the rows as JSON here")
    args = p.parse_args(argv)
    for name in ("steps", "pairs", "val_pairs", "runs", "repeats", "contacts_per_env"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if any(n < 1 for n in args.seeds):
        p.error(f"--seeds must be positive, got {args.seeds}")
    if args.budget is not None and args.budget < 1:
        p.error(f"--budget must be positive, got {args.budget}")
    if args.out is not None and not os.path.isdir(os.path.dirname(os.path.abspath(args.out))):
        p.error(f"--out: folder of {args.out} does not exist")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    import envs  # after the arguments: envs costs 5.3 s beyond JAX on a 2-core CPU

    env = envs.make(args.task)
    if args.budget is None:
        args.budget = int(env.config.episode_length)
    mesh = shd.seed_mesh(jax.local_devices())
    devices = [str(d) for d in mesh.devices.flat]
    print(f"jax {jax.__version__} on {len(devices)} x {jax.local_devices()[0].device_kind} "
          f"({jax.default_backend()}); task {args.task}, budget {args.budget}", flush=True)
    rows = []
    for n in args.seeds:
        if "train" not in args.skip:
            rows.append(bench_train(args, mesh, env.observation_size, env.action_size, n))
            _print(rows[-1])
        if "eval" not in args.skip:
            rows.append(bench_eval(args, mesh, env, n))
            _print(rows[-1])
    if args.out is not None:
        _write_json(args.out, {
            "benchmark": "scaling",
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "jax": jax.__version__,
            "backend": jax.default_backend(),
            "devices": devices,
            "device_kind": jax.local_devices()[0].device_kind,
            "cpu_count": os.cpu_count(),
            "args": vars(args),
            "rows": rows,
        })
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
